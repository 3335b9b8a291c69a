"""Verification itself: its states test the law unclipped."""
import dataclasses
import tomllib

import numpy as np
import pytest

from fjm_codegen import config, emit
from fjm_codegen.harness import compile_emitted
from fjm_codegen.reference import ReferenceController
from fjm_codegen.verify import FAR_SHARE, SINGULAR_SHARE, TOLERANCE, sample_states, verify_controller

# A Spong-like single elastic joint: a 1 kg, 0.5 m rod, a light motor, a soft joint, a small motor.
ONE_LINK = """
[arm]
mass          = [1.0]
length        = [0.5]
com           = [0.25]
inertia       = [0.0208]
motor_inertia = [0.01]
stiffness     = [100.0]
torque_limit  = 5.0

[task.swing]
kind = "joint_angle"
q_d  = ["0.5*sin(t)"]
slow = { k = 5.0, C1 = -20.0 }
fast = { k = 10.0, C1 = -100.0 }
"""

# A light two-link arm (0.4 + 0.3 m) drawing a circle with its end effector.
TWO_LINK = """
[arm]
mass          = [1.0, 0.5]
length        = [0.4, 0.3]
com           = [0.2, 0.15]
inertia       = [0.0133, 0.00375]
motor_inertia = [0.02, 0.01]
stiffness     = [500.0, 300.0]
torque_limit  = 50.0

[task.reach]
kind = "end_effector"
x_d  = "0.3 + 0.1*cos(t)"
y_d  = "-0.3 + 0.1*sin(t)"
slow = { k = 5.0, C1 = -20.0 }
fast = { k = 10.0, C1 = -100.0 }
"""

CONFIGS = {
    "paper": lambda: config.load(),
    "one_link": lambda: config.from_dict(tomllib.loads(ONE_LINK), source="one_link.toml"),
    "two_link": lambda: config.from_dict(tomllib.loads(TWO_LINK), source="two_link.toml"),
    "three_link": lambda: config.load(config.preset_path("three_link")),
}
CASES = [("paper", "angle"), ("paper", "velocity"), ("paper", "ellipse"), ("one_link", "swing"),
         ("two_link", "reach"), ("three_link", "circle"), ("three_link", "level_tool")]
SAMPLES = 1000


# ---------------------------------------------------------------- the sampled states


@pytest.mark.parametrize("arm, name", CASES, ids=[f"{a}-{t}" for a, t in CASES])
def test_most_compared_torques_are_unsaturated(arm, name):
    """At least 80 % of the torques are compared before the clip, for any of these arms, and all agree."""
    cfg = CONFIGS[arm]()
    [controller] = emit.emit_all(cfg, tasks=[name])
    result = verify_controller(cfg, name, compile_emitted(controller), samples=SAMPLES, seed=5)
    assert result.unsaturated >= 0.8 * SAMPLES, result.summary()
    assert result.passed and result.max_error_unsaturated <= TOLERANCE, result.summary()
    if cfg.arm.n >= 2:  # the stretched poses are still there
        assert result.singular >= 0.15 * SAMPLES, result.summary()
    else:
        assert result.singular == 0


def _families(cfg, name, count=600, seed=2):
    ref = ReferenceController(cfg.arm, cfg.task(name), cfg.pinv)
    t, x, singular = sample_states(ref, count, np.random.default_rng(seed))
    parts = [ref.parts(t[i], x[i]) for i in range(count)]
    return ref, t, x, singular, parts


def test_families_of_states():
    """Shares of the families, the stretched poses (q = 0 among them) and the near-manifold deflection."""
    cfg = CONFIGS["paper"]()
    ref, t, x, singular, parts = _families(cfg, "ellipse")
    n, count = 2, len(t)
    K = np.asarray(cfg.arm.stiffness)
    q, q_m = x[:, :n], x[:, 2 * n:3 * n]
    assert abs(singular.mean() - SINGULAR_SHARE) < 0.05
    assert np.all(np.abs(q[singular, 1]) <= 1e-3)
    assert np.sum(singular & (q[:, 1] == 0)) > 0.3 * singular.sum()
    assert np.sum(np.all(q == 0, axis=1)) >= 5  # where the paper's ellipse starts and A has rank 1
    assert np.linalg.matrix_rank(parts[int(np.flatnonzero(np.all(q == 0, axis=1))[0])]["A"]) == 1
    # the deflection K (q_m - q) is within the limit of what the slow law asks for, except in the far-off family
    off = np.array([np.max(np.abs(K * (q_m[i] - q[i]) - parts[i]["e_s"])) for i in range(count)])
    near = off <= cfg.arm.torque_limit
    assert 1 - near.mean() <= FAR_SHARE + 0.03
    assert np.median(off) > 1e-3  # but not all on it: the fast law has something to do


def test_per_joint_torque_limits_are_respected():
    """A limit per joint (a tuple) is used per joint when the states are placed."""
    cfg = CONFIGS["paper"]()
    limits = (1000.0, 200.0)
    cfg = dataclasses.replace(cfg, arm=dataclasses.replace(cfg.arm, torque_limit=limits))
    _, _, _, _, parts = _families(cfg, "angle", count=300)
    unsaturated = [np.all(np.abs(p["u_raw"]) < limits) for p in parts]
    assert np.mean(unsaturated) >= 0.8

