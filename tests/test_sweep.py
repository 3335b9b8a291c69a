"""The compiled closed loop and the gain sweep, against independent simulations."""
import csv
import subprocess
import sys

import numpy as np
import pytest

from fjm_codegen.check import reference
from fjm_codegen.config.schema import Gains
from fjm_codegen.design import closed_loop as cl
from fjm_codegen.design.sweep import (
    COLUMNS,
    MC_COLUMNS,
    GridError,
    parse_grid,
    run_sweep,
)
from fjm_codegen.model import plant
from fjm_codegen.model.planar import derive
from fjm_codegen.sim import simulate
from fjm_codegen.sim.scenario import Scenario

CORNERS = [(1.0, -100.0), (1.0, -5.0), (10.0, -100.0), (10.0, -5.0)]  # of the Fig. 11 grid


def cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "fjm_codegen", *args], capture_output=True, text=True, cwd=cwd)


@pytest.fixture(scope="module")
def loop2s(paper):
    return cl.closed_loop(Scenario.of(paper, "ellipse", horizon=2.0))


@pytest.mark.parametrize("method", ["Radau", "LSODA"])
def test_grid_corners_agree_with_a_stiff_integrator(paper, loop2s, method):
    """Each corner within 2 % of SciPy's stiff integrators at rtol 1e-8 (generated C law, compiled plant)."""
    gains = np.array([[k, c1, 10.0, -100.0] for k, c1 in CORNERS])
    metrics, _ = loop2s.evaluate(gains)
    for (k, c1), row in zip(CORNERS, metrics):
        ref = simulate.simulate(paper, "ellipse", horizon=2.0, backend="c", gains=[k, c1, 10.0, -100.0],
                                method=method, rtol=1e-8, atol=1e-10)
        assert ref.t[-1] == pytest.approx(2.0)
        assert row[cl.METRICS.index("error")] == pytest.approx(ref.error[-1], rel=0.02), (k, c1)
        # the arm starts 0.6 m off the ellipse: every corner starts at the torque limit
        assert row[cl.METRICS.index("peak_torque")] == pytest.approx(np.abs(ref.u).max(), rel=1e-9)


def test_agrees_with_the_independent_numpy_reference(paper, loop2s):
    """End to end against the NumPy law on a NumPy plant (shares nothing with the SX build), LSODA rtol 1e-8."""
    k, c1 = 1.0, -5.0  # the corner with the largest integration error (0.15 %)
    metrics, _ = loop2s.evaluate([k, c1, 10.0, -100.0])
    ref = simulate.simulate(paper, "ellipse", horizon=2.0, backend="numpy", gains=[k, c1, 10.0, -100.0],
                            method="LSODA", rtol=1e-8, atol=1e-10)
    assert metrics[0, cl.METRICS.index("error")] == pytest.approx(ref.error[-1], rel=0.02)


def test_sampled_loop_agrees_with_the_compiled_simulation(paper):
    loop = cl.closed_loop(Scenario.of(paper, "ellipse", horizon=1.0, rate=10_000.0))
    metrics, x_final = loop.evaluate(loop.gains)
    ref = simulate.simulate(paper, "ellipse", rate=10_000.0, horizon=1.0, backend="c")
    assert metrics[0, 0] == pytest.approx(ref.error[-1], rel=1e-6)
    np.testing.assert_allclose(x_final[0], ref.x[-1], rtol=1e-6, atol=1e-9)


def test_threads_give_the_same_runs(loop2s):
    rng = np.random.default_rng(3)
    gains = np.column_stack([rng.uniform(1, 10, 5), rng.uniform(-100, -5, 5), np.full(5, 10.0), np.full(5, -100.0)])
    one = loop2s.evaluate(gains, workers=1)
    two = loop2s.evaluate(gains, workers=2)
    np.testing.assert_array_equal(one[0], two[0])
    single = loop2s.evaluate(gains[2])
    np.testing.assert_array_equal(single[0][0], one[0][2])


def test_uncertain_plant_is_the_plant_and_scales_its_parameters(paper, rng):
    arm = paper.arm
    f = cl.uncertain_plant(paper)
    nominal = plant.plant_rhs(derive(arm))
    n = arm.n
    for _ in range(5):
        x, u = rng.normal(size=4 * n), rng.normal(scale=50, size=n)
        np.testing.assert_allclose(np.array(f(x, u, np.ones(5 * n))).ravel(), np.array(nominal(x, u)).ravel(),
                                   rtol=1e-12, atol=1e-9)
        theta = rng.uniform(0.8, 1.2, 5 * n)
        scaled = arm.__class__(**{**arm.__dict__, **{name: tuple(np.array(getattr(arm, name)) * theta[j * n:(j + 1) * n])
                                                    for j, name in enumerate(cl.UNCERTAIN)}})
        q, dq, qm, dqm = x[:n], x[n:2 * n], x[2 * n:3 * n], x[3 * n:]
        spring = np.array(scaled.stiffness) * (qm - q)
        ddq = np.linalg.solve(reference.mass_matrix(scaled, q), spring - reference.bias(scaled, q, dq))
        ddqm = (u - spring) / np.array(scaled.motor_inertia)
        np.testing.assert_allclose(np.array(f(x, u, theta)).ravel(), np.concatenate([dq, ddq, dqm, ddqm]),
                                   rtol=1e-9, atol=1e-7)


def test_default_step_follows_the_fast_poles(paper):
    assert cl.fast_pole(paper.arm.stiffness, Gains(10.0, -100.0)) == pytest.approx(10_000.0)
    assert cl.default_step(paper, "ellipse") == pytest.approx(2e-4)
    assert cl.default_step(paper, "ellipse", Gains(10.0, -400.0)) == pytest.approx(5e-5)


def test_stability_margin_sign(paper, loop2s):
    x = loop2s.evaluate(loop2s.gains)[1][0]
    assert loop2s.stability(x, 2.0, loop2s.gains) < 0  # continuous loop at the paper's gains
    slow = cl.closed_loop(Scenario.of(paper, "ellipse", horizon=0.05, rate=2_000.0))
    fast = cl.closed_loop(Scenario.of(paper, "ellipse", horizon=0.05, rate=20_000.0))
    assert fast.stability(x, 2.0, fast.gains) < 0
    assert slow.stability(x, 2.0, slow.gains) > 0  # 2 kHz cannot hold poles at -1e4 rad/s


@pytest.mark.parametrize("text, expected", [
    ("1:10:4", [1, 4, 7, 10]), ("-100:-5:3", [-100, -52.5, -5]), ("1,2.5,5", [1, 2.5, 5]), ("3:3:1", [3]),
])
def test_parse_grid(text, expected):
    np.testing.assert_allclose(parse_grid(text, "--k"), expected)


@pytest.mark.parametrize("text", ["1:10", "1:10:0", "1:10:x", "a,b", "1:nan:3", "", "1:2:1"])
def test_parse_grid_rejects(text):
    with pytest.raises(GridError, match="--k"):
        parse_grid(text, "--k")


def test_cli_sweep_writes_csv_and_heat_map(tmp_path):
    out, png = tmp_path / "s.csv", tmp_path / "fig.png"
    proc = cli("sweep", "--task", "ellipse", "--k", "2,8", "--c1", "-60:-10:3", "--horizon", "0.3",
               "--out", str(out), "--plot", str(png))
    assert proc.returncode == 0, proc.stderr
    rows = list(csv.DictReader(out.open()))
    assert tuple(rows[0]) == COLUMNS
    assert [(float(r["k"]), float(r["c1"])) for r in rows] == [(k, c) for k in (2, 8) for c in (-60, -35, -10)]
    assert all(r["diverged"] == "0" and float(r["error"]) > 0 for r in rows)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # 0.3 s from 0.6 m off the ellipse is too short to settle: no point may be called ok
    assert {r["verdict"] for r in rows} == {"lost"}
    assert "no run was ok" in proc.stdout and "smallest error" not in proc.stdout


def test_sweep_best_point_is_never_flagged(paper):
    """On a 1 kHz grid many points ride the torque limit; the reported best is one whose verdict is ok."""
    res = run_sweep(Scenario.of(paper, "ellipse", horizon=2.0, rate=2_000.0), [2.0, 5.0, 10.0], [-100.0, -20.0, -5.0],
                    progress=False)
    verdicts = list(res.table["verdict"])
    sat = np.asarray(res.table["saturation_after"], dtype=float)
    # independent of the verdict code: more than 5 % of the 1.6 s after the transient at the limit
    for v, s in zip(verdicts, sat):
        if v == "ok" and s > 0.05 * 1.6:
            pytest.fail(f"a run at the limit for {s:.3f} s was called {v}")
    assert "ok" not in verdicts and res.best() is None  # 2 kHz cannot hold the paper's fast poles
    fine = run_sweep(Scenario.of(paper, "ellipse", horizon=2.0), [5.0, 10.0], [-100.0, -20.0], progress=False)
    best = fine.best()
    assert best["verdict"] == "ok" and best["error"] == min(
        e for e, v in zip(fine.table["error"], fine.table["verdict"]) if v == "ok")


@pytest.mark.parametrize("args, word", [
    (["--k", "1:10"], "--k"),
    (["--c1", "-5:-100:x"], "--c1"),
    (["--c1", "5,10"], "--c1"),
    (["--k", "-1,2"], "--k"),
    (["--horizon", "0"], "--horizon"),
    (["--rate", "-5"], "--rate"),
    (["--rate", "0.1"], "--rate"),
    (["--uncertainty", "1.5"], "--uncertainty"),
    (["--task", "nope"], "task"),
    (["--task", "angle", "--task", "ellipse"], "--task"),
])
def test_cli_sweep_bad_arguments_exit_2(tmp_path, args, word):
    proc = cli("sweep", "--out", str(tmp_path / "x.csv"), *args)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and word in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "x.csv").exists()


def test_dask_cluster_gives_the_local_result(paper):
    distributed = pytest.importorskip("distributed")
    kwargs = dict(progress=False)
    local = run_sweep(Scenario.of(paper, "ellipse", horizon=0.2), [2.0, 6.0], [-50.0, -10.0], **kwargs)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        remote = run_sweep(Scenario.of(paper, "ellipse", horizon=0.2), [2.0, 6.0], [-50.0, -10.0],
                           scheduler=cluster.scheduler_address, **kwargs)
        via_client = run_sweep(Scenario.of(paper, "ellipse", horizon=0.2), [2.0, 6.0], [-50.0, -10.0],
                               scheduler=client, **kwargs)
    for c in COLUMNS:
        np.testing.assert_array_equal(remote.table[c], local.table[c])
        np.testing.assert_array_equal(via_client.table[c], local.table[c])


def test_monte_carlo_statistics(paper):
    res = run_sweep(Scenario.of(paper, "ellipse", horizon=0.5), [5.0], [-20.0, -40.0], monte_carlo=4, uncertainty=0.1,
                    seed=7, progress=False)
    assert res.columns == COLUMNS + MC_COLUMNS
    # the same perturbed plants, evaluated directly: plant samples 7..10, each from its own generator, the scale
    # factors drawn first (parameter by parameter, link by link)
    theta = np.array([1.0 + 0.1 * np.random.default_rng(s).uniform(-1, 1, size=(5, paper.arm.n)).ravel()
                      for s in range(7, 11)])
    loop = cl.closed_loop(Scenario.of(paper, "ellipse", horizon=0.5, fast=paper.task("ellipse").fast))
    for i, c1 in enumerate((-20.0, -40.0)):
        err = loop.evaluate(np.tile([5.0, c1, 10.0, -100.0], (4, 1)), theta)[0][:, 0]
        assert res.table["error_mean"][i] == pytest.approx(err.mean(), rel=1e-12)
        assert res.table["error_max"][i] == pytest.approx(err.max(), rel=1e-12)
        assert res.table["error_std"][i] == pytest.approx(err.std(ddof=1), rel=1e-9)
        assert not np.allclose(err, res.table["error"][i])  # the plants differ from the nominal one
    none = run_sweep(Scenario.of(paper, "ellipse", horizon=0.5), [5.0], [-20.0], monte_carlo=2, uncertainty=0.0,
                     progress=False)
    assert none.table["error_mean"][0] == pytest.approx(none.table["error"][0], rel=1e-12)


def test_diverged_flag():
    metrics = np.zeros((3, len(cl.METRICS)))
    metrics[:, cl.METRICS.index("diverged_at")] = [-1.0, 0.5, -1.0]
    metrics[2, 0] = np.nan
    x_final = np.array([[0.0] * 8, [0.0] * 8, [0.0] * 8])
    loop = type("L", (), {})()
    assert cl.ClosedLoop.diverged(loop, metrics, x_final).tolist() == [False, True, True]


def test_grid_loops_of_scenarios_with_other_default_gains_are_not_shared(paper):
    """Two scenarios that differ only in their slow gains get grid loops whose default gains are their own."""
    a = cl.closed_loop(Scenario.of(paper, "ellipse", horizon=0.05, gains=[2.0, -30.0, 10.0, -100.0]))
    b = cl.closed_loop(Scenario.of(paper, "ellipse", horizon=0.05, gains=[7.0, -4.0, 10.0, -100.0]))
    np.testing.assert_array_equal(a.gains, [2.0, -30.0, 10.0, -100.0])
    np.testing.assert_array_equal(b.gains, [7.0, -4.0, 10.0, -100.0])
