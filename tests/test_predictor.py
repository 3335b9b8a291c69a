"""The stateful controller's predictor with the rigid-body terms frozen over a step (``predictor = "frozen"``).

``plant_function(frozen=True)`` takes the mass matrix, Coriolis and gravity at
an extra input ``x0``: at ``x0`` equal to the state's link part it must be the
plant itself, and elsewhere it must differ (the input is used). One frozen
RK4 step is compared with 50 RK4 steps of the exact plant (the reference).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from fjm_codegen.config import schema
from fjm_codegen.law.estimator import design, step_function
from fjm_codegen.model.plant import UNCERTAIN, plant_function

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = [None, ROOT / "tests" / "urdf" / "spatial3.toml"]


def _state(arm, rng, rate):
    n = arm.n
    K = np.asarray(arm.stiffness, dtype=float)
    q, dq = rng.uniform(-1, 1, n), rng.normal(0, rate, n)
    return np.concatenate([q, dq, q + rng.normal(0, 20, n) / K, dq + rng.normal(0, 200, n) / K])


@pytest.mark.parametrize("path", CONFIGS, ids=["paper", "spatial3"])
def test_frozen_plant_at_its_own_state_is_the_plant(path):
    arm = schema.load(path).arm
    n = arm.n
    exact = plant_function(arm, disturbance=True)
    frozen = plant_function(arm, disturbance=True, frozen=True)
    theta = np.ones(len(UNCERTAIN) * n)
    rng = np.random.default_rng(1)
    for _ in range(10):
        x, u, d = _state(arm, rng, 2.0), rng.normal(0, 20, n), rng.normal(0, 2, 2 * n)
        want = np.array(exact(x, u, theta, d)).ravel()
        got = np.array(frozen(x, u, theta, d, x[:2 * n])).ravel()
        assert np.max(np.abs(got - want)) <= 1e-12 * max(1.0, np.max(np.abs(want)))
        moved = np.array(frozen(x, u, theta, d, x[:2 * n] + 0.1)).ravel()
        assert np.max(np.abs(moved[n:2 * n] - want[n:2 * n])) > 1e-3  # the rigid-body terms come from x0
        np.testing.assert_array_equal(moved[2 * n:], want[2 * n:])  # the motors never see the link's inertia


def test_frozen_step_stays_within_a_twentieth_of_a_20_bit_count_on_the_paper_arm():
    """Paper arm, 1 kHz, link rates N(0, 2^2) rad/s: measured 1.3e-7 rad (the full RK4 step: 1.2e-9)."""
    arm = schema.load().arm
    n, T = arm.n, 1e-3
    frozen = step_function(arm, T, 1, disturbance=True, predictor="frozen")
    fine = step_function(arm, T, 50, disturbance=True)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(40):
        x = np.concatenate([_state(arm, rng, 2.0), rng.normal(0, 2, 2 * n)])
        a = rng.normal(0, 20, n)
        err = np.array(frozen(x, a)).ravel() - np.array(fine(x, a)).ravel()
        worst = max(worst, float(np.max(np.abs(err[:n]))), float(np.max(np.abs(err[2 * n:3 * n]))))
    lsb = 2 * np.pi / 2 ** 20
    assert 1e-9 < worst <= lsb / 20


def test_frozen_predictor_is_what_the_estimator_designs_with():
    cfg = schema.load()
    loop = dataclasses.replace(cfg.loop("fci"), predictor="frozen")
    est = design(cfg.arm, loop)
    assert est.loop.predictor == "frozen"
    poles = np.abs(est.poles)
    assert np.all(poles < 1.0)
    rk4 = design(cfg.arm, cfg.loop("fci"))
    # the linearisation at rest is that of the same plant: the two designs' poles agree closely
    np.testing.assert_allclose(np.sort(poles), np.sort(np.abs(rk4.poles)), rtol=1e-3, atol=1e-4)
