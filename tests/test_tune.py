"""The tuner: its cost against an independent simulation, its constraints, and the config round trip."""
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fjm_codegen.config import schema as config
from fjm_codegen.config.schema import Gains
from fjm_codegen.design.closed_loop import METRICS, closed_loop
from fjm_codegen.design.tune import Evaluation, TuneError, TuneResult, tune
from fjm_codegen.sim import simulate
from fjm_codegen.sim.scenario import Scenario

SMALL = dict(grid=5, max_evaluations=30)
LIGHT_ARM = Path(__file__).parent / "configs" / "light_arm.toml"


def cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "fjm_codegen", *args], capture_output=True, text=True, cwd=cwd)


@pytest.fixture(scope="module")
def tuned(paper):
    return tune(Scenario.of(paper, "ellipse", horizon=1.0), **SMALL)


def _cost_from_trajectory(paper, k, c1, horizon, rho):
    """The documented cost, by the trapezoidal rule on an LSODA trajectory of the generated C law."""
    res = simulate.simulate(paper, "ellipse", horizon=horizon, backend="c", gains=[k, c1, 10.0, -100.0],
                            output_dt=2e-4)
    limit = paper.arm.torque_limit
    tracking = np.trapezoid(res.error**2, res.t) / horizon
    torque = np.trapezoid(np.sum((res.u / limit) ** 2, axis=1), res.t) / horizon
    return tracking, torque


def test_tuned_cost_is_the_documented_cost(paper, tuned):
    b = tuned.best
    tracking, torque = _cost_from_trajectory(paper, b.k, b.C1, 1.0, 1.0)
    # left Riemann sums at 2e-4 s against the trapezoidal rule; the torque switches at the limit
    assert b.tracking == pytest.approx(tracking, rel=0.01)
    assert b.torque == pytest.approx(torque, rel=0.02)
    assert b.cost == pytest.approx(b.tracking + b.torque, rel=1e-12)


def test_tuned_gains_beat_the_lattice_and_the_paper(paper, tuned):
    b, c = tuned.best, tuned.configured
    assert b.feasible and b.saturation_time <= 0.1 and b.stability < 0
    assert b.cost < c.cost  # the paper's k = 5, C1 = -20
    assert (c.k, c.C1) == (5.0, -20.0)
    # no lattice point of the global stage is better (they are recomputed here)
    lattice = tune(Scenario.of(paper, "ellipse", horizon=1.0), grid=5, max_evaluations=0)
    assert b.cost <= lattice.best.cost
    assert 0.5 <= b.k <= 50 and -1000 <= b.C1 <= -1


def test_torque_limit_constraint_bites(paper):
    strict = tune(Scenario.of(paper, "ellipse", horizon=1.0), grid=5, max_evaluations=20, max_saturation=0.03)
    assert strict.best.saturation_time <= 0.03


def test_sample_rate_too_slow_has_no_stable_gains(paper):
    with pytest.raises(TuneError, match="no feasible gains"):
        tune(Scenario.of(paper, "ellipse", horizon=0.2, rate=2000.0), grid=3, max_evaluations=0)


def test_cli_tune_config_regenerates_and_verifies(tmp_path):
    out = tmp_path / "tuned.toml"
    proc = cli("tune", "--task", "ellipse", "--horizon", "1", "--grid", "4", "--max-evaluations", "15",
               "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    line = next(l for l in proc.stdout.splitlines() if l.strip().startswith("tuned:"))
    k = float(line.split("k=")[1].split()[0])
    cfg = config.load(out)
    assert cfg.task("ellipse").slow.k == pytest.approx(k, rel=1e-3)
    assert cfg.task("angle") == config.load().task("angle")  # other tasks untouched
    # the written config is the source with a header and the tuned gains: its comments and layout survive
    import difflib

    source = config.preset_path("paper").read_text().splitlines()
    written = out.read_text().splitlines()
    header = written[:written.index("")]
    assert header and all(line.startswith("#") for line in header)
    changed = [d for d in difflib.ndiff(source, written[len(header) + 1:]) if d[:2] in ("- ", "+ ")]
    assert changed and all(d[2:].startswith(("slow ", "fast ")) for d in changed), changed
    assert sum(d.startswith("- ") for d in changed) <= 2 and any("#" in line for line in written[len(header):])
    gen = tmp_path / "gen"
    proc = cli("generate", "--config", str(out), "--task", "ellipse", "--out", str(gen))
    assert proc.returncode == 0, proc.stderr
    header = (gen / "ellipse" / "fjm_ellipse.h").read_text()
    assert f"{cfg.task('ellipse').slow.C1:g}" in header
    proc = cli("verify", "--config", str(out), "--task", "ellipse", "--dir", str(gen), "--samples", "500")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.startswith("PASS ellipse")


@pytest.mark.parametrize("args, word", [
    (["--k-bounds", "5"], "--k-bounds"),
    (["--c1-bounds", "-1:-100"], "bounds"),
    (["--task", "velocity"], "velocity"),
    (["--rate", "1", "--horizon", "0.5"], "--rate"),
])
def test_cli_tune_bad_arguments_exit_2(tmp_path, args, word):
    proc = cli("tune", "--out", str(tmp_path / "t.toml"), *args)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and word in proc.stderr
    assert not (tmp_path / "t.toml").exists()


# ---------------------------------------------------------------- the printed cost


def test_printed_cost_is_the_sum_of_the_printed_terms():
    e = Evaluation(k=2.0, C1=-3.0, cost=0.0002478 + 0.01 * 0.03986, tracking=0.0002478, torque=0.03986, error=1e-4,
                   saturation_time=0.0, stability=-1.0, feasible=True)
    result = TuneResult(task="ellipse", best=e, configured=e, evaluations=1, torque_weight=0.01, max_saturation=0.1,
                        horizon=2.0, rate=None, fast=Gains(k=10.0, C1=-100.0))
    line = next(l for l in result.summary().splitlines() if l.strip().startswith("tuned:"))
    m = re.search(r"cost=(\S+) = tracking (\S+) \+ torque (\S+) \((\S+) x (\S+)\)", line)
    assert m, line
    cost, tracking, weighted, rho, torque = map(float, m.groups())
    assert tracking + weighted == pytest.approx(cost, rel=1e-5)
    assert rho == 0.01 and rho * torque == pytest.approx(weighted, rel=1e-5)


# ---------------------------------------------------------------- tracking never traded away by default


def _rerun(cfg, result):
    """Metrics of the tuned and the configured gains, recomputed on a fresh run of the compiled loop."""
    loop = closed_loop(Scenario.of(cfg, result.task, horizon=result.horizon, rate=result.rate,
                                fast=result.fast))
    s = cfg.task(result.task).slow
    gains = [[result.best.k, result.best.C1, result.fast.k, result.fast.C1],
             [s.k, s.C1, result.fast.k, result.fast.C1]]
    metrics, _ = loop.evaluate(gains)
    ise, torque, error = (metrics[:, METRICS.index(m)] for m in ("ise", "torque_cost", "error"))
    cost = (ise + result.torque_weight * torque) / result.horizon
    return ise, error, cost


@pytest.mark.parametrize("arm", ["paper", "light"])
def test_default_tuning_tracks_no_worse_than_the_configured_gains(paper, arm):
    cfg = paper if arm == "paper" else config.load(LIGHT_ARM)
    result = tune(Scenario.of(cfg, "ellipse", horizon=1.0), **SMALL)
    ise, error, cost = _rerun(cfg, result)
    assert ise[0] <= ise[1]  # tracking term
    assert error[0] <= error[1]  # error at the horizon
    assert cost[0] <= cost[1]  # and never worse in cost
    assert result.tracking_bound == (pytest.approx(ise[1] / result.horizon, rel=1e-12),
                                     pytest.approx(error[1], rel=1e-12))


def test_allow_worse_tracking_lets_the_cost_decide():
    cfg = config.load(LIGHT_ARM)
    free = tune(Scenario.of(cfg, "ellipse", horizon=1.0), allow_worse_tracking=True, **SMALL)
    bound = tune(Scenario.of(cfg, "ellipse", horizon=1.0), **SMALL)
    assert free.tracking_bound is None and bound.tracking_bound is not None
    assert free.best.cost <= bound.best.cost
    ise, _, _ = _rerun(cfg, free)
    assert ise[0] > ise[1]  # on this arm the torque weight buys less torque with worse tracking


def test_nothing_tracks_as_well_says_so(paper):
    with pytest.raises(TuneError, match="--allow-worse-tracking"):
        # the configured k=5, C1=-20 ride the limit for 0.064 s > 0.05 s; the slow gains of the box are
        # within the limit but all track worse
        tune(Scenario.of(paper, "ellipse", horizon=1.0), k_bounds=(0.5, 1.0), c1_bounds=(-2.0, -1.0), grid=2,
             max_evaluations=0, max_saturation=0.05)


# ---------------------------------------------------------------- k ~ -C1: symmetry, not a search artefact


def test_closed_loop_is_the_same_for_k_and_minus_c1_swapped(paper):
    """The slow law sees (k, C1) only through the error poles -k and C1: swapping them changes nothing."""
    loop = closed_loop(Scenario.of(paper, "ellipse", horizon=1.0))
    gains = [[2.0, -30.0, 10.0, -100.0], [7.0, -4.0, 10.0, -100.0], [13.9, -13.0, 10.0, -100.0]]
    mirrored = [[-c1, -k, kf, c1f] for k, c1, kf, c1f in gains]
    m1, x1 = loop.evaluate(gains)
    m2, x2 = loop.evaluate(mirrored)
    np.testing.assert_allclose(m1, m2, rtol=1e-7)
    np.testing.assert_allclose(x1, x2, rtol=1e-7, atol=1e-9)


def test_tuned_optimum_agrees_with_a_fine_grid_from_different_starts(paper):
    """Lattices of 4, 6 and 9 points start Nelder-Mead at different points; all must reach the fine grid's minimum."""
    runs = [tune(Scenario.of(paper, "ellipse", horizon=1.0), grid=g, max_evaluations=60, allow_worse_tracking=True)
            for g in (4, 6, 9)]
    k0, c0 = runs[-1].best.k, -runs[-1].best.C1
    ks, cs = np.geomspace(k0 / 1.2, k0 * 1.2, 13), np.geomspace(c0 / 1.2, c0 * 1.2, 13)  # steps of 3 %
    loop = closed_loop(Scenario.of(paper, "ellipse", horizon=1.0))
    points = np.array([(k, -c, 10.0, -100.0) for k in ks for c in cs])
    metrics, x_final = loop.evaluate(points)
    ok = ~loop.diverged(metrics, x_final) & (metrics[:, METRICS.index("saturation_time")] <= 0.1)
    cost = (metrics[:, METRICS.index("ise")] + metrics[:, METRICS.index("torque_cost")]) / 1.0
    i = int(np.argmin(np.where(ok, cost, np.inf)))
    k_grid, c_grid = points[i, 0], -points[i, 1]
    assert ks[0] < k_grid < ks[-1] and cs[0] < c_grid < cs[-1]  # an interior minimum
    for r in runs:
        b = r.best
        assert b.cost <= cost[i] * (1 + 1e-3)  # at least as good as the fine grid (0.1 %)
        # and at the same place: within two fine-grid steps, up to the mirror (k, C1) ~ (-C1, -k)
        pair = sorted([b.k, -b.C1])
        assert pair == pytest.approx(sorted([k_grid, c_grid]), rel=0.07)


# ---------------------------------------------------------------- a rate the fast gains cannot hold


def test_rate_too_slow_for_the_fast_gains_says_why(paper):
    with pytest.raises(TuneError) as info:
        tune(Scenario.of(paper, "ellipse", horizon=0.2, rate=1000.0), grid=2, max_evaluations=0)
    text = str(info.value)
    assert text.startswith("--rate: no feasible gains at 1000 Hz")
    assert "only the slow gains" in text and "tune all four gains for a loop model with --loop NAME" in text
    assert "-1000 and C1_fast/sqrt(mu) = -10000 rad/s" in text and "10 rad per sample" in text
    assert "\n" not in text


def test_cli_rate_too_slow_exits_2_with_one_line(tmp_path):
    proc = cli("tune", "--rate", "1000", "--horizon", "0.2", "--grid", "2", "--max-evaluations", "0",
               "--out", str(tmp_path / "t.toml"))
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "--rate" in proc.stderr and "--loop NAME" in proc.stderr
    assert not (tmp_path / "t.toml").exists()
