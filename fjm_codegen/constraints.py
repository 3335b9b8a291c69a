"""Servo constraints: the first-order form (23) and, by AD, the second-order form (22).

A task gives ``A1(q, q', t) q' = c(q, q', t)`` (eq. 23). Its violation is
``phi = A1 q' - c``; differentiating ``phi`` along the motion gives

    (d phi / d q') q'' = -(d phi / d q) q' - d phi / d t      i.e.  A q'' = b  (eq. 22)

so ``A = d phi / d q'`` (equal to ``A1`` when A1 and c do not depend on q') and
``b`` are produced by CasADi, never by hand.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from .config import Task
from .expressions import to_casadi
from .model import ArmModel


@dataclass(frozen=True)
class ServoConstraint:
    """The constraint of one task as SX in (t, q, q') and the slow gain k."""

    A1: ca.SX  # first-order matrix of eq. (23)
    c: ca.SX
    phi: ca.SX  # violation z = A1 q' - c (eq. 31)
    A: ca.SX  # acceleration-level matrix of eq. (22)
    b: ca.SX
    S: ca.SX  # null-space torque of eq. (29)

    @property
    def m(self) -> int:
        return self.phi.numel()


def _time_derivative(expr: ca.SX, t: ca.SX) -> ca.SX:
    return ca.jacobian(expr, t)


def servo_constraint(task: Task, model: ArmModel, t: ca.SX, k: ca.SX) -> ServoConstraint:
    """Build the constraint of ``task`` on ``model``; ``k`` is the slow gain (SX or float)."""
    n = model.n
    q, dq = model.q, model.dq
    names = {"t": t}
    names.update({f"q{i + 1}": q[i] for i in range(n)})
    names.update({f"dq{i + 1}": dq[i] for i in range(n)})

    def sx(exprs) -> ca.SX:
        return ca.vertcat(*[to_casadi(e.sym, names) for e in exprs])

    if task.kind == "joint_angle":  # (q' - q_d') + k (q - q_d) = 0, eq. (48)
        q_d = sx(task.q_d)
        A1 = ca.SX.eye(n)
        c = _time_derivative(q_d, t) - k * (q - q_d)
    elif task.kind == "joint_velocity":  # q' = q_d', eq. (55)
        A1 = ca.SX.eye(n)
        c = sx(task.dq_d)
    elif task.kind == "end_effector":  # p' = p_d' + k (p_d - p), eq. (58)
        p = model.end_effector()
        p_d = sx((task.x_d, task.y_d))
        A1 = ca.jacobian(p, q)
        c = _time_derivative(p_d, t) + k * (p_d - p)
    elif task.kind == "raw":
        A1 = ca.vertcat(*[ca.horzcat(*[to_casadi(e.sym, names) for e in row]) for row in task.A])
        c = sx(task.c)
    else:  # config validation makes this unreachable
        raise ValueError(f"unknown task kind {task.kind!r}")

    phi = ca.mtimes(A1, dq) - c
    A = ca.jacobian(phi, dq)
    b = -(ca.mtimes(ca.jacobian(phi, q), dq) + _time_derivative(phi, t))
    S = sx(task.S) if task.S else ca.SX.zeros(n)
    return ServoConstraint(A1=A1, c=c, phi=phi, A=A, b=b, S=S)
