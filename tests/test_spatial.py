"""The spatial model of URDF arms (fjm_codegen/model/spatial.py) against independent computations.

- The paper's 2-link arm written as a URDF (tests/urdf/paper_arm.urdf) gives
  the planar Lagrangian model's M, C q' + G and tip position within 1e-12.
- On a 3-joint spatial URDF (tests/urdf/spatial3.urdf: tilted axes, rotated
  frames, full inertia tensors in rotated inertial frames, a fixed flange in
  the chain, a prismatic finger off it, a continuous joint) the CasADi model
  gives Pinocchio's M (CRBA), C q' + G (RNEA), tip placement, frame Jacobian
  and J' q' within 1e-12 relative, and the CasADi plant gives Pinocchio's
  forward dynamics (ABA) at the link torques ``K (q_m - q)``.
- The same on the Franka Panda when ``example_robot_data`` is installed.
"""
from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from fjm_codegen.check import reference as ref
from fjm_codegen.config import schema
from fjm_codegen.model import planar
from fjm_codegen.model.constraints import tip_quantities
from fjm_codegen.model.plant import UNCERTAIN, plant_function

pin = pytest.importorskip("pinocchio")

URDF = Path(__file__).parent / "urdf"
PANDA_EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "panda"
TOL = 1e-12


def rel(a, b) -> float:
    """Largest entry of |a - b| relative to max(1, max |b|)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


def model_function(model) -> ca.Function:
    """``(q, q') -> (M, C q' + G, tip, J, J' q', R_tip)`` of the CasADi model."""
    p = model.end_effector()
    J = ca.jacobian(p, model.q)
    Jdq = ca.jtimes(ca.mtimes(J, model.dq), model.q, model.dq)
    outs = [model.D, ca.mtimes(model.C, model.dq) + model.G, p, J, Jdq]
    if getattr(model, "tip_rotation", None) is not None:
        outs.append(model.tip_rotation)
    return ca.Function("f", [model.q, model.dq], outs)


def states(n: int, count: int, seed: int):
    rng = np.random.default_rng(seed)
    return rng.uniform(-np.pi, np.pi, (count, n)), rng.uniform(-4.0, 4.0, (count, n))


def test_paper_arm_as_urdf_gives_the_planar_model():
    """The paper's arm as a URDF: M, C q' + G and the tip within 1e-12 of the planar Lagrangian model."""
    urdf = schema.load(URDF / "paper_arm.toml")
    paper = schema.load(None)
    assert urdf.arm.n == 2 and urdf.arm.mass == paper.arm.mass and urdf.arm.length == paper.arm.length
    spatial_f = model_function(planar.derive(urdf.arm))
    planar_f = model_function(planar.derive(paper.arm))
    q, dq = states(2, 300, 0)
    q[:20] = 0.0  # the hanging pose and the stretched arm
    worst = np.zeros(3)
    for k in range(len(q)):
        s, p = spatial_f(q[k], dq[k]), planar_f(q[k], dq[k])
        worst = np.maximum(worst, [rel(s[0], p[0]), rel(s[1], p[1]), rel(np.array(s[2])[:2], p[2])])
    assert np.all(worst <= TOL), worst
    # the spatial tip stays in the plane z = 0
    assert abs(float(spatial_f(q[5], dq[5])[2][2])) <= TOL


def check_against_pinocchio(cfg, count: int, seed: int, tol: float = TOL):
    """CasADi model vs Pinocchio (through the reference's rigid_body) on random states; returns the errors."""
    arm = cfg.arm
    f = model_function(planar.derive(arm))
    q, dq = states(arm.n, count, seed)
    body = ref.rigid_body(arm, q, dq)
    names = ("M", "h", "tip", "J", "Jdq", "R")
    expected = (body.M, body.h, body.tip, body.jac, body.jdot_dq, body.rot)
    worst = dict.fromkeys(names, 0.0)
    for k in range(count):
        got = f(q[k], dq[k])
        for name, g, e in zip(names, got, expected):
            worst[name] = max(worst[name], rel(np.array(g).reshape(e[k].shape), e[k]))
    assert all(v <= tol for v in worst.values()), worst
    return worst


def test_spatial3_agrees_with_pinocchio():
    cfg = schema.load(URDF / "spatial3.toml")
    assert cfg.arm.n == 3 and cfg.arm.chain.locked == ("finger",)
    # the flange is merged into j2's body, the finger (held at zero) into j3's
    assert cfg.arm.mass == pytest.approx((2.5, 1.8 + 0.3, 0.9 + 0.1), abs=1e-15)
    check_against_pinocchio(cfg, 200, 1)


def test_tool_axis_rows_agree_with_pinocchio():
    """The tool-axis task's quantities and their Jacobian: CasADi AD of R(q) a vs Pinocchio's angular Jacobian."""
    cfg = schema.load(URDF / "spatial3.toml")
    task = cfg.task("down")
    model = planar.derive(cfg.arm)
    p = tip_quantities(model, task)
    J = ca.jacobian(p, model.q)
    Jdq = ca.jtimes(ca.mtimes(J, model.dq), model.q, model.dq)
    f = ca.Function("f", [model.q, model.dq], [p, J, Jdq])
    q, dq = states(3, 100, 2)
    body = ref.rigid_body(cfg.arm, q, dq)
    want = ref.tip_rows(task, body, dq)
    assert want[0].shape == (100, 5)
    for k in range(100):
        got = f(q[k], dq[k])
        for g, w in zip(got, want):
            assert rel(np.array(g).reshape(w[k].shape), w[k]) <= TOL


def test_plant_agrees_with_pinocchio_aba():
    """The CasADi plant's link accelerations are Pinocchio's ABA at the spring torques; the motor side is J q_m''."""
    cfg = schema.load(URDF / "spatial3.toml")
    arm, n = cfg.arm, cfg.arm.n
    f = plant_function(arm)
    model, _, layout = ref._pinocchio_model(arm.urdf_path, arm.chain.tip, tuple(j.name for j in arm.chain.joints),
                                            tuple(arm.gravity_vector))
    data = model.createData()
    rng = np.random.default_rng(3)
    K, Jm = np.asarray(arm.stiffness), np.asarray(arm.motor_inertia)
    worst = 0.0
    for _ in range(100):
        q, dq = rng.uniform(-np.pi, np.pi, n), rng.uniform(-3, 3, n)
        q_m, dq_m = q + rng.normal(0, 0.01, n), dq + rng.normal(0, 0.1, n)
        u = rng.normal(0, 20, n)
        dx = np.array(f(np.concatenate([q, dq, q_m, dq_m]), u, np.ones(len(UNCERTAIN) * n))).ravel()
        x = pin.neutral(model)
        v = np.zeros(model.nv)
        for i, (iq, iv, circle) in enumerate(layout):
            if circle:
                x[iq], x[iq + 1] = np.cos(q[i]), np.sin(q[i])
            else:
                x[iq] = q[i]
            v[iv] = dq[i]
        tau = np.zeros(model.nv)
        tau[[iv for _, iv, _ in layout]] = K * (q_m - q)
        ddq = pin.aba(model, data, x, v, tau)[[iv for _, iv, _ in layout]]
        worst = max(worst, rel(dx[n:2 * n], ddq))
        assert np.allclose(dx[3 * n:], (u - K * (q_m - q)) / Jm, rtol=1e-13, atol=1e-12)
    assert worst <= 1e-10, worst


def test_plant_scale_factors_scale_the_chain():
    """theta scales each joint's carried mass, centre offset and inertia: doubling all three masses and inertias
    (centres kept) doubles M and G, so the link acceleration at the same spring torque halves at rest."""
    cfg = schema.load(URDF / "spatial3.toml")
    arm, n = cfg.arm, cfg.arm.n
    f = plant_function(arm)
    theta = np.ones(len(UNCERTAIN) * n)
    theta[0:n] = 2.0  # mass
    theta[2 * n:3 * n] = 2.0  # inertia
    x = np.concatenate([[0.3, -0.4, 0.5], np.zeros(n), [0.31, -0.38, 0.52], np.zeros(n)])
    base = np.array(f(x, np.zeros(n), np.ones(len(UNCERTAIN) * n))).ravel()
    heavy = np.array(f(x, np.zeros(n), theta)).ravel()
    g_only = np.array(f(np.concatenate([x[:n], np.zeros(n), x[:n], np.zeros(n)]), np.zeros(n),
                        np.ones(len(UNCERTAIN) * n))).ravel()
    # M q'' = K dq - G: doubling M and G gives q''_heavy = (K d - 2 G) / (2 M) = q''(spring / 2) and gravity
    spring_half = (base[n:2 * n] - g_only[n:2 * n]) / 2 + g_only[n:2 * n]
    assert rel(heavy[n:2 * n], spring_half) <= 1e-12


def panda_example():
    """The example's ``fetch_urdf.py`` as a module (it puts ``examples/panda/panda.toml`` beside the URDF)."""
    import importlib.util
    import sys

    name = "panda_fetch_urdf"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, PANDA_EXAMPLE / "fetch_urdf.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # before running it: its dataclass looks its module up
        spec.loader.exec_module(module)
    return sys.modules[name]


def panda_config_or_skip(directory) -> Path:
    """examples/panda/panda.toml (the one Panda config) beside the installed URDF in ``directory``; skip without it."""
    example = panda_example()
    try:
        return example.panda_config(directory)
    except example.FetchError:
        pytest.skip("example_robot_data is not installed (pip install example-robot-data)")


def test_panda_agrees_with_pinocchio(tmp_path):
    cfg = schema.load(panda_config_or_skip(tmp_path))
    assert cfg.arm.n == 7
    assert set(cfg.arm.chain.locked) == {"panda_finger_joint1", "panda_finger_joint2"}
    check_against_pinocchio(cfg, 30, 4)


def test_exact_rotation_removes_only_the_rounding_of_quarter_turns():
    """A URDF quarter turn's 6e-17 entries become exact zeros (CasADi then folds their products away);
    any other rotation is left as it is."""
    from fjm_codegen.model.spatial import SNAP, exact_rotation

    quarter = pin.rpy.rpyToMatrix(np.pi / 2, 0.0, -np.pi / 2)
    assert np.count_nonzero(np.abs(quarter) < 1e-15) > np.count_nonzero(quarter == 0)  # rounding present
    snapped = exact_rotation(quarter)
    assert set(np.unique(snapped)) <= {-1.0, 0.0, 1.0}
    assert np.max(np.abs(snapped - quarter)) <= SNAP
    np.testing.assert_array_equal(snapped @ snapped.T, np.eye(3))
    general = pin.rpy.rpyToMatrix(0.3, -1.1, 2.0)
    np.testing.assert_array_equal(exact_rotation(general), general)
