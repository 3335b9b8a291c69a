"""An independent NumPy implementation of the law, straight from the paper.

Nothing here uses the symbolic build: the link dynamics come from recursive
Newton-Euler (not from a Lagrangian), task derivatives are written by hand or
taken by sympy (not by CasADi AD), and the pseudo-inverse is
``numpy.linalg.pinv``. Agreement between this module and the generated C is
therefore evidence that both are right.

Run-time inputs are handled the same way: each input becomes a sympy function
of time, so sympy's chain rule (not CasADi's) gives the task's derivatives in
terms of the input's value, rate and acceleration. A run-time payload is one
more rigid body in the Newton-Euler recursion of the last link.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import sympy as sp

from fjm_codegen.config.schema import Arm, PinvOptions, Task, state_symbols

# ---------------------------------------------------------------- dynamics


def _unit(theta):
    return np.array([np.sin(theta), -np.cos(theta)])


def _unit_prime(theta):
    return np.array([np.cos(theta), np.sin(theta)])


def _cross(a, b) -> float:
    return a[0] * b[1] - a[1] * b[0]


def inverse_dynamics(arm: Arm, q, dq, ddq, gravity: bool = True, payload=None) -> np.ndarray:
    """Joint torques of the rigid links by recursive Newton-Euler (planar chain).

    ``payload = (mass, centre, inertia)`` is a rigid body on the last link, its
    centre ``centre`` m from the last joint along the link.
    """
    n = arm.n
    theta, omega, alpha = np.cumsum(q), np.cumsum(dq), np.cumsum(ddq)
    a_origin = np.array([0.0, arm.gravity if gravity else 0.0])  # gravity as base acceleration
    a_com, r_com, r_next = [], [], []
    for i in range(n):
        u, up = _unit(theta[i]), _unit_prime(theta[i])
        r_com.append(arm.com[i] * u)
        r_next.append(arm.length[i] * u)
        a_com.append(a_origin + arm.com[i] * (alpha[i] * up - omega[i] ** 2 * u))
        a_origin = a_origin + arm.length[i] * (alpha[i] * up - omega[i] ** 2 * u)
    tau = np.zeros(n)
    f_next, n_next = np.zeros(2), 0.0
    for i in reversed(range(n)):
        f = arm.mass[i] * a_com[i] + f_next
        moment = (n_next + arm.inertia[i] * alpha[i] + _cross(r_com[i], arm.mass[i] * a_com[i])
                  + _cross(r_next[i], f_next))
        if payload is not None and i == n - 1:
            m_p, c_p, i_p = (float(v) for v in payload)
            u, up = _unit(theta[i]), _unit_prime(theta[i])
            a_p = a_com[i] + (c_p - arm.com[i]) * (alpha[i] * up - omega[i] ** 2 * u)
            f = f + m_p * a_p
            moment = moment + i_p * alpha[i] + _cross(c_p * u, m_p * a_p)
        tau[i] = moment
        f_next, n_next = f, moment
    return tau


def mass_matrix(arm: Arm, q, payload=None) -> np.ndarray:
    n = arm.n
    zero = np.zeros(n)
    return np.column_stack([inverse_dynamics(arm, q, zero, np.eye(n)[j], gravity=False, payload=payload)
                            for j in range(n)])


def bias(arm: Arm, q, dq, payload=None) -> np.ndarray:
    """C(q, q') q' + G(q)."""
    return inverse_dynamics(arm, q, dq, np.zeros(arm.n), gravity=True, payload=payload)


def motor_friction(arm: Arm, w) -> np.ndarray:
    """Motor friction at motor rates ``w``: ``b_v w + f_c tanh(w / coulomb_smoothing)`` (N m)."""
    w = np.asarray(w, dtype=float)
    return (np.asarray(arm.motor_viscous) * w
            + np.asarray(arm.motor_coulomb) * np.tanh(w / arm.coulomb_smoothing))


def joint_damping(arm: Arm, dq_m, dq) -> np.ndarray:
    """Joint damping torque ``d_j (q_m' - q')`` (N m), acting on link and motor alike."""
    return np.asarray(arm.joint_damping) * (np.asarray(dq_m, dtype=float) - np.asarray(dq, dtype=float))


def end_effector(arm: Arm, q) -> np.ndarray:
    theta = np.cumsum(q)
    return sum(arm.length[i] * _unit(theta[i]) for i in range(arm.n))


def end_effector_jacobian(arm: Arm, q) -> np.ndarray:
    theta = np.cumsum(q)
    cols = []
    for j in range(arm.n):
        cols.append(sum(arm.length[i] * _unit_prime(theta[i]) for i in range(j, arm.n)))
    return np.column_stack(cols)


def end_effector_bias(arm: Arm, q, dq) -> np.ndarray:
    """The J'(q, q') q' part of the end-effector acceleration."""
    theta, omega = np.cumsum(q), np.cumsum(dq)
    return -sum(arm.length[i] * omega[i] ** 2 * _unit(theta[i]) for i in range(arm.n))


# ---------------------------------------------------------------- tasks


def _lambdify(exprs, names):
    syms = [sp.Symbol(s, real=True) for s in names]
    return sp.lambdify(syms, sp.Matrix(exprs), modules="numpy")


@dataclass
class ReferenceTask:
    """A task evaluated numerically: ``(A, b, z)`` of eqs (22), (23), (31) and S.

    A task with run-time inputs is evaluated at a given ``r`` (value, rate and
    acceleration of each input): the inputs are sympy functions of ``t`` while
    the derivatives are taken, then replaced by the slots of ``r``.
    """

    arm: Arm
    task: Task

    def __post_init__(self):
        n, task = self.arm.n, self.task
        t = sp.Symbol("t", real=True)
        self._names = ["t"] + [f"q{i + 1}" for i in range(n)] + [f"dq{i + 1}" for i in range(n)]
        self._signals = list(task.reference_layout())
        funcs = {s: sp.Function(s, real=True)(t) for s in task.inputs}

        def of_time(e):  # the inputs as functions of t
            return e.subs({sp.Symbol(s, real=True): f for s, f in funcs.items()}) if funcs else e

        def to_slots(e):  # s''(t), s'(t), s(t) -> the symbols of r, highest order first
            for s, f in funcs.items():
                e = e.subs(sp.Derivative(f, (t, 2)), sp.Symbol(f"{s}_ddot", real=True))
                e = e.subs(sp.Derivative(f, t), sp.Symbol(f"{s}_dot", real=True))
                e = e.subs(f, sp.Symbol(s, real=True))
            return e

        if task.kind == "joint_angle":
            exprs = [e.sym for e in task.q_d]
        elif task.kind == "joint_velocity":
            exprs = [e.sym for e in task.dq_d]
        elif task.kind == "end_effector":
            exprs = [task.x_d.sym, task.y_d.sym]
        else:
            exprs = None
        if exprs is not None:  # f(t), f'(t), f''(t) by sympy
            self._ref = [_lambdify([to_slots(sp.diff(of_time(e), t, k)) for e in exprs], ["t", *self._signals])
                         for k in range(3)]
        else:
            syms = {s: sp.Symbol(s, real=True) for s in state_symbols(n)}
            q = sp.Matrix([syms[f"q{i + 1}"] for i in range(n)])
            dq = sp.Matrix([syms[f"dq{i + 1}"] for i in range(n)])
            A1 = sp.Matrix([[of_time(e.sym) for e in row] for row in task.A])
            phi = A1 * dq - sp.Matrix([of_time(e.sym) for e in task.c])
            A = phi.jacobian(dq)
            b = -(phi.jacobian(q) * dq + phi.diff(t))
            self._raw = [_lambdify([to_slots(v) for v in M], self._names + self._signals) for M in (phi, A, b)]
        if task.S:
            self._S = _lambdify([e.sym for e in task.S], self._names + self._signals)

    def _r(self, r) -> list[float]:
        if not self._signals:
            return []
        if r is None:
            raise ValueError(f"task {self.task.name} takes run-time inputs {', '.join(self.task.inputs)}: give r")
        r = np.asarray(r, dtype=float).reshape(-1)
        if r.size != len(self._signals):
            raise ValueError(f"r must have {len(self._signals)} entries, got {r.size}")
        return list(r)

    def _ref_at(self, t, r=None):
        return [np.asarray(f(t, *self._r(r)), dtype=float).reshape(-1) for f in self._ref]

    def desired(self, t, r=None):
        """``(f, f', f'')`` of the task's reference at ``t`` (``q_d``, ``q_d'`` or ``p_d``); ``None`` for raw."""
        return self._ref_at(t, r) if self.task.kind != "raw" else None

    def evaluate(self, t, q, dq, k, signals=None):
        """Return ``(A, b, z, S)`` at time ``t``; ``k`` is the slow constraint gain, ``signals`` the task's ``r``."""
        arm, n, kind = self.arm, self.arm.n, self.task.kind
        extra = self._r(signals)
        if kind == "joint_angle":
            r, dr, ddr = self._ref_at(t, signals)
            A = np.eye(n)
            z = dq - dr + k * (q - r)
            b = ddr + k * (dr - dq)
        elif kind == "joint_velocity":
            r, dr, _ = self._ref_at(t, signals)
            A = np.eye(n)
            z = dq - r
            b = dr
        elif kind == "end_effector":
            p, dp, ddp = self._ref_at(t, signals)
            A = end_effector_jacobian(arm, q)
            z = A @ dq - dp - k * (p - end_effector(arm, q))
            b = ddp + k * (dp - A @ dq) - end_effector_bias(arm, q, dq)
        else:
            args = (t, *q, *dq, *extra)
            z = np.asarray(self._raw[0](*args), dtype=float).reshape(-1)
            m = z.size
            A = np.asarray(self._raw[1](*args), dtype=float).reshape(m, n)
            b = np.asarray(self._raw[2](*args), dtype=float).reshape(-1)
        S = np.asarray(self._S(t, *q, *dq, *extra), dtype=float).reshape(-1) if self.task.S else np.zeros(n)
        return A, b, z, S


# ---------------------------------------------------------------- the law


def _pinv(Phi: np.ndarray, options: PinvOptions) -> np.ndarray:
    if options.method == "svd":
        return np.linalg.pinv(Phi, rcond=options.rcond)
    m = Phi.shape[0]
    return Phi.T @ np.linalg.inv(Phi @ Phi.T + options.damping**2 * np.eye(m))


class ReferenceController:
    """The paper's law, evaluated in NumPy.

    Parameters
    ----------
    arm, task, pinv : config objects
        The arm, the task with its gains, and the pseudo-inverse options.
    r, p : array_like, optional
        The task's run-time inputs ``r`` and parameters ``p`` (layouts of
        :meth:`~fjm_codegen.config.schema.Task.reference_layout` and
        :meth:`~fjm_codegen.config.schema.Task.parameter_layout`); ``p`` defaults to the
        configured gains and no payload. :meth:`bind` gives the same law at other values.
    """

    def __init__(self, arm: Arm, task: Task, pinv: PinvOptions, r=None, p=None, _task: ReferenceTask | None = None):
        self.arm, self.task, self.pinv = arm, task, pinv
        self._task = _task or ReferenceTask(arm, task)
        self.J = np.diag(arm.motor_inertia)
        self.K = np.diag(arm.stiffness)
        self.B = np.eye(arm.n)
        self.r = None if r is None else np.asarray(r, dtype=float).reshape(-1)
        self.slow_gains, self.fast_gains, self.payload = task.slow, task.fast, None
        if p is not None:
            p = np.asarray(p, dtype=float).reshape(-1)
            if p.size != task.n_p:
                raise ValueError(f"p must have {task.n_p} entries, got {p.size}")
            values = dict(zip(task.parameter_layout(), p))
            if "gains" in task.runtime:
                self.slow_gains = type(task.slow)(k=values["k_slow"], C1=values["C1_slow"])
                self.fast_gains = type(task.fast)(k=values["k_fast"], C1=values["C1_fast"])
            if "payload" in task.runtime:
                self.payload = (values["payload_mass"], values["payload_com"], values["payload_inertia"])
        self.p = p

    def bind(self, r=None, p=None) -> "ReferenceController":
        """The same law at run-time inputs ``r`` and parameters ``p`` (the task's sympy work is shared)."""
        return ReferenceController(self.arm, self.task, self.pinv, r, p, _task=self._task)

    def constraint(self, t: float, q, dq, r=None):
        """``(A, b, z, S)`` of the task at ``(t, q, q')`` with the slow gain k (``r``: the bound inputs by default)."""
        return self._task.evaluate(t, q, dq, self.slow_gains.k, self.r if r is None else r)

    def desired(self, t: float):
        """The task's reference ``(f, f', f'')`` at ``t`` (``None`` for a raw task)."""
        return self._task.desired(t, self.r)

    def slow(self, t: float, q, dq, r=None) -> dict[str, np.ndarray]:
        """The slow law, eq. (43), and the slow torque ``e_s = B u_s - J q''_s``."""
        n, arm, slow = self.arm.n, self.arm, self.slow_gains
        A, b, z, S = self.constraint(t, q, dq, r)
        M = self.J + mass_matrix(arm, q, self.payload)
        friction = motor_friction(arm, dq)  # on the slow manifold the motor turns at q'
        h = bias(arm, q, dq, self.payload) + friction
        Minv_B = np.linalg.solve(M, self.B)
        Minv_h = np.linalg.solve(M, h)
        Phi = A @ Minv_B
        P = _pinv(Phi, self.pinv)
        tau_n = P @ (b + A @ Minv_h) + (np.eye(n) - P @ Phi) @ S
        tau_s = slow.C1 * (P @ z)
        u_s = tau_n + tau_s
        qdd_s = Minv_B @ u_s - Minv_h
        e_s = self.B @ u_s - self.J @ qdd_s - friction
        return {"u_s": u_s, "e_s": e_s, "z": z, "A": A, "b": b, "Phi": Phi}

    def slow_torque_rate(self, t: float, q, dq, ddq, step: float = 1e-4) -> np.ndarray:
        """d e_s / dt along (1, q', q'') by a fourth-order central difference.

        Used by the corrected fast law; independent of the AD in law.py. The
        step balances truncation (~step^4) against rounding (~eps/step). It is
        shrunk for fast motions so that no angle moves by more than ``step``;
        it is not shrunk for large q'': e_s is quadratic in q', which the
        stencil differentiates exactly.
        """
        r = self.r

        def shifted(s):  # the inputs moved by s along their own derivatives, jerk zero
            if r is None or r.size == 0:
                return None
            out = r.copy()
            out[0::3] = r[0::3] + s * r[1::3] + 0.5 * s * s * r[2::3]
            out[1::3] = r[1::3] + s * r[2::3]
            return out

        def at(s):
            return self.slow(t + s, q + s * dq, dq + s * ddq, shifted(s))["e_s"]

        h = step / max(1.0, np.max(np.abs(dq)))
        return (8 * (at(h) - at(-h)) - (at(2 * h) - at(-2 * h))) / (12 * h)

    def parts(self, t: float, x, slow: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """Every intermediate of the law at ``(t, x)``; ``slow`` may pass ``self.slow(t, q, q')`` in."""
        n, arm = self.arm.n, self.arm
        x = np.asarray(x, dtype=float)
        q, dq, q_m, dq_m = x[:n], x[n:2 * n], x[2 * n:3 * n], x[3 * n:]
        fast = self.fast_gains
        if slow is None:
            slow = self.slow(t, q, dq)
        u_s, e_s = slow["u_s"], slow["e_s"]
        # fast law, eq. (46)
        e = self.K @ (q_m - q)
        e_f = e - e_s
        mu = 1.0 / np.min(arm.stiffness)
        K_mu = mu * self.K
        de = self.K @ (dq_m - dq)
        if self.task.fast_law == "corrected":
            ddq = np.linalg.solve(mass_matrix(arm, q, self.payload),
                                  e + joint_damping(arm, dq_m, dq) - bias(arm, q, dq, self.payload))
            de = de - self.slow_torque_rate(t, q, dq, ddq)
        de_f = np.sqrt(mu) * de
        Jinv_Kmu = np.linalg.inv(self.J) @ K_mu
        P_f = _pinv(Jinv_Kmu @ self.B, self.pinv)
        u_f = P_f @ (-fast.k * de_f + Jinv_Kmu @ e_f) + fast.C1 * (P_f @ (de_f + fast.k * e_f))
        # what the motor loses beyond the slow model's friction
        u_f = u_f + motor_friction(arm, dq_m) - motor_friction(arm, dq) + joint_damping(arm, dq_m, dq)
        u_raw = u_s + u_f
        limit = np.asarray(arm.torque_limit, dtype=float)  # per joint
        u = np.clip(u_raw, -limit, limit)
        return {**slow, "u": u, "u_raw": u_raw, "u_f": u_f, "e_f": e_f, "de_f": de_f}

    def __call__(self, t: float, x) -> np.ndarray:
        """Torques ``u`` (N m, clipped) at time ``t`` and state ``x``."""
        return self.parts(t, x)["u"]
