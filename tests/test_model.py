"""The symbolic model against the paper's numbers (47) and an independent RNEA."""
import numpy as np
import pytest

from fjm_codegen.model import planar as model
from fjm_codegen.check import reference


def paper_matrices(q, dq):
    """Eq. (47) with the G typo corrected: 23.544 sin(q(2) + q(4))."""
    q2, q4 = q
    dq2, dq4 = dq
    D = np.array([[2.88 * np.cos(q4) + 5.76, 1.44 * np.cos(q4) + 1.44],
                  [1.44 * np.cos(q4) + 1.44, 1.44]])
    C = np.array([[-1.44 * dq4 * np.sin(q4), -1.44 * (dq4 + dq2) * np.sin(q4)],
                  [1.44 * dq2 * np.sin(q4), 0.0]])
    G = np.array([70.632 * np.sin(q2) + 23.544 * np.sin(q2 + q4), 23.544 * np.sin(q2 + q4)])
    return D, C, G


def test_two_link_matches_paper_eq47(paper, rng):
    f = model.derive(paper.arm).functions()
    for _ in range(200):
        q, dq = rng.uniform(-np.pi, np.pi, 2), rng.normal(0, 3, 2)
        D, C, G = (np.array(v) for v in f(q, dq))
        Dp, Cp, Gp = paper_matrices(q, dq)
        np.testing.assert_allclose(D, Dp, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(C, Cp, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(G.ravel(), Gp, rtol=1e-12, atol=1e-12)


def test_paper_G_as_printed_is_a_typo(paper):
    """23.544 (q(2) + q(4)) without the sine is not what the Lagrangian gives."""
    f = model.derive(paper.arm).functions()
    q = np.array([0.4, 0.9])
    G = np.array(f(q, [0, 0])[2]).ravel()
    printed = np.array([70.632 * np.sin(q[0]) + 23.544 * (q[0] + q[1]), 23.544 * (q[0] + q[1])])
    assert abs(G[1] - printed[1]) > 1.0


@pytest.mark.parametrize("preset", ["paper", "three_link"])
def test_lagrangian_agrees_with_newton_euler(preset, request, rng):
    cfg = request.getfixturevalue("paper" if preset == "paper" else "three_link")
    arm = cfg.arm
    f = model.derive(arm).functions()
    for _ in range(100):
        q, dq = rng.uniform(-np.pi, np.pi, arm.n), rng.normal(0, 2, arm.n)
        D, C, G = (np.array(v) for v in f(q, dq))
        np.testing.assert_allclose(D, reference.mass_matrix(arm, q), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(C @ dq + G.ravel(), reference.bias(arm, q, dq), rtol=1e-11, atol=1e-10)
        # D' - 2C is skew-symmetric for the Christoffel C (passivity)
        eps = 1e-6
        Dp = np.array(f(q + eps * dq, dq)[0])
        Dm = np.array(f(q - eps * dq, dq)[0])
        N = (Dp - Dm) / (2 * eps) - 2 * C
        np.testing.assert_allclose(N + N.T, 0, atol=1e-7)


def test_plant_rhs_matches_newton_euler(three_link, rng):
    from fjm_codegen.model import plant

    arm = three_link.arm
    f = plant.plant_rhs(model.derive(arm))
    n = arm.n
    for _ in range(50):
        x = np.r_[rng.uniform(-3, 3, n), rng.normal(size=n), rng.uniform(-3, 3, n), rng.normal(size=n)]
        u = rng.normal(0, 50, n)
        dx = np.array(f(x, u)).ravel()
        q, dq, qm, dqm = np.split(x, 4)
        spring = np.asarray(arm.stiffness) * (qm - q)
        ddq = np.linalg.solve(reference.mass_matrix(arm, q), spring - reference.bias(arm, q, dq))
        ddqm = (u - spring) / np.asarray(arm.motor_inertia)
        np.testing.assert_allclose(dx, np.r_[dq, ddq, dqm, ddqm], rtol=1e-10, atol=1e-9)
