"""Linear algebra on CasADi expressions shared by the model, the law and identification."""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca


@dataclass(frozen=True)
class LDLFactor:
    """``M = L diag(d) L^T`` of a symmetric positive definite ``M``, as straight-line SX.

    ``L[i][j]`` (``i > j``) are the entries below the unit diagonal, ``d`` the
    pivots. One factor serves any number of right-hand sides (:meth:`solve`),
    so the law factors the mass matrix once per step.
    """

    L: tuple[tuple[ca.SX | None, ...], ...]
    d: tuple[ca.SX, ...]

    @property
    def n(self) -> int:
        return len(self.d)

    def solve(self, R: ca.SX) -> ca.SX:
        """``M^-1 R`` by forward and back substitution, column by column."""
        n, L, d = self.n, self.L, self.d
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
        return ca.horzcat(*cols) if cols else ca.SX(n, 0)


def ldl_factor(M: ca.SX) -> LDLFactor:
    """Factor symmetric positive definite ``M`` as ``L diag(d) L^T`` (unrolled, no pivoting).

    Only the lower triangle of ``M`` is read. Unlike cofactor formulas the cost
    grows as n^3 / 6 and the factorisation is stable for any n.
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
    return LDLFactor(L=tuple(tuple(row) for row in L), d=tuple(d))


def spd_solve(M: ca.SX, R: ca.SX) -> ca.SX:
    """Solve ``M X = R`` for symmetric positive definite ``M`` by an unrolled LDL^T."""
    return ldl_factor(M).solve(R)


def abs_bound(expr: ca.SX, symbols: ca.SX) -> list[float]:
    """Upper bounds of ``|expr[k]|`` over all real values of ``symbols`` (``inf`` where unbounded).

    Interval arithmetic over the expression's SX instruction list: every
    symbol ranges over the whole real line, ``sin`` and ``cos`` give
    ``[-1, 1]``, and any operation without an interval rule here gives the
    whole real line. The bounds hold but are not tight.
    """
    import math

    inf = math.inf
    f = ca.Function("bound", [symbols], [ca.densify(ca.vec(expr))])
    w: dict[int, tuple[float, float]] = {}
    out = [inf] * f.nnz_out(0)

    def mul(a, b):
        products = []
        for x in a:
            for y in b:
                products.append(0.0 if x == 0 or y == 0 else x * y)  # 0 * inf is 0 for a bound
        return min(products), max(products)

    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        i, o = f.instruction_input(k), f.instruction_output(k)
        if op == ca.OP_OUTPUT:
            lo, hi = w[i[0]]
            out[o[1]] = max(abs(lo), abs(hi))
            continue
        a = w.get(i[0]) if len(i) else None
        b = w.get(i[1]) if len(i) > 1 else None
        if op == ca.OP_CONST:
            v = f.instruction_constant(k)
            r = (v, v)
        elif op == ca.OP_INPUT:
            r = (-inf, inf)
        elif op == ca.OP_ASSIGN:
            r = a
        elif op == ca.OP_ADD:
            r = (a[0] + b[0], a[1] + b[1])
        elif op == ca.OP_SUB:
            r = (a[0] - b[1], a[1] - b[0])
        elif op == ca.OP_MUL:
            r = mul(a, b)
        elif op == ca.OP_NEG:
            r = (-a[1], -a[0])
        elif op == ca.OP_TWICE:
            r = (2 * a[0], 2 * a[1])
        elif op == ca.OP_SQ:
            m = max(abs(a[0]), abs(a[1]))
            r = (0.0 if a[0] <= 0 <= a[1] else min(a[0] * a[0], a[1] * a[1]), m * m)
        elif op in (ca.OP_SIN, ca.OP_COS):
            r = (-1.0, 1.0)
        else:
            r = (-inf, inf)
        if any(math.isnan(v) for v in r):
            r = (-inf, inf)
        w[o[0]] = r
    return out
