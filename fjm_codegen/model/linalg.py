"""Linear algebra on CasADi expressions shared by the model, the law and identification."""

from __future__ import annotations

import casadi as ca


def spd_solve(M: ca.SX, R: ca.SX) -> ca.SX:
    """Solve ``M X = R`` for symmetric positive definite ``M`` by an unrolled LDL^T.

    Unlike cofactor formulas, the cost grows as n^3 and it is stable for any n.
    """
    n = M.shape[0]
    L = [[None] * n for _ in range(n)]
    d = [None] * n
    for j in range(n):
        dj = M[j, j]
        for k in range(j):
            dj = dj - L[j][k] * L[j][k] * d[k]
        d[j] = dj
        for i in range(j + 1, n):
            lij = M[i, j]
            for k in range(j):
                lij = lij - L[i][k] * L[j][k] * d[k]
            L[i][j] = lij / dj
    cols = []
    for c in range(R.shape[1]):
        y = [None] * n
        for i in range(n):
            yi = R[i, c]
            for k in range(i):
                yi = yi - L[i][k] * y[k]
            y[i] = yi
        x = [None] * n
        for i in reversed(range(n)):
            xi = y[i] / d[i]
            for k in range(i + 1, n):
                xi = xi - L[k][i] * x[k]
            x[i] = xi
        cols.append(ca.vertcat(*x))
    return ca.horzcat(*cols)
