"""The PID baseline of section 4.1 of the paper, in two independent forms.

The paper's law is

    u = -A^+ (Kp e + Ki int(e) + Kd e'),    e = y(q) - r(t),

with ``y(q)`` the task output (the joint angles, or the end-effector position
for an end-effector task), ``A = dy/dq`` and ``r(t)`` the reference, clipped
to the same torque limit as the U-K law. The paper does not say which angles
``q`` are fed back. On the flexible plant this matters:

- ``feedback="link"`` (non-collocated): the link angles and rates, measured
  across the elastic joints. With the paper's gains the full 4n-state plant
  diverges.
- ``feedback="motor"`` (collocated, the default): the motor angles and rates.
  This loop is stable. At rest the links then sit ``K^-1 G`` away from the
  motors, a gravity deflection the PID never sees.

A ``joint_velocity`` task gives a rate reference ``q_d'(t)``. The PID then
tracks its integral ``r(t) = q(0) + int_0^t q_d'``, so that ``e' = q' - q_d'``
is the velocity error. ``raw`` tasks have no position-level output, so they
have no PID baseline.

:func:`pid_function` builds the law as CasADi SX, which is printed into the
compiled closed loop. :class:`NumpyPid` is a separate NumPy implementation on
top of :mod:`fjm_codegen.check.reference`, used by the NumPy backend.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import sympy as sp

from fjm_codegen.check import reference
from fjm_codegen.config.expressions import to_casadi
from fjm_codegen.config.schema import Arm, ConfigError, PinvOptions, Task
from fjm_codegen.law.pinv import pseudo_inverse
from fjm_codegen.model.planar import ArmModel

FEEDBACKS = ("motor", "link")


@dataclass(frozen=True)
class PidGains:
    """Diagonal PID gains, one entry per task output (section 4.1)."""

    kp: tuple[float, ...]
    ki: tuple[float, ...]
    kd: tuple[float, ...]


#: The gains of section 4.1: Kp = diag(4000, 3000), Ki = diag(4000, 5000), Kd = diag(1600, 2000).
PAPER_GAINS = PidGains(kp=(4000.0, 3000.0), ki=(4000.0, 5000.0), kd=(1600.0, 2000.0))


def default_gains(m: int) -> PidGains:
    """The paper's gains for ``m`` task outputs (the last entry repeated when ``m > 2``)."""
    def pad(values):
        return tuple(values[i] if i < len(values) else values[-1] for i in range(m))
    return PidGains(pad(PAPER_GAINS.kp), pad(PAPER_GAINS.ki), pad(PAPER_GAINS.kd))


def check_task(task: Task) -> None:
    """Raise :class:`ConfigError` if ``task`` has no PID baseline."""
    if task.kind == "raw":
        raise ConfigError(f"task.{task.name}.kind",
                          "the PID baseline needs a joint_angle, joint_velocity or end_effector task, not raw")


def n_outputs(task: Task, n: int) -> int:
    """Number of task outputs (and integral states) of the PID."""
    return len(task.position_d) if task.kind == "end_effector" else n


def _time_symbol(exprs) -> sp.Symbol:
    for e in exprs:
        for s in e.sym.free_symbols:
            if s.name == "t":
                return s
    return sp.Symbol("t", real=True)


def reference_signals(task: Task, q0) -> tuple[list[sp.Expr], list[sp.Expr], sp.Symbol]:
    """``(r(t), r'(t), t)`` as sympy expressions: the position-level reference of the PID."""
    check_task(task)
    if task.kind == "joint_angle":
        exprs = [e.sym for e in task.q_d]
        t = _time_symbol(task.q_d)
    elif task.kind == "end_effector":
        exprs = [e.sym for e in task.position_d]
        t = _time_symbol(task.position_d)
    else:  # joint_velocity: integrate the rate reference from the initial angles
        t = _time_symbol(task.dq_d)
        s = sp.Dummy("s", real=True)
        exprs = []
        for i, e in enumerate(task.dq_d):
            integral = sp.integrate(e.sym.subs(t, s), (s, 0, t))
            if integral.has(sp.Integral):
                raise ConfigError(f"task.{task.name}.dq_d[{i}]",
                                  "the PID baseline needs a closed-form integral of the rate reference")
            exprs.append(float(q0[i]) + integral)
        return exprs, [e.sym for e in task.dq_d], t
    return exprs, [sp.diff(e, t) for e in exprs], t


def pid_function(model: ArmModel, task: Task, gains: PidGains | None = None, feedback: str = "motor",
                 q0=None) -> ca.Function:
    """The PID as SX: ``(t, x, xi) -> (u, e)``.

    ``xi`` holds the integral of the task error and ``e`` is its derivative
    (the error itself), so the closed loop integrates ``xi' = e``.

    Parameters
    ----------
    model : ArmModel
        The symbolic arm.
    task : Task
        A ``joint_angle``, ``joint_velocity`` or ``end_effector`` task.
    gains : PidGains, optional
        Default: the paper's gains (:data:`PAPER_GAINS`).
    feedback : {"motor", "link"}
        Which angles and rates are fed back (see the module docstring).
    q0 : array_like, optional
        Initial angles of the fed-back side, the start of the integrated
        reference of a ``joint_velocity`` task (default zero).
    """
    if feedback not in FEEDBACKS:
        raise ValueError(f"feedback must be one of {FEEDBACKS}, got {feedback!r}")
    n = model.n
    m = n_outputs(task, n)
    gains = gains or default_gains(m)
    q0 = np.zeros(n) if q0 is None else np.asarray(q0, dtype=float)
    t = ca.SX.sym("t")
    x = ca.SX.sym("x", 4 * n)
    xi = ca.SX.sym("xi", m)
    offset = 0 if feedback == "link" else 2 * n
    q, dq = x[offset:offset + n], x[offset + n:offset + 2 * n]
    r_sym, dr_sym, t_sym = reference_signals(task, q0)
    names = {t_sym.name: t}
    r = ca.vertcat(*[to_casadi(sp.sympify(e), names) for e in r_sym])
    dr = ca.vertcat(*[to_casadi(sp.sympify(e), names) for e in dr_sym])
    if task.kind == "end_effector":
        y = model.end_effector(q)[:len(task.position_d)]
        A = ca.jacobian(y, q)
    else:
        y, A = q, ca.SX.eye(n)
    e = y - r
    de = ca.mtimes(A, dq) - dr
    v = ca.diag(ca.DM(gains.kp)) @ e + ca.diag(ca.DM(gains.ki)) @ xi + ca.diag(ca.DM(gains.kd)) @ de
    if task.kind == "end_effector":
        A_pinv = pseudo_inverse(A, PinvOptions())  # A has rank 1 at the stretched start
    else:
        A_pinv = ca.SX.eye(n)
    limit = ca.DM(model.arm.torque_limit)  # per joint
    u = ca.fmin(ca.fmax(-ca.mtimes(A_pinv, v), -limit), limit)
    outs = ca.cse([ca.densify(u), ca.densify(e)])
    return ca.Function("pid", [t, x, xi], outs, ["t", "x", "xi"], ["u", "e"])


class NumpyPid:
    """The same PID in NumPy, built on :mod:`fjm_codegen.check.reference` (``numpy.linalg.pinv``).

    Parameters are those of :func:`pid_function`, with the arm instead of the model.
    """

    def __init__(self, arm: Arm, task: Task, gains: PidGains | None = None, feedback: str = "motor", q0=None):
        if feedback not in FEEDBACKS:
            raise ValueError(f"feedback must be one of {FEEDBACKS}, got {feedback!r}")
        self.arm, self.task, self.feedback = arm, task, feedback
        n = arm.n
        self.m = n_outputs(task, n)
        g = gains or default_gains(self.m)
        self.kp, self.ki, self.kd = (np.asarray(v, dtype=float) for v in (g.kp, g.ki, g.kd))
        q0 = np.zeros(n) if q0 is None else np.asarray(q0, dtype=float)
        r, dr, t = reference_signals(task, q0)
        self._r = sp.lambdify([t], sp.Matrix(r), modules="numpy")
        self._dr = sp.lambdify([t], sp.Matrix(dr), modules="numpy")

    def __call__(self, t: float, x, xi) -> tuple[np.ndarray, np.ndarray]:
        """``(u, e)``: clipped torques and the task error (the integrand of ``xi``)."""
        n, arm = self.arm.n, self.arm
        x = np.asarray(x, dtype=float)
        offset = 0 if self.feedback == "link" else 2 * n
        q, dq = x[offset:offset + n], x[offset + n:offset + 2 * n]
        r = np.asarray(self._r(t), dtype=float).reshape(-1)
        dr = np.asarray(self._dr(t), dtype=float).reshape(-1)
        if self.task.kind == "end_effector":
            A = reference.end_effector_jacobian(arm, q)
            y = reference.end_effector(arm, q)
            A_pinv = np.linalg.pinv(A, rcond=1e-10)
        else:
            A, y, A_pinv = np.eye(n), q, np.eye(n)
        e = y - r
        de = A @ dq - dr
        u = -A_pinv @ (self.kp * e + self.ki * np.asarray(xi, dtype=float) + self.kd * de)
        limit = np.asarray(arm.torque_limit, dtype=float)
        return np.clip(u, -limit, limit), e
