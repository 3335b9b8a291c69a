"""b of eq. (22) comes from AD; check it against hand derivations done right."""
import casadi as ca
import numpy as np

from fjm_codegen.config import schema as config
from fjm_codegen.model import constraints
from fjm_codegen.model import planar as model


def _functions(cfg, name, k=5.0):
    m = model.derive(cfg.arm)
    t = ca.SX.sym("t")
    con = constraints.servo_constraint(cfg.task(name), m, t, k)
    return ca.Function("c", [t, m.q, m.dq], [con.A, con.b, con.phi, con.c])


def test_velocity_task_b_is_qd_double_dot_not_zero(paper, rng):
    """Eq. (55) prints b = 0; differentiating q' = [-sin t, cos t] gives [-cos t, -sin t]."""
    f = _functions(paper, "velocity")
    for t in rng.uniform(0, 10, 20):
        A, b, _, c = (np.array(v) for v in f(t, rng.normal(size=2), rng.normal(size=2)))
        np.testing.assert_allclose(A, np.eye(2))
        np.testing.assert_allclose(b.ravel(), [-np.cos(t), -np.sin(t)], atol=1e-15)
        np.testing.assert_allclose(c.ravel(), [-np.sin(t), np.cos(t)], atol=1e-15)


def test_ellipse_b_matches_correct_hand_derivation(paper, rng):
    """Eq. (58) with (q2' + q4')^2 in place of the printed (q2' q4')^2."""
    f = _functions(paper, "ellipse", k=5.0)
    L1 = L2 = 0.6
    a, bb, k = 0.3, -0.6, 5.0
    for _ in range(50):
        t, q, dq = rng.uniform(0, 10), rng.uniform(-3, 3, 2), rng.normal(size=2)
        A, b, phi, c = (np.array(v) for v in f(t, q, dq))
        s1, c1, s12, c12 = np.sin(q[0]), np.cos(q[0]), np.sin(q.sum()), np.cos(q.sum())
        A_paper = np.array([[L1 * c1 + L2 * c12, L2 * c12], [L1 * s1 + L2 * s12, L2 * s12]])
        d = np.array([a * np.cos(t), -bb * np.sin(t)])
        c_paper = k * np.array([a * np.sin(t) - L1 * s1 - L2 * s12, bb * np.cos(t) + L1 * c1 + L2 * c12]) + d
        w1, w12 = dq[0], dq.sum()
        b_right = -k * (A_paper @ dq - d) + np.array([
            -a * np.sin(t) + w1**2 * L1 * s1 + w12**2 * L2 * s12,
            -bb * np.cos(t) - w1**2 * L1 * c1 - w12**2 * L2 * c12])
        b_printed = b_right.copy()
        b_printed += np.array([(dq[0] * dq[1]) ** 2 - w12**2, -((dq[0] * dq[1]) ** 2 - w12**2)]) * L2 * np.array([s12, c12])
        np.testing.assert_allclose(A, A_paper, atol=1e-14)
        np.testing.assert_allclose(c.ravel(), c_paper, atol=1e-13)
        np.testing.assert_allclose(b.ravel(), b_right, atol=1e-12)
        assert np.abs(b.ravel() - b_printed).max() > 1e-6 or abs(dq[0]) < 1e-3


def test_raw_velocity_dependent_constraint_uses_dphi_ddq():
    """A nonholonomic-style constraint with A depending on q': A of (22) is d phi / d q'."""
    cfg = config.from_dict({
        "arm": {"mass": [1.0, 1.0], "length": [1.0, 1.0], "com": [0.5, 0.5], "inertia": [0.1, 0.1],
                "motor_inertia": [0.1, 0.1], "stiffness": [1000.0, 1000.0]},
        "task": {"nh": {"kind": "raw", "A": [["dq1", "0"]], "c": ["1"],
                        "slow": {"k": 1.0, "C1": -5.0}, "fast": {"k": 10.0, "C1": -100.0}}},
    })
    f = _functions(cfg, "nh")
    A, b, phi, _ = (np.array(v) for v in f(0.3, [0.1, 0.2], [0.7, -0.4]))
    np.testing.assert_allclose(A, [[2 * 0.7, 0.0]])  # d(dq1^2 - 1)/d dq
    np.testing.assert_allclose(phi.ravel(), [0.7**2 - 1])
    np.testing.assert_allclose(b.ravel(), [0.0])
