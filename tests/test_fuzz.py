"""A bounded libFuzzer run on the C entry point of generated controllers.

tests/c/fuzz_controller.c reads the fuzzer's bytes as doubles (``t``, then
``x``) and aborts on any breach of the controller's contract: a status other
than 0, 1 or 2, status 1 not matching a non-finite input, a non-finite torque,
a torque beyond the limit, a non-zero torque with an error status, or a
second call answering differently. It is built with
``-fsanitize=fuzzer,address,undefined`` (plus floating-point division by zero
and float-to-int overflow), so memory errors and undefined behaviour crash the
run too.

The budget is a fixed number of inputs per controller (``FJM_FUZZ_RUNS``,
default 200,000) with a fixed seed, so that CI is repeatable. The seed corpus
holds realistic states (the singular start of the ellipse task, states near
the slow manifold, huge ones) for the mutations to start from.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from fjm_codegen.config import schema as config
from fjm_codegen.codegen import emit
from fjm_codegen.check.reference import ReferenceController

ROOT = Path(__file__).resolve().parent.parent
TARGET = ROOT / "tests" / "c" / "fuzz_controller.c"
RUNS = int(os.environ.get("FJM_FUZZ_RUNS", "200000"))
FLAGS = ("-O1", "-g", "-fsanitize=fuzzer,address,undefined,float-divide-by-zero,float-cast-overflow",
         "-fno-sanitize-recover=all")


def _fuzzer_available() -> bool:
    if shutil.which("clang") is None:
        return False
    proc = subprocess.run(["clang", "-fsanitize=fuzzer", "-x", "c", "-", "-o", os.devnull],
                          input="#include <stdint.h>\n#include <stddef.h>\n"
                                "int LLVMFuzzerTestOneInput(const uint8_t *d, size_t n)"
                                "{(void)d; (void)n; return 0;}\n", capture_output=True, text=True)
    return proc.returncode == 0


REASON = "needs clang with the libFuzzer runtime (Debian: clang, libclang-rt-14-dev)"
if not _fuzzer_available() and os.environ.get("CI"):  # in CI a missing tool is a failure, not a skip
    raise RuntimeError(REASON)
pytestmark = pytest.mark.skipif(not _fuzzer_available(), reason=REASON)


def build(src: Path, name: str, n: int, real: str, exe: Path) -> None:
    cmd = ["clang", *FLAGS, f"-I{src}", "-include", f"fjm_{name}.h", f"-DFJM_CONTROL=fjm_{name}_control",
           f"-DFJM_NX={4 * n}", f"-DFJM_N={n}", f"-DFJM_LIMIT=FJM_{name.upper()}_TORQUE_LIMIT",
           f"-DFJM_REAL={real}", str(TARGET), str(src / f"fjm_{name}.c"), "-o", str(exe), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, " ".join(cmd) + "\n" + proc.stderr


def seed_corpus(cfg: config.Config, task: str, real: str, directory: Path, rng: np.random.Generator) -> None:
    """Realistic starting points: mutations of these reach the interesting regions quickly."""
    directory.mkdir(parents=True)
    ref = ReferenceController(cfg.arm, cfg.task(task), cfg.pinv)
    n = cfg.arm.n
    K = np.asarray(cfg.arm.stiffness)
    seeds = [np.zeros(4 * n + 1)]  # t = 0, arm hanging straight down
    for k in range(24):
        t = rng.uniform(0, 10)
        q = rng.uniform(-1.5, 1.5, n)
        if n >= 2 and k % 3 == 0:
            q[1:] = 0.0 if k % 2 else 1e-9  # stretched: singular for end-effector tasks
        dq = rng.normal(0, 1, n)
        e_s = ref.slow(t, q, dq)["e_s"]
        seeds.append(np.concatenate([[t], q, dq, q + e_s / K, dq]))
    seeds.append(np.full(4 * n + 1, 1e30))
    dtype = np.float32 if real == "float" else np.float64
    for i, s in enumerate(seeds):
        (directory / f"seed{i:02d}").write_bytes(s.astype(dtype).tobytes())


def fuzz(exe: Path, corpus: Path, nx: int, real: str, runs: int, tmp: Path) -> subprocess.CompletedProcess:
    size = (4 if real == "float" else 8) * (nx + 1)
    cmd = [str(exe), f"-runs={runs}", "-seed=1", f"-max_len={size}", "-timeout=20", "-rss_limit_mb=2048",
           "-print_final_stats=1", f"-artifact_prefix={tmp}/", str(corpus)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=900)


def executed(proc: subprocess.CompletedProcess) -> int:
    m = re.search(r"stat::number_of_executed_units:\s+(\d+)", proc.stderr)
    assert m, proc.stderr[-3000:]
    return int(m.group(1))


def targets(tmp: Path):
    paper = config.load()
    three = config.load(config.preset_path("three_link"))
    out = [(paper, name, "double", ROOT / "generated" / name) for name in ("angle", "velocity", "ellipse")]
    for cfg, name, real, sub in ((three, "circle", "double", "three"), (paper, "ellipse", "float", "float")):
        [emitted] = emit.emit_all(cfg, real=real, tasks=[name])
        for rel, text in emitted.files.items():
            (tmp / sub / rel).parent.mkdir(parents=True, exist_ok=True)
            (tmp / sub / rel).write_text(text)
        out.append((cfg, name, real, tmp / sub / name))
    return out


def test_fuzz_generated_controllers(tmp_path):
    rng = np.random.default_rng(5)
    total = []
    for i, (cfg, name, real, src) in enumerate(targets(tmp_path)):
        n = cfg.arm.n
        exe = tmp_path / f"fuzz{i}_{name}"
        build(src, emit.controller_stem(name, real), n, real, exe)  # a float build is fjm_<task>_f
        corpus = tmp_path / f"corpus{i}"
        seed_corpus(cfg, name, real, corpus, rng)
        proc = fuzz(exe, corpus, 4 * n, real, RUNS, tmp_path)
        assert proc.returncode == 0, proc.stderr[-4000:]
        assert "ERROR:" not in proc.stderr and "fjm fuzz:" not in proc.stderr
        count = executed(proc)
        assert count >= RUNS
        total.append((f"{name}.{real}", count))
    print("inputs executed per controller:", total, "total", sum(c for _, c in total))


def test_fuzzer_finds_a_planted_fault(tmp_path):
    """The set-up can fail: with the zeroing of u on errors removed, the fuzzer crashes within budget."""
    src = ROOT / "generated" / "angle"
    bad = tmp_path / "angle"
    shutil.copytree(src, bad)
    c_file = bad / "fjm_angle.c"
    text = c_file.read_text()
    planted = text.replace("u[i] = (status == FJM_OK) ? u_sat[i] : 0.0;", "u[i] = u_sat[i];")
    assert planted != text
    c_file.write_text(planted)
    exe = tmp_path / "planted"
    build(bad, "angle", 2, "double", exe)
    corpus = tmp_path / "corpus"
    seed_corpus(config.load(), "angle", "double", corpus, np.random.default_rng(0))
    proc = fuzz(exe, corpus, 8, "double", 100_000, tmp_path)
    assert proc.returncode != 0
    assert "fjm fuzz:" in proc.stderr or "use-of-uninitialized" in proc.stderr, proc.stderr[-3000:]
