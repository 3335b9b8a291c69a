"""The estimator's process noise, ``[loop.NAME] process_noise``: what the Kalman gain is designed for, and what
it buys a controller whose torque reaches the arm a sample later than it was built for.

The design is checked against SciPy's Riccati solution written out here for the same model; the closed-loop
figures are of the compiled stateful C on the loop engine (the ellipse, 10 s from rest, nominal plant, ``fci``
built for one sample of delay, the torque reaching the arm two samples late).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fjm_codegen.config.schema import Gains, load, preset_path
from fjm_codegen.design.robust import StartShaping
from fjm_codegen.law.estimator import design
from fjm_codegen.sim.simulate import simulate
from kalman_check import fci_config, fci_header, kalman_gain

#: Gains of a delay-tolerant robust fci tune (corrected fast law, with the tuner's start-up shaping), the
#: estimator designed on the path.
GAINS = (Gains(47.24, -325.3), Gains(1.339, -1.205))
POSE = (0.259, 2.637)


def _config(process_noise: float, disturbance: str = "estimated", bandwidth: float = 10.0):
    cfg = load(preset_path("paper"))
    task = dataclasses.replace(cfg.task("ellipse"), fast_law="corrected")
    cfg = dataclasses.replace(cfg, tasks={**cfg.tasks, "ellipse": task}).with_gains("ellipse", *GAINS)
    cfg = StartShaping.of(cfg.task("ellipse"), cfg.pinv).apply(cfg, "ellipse")  # as the robust tuner writes it
    loop = dataclasses.replace(cfg.loop("fci"), process_noise=process_noise, disturbance=disturbance,
                               disturbance_bandwidth=bandwidth, estimator_pose=POSE)
    return dataclasses.replace(cfg, loops={**cfg.loops, "fci": loop})


def test_gain_is_the_kalman_gain_for_that_process_noise():
    """Without disturbance states the gain is the steady Kalman gain of the period's linearisation at the pose,
    for a white torque of ``process_noise`` N m on every link and motor (:func:`kalman_check.kalman_gain`)."""
    for noise in (1.0, 10.0):
        cfg = _config(noise, disturbance="none")
        arm, loop = cfg.arm, cfg.loop("fci")
        est = design(arm, loop)
        L = kalman_gain(arm, loop, POSE)
        np.testing.assert_allclose(est.gain, L, rtol=1e-6, atol=1e-9 * np.max(np.abs(L)))
        assert est.torque_noise == noise
    # more process noise: the estimate moves further towards each measured angle
    lo, hi = (design(_config(v, "none").arm, _config(v, "none").loop("fci")) for v in (1.0, 10.0))
    rows = list(lo.measured)
    assert np.all(np.diag(hi.gain[rows]) > np.diag(lo.gain[rows]))


def test_more_process_noise_keeps_a_late_torque_on_the_path():
    """Built for one sample of delay, the torque reaching the arm two samples late: with the default process
    noise (1 N m) the disturbance estimate takes the late torque for a disturbance and the steady error is
    7e-5 m; with 10 N m the state estimate follows the encoders and it is 4e-6 m (measured). On time, both
    stay within 5e-6 m."""
    late = {v: simulate(_config(v), "ellipse", loop="fci", horizon=10.0, plant_delay=2) for v in (1.0, 10.0)}
    assert all(r.verdict == "ok" for r in late.values())
    assert late[10.0].metrics["error_steady"] < 1e-5, late[10.0].metrics["error_steady"]
    assert late[1.0].metrics["error_steady"] > 3e-5, late[1.0].metrics["error_steady"]
    on_time = simulate(_config(10.0), "ellipse", loop="fci", horizon=10.0)
    assert on_time.verdict == "ok" and on_time.metrics["error_steady"] < 5e-6


def test_header_states_the_process_noise(tmp_path):
    path = fci_config(tmp_path, "noise", "process_noise = 12.5\n")
    assert load(path).loop("fci").process_noise == 12.5
    header = fci_header(tmp_path, path)
    assert "a disturbance torque of 12.5 N m ([loop] process_noise)" in header


@pytest.mark.parametrize("value", [1.0, 10.0])
def test_describe_names_a_process_noise_off_the_default(value):
    line = _config(value).loop("fci").describe_disturbance()
    assert ("process noise 10 N m" in line) == (value != 1.0), line
