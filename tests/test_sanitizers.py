"""Generated controllers under AddressSanitizer, UndefinedBehaviorSanitizer and MemorySanitizer.

Each controller is built with a small driver (tests/c/sanitize_driver.c) that
hands every call exactly sized heap buffers, so that any read or write past
``x`` or ``u`` is caught, and run over about 20,000 states: ordinary,
singular, huge (up to the largest double), subnormal, non-finite, and random
bit patterns. ``-fno-sanitize-recover=all`` turns any report into a failed
run. The undefined-behaviour checks include floating-point division by zero
and out-of-range float-to-integer conversion, so a missing division guard in
the law shows up as a report, not as a silent infinity.

The outputs are then checked against the controller's contract, and against
the same controller built normally (-O2 through the harness).
"""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from fjm_codegen.config import schema as config
from fjm_codegen.codegen import emit
from fjm_codegen.codegen.harness import STRICT_CFLAGS, CompiledController, compiler

ROOT = Path(__file__).resolve().parent.parent
DRIVER = ROOT / "tests" / "c" / "sanitize_driver.c"
SANITIZERS = ("-fsanitize=address,undefined,float-divide-by-zero,float-cast-overflow",
              "-fno-sanitize-recover=all", "-fno-omit-frame-pointer")
SAN_ENV = {"ASAN_OPTIONS": "detect_leaks=1:abort_on_error=0:exitcode=86",
           "UBSAN_OPTIONS": "print_stacktrace=1:halt_on_error=1:exitcode=87",
           "MSAN_OPTIONS": "exitcode=88"}
STATES = 20_000


def write_controller(cfg: config.Config, task: str, real: str, root: Path) -> Path:
    [emitted] = emit.emit_all(cfg, real=real, tasks=[task])
    for rel, text in emitted.files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    return root / task


def controllers(tmp: Path) -> list[tuple[str, Path, config.Config, str]]:
    """(label, source directory, config, real) of every controller sanitized here."""
    paper = config.load()
    three = config.load(config.preset_path("three_link"))
    out = [(name, ROOT / "generated" / name, paper, "double") for name in ("angle", "velocity", "ellipse")]
    out += [(f"three_link.{name}", write_controller(three, name, "double", tmp / "three"), three, "double")
            for name in three.tasks]
    out.append(("ellipse.float", write_controller(paper, "ellipse", "float", tmp / "float"), paper, "float"))
    return out


def states(n: int, count: int, rng: np.random.Generator, real: str) -> np.ndarray:
    """Records ``[t, x...]``: a mix of every family of hostile and ordinary state."""
    nx = 4 * n
    rec = np.zeros((count, nx + 1))
    fam = rng.integers(0, 6, count)
    rec[:, 0] = rng.uniform(0.0, 20.0, count)
    q = rng.uniform(-np.pi, np.pi, (count, n))
    dq = rng.normal(0.0, 2.0, (count, n))
    rec[:, 1:n + 1], rec[:, n + 1:2 * n + 1] = q, dq
    rec[:, 2 * n + 1:3 * n + 1] = q + rng.normal(0.0, 1e-2, (count, n))
    rec[:, 3 * n + 1:] = dq + rng.normal(0.0, 0.1, (count, n))
    if n >= 2:  # 1: singular and near-singular poses
        s = fam == 1
        rec[s, 2:n + 1] = (rng.choice([0.0, 1.0], (s.sum(), 1)) * rng.choice([-1, 1], (s.sum(), 1))
                           * 10.0 ** rng.uniform(-15, -2, (s.sum(), 1)))
    h = fam == 2  # huge magnitudes, up to the largest double (a few overflow to inf on purpose)
    with np.errstate(over="ignore"):
        rec[h] *= 10.0 ** rng.uniform(0, 308.25, (h.sum(), nx + 1))
    e = fam == 3  # edge values in random places
    edges = np.array([0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308, 1.7976931348623157e308,
                      -1.7976931348623157e308, 1e30, -1e30, np.pi, 1e-300])
    mask = rng.random((count, nx + 1)) < 0.5
    rec[e] = np.where(mask[e], rng.choice(edges, (e.sum(), nx + 1)), rec[e])
    b = fam == 4  # NaN and infinities, t included
    bad = rng.random((count, nx + 1)) < 0.2
    bad[b & ~bad.any(axis=1), 0] = True
    rec[b] = np.where(bad[b], rng.choice([np.nan, np.inf, -np.inf], (b.sum(), nx + 1)), rec[b])
    r = fam == 5  # arbitrary bit patterns: NaN payloads, subnormals, anything
    rec[r] = rng.integers(0, 2**64, (r.sum(), nx + 1), dtype=np.uint64, endpoint=False).view(np.float64)
    if real == "float":  # the driver converts to float: keep values representable (overflow becomes inf)
        with np.errstate(over="ignore", invalid="ignore"):
            rec = rec.astype(np.float32).astype(np.float64)
    return rec


def build(cc: list[str], flags: tuple[str, ...], src: Path, name: str, n: int, real: str, exe: Path) -> None:
    cmd = [*cc, *STRICT_CFLAGS, "-O1", "-g", *flags, f"-I{src}", "-include", f"fjm_{name}.h",
           f"-DFJM_CONTROL=fjm_{name}_control", f"-DFJM_NX={4 * n}", f"-DFJM_N={n}", f"-DFJM_REAL={real}",
           str(DRIVER), str(src / f"fjm_{name}.c"), "-o", str(exe), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, " ".join(cmd) + "\n" + proc.stderr


def run(exe: Path, records: np.ndarray, n: int, tmp: Path) -> np.ndarray:
    inp, out = tmp / f"{exe.name}.in", tmp / f"{exe.name}.out"
    records.astype(np.float64).tofile(inp)
    proc = subprocess.run([str(exe), str(inp), str(out)], capture_output=True, text=True,
                          env={**os.environ, **SAN_ENV}, timeout=300)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr[-4000:]
    assert int(proc.stdout) == len(records)
    return np.fromfile(out, dtype=np.float64).reshape(len(records), n + 1)


def check_contract(records: np.ndarray, result: np.ndarray, limit: float) -> dict[int, int]:
    status, u = result[:, 0].astype(int), result[:, 1:]
    nonfinite = ~np.isfinite(records).all(axis=1)
    assert set(np.unique(status)) <= {0, 1, 2}
    np.testing.assert_array_equal(status == 1, nonfinite)  # status 1 exactly when an input is not finite
    assert np.isfinite(u).all()
    assert np.abs(u).max() <= limit
    assert (u[status != 0] == 0.0).all()
    return {s: int((status == s).sum()) for s in (0, 1, 2)}


def name_and_n(src: Path) -> tuple[str, int]:
    header = next(src.glob("fjm_*.h")).read_text()
    name = next(src.glob("fjm_*.h")).stem[4:]
    n = int(header.split(f"FJM_{name.upper()}_N_LINKS ")[1].split()[0])
    return name, n


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sanitize")
    return tmp, controllers(tmp)


def test_asan_ubsan_over_hostile_states(built):
    tmp, items = built
    cc = compiler()
    rng = np.random.default_rng(6)
    summary = []
    for label, src, cfg, real in items:
        name, n = name_and_n(src)
        exe = tmp / f"asan_{label}"
        build(cc, SANITIZERS, src, name, n, real, exe)
        records = states(n, STATES, rng, real)
        result = run(exe, records, n, tmp)
        counts = check_contract(records, result, max(cfg.arm.torque_limit))
        # the sanitized build computes what the ordinary -O2 build computes
        plain = CompiledController(src)
        status, u = plain.batch(records[:, 0], records[:, 1:])
        np.testing.assert_array_equal(status, result[:, 0].astype(int))
        np.testing.assert_allclose(u, result[:, 1:], rtol=1e-5 if real == "float" else 1e-12,
                                   atol=1e-5 * max(cfg.arm.torque_limit) if real == "float" else 0.0)
        summary.append((label, counts))
    print("sanitized states per controller (status 0/1/2):", summary)


def test_huge_states_of_1e30_give_torques_not_errors(built):
    """|x| up to 1e30 is far beyond any real arm, yet every paper controller still answers."""
    _, items = built
    rng = np.random.default_rng(30)
    for label, src, cfg, real in items:
        if real != "double":
            continue
        plain = CompiledController(src)
        x = rng.choice([-1.0, 1.0], (4000, plain.nx)) * 10.0 ** rng.uniform(0, 30, (4000, plain.nx))
        status, u = plain.batch(rng.uniform(0, 1e30, 4000), x)
        assert (status == 0).all(), label
        assert np.isfinite(u).all() and np.abs(u).max() <= max(cfg.arm.torque_limit)


def _clang_runtime(flag: str) -> bool:
    if shutil.which("clang") is None:
        return False
    proc = subprocess.run(["clang", flag, "-x", "c", "-", "-o", os.devnull], input="int main(void){return 0;}",
                          capture_output=True, text=True)
    return proc.returncode == 0


MSAN_REASON = "needs clang with its MemorySanitizer runtime (Debian: clang, libclang-rt-14-dev)"
if not _clang_runtime("-fsanitize=memory") and os.environ.get("CI"):  # in CI: fail, do not skip
    raise RuntimeError(MSAN_REASON)


@pytest.mark.skipif(not _clang_runtime("-fsanitize=memory"), reason=MSAN_REASON)
def test_msan_no_uninitialised_reads(built):
    """Every torque written comes from initialised data, on the error paths too."""
    tmp, items = built
    rng = np.random.default_rng(7)
    flags = ("-fsanitize=memory", "-fsanitize-memory-track-origins=2", "-fno-sanitize-recover=all",
             "-fno-omit-frame-pointer")
    for label, src, cfg, real in items:
        name, n = name_and_n(src)
        exe = tmp / f"msan_{label}"
        build(["clang"], flags, src, name, n, real, exe)
        records = states(n, STATES // 4, rng, real)
        check_contract(records, run(exe, records, n, tmp), max(cfg.arm.torque_limit))


def test_sanitizers_catch_a_planted_fault(built, tmp_path):
    """The set-up can fail: a controller that reads x one past its end is reported by ASan."""
    _, items = built
    label, src, cfg, real = items[0]
    name, n = name_and_n(src)
    bad = tmp_path / name
    shutil.copytree(src, bad)
    c_file = bad / f"fjm_{name}.c"
    text = c_file.read_text()
    assert f"for (i = 0; i < {4 * n}; ++i)" in text
    c_file.write_text(text.replace(f"for (i = 0; i < {4 * n}; ++i)", f"for (i = 0; i <= {4 * n}; ++i)", 1))
    exe = tmp_path / "planted"
    build(compiler(), SANITIZERS, bad, name, n, real, exe)
    records = states(n, 10, np.random.default_rng(1), real)
    inp, out = tmp_path / "in", tmp_path / "out"
    records.tofile(inp)
    proc = subprocess.run([str(exe), str(inp), str(out)], capture_output=True, text=True,
                          env={**os.environ, **SAN_ENV}, timeout=60)
    assert proc.returncode != 0 and "heap-buffer-overflow" in proc.stderr


@pytest.mark.parametrize("flag", ["-ffast-math", "-ffinite-math-only"])
def test_fast_math_builds_are_refused(flag, tmp_path):
    """Under these flags the compiler may assume no NaN or infinity exists and drop the input
    check (gcc -O2 -ffast-math then answered a NaN state with status 0 and full torque), so the
    generated source stops such a build with an #error."""
    for cc in [compiler(), ["clang"]] if shutil.which("clang") else [compiler()]:
        src = ROOT / "generated" / "angle" / "fjm_angle.c"
        proc = subprocess.run([*cc, *STRICT_CFLAGS, "-O2", flag, "-c", str(src), "-o", str(tmp_path / "a.o")],
                              capture_output=True, text=True)
        assert proc.returncode != 0
        assert "compile without -ffast-math or -ffinite-math-only" in proc.stderr
