"""Run-time references, payloads and the switch event on the one loop engine.

The reference checks run the ``track`` task of ``examples/runtime.toml`` (the
paper's arm and gains, its reference ``px, py`` given at run time) on the
paper's own ellipse ``px = 0.3 sin t, py = -0.6 cos t`` and compare with the
paper preset's ``ellipse`` task, whose law has the same reference built in.
The payload checks compare the plant that carries a payload with the arm
whose last link has it merged in (:func:`fjm_codegen.model.planar.combined_last_link`,
the parallel-axis theorem: an independent formula).
"""
import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fjm_codegen.config import schema as config
from fjm_codegen.check import reference
from fjm_codegen.sim import signals
from fjm_codegen.cli.main import main
from fjm_codegen.model.planar import combined_last_link
from fjm_codegen.model.plant import UNCERTAIN, plant_function
from fjm_codegen.sim.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]
RUNTIME = ROOT / "examples" / "runtime.toml"


def ellipse(t):
    """The paper's ellipse as r = [px, px', px'', py, py', py'']."""
    return [0.3 * np.sin(t), 0.3 * np.cos(t), -0.3 * np.sin(t), -0.6 * np.cos(t), 0.6 * np.sin(t), 0.6 * np.cos(t)]


@pytest.fixture(scope="module")
def paper():
    return config.load()


@pytest.fixture(scope="module")
def rt():
    return config.load(RUNTIME)


@pytest.fixture(scope="module")
def sig():
    return signals.from_function(("px", "py"), ellipse)


def still(x, y):
    """A reference that stands at (x, y): the closed loop is then time-invariant."""
    return signals.from_function(("px", "py"), lambda t: [x, 0.0, 0.0, y, 0.0, 0.0])


def cli(*args):
    return subprocess.run([sys.executable, "-m", "fjm_codegen", *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT)


def write_ellipse_csv(path: Path, t_end: float = 1.2, step: float = 1e-3) -> Path:
    t = np.arange(0.0, t_end + step / 2, step)
    cols = np.column_stack([t, *np.array([ellipse(tk) for tk in t]).T])
    np.savetxt(path, cols, fmt="%.17g", delimiter=",", header="t,px,px_dot,px_ddot,py,py_dot,py_ddot", comments="")
    return path


# ---------------------------------------------------------------- the reference


def test_sampled_track_on_the_ellipse_is_the_ellipse_task(paper, rt, sig):
    """Sampled at 10 kHz the table has one row per sample, so the law sees the reference's own values:
    only rounding differs (sin t evaluated by NumPy instead of inside the law). 1e-9 rad / 1e-12 m."""
    a = simulate(paper, "ellipse", rate=10000.0, horizon=1.0)
    b = simulate(rt, "track", rate=10000.0, horizon=1.0, reference=sig)
    assert len(a.t) == len(b.t) == 10001
    assert np.max(np.abs(a.q_link - b.q_link)) < 1e-9
    assert np.max(np.abs(a.error - b.error)) < 1e-12
    assert b.verdict == a.verdict


def test_stateful_controller_gets_the_reference_when_its_torque_acts(paper, rt, sig):
    """Through a loop with one sample of delay the stateful controller predicts one period ahead and
    evaluates its law at t + T; the input task must be given r(t + T) to match (a wrong lookup time
    would differ by the reference's change over 0.1 ms, about 6e-5 m)."""
    loop = dataclasses.replace(rt.loop("ideal"), delay=1, name="delayed")
    a = simulate(paper, "ellipse", loop=loop, horizon=0.5)
    b = simulate(rt, "track", loop=loop, horizon=0.5, reference=sig)
    assert np.max(np.abs(a.q_link - b.q_link)) < 1e-9
    assert np.max(np.abs(a.error - b.error)) < 1e-12


def test_continuous_track_on_the_ellipse_is_the_ellipse_task(paper, rt, sig):
    """Continuous (LSODA) the reference is interpolated linearly between rows 1e-4 s apart; the kinks
    between rows limit the integrator, not the interpolation error (below 1e-9): measured 6e-8 rad and
    2e-8 m over 1 s at the default tolerances, checked at 5e-7 rad and 2e-7 m."""
    a = simulate(paper, "ellipse", horizon=1.0)
    b = simulate(rt, "track", horizon=1.0, reference=sig)
    assert np.array_equal(a.t, b.t)
    assert np.max(np.abs(a.q_link - b.q_link)) < 5e-7
    assert np.max(np.abs(a.error - b.error)) < 2e-7


def test_task_error_compares_with_the_reference(rt, sig):
    """The error of an input task is |p(q) - (px, py)|, here recomputed in NumPy (independent kinematics)."""
    r = simulate(rt, "track", rate=2000.0, horizon=0.5, reference=sig, output_dt=0.01)
    p = np.array([reference.end_effector(rt.arm, q) for q in r.q_link])
    want = p - np.array([[ellipse(t)[0], ellipse(t)[3]] for t in r.t])
    assert np.max(np.abs(r.task_error - want)) < 1e-12
    assert np.allclose(r.error, np.linalg.norm(want, axis=1), rtol=0, atol=1e-12)


def test_csv_replay_through_the_cli(paper, tmp_path):
    """A CSV with the values and both derivatives at 1 kHz, replayed at 10 kHz: cubic Hermite splines
    between the file's rows (error below 1e-10 for the ellipse), so the run is the ellipse task's
    within 1e-8 rad."""
    csv = write_ellipse_csv(tmp_path / "ellipse.csv")
    out = tmp_path / "run.csv"
    proc = cli("simulate", "--config", RUNTIME, "--task", "track", "--rate", 10000, "--horizon", 1.0,
               "--reference", csv, "--out", out)
    assert proc.returncode == 0, proc.stderr
    assert "track uk (10 kHz) backend=c: " in proc.stdout
    got = np.genfromtxt(out, delimiter=",", names=True)
    want = simulate(paper, "ellipse", rate=10000.0, horizon=1.0)
    assert np.array_equal(got["t"], want.t)
    assert np.max(np.abs(got["q_link_1"] - want.q_link[:, 0])) < 1e-8
    assert np.max(np.abs(got["q_link_2"] - want.q_link[:, 1])) < 1e-8
    assert np.max(np.abs(got["error"] - want.error)) < 1e-9
    # the reference the run followed, one column per slot of r: the ellipse and its derivatives (checked at 1e-8;
    # the file's Hermite splines between 1 kHz rows)
    t = got["t"]
    for column, exact in [("r_px", 0.3 * np.sin(t)), ("r_px_dot", 0.3 * np.cos(t)), ("r_px_ddot", -0.3 * np.sin(t)),
                          ("r_py", -0.6 * np.cos(t)), ("r_py_dot", 0.6 * np.sin(t)), ("r_py_ddot", 0.6 * np.cos(t))]:
        assert np.max(np.abs(got[column] - exact)) < 1e-8, column


def test_a_task_with_inputs_needs_a_reference(rt, paper, sig):
    with pytest.raises(ValueError, match="takes its reference at run time"):
        simulate(rt, "track", rate=1000.0, horizon=0.1)
    with pytest.raises(ValueError, match="no run-time inputs"):
        simulate(paper, "ellipse", rate=1000.0, horizon=0.1, reference=sig)
    with pytest.raises(ValueError, match="a1, a2"):
        simulate(rt, "joints", rate=1000.0, horizon=0.1, reference=sig)


# ---------------------------------------------------------------- the payload


def test_plant_payload_is_the_merged_last_link():
    """plant_function(arm, payload=True) at (M, C, I) against plant_function(combined_last_link(...))."""
    arm = config.load().arm
    f_load, rng = plant_function(arm, payload=True), np.random.default_rng(3)
    ones = np.ones(len(UNCERTAIN) * arm.n)
    for load in [(2.0, 0.6, 0.0), (0.7, 0.25, 0.04), (5.0, -0.1, 0.3)]:
        f_merged = plant_function(combined_last_link(arm, *load))
        for _ in range(5):
            x, u = rng.normal(size=4 * arm.n), rng.normal(scale=50.0, size=arm.n)
            a = np.array(f_load(x, u, ones, load)).ravel()
            b = np.array(f_merged(x, u, ones)).ravel()
            assert np.allclose(a, b, rtol=1e-10, atol=1e-8), load


def test_zero_payload_is_no_payload(rt, sig):
    """The plant with a payload input at zero is the arm (rounding only: 1e-10 rad)."""
    a = simulate(rt, "track", rate=10000.0, horizon=0.5, reference=sig)
    b = simulate(rt, "track", rate=10000.0, horizon=0.5, reference=sig, payload=(0.0, 0.0, 0.0))
    assert np.max(np.abs(a.x - b.x)) < 1e-10
    assert b.info["payload"]["told"]


def test_payload_run_is_a_run_on_the_merged_arm(rt, sig):
    """Carrying (M, C, I) from the start, controller not told, is the plant ``combined_last_link`` with the
    same controller (1e-9 rad over 0.5 s); the payload moves the arm measurably (> 1e-4 m of error)."""
    load = (2.0, 0.6, 0.05)
    a = simulate(rt, "track", rate=10000.0, horizon=0.5, reference=sig, payload=load, payload_told=False)
    b = simulate(rt, "track", rate=10000.0, horizon=0.5, reference=sig, plant=combined_last_link(rt.arm, *load))
    c = simulate(rt, "track", rate=10000.0, horizon=0.5, reference=sig)
    assert not a.info["payload"]["told"]
    assert np.max(np.abs(a.x[:, :4] - b.x[:, :4])) < 1e-9
    assert np.max(np.abs(a.error - c.error)) > 1e-4


def test_a_told_controller_keeps_the_error_small(rt):
    """Told through p[], the law re-derived with the payload holds a point as well as without it; not
    told, it does not. ``carry`` at (0.4, -0.6), 10 kHz, 2 kg at 0.6 m from the start; error over 1.5-2 s
    (measured 5.3e-4 m told, 5.3e-4 m without payload, 4.9e-2 m not told)."""
    ref = still(0.4, -0.6)
    runs = {k: simulate(rt, "carry", rate=10000.0, horizon=2.0, reference=ref, output_dt=1e-3, **kw)
            for k, kw in dict(none={}, told=dict(payload=(2.0, 0.6, 0.0)),
                              untold=dict(payload=(2.0, 0.6, 0.0), payload_told=False)).items()}
    steady = {k: float(np.max(r.error[r.t >= 1.5])) for k, r in runs.items()}
    assert steady["told"] < 2 * steady["none"]
    assert steady["untold"] > 10 * steady["none"]


# ---------------------------------------------------------------- the switch event


def test_switch_picks_up_the_payload_and_tells_the_controller(rt):
    """``carry`` holding still at (0.4, -0.6): the loop is time-invariant, so from the pick-up at t_s on the
    run is a run that starts at the state of t_s with the payload (and p[]) from the start; before
    t_s it is the run without payload. The two pieces are separate runs: 1e-10 rad."""
    ref, load, t_s = still(0.4, -0.6), (2.0, 0.6, 0.0), 0.3
    whole = simulate(rt, "carry", rate=10000.0, horizon=0.6, reference=ref, payload=load, payload_at=t_s)
    before = simulate(rt, "carry", rate=10000.0, horizon=0.6, reference=ref)
    k = int(round(t_s * 10000))
    assert whole.t[k] == pytest.approx(t_s)
    assert np.max(np.abs(whole.x[:k + 1] - before.x[:k + 1])) < 1e-10
    after = simulate(rt, "carry", rate=10000.0, horizon=0.3, reference=ref, payload=load, x0=whole.x[k])
    assert np.max(np.abs(whole.x[k:] - after.x)) < 1e-10
    assert np.max(np.abs(whole.x[-1] - before.x[-1])) > 1e-5  # the payload did something
    untold = simulate(rt, "carry", rate=10000.0, horizon=0.6, reference=ref, payload=load, payload_at=t_s,
                      payload_told=False)
    assert np.max(np.abs(untold.x[k + 10:] - whole.x[k + 10:])) > 1e-6  # and telling the controller too


def test_continuous_switch_runs_on_the_output_grid(rt):
    """Continuous with a pick-up between output rows: two LSODA segments, the rows those of the one output
    grid; before the pick-up it is the run without payload, after it the run from the state there with
    the payload (time-invariant loop) within the integrator's tolerance (rtol 1e-8): checked at 1e-6 rad."""
    ref, load, t_s = still(0.4, -0.6), (2.0, 0.6, 0.0), 0.3
    c = simulate(rt, "carry", horizon=0.6, reference=ref, payload=load, payload_at=t_s + 5e-4)
    assert np.allclose(c.t, np.linspace(0.0, 0.6, 601), rtol=0, atol=1e-12)
    before = simulate(rt, "carry", horizon=0.6, reference=ref)
    k = 300
    assert np.max(np.abs(c.q_link[:k + 1] - before.q_link[:k + 1])) < 1e-6
    assert np.max(np.abs(c.q_link[-1] - before.q_link[-1])) > 1e-5
    after = simulate(rt, "carry", horizon=0.3, reference=ref, payload=load, x0=c.x[k + 1], rtol=1e-10,
                     atol=1e-12, output_dt=1e-3)
    # after starts at row k + 1 (t = 0.301); c switched 0.5 ms before: compare from 0.35 s on, 1e-4 rad
    assert np.max(np.abs(c.q_link[k + 50:] - after.q_link[49:300])) < 1e-4


def test_switch_api_on_the_engine():
    """Engine.run with a Switch of theta alone: before it the run is the unswitched one, bit for bit."""
    from fjm_codegen.sim.loop import Switch
    from fjm_codegen.design.closed_loop import closed_loop
    from fjm_codegen.sim.scenario import Scenario

    cl = closed_loop(Scenario.of(config.load(), "ellipse", horizon=0.4, rate=5000.0))
    theta = np.ones(cl.n_theta)
    heavier = theta.copy()
    heavier[cl.build.n - 1] = 1.5  # the last link's mass
    plain = cl.engine.run(np.zeros(8), horizon=0.4, p=cl.gains, rate=5000.0)
    switched = cl.engine.run(np.zeros(8), horizon=0.4, p=cl.gains, rate=5000.0,
                             switch=Switch(at=0.2, theta=tuple(heavier)))
    k = 1000
    assert np.array_equal(plain["y"][:k + 1], switched["y"][:k + 1])
    assert np.max(np.abs(plain["y"][-1] - switched["y"][-1])) > 1e-6


# ---------------------------------------------------------------- bad input


@pytest.mark.parametrize("edit, column", [
    (lambda h, rows: (h.replace("py,", "qy,"), rows), "'py'"),
    (lambda h, rows: (h, rows[:3] + [rows[2]] + rows[4:]), "'t'"),
    (lambda h, rows: (h, rows[:2] + [rows[2].replace(rows[2].split(",")[1], "nan", 1)] + rows[3:]), "'px'"),
])
def test_bad_reference_csv_exits_2_naming_the_column(tmp_path, edit, column):
    lines = write_ellipse_csv(tmp_path / "good.csv", t_end=0.05).read_text().splitlines()
    header, rows = edit(lines[0], lines[1:])
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join([header, *rows]) + "\n")
    proc = cli("simulate", "--config", RUNTIME, "--task", "track", "--rate", 1000, "--horizon", 0.1,
               "--reference", bad)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert lines[0].startswith("fjm-codegen: error: --reference: ") and column in lines[0]


@pytest.mark.parametrize("args, words", [
    (["--task", "track"], "--reference: task 'track' takes its reference at run time"),
    (["--config", str(ROOT / "fjm_codegen" / "config" / "presets" / "paper.toml"), "--task", "ellipse", "--reference", "{csv}"],
     "--reference: task 'ellipse' has no run-time inputs"),
    (["--task", "track", "--reference", "{csv}", "--payload", "2,0.6"], "--payload: expected M,C,I"),
    (["--task", "track", "--reference", "{csv}", "--payload", "2,x,0"], "--payload: expected three numbers"),
    (["--task", "track", "--reference", "{csv}", "--payload=-2,0.6,0"], "--payload: payload mass must be >= 0"),
    (["--task", "track", "--reference", "{csv}", "--payload", "2,0.6,-1"], "payload inertia must be >= 0"),
    (["--task", "track", "--reference", "{csv}", "--payload", "2,inf,0"], "payload centre must be finite"),
    (["--task", "track", "--reference", "{csv}", "--payload-at", "1"], "--payload-at: needs --payload"),
    (["--task", "track", "--reference", "{csv}", "--payload", "2,0.6,0", "--payload-at", "-1"],
     "--payload-at: must be a time >= 0"),
    (["--task", "track", "--reference", "{csv}", "--payload-untold"], "--payload-untold: needs --payload"),
    (["--task", "track", "--reference", "{csv}", "--controller", "pid"], "--controller: the PID baseline"),
    (["--task", "track", "--reference", "{csv}", "--backend", "numpy"], "--reference: runs on the compiled loop"),
])
def test_bad_runtime_arguments_exit_2(tmp_path, capsys, args, words):
    csv = write_ellipse_csv(tmp_path / "e.csv", t_end=0.05)
    given = [a.replace("{csv}", str(csv)) for a in args]
    where = [] if "--config" in given else ["--config", str(RUNTIME)]
    code = main(["simulate", *where, "--rate", "1000", "--horizon", "0.05", *given])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and words in err[0], err


def test_payload_on_a_task_that_cannot_be_told_is_a_note(capsys):
    code = main(["simulate", "--task", "ellipse", "--rate", "1000", "--horizon", "0.05", "--payload", "1,0.6,0"])
    out = capsys.readouterr()
    assert code == 0
    assert "note: task 'ellipse' has no run-time payload" in out.err
    assert "controller not told" in out.out


def test_a_short_reference_file_is_a_note(tmp_path, capsys):
    csv = write_ellipse_csv(tmp_path / "e.csv", t_end=0.05)
    code = main(["simulate", "--config", str(RUNTIME), "--task", "track", "--rate", "1000", "--horizon", "0.1",
                 "--reference", str(csv)])
    assert code == 0
    assert "outside the file the reference holds its end value" in capsys.readouterr().err
