"""``[loop.NAME] motor_disturbance_scale``: the motor-side disturbances' random-walk intensity over the link
side's. The design is checked against SciPy's Riccati solution written out here for the same model, the time
constants per side against the definition, and the effect on unknown motor friction through the compiled
stateful C (the ellipse, 10 s from rest, ``fci``, four plants with friction only).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fjm_codegen.config.schema import Gains, load, preset_path
from fjm_codegen.config.uncertainty import RELATIVE
from fjm_codegen.design.robust import StartShaping
from fjm_codegen.law.estimator import design
from fjm_codegen.model.plant import sample_plants
from fjm_codegen.sim.simulate import simulate
from kalman_check import fci_config, fci_header, kalman_gain

POSE = (0.259, 2.637)


def _config(scale: float, bandwidth: float = 20.0):
    cfg = load(preset_path("paper"))
    task = dataclasses.replace(cfg.task("ellipse"), fast_law="corrected")
    cfg = dataclasses.replace(cfg, tasks={**cfg.tasks, "ellipse": task})
    cfg = cfg.with_gains("ellipse", Gains(47.24, -325.3), Gains(1.339, -1.205))
    cfg = StartShaping.of(cfg.task("ellipse"), cfg.pinv).apply(cfg, "ellipse")
    loop = dataclasses.replace(cfg.loop("fci"), process_noise=30.0, disturbance_bandwidth=bandwidth,
                               estimator_pose=POSE, motor_disturbance_scale=scale)
    return dataclasses.replace(cfg, loops={**cfg.loops, "fci": loop})


def test_gain_is_the_kalman_gain_with_the_motor_side_scaled():
    """The gain is the steady Kalman gain with the link-side disturbances' intensity q_d and the motor side's
    ``scale * q_d`` (q_d as the design found it for the bandwidth)."""
    for scale in (1.0, 10.0):
        cfg = _config(scale)
        arm, loop = cfg.arm, cfg.loop("fci")
        est = design(arm, loop)
        L = kalman_gain(arm, loop, POSE, est.disturbance_noise)
        np.testing.assert_allclose(est.gain, L, rtol=1e-5, atol=1e-8 * np.max(np.abs(L)))


def test_the_bandwidth_stays_the_slowest_sides_and_the_motor_side_is_faster():
    """The slower side follows a step within the bandwidth's time constant, to a whole sample (the time
    constants count samples of 1 ms); the motor side gets faster with the scale."""
    target, period = 1.0 / (2 * np.pi * 20.0), 1e-3
    one, ten = (design(_config(s).arm, _config(s).loop("fci")) for s in (1.0, 10.0))
    for est in (one, ten):
        assert target - period <= max(est.side_time_constants) <= target, est.side_time_constants
    assert ten.side_time_constants[1] < one.side_time_constants[1]


def test_a_faster_motor_side_follows_unknown_friction():
    """Four plants with only the unknown motor friction (viscous and Coulomb as the preset's [uncertainty]):
    at a motor-side intensity 10 times the link side's, every plant's steady error is at least 25 % below the
    one with both sides alike (measured: 5.4e-5 -> 3.1e-5 m on the worst)."""
    cfg = _config(1.0)
    u = dataclasses.replace(cfg.uncertainty, encoder_noise=0.0, **{k: (0.0,) * cfg.arm.n for k in RELATIVE})
    plants = sample_plants(u, 4, 1000)
    errors = {}
    for scale in (1.0, 10.0):
        c = _config(scale)
        errors[scale] = np.array([simulate(c, "ellipse", loop="fci", horizon=10.0, theta=tuple(th.tolist()))
                                  .metrics["error_steady"] for th in plants.theta])
    assert np.all(errors[10.0] < 0.75 * errors[1.0]), errors


def test_header_states_the_motor_side(tmp_path):
    path = fci_config(tmp_path, "scale", "motor_disturbance_scale = 10.0\n")
    assert load(path).loop("fci").motor_disturbance_scale == 10.0
    header = fci_header(tmp_path, path)
    assert "The motor-side intensity is 10 times the link side's ([loop] motor_disturbance_scale)" in header
    assert load(path).loop("fci").describe_disturbance().endswith("motor side x10")


@pytest.mark.parametrize("scale", [1.0, 10.0])
def test_the_robust_config_writer_names_a_scale_off_the_configured(scale, tmp_path):
    from fjm_codegen.design.robust import EstimatorSetting, RobustEvaluation, RobustResult, robust_config_text

    def ev(s):
        return RobustEvaluation(1.0, -2.0, 3.0, -4.0, EstimatorSetting(10.0, 1.0, s), 1e-5, 1e-5, 1e-5, 1e-5, 100.0,
                                0.0, True, fast_law="corrected")

    result = RobustResult(task="ellipse", loop="fci", best=ev(scale), configured=ev(1.0),
                          nominal={"error_steady": 1e-6}, plants=2, percentile=95.0, horizon=10.0,
                          uncertainty="u", seed=0, fast_law="corrected")
    text = robust_config_text(preset_path("paper"), result)
    assert ("motor_disturbance_scale = 10.0" in text) == (scale == 10.0)
