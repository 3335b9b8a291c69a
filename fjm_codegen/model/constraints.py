"""Servo constraints: the first-order form (23) and, by AD, the second-order form (22).

A task gives ``A1(q, q', t) q' = c(q, q', t)`` (eq. 23). An end-effector task
constrains the tip's position (2-D, or 3-D with ``z_d`` on a URDF arm) and
optionally a tool axis's direction (:func:`tip_quantities`). Its violation is
``phi = A1 q' - c``; differentiating ``phi`` along the motion gives

    (d phi / d q') q'' = -(d phi / d q) q' - d phi / d t      i.e.  A q'' = b  (eq. 22)

so ``A = d phi / d q'`` (equal to ``A1`` when A1 and c do not depend on q') and
``b`` are produced by CasADi, never by hand.

A task with run-time inputs (``inputs = ["px", ...]``) gets the symbol vector
``r = [px, px', px'', ...]``; ``d/dt`` is then the total derivative
``d/dt = d/dt|_r + (d/dr) r'`` with ``r' = [px', px'', 0, ...]`` (the signal's
jerk is not an input), again by AD (:func:`total_time_derivative`).

With ``approach_speed = V`` an end-effector or joint-angle task's feedback
``k e`` (``e = p_d - p`` or ``q_d - q``) becomes the smooth saturation
:func:`bounded_feedback`, ``k e / sqrt(1 + (k |e| / V)^2)``: the same to first
order near the path, never faster than ``V`` far from it. It is part of ``c``,
so ``b`` follows by the same AD.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from fjm_codegen.config.expressions import to_casadi
from fjm_codegen.config.schema import Task
from fjm_codegen.model.planar import ArmModel


@dataclass(frozen=True)
class ServoConstraint:
    """The constraint of one task as SX in (t, q, q') and the slow gain k."""

    A1: ca.SX  # first-order matrix of eq. (23)
    c: ca.SX
    phi: ca.SX  # violation z = A1 q' - c (eq. 31)
    A: ca.SX  # acceleration-level matrix of eq. (22)
    b: ca.SX
    S: ca.SX  # null-space torque of eq. (29)
    #: m x r with orthonormal columns whose span holds the range of ``A`` (r < m), or None (the whole space)
    range_basis: ca.SX | None = None

    @property
    def m(self) -> int:
        return self.phi.numel()


def reference_rate(r: ca.SX) -> ca.SX:
    """``r'`` for ``r = [s, s', s'', ...]``: ``[s', s'', 0, ...]`` (the jerk is taken as zero)."""
    rows = []
    for i in range(r.numel() // 3):
        rows += [r[3 * i + 1], r[3 * i + 2], ca.SX(0)]
    return ca.vertcat(*rows) if rows else ca.SX(0, 1)


def total_time_derivative(expr: ca.SX, t: ca.SX, r: ca.SX | None = None) -> ca.SX:
    """``d expr / dt`` with the run-time inputs ``r`` as signals of time (chain rule by AD)."""
    out = ca.jacobian(expr, t)
    if r is not None and r.numel():
        out = out + ca.jtimes(expr, r, reference_rate(r))
    return out


def bounded_feedback(k, e: ca.SX, speed: float | None) -> ca.SX:
    """The servo constraint's feedback on the error ``e``: ``k e``, or with ``speed = V``
    ``k e / sqrt(1 + (k |e| / V)^2)`` (``|e|`` the Euclidean norm of ``e``).

    The saturation keeps the direction of ``e``; its length ``k |e| / sqrt(1 + (k |e| / V)^2)`` is
    below both ``k |e|`` and ``V``, and ``k e (1 - (k |e| / V)^2 / 2 + ...)`` near ``e = 0``. It is
    smooth everywhere (the root's argument is at least 1), so ``b`` takes its derivatives by AD.
    """
    if speed is None:
        return k * e
    ke = k * e
    return ke / ca.sqrt(1 + ca.dot(ke, ke) / (float(speed) ** 2))


def tip_quantities(model: ArmModel, task: Task, q: ca.SX | None = None) -> ca.SX:
    """What an end-effector task constrains: the tip's ``x, y`` (and ``z`` with ``z_d``) in the root frame,
    then with a tool axis the root-frame direction of ``tool_axis`` (a URDF arm's tip frame)."""
    p = model.end_effector(q)[:len(task.position_d)]
    if task.tool_axis is not None:
        p = ca.vertcat(p, model.tool_axis(task.tool_axis, q))
    return p


def axis_complement(axis) -> np.ndarray:
    """Two orthonormal vectors (columns, 3 x 2) perpendicular to ``axis``, in numbers."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    e = np.zeros(3)
    e[int(np.argmin(np.abs(a)))] = 1.0
    b1 = e - np.dot(e, a) * a
    b1 = b1 / np.linalg.norm(b1)
    return np.column_stack([b1, np.cross(a, b1)])


def tool_axis_range_basis(model: ArmModel, task: Task) -> ca.SX:
    """A basis of the rows an end-effector task with a tool axis can reach (``m x (m - 1)``).

    The tool axis ``v = R a`` keeps its length, so ``v^T dv/dq = 0``: its three rows
    of ``A`` lie in the plane perpendicular to ``v``, which the tip frame spans with
    ``R b1, R b2`` (``b1, b2`` perpendicular to ``a``). The position rows are kept whole.
    """
    k = len(task.position_d)
    plane = ca.mtimes(model.tip_rotation, ca.DM(axis_complement(task.tool_axis)))  # 3 x 2
    T = ca.SX.zeros(k + 3, k + 2)
    T[:k, :k] = ca.SX.eye(k)
    T[k:, k:] = plane
    return T


def tip_rates(model, task: Task, motion) -> tuple[ca.SX, ca.SX, ca.SX]:
    """``A1``, ``A1 q'`` and ``A1' q'`` of an end-effector task from the tip's recursion (a URDF arm).

    Rows are the tip position's ``x, y[, z]``, then with a tool axis ``v`` its rate
    ``omega x v`` (``A1 = -[v] J_w``) and ``alpha x v + omega x (omega x v)``.
    """
    k = len(task.position_d)
    A1, A1_dq, A1_rate = motion.J_v[:k, :], ca.mtimes(motion.J_v[:k, :], model.dq), motion.a_bias[:k]
    if task.tool_axis is not None:
        v = model.tool_axis(task.tool_axis)
        w = motion.omega
        vx = ca.vertcat(ca.horzcat(0, -v[2], v[1]), ca.horzcat(v[2], 0, -v[0]), ca.horzcat(-v[1], v[0], 0))
        v_dot = _cross(w, v)
        A1 = ca.vertcat(A1, -ca.mtimes(vx, motion.J_w))
        A1_dq = ca.vertcat(A1_dq, v_dot)
        A1_rate = ca.vertcat(A1_rate, _cross(motion.alpha_bias, v) + _cross(w, v_dot))
    return A1, A1_dq, A1_rate


def _cross(a: ca.SX, b: ca.SX) -> ca.SX:
    return ca.vertcat(a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def servo_constraint(task: Task, model: ArmModel, t: ca.SX, k: ca.SX, r: ca.SX | None = None) -> ServoConstraint:
    """Build the constraint of ``task`` on ``model``; ``k`` is the slow gain (SX or float).

    ``r`` holds the run-time inputs of the task (``3 * len(task.inputs)`` symbols,
    value, rate and acceleration input by input); required when the task has inputs.
    """
    n = model.n
    q, dq = model.q, model.dq
    names = {"t": t}
    if task.inputs:
        if r is None or r.numel() != task.n_r:
            raise ValueError(f"task {task.name} has inputs {', '.join(task.inputs)}: give r of {task.n_r} symbols")
        names.update({s: r[3 * i] for i, s in enumerate(task.inputs)})
    names.update({f"q{i + 1}": q[i] for i in range(n)})
    names.update({f"dq{i + 1}": dq[i] for i in range(n)})

    def sx(exprs) -> ca.SX:
        return ca.vertcat(*[to_casadi(e.sym, names) for e in exprs])

    A1_rate = None  # J' q' when the model gives it (else by AD)

    if task.kind == "joint_angle":  # (q' - q_d') + k (q - q_d) = 0, eq. (48)
        q_d = sx(task.q_d)
        A1 = ca.SX.eye(n)
        if task.approach_speed is None:
            c = total_time_derivative(q_d, t, r) - k * (q - q_d)
        else:  # the feedback bounded by approach_speed (rad/s)
            c = total_time_derivative(q_d, t, r) + bounded_feedback(k, q_d - q, task.approach_speed)
    elif task.kind == "joint_velocity":  # q' = q_d', eq. (55)
        A1 = ca.SX.eye(n)
        c = sx(task.dq_d)
    elif task.kind == "end_effector":  # p' = p_d' + k (p_d - p), eq. (58)
        p = tip_quantities(model, task)
        p_d = sx(task.position_d + task.axis_d)
        if task.approach_speed is None:
            c = total_time_derivative(p_d, t, r) + k * (p_d - p)
        else:  # the tip's feedback bounded by approach_speed (m/s); a tool axis's rows keep k e
            rows = len(task.position_d)
            e = p_d - p
            feedback = bounded_feedback(k, e[:rows], task.approach_speed)
            if e.numel() > rows:
                feedback = ca.vertcat(feedback, k * e[rows:])
            c = total_time_derivative(p_d, t, r) + feedback
        motion = getattr(model, "tip", None)
        if motion is not None:  # a URDF arm: J, J q' and J' q' from the kinematic recursion, O(n)
            A1, A1_dq, A1_rate = tip_rates(model, task, motion)
        else:
            A1 = ca.jacobian(p, q)
            A1_dq = ca.jtimes(p, q, dq)  # J q' by one forward sweep: b's (d phi/dq) q' is forward over forward
    elif task.kind == "raw":
        A1 = ca.vertcat(*[ca.horzcat(*[to_casadi(e.sym, names) for e in row]) for row in task.A])
        c = sx(task.c)
    else:  # config validation makes this unreachable
        raise ValueError(f"unknown task kind {task.kind!r}")

    if task.kind != "end_effector":
        A1_dq = ca.mtimes(A1, dq)
    phi = A1_dq - c
    A = ca.jacobian(phi, dq)
    if A1_rate is not None:  # (d phi/dq) q' = J' q' - (dc/dq) q', with J' q' known
        b = -(A1_rate - ca.jtimes(c, q, dq) + total_time_derivative(phi, t, r))
    else:  # (d phi / d q) q' by one forward sweep (a directional derivative), not the full Jacobian
        b = -(ca.jtimes(phi, q, dq) + total_time_derivative(phi, t, r))
    S = sx(task.S) if task.S else ca.SX.zeros(n)
    basis = None
    if task.kind == "end_effector" and task.tool_axis is not None:
        basis = tool_axis_range_basis(model, task)
    return ServoConstraint(A1=A1, c=c, phi=phi, A=A, b=b, S=S, range_basis=basis)
