"""examples/follow_trajectory.c: the generated `track` controller of examples/runtime.toml in a C program.

The program computes a minimum-jerk reference in C, fills r[] and p[] through
the header's index macros, closes the loop on a flexible-joint plant of its
own and prints exact values at 13 points. Here it is generated, compiled with
the strict flags and run, and the printed values are checked against
independent computations:

- the torques against the NumPy reference (sympy chain rule, Newton-Euler with
  the payload as a body), bound to the printed r and p, within verify's
  tolerance (1e-9 of the torque scale);
- r against the minimum-jerk polynomial and its derivatives taken by NumPy;
- the plant's derivative against reference.py's mass matrix and bias (with the
  payload), to 1e-9 relative.
"""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fjm_codegen.config import schema as config
from fjm_codegen.codegen.harness import compiler
from fjm_codegen.check.reference import ReferenceController, bias, end_effector, mass_matrix
from fjm_codegen.check.verify import TOLERANCE

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "follow_trajectory.c"
CONFIG = ROOT / "examples" / "runtime.toml"
CFLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-O2")
MOVE_S = 2.0  # as in the program
#: The program's constants: the move and the payload it tells the controller about.
OFFSET = np.array([-0.3, 0.2])
PAYLOAD = (2.0, 0.6, 0.01)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("follow")
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    subprocess.run([sys.executable, "-m", "fjm_codegen", "generate", "--config", str(CONFIG), "--task", "track",
                    "--out", str(tmp / "build")], check=True, capture_output=True, env=env)
    exe = tmp / "follow_trajectory"
    build = subprocess.run([*compiler(), *CFLAGS, f"-I{tmp / 'build' / 'track'}", str(EXAMPLE),
                            str(tmp / "build" / "track" / "fjm_track.c"), "-lm", "-o", str(exe)],
                           capture_output=True, text=True)
    assert build.returncode == 0 and build.stderr == "", build.stderr
    proc = subprocess.run([str(exe)], capture_output=True, text=True, timeout=30)
    return proc


def _points(output: str):
    cfg = config.load(CONFIG)
    task = cfg.task("track")
    n, nx, n_r, n_p = cfg.arm.n, 4 * cfg.arm.n, task.n_r, task.n_p
    rows = []
    for line in output.splitlines():
        if line.startswith("POINT "):
            v = line.split()[1:]
            t = float(v[0])
            i = 1
            x = np.array(v[i:i + nx], dtype=float); i += nx
            r = np.array(v[i:i + n_r], dtype=float); i += n_r
            p = np.array(v[i:i + n_p], dtype=float); i += n_p
            status = int(v[i]); i += 1
            u = np.array(v[i:i + n], dtype=float); i += n
            dx = np.array(v[i:i + nx], dtype=float)
            rows.append((t, x, r, p, status, u, dx))
    return cfg, rows


def test_program_runs_and_tracks(run):
    assert run.returncode == 0, run.stdout + run.stderr
    cfg, rows = _points(run.stdout)
    assert len(rows) == 13 and [row[0] for row in rows] == pytest.approx(np.arange(13) * 0.25)
    assert all(row[4] == 0 for row in rows)
    checks = {line.split()[1]: (int(line.split()[2]), line.split()[3])
              for line in run.stdout.splitlines() if line.startswith("CHECK ")}
    assert checks == {"nonfinite_r": (1, "ok"), "negative_payload_mass": (5, "ok"), "positive_C1_slow": (5, "ok")}
    max_error, final_error = map(float, run.stdout.split("RESULT ")[1].split())
    # measured: 4.2e-5 m during the move, 2.1e-7 m at the end
    assert max_error < 1e-3 and final_error < 1e-5


def test_torques_match_the_reference(run):
    cfg, rows = _points(run.stdout)
    reference = ReferenceController(cfg.arm, cfg.task("track"), cfg.pinv)
    floor = 1e-3 * max(cfg.arm.torque_limit)
    errors, wrong_payload = [], []
    for t, x, r, p, _status, u, _dx in rows:
        assert list(p[4:]) == list(PAYLOAD)
        u_ref = reference.bind(r, p)(t, x)
        scale = max(np.max(np.abs(u_ref)), floor)
        errors.append(np.max(np.abs(u - u_ref)) / scale)
        p0 = p.copy()
        p0[4:] = 0.0  # the same law without the payload: the comparison must see the difference
        u_0 = reference.bind(r, p0)(t, x)
        wrong_payload.append(np.max(np.abs(u - u_0)) / scale)
    assert max(errors) <= TOLERANCE, max(errors)
    assert min(wrong_payload) > 1e-3, min(wrong_payload)


def test_reference_is_the_minimum_jerk_move(run):
    cfg, rows = _points(run.stdout)
    start = end_effector(cfg.arm, rows[0][1][:2])
    goal = start + OFFSET
    s_poly = np.polynomial.Polynomial([0, 0, 0, 10, -15, 6])  # s(tau), tau = t / T in [0, 1]
    for t, _x, r, _p, *_ in rows:
        tau = min(t / MOVE_S, 1.0)
        for j in range(2):
            d = goal[j] - start[j]
            expected = [start[j] + d * s_poly(tau), d * s_poly.deriv(1)(tau) / MOVE_S,
                        d * s_poly.deriv(2)(tau) / MOVE_S ** 2] if t < MOVE_S else [goal[j], 0.0, 0.0]
            assert r[3 * j:3 * j + 3] == pytest.approx(expected, abs=1e-12)


def test_plant_is_the_flexible_model_with_the_payload(run):
    cfg, rows = _points(run.stdout)
    arm, n = cfg.arm, cfg.arm.n
    K, J = np.asarray(arm.stiffness), np.asarray(arm.motor_inertia)
    for _t, x, _r, _p, _status, u, dx in rows:
        q, dq, qm, dqm = x[:n], x[n:2 * n], x[2 * n:3 * n], x[3 * n:]
        e = K * (qm - q)
        ddq = np.linalg.solve(mass_matrix(arm, q, PAYLOAD), e - bias(arm, q, dq, PAYLOAD))
        expected = np.concatenate([dq, ddq, dqm, (u - e) / J])
        assert np.max(np.abs(dx - expected)) <= 1e-9 * max(1.0, np.max(np.abs(expected)))


def test_the_program_in_the_doc(run, tmp_path):
    """docs/runtime_inputs.md's complete C program compiles clean, runs, and its torques match the reference."""
    import re

    doc = (ROOT / "docs" / "runtime_inputs.md").read_text()
    block = re.search(r"```c\n(/\* circle\.c:.*?)```", doc, re.S).group(1)
    src = tmp_path / "circle.c"
    src.write_text(block)
    build = next(p for p in Path(run.args[0]).parent.iterdir() if p.name == "build") / "track"
    exe = tmp_path / "circle"
    proc = subprocess.run([*compiler(), *CFLAGS, f"-I{build}", str(src), str(build / "fjm_track.c"), "-lm", "-o",
                           str(exe)], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    out = subprocess.run([str(exe)], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stdout + out.stderr
    rows = re.findall(r"^t = (\S+) s  u = +(\S+) +(\S+) N m$", out.stdout, re.M)
    assert len(rows) == 5 and "status 5 (FJM_ERR_INVALID_PARAMETER = 5), u = 0 0" in out.stdout
    cfg = config.load(CONFIG)
    reference = ReferenceController(cfg.arm, cfg.task("track"), cfg.pinv)
    x = np.array([0.4, 0.8, 0.0, 0.0, 0.4, 0.8, 0.0, 0.0])
    p = np.array([5.0, -20.0, 10.0, -100.0, 1.0, 0.6, 0.0])
    for t, u0, u1 in rows:
        t = float(t)
        r = [0.3 + 0.1 * np.cos(2 * t), -0.2 * np.sin(2 * t), -0.4 * np.cos(2 * t),
             -0.8 + 0.1 * np.sin(2 * t), 0.2 * np.cos(2 * t), -0.4 * np.sin(2 * t)]
        u_ref = reference.bind(r, p)(t, x)
        assert [float(u0), float(u1)] == pytest.approx(u_ref, abs=1e-3)  # printed to 1e-3 N m
