"""The robust tuner's last stage with a bound on the nominal plant (``tune --monte-carlo N --nominal-error E``).

The bound does not rank the search: the stages run as without it, and a last stage starts from the cheapest
controller found. The nominal plant is judged on the median of ``NOMINAL_DRAWS`` runs (the loop's own
measurement, then ``NOMINAL_DITHER`` rad more noise on the angles), checked here against runs of the loop engine
made apart from the tuner. Three bounds on one tiny search (one plant, 2 s runs of the ``fci`` loop, a 2-point
lattice): one the cheapest controller meets (the stage stops there), one nothing meets (the cheapest is kept,
the summary names the closest) and one between the two (the cheapest within it is kept).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fjm_codegen.config.schema import load
from fjm_codegen.design.robust_options import StartShaping


#: The bandwidths searched (a 2-point lattice: these ends and the configured 10 Hz).
BANDWIDTHS = (0.5, 20.0)


def _tune(bound):
    from fjm_codegen.design.robust import RobustSearch, robust_tune
    from fjm_codegen.sim.scenario import Scenario

    cfg = load()
    search = RobustSearch(monte_carlo=1, grid=2, max_evaluations=8, search_fast_law=False, choose_pose=False,
                          k_bounds=(0.5, 500.0),
                          delay_cases=(), disturbance_models=("constant",), deadzones=(0.0, 0.3),
                          friction_windows=(0.1,), motor_scales=(1.0, 3.0), bandwidth_bounds=BANDWIDTHS,
                          nominal_error=bound,
                          start=StartShaping.of(cfg.task("ellipse"), cfg.pinv))
    return robust_tune(Scenario.of(cfg, "ellipse", loop="fci", horizon=2.0), cfg.uncertainty, search)


@pytest.fixture(scope="module")
def unmet():
    return _tune(1e-9)  # 2 s runs are still settling: no controller comes near


def _split(result):
    history = list(result.history)
    first = next(i for i, e in enumerate(history) if not math.isnan(e.nominal_error) or e.nominal_excess)
    return history[:first], history[first:]


def test_the_search_runs_as_without_the_bound_and_the_stage_starts_from_the_cheapest(unmet):
    search, stage = _split(unmet)
    assert search and stage
    assert all(math.isnan(e.nominal_error) and e.nominal_excess == 0 for e in search)
    cheapest = min((e for e in search if e.feasible), key=lambda e: e.cost)
    start = stage[0]
    assert start.gains() == cheapest.gains() and start.setting == cheapest.setting
    assert start.cost == pytest.approx(cheapest.cost, rel=1e-12)  # the same runs
    assert all(math.isfinite(e.nominal_error) for e in stage if e.feasible)


def test_the_nominal_error_is_the_median_of_the_exact_and_the_dithered_runs(unmet):
    """The stage's first candidate run apart: once with the loop's own measurement, four times with the
    dither's noise seeds, through the loop engine's batch API."""
    from fjm_codegen.design.closed_loop import METRICS
    from fjm_codegen.design.robust import NOMINAL_DITHER, NOMINAL_DRAWS, NOMINAL_SEED, _RobustProblem
    from fjm_codegen.design.robust_options import RobustSearch
    from fjm_codegen.design.sweep import evaluate_points
    from fjm_codegen.model.plant import nominal_theta, sample_plants
    from fjm_codegen.sim.scenario import Scenario

    _, stage = _split(unmet)
    start = stage[0]
    cfg = load()
    cfg = StartShaping.of(cfg.task("ellipse"), cfg.pinv).apply(cfg, "ellipse")
    base = Scenario.of(cfg, "ellipse", loop="fci", horizon=2.0)
    prob = _RobustProblem(base, sample_plants(cfg.uncertainty, 1, 0), RobustSearch(progress=False))
    spec = prob.scenario(start.setting)
    theta = nominal_theta(cfg.arm.n)[None, :]
    exact, _ = evaluate_points(spec, [start.gains()], theta, progress=False)
    k = NOMINAL_DRAWS - 1
    dithered, _ = evaluate_points(spec, np.tile(start.gains(), (k, 1)), np.tile(theta, (k, 1)), progress=False,
                                  seeds=np.arange(NOMINAL_SEED, NOMINAL_SEED + k), encoder_noise=NOMINAL_DITHER)
    col = METRICS.index("error_steady")
    errs = [exact[0, col], *dithered[:, col]]
    assert len(set(np.round(errs, 15))) > 1  # the dither moves the error: the runs differ
    assert start.nominal_error == pytest.approx(float(np.median(errs)), rel=1e-12)
    assert unmet.best.nominal_error == pytest.approx(start.nominal_error, rel=1e-12)


def test_a_bound_nothing_meets_keeps_the_cheapest_and_names_the_closest(unmet):
    search, stage = _split(unmet)
    cheapest = min((e for e in search if e.feasible), key=lambda e: e.cost)
    assert unmet.best.gains() == cheapest.gains() and unmet.best.setting == cheapest.setting
    assert unmet.nominal_met is False
    closest = min((e for e in stage if e.feasible), key=lambda e: e.nominal_error)
    assert unmet.nominal_closest.nominal_error == pytest.approx(closest.nominal_error, rel=1e-12)
    # the stage searched down from the cheapest's bandwidth to the bottom of the range, with each dead zone, and
    # the gains
    assert cheapest.bandwidth > BANDWIDTHS[0], "the cheapest controller is at the bottom of the bandwidths"
    assert min(e.bandwidth for e in stage) == BANDWIDTHS[0]
    assert {e.setting.deadzone for e in stage} == {0.0, 0.3}
    assert len({e.gains() for e in stage}) > 1
    text = unmet.summary()
    assert "no controller kept the nominal plant within 1e-09 (the median of 5 runs" in text
    assert f"has {closest.nominal_error:.3g} there" in text and "the cheapest one" in text


def test_a_bound_the_cheapest_meets_ends_the_stage_there(unmet):
    _, stage = _split(unmet)
    bound = stage[0].nominal_error * 1.01
    met = _tune(bound)
    _, stage_met = _split(met)
    assert len(stage_met) == 1 and met.nominal_met is True
    assert met.best.gains() == stage[0].gains() and met.best.nominal_error <= bound
    assert f"within {bound:g}" in met.summary() and "was above it" not in met.summary()


def test_a_bound_between_keeps_the_cheapest_controller_within_it(unmet):
    """The bound just above the best of the stage's first step (the cheapest's gains at the lower bandwidths
    and dead zones, which run the same whatever the bound), below the cheapest's own: the stage finds one
    within it and keeps the cheapest of those, and the summary says the cheapest controller was above it."""
    _, stage = _split(unmet)
    start = stage[0]
    ladder = []
    for e in stage:
        if e.gains() != start.gains() or (e.motor_scale, e.process_noise) != (start.motor_scale,
                                                                                start.process_noise):
            break
        ladder.append(e)
    lo, hi = min(e.nominal_error for e in ladder if e.feasible), start.nominal_error
    bound = lo * 1.0001
    if not bound < hi:
        pytest.fail(f"the lower bandwidths and dead zones found nothing below the cheapest's nominal error "
                    f"({lo:.4g} vs {hi:.4g})")
    met = _tune(bound)
    _, stage_met = _split(met)
    within = [e for e in stage_met if e.feasible and e.nominal_error <= bound]
    assert within and met.nominal_met is True
    assert met.best == min(within, key=lambda e: e.cost)
    assert met.best.cost >= stage_met[0].cost  # no cheaper than the cheapest controller of the search
    assert "was above it" in met.summary()


def test_the_stage_tries_each_disturbance_model_and_the_inertial_fits_at_the_cheapests_gains(unmet):
    """Run alone from the tiny search's cheapest controller (``constant``), with a bound at half its nominal
    error, in boxes naming both disturbance models: the
    stage runs the start's gains with each model at every bandwidth of its ladder and every dead zone, then the
    best of those with each inertial fit; what it keeps is the cheapest feasible controller within the bound
    of all it ran, and the closest is the feasible one of least excess."""
    from fjm_codegen.config.schema import preset_path
    from fjm_codegen.design.robust import NOMINAL_LADDER, RobustSearch, SearchBoxes, _nominal_stage, _RobustProblem
    from fjm_codegen.model.plant import sample_plants
    from fjm_codegen.sim.scenario import Scenario

    cfg = load()
    cfg = StartShaping.of(cfg.task("ellipse"), cfg.pinv).apply(cfg, "ellipse")
    base = Scenario.of(cfg, "ellipse", loop="fci", horizon=2.0)
    model = base.loop.model
    search = RobustSearch(progress=False, delay_cases=(), grid=2, deadzones=(0.0, 0.3), motor_scales=(1.0,),
                          bandwidth_bounds=BANDWIDTHS)
    boxes = SearchBoxes.of(load(preset_path("paper")), model, search)
    assert boxes.models == ("constant", "link_ramp") and boxes.inertial == ("adapted", "none")
    plants = sample_plants(cfg.uncertainty, 1, 0)
    cheapest = _split(unmet)[1][0]
    assert cheapest.setting.model == "constant" and cheapest.setting.inertial == "none"
    prob = _RobustProblem(base, plants, search, nominal_bound=cheapest.nominal_error / 2)
    start = prob.evaluate([cheapest.gains()], cheapest.setting)[0]
    assert start.feasible and start.nominal_excess > 0
    kept, closest = _nominal_stage(prob, start, boxes, budget=4)
    ran = {(e.setting.model, e.bandwidth, e.setting.deadzone) for e in prob.history if e.gains() == start.gains()}
    ladder = {e.bandwidth for e in prob.history if e.gains() == start.gains() and e.setting.model == "link_ramp"}
    assert len(ladder) == NOMINAL_LADDER and min(ladder) == pytest.approx(BANDWIDTHS[0], rel=1e-3)
    assert ran >= {(m, bw, z) for m in boxes.models for bw in ladder for z in boxes.zones}
    assert {e.setting.inertial for e in prob.history} == {"none", "adapted"}
    feasible = [e for e in prob.history if e.feasible]
    within = [e for e in feasible if e.nominal_excess == 0]
    if within:
        assert kept == min(within, key=lambda e: e.cost)
    else:
        assert kept.gains() == start.gains() and kept.setting == start.setting
    assert closest.nominal_excess == min(e.nominal_excess for e in feasible)
