"""Every command on arms of 1, 2, 3 and 4 links, through the real command line.

One arm per link count (``test_x[n=1]`` ... ``test_x[n=4]``):

- n = 1: ``tests/configs/one_link.toml``, joint-angle task ``swing``;
- n = 2: ``tests/configs/light_arm.toml``, end-effector task ``ellipse``;
- n = 3: the ``three_link`` preset, end-effector task ``circle`` (redundant
  arm) and raw task ``level_tool``;
- n = 4: ``tests/configs/four_link.toml``, joint-angle task ``wave``.

Each test checks what the command produced, not only its exit code: the
controllers compile and agree with the reference, the summary line carries the
verdict, the CSV columns hold 4n state columns whose error column can be
recomputed from the states, the loop model quantises every channel, the sweep
has a verdict per point, the tuned config generates again, the float build
passes on the Cortex-M4F. A crash of the loop engine for some n (for instance
the 1-link plant whose printed C assigned a pointer to a double) fails
``test_simulate``, ``test_simulate_pid``, ``test_simulate_loop``, ``test_sweep``
and ``test_tune`` at that n: each asserts exit code 0 and parses the summary.
"""

from __future__ import annotations

import csv
import math
import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from fjm_codegen.codegen.emit import controller_stem

from fjm_codegen.config import schema as config
from fjm_codegen.codegen.harness import STRICT_CFLAGS, compiler
from fjm_codegen.sim.verdict import VERDICTS

CONFIGS = Path(__file__).resolve().parent / "configs"


@dataclass(frozen=True)
class Case:
    path: Path
    tasks: tuple[str, ...]  # the tasks run here; tasks[0] is the one of single-task commands

    @property
    def task(self) -> str:
        return self.tasks[0]


CASES = {
    1: Case(CONFIGS / "one_link.toml", ("swing",)),
    2: Case(CONFIGS / "light_arm.toml", ("ellipse",)),
    3: Case(config.preset_path("three_link"), ("circle", "level_tool")),
    4: Case(CONFIGS / "four_link.toml", ("wave",)),
}
SIZES = sorted(CASES)
by_n = pytest.mark.parametrize("n", SIZES, ids=lambda n: f"n={n}")

#: The task references, written out again here (not read from the configs) to check the CSV's error column.
Q_D = {
    "swing": lambda t: [0.5 * np.sin(t)],
    "wave": lambda t: [0.3 * np.sin(t), 0.2 * np.sin(t), 0.1 * np.sin(t), 0.1 * np.cos(t) - 0.1],
}
P_D = {
    "ellipse": lambda t: (0.15 * np.sin(t), -0.5 - 0.1 * np.cos(t)),
    "circle": lambda t: (0.4 + 0.15 * np.cos(t), -0.6 + 0.15 * np.sin(t)),
}

SUMMARY = re.compile(r"^(?P<task>\w+) (?P<label>.+?) backend=c: (?P<verdict>\w+)[;( ]")

#: A sampled loop with a one-sample delay, 20-bit encoders on both sides and rates from backward differences.
LOOP_TABLE = """
[loop.mcu]
rate = 10000
delay = 1
link_encoder_bits = 20
motor_encoder_bits = 20
velocity = "estimated"
"""
LOOP_LSB = 2 * math.pi / 2 ** 20


def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "fjm_codegen", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd)


def ok(proc) -> str:
    """The stdout of a run that must succeed; the stderr is shown when it did not."""
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stderr}"
    assert "Traceback" not in proc.stderr, proc.stderr
    return proc.stdout


def summary(stdout: str) -> re.Match:
    line = stdout.splitlines()[0]
    match = SUMMARY.match(line)
    assert match, f"not a summary line: {line!r}"
    assert match["verdict"] in VERDICTS, line
    return match


def read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], np.array(rows[1:], dtype=float)


def state_columns(n: int) -> list[str]:
    return [f"{side}_{i}" for side in ("q_link", "dq_link", "q_motor", "dq_motor") for i in range(1, n + 1)]


def expected_error(task: str, n: int, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The task error norm recomputed from the states (x: the 4n state columns)."""
    q, dq = x[:, :n], x[:, n:2 * n]
    if task in Q_D:
        return np.linalg.norm(q - np.array(Q_D[task](t)).T, axis=1)
    if task in P_D:
        arm = config.load(CASES[n].path).arm
        theta = np.cumsum(q, axis=1)
        px = np.sin(theta) @ np.array(arm.length)
        py = -np.cos(theta) @ np.array(arm.length)
        xd, yd = P_D[task](t)
        return np.hypot(px - xd, py - yd)
    assert task == "level_tool"  # A q' = c with A = [[1, 1, 1], [1, 0, 0]]
    r1 = dq.sum(axis=1) + 4 * (q.sum(axis=1) - np.pi / 2)
    r2 = dq[:, 0] - (np.cos(t) - 4 * (q[:, 0] - np.sin(t)))
    return np.hypot(r1, r2)


def task_flags(n: int, tasks=None) -> list[str]:
    return [a for name in (tasks or CASES[n].tasks) for a in ("--task", name)]


def cross_tools_or_skip():
    """As in test_target.py: under CI a missing cross tool is a failure, elsewhere a skip."""
    from fjm_codegen.target.toolchain import missing_tools

    missing = missing_tools()
    if missing:
        reason = (f"needs {', '.join(missing)} "
                  "(Debian: gcc-arm-none-eabi, libnewlib-arm-none-eabi, qemu-system-arm)")
        if os.environ.get("CI"):
            pytest.fail(reason)
        pytest.skip(reason)


# ---------------------------------------------------------------- generate, verify


_GENERATED: dict = {}


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """``generated(n, real)``: the directory ``generate`` wrote for arm n (run once per n and real)."""
    def build(n: int, real: str):
        if (n, real) not in _GENERATED:
            out = tmp_path_factory.mktemp(f"gen{n}{real}") / "out"
            proc = run_cli("generate", "--config", CASES[n].path, "--real", real, "--out", out, *task_flags(n))
            _GENERATED[n, real] = out, proc
        out, proc = _GENERATED[n, real]
        return out, ok(proc)
    return build


@by_n
@pytest.mark.parametrize("real", ["double", "float"])
def test_generate(n, real, generated, tmp_path):
    out, stdout = generated(n, real)
    for name in CASES[n].tasks:
        stem = controller_stem(name, real)  # float builds carry their own suffix
        assert f"fjm_{stem}.[ch]" in stdout and f", {real})" in stdout, stdout
        header = (out / name / f"fjm_{stem}.h").read_text()
        assert f"#define FJM_{stem.upper()}_N_LINKS {n}\n" in header
        assert f"#define FJM_{stem.upper()}_N_STATE {4 * n}\n" in header
        assert f"int fjm_{stem}_control({real} t" in header
        src = out / name / f"fjm_{stem}.c"
        proc = subprocess.run([*compiler(), *STRICT_CFLAGS, "-O2", "-c", str(src), "-o", str(tmp_path / "x.o")],
                              capture_output=True, text=True)
        assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    check = ok(run_cli("generate", "--config", CASES[n].path, "--real", real, "--out", out, "--check",
                       *task_flags(n)))
    assert "up to date" in check


@by_n
def test_verify(n, generated):
    out, _ = generated(n, "double")
    stdout = ok(run_cli("verify", "--config", CASES[n].path, "--dir", out, "--samples", 500, *task_flags(n)))
    lines = stdout.splitlines()
    assert len(lines) == len(CASES[n].tasks), stdout
    for name, line in zip(CASES[n].tasks, lines):
        m = re.match(rf"PASS {name} +states=500 .*max_rel_err=(\S+) .*tol (\S+)\)$", line)
        assert m, line
        assert float(m[1]) <= float(m[2]) <= 1e-9, line


@by_n
def test_verify_float(n, generated):
    out, _ = generated(n, "float")
    stdout = ok(run_cli("verify", "--config", CASES[n].path, "--dir", out, "--samples", 200, *task_flags(n)))
    lines = stdout.splitlines()
    assert len(lines) == len(CASES[n].tasks), stdout
    for name, line in zip(CASES[n].tasks, lines):
        m = re.match(rf"PASS {name} +float states=200 max_rel_err=\S+ budget_used=(\S+) ", line)
        assert m and float(m[1]) <= 1.0, line


# ---------------------------------------------------------------- simulate


@by_n
def test_simulate(n, tmp_path):
    """The U-K law with the configured gains tracks every task: verdict ok, documented CSV, error recomputed."""
    horizon = 2.0
    for name in CASES[n].tasks:
        csv_path = tmp_path / f"{name}.csv"
        stdout = ok(run_cli("simulate", "--config", CASES[n].path, "--task", name, "--horizon", horizon,
                            "--out", csv_path))
        m = summary(stdout)
        assert m["task"] == name and m["label"] == "uk (continuous)", stdout
        assert m["verdict"] == "ok", stdout
        columns, data = read_csv(csv_path)
        extra = ["ex", "ey"] if name in P_D else []
        assert columns == ["t", *state_columns(n), *[f"u_{i}" for i in range(1, n + 1)], "error", *extra]
        assert data.shape == (2001, len(columns)) and np.all(np.isfinite(data))
        t, x = data[:, 0], data[:, 1:1 + 4 * n]
        assert t[0] == 0 and abs(t[-1] - horizon) < 1e-9
        assert np.all(x[0] == 0)  # from rest, hanging down
        err = data[:, columns.index("error")]
        np.testing.assert_allclose(err, expected_error(name, n, t, x), rtol=1e-6, atol=1e-9)
        assert err[-1] < 0.05 * err.max() or err[-1] < 1e-3
        u = data[:, 1 + 4 * n:1 + 5 * n]
        assert np.all(np.abs(u) <= np.asarray(config.load(CASES[n].path).arm.torque_limit))


@by_n
def test_simulate_pid(n, tmp_path):
    """The PID baseline runs for every n (the paper's gains, padded: they are not configurable, so on these
    lighter arms the torque may sit at the limit); it must not diverge. A raw task has no PID."""
    for name in CASES[n].tasks:
        proc = run_cli("simulate", "--config", CASES[n].path, "--task", name, "--controller", "pid",
                       "--rate", 10_000, "--horizon", 1, "--out", tmp_path / f"{name}.csv")
        if config.load(CASES[n].path).task(name).kind == "raw":
            assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
            assert proc.stderr.count("\n") == 1 and "PID baseline" in proc.stderr, proc.stderr
            continue
        m = summary(ok(proc))
        assert m["label"] == "pid-motor (10 kHz)" and m["verdict"] != "diverged", proc.stdout
        columns, data = read_csv(tmp_path / f"{name}.csv")
        assert columns[1:1 + 4 * n] == state_columns(n) and data.shape[0] == 10_001
        assert np.all(np.isfinite(data))


@by_n
def test_simulate_loop(n, tmp_path):
    """``--loop``: one-sample delay, 20-bit encoders, estimated rates; every channel is measured and quantised.

    The verdict is not required to be ok: a one-sample delay with estimated rates is
    beyond what the configured fast gains of every arm tolerate (the 3-link circle is lost).
    """
    cfg_path = tmp_path / "with_loop.toml"
    cfg_path.write_text(CASES[n].path.read_text(encoding="utf-8") + LOOP_TABLE, encoding="utf-8")
    name = CASES[n].task
    stdout = ok(run_cli("simulate", "--config", cfg_path, "--task", name, "--loop", "mcu", "--horizon", 1,
                        "--out", tmp_path / "run.csv"))
    m = summary(stdout)
    assert m["label"] == "uk-loop (loop mcu)" and m["verdict"] != "diverged", stdout
    columns, data = read_csv(tmp_path / "run.csv")
    meas = [f"meas_q_{side}_{i}" for side in ("link", "motor") for i in range(1, n + 1)]
    assert columns[1:1 + 4 * n] == state_columns(n) and columns[-2 * n:] == meas
    assert data.shape[0] == 10_001 and np.all(np.isfinite(data))
    for side in ("link", "motor"):
        for i in range(1, n + 1):
            true = data[:, columns.index(f"q_{side}_{i}")]
            measured = data[:, columns.index(f"meas_q_{side}_{i}")]
            steps = measured / LOOP_LSB
            np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)  # on the encoder's grid
            assert np.max(np.abs(measured - true)) <= LOOP_LSB / 2 * (1 + 1e-9)  # this channel, this sample
    assert np.any(data[:, columns.index(f"meas_q_motor_{n}")] != 0)  # the last channel moves too


# ---------------------------------------------------------------- sweep, tune


@by_n
def test_sweep(n, tmp_path):
    """A 2 x 2 grid around the configured gains (k = 5, C1 = -20): one row per point with a verdict."""
    name = CASES[n].task
    out = tmp_path / "sweep.csv"
    stdout = ok(run_cli("sweep", "--config", CASES[n].path, "--task", name, "--k", "5,6", "--c1", "-30,-20",
                        "--horizon", 2, "--quiet", "--out", out))
    assert re.search(r": 4 runs of 2 s ", stdout), stdout
    with open(out, newline="") as f:
        reader = csv.DictReader(f)
        columns, rows = reader.fieldnames, list(reader)
    assert columns[:2] == ["k", "c1"] and columns[-1] == "verdict" and "error" in columns
    assert sorted((float(r["k"]), float(r["c1"])) for r in rows) == [(5, -30), (5, -20), (6, -30), (6, -20)]
    assert all(r["verdict"] in VERDICTS for r in rows)
    configured = next(r for r in rows if float(r["k"]) == 5 and float(r["c1"]) == -20)
    assert configured["verdict"] == "ok", configured  # as simulate judges the configured gains
    assert float(configured["error"]) < 0.05


_TUNED: dict = {}

#: horizon of the tune runs; the 3-link circle needs 2 s to come close to its path from rest.
TUNE_HORIZON = {1: 1, 2: 1, 3: 2, 4: 1}


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    """``tuned(n)``: (config written, stdout) of one short tune run per n."""
    def run(n: int):
        if n not in _TUNED:
            out = tmp_path_factory.mktemp(f"tune{n}") / "tuned.toml"
            proc = run_cli("tune", "--config", CASES[n].path, "--task", CASES[n].task,
                           "--horizon", TUNE_HORIZON[n], "--grid", 3, "--max-evaluations", 10, "--out", out)
            _TUNED[n] = out, proc
        out, proc = _TUNED[n]
        return out, ok(proc)
    return run


@by_n
def test_tune(n, tuned, tmp_path):
    """tune writes a config whose only change is the task's slow gains, and it generates again."""
    out, stdout = tuned(n)
    name = CASES[n].task
    best = re.search(r"tuned: (\w+); k=(\S+) C1=(\S+) .*stability:? (\S+)", stdout, re.M)
    assert best and best[1] == "ok" and "INFEASIBLE" not in best[0], stdout
    best = [best[0], best[2], best[3], best[4]]
    # the redundant 3-link arm is judged by its verdict, not by the frozen-time linearisation
    assert best[3] == "not" if n == 3 else float(best[3]) < 0, stdout  # "stability: not linearised"
    before, after = config.load(CASES[n].path), config.load(out)
    assert after.arm == before.arm and set(after.tasks) == set(before.tasks)
    slow = after.task(name).slow
    # the summary prints 4 significant digits
    assert slow.k == pytest.approx(float(best[1]), rel=1e-3) and slow.C1 == pytest.approx(float(best[2]), rel=1e-3)
    if "no feasible gains in the box beat the configured ones" in stdout:
        assert (slow.k, slow.C1) == (before.task(name).slow.k, before.task(name).slow.C1), stdout
    assert after.task(name).fast == before.task(name).fast
    for other in before.tasks:
        if other != name:
            assert after.task(other) == before.task(other)
    gen = tmp_path / "gen"
    ok(run_cli("generate", "--config", out, "--task", name, "--out", gen))
    header = (gen / name / f"fjm_{name}.h").read_text()
    assert f"#define FJM_{name.upper()}_N_LINKS {n}\n" in header


@by_n
def test_tune_accepts_configured_gains(n, tuned):
    """The configured gains, which simulate and sweep judge ok, are feasible for the tuner too."""
    _, stdout = tuned(n)
    line = next(ln for ln in stdout.splitlines() if ln.lstrip().startswith("configured:"))
    assert "INFEASIBLE" not in line, line


# ---------------------------------------------------------------- target


@by_n
def test_target(n):
    """The float32 build for the Cortex-M4F runs under QEMU and agrees with the reference within its budget."""
    cross_tools_or_skip()
    stdout = ok(run_cli("target", "run", "--config", CASES[n].path, "--real", "float", "--states", 8,
                        "--reps", 2, *task_flags(n)))
    lines = stdout.splitlines()
    assert len(lines) == len(CASES[n].tasks), stdout
    for name, line in zip(CASES[n].tasks, lines):
        m = re.match(rf"PASS {name} +float +states=8 .*budget_used=(\S+) .*instructions mean=(\d+)", line)
        assert m and float(m[1]) <= 1.0 and int(m[2]) > 0, line


# ---------------------------------------------------------------- report, compare-fast-laws


@by_n
def test_report(n, tmp_path):
    proc = run_cli("report", "--config", CASES[n].path, "--out", tmp_path / "report", "--horizon", 1)
    ok(proc)
    text = (tmp_path / "report" / "report.md").read_text()
    assert all(f"### Task {name} (" in text for name in CASES[n].tasks), text[:2000]
    assert (tmp_path / "report" / "report.md").is_file() and (tmp_path / "report" / "metrics.csv").is_file()


@by_n
def test_compare_fast_laws(n, tmp_path):
    proc = run_cli("compare-fast-laws", "--config", CASES[n].path, "--out", tmp_path / "cmp",
                   "--monte-carlo", 1, "--uncertainty", 0.01, "--horizon", 1, "--no-target")
    ok(proc)
    assert (tmp_path / "cmp" / "fast_law_comparison.md").is_file()
