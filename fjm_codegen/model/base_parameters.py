"""The link dynamics' regressor and base parameters, by CasADi AD from the symbolic model.

The link side of the flexible-joint arm, ``D(q) q'' + C(q, q') q' + G(q)``, is linear in each link's standard
parameters ``m_i``, ``h_i = m_i c_i`` (first moment) and ``Io_i = I_i + m_i c_i^2`` (inertia about the joint):
:func:`link_torque` builds it with :func:`fjm_codegen.model.planar.derive` on an arm whose mass, centre of mass and
inertia are written through them (``c = h / m``, ``I = Io - h^2 / m``), and its Jacobian with respect to them is
taken by AD. Numerically (:func:`base_parameters`) the standard parameters reduce to the base parameters, the
combinations the motion determines. Identification (:mod:`fjm_codegen.ident.regressor`) and the stateful
controller's online fit of the link inertial parameters (:func:`fjm_codegen.law.estimator.inertial_regressor`)
both use them. Planar arms.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from fjm_codegen.config.schema import Arm
from fjm_codegen.model.planar import derive


def standard_parameters(arm: Arm) -> np.ndarray:
    """``[m_1..m_n, h_1..h_n, Io_1..Io_n]`` of ``arm``."""
    m, c, inertia = (np.asarray(v, dtype=float) for v in (arm.mass, arm.com, arm.inertia))
    return np.concatenate([m, m * c, inertia + m * c * c])


def standard_names(n: int) -> list[str]:
    return [f"m{i + 1}" for i in range(n)] + [f"h{i + 1}" for i in range(n)] + [f"Io{i + 1}" for i in range(n)]


def link_torque(arm: Arm) -> ca.Function:
    """``(q, dq, ddq, pi) -> D(q) q'' + C(q, q') q' + G(q)`` with ``pi`` the standard parameters.

    Lengths and gravity are those of ``arm``; the inertial parameters come from ``pi``.
    """
    n = arm.n
    pi = ca.SX.sym("pi", 3 * n)
    m, h, io = pi[:n], pi[n:2 * n], pi[2 * n:]
    sym = replace(arm, mass=tuple(m[i] for i in range(n)), com=tuple(h[i] / m[i] for i in range(n)),
                  inertia=tuple(io[i] - h[i] * h[i] / m[i] for i in range(n)))
    model = derive(sym)
    ddq = ca.SX.sym("ddq", n)
    tau = ca.mtimes(model.D, ddq) + ca.mtimes(model.C, model.dq) + model.G
    return ca.Function("link_torque", [model.q, model.dq, ddq, pi], [tau], ["q", "dq", "ddq", "pi"], ["tau"])


@dataclass(frozen=True)
class BaseParameters:
    """Base parameters ``beta = pi[independent] + K_d pi[dependent]`` of the link dynamics.

    ``independent`` and ``dependent`` index the standard parameters
    (:func:`standard_parameters`); ``names`` spell each combination out.
    """

    independent: tuple[int, ...]
    dependent: tuple[int, ...]
    K_d: np.ndarray
    names: tuple[str, ...]
    units: tuple[str, ...]

    def of(self, pi: np.ndarray) -> np.ndarray:
        pi = np.asarray(pi, dtype=float)
        return pi[list(self.independent)] + self.K_d @ pi[list(self.dependent)]


def _key(arm: Arm):
    return (arm.n, arm.length, arm.gravity)


@functools.lru_cache(maxsize=8)
def _base_cached(key) -> tuple:
    n, length, gravity = key
    arm = Arm(mass=(1.0,) * n, length=length, com=tuple(0.5 * v for v in length), inertia=(1.0,) * n,
              motor_inertia=(1.0,) * n, stiffness=(1.0,) * n, gravity=gravity)
    jac = _link_jacobian(arm)
    rng = np.random.default_rng(0)
    rows = []
    for _ in range(40):
        q, dq, ddq = rng.uniform(-np.pi, np.pi, n), rng.normal(0, 2, n), rng.normal(0, 5, n)
        rows.append(np.array(jac(q, dq, ddq, standard_parameters(arm))))
    Y = np.vstack(rows)
    # prefer h and Io as base parameters, the masses as the dependent ones: tip link first
    order = [j for i in reversed(range(n)) for j in (2 * n + i, n + i)] + list(reversed(range(n)))
    chosen: list[int] = []
    tol = 1e-9 * np.linalg.norm(Y)
    for j in order:
        trial = chosen + [j]
        s = np.linalg.svd(Y[:, trial], compute_uv=False)
        if s[-1] > tol:
            chosen = trial
    independent = tuple(sorted(chosen))
    dependent = tuple(j for j in range(3 * n) if j not in chosen)
    Yb, Yd = Y[:, list(independent)], Y[:, list(dependent)]
    K_d = np.linalg.lstsq(Yb, Yd, rcond=None)[0] if dependent else np.zeros((len(independent), 0))
    K_d[np.abs(K_d) < 1e-10] = 0.0
    if dependent and np.linalg.norm(Yb @ K_d - Yd) > 1e-8 * np.linalg.norm(Yd):
        raise RuntimeError("base parameters: the dependent columns are not combinations of the base ones")
    names, units = [], []
    std = standard_names(n)
    for row, j in enumerate(independent):
        i = j % n + 1
        text = f"I{i} + m{i} c{i}^2" if j >= 2 * n else f"m{i} c{i}"
        for col, d in enumerate(dependent):
            if K_d[row, col]:
                text += f" + {K_d[row, col]:.6g} {std[d]}"
        names.append(text)
        units.append("kg m^2" if j >= 2 * n else "kg m")
    return independent, dependent, K_d, tuple(names), tuple(units)


def base_parameters(arm: Arm) -> BaseParameters:
    """The base parameters of ``arm``'s link dynamics (they depend on lengths and gravity only)."""
    independent, dependent, K_d, names, units = _base_cached(_key(arm))
    return BaseParameters(independent, dependent, K_d.copy(), names, units)


def _link_jacobian(arm: Arm) -> ca.Function:
    f = link_torque(arm)
    q, dq, ddq, pi = (ca.SX.sym(s, arm.n if s != "pi" else 3 * arm.n) for s in ("q", "dq", "ddq", "pi"))
    return ca.Function("link_jacobian", [q, dq, ddq, pi], [ca.jacobian(f(q, dq, ddq, pi), pi)])
