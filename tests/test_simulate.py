"""Closed-loop simulation: compiled C against the NumPy reference, modes, PID, CLI."""
import subprocess
import sys

import numpy as np
import pytest

from fjm_codegen.codegen import emit
from fjm_codegen.law import uk as law
from fjm_codegen.model import planar as model
from fjm_codegen.sim.simulate import numpy_plant, simulate


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "fjm_codegen", *args], capture_output=True, text=True)


# ---------------------------------------------------------------- C against NumPy


@pytest.mark.parametrize("task, controller", [("angle", "uk"), ("velocity", "pid"), ("ellipse", "uk")])
def test_continuous_c_and_numpy_agree(paper, task, controller):
    # Both integrate with LSODA at rtol 1e-8, atol 1e-10: the trajectories may differ by the
    # integration error only. Tolerances: 1e-5 on angles (rad) and 1e-3 relative on rates.
    horizon = 0.2 if task == "ellipse" else 0.3
    c = simulate(paper, task, controller, horizon=horizon)
    ref = simulate(paper, task, controller, horizon=horizon, backend="numpy")
    assert not c.diverged and not ref.diverged
    np.testing.assert_allclose(c.t, ref.t)
    n = paper.arm.n
    angles = np.r_[0:n, 2 * n:3 * n]
    assert np.max(np.abs(c.x[:, angles] - ref.x[:, angles])) < 1e-5
    rates = np.r_[n:2 * n, 3 * n:4 * n]
    assert np.max(np.abs(c.x[:, rates] - ref.x[:, rates])) < 1e-3 * np.max(np.abs(ref.x[:, rates]))
    assert np.max(np.abs(c.error - ref.error)) < 1e-5


@pytest.mark.parametrize("controller", ["uk", "pid"])
def test_sampled_c_and_numpy_agree(paper, controller):
    # C: RK4 with two 50 us steps per sample; NumPy: DOP853 at rtol 1e-10 per sample.
    # The ellipse starts at the singular stretched arm and saturates: a hard case.
    c = simulate(paper, "ellipse", controller, rate=10_000, horizon=0.04)
    ref = simulate(paper, "ellipse", controller, rate=10_000, horizon=0.04, backend="numpy")
    assert c.substeps == 2
    assert c.x.shape == ref.x.shape == (401, 8)
    np.testing.assert_allclose(c.x, ref.x, rtol=0, atol=1e-5 * np.max(np.abs(ref.x)))
    np.testing.assert_allclose(c.u, ref.u, rtol=0, atol=1e-5 * max(paper.arm.torque_limit))


def test_three_link_raw_task_c_and_numpy_agree(three_link):
    # a 3-link arm and a raw constraint: nothing in the closed loop is specific to two links
    c = simulate(three_link, "level_tool", "uk", horizon=0.1)
    ref = simulate(three_link, "level_tool", "uk", horizon=0.1, backend="numpy")
    assert c.x.shape == ref.x.shape == (101, 12) and c.columns()[-1] == "error"
    assert np.max(np.abs(c.x - ref.x)) < 1e-6 * np.max(np.abs(ref.x))
    assert np.max(np.abs(c.error - ref.error)) < 1e-7


def test_numpy_plant_matches_casadi_plant(paper, rng):
    from fjm_codegen.model.plant import plant_rhs

    f = plant_rhs(model.derive(paper.arm))
    for _ in range(20):
        x, u = rng.normal(0, 1, 8), rng.normal(0, 100, 2)
        np.testing.assert_allclose(np.array(f(x, u)).ravel(), numpy_plant(paper.arm, x, u), rtol=1e-10, atol=1e-9)


# ---------------------------------------------------------------- modes


def test_sampled_data_converges_to_continuous(paper):
    horizon = 1.5
    cont = simulate(paper, "ellipse", "uk", horizon=horizon, output_dt=1e-3, rtol=1e-10, atol=1e-12)
    gaps = []
    for rate in (5_000, 10_000, 20_000, 40_000):
        r = simulate(paper, "ellipse", "uk", rate=rate, horizon=horizon, output_dt=1e-3)
        np.testing.assert_allclose(r.t, cont.t, atol=1e-12)
        gaps.append(np.max(np.abs(r.q_link - cont.q_link)))
    assert all(b < a for a, b in zip(gaps, gaps[1:])), gaps
    assert gaps[-1] < 1e-3 and gaps[-1] < gaps[0] / 4, gaps  # the zero-order hold error is O(1/rate)


def test_substeps_change_little(paper):
    a = simulate(paper, "ellipse", "uk", rate=10_000, horizon=1.0)
    b = simulate(paper, "ellipse", "uk", rate=10_000, horizon=1.0, substeps=8)
    assert np.max(np.abs(a.q_link - b.q_link)) < 1e-8


def test_float_controller_in_the_loop(paper, tmp_path):
    lb = law.build_law(model.derive(paper.arm), paper.task("ellipse"), paper.pinv)
    single = emit.emit_controller(lb, "float")
    r32 = simulate(paper, "ellipse", single, rate=10_000, horizon=2.0)
    r64 = simulate(paper, "ellipse", "uk", rate=10_000, horizon=2.0)
    assert r32.controller == "uk-float"
    assert not r32.diverged
    # float rounding perturbs the trajectory, but tracking is kept to well under a millimetre
    assert 0 < np.max(np.abs(r32.x - r64.x))
    assert r32.error[-1] < 1e-3
    # the same code from a directory
    tree = emit.render_tree([single])
    emit.write_tree(tree, tmp_path)
    r_dir = simulate(paper, "ellipse", tmp_path / "ellipse", rate=10_000, horizon=2.0)
    np.testing.assert_array_equal(r_dir.x, r32.x)


# ---------------------------------------------------------------- PID


@pytest.mark.parametrize("task", ["angle", "velocity", "ellipse"])
def test_link_side_pid_diverges_motor_side_does_not(paper, task):
    link = simulate(paper, task, "pid", rate=10_000, horizon=2.0, pid_feedback="link")
    motor = simulate(paper, task, "pid", rate=10_000, horizon=2.0, pid_feedback="motor")
    assert link.diverged and link.diverged_at < 1.0
    assert not motor.diverged
    assert np.max(np.abs(motor.dq_motor)) < 100


def test_pid_c_and_numpy_laws_agree(paper, rng):
    from fjm_codegen.sim.pid import NumpyPid, pid_function

    m = model.derive(paper.arm)
    for name in paper.tasks:
        for fb in ("motor", "link"):
            f = pid_function(m, paper.task(name), feedback=fb)
            g = NumpyPid(paper.arm, paper.task(name), feedback=fb)
            for _ in range(20):
                t, x, xi = rng.uniform(0, 10), rng.normal(0, 0.3, 8), rng.normal(0, 0.01, 2)
                u, e = f(t, x, xi)
                u2, e2 = g(t, x, xi)
                np.testing.assert_allclose(np.array(u).ravel(), u2, rtol=1e-9, atol=1e-9)
                np.testing.assert_allclose(np.array(e).ravel(), e2, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------- output and CLI


def test_csv_columns_and_values(paper, tmp_path):
    r = simulate(paper, "ellipse", "uk", rate=2_000, horizon=0.5)
    path = r.to_csv(tmp_path / "run.csv")
    header = path.read_text().splitlines()[0].split(",")
    assert header == ["t", "q_link_1", "q_link_2", "dq_link_1", "dq_link_2", "q_motor_1", "q_motor_2",
                      "dq_motor_1", "dq_motor_2", "u_1", "u_2", "error", "ex", "ey"]
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    np.testing.assert_array_equal(data[:, 0], r.t)
    # error is ||p - p_d|| computed independently here from the link angles
    from fjm_codegen.check.reference import end_effector

    p = np.array([end_effector(paper.arm, q) for q in data[:, 1:3]])
    p_d = np.column_stack([0.3 * np.sin(data[:, 0]), -0.6 * np.cos(data[:, 0])])
    np.testing.assert_allclose(data[:, 12:14], p - p_d, atol=1e-14)
    np.testing.assert_allclose(data[:, 11], np.linalg.norm(p - p_d, axis=1), atol=1e-14)
    angle = simulate(paper, "angle", "pid", rate=2_000, horizon=0.1)
    assert angle.columns()[-1] == "error"
    np.testing.assert_allclose(angle.error, np.linalg.norm(angle.q_link - [0.2, 0.3], axis=1), atol=1e-14)


def test_cli_simulate_writes_csv_and_plot(tmp_path):
    out, png = tmp_path / "run.csv", tmp_path / "run.png"
    proc = run_cli("simulate", "--task", "ellipse", "--controller", "uk", "--rate", "10000", "--horizon", "1",
                   "--out", str(out), "--plot", str(png))
    assert proc.returncode == 0, proc.stderr
    assert out.read_text().startswith("t,q_link_1,")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("args, needle", [
    (["--task", "elipse"], "elipse"),
    (["--task", "angle", "--horizon", "-1"], "--horizon"),
    (["--task", "angle", "--rate", "-100"], "--rate"),
    (["--task", "angle", "--rate", "0"], "--rate"),
    (["--task", "angle", "--horizon", "nan"], "--horizon"),
    (["--task", "angle", "--controller", "lqr"], "--controller"),
    (["--task", "angle", "--pid-feedback", "both"], "--pid-feedback"),
    (["--task", "angle", "--task", "ellipse"], "--task"),
    ([], "--task"),
])
def test_cli_bad_arguments_exit_2_with_one_line(args, needle):
    proc = run_cli("simulate", *args)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert needle in proc.stderr and "Traceback" not in proc.stderr


def test_api_rejects_bad_arguments(paper):
    for kwargs in ({"horizon": -1.0}, {"rate": -5.0}, {"rate": 0.0}, {"backend": "fortran"}, {"substeps": 0}):
        with pytest.raises(ValueError):
            simulate(paper, "angle", "uk", **kwargs)
    with pytest.raises(ValueError, match="unknown task"):
        simulate(paper, "nope", "uk")


def test_cli_dir_runs_the_float_build_and_asks_when_both_are_there(tmp_path):
    gen = tmp_path / "gen"
    assert run_cli("generate", "--real", "float", "--out", str(gen), "--task", "ellipse").returncode == 0
    run = run_cli("simulate", "--task", "ellipse", "--dir", str(gen), "--rate", "10000", "--horizon", "0.2")
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith("ellipse uk-float (10 kHz) backend=c: ")
    assert run_cli("generate", "--out", str(gen), "--task", "ellipse").returncode == 0  # the double build beside it
    both = run_cli("simulate", "--task", "ellipse", "--dir", str(gen), "--rate", "10000", "--horizon", "0.2")
    assert both.returncode == 2 and both.stderr.count("\n") == 1 and "--real" in both.stderr
    double = run_cli("simulate", "--task", "ellipse", "--dir", str(gen), "--real", "double", "--rate", "10000",
                 "--horizon", "0.2")
    assert double.returncode == 0 and double.stdout.startswith("ellipse uk-build (10 kHz)")


def test_a_chattering_continuous_run_gives_up_in_one_line(monkeypatch):
    """A saturated PID on an unreachable path chatters: LSODA would crawl for hours. It stops, and says why."""
    from pathlib import Path

    from fjm_codegen.cli import main as cli
    from fjm_codegen.config import schema as config
    from fjm_codegen.sim import simulate as sim

    monkeypatch.setattr(sim, "MAX_CONTINUOUS_EVALUATIONS", 20_000)
    far = Path(__file__).parent / "configs" / "far_circle.toml"
    with pytest.raises(sim.IntegrationGaveUp, match="gave up at t = .* after 20000 evaluations"):
        sim.simulate(config.load(far), "far", "pid", horizon=0.2)
    assert sim.simulate(config.load(far), "far", "pid", rate=10_000, horizon=0.2).verdict != "ok"  # sampled: fine
    code = cli.main(["simulate", "--config", str(far), "--task", "far", "--controller", "pid", "--horizon", "0.2"])
    assert code == 1
