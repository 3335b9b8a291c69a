"""Excitation design: a periodic joint trajectory that makes the identification well conditioned.

Each joint follows a finite Fourier series with ``L`` harmonics of the base
frequency ``w = 2 pi / period``,

    q_i(t) = sum_l a_il sin(l w t) + b_il (cos(l w t) - 1),

so that ``q(0) = 0`` (the arm hangs at rest, where every closed-loop run
starts) and, by one linear constraint per joint, ``q'(0) = 0``. The
coefficients minimise the condition number of the stacked identification
regressor (:mod:`fjm_codegen.ident.regressor`) at ``N`` instants over one period,
predicted with the nominal model: the joint torque is the rigid-body one,
``tau = D q'' + C q' + G``, the deflection ``tau / K``, the motor torque
``u = tau + J q'' + F(q')``. The columns are scaled to unit norm first (the
condition number then measures how nearly parallel they are, whatever their
units); the joint-damping columns are left out (they need the deflection
rate, which the rigid prediction does not give) and the Coulomb columns use a
smoothing of at least :data:`DESIGN_SMOOTHING` so that the objective is smooth.

The problem is solved by IPOPT (bundled with CasADi) with a limited-memory
Hessian. The condition number is a CasADi callback that takes the singular
values by NumPy and gives IPOPT its exact gradient,
``d cond / d W = (u_1 v_1^T) / s_min - (s_max / s_min^2) u_p v_p^T``.
Constraints, at ``4 N`` instants of a period: ``|q_i| <= angle_limit_i``,
``|q_i'| <= rate_limit_i`` and ``|u_i| <= torque_limit_i`` (the ``[excite]``
table; defaults in :mod:`fjm_codegen.config.schema`). A few seeded starts are tried;
the best feasible result is kept.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from fjm_codegen.config.schema import Config, ExciteLimits, Gains
from fjm_codegen.ident.regressor import layout, stacked_function
from fjm_codegen.model.planar import derive

#: Most harmonics per joint (a config expression holds at most 2000 characters).
MAX_HARMONICS = 10

#: Smallest Coulomb smoothing (rad/s) used inside the design objective.
DESIGN_SMOOTHING = 0.05


class ExciteError(ValueError):
    """The design cannot be done with the given options (bad input: exit 2)."""


@dataclass
class ExciteResult:
    """A designed excitation: Fourier coefficients ``a``, ``b`` (n, L) of each joint."""

    a: np.ndarray
    b: np.ndarray
    period: float
    horizon: float
    cond: float
    cond_start: float
    limits: ExciteLimits
    peak_angle: np.ndarray
    peak_rate: np.ndarray
    peak_torque: np.ndarray
    wall_time: float
    status: str

    @property
    def omega(self) -> float:
        return 2 * math.pi / self.period

    def trajectory(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``q, q', q''`` at times ``t`` (each (len(t), n))."""
        return _series(self.a, self.b, self.omega, np.asarray(t, dtype=float))

    def expressions(self) -> list[str]:
        """The series of each joint as a config expression in ``t``."""
        out = []
        for i in range(self.a.shape[0]):
            terms = []
            for l in range(self.a.shape[1]):
                w = (l + 1) * self.omega
                terms.append(f"{float(self.a[i, l])!r}*sin({float(w)!r}*t)")
                terms.append(f"{float(self.b[i, l])!r}*(cos({float(w)!r}*t) - 1)")
            out.append(" + ".join(terms).replace("+ -", "- "))
        return out

    def summary(self) -> str:
        lim = self.limits
        fmt = lambda v: ", ".join(f"{x:.3g}" for x in v)  # noqa: E731
        return (f"excite: {self.a.shape[1]} harmonics of {1 / self.period:.4g} Hz (period {self.period:g} s, "
                f"horizon {self.horizon:g} s); condition number {self.cond:.4g} (start {self.cond_start:.4g}); "
                f"peak |q| {fmt(self.peak_angle)} rad (limit {fmt(lim.angle_limit)}), "
                f"|q'| {fmt(self.peak_rate)} rad/s (limit {fmt(lim.rate_limit)}), "
                f"|u| {fmt(self.peak_torque)} N m (limit {fmt(lim.torque_limit)}); "
                f"IPOPT {self.status}; wall {self.wall_time:.1f} s")


def _series(a, b, w, t):
    L = a.shape[1]
    k = np.arange(1, L + 1) * w
    s, c = np.sin(np.outer(t, k)), np.cos(np.outer(t, k))
    q = s @ a.T + (c - 1) @ b.T
    dq = (c * k) @ a.T - (s * k) @ b.T
    ddq = -(s * k ** 2) @ a.T - (c * k ** 2) @ b.T
    return q, dq, ddq


def _series_sx(x, n, L, w, t):
    a = ca.reshape(x[:n * L], L, n).T
    b = ca.reshape(x[n * L:], L, n).T
    q, dq, ddq = [], [], []
    for i in range(n):
        qi = dqi = ddqi = 0
        for l in range(L):
            k = (l + 1) * w
            s, c = math.sin(k * t), math.cos(k * t)
            qi = qi + a[i, l] * s + b[i, l] * (c - 1)
            dqi = dqi + k * (a[i, l] * c - b[i, l] * s)
            ddqi = ddqi - k * k * (a[i, l] * s + b[i, l] * c)
        q.append(qi), dq.append(dqi), ddq.append(ddqi)
    return ca.vertcat(*q), ca.vertcat(*dq), ca.vertcat(*ddq)


class _Cond(ca.Callback):
    """``W -> cond(W)`` (2-norm) with its exact Jacobian."""

    def __init__(self, name, rows, cols):
        ca.Callback.__init__(self)
        self.rows, self.cols = rows, cols
        self._jac = None
        self.construct(name, {})

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self.rows, self.cols)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(1, 1)

    def eval(self, arg):
        s = np.linalg.svd(np.array(arg[0]), compute_uv=False)
        return [s[0] / s[-1] if s[-1] > 0 else 1e300]

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        self._jac = _CondJacobian(name, self.rows, self.cols, opts)
        return self._jac


class _CondJacobian(ca.Callback):
    def __init__(self, name, rows, cols, opts):
        ca.Callback.__init__(self)
        self.rows, self.cols = rows, cols
        self.construct(name, opts)

    def get_n_in(self):
        return 2

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self.rows, self.cols) if i == 0 else ca.Sparsity.dense(1, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(1, self.rows * self.cols)

    def eval(self, arg):
        U, s, Vt = np.linalg.svd(np.array(arg[0]), full_matrices=False)
        g = np.outer(U[:, 0], Vt[0]) / s[-1] - s[0] / s[-1] ** 2 * np.outer(U[:, -1], Vt[-1])
        return [g.reshape(1, -1, order="F")]  # CasADi vectorises column by column


def design(config: Config, horizon: float = 10.0, period: float | None = None, harmonics: int = 5,
           points: int = 60, starts: int = 3, seed: int = 0, max_iter: int = 80,
           progress: bool = False) -> ExciteResult:
    """Design the excitation for ``config``'s arm within ``config.excite_limits()``.

    ``period`` defaults to ``horizon / 2`` (two periods in the log); it must
    divide the horizon into a whole number of periods.
    """
    from tqdm import tqdm

    from fjm_codegen.progress import progress_enabled

    if not (math.isfinite(horizon) and horizon > 0):
        raise ExciteError(f"--horizon: must be a positive number of seconds, got {horizon:g}")
    period = horizon / 2 if period is None else float(period)
    if not (math.isfinite(period) and 0 < period <= horizon):
        raise ExciteError(f"--period: must lie in (0, horizon = {horizon:g}] s, got {period:g}")
    periods = horizon / period
    if abs(periods - round(periods)) > 1e-9 * periods:
        raise ExciteError(f"--period: {period:g} s does not divide the horizon {horizon:g} s into whole periods")
    if not 1 <= harmonics <= MAX_HARMONICS:
        raise ExciteError(f"--harmonics: must be from 1 to {MAX_HARMONICS}, got {harmonics}")
    if points < 2 * harmonics + 1:
        raise ExciteError(f"--points: need at least 2 harmonics + 1 = {2 * harmonics + 1} instants, got {points}")
    if starts < 1:
        raise ExciteError(f"--starts: must be at least 1, got {starts}")
    start_clock = time.perf_counter()
    arm = config.arm
    n, L = arm.n, harmonics
    w = 2 * math.pi / period
    limits = config.excite_limits()
    design_arm = dataclasses.replace(arm, coulomb_smoothing=max(arm.coulomb_smoothing, DESIGN_SMOOTHING))
    model = derive(arm)
    f_reg = stacked_function(design_arm)
    lay = layout(arm)
    keep = [j for j in range(lay.size) if not (lay.group("joint_damping").start <= j < lay.group("joint_damping").stop)]
    K, J = np.asarray(arm.stiffness), np.asarray(arm.motor_inertia)
    bv, fc = np.asarray(arm.motor_viscous), np.asarray(arm.motor_coulomb)
    dyn = ca.Function("dyn", [model.q, model.dq], [model.D, ca.mtimes(model.C, model.dq) + model.G])

    x = ca.SX.sym("x", 2 * n * L)

    def torques(t):
        q, dq, ddq = _series_sx(x, n, L, w, t)
        D, h = dyn(q, dq)
        tau = ca.mtimes(D, ddq) + h
        u = tau + J * ddq + bv * dq + fc * ca.tanh(dq / design_arm.coulomb_smoothing)
        return q, dq, ddq, tau, u

    blocks = []
    for k in range(points):
        q, dq, ddq, tau, u = torques(period * k / points)
        Yk, _ = f_reg(ca.vertcat(q, dq, ddq, q + tau / K, dq, ddq, u))
        blocks.append(Yk[:, keep])
    W = ca.vertcat(*blocks)
    Wn = W / ca.repmat(ca.sqrt(ca.sum1(W * W)), W.shape[0], 1)
    g_rows = []
    for k in range(4 * points):
        q, dq, _, _, u = torques(period * k / (4 * points))
        g_rows += [q / ca.DM(limits.angle_limit), dq / ca.DM(limits.rate_limit), u / ca.DM(limits.torque_limit)]
    start_rate = _series_sx(x, n, L, w, 0.0)[1]
    g = ca.vertcat(*g_rows, start_rate)
    f_Wn = ca.Function("Wn", [x], [Wn])
    f_g = ca.Function("g", [x], [g])

    cond_cb = _Cond("cond", *Wn.shape)
    X = ca.MX.sym("x", x.numel())
    nlp = {"x": X, "f": cond_cb(f_Wn(X)), "g": f_g(X)}
    opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": max_iter,
            "ipopt.hessian_approximation": "limited-memory", "ipopt.tol": 1e-6,
            "ipopt.acceptable_tol": 1e-3}
    solver = ca.nlpsol("excite", "ipopt", nlp, opts)
    ng = g.numel()
    lbg = np.r_[-np.ones(ng - n), np.zeros(n)]
    ubg = np.r_[np.ones(ng - n), np.zeros(n)]

    rng = np.random.default_rng(seed)
    best = None
    cond_start = None
    for _ in tqdm(range(starts), disable=not progress_enabled(progress), desc="excite", unit="start"):
        x0 = rng.normal(size=x.numel()) / np.tile(np.arange(1, L + 1), 2 * n)  # harmonic l: amplitude 1/l
        x0 = _fix_start_rate(x0, n, L)
        scale = np.max(np.abs(np.array(f_g(x0)).ravel()[:ng - n]))
        x0 = x0 * (0.5 / scale)
        c0 = float(cond_cb(f_Wn(x0)))
        cond_start = c0 if cond_start is None else min(cond_start, c0)
        sol = solver(x0=x0, lbg=lbg, ubg=ubg)
        xs = np.array(sol["x"]).ravel()
        viol = np.max(np.abs(np.array(f_g(xs)).ravel()[:ng - n]))
        status = solver.stats()["return_status"]
        c = float(sol["f"])
        if viol > 1 + 1e-6:  # infeasible: scale back into the limits
            xs = xs / viol
            xs = _fix_start_rate(xs, n, L)
            c = float(cond_cb(f_Wn(xs)))
        if best is None or c < best[0]:
            best = (c, xs, status)
    c, xs, status = best
    a = xs[:n * L].reshape(n, L)
    b = xs[n * L:].reshape(n, L)
    tt = np.linspace(0, period, 8 * points, endpoint=False)
    q, dq, ddq = _series(a, b, w, tt)
    u = np.array([np.array(dyn(qk, dqk)[0]) @ ddqk + np.array(dyn(qk, dqk)[1]).ravel()
                  + J * ddqk + bv * dqk + fc * np.tanh(dqk / design_arm.coulomb_smoothing)
                  for qk, dqk, ddqk in zip(q, dq, ddq)])
    return ExciteResult(a=a, b=b, period=period, horizon=horizon, cond=c, cond_start=cond_start, limits=limits,
                        peak_angle=np.abs(q).max(axis=0), peak_rate=np.abs(dq).max(axis=0),
                        peak_torque=np.abs(u).max(axis=0), wall_time=time.perf_counter() - start_clock,
                        status=status)


def _fix_start_rate(x, n, L):
    """Adjust the first harmonic's sine coefficients so that ``q'(0) = sum_l l a_il = 0``."""
    x = np.array(x, dtype=float)
    a = x[:n * L].reshape(n, L)
    a[:, 0] -= a @ np.arange(1, L + 1)
    x[:n * L] = a.reshape(-1)
    return x


def excite_updates(result: ExciteResult, slow: Gains, fast: Gains) -> dict:
    """The table ``[task.excite]`` that tracks the design (for :func:`fjm_codegen.config.write.update_text`)."""
    return {"task.excite": {"kind": "joint_angle", "q_d": result.expressions(),
                            "slow": {"k": slow.k, "C1": slow.C1}, "fast": {"k": fast.k, "C1": fast.C1}}}


def excite_config(source: dict, result: ExciteResult, slow: Gains, fast: Gains) -> dict:
    """The config ``source`` (parsed TOML) with a ``joint_angle`` task ``excite`` tracking the design."""
    data = dict(source)
    tasks = dict(data.get("task", {}))
    tasks["excite"] = excite_updates(result, slow, fast)["task.excite"]
    data["task"] = tasks
    return data
