"""The U-K control law, slow part eq. (43) plus fast part eq. (46)/(53), built once as SX.

Everything downstream (C emission, simulation, sweeps) uses the
:class:`LawBuild` made here. The gains are kept as a symbolic parameter vector
``p = [k_slow, C1_slow, k_fast, C1_fast]`` so that sweeps can vary them; the
emitter substitutes numbers, which CasADi folds into constants.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from fjm_codegen.config.schema import Arm, Config, Gains, PinvOptions, Task
from fjm_codegen.law.pinv import pseudo_inverse
from fjm_codegen.model.constraints import (
    ServoConstraint,
    reference_rate,
    servo_constraint,
)
from fjm_codegen.model.linalg import spd_solve
from fjm_codegen.model.planar import ArmModel, derive, joint_damping, motor_friction

GAIN_NAMES = ("k_slow", "C1_slow", "k_fast", "C1_fast")


@dataclass(frozen=True)
class LawBuild:
    """The symbolic law of one task.

    Inputs are ``t`` (s), the state ``x = [q_link, dq_link, q_motor, dq_motor]``
    and the gains ``p``; a task with run-time inputs adds ``r`` (value, rate and
    acceleration of each input) and one with a run-time payload adds ``payload``
    (mass, centre, inertia; :func:`fjm_codegen.model.planar.derive`). ``u_raw`` is
    u_s + u_f before the torque limit, ``u`` after it.

    ``d = [d_link, d_motor]`` (2n, N m) are lumped disturbance torques on the
    links and the motors, as a stateful controller estimates them
    (docs/real_loop.md, "Disturbance estimation"). ``u``, ``u_raw`` and ``parts``
    are the law without them (``d = 0``, the expressions of the law as it was
    before ``d`` existed); ``u_d`` and ``u_raw_d`` compensate ``d``, which
    :meth:`function` takes as its last input with ``disturbance=True``.
    """

    task: Task
    model: ArmModel
    pinv: PinvOptions
    t: ca.SX
    x: ca.SX
    p: ca.SX
    u: ca.SX
    u_raw: ca.SX
    parts: dict[str, ca.SX]
    constraint: ServoConstraint
    r: ca.SX = None  # run-time inputs (0 x 1 without them)
    payload: ca.SX | None = None
    d: ca.SX | None = None  # [d_link, d_motor], 2n
    u_d: ca.SX | None = None
    u_raw_d: ca.SX | None = None

    @property
    def n(self) -> int:
        return self.model.n

    def runtime(self) -> ca.SX:
        """The symbols of the controller's ``p[]``: the gains and/or the payload, as the task declares."""
        groups = {"gains": self.p, "payload": self.payload}
        parts = [groups[g] for g in self.task.runtime]
        return ca.vertcat(*parts) if parts else ca.SX(0, 1)

    def runtime_defaults(self) -> np.ndarray:
        """``p[]`` for the configured gains and no payload."""
        return np.array(self.task.parameter_values(), dtype=float)

    def _extra_inputs(self) -> tuple[list[ca.SX], list[str]]:
        """The symbol vectors beyond ``(t, x)`` the emitted controller takes: ``r`` and/or ``p[]``."""
        syms, names = [], []
        if self.task.inputs:
            syms.append(self.r)
            names.append("r")
        if self.task.runtime:
            syms.append(self.runtime())
            names.append("p")
        return syms, names

    def gains(self) -> np.ndarray:
        """The task's configured gains, in the order of ``p``."""
        s, f = self.task.slow, self.task.fast
        return np.array([s.k, s.C1, f.k, f.C1], dtype=float)

    def _signal_inputs(self) -> tuple[list[ca.SX], list[str]]:
        syms, names = [], []
        if self.task.inputs:
            syms.append(self.r)
            names.append("r")
        if self.payload is not None:
            syms.append(self.payload)
            names.append("payload")
        return syms, names

    def parametric(self) -> ca.Function:
        """``(t, x, p[, r][, payload]) -> (u, u_raw)`` with the gains as an input."""
        syms, names = self._signal_inputs()
        return ca.Function(f"{self.task.name}_law", [self.t, self.x, self.p, *syms], [self.u, self.u_raw],
                           ["t", "x", "p", *names], ["u", "u_raw"])

    def function(self, gains: np.ndarray | None = None, disturbance: bool = False) -> ca.Function:
        """``(t, x[, r][, p][, d]) -> (u, u_raw)``: the emitted form.

        The gains are baked in (the configured ones by default) unless the task
        declares them run-time, and ``r`` / ``p`` are there when the task
        declares inputs / run-time parameters (``p`` in the layout of
        :meth:`~fjm_codegen.config.schema.Task.parameter_layout`). Common subexpressions
        are merged. ``disturbance=True`` adds the input ``d`` (2n: link-side,
        then motor-side torques) that the law compensates.
        """
        outs = [self.u_d, self.u_raw_d] if disturbance else [self.u, self.u_raw]
        if "gains" not in self.task.runtime:
            values = self.gains() if gains is None else np.asarray(gains, dtype=float)
            outs = [ca.substitute(e, self.p, ca.DM(values)) for e in outs]
        outs = ca.cse([ca.densify(e) for e in outs])
        syms, names = self._extra_inputs()
        if disturbance:
            syms, names = [*syms, self.d], [*names, "d"]
        return ca.Function(f"fjm_{self.task.name}", [self.t, self.x, *syms], outs, ["t", "x", *names],
                           ["u", "u_raw"])

    def diagnostics(self) -> ca.Function:
        """``(t, x, p[, r][, payload]) ->`` every intermediate quantity of the law, for tests and plots."""
        names = list(self.parts)
        syms, extra = self._signal_inputs()
        return ca.Function(f"{self.task.name}_parts", [self.t, self.x, self.p, *syms],
                           [self.parts[k] for k in names], ["t", "x", "p", *extra], names)


#: The sampled-data rule for the fast loop: a control period ``T`` is taken to
#: support the gains when ``|lambda_max| T <= RATE_BOUND``, with ``lambda_max``
#: the fastest closed-loop pole of the fast loop (:func:`rate_guidance`).
#: Holding the torque for one period acts on the fast error like an explicit
#: Euler step of it: a mode at ``lambda`` is multiplied by ``1 - |lambda| T`` per
#: period, which is stable only for ``|lambda| T < 2`` and is monotone (no
#: alternation between the torque limits) for ``|lambda| T <= 1``. The README
#: ("Control rate") has the closed-loop runs that fix the bound.
RATE_BOUND = 1.0


@dataclass(frozen=True)
class RateGuidance:
    """The fast loop's closed-loop poles and the lowest control rate its gains support.

    ``poles`` are ``-k_fast / sqrt(mu)`` and ``C1_fast / sqrt(mu)`` in rad/s
    (the fast law places the poles ``-k`` and ``C1`` in the fast time scale
    ``tau = t / sqrt(mu)``, ``mu = 1 / min K``); ``min_rate`` is
    ``max |pole| / bound`` in Hz, the rate at which ``|lambda_max| T = bound``.
    """

    poles: tuple[float, float]
    mu: float
    bound: float

    @property
    def fastest(self) -> float:
        """``|lambda_max|``, rad/s."""
        return max(abs(p) for p in self.poles)

    @property
    def min_rate(self) -> float:
        """Lowest control rate (Hz) with ``|lambda_max| / rate <= bound``."""
        return self.fastest / self.bound

    def supports(self, rate: float) -> bool:
        """Whether sampling at ``rate`` Hz meets the rule."""
        return self.fastest / rate <= self.bound * (1 + 1e-12)

    def summary(self) -> str:
        poles = ", ".join(f"{p:.6g}" for p in self.poles)
        return (f"fast-loop poles {poles} rad/s (-k/sqrt(mu), C1/sqrt(mu); mu = 1/min K = {self.mu:.6g}); "
                f"control rate >= {self.min_rate:.6g} Hz (|lambda_max| T <= {self.bound:g})")


def rate_guidance(arm: Arm, fast: Gains, bound: float = RATE_BOUND) -> RateGuidance:
    """The fast loop's poles and the lowest control rate for the arm ``arm`` and fast gains ``fast``.

    The rule is ``|lambda_max| T <= bound`` (:data:`RATE_BOUND`); see
    :class:`RateGuidance`.
    """
    if not bound > 0:
        raise ValueError(f"bound must be positive, got {bound!r}")
    mu = 1.0 / float(min(arm.stiffness))
    root = float(np.sqrt(mu))
    return RateGuidance(poles=(-fast.k / root, fast.C1 / root), mu=mu, bound=bound)


def build_law(model: ArmModel, task: Task, pinv: PinvOptions) -> LawBuild:
    """Assemble u = u_s + u_f for ``task`` on ``model``, clipped to the torque limit.

    A task with a run-time payload is built on ``model``'s arm re-derived with
    the payload as symbols (unless ``model`` already has them).
    """
    if "payload" in task.runtime and model.payload is None:
        model = derive(model.arm, ca.SX.sym("payload", 3))
    n = model.n
    t = ca.SX.sym("t")
    r = ca.SX.sym("r", task.n_r) if task.inputs else ca.SX(0, 1)
    p = ca.SX.sym("p", 4)
    k_s, c1_s, k_f, c1_f = p[0], p[1], p[2], p[3]
    q, dq = model.q, model.dq
    q_m, dq_m = ca.SX.sym("q_m", n), ca.SX.sym("dq_m", n)
    x = ca.vertcat(q, dq, q_m, dq_m)
    B, J, K = ca.DM(model.B), ca.DM(model.J), ca.DM(model.K)

    # ---- slow system (16) and its law (43)
    con = servo_constraint(task, model, t, k_s, r if task.inputs else None)
    M = J + model.D
    h = ca.mtimes(model.C, dq) + model.G
    # Motor friction F and joint damping (docs/identification.md, "Friction in the law"):
    # on the slow manifold q_m = q, so the slow system is M q'' + C q' + G + F(q') = B u.
    friction_s = motor_friction(model.arm, dq)
    h_s = h if friction_s is None else h + friction_s
    Minv_B, Minv_h = ca.horzsplit(spd_solve(M, ca.horzcat(B, h_s)), [0, n, n + 1])
    Phi = ca.mtimes(con.A, Minv_B)  # Phi1 Phi2 = A M^-1 B
    P = pseudo_inverse(Phi, pinv)
    b_bar = con.b + ca.mtimes(con.A, Minv_h)
    tau_n = ca.mtimes(P, b_bar) + ca.mtimes(ca.SX.eye(n) - ca.mtimes(P, Phi), con.S)
    tau_s = c1_s * ca.mtimes(P, con.phi)
    u_s_uk = tau_n + tau_s

    # ---- lumped disturbances (docs/real_loop.md, "Disturbance estimation"): on the slow manifold
    # (D + J) q'' + C q' + G = B u + d_m + d_l, so B u_s = B u_s,UK - d_m - d_l keeps the U-K motion, and the
    # link side D q'' + C q' + G = e + d_l needs the spring torque e_s = e_s,nominal - d_l.
    d = ca.SX.sym("d", 2 * n)
    d_l, d_m = d[:n], d[n:]
    B_inv = ca.DM(np.linalg.pinv(np.asarray(model.B, dtype=float)))
    u_s = u_s_uk - ca.mtimes(B_inv, d_l + d_m)

    # ---- fast system (17) and its law (46): a constraint on the joint-torque error
    qdd_s = ca.mtimes(Minv_B, u_s_uk) - Minv_h  # slow-system acceleration (the U-K one)
    e = ca.mtimes(K, q_m - q)
    e_s = ca.mtimes(B, u_s_uk) - ca.mtimes(J, qdd_s)
    if friction_s is not None:  # the motor loses F(q') on the way to the joint
        e_s = e_s - friction_s
    e_s = e_s - d_l
    e_f = e - e_s
    mu = 1.0 / float(np.min(np.diag(model.K)))
    K_mu = mu * K
    de = ca.mtimes(K, dq_m - dq)
    if task.fast_law == "corrected":
        # The paper takes e_s' = 0 (note 1). e_s(t, q, q') is known, so its rate
        # along the actual motion follows by forward AD, with q'' from the full
        # link dynamics and the measured joint torque e: q'' = D^-1 (e + d_l - C q' - G). The
        # disturbances are random walks to the controller: their rate is zero.
        damping = joint_damping(model.arm, dq_m - dq)
        ddq = spd_solve(model.D, (e + d_l - h) if damping is None else e + damping + d_l - h)
        if task.inputs:  # the inputs move too: r' = [s', s'', 0] (the jerk is not known)
            de_s = ca.jtimes(e_s, ca.vertcat(t, q, dq, r), ca.vertcat(1, dq, ddq, reference_rate(r)))
        else:
            de_s = ca.jtimes(e_s, ca.vertcat(t, q, dq), ca.vertcat(1, dq, ddq))
        de = de - de_s
    elif task.fast_law != "paper":
        raise ValueError(f"unknown fast law {task.fast_law!r}")
    de_f = np.sqrt(mu) * de  # d e_f / d tau, tau = t / sqrt(mu)
    Jinv_Kmu = ca.DM(np.linalg.inv(model.J)) @ K_mu
    Phi_f = ca.SX(Jinv_Kmu @ B)  # constant: its pseudo-inverse folds to numbers
    P_f = pseudo_inverse(Phi_f, pinv)
    z_f = de_f + k_f * e_f
    u_f = ca.mtimes(P_f, -k_f * de_f + ca.mtimes(ca.SX(Jinv_Kmu), e_f)) + c1_f * ca.mtimes(P_f, z_f)
    # The fast system of the paper has no friction: cancel what the motor feels
    # beyond the slow model's F(q'), i.e. F(q_m') - F(q') and D_j (q_m' - q').
    u_fric = None
    friction_m, damping = motor_friction(model.arm, dq_m), joint_damping(model.arm, dq_m - dq)
    if friction_m is not None:
        u_fric = friction_m - friction_s
    if damping is not None:
        u_fric = damping if u_fric is None else u_fric + damping
    if u_fric is not None:
        u_f = u_f + u_fric  # B = I

    u_raw = u_s + u_f
    limit = ca.DM(model.arm.torque_limit)  # per joint
    u = ca.fmin(ca.fmax(u_raw, -limit), limit)
    parts = {
        "u_s": u_s, "u_f": u_f, "tau_n": tau_n, "tau_s": tau_s, "z": con.phi, "A": con.A, "b": con.b,
        "c": con.c, "e": e, "e_s": e_s, "e_f": e_f, "de_f": de_f, "qdd_s": qdd_s,
    }
    if u_fric is not None:
        parts["u_fric"] = u_fric
    # the law without disturbances: d = 0 folded away
    zero = ca.DM.zeros(2 * n)
    without = lambda v: ca.substitute(v, d, zero)  # noqa: E731
    parts = {k: without(v) for k, v in parts.items()}
    return LawBuild(task=task, model=model, pinv=pinv, t=t, x=x, p=p, u=without(u), u_raw=without(u_raw),
                    parts=parts, constraint=con, r=r, payload=model.payload, d=d, u_d=u, u_raw_d=u_raw)


def build(config: Config, task_name: str, gains: tuple[Gains, Gains] | None = None) -> LawBuild:
    """Derive the arm of ``config`` and build the law of one of its tasks."""
    if gains is not None:
        config = config.with_gains(task_name, *gains)
    return build_law(derive(config.arm), config.task(task_name), config.pinv)
