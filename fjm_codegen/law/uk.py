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
from fjm_codegen.law.pinv import constant_pseudo_inverse, pinv_apply, resolve_frozen
from fjm_codegen.model.constraints import (
    ServoConstraint,
    reference_rate,
    servo_constraint,
)
from fjm_codegen.model.linalg import abs_bound, ldl_factor, spd_solve
from fjm_codegen.model.planar import (
    ArmModel,
    derive,
    joint_damping,
    motor_friction,
)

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
    #: Whether the slow law is inverse dynamics, ``pinv(A M^-1 B) = B^-1 M A^-1`` (:func:`invertible_task_matrix`).
    inverse_path: bool = False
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


def _operations(expr: ca.SX) -> int:
    """Operations of ``expr`` once common subexpressions are merged."""
    symbols = ca.symvar(expr)
    return ca.Function("count", [ca.vertcat(*symbols)] if symbols else [], [ca.cse(ca.densify(expr))]).n_instructions()


def _fewest_operations(*candidates: ca.SX) -> ca.SX:
    """The candidate (equal quantities in other forms) with the fewest operations; the first on a tie."""
    return min(candidates, key=_operations)


def rigid_torque(model: ArmModel, ddq: ca.SX) -> ca.SX:
    """``D(q) q'' + C(q, q') q' + G(q)``: the cheaper of the matrices' form and the recursive one.

    The recursive Newton-Euler form (:func:`~fjm_codegen.model.planar.inverse_dynamics`) is
    O(n) where the matrices are O(n^3); for one or two links the matrices can be cheaper.
    """
    matrices = ca.mtimes(model.D, ddq) + ca.mtimes(model.C, model.dq) + model.G
    return _fewest_operations(matrices, model.inverse_dynamics(ddq))


def rigid_mass_matrix(model: ArmModel) -> ca.SX:
    """``D(q)``: the cheaper of the Lagrangian's and the composite-rigid-body form (:func:`mass_matrix`)."""
    return _fewest_operations(model.D, model.mass_matrix())


#: How far below ``1 / rcond`` the bound on cond(Phi) must stay for :func:`invertible_task_matrix`.
CUTOFF_MARGIN = 0.5


def violation_feedback(c1, z: ca.SX, acceleration: float | None) -> ca.SX:
    """The slow law's feedback on the violation: ``C1 z`` (eq. 43), or with ``approach_acceleration = a``
    ``C1 z / sqrt(1 + (|C1 z| / a)^2)``: the same to first order near ``z = 0``, never longer than ``a``."""
    c1z = c1 * z
    if acceleration is None:
        return c1z
    return c1z / ca.sqrt(1 + ca.dot(c1z, c1z) / (float(acceleration) ** 2))


def invertible_task_matrix(A: ca.SX, model: ArmModel, pinv: PinvOptions) -> ca.DM | None:
    """``A^-1`` when ``pinv(A M^-1 B)`` is ``B^-1 M A^-1`` at every state, else ``None``.

    That holds when ``A`` is constant (no symbol in it), square and invertible,
    and the ``svd`` cutoff cannot act: cond(Phi) <= cond(A) cond(B) cond(M) and
    cond(M) <= lambda_max(M) / lambda_min(J), since ``M = J + D(q)`` with ``D``
    positive semidefinite; lambda_max(M) is bounded over all angles by
    Gershgorin's rows of an interval enclosure of ``M(q)``
    (:func:`~fjm_codegen.model.linalg.abs_bound`). The bound must stay
    :data:`CUTOFF_MARGIN` below ``1 / rcond``. ``damped`` always damps, so it never
    takes this path; nor does a mass matrix with further symbols (a run-time payload).
    """
    n = model.n
    if pinv.method != "svd" or A.shape != (n, n) or ca.symvar(A) or model.payload is not None:
        return None
    A_num = np.array(ca.evalf(A), dtype=float)
    B = np.asarray(model.B, dtype=float)
    J = np.asarray(model.J, dtype=float)
    M = ca.SX(model.J) + model.D
    if not ({str(s) for s in ca.symvar(M)} <= {str(s) for s in ca.symvar(model.q)}):
        return None
    cond_a, cond_b = np.linalg.cond(A_num), np.linalg.cond(B)
    if not (np.isfinite(cond_a) and np.isfinite(cond_b)):
        return None
    bound = np.array(abs_bound(M, model.q)).reshape(n, n, order="F")
    lam_max = float(np.max(bound.sum(axis=1)))
    lam_min = float(np.min(np.linalg.eigvalsh(0.5 * (J + J.T))))
    if not (np.isfinite(lam_max) and lam_min > 0):
        return None
    if cond_a * cond_b * lam_max / lam_min > CUTOFF_MARGIN / pinv.rcond:
        return None
    if pinv.singular_damping and cond_a * cond_b * lam_max / lam_min >= 1 / pinv.singular_band:
        return None  # the damping near a singularity could act: only the general path has it
    return ca.DM(np.linalg.inv(A_num))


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
    D = rigid_mass_matrix(model)
    M = J + D
    h = rigid_torque(model, ca.SX.zeros(n))  # C q' + G
    # Motor friction F and joint damping (docs/identification.md, "Friction in the law"):
    # on the slow manifold q_m = q, so the slow system is M q'' + C q' + G + F(q') = B u.
    friction_s = motor_friction(model.arm, dq)
    h_s = h if friction_s is None else h + friction_s
    # u_s = P b_bar + (I - P Phi) S + C1 P z = S + P (b_bar + C1 z - Phi S), P = pinv(Phi),
    # Phi = A M^-1 B, b_bar = b + A M^-1 h: M is factored (LDL^T), never inverted (docs/law.md, "Cost").
    A_inv = invertible_task_matrix(con.A, model, pinv)
    frozen = None
    if A_inv is not None:
        # A constant, square and invertible: Phi is invertible at every state, with a condition
        # number below 1 / rcond, so pinv(Phi) = B^-1 M A^-1 and S drops out (no null space).
        B_inv = ca.DM(np.linalg.inv(model.B))
        c1z = violation_feedback(c1_s, con.phi, task.approach_acceleration)
        qdd_s = ca.mtimes(A_inv, con.b + c1z)  # the constraint's acceleration, A q'' = b + C1 z
        # M q'' + h = J q'' + (D q'' + C q' + G) + F(q'), the rigid part by the recursive form
        u_s_uk = ca.mtimes(B_inv, ca.mtimes(J, qdd_s) + rigid_torque(model, qdd_s)
                           + (0 if friction_s is None else friction_s))
        if task.approach_acceleration is None:
            tau_s = c1_s * ca.mtimes(B_inv, ca.mtimes(M, ca.mtimes(A_inv, con.phi)))
        else:
            tau_s = ca.mtimes(B_inv, ca.mtimes(M, ca.mtimes(A_inv, c1z)))
        tau_n = u_s_uk - tau_s
    else:
        A_c, b_c, phi = con.A, con.b, con.phi
        if con.range_basis is not None:
            # Phi = T T^T Phi (T: orthonormal columns holding A's range), so pinv(Phi) y = pinv(T^T Phi) T^T y:
            # the rows T^T A, T^T b, T^T z give the same law with fewer rows and the same singular values
            # (docs/law.md, "Cost")
            T = con.range_basis
            A_c, b_c, phi = ca.mtimes(T.T, A_c), ca.mtimes(T.T, b_c), ca.mtimes(T.T, phi)
        factor = ldl_factor(M)
        Z = factor.solve(A_c.T)  # M^-1 A^T: m right-hand sides, not n
        Phi = ca.mtimes(B.T, Z).T  # A M^-1 B
        b_bar = b_c + ca.mtimes(Z.T, h_s)  # b + A M^-1 h
        Phi_S = ca.mtimes(Phi, con.S)
        # the torque needs the first column only (the others are diagnostics: tau_n, tau_s), so the
        # emitted law turns one right-hand side
        # the corrected law differentiates the result, which does not depend on the rotations: their
        # cosines and sines are held as symbols through the derivative (pinv_apply), then resolved
        frozen = [] if task.fast_law == "corrected" else None
        if task.approach_acceleration is None:
            P_w, P_n, P_z = ca.horzsplit(pinv_apply(Phi, ca.horzcat(b_bar + c1_s * phi - Phi_S, b_bar - Phi_S,
                                                                    phi), pinv, frozen))
            tau_s = c1_s * P_z
        else:  # C1 z bounded (docs/law.md, "Approach from far off the path")
            c1z = violation_feedback(c1_s, con.phi, task.approach_acceleration)  # |z| over all the task's rows
            if con.range_basis is not None:
                c1z = ca.mtimes(con.range_basis.T, c1z)
            P_w, P_n, tau_s = ca.horzsplit(pinv_apply(Phi, ca.horzcat(b_bar + c1z - Phi_S, b_bar - Phi_S, c1z),
                                                      pinv, frozen))
        u_s_uk = con.S + P_w
        tau_n = con.S + P_n
        qdd_s = factor.solve(ca.mtimes(B, u_s_uk) - h_s)  # slow-system acceleration (the U-K one)

    # ---- lumped disturbances (docs/real_loop.md, "Disturbance estimation"): on the slow manifold
    # (D + J) q'' + C q' + G = B u + d_m + d_l, so B u_s = B u_s,UK - d_m - d_l keeps the U-K motion, and the
    # link side D q'' + C q' + G = e + d_l needs the spring torque e_s = e_s,nominal - d_l.
    d = ca.SX.sym("d", 2 * n)
    d_l, d_m = d[:n], d[n:]
    B_pinv = ca.DM(np.linalg.pinv(np.asarray(model.B, dtype=float)))
    u_s = u_s_uk - ca.mtimes(B_pinv, d_l + d_m)

    # ---- fast system (17) and its law (46): a constraint on the joint-torque error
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
        ddq = spd_solve(D, (e + d_l - h) if damping is None else e + damping + d_l - h)
        if task.inputs:  # the inputs move too: r' = [s', s'', 0] (the jerk is not known)
            de_s = ca.jtimes(e_s, ca.vertcat(t, q, dq, r), ca.vertcat(1, dq, ddq, reference_rate(r)))
        else:
            de_s = ca.jtimes(e_s, ca.vertcat(t, q, dq), ca.vertcat(1, dq, ddq))
        de = de - de_s
    elif task.fast_law != "paper":
        raise ValueError(f"unknown fast law {task.fast_law!r}")
    de_f = np.sqrt(mu) * de  # d e_f / d tau, tau = t / sqrt(mu)
    Jinv_Kmu = ca.DM(np.linalg.inv(model.J)) @ K_mu
    P_f = ca.DM(constant_pseudo_inverse(np.array(Jinv_Kmu @ B), pinv))  # constant: computed in numbers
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
    if frozen:
        names = list(parts)
        resolved = resolve_frozen([u, u_raw] + [parts[k] for k in names], frozen)
        u, u_raw = resolved[0], resolved[1]
        parts = dict(zip(names, resolved[2:]))
    # the law without disturbances: d = 0 folded away
    zero = ca.DM.zeros(2 * n)
    without = lambda v: ca.substitute(v, d, zero)
    parts = {k: without(v) for k, v in parts.items()}
    return LawBuild(task=task, model=model, pinv=pinv, t=t, x=x, p=p, u=without(u), u_raw=without(u_raw),
                    parts=parts, constraint=con, r=r, payload=model.payload, d=d, u_d=u, u_raw_d=u_raw,
                    inverse_path=A_inv is not None)


def build(config: Config, task_name: str, gains: tuple[Gains, Gains] | None = None) -> LawBuild:
    """Derive the arm of ``config`` and build the law of one of its tasks."""
    if gains is not None:
        config = config.with_gains(task_name, *gains)
    return build_law(derive(config.arm), config.task(task_name), config.pinv)
