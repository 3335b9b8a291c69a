"""Identification pieces: the regressor against Newton-Euler, base parameters, filtering, the arm written back.

The whole loop (excite, simulate, identify, generate, closed loop) is in
tests/test_identify_pipeline.py.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fjm_codegen.ident import identify
from fjm_codegen.check import reference
from fjm_codegen.ident import regressor


def rough(arm):
    n = arm.n
    return dataclasses.replace(arm, motor_viscous=(1.5,) * n, motor_coulomb=(2.0,) * n, joint_damping=(0.3,) * n,
                               coulomb_smoothing=0.01)


@pytest.mark.parametrize("preset", ["paper", "three_link"])
def test_regressor_matches_newton_euler(preset, request, rng):
    """``Y theta - y`` is the residual of the motor and link equations written out with Newton-Euler."""
    arm = rough(request.getfixturevalue(preset).arm)
    n = arm.n
    lay = regressor.layout(arm)
    sig = rng.normal(size=(40, 7 * n))
    Y, y = regressor.stacked(arm, sig)
    res = (Y @ lay.of(arm) - y).reshape(40, 2 * n)
    K, J, Dj = (np.asarray(v) for v in (arm.stiffness, arm.motor_inertia, arm.joint_damping))
    for k in range(40):
        q, dq, ddq, qm, dqm, ddqm, u = np.split(sig[k], 7)
        d, dd = qm - q, dqm - dq
        motor = J * ddqm + K * d + Dj * dd + reference.motor_friction(arm, dqm) - u
        link = reference.mass_matrix(arm, q) @ ddq + reference.bias(arm, q, dq) - K * d - Dj * dd
        np.testing.assert_allclose(res[k], np.r_[motor, link], rtol=1e-10, atol=1e-9)


def test_two_link_base_parameters_are_the_known_combinations(paper):
    """m1 c1^2 + I1 + m2 l1^2, m2 c2^2 + I2, (m1 c1 + m2 l1), m2 c2 (NOTES; g and l1 known)."""
    arm = dataclasses.replace(paper.arm, mass=(7.0, 5.0), com=(0.25, 0.2), inertia=(0.5, 0.3))
    base = regressor.base_parameters(arm)
    (m1, m2), (c1, c2), (I1, I2), l1 = arm.mass, arm.com, arm.inertia, arm.length[0]
    expected = {"I1 + m1 c1^2 + 0.36 m2": m1 * c1 ** 2 + I1 + m2 * l1 ** 2, "I2 + m2 c2^2": m2 * c2 ** 2 + I2,
                "m1 c1 + 0.6 m2": m1 * c1 + m2 * l1, "m2 c2": m2 * c2}
    got = dict(zip(base.names, base.of(regressor.standard_parameters(arm))))
    assert set(got) == set(expected)
    for name, value in expected.items():
        assert got[name] == pytest.approx(value, rel=1e-12)


def test_filter_differentiates_without_lag():
    """A 2 Hz sine at 1 kHz: angle, rate, acceleration within 1e-5, 1e-5 and 1e-3 relative (a lag of one
    sample would be 1.3e-2)."""
    t = np.arange(3000) / 1000.0
    w = 2 * np.pi * 2.0
    q = np.column_stack([np.sin(w * t), np.cos(w * t)])
    log = identify.Log(t=t, q=q, qm=q, u=np.zeros_like(q))
    sig = identify.prepare(log, cutoff=40.0)
    tk = sig.t
    n = 2
    np.testing.assert_allclose(sig.values[:, 0], np.sin(w * tk), atol=1e-5)
    np.testing.assert_allclose(sig.values[:, n], w * np.cos(w * tk), atol=1e-5 * w)
    np.testing.assert_allclose(sig.values[:, 2 * n], -w * w * np.sin(w * tk), atol=1e-3 * w * w)


def test_arm_written_back_reproduces_the_combinations(paper, rng):
    """Any physical combinations map to an arm with exactly those D(q) and G(q), masses kept when possible."""
    lay = regressor.layout(paper.arm)
    determined = np.ones(lay.size, bool)
    for scale in ([1.0, 1.0, 1.0, 1.0], [1.3, 1.6, 0.8, 0.7], [0.9, 3.5, 1.0, 2.0]):
        true = dataclasses.replace(paper.arm, com=(0.3 * scale[0], min(0.6, 0.3 * scale[1])),
                                   inertia=(0.72 * scale[2], 0.72 * scale[3]))
        theta = lay.of(true)
        arm = identify.arm_from(paper.arm, lay, theta, determined)
        assert all(0 <= c <= l for c, l in zip(arm.com, arm.length)) and min(arm.inertia) > 0
        for _ in range(20):
            q = rng.uniform(-np.pi, np.pi, 2)
            np.testing.assert_allclose(reference.mass_matrix(arm, q), reference.mass_matrix(true, q), rtol=1e-9)
            np.testing.assert_allclose(reference.bias(arm, q, np.zeros(2)), reference.bias(true, q, np.zeros(2)),
                                       rtol=1e-9, atol=1e-9)
    # with the nominal masses the first case keeps them
    arm = identify.arm_from(paper.arm, lay, lay.of(paper.arm), determined)
    assert arm.mass == paper.arm.mass and arm.com == pytest.approx(paper.arm.com)


def test_undetermined_parameters_keep_nominal_values(paper):
    lay = regressor.layout(paper.arm)
    theta = lay.of(paper.arm).copy()
    theta[lay.group("stiffness")] = [9000.0, 11000.0]
    theta[lay.group("motor_viscous")] = [2.0, -0.1]
    determined = np.ones(lay.size, bool)
    determined[lay.group("stiffness").start] = False
    arm = identify.arm_from(paper.arm, lay, theta, determined)
    assert arm.stiffness == (10000.0, 11000.0) and arm.motor_viscous == (2.0, 0.0)
