"""Motor friction and joint damping: plant, law and reference against independent NumPy.

The plant's right-hand side is checked against the equations written out here
with the Newton-Euler mass matrix and bias of :mod:`fjm_codegen.check.reference`; the
symbolic law against the NumPy reference law; a frictionless arm gives the same
C as before friction existed; and the compensation is judged in closed loop:
with friction in the plant and in the model the tracking is what the
frictionless arm gets, without the compensation it is clearly worse.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fjm_codegen.config import schema as config
from fjm_codegen.law import uk as law
from fjm_codegen.model import planar as model
from fjm_codegen.model import plant
from fjm_codegen.check import reference
from fjm_codegen.codegen.emit import emit_controller
from fjm_codegen.sim.simulate import numpy_plant, simulate

FRICTION = dict(motor_viscous=(3.0, 2.0), motor_coulomb=(4.0, 3.0), joint_damping=(0.5, 0.3))


@pytest.fixture(scope="module")
def rough(paper):
    """The paper's config with motor friction and joint damping on both links."""
    return dataclasses.replace(paper, arm=dataclasses.replace(paper.arm, coulomb_smoothing=0.05, **FRICTION))


def by_hand(arm, x, u):
    """The plant written out: D q'' + C q' + G = K d + D_j d', J q_m'' + K d + D_j d' + F(q_m') = u."""
    n = arm.n
    q, dq, qm, dqm = np.split(np.asarray(x, dtype=float), 4)
    joint = np.asarray(arm.stiffness) * (qm - q) + np.asarray(arm.joint_damping) * (dqm - dq)
    friction = (np.asarray(arm.motor_viscous) * dqm
                + np.asarray(arm.motor_coulomb) * np.tanh(dqm / arm.coulomb_smoothing))
    ddq = np.linalg.solve(reference.mass_matrix(arm, q), joint - reference.bias(arm, q, dq))
    ddqm = (np.asarray(u) - joint - friction) / np.asarray(arm.motor_inertia)
    assert ddq.shape == (n,)
    return np.r_[dq, ddq, dqm, ddqm]


def test_config_reads_friction_keys(paper):
    text = config.preset_path("paper").read_text().replace(
        "gravity       = 9.81",
        "gravity = 9.81\nmotor_viscous = [3.0, 2.0]\nmotor_coulomb = [4, 3]\njoint_damping = [0.5, 0.0]\n"
        "coulomb_smoothing = 0.01")
    import tomllib

    arm = config.from_dict(tomllib.loads(text)).arm
    assert arm.motor_viscous == (3.0, 2.0) and arm.motor_coulomb == (4.0, 3.0)
    assert arm.joint_damping == (0.5, 0.0) and arm.coulomb_smoothing == 0.01 and arm.has_friction
    assert paper.arm.motor_viscous == (0.0, 0.0) and paper.arm.coulomb_smoothing == 1e-3
    assert not paper.arm.has_friction


def test_plant_friction_matches_numpy(rough, rng):
    arm = rough.arm
    f = plant.plant_function(arm)
    ones = np.ones(len(plant.UNCERTAIN) * arm.n)
    for _ in range(100):
        x = np.r_[rng.uniform(-3, 3, 2), rng.normal(size=2), rng.uniform(-3, 3, 2), rng.normal(0, 0.1, 2)]
        u = rng.normal(0, 50, 2)
        expected = by_hand(arm, x, u)
        np.testing.assert_allclose(np.array(f(x, u, ones)).ravel(), expected, rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(numpy_plant(arm, x, u), expected, rtol=1e-10, atol=1e-9)
    # the friction terms are really there: the frictionless plant differs by F / J at the motor
    x = np.r_[0.1, 0.2, 0.3, 0.4, 0.1, 0.2, 1.0, -2.0]
    bare = dataclasses.replace(arm, motor_viscous=(0, 0), motor_coulomb=(0, 0), joint_damping=(0, 0))
    diff = by_hand(arm, x, [0, 0]) - np.array(plant.plant_function(bare)(x, [0, 0], ones)).ravel()
    friction = np.array([3.0 * 1.0 + 4.0 * np.tanh(1.0 / 0.05), 2.0 * -2.0 + 3.0 * np.tanh(-2.0 / 0.05)])
    damping = np.array([0.5, 0.3]) * (x[6:] - x[2:4])
    np.testing.assert_allclose(diff[6:], -(friction + damping) / np.asarray(arm.motor_inertia), rtol=1e-12)


@pytest.mark.parametrize("task", ["angle", "velocity", "ellipse"])
@pytest.mark.parametrize("fast_law", ["paper", "corrected"])
def test_law_with_friction_matches_reference(rough, task, fast_law, rng):
    task_obj = dataclasses.replace(rough.task(task), fast_law=fast_law)
    build = law.build_law(model.derive(rough.arm), task_obj, rough.pinv)
    f = build.function()
    ref = reference.ReferenceController(rough.arm, task_obj, rough.pinv)
    bare = dataclasses.replace(rough.arm, motor_viscous=(0, 0), motor_coulomb=(0, 0), joint_damping=(0, 0))
    f_bare = law.build_law(model.derive(bare), task_obj, rough.pinv).function()
    worst = 0.0
    for _ in range(200):
        q = rng.uniform(-1, 1, 2)
        dq = rng.normal(0, 1, 2)
        x = np.r_[q, dq, q + rng.normal(0, 1e-3, 2), dq + rng.normal(0, 0.1, 2)]
        t = rng.uniform(0, 10)
        u_raw = np.array(f(t, x)[1]).ravel()
        expected = ref.parts(t, x)["u_raw"]
        np.testing.assert_allclose(u_raw, expected, rtol=1e-8, atol=1e-7 * (1 + np.abs(expected).max()))
        worst = max(worst, np.abs(u_raw - np.array(f_bare(t, x)[1]).ravel()).max())
    assert worst > 1.0  # the friction changes the torque by more than a newton metre somewhere


def test_zero_friction_gives_the_same_c(paper):
    zero = dataclasses.replace(paper.arm, motor_viscous=(0.0, 0.0), motor_coulomb=(0.0, 0.0),
                               joint_damping=(0.0, 0.0), coulomb_smoothing=0.5)
    for task in paper.tasks:
        a = emit_controller(law.build_law(model.derive(paper.arm), paper.task(task), paper.pinv), "double", "x")
        b = emit_controller(law.build_law(model.derive(zero), paper.task(task), paper.pinv), "double", "x")
        assert a.files == b.files
    ones = np.ones(len(plant.UNCERTAIN) * 2)
    assert plant.plant_function(paper.arm).serialize() == plant.plant_function(zero).serialize()
    del ones


@pytest.mark.parametrize("task, fast_law, damping, close, gain", [
    ("velocity", "paper", (0.5, 0.3), 1.1, 3.0),
    ("ellipse", "corrected", (0.0, 0.0), 2.0, 100.0),
])
def test_law_compensates_friction(paper, task, fast_law, damping, close, gain):
    """Steady error (max over [T/2, T]) at 10 kHz, Coulomb smoothing 1e-3 rad/s.

    With friction in the plant and in the model it is within ``close`` times
    the frictionless arm's; the controller built without friction, on the
    same plant, is worse by more than ``gain``. The corrected fast law is
    accurate enough to show the joint damping's link-side torque
    ``D_j (q_m' - q')``, which the slow model leaves out (docs/identification.md),
    so it is judged on motor friction alone.
    """
    cfg = dataclasses.replace(paper, tasks={task: dataclasses.replace(paper.task(task), fast_law=fast_law)})
    arm = dataclasses.replace(paper.arm, motor_viscous=FRICTION["motor_viscous"],
                              motor_coulomb=FRICTION["motor_coulomb"], joint_damping=damping)
    rough = dataclasses.replace(cfg, arm=arm)
    horizon = 10.0
    bare = simulate(cfg, task, rate=10000, horizon=horizon).metrics["error_steady"]
    comp = simulate(rough, task, rate=10000, horizon=horizon).metrics["error_steady"]
    uncomp = simulate(cfg, task, rate=10000, horizon=horizon, plant=arm).metrics["error_steady"]
    assert comp <= close * bare, (comp, bare)
    assert uncomp > gain * max(comp, bare), (uncomp, comp, bare)
