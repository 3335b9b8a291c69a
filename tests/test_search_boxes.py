"""The robust tuner's boxes (:class:`SearchBoxes`) and its problems' memory of the controllers they have run.

A stage that comes back to a controller it has run (the same gains at the same estimator setting) gets its
evaluation without running the ensemble again; the tuner's history holds each controller once. Tiny problems:
one plant, 2 s runs of the ``fci`` loop.
"""

from __future__ import annotations

import dataclasses

import pytest

from fjm_codegen.config.schema import load, preset_path
from fjm_codegen.design.robust import (BANDWIDTH_FACTORS, PROCESS_NOISE_FACTORS, EstimatorSetting, RobustSearch,
                                       SearchBoxes, StartShaping, TuneError, _RobustProblem, robust_tune)
from fjm_codegen.model.plant import sample_plants
from fjm_codegen.sim.scenario import Scenario


def _problem(cfg):
    cfg = StartShaping.of(cfg.task("ellipse"), cfg.pinv).apply(cfg, "ellipse")
    base = Scenario.of(cfg, "ellipse", loop="fci", horizon=2.0)
    return _RobustProblem(base, sample_plants(cfg.uncertainty, 1, 0), RobustSearch(progress=False, delay_cases=()))


def test_a_controller_run_once_is_not_run_again_and_its_evaluation_is_the_runs(monkeypatch):
    import fjm_codegen.design.sweep as sweep

    runs = []
    real = sweep.evaluate_points
    monkeypatch.setattr(sweep, "evaluate_points", lambda spec, points, *a, **k: (runs.append(len(points)),
                                                                                real(spec, points, *a, **k))[1])
    cfg = load()
    prob = _problem(cfg)
    setting = EstimatorSetting.of(prob.base.loop.model)
    a, b = [20.0, -200.0, 10.0, -100.0], [30.0, -300.0, 10.0, -100.0]
    first = prob.evaluate([a, a, b], setting)
    assert first[0] is first[1] and first[0] is not first[2]
    assert len(prob.history) == 2 and runs == [2]  # two controllers x one plant ran
    again = prob.evaluate([b, a], setting)
    assert again[0] is first[2] and again[1] is first[0]
    assert len(prob.history) == 2 and runs == [2]  # nothing ran
    other = prob.evaluate([a], setting.but(process_noise=setting.process_noise * 3))[0]
    assert other is not first[0] and len(prob.history) == 3  # another setting is another controller
    assert runs == [2, 1] and other.percentile_error != first[0].percentile_error
    # what the memory returns is what a problem that never saw the controller measures
    fresh = _problem(cfg).evaluate([a], setting)[0]
    assert fresh.percentile_error == pytest.approx(first[0].percentile_error, rel=1e-12)
    assert fresh.peak_torque == pytest.approx(first[0].peak_torque, rel=1e-12)


def test_the_tuners_history_holds_each_controller_once():
    """One problem (one fast law, pose, disturbance model): every stage, the estimator passes that come back to
    the start's setting included, and the history has no repeat."""
    cfg = load()
    search = RobustSearch(monte_carlo=1, grid=2, max_evaluations=4, search_fast_law=False, choose_pose=False,
                          delay_cases=(), disturbance_models=("constant",), motor_scales=(1.0, 3.0),
                          start=StartShaping.of(cfg.task("ellipse"), cfg.pinv))
    result = robust_tune(Scenario.of(cfg, "ellipse", loop="fci", horizon=2.0), cfg.uncertainty, search)
    keys = [(e.gains(), e.setting) for e in result.history]
    assert len(keys) > 10
    assert len(set(keys)) == len(keys)


def test_the_boxes_centre_on_the_centre_and_keep_the_models_own_values():
    """A tuned loop's boxes centred on the preset's loop: the ranges are the preset's, and the tuned values are
    among those tried (a stage run alone from a tuned config, as ``benchmarks/nominal_stage.py`` does)."""
    preset = load(preset_path("paper"))
    centre = preset.loop("mcu")
    tuned = dataclasses.replace(centre, process_noise=7.0, disturbance_bandwidth=3.3, motor_disturbance_scale=30.0)
    boxes = SearchBoxes.of(preset, tuned, RobustSearch(grid=3), centre=centre)
    bw0, pn0 = centre.disturbance_bandwidth, centre.process_noise
    assert boxes.bandwidth_range == pytest.approx((bw0 * BANDWIDTH_FACTORS[0],
                                                   min(bw0 * BANDWIDTH_FACTORS[-1], centre.rate / 4)))
    assert boxes.noise_range == pytest.approx((pn0 * PROCESS_NOISE_FACTORS[0], pn0 * PROCESS_NOISE_FACTORS[-1]))
    assert 3.3 in boxes.bandwidths and 7.0 in boxes.noises and 30.0 in boxes.scales
    assert len(boxes.bandwidths) == 4 and len(boxes.noises) == 4  # the grid's 3 and the tuned one
    assert len(boxes.settings(EstimatorSetting.of(tuned))) == 16
    own = SearchBoxes.of(preset, tuned, RobustSearch(grid=3))  # centred on itself: the tuner's case
    assert own.noise_range == pytest.approx((7.0 * PROCESS_NOISE_FACTORS[0], 7.0 * PROCESS_NOISE_FACTORS[-1]))
    assert [b.option for b in boxes.bounds()] == ["--k-bounds", "--c1-bounds", "--fast-k-bounds",
                                                   "--fast-c1-bounds", "--bandwidth-bounds", "--process-noise-bounds"]


def test_the_boxes_name_the_disturbance_models_the_loops_own_first():
    """The models searched (and tried by the last stage, :func:`_nominal_stage`): by default the centre's and
    the following ones, the loop's own first; ``--disturbance-models`` alone when given; the loop's own alone
    when it estimates no disturbance."""
    preset = load(preset_path("paper"))
    centre = preset.loop("mcu")
    assert centre.disturbance_model == "constant"
    assert SearchBoxes.of(preset, centre, RobustSearch()).models == ("constant", "link_ramp")
    tuned = dataclasses.replace(centre, disturbance_model="link_ramp")
    assert SearchBoxes.of(preset, tuned, RobustSearch(), centre=centre).models == ("link_ramp", "constant")
    assert SearchBoxes.of(preset, tuned, RobustSearch()).models == ("link_ramp",)
    assert SearchBoxes.of(preset, centre, RobustSearch(disturbance_models=("link_ramp",))).models == ("link_ramp",)
    off = dataclasses.replace(centre, disturbance="none")
    assert SearchBoxes.of(preset, off, RobustSearch()).models == ("constant",)


@pytest.mark.parametrize("change, option", [
    (dict(deadzones=(0.9,)), "--deadzones"),
    (dict(bandwidth_bounds=(1.0, 1e5)), "--bandwidth-bounds"),
    (dict(process_noise_bounds=(0.0, 1.0)), "--process-noise-bounds"),
    (dict(friction_windows=(1e-4,)), "--friction-windows"),
    (dict(motor_scales=(0.0,)), "motor_scales"),
    (dict(fast_k_bounds=(5.0, 1.0)), "--fast-k-bounds"),
])
def test_a_bad_box_names_its_option(change, option):
    preset = load(preset_path("paper"))
    with pytest.raises(TuneError, match=f"^{option}"):
        SearchBoxes.of(preset, preset.loop("mcu"), RobustSearch(**change))
