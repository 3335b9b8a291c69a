"""A pseudo-inverse that CasADi can code-generate and that survives rank loss.

``casadi.pinv`` solves the normal equations and returns NaN at a rank-deficient
matrix, and CasADi has no SVD that can be generated. Here the SVD is a
one-sided (Hestenes) Jacobi iteration unrolled into straight-line SX: plane
rotations orthogonalise the columns of ``X`` (``Phi^T`` when ``Phi`` is wide),
so that ``X V = W`` with orthogonal columns ``w_k`` of norm ``sigma_k``. Then

    pinv(Phi) = sum_k f(sigma_k^2) w_k v_k^T        (transposed back if needed)

with ``f(s) = 1/s`` for kept singular values (Moore-Penrose) or
``f(s) = 1/(s + lambda^2)`` (damped least squares). No formula divides by a
quantity that can be zero, so the emitted code needs no special cases.

The law never needs the matrix ``pinv(Phi)`` itself, only its product with a
few vectors: :func:`pinv_apply` forms that product from the same rotations
(``sum_k f(sigma_k^2) w_k (v_k^T y)``), and for ``damped`` it solves the m x m
system ``(Phi Phi^T + lambda^2 I) z = y`` by an LDL^T instead (the same matrix
in exact arithmetic; ``Phi Phi^T + lambda^2 I`` is positive definite, so no
SVD is needed). From three rows on, two Householder QRs precondition the
rotations, and a few sweeps only bring the columns close to orthogonal: the
product is then ``W_K (W_K^T W_K)^-1 (V^T y)_K`` on the kept columns ``K``, exact
for any ``W`` and accurate once ``W_K^T W_K`` is well conditioned after scaling
to a unit diagonal (:func:`preconditioned_sweeps`).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from fjm_codegen.config.schema import PinvOptions
from fjm_codegen.model.linalg import ldl_factor


def default_sweeps(columns: int) -> int:
    """Jacobi sweeps that reach double precision for ``columns`` columns.

    Two columns need one rotation in exact arithmetic; a second sweep removes
    the rounding left by the first. Larger problems converge quadratically:
    ``columns + 2`` sweeps leave one sweep beyond the ``columns + 1`` a 7 x 5
    task matrix of a 7-joint arm needs to agree with an SVD to 1e-10 (measured
    with ``verify``, singular states included; ``columns`` sweeps do not).
    """
    if columns <= 1:
        return 0
    if columns == 2:
        return 2
    return 2 + columns


def preconditioned_sweeps(columns: int) -> int:
    """Jacobi sweeps after the QR preconditioning of :func:`pinv_apply` (three or more columns).

    After these sweeps the kept columns ``w_k`` are close enough to orthogonal
    for the Gram solve that ends :func:`pinv_apply` to be well conditioned once
    scaled to a unit diagonal: on ``columns x (columns + 1..2)`` matrices of full and
    deficient rank, singular values spread to 1e-9, clustered to 1e-6, rows scaled by up to
    1e+-1.5, and at the 10,000 verification states of the Franka Panda's 3-D circle
    (5 x 7), the largest cosine between two kept columns was

    ======= ======== ======== ======== ========
    columns 2 sweeps 3 sweeps 4 sweeps 5 sweeps
    ======= ======== ======== ======== ========
    3       7e-4     1e-12
    4       8e-3     2e-6
    5       0.57     0.018
    6       0.35     8e-4
    7       0.66     5e-4     9e-7
    8       0.56     0.20     6e-6
    10                        2e-3     7e-8
    12                                 3e-7
    ======= ======== ======== ======== ========

    The count is the first with a cosine below ``1 / (2 (columns - 1))``, where the
    scaled Gram matrix is diagonally dominant with a margin of 2 (Gershgorin:
    its eigenvalues lie in [1/2, 3/2], so its LDL^T has no small pivot);
    from 8 columns on, ``columns // 2`` meets it up to 12 (with a sweep to spare from 10). The
    product itself was already as accurate as ``numpy.linalg.pinv`` (within 100
    ``eps cond``) after one sweep on these matrices.
    """
    if columns <= 4:
        return 2
    if columns <= 7:
        return 3
    return max(4, columns // 2)


def _rotate(X: list[list[ca.SX]], V: list[list[ca.SX]], i: int, j: int) -> None:
    """One Jacobi rotation making columns i and j of X orthogonal (in place)."""
    alpha = sum(x[i] * x[i] for x in X)
    beta = sum(x[j] * x[j] for x in X)
    gamma = sum(x[i] * x[j] for x in X)
    d = beta - alpha
    # t = tan(rotation angle), the smaller root, written so that nothing
    # divides by zero: gamma == 0 gives t == 0, d == 0 gives |t| == 1.
    sign_d = ca.if_else(d >= 0, 1.0, -1.0)
    denom = ca.fabs(d) + ca.sqrt(d * d + 4 * gamma * gamma)
    t = 2 * gamma * sign_d / (denom + (denom == 0))
    c = 1 / ca.sqrt(1 + t * t)
    s = c * t
    for rows in (X, V):
        for r in rows:
            ri, rj = r[i], r[j]
            r[i] = c * ri - s * rj
            r[j] = s * ri + c * rj


def _svd_apply(X: ca.SX, Y: ca.SX, sweeps: int,
               frozen: list | None = None) -> tuple[list[list[ca.SX]], list[list[ca.SX]]]:
    """The rotations of :func:`_svd_columns` on ``X``, applied to the columns of ``Y`` (``V^T Y``) instead of
    accumulating ``V``.

    Within a sweep the squared column norms are carried, not recomputed: a rotation
    of tangent ``t`` that zeroes ``gamma`` leaves ``alpha - t gamma`` and
    ``beta + t gamma`` (exact identities); each sweep starts from fresh norms.

    ``frozen``, a list, makes each rotation's cosine and sine fresh symbols and
    appends ``(symbol, expression)`` to it (see :func:`pinv_apply`).
    """
    rows, cols = X.shape
    Xl = [[X[r, k] for k in range(cols)] for r in range(rows)]
    Yl = [[Y[r, k] for k in range(Y.shape[1])] for r in range(Y.shape[0])]
    for _ in range(sweeps):
        norms = [sum(x[k] * x[k] for x in Xl) for k in range(cols)]
        for i in range(cols):
            for j in range(i + 1, cols):
                alpha, beta = norms[i], norms[j]
                gamma = sum(x[i] * x[j] for x in Xl)
                d = beta - alpha
                sign_d = 2 * (d >= 0) - 1  # +-1, as the if_else of _rotate
                denom = ca.fabs(d) + ca.sqrt(d * d + 4 * gamma * gamma)
                t = 2 * gamma * sign_d / (denom + (denom == 0))
                c = 1 / ca.sqrt(1 + t * t)
                s = c * t
                norms[i], norms[j] = alpha - t * gamma, beta + t * gamma
                if frozen is not None:
                    k = len(frozen) // 2
                    c_sym, s_sym = ca.SX.sym(f"rot_c{k}"), ca.SX.sym(f"rot_s{k}")
                    frozen += [(c_sym, c), (s_sym, s)]
                    c, s = c_sym, s_sym
                for r in Xl:
                    ri, rj = r[i], r[j]
                    r[i] = c * ri - s * rj
                    r[j] = s * ri + c * rj
                yi, yj = Yl[i], Yl[j]
                Yl[i] = [c * a - s * b for a, b in zip(yi, yj)]
                Yl[j] = [s * a + c * b for a, b in zip(yi, yj)]
    return Xl, Yl


def _householder(X: ca.SX) -> tuple[list[list[ca.SX]], list[tuple[int, list[ca.SX], ca.SX]]]:
    """``X = Q [R; 0]`` for a tall ``X`` (n x m, n > m) by Householder reflections, unrolled.

    Returns ``R`` (m x m, upper triangular, as rows) and the reflections
    ``(k, v, beta)``, ``H_k = I - beta v v^T`` on rows ``k..n-1``, ``Q = H_0 ... H_{m-1}``.
    A zero column gives ``beta = 0`` (``H_k = I``), so nothing divides by zero.
    """
    n, m = X.shape
    Xl = [[X[r, k] for k in range(m)] for r in range(n)]
    reflections = []
    for k in range(m):
        x = [Xl[r][k] for r in range(k, n)]
        norm = ca.sqrt(sum(e * e for e in x))
        sign = ca.if_else(x[0] >= 0, 1.0, -1.0)
        v = [x[0] + sign * norm] + x[1:]
        vtv = sum(e * e for e in v)
        beta = 2 / (vtv + (vtv == 0))
        for c in range(k + 1, m):
            w = beta * sum(v[r] * Xl[k + r][c] for r in range(len(v)))
            for r in range(len(v)):
                Xl[k + r][c] = Xl[k + r][c] - w * v[r]
        Xl[k][k] = ca.if_else(vtv == 0, x[0], -sign * norm)
        for r in range(k + 1, n):
            Xl[r][k] = ca.SX(0)
        reflections.append((k, v, beta))
    return [row[:] for row in Xl[:m]], reflections


def _apply_q(reflections, z: list[ca.SX], n: int) -> list[ca.SX]:
    """``Q [z; 0]`` for the reflections of :func:`_householder` (``len(z) = m``)."""
    u = list(z) + [ca.SX(0)] * (n - len(z))
    for k, v, beta in reversed(reflections):
        w = beta * sum(v[r] * u[k + r] for r in range(len(v)))
        for r in range(len(v)):
            u[k + r] = u[k + r] - w * v[r]
    return u


def _svd_columns(X: ca.SX, sweeps: int) -> tuple[list[list[ca.SX]], list[list[ca.SX]]]:
    rows, cols = X.shape
    Xl = [[X[r, k] for k in range(cols)] for r in range(rows)]
    Vl = [[ca.SX(1.0 if r == k else 0.0) for k in range(cols)] for r in range(cols)]
    for _ in range(sweeps):
        for i in range(cols):
            for j in range(i + 1, cols):
                _rotate(Xl, Vl, i, j)
    return Xl, Vl


def _scaled(X: ca.SX) -> tuple[ca.SX, ca.SX]:
    """``(X / sigma, sigma)`` with ``sigma`` the largest ``|entry|`` of ``X`` (1 for a zero matrix)."""
    sigma = ca.fabs(X[0, 0])
    for r in range(X.shape[0]):
        for k in range(X.shape[1]):
            if r or k:
                sigma = ca.fmax(sigma, ca.fabs(X[r, k]))
    sigma = sigma + (sigma == 0)  # a zero matrix stays zero
    return X / sigma, sigma


def _weights(s2: list, s2max, cut, sigma, options: PinvOptions) -> list:
    """``f(sigma_k^2) / sigma`` of the ``svd`` method for the squared column norms ``s2`` (of ``X / sigma``).

    Moore-Penrose: ``1 / s`` where ``s > cut``, else 0. With ``singular_damping`` (``lambda0``) and
    ``singular_band`` (``beta``), ``1 / (s + lambda^2)`` with ``lambda^2 = lambda0^2 s_max (1 - s / (beta^2
    s_max))^2`` below the band's edge ``s < beta^2 s_max`` and 0 above it (zero with its slope at the edge):
    the singular values of ``sigma_k >= beta sigma_max`` are inverted exactly. No denominator can be zero.
    """
    if not options.singular_damping:
        return [(s > cut) / ((s + (s <= cut)) * sigma) for s in s2]
    edge = options.singular_band * options.singular_band * s2max
    lam2_0 = options.singular_damping * options.singular_damping * s2max
    out = []
    for s in s2:
        gap = 1 - s / (edge + (edge == 0))
        lam2 = lam2_0 * gap * gap * (s < edge)
        out.append((s > cut) / ((s + lam2 + (s <= cut)) * sigma))
    return out


def constant_pseudo_inverse(Phi: np.ndarray, options: PinvOptions) -> np.ndarray:
    """The pseudo-inverse of a constant matrix, in numbers, with the semantics of :func:`pseudo_inverse`.

    Unrolling the Jacobi rotations on constants would fold to the same numbers
    (to rounding) at a cost that grows as n^3 per sweep at build time.
    """
    Phi = np.asarray(Phi, dtype=float)
    if options.method == "svd" and options.singular_damping:
        U, sv, Vt = np.linalg.svd(Phi, full_matrices=False)
        top = sv[0] if sv.size else 0.0
        kept = sv > options.rcond * top
        edge = options.singular_band * top
        lam = options.singular_damping * top * np.clip(1 - (sv / edge) ** 2, 0, None) if top else 0 * sv
        inv = np.where(kept, sv / np.where(kept, sv * sv + lam * lam, 1.0), 0.0)
        return (Vt.T * inv) @ U.T
    if options.method == "svd":
        return np.linalg.pinv(Phi, rcond=options.rcond)
    if options.method == "damped":
        m = Phi.shape[0]
        return Phi.T @ np.linalg.solve(Phi @ Phi.T + options.damping**2 * np.eye(m), np.eye(m))
    raise ValueError(f"unknown pseudo-inverse method {options.method!r}")


def pinv_apply(Phi: ca.SX, Y: ca.SX, options: PinvOptions, frozen: list | None = None) -> ca.SX:
    """``pseudo_inverse(Phi, options) @ Y`` without forming the pseudo-inverse.

    ``Phi`` is m x n, ``Y`` m x k. For a wide (or square) ``Phi`` the ``svd``
    method runs the Jacobi rotations of :func:`pseudo_inverse` on the m columns
    of ``Phi^T`` and applies ``sum_j f(sigma_j^2) w_j v_j^T`` to ``Y``; the
    ``damped`` method solves ``(Phi Phi^T + lambda^2 I) Z = Y`` by an LDL^T of
    that m x m matrix (positive definite for ``lambda > 0``) and returns
    ``Phi^T Z``, both on ``Phi`` scaled by its largest entry as in
    :func:`pseudo_inverse`. A tall ``Phi`` goes through :func:`pseudo_inverse`.

    With three or more rows and more columns than rows, ``X = Q [R; 0]`` and
    ``R^T = Q2 R2`` (Householder) first, the rotations run on ``R2^T`` for
    :func:`preconditioned_sweeps`, and the result is the Gram solve on the kept
    columns: ``W_K (W_K^T W_K)^-1 (V^T y)_K`` by an LDL^T of the m x m Gram matrix,
    the dropped columns (``|w_k|^2 <= rcond^2 max |w|^2``, the cutoff of
    ``numpy.linalg.pinv``) masked out. Rotations to full convergence would make
    ``W_K^T W_K`` diagonal; the solve makes the result exact without it.

    Since that result does not depend on the rotations (any orthogonal ``V``
    gives it, with every column kept), its derivative does not need theirs:
    with ``frozen`` a list, the rotations' cosines and sines of this path are
    fresh symbols, appended to ``frozen`` as ``(symbol, expression)`` pairs, so
    that a forward derivative taken before :func:`resolve_frozen` holds them
    constant. Other paths ignore ``frozen``.
    """
    m, n = Phi.shape
    if m > n:
        return ca.mtimes(pseudo_inverse(Phi, options), Y)
    X, sigma = _scaled(Phi.T)  # n x m
    if options.method == "damped":
        # Phi^T (Phi Phi^T + lam^2)^-1 = X^T (sigma X X^T + lam^2 / sigma)^-1 for Phi = sigma X
        lam2 = options.damping * options.damping
        G = sigma * ca.mtimes(X.T, X) + (lam2 / sigma) * ca.SX.eye(m)
        return ca.mtimes(X, ldl_factor(G).solve(Y))
    if options.method != "svd":
        raise ValueError(f"unknown pseudo-inverse method {options.method!r}")
    sweeps = options.sweeps or default_sweeps(m)
    reflections = None
    if n > m >= 3:
        # X = Q [R; 0]: the rotations act on the m rows of R, not the n of X (same singular values),
        # and pinv(X^T) = Q [pinv(R^T); 0]
        R, reflections = _householder(X)
        X = ca.SX(m, m)
        for i in range(m):
            for k in range(m):
                X[i, k] = R[i][k]
        if not options.sweeps:
            sweeps = preconditioned_sweeps(m)
        # R^T = Q2 R2: pinv(R^T) = pinv(R2) Q2^T, and R2^T's columns are closer to orthogonal
        # (QR preconditioning of the Jacobi SVD): fewer sweeps reach the same accuracy
        R2, refl2 = _householder(X.T)
        Yl = [[Y[r, c] for c in range(Y.shape[1])] for r in range(m)]
        for k, v, beta in refl2:
            for c in range(Y.shape[1]):
                w = beta * sum(v[r] * Yl[k + r][c] for r in range(len(v)))
                for r in range(len(v)):
                    Yl[k + r][c] = Yl[k + r][c] - w * v[r]
        Y = ca.vertcat(*[ca.horzcat(*row) for row in Yl])
        X = ca.SX(m, m)
        for i in range(m):
            for k in range(m):
                X[k, i] = R2[i][k]
    rows = X.shape[0]
    W, VtY = _svd_apply(X, Y, sweeps, frozen if reflections is not None else None)  # VtY[k][c] = v_k^T y_c
    s2 = [sum(W[r][k] * W[r][k] for r in range(rows)) for k in range(m)]
    s2max = s2[0]
    for s in s2[1:]:
        s2max = ca.fmax(s2max, s)
    cut = options.rcond * options.rcond * s2max
    if reflections is not None:
        # X = R2^T turned by the rotations V is W, so R2 = V W^T and on the kept columns K
        # pinv(R2) y = W_K (W_K^T W_K)^-1 (V^T y)_K exactly (y here already Q2^T y), orthogonal or not: the
        # sweeps only have to make W_K^T W_K well conditioned once scaled to a unit diagonal
        # (preconditioned_sweeps), not diagonal. A dropped column k (|w_k|^2 <= cut) gets the row and column
        # of the identity (1 + |w_k|^2 on the diagonal) and no right-hand side.
        keep = [s > cut for s in s2]
        G = ca.SX(m, m)
        for i in range(m):
            G[i, i] = s2[i] + (s2[i] <= cut)
            for k in range(i):
                G[i, k] = keep[i] * keep[k] * sum(W[r][i] * W[r][k] for r in range(rows))
        factor = ldl_factor(G)
        cols = []
        for c in range(Y.shape[1]):
            coef = factor.solve(ca.vertcat(*[keep[k] * VtY[k][c] for k in range(m)]))
            coef = [coef[k] / sigma for k in range(m)]
            col = [sum(coef[k] * W[r][k] for k in range(m)) for r in range(rows)]
            cols.append(ca.vertcat(*_apply_q(reflections, col, n)))
        return ca.horzcat(*cols)
    weight = _weights(s2, s2max, cut, sigma, options)
    cols = []
    for c in range(Y.shape[1]):
        # coefficients weight_k v_k^T y, then sum_k coef_k w_k
        coef = [weight[k] * VtY[k][c] for k in range(m)]
        col = [sum(coef[k] * W[r][k] for k in range(m)) for r in range(rows)]
        cols.append(ca.vertcat(*col))
    return ca.horzcat(*cols)


def resolve_frozen(outputs: list[ca.SX], frozen: list) -> list[ca.SX]:
    """``outputs`` with the symbols of ``frozen`` (:func:`pinv_apply`) replaced by their expressions.

    Each expression may hold the symbols made before it (a rotation acts on columns the earlier
    ones turned); they are resolved in order, then substituted in all outputs at once (shared
    subexpressions stay shared).
    """
    if not frozen:
        return outputs
    syms, resolved = [], []
    for sym, expr in frozen:
        if syms:
            expr = ca.substitute([expr], [ca.vertcat(*syms)], [ca.vertcat(*resolved)])[0]
        syms.append(sym)
        resolved.append(expr)
    return ca.substitute(outputs, [ca.vertcat(*syms)], [ca.vertcat(*resolved)])


def pseudo_inverse(Phi: ca.SX, options: PinvOptions) -> ca.SX:
    """Pseudo-inverse of ``Phi`` (m x n) as SX, following ``options``.

    With ``method == "svd"`` this is Moore-Penrose with the cutoff of
    ``numpy.linalg.pinv(Phi, rcond)``: singular values ``<= rcond * sigma_max``
    are treated as zero. With ``method == "damped"`` it is
    ``Phi^T (Phi Phi^T + damping^2 I)^-1``.
    """
    m, n = Phi.shape
    wide = m <= n
    X = Phi.T if wide else Phi  # columns to orthogonalise: min(m, n) of them
    cols = X.shape[1]
    # Work on X / sigma, sigma its largest entry: the squares below would
    # overflow for entries beyond about 1e154 (and vanish below 1e-154), which
    # silently dropped the constraint. pinv(X) = pinv(X / sigma) / sigma.
    X, sigma = _scaled(X)
    sweeps = options.sweeps or default_sweeps(cols)
    W, V = _svd_columns(X, sweeps)
    s2 = [sum(W[r][k] * W[r][k] for r in range(X.shape[0])) for k in range(cols)]
    if options.method == "svd":
        s2max = s2[0]
        for s in s2[1:]:
            s2max = ca.fmax(s2max, s)
        cut = options.rcond * options.rcond * s2max
        # 1/s where s > cut, else 0; the denominator is never zero
        weight = _weights(s2, s2max, cut, sigma, options)
    elif options.method == "damped":
        # sigma w / (sigma^2 s + lambda^2), without forming sigma^2
        lam2 = options.damping * options.damping
        weight = [1 / (sigma * s + lam2 / sigma) for s in s2]
    else:
        raise ValueError(f"unknown pseudo-inverse method {options.method!r}")
    # pinv(X^T) = sum_k weight_k w_k v_k^T  (rows of X by columns of V)
    P = ca.SX.zeros(X.shape[0], cols)
    for r in range(X.shape[0]):
        for c in range(cols):
            acc = 0
            for k in range(cols):
                acc = acc + weight[k] * W[r][k] * V[c][k]
            P[r, c] = acc
    return P if wide else P.T
