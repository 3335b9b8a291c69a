"""Robust tuning: ``tune --loop NAME --monte-carlo N`` lowers the percentile of the steady error over sampled
plants, writes a config that ``generate`` accepts, and the written controller does on those plants what the
tuner said (re-run independently through the compiled stateful C with its gains compiled in).

Kept small: three plants, 3 s runs, a 2-point lattice and a few Nelder-Mead steps; the delay cases' bound on
the steady error is :data:`DELAY_ERROR` (the 3 s runs are still settling over 1.5-3 s). The 3 s runs cannot
meet the default bound on the nominal plant, so these tunes leave it out (``--nominal-error inf``);
tests/test_nominal_stage.py covers the stage.
"""
from __future__ import annotations

import csv
import re

import numpy as np
import pytest

from fjm_codegen.cli import main as cli
from fjm_codegen.config import load

PLANTS, HORIZON, DELAY_ERROR = 3, 3.0, 5e-3


def _written(rows):
    """The feasible row the tuner writes: the cheapest (--nominal-error inf: the nominal plant is not judged)."""
    return min((r for r in rows if r["feasible"] == "1"), key=lambda r: float(r["cost"]))


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    out = tmp_path_factory.mktemp("robust")
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = cli.main(["tune", "--task", "ellipse", "--loop", "fci", "--monte-carlo", str(PLANTS),
                         "--uncertainty", "0.1", "--horizon", str(HORIZON), "--grid", "2", "--max-evaluations", "6",
                         "--seed", "2", "--delay-error", str(DELAY_ERROR), "--nominal-error", "inf",
                         "--out", str(out / "robust.toml"),
                         "--log", str(out / "robust.csv"), "--quiet"])
    assert code == 0
    return out, buf.getvalue()


def test_robust_tune_improves_the_percentile_over_its_start(tuned):
    out, text = tuned
    rows = list(csv.DictReader((out / "robust.csv").open()))
    first, costs = rows[0], [float(r["cost"]) for r in rows if r["feasible"] == "1"]
    start = float(first["percentile_error"])  # the configured controller (the paper's gains)
    assert (float(first["k"]), float(first["c1"]), float(first["k_fast"]), float(first["c1_fast"])) == \
        (5.0, -20.0, 10.0, -100.0)
    best = min(costs)
    assert best < 0.1 * start, (best, start)
    # the printed robust line is the best feasible row; with --nominal-error inf no candidate ran the nominal plant
    row = _written(rows)
    got = float(re.search(r"robust: .*steady error p95 ([0-9.e+-]+) m", text).group(1))
    assert got == pytest.approx(float(row["cost"]), rel=1e-2)
    assert all(r["nominal_error"] == "" for r in rows) and "no controller kept the nominal plant" not in text
    # the percentile is of the plants' errors: p95 of 3 values lies between the median and the worst
    assert float(row["median"]) <= float(row["cost"]) <= float(row["worst"])


def test_written_config_generates_and_keeps_its_promise(tuned, tmp_path, capsys):
    """generate accepts robust.toml and verify passes it; simulate --plant-sample on plant samples 2..4 gives the
    steady errors whose p95 the tuner printed."""
    out, text = tuned
    cfg = load(out / "robust.toml")
    task, loop = cfg.task("ellipse"), cfg.loop("fci")
    row = _written(list(csv.DictReader((out / "robust.csv").open())))
    assert task.slow.k == pytest.approx(float(row["k"]), rel=1e-5)
    assert task.fast.C1 == pytest.approx(float(row["c1_fast"]), rel=1e-5)
    assert loop.disturbance_bandwidth == pytest.approx(float(row["bandwidth"]), rel=1e-5)
    assert loop.process_noise == pytest.approx(float(row["process_noise"]), rel=1e-5)
    assert cli.main(["generate", "--config", str(out / "robust.toml"), "--task", "ellipse", "--loop", "fci",
                     "--out", str(tmp_path / "gen")]) == 0
    assert (tmp_path / "gen" / "ellipse").is_dir()
    # the tuned gains (and the shaping the tuner writes) against the independent reference
    capsys.readouterr()
    assert cli.main(["verify", "--config", str(out / "robust.toml"), "--task", "ellipse", "--dir",
                     str(tmp_path / "gen"), "--samples", "2000"]) == 0
    assert "PASS ellipse" in capsys.readouterr().out
    errors = []
    for k in range(2, 2 + PLANTS):
        capsys.readouterr()
        assert cli.main(["simulate", "--config", str(out / "robust.toml"), "--task", "ellipse", "--loop", "fci",
                         "--horizon", str(HORIZON), "--plant-sample", str(k), "--uncertainty", "0.1"]) == 0
        line = capsys.readouterr().out
        assert ": ok;" in line, line
        errors.append(float(re.search(r"steady max ([0-9.e+-]+) m", line).group(1)))
    assert np.percentile(errors, 95) == pytest.approx(float(row["cost"]), rel=1e-2)
    assert max(errors) == pytest.approx(float(row["worst"]), rel=1e-2)


def test_delay_cases_reject_candidates_and_the_written_controller_passes_them(tuned, capsys):
    """Every feasible candidate kept ok within DELAY_ERROR with the true delay 0, 2 and jittering 1-2; some were
    rejected for a delay case alone; and the written controller, run by simulate with those delays on the
    nominal plant, is ok with no error status and its steady errors within the largest the tuner recorded."""
    out, text = tuned
    rows = list(csv.DictReader((out / "robust.csv").open()))
    feasible = [r for r in rows if r["feasible"] == "1"]
    assert feasible and all(float(r["delay_worst"]) <= DELAY_ERROR for r in feasible)
    rejected = [r for r in rows if r["reason"].startswith("delay ")]
    assert rejected and all(r["delay_worst"] and float(r["delay_worst"]) > DELAY_ERROR or "steady error" not in
                            r["reason"] for r in rejected), rejected
    assert re.search(r"delays: .*true delay of 0, 2, 1-2 \(jitter\) samples \(built for 1\)", text), text
    row = _written(rows)
    errors = []
    for flags in (["--delay", "0"], ["--delay", "2"], ["--delay", "1", "--delay-jitter"]):
        capsys.readouterr()
        assert cli.main(["simulate", "--config", str(out / "robust.toml"), "--task", "ellipse", "--loop", "fci",
                         "--horizon", str(HORIZON), *flags]) == 0
        line = capsys.readouterr().out
        assert ": ok;" in line, (flags, line)
        errors.append(float(re.search(r"steady max ([0-9.e+-]+) m", line).group(1)))
    assert max(errors) <= float(row["delay_worst"]) * (1 + 1e-6), (errors, row["delay_worst"])


def test_on_a_dask_cluster_the_robust_tune_is_the_local_one():
    """--scheduler: the ensemble and the delay cases run as Dask tasks (plant seeds and noise kept): every candidate
    costs the same."""
    distributed = pytest.importorskip("distributed")
    import dataclasses

    from fjm_codegen.design.robust import RobustSearch, robust_tune
    from fjm_codegen.sim.scenario import Scenario

    cfg = load()
    search = RobustSearch(monte_carlo=2, grid=2, max_evaluations=0, search_fast_law=False,
                          bandwidth_bounds=(20.0, 20.0), delay_error=1e-2)
    sc = Scenario.of(cfg, "ellipse", loop="fci", horizon=HORIZON)
    local = robust_tune(sc, cfg.uncertainty, search)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        remote = robust_tune(sc, cfg.uncertainty, dataclasses.replace(search, scheduler=cluster.scheduler_address))
    assert [e.percentile_error for e in remote.history] == [e.percentile_error for e in local.history]
    assert [e.delay_worst for e in remote.history] == [e.delay_worst for e in local.history]
    assert remote.best == local.best and len(local.history) > 5


def test_the_disturbance_model_is_searched_and_written(tmp_path, capsys):
    """--disturbance-models: the whole search runs with each model (here link_ramp alone, on the preset's
    constant loop): every logged controller ran with it, and the written config names it and loads with it.
    Kept tiny: one plant, 2 s runs, a 2-point lattice, two Nelder-Mead steps, the corrected law only."""
    from fjm_codegen.config.schema import preset_path
    from fjm_codegen.config.write import update_text

    start = tmp_path / "start.toml"  # an estimator designed on the path: hanging, the ramps' gain loses the arm
    start.write_text(update_text(preset_path("paper").read_text(encoding="utf-8"),
                                 {"loop.fci": {"estimator_pose": [0.2587, 2.637], "process_noise": 30.0,
                                               "motor_disturbance_scale": 30.0}}), encoding="utf-8")
    out = tmp_path / "lr.toml"
    code = cli.main(["tune", "--config", str(start), "--task", "ellipse", "--loop", "fci", "--monte-carlo", "1",
                     "--uncertainty", "0.1",
                     "--horizon", "2", "--grid", "2", "--max-evaluations", "2", "--no-delay-cases",
                     "--fast-law", "corrected", "--disturbance-models", "link_ramp", "--friction-windows", "0.1,0.4",
                     "--deadzones", "0", "--inertial", "none", "--nominal-error", "inf", "--out", str(out),
                     "--log", str(tmp_path / "lr.csv"),
                     "--quiet"])
    assert code == 0
    rows = list(csv.DictReader((tmp_path / "lr.csv").open()))
    assert rows and {r["disturbance_model"] for r in rows} == {"link_ramp"}
    assert load(out).loop("fci").disturbance_model == "link_ramp"
    # the ensemble has unknown Coulomb friction: every candidate fitted it, and the config says so
    assert load(out).loop("fci").friction == "adapted"
    # the fit's window: the configured one throughout, then the two asked for at the gains found so far (the
    # last two evaluations); the written window is the best controller's
    windows = [float(r["friction_window"]) for r in rows]
    assert set(windows[:-2]) == {0.05} and sorted(windows[-2:]) == [0.1, 0.4]
    gains = lambda r: tuple(r[k] for k in ("k", "c1", "k_fast", "c1_fast"))  # noqa: E731
    assert gains(rows[-1]) == gains(rows[-2])
    feasible = [r for r in rows if r["feasible"] == "1"]
    best = min(feasible, key=lambda r: float(r["cost"]))
    assert load(out).loop("fci").friction_window == pytest.approx(float(best["friction_window"]))
    summary = capsys.readouterr().out
    assert "model link_ramp" in summary and "friction adapted" in summary
    assert load(start).loop("fci").friction == "none"


@pytest.mark.parametrize("requested, coulomb, disturbance, expected", [
    (None, (0.0, 2.0), "estimated", "adapted"),   # unknown Coulomb friction: fitted
    (None, (0.0, 0.0), "estimated", "none"),      # none in the ensemble: the loop's own
    ("none", (0.0, 2.0), "estimated", "none"),    # --friction none
    (None, (0.0, 2.0), "none", "none"),           # no disturbance estimate to split
    ("adapted", (0.0, 0.0), "estimated", "adapted"),
], ids=["coulomb", "no_coulomb", "asked_none", "no_estimate", "asked_adapted"])
def test_the_candidates_friction(requested, coulomb, disturbance, expected):
    import dataclasses

    from fjm_codegen.design.robust_options import candidate_friction

    cfg = load()
    model = dataclasses.replace(cfg.loop("fci"), disturbance=disturbance)
    unc = dataclasses.replace(cfg.uncertainty, motor_coulomb=(coulomb, coulomb))
    assert candidate_friction(requested, model, unc) == expected


def test_friction_adapted_without_a_disturbance_estimate_exits_2(tmp_path, capsys):
    from fjm_codegen.config.schema import preset_path
    from fjm_codegen.config.write import update_text

    start = tmp_path / "none.toml"
    start.write_text(update_text(preset_path("paper").read_text(encoding="utf-8"),
                                 {"loop.fci": {"disturbance": "none"}}), encoding="utf-8")
    capsys.readouterr()
    code = cli.main(["tune", "--config", str(start), "--task", "ellipse", "--loop", "fci", "--monte-carlo", "1",
                     "--uncertainty", "0.1", "--friction", "adapted", "--out", str(tmp_path / "out.toml"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--friction adapted" in err[0], err
    assert not (tmp_path / "out.toml").exists()


def test_a_later_disturbance_model_starts_from_the_best_controller_so_far():
    """--disturbance-models constant,link_ramp: the loop's own model is searched first from the configured
    gains, then link_ramp once, and its first controller is the best random-walk one (gains, bandwidth,
    process noise, motor-side scale), not the configured one; the result is the best of both. Tiny: one
    plant, 2 s runs, a 2-point lattice, two Nelder-Mead steps, the task's fast law only, no pose search."""
    from fjm_codegen.design.robust import RobustSearch, StartShaping, robust_tune
    from fjm_codegen.sim.scenario import Scenario

    cfg = load()
    search = RobustSearch(monte_carlo=1, grid=2, max_evaluations=2, search_fast_law=False, choose_pose=False,
                          delay_cases=(), disturbance_models=("link_ramp", "constant"),
                          start=StartShaping.of(cfg.task("ellipse"), cfg.pinv))
    sc = Scenario.of(cfg, "ellipse", loop="fci", horizon=2.0)
    result = robust_tune(sc, cfg.uncertainty, search)
    kinds = [e.setting.model for e in result.history]
    switch = kinds.index("link_ramp")
    assert set(kinds[:switch]) == {"constant"} and set(kinds[switch:]) == {"link_ramp"}
    walks = result.history[:switch]
    rank = lambda e: (e.violation, e.nominal_excess, e.cost)  # noqa: E731
    best_walk = min(walks, key=rank)
    start = result.history[switch]
    configured = (cfg.task("ellipse").slow.k, cfg.task("ellipse").slow.C1)
    assert best_walk.gains()[:2] != configured  # the search moved, so the check below can fail
    assert start.gains() == best_walk.gains()
    assert start.setting == best_walk.setting.but(model="link_ramp")
    assert result.best == min(result.history, key=rank)


def test_the_nominal_plant_is_judged_by_default_at_the_goal_and_inf_turns_it_off():
    """``tune --monte-carlo`` without ``--nominal-error`` bounds the nominal plant at the page's goal,
    :data:`NOMINAL_ERROR` (3e-6 m); ``inf`` leaves it unjudged; a finite value is taken as it is."""
    import math

    from fjm_codegen.cli.tune import _nominal_error
    from fjm_codegen.design.robust_options import NOMINAL_ERROR

    assert NOMINAL_ERROR == 3e-6
    assert _nominal_error(None) == NOMINAL_ERROR
    assert _nominal_error(math.inf) is None
    assert _nominal_error(1e-5) == 1e-5
