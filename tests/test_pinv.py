"""The code-generatable pseudo-inverse against numpy.linalg.pinv."""
import casadi as ca
import numpy as np
import pytest

from fjm_codegen.config.schema import PinvOptions
from fjm_codegen.law.pinv import pseudo_inverse

SHAPES = [(1, 2), (2, 2), (2, 3), (3, 2), (3, 3), (2, 4)]


def _function(shape, options):
    A = ca.SX.sym("A", *shape)
    return ca.Function("pinv", [A], [pseudo_inverse(A, options)])


def _with_singular_values(rng, shape, ratios):
    m, n = shape
    U, _ = np.linalg.qr(rng.normal(size=(m, m)))
    V, _ = np.linalg.qr(rng.normal(size=(n, n)))
    s = np.zeros((m, n))
    r = min(m, n)
    scale = 10 ** rng.uniform(-3, 3)
    s[np.arange(r), np.arange(r)] = scale * np.array(ratios[:r])
    return U @ s @ V.T


def _rel(P, R):
    return np.abs(P - R).max() / max(np.abs(R).max(), 1e-300)


@pytest.mark.parametrize("shape", SHAPES)
def test_matches_numpy_on_ordinary_matrices(shape, rng):
    opts = PinvOptions(rcond=1e-10)
    f = _function(shape, opts)
    for _ in range(300):
        M = _with_singular_values(rng, shape, [1.0, *10 ** rng.uniform(-2, 0, 3)])
        assert _rel(np.array(f(M)), np.linalg.pinv(M, rcond=opts.rcond)) <= 1e-9


@pytest.mark.parametrize("shape", SHAPES)
def test_matches_numpy_on_exactly_singular_matrices(shape, rng):
    opts = PinvOptions(rcond=1e-10)
    f = _function(shape, opts)
    m, n = shape
    for trial in range(300):
        if trial % 3 == 0:  # rank one outer product
            M = np.outer(rng.normal(size=m), rng.normal(size=n))
        elif trial % 3 == 1:  # a zero row, as the ellipse Jacobian at q = 0
            M = rng.normal(size=shape)
            M[-1] = 0.0
        else:  # a zero matrix
            M = np.zeros(shape)
        P = np.array(f(M))
        R = np.linalg.pinv(M, rcond=opts.rcond)
        assert np.all(np.isfinite(P))
        if np.abs(R).max() == 0:
            assert np.abs(P).max() == 0
        else:
            assert _rel(P, R) <= 1e-9


@pytest.mark.parametrize("shape", SHAPES)
def test_matches_numpy_on_near_singular_matrices(shape, rng):
    """Condition numbers up to 1e6; beyond that any two SVDs differ by ~eps * cond."""
    opts = PinvOptions(rcond=1e-10)
    f = _function(shape, opts)
    for _ in range(300):
        M = _with_singular_values(rng, shape, [1.0, 0.5, 10 ** rng.uniform(-6, -3)][: min(shape)][::-1][::-1])
        assert _rel(np.array(f(M)), np.linalg.pinv(M, rcond=opts.rcond)) <= 1e-9


def test_cutoff_drops_values_below_rcond_like_numpy(rng):
    opts = PinvOptions(rcond=1e-4)
    f = _function((2, 2), opts)
    for ratio in (1e-3, 1e-5):
        M = _with_singular_values(rng, (2, 2), [1.0, ratio])
        R = np.linalg.pinv(M, rcond=opts.rcond)
        assert _rel(np.array(f(M)), R) <= 1e-9
    # below the cutoff the result is the rank-one pseudo-inverse, not 1/ratio-sized
    assert np.abs(np.array(f(M))).max() < 10 * np.abs(np.linalg.pinv(M, rcond=0.5)).max()


@pytest.mark.parametrize("shape", SHAPES)
def test_damped_least_squares(shape, rng):
    opts = PinvOptions(method="damped", damping=0.05)
    f = _function(shape, opts)
    for _ in range(100):
        M = rng.normal(size=shape)
        if rng.random() < 0.3:
            M[-1] = 0.0
        expected = M.T @ np.linalg.inv(M @ M.T + opts.damping**2 * np.eye(shape[0]))
        assert _rel(np.array(f(M)), expected) <= 1e-9
