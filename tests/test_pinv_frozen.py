"""The derivative of ``pinv_apply``'s Gram-solve path with the Jacobi rotations held constant.

The corrected fast law differentiates ``pinv(Phi) y`` along the motion. From
three rows on (more columns than rows) the result is a Gram solve that is exact
for any rotation, so the law holds the rotations' cosines and sines as symbols
through the derivative (``pinv_apply(..., frozen)``, then ``resolve_frozen``).
Checked here against NumPy: the value against ``numpy.linalg.pinv``, the
derivative against a central difference of ``numpy.linalg.pinv(Phi(s)) y(s)``
along a random smooth path.
"""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from fjm_codegen.config.schema import PinvOptions
from fjm_codegen.law.pinv import pinv_apply, resolve_frozen


def _path(m, n, rng):
    A0, A1, A2 = (rng.normal(size=(m, n)) for _ in range(3))
    y0, y1 = rng.normal(size=m), rng.normal(size=m)
    s = ca.SX.sym("s")
    Phi = ca.DM(A0) + s * ca.DM(A1) + ca.sin(s) * ca.DM(A2)
    y = ca.DM(y0) + ca.cos(s) * ca.DM(y1)
    numeric = lambda v: (A0 + v * A1 + np.sin(v) * A2, y0 + np.cos(v) * y1)  # noqa: E731
    return s, Phi, y, numeric


@pytest.mark.parametrize("m, n", [(3, 4), (5, 7), (6, 7)])
def test_frozen_rotations_give_the_derivative_of_the_pseudo_inverse(m, n):
    rng = np.random.default_rng(m * 10 + n)
    s, Phi, y, numeric = _path(m, n, rng)
    frozen: list = []
    out = pinv_apply(Phi, y, PinvOptions(), frozen)
    assert frozen, "the Gram path made no symbols"
    rate = ca.jtimes(out, s, ca.DM(1.0))
    out, rate = resolve_frozen([out, rate], frozen)
    f = ca.Function("f", [s], [out, rate])
    assert f.n_in() == 1 and not f.has_free()
    full = ca.Function("g", [s], [ca.jtimes(pinv_apply(Phi, y, PinvOptions()), s, ca.DM(1.0))])
    for v in (0.3, -1.1, 2.0):
        value, deriv = (np.array(a).ravel() for a in f(v))
        P, yv = numeric(v)
        np.testing.assert_allclose(value, np.linalg.pinv(P) @ yv, rtol=0, atol=1e-11 * max(1, np.abs(value).max()))
        h = 1e-5
        fd = (np.linalg.pinv(numeric(v + h)[0]) @ numeric(v + h)[1]
              - np.linalg.pinv(numeric(v - h)[0]) @ numeric(v - h)[1]) / (2 * h)
        np.testing.assert_allclose(deriv, fd, rtol=0, atol=1e-6 * max(1, np.abs(fd).max()))
        # and the same as differentiating through the rotations too
        np.testing.assert_allclose(deriv, np.array(full(v)).ravel(), rtol=0, atol=1e-9 * max(1, np.abs(fd).max()))


def test_two_rows_are_not_frozen():
    """Below three rows the rotations' convergence is the result: nothing is held."""
    rng = np.random.default_rng(2)
    s, Phi, y, _ = _path(2, 5, rng)
    frozen: list = []
    pinv_apply(Phi, y, PinvOptions(), frozen)
    assert frozen == []
