"""A stateful controller for an arm with motor Coulomb friction (``[arm] motor_coulomb``, as ``identify``
writes it), at the default ``coulomb_smoothing`` of 1e-3 rad/s, in the 1 kHz ``fci`` loop.

The friction's slope at rest, ``f_c / s``, decays a motor's rate at ``f_c / (s J)`` = 7400 /s for 1 N m on
the paper's 0.135 kg m^2 rotor: an explicit RK4 step of 1 ms holds about 2.8, so the prediction diverged
within a few samples and every later step returned ``FJM_ERR_NONFINITE_OUTPUT`` with zero torque (the arm
lost), even with the friction in both the plant and the model. The predictor now smooths the Coulomb part
over ``max(s, f_c h / J)`` (``predictor_smoothing``) and the Kalman gain is designed without it.
"""
from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from fjm_codegen.law.estimator import design, predictor_smoothing, step_function
from fjm_codegen.sim.simulate import simulate

#: The delay-tolerant random-walk robust fci controller of docs/robustness.md (``--disturbance-models constant``,
#: corrected fast law).
TUNED = dict(slow=(47.24370448, -325.340056), fast=(1.338884703, -1.205278503))


def _arm(paper, coulomb=1.0, viscous=0.5):
    return dataclasses.replace(paper.arm, motor_coulomb=(coulomb, coulomb), motor_viscous=(viscous, viscous))


def _tuned(paper, arm):
    from fjm_codegen.config.schema import Gains

    task = dataclasses.replace(paper.task("ellipse"), fast_law="corrected", slow=Gains(*TUNED["slow"]),
                               fast=Gains(*TUNED["fast"]))
    return dataclasses.replace(paper, arm=arm, tasks={**paper.tasks, "ellipse": task})


def test_predictor_smoothing_keeps_the_rk4_step_in_its_stable_region(paper):
    """The smoothing: f_c h / J where that exceeds the arm's (1 N m, 1 ms, 0.135 and 0.15 kg m^2: the stiffer
    rotor sets it), the arm's otherwise; and the linearised decay of a motor's rate over one step is then at
    most 1 (explicit RK4 is stable to about 2.79)."""
    arm = _arm(paper)
    assert predictor_smoothing(arm, 1e-3) == pytest.approx(1.0 * 1e-3 / 0.135, rel=1e-12)
    assert predictor_smoothing(arm, 1e-5) == arm.coulomb_smoothing
    assert predictor_smoothing(paper.arm, 1e-3) == paper.arm.coulomb_smoothing  # no Coulomb friction
    s = predictor_smoothing(arm, 1e-3)
    decay = max(c / (s * j) for c, j in zip(arm.motor_coulomb, arm.motor_inertia)) * 1e-3
    assert decay <= 1.0 + 1e-12


def test_the_prediction_stays_bounded_near_rest(paper):
    """1000 predictions of the fci predictor (one RK4 step of 1 ms) from the arm hanging at rest, the motors
    turning at 1e-3 rad/s: bounded and settling (the rates below 1e-3 rad/s at the end). With the arm's own
    smoothing the same steps overflow: the reason for :func:`predictor_smoothing`."""
    arm = _arm(paper)
    phi = step_function(arm, 1e-3, 1)
    x = np.zeros(8)
    x[6:] = 1e-3
    for _ in range(1000):
        x = np.array(phi(x, np.zeros(2))).ravel()
    assert np.all(np.isfinite(x)) and np.max(np.abs(x[4:])) < 1e-3, x

    # the same step with the arm's 1e-3 rad/s, written without the predictor's smoothing
    from fjm_codegen.model.plant import UNCERTAIN, plant_function

    f = plant_function(arm)
    z, a = ca.SX.sym("z", 8), ca.DM.zeros(2)
    theta = ca.DM.ones(len(UNCERTAIN) * 2)
    h = 1e-3
    k1 = f(z, a, theta)
    k2 = f(z + h / 2 * k1, a, theta)
    k3 = f(z + h / 2 * k2, a, theta)
    k4 = f(z + h * k3, a, theta)
    raw = ca.Function("raw", [z], [z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
    y = np.zeros(8)
    y[6:] = 1e-3
    with np.errstate(all="ignore"):
        for _ in range(50):
            y = np.array(raw(y)).ravel()
    assert not (np.all(np.isfinite(y)) and np.max(np.abs(y[4:])) < 1e-3), y


def test_the_gain_is_designed_without_the_coulomb_slope(paper):
    """The estimator of an arm with Coulomb friction has the gain of the same arm without it (the viscous
    friction stays in the design)."""
    loop = paper.loop("fci")
    with_coulomb = design(_arm(paper), loop)
    without = design(_arm(paper, coulomb=0.0), loop)
    np.testing.assert_allclose(with_coulomb.gain, without.gain, rtol=1e-9, atol=1e-12)
    assert not np.allclose(design(_arm(paper, viscous=0.0), loop).gain, without.gain, rtol=1e-6)


@pytest.mark.parametrize("coulomb", [1.0, 2.0])
def test_the_fci_controller_keeps_an_arm_with_coulomb_friction(paper, coulomb):
    """The tuned fci gains (the preset's fci loop), told the friction, on a plant with it (0.5 N m s/rad viscous,
    default smoothing): ok, no error status, steady error below 1e-4 m, the delay cases' bound (measured
    1.6e-5 m for 1 N m and 5.2e-5 m for 2 N m, against 5.3e-6 m without friction: the law's compensation
    switches with the sign of the estimated motor rate). It was lost, every sample after the 14th an error,
    before the predictor's smoothing."""
    cfg = _tuned(paper, _arm(paper, coulomb=coulomb))
    run = simulate(cfg, "ellipse", loop=cfg.loop("fci"), horizon=10.0, plant=cfg.arm)
    assert run.verdict == "ok", run.verdict
    assert np.all(run.status == 0)
    assert run.metrics["error_steady"] < 1e-4, run.metrics["error_steady"]


def test_the_paper_gains_saturate_but_are_not_lost(paper):
    """The paper's gains are too fast for 1 kHz (saturated without friction too); with Coulomb friction the
    controller still computes every torque (no error status) instead of losing the arm."""
    cfg = dataclasses.replace(paper, arm=_arm(paper))
    run = simulate(cfg, "ellipse", loop=cfg.loop("fci"), horizon=3.0, plant=cfg.arm)
    assert np.all(run.status == 0), np.unique(run.status)
    assert run.verdict != "lost"
