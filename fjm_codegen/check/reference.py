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

Everything takes batches: states along leading axes (``t`` (N,), ``x``
(N, 4 n)), broadcast together, and returns arrays with the same leading
axes; one state is a batch of one (leading shape ``()``), so there is one
implementation for both. A controller bound to ``r`` (N, n_r) and ``p``
(N, n_p) evaluates each state with its own row. The arm's rigid-body model
enters through one function, :func:`rigid_body` (M, C q' + G, tip position,
Jacobian, J' q').
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import sympy as sp

from fjm_codegen.config.schema import Arm, PinvOptions, Task, state_symbols

# ---------------------------------------------------------------- dynamics
#
# Every function here takes a leading batch axis (any leading shape, () for one
# state) and broadcasts over it: ``q`` of shape (..., n) gives ``M`` of shape
# (..., n, n). One state is a batch of one.


def _payload(payload):
    """``(mass, centre, inertia)`` as arrays (each () or a batch), or ``None``."""
    if payload is None:
        return None
    m_p, c_p, i_p = (np.asarray(v, dtype=float) for v in payload)
    return m_p, c_p, i_p


def _newton_euler(arm: Arm, s, c, omega, alpha, g, payload, shape) -> np.ndarray:
    """The recursion of :func:`inverse_dynamics` on ``sin``/``cos`` of the absolute angles, their rates and
    accelerations (all broadcasting to ``shape`` = (..., n)) and the base acceleration ``g`` (...,)."""
    n = arm.n
    om2 = omega ** 2
    # alpha u' - omega^2 u per link, with u = (sin, -cos) along the link and u' = (cos, sin)
    ex = alpha * c - om2 * s
    ey = alpha * s + om2 * c
    ax, ay = 0.0, g  # gravity as base acceleration
    acx, acy = [], []
    for i in range(n):
        exi, eyi = ex[..., i], ey[..., i]
        acx.append(ax + arm.com[i] * exi)
        acy.append(ay + arm.com[i] * eyi)
        ax = ax + arm.length[i] * exi
        ay = ay + arm.length[i] * eyi
    tau = np.empty(shape)
    fx = fy = n_next = 0.0
    for i in reversed(range(n)):
        m, ci, li = arm.mass[i], arm.com[i], arm.length[i]
        si, mci = s[..., i], c[..., i]
        max_, may = m * acx[i], m * acy[i]
        f_x, f_y = max_ + fx, may + fy
        # moment: n_next + I alpha + r_com x (m a_com) + r_next x f_next, r = (l sin, -l cos)
        moment = n_next + arm.inertia[i] * alpha[..., i] + ((ci * si) * may + (ci * mci) * max_) \
            + ((li * si) * fy + (li * mci) * fx)
        if payload is not None and i == n - 1:
            m_p, c_p, i_p = payload
            apx = acx[i] + (c_p - ci) * ex[..., i]
            apy = acy[i] + (c_p - ci) * ey[..., i]
            f_x = f_x + m_p * apx
            f_y = f_y + m_p * apy
            moment = moment + i_p * alpha[..., i] + ((c_p * si) * (m_p * apy) + (c_p * mci) * (m_p * apx))
        tau[..., i] = moment
        fx, fy, n_next = f_x, f_y, moment
    return tau


def inverse_dynamics(arm: Arm, q, dq, ddq, gravity=True, payload=None) -> np.ndarray:
    """Joint torques of the rigid links by recursive Newton-Euler (planar chain).

    ``q``, ``dq``, ``ddq`` are (..., n) and broadcast together. ``payload =
    (mass, centre, inertia)`` is a rigid body on the last link, its centre
    ``centre`` m from the last joint along the link; each may be a number or
    an array over the batch.
    """
    q, dq, ddq = (np.asarray(v, dtype=float) for v in (q, dq, ddq))
    shape = np.broadcast_shapes(q.shape, dq.shape, ddq.shape)
    theta = np.add.accumulate(q, axis=-1)
    omega, alpha = np.add.accumulate(dq, axis=-1), np.add.accumulate(ddq, axis=-1)
    g = arm.gravity if gravity else 0.0
    return _newton_euler(arm, np.sin(theta), np.cos(theta), omega, alpha, g, _payload(payload), shape)


@dataclass(frozen=True)
class RigidBody:
    """The rigid-body terms of the links at a batch of states (leading shape ``...``)."""

    #: link mass matrix D(q) (payload included), (..., n, n); None with ``dynamics=False``
    M: np.ndarray | None
    #: C(q, q') q' + G(q), (..., n); None with ``dynamics=False``
    h: np.ndarray | None
    #: end-effector (tip) position, (..., 2); None with ``kinematics=False``
    tip: np.ndarray | None
    #: its Jacobian d tip / d q, (..., 2, n); None with ``kinematics=False``
    jac: np.ndarray | None
    #: J'(q, q') q', the velocity part of the tip acceleration, (..., 2); None with ``kinematics=False``
    jdot_dq: np.ndarray | None
    #: URDF arms only (tip terms are then 3-D): the tip frame's orientation in the root frame (..., 3, 3),
    #: its angular-velocity Jacobian (..., 3, n) and the velocity part of its angular acceleration (..., 3)
    rot: np.ndarray | None = None
    jac_ang: np.ndarray | None = None
    jdot_ang: np.ndarray | None = None


def rigid_body(arm: Arm, q, dq=None, payload=None, dynamics: bool = True, kinematics: bool = True) -> RigidBody:
    """M, C q' + G, tip position, tip Jacobian and J' q' of the links at a batch of states.

    The one place the reference takes the arm's rigid-body model from: the law,
    the placement of states and the functions below use nothing else. ``q`` and
    ``dq`` (zero by default) are (..., n); ``payload`` as in
    :func:`inverse_dynamics`. ``dynamics=False`` skips ``M`` and ``h``,
    ``kinematics=False`` the tip terms. M and h come from one Newton-Euler pass
    over n + 1 columns: unit link accelerations without gravity (the columns
    of M), then ``(q', 0)`` with gravity (C q' + G).
    """
    n = arm.n
    q = np.asarray(q, dtype=float)
    dq = np.zeros(q.shape) if dq is None else np.asarray(dq, dtype=float)
    if dq.shape != q.shape:
        q, dq = np.broadcast_arrays(q, dq)
    if arm.spatial:
        if payload is not None:
            raise ValueError("a run-time payload needs a planar arm")
        return _pinocchio_rigid_body(arm, q, dq, dynamics, kinematics)
    lead = q.shape[:-1]
    theta = np.add.accumulate(q, axis=-1)
    omega = np.add.accumulate(dq, axis=-1)
    s, c = np.sin(theta), np.cos(theta)
    M = h = tip = jac = jdot_dq = None
    if dynamics:
        omega_cols = np.zeros((*lead, n + 1, n))
        omega_cols[..., n, :] = omega
        alpha_cols = np.vstack([np.triu(np.ones((n, n))), np.zeros((1, n))])  # cumulated unit accelerations
        weight = np.zeros(n + 1)
        weight[n] = arm.gravity
        pay = _payload(payload)
        if pay is not None:
            pay = tuple(v[..., None] for v in pay)
        tau = _newton_euler(arm, s[..., None, :], c[..., None, :], omega_cols, alpha_cols, weight, pay,
                            (*lead, n + 1, n))
        M = np.swapaxes(tau[..., :n, :], -1, -2)
        h = tau[..., n, :]
    if kinematics:
        length = np.asarray(arm.length, dtype=float)
        lx, ly = length * s, -(length * c)  # l_i u_i
        om2 = omega ** 2
        tip = np.empty((*lead, 2))
        tip[..., 0], tip[..., 1] = lx.sum(axis=-1), ly.sum(axis=-1)
        jac = np.empty((*lead, 2, n))  # column j: sum over i >= j of l_i u_i'
        jac[..., 0, :] = np.add.accumulate((length * c)[..., ::-1], axis=-1)[..., ::-1]
        jac[..., 1, :] = np.add.accumulate(lx[..., ::-1], axis=-1)[..., ::-1]
        jdot_dq = np.empty((*lead, 2))
        jdot_dq[..., 0], jdot_dq[..., 1] = -(om2 * lx).sum(axis=-1), -(om2 * ly).sum(axis=-1)
    return RigidBody(M=M, h=h, tip=tip, jac=jac, jdot_dq=jdot_dq)


@functools.lru_cache(maxsize=8)
def _pinocchio_model(urdf_path: str, tip: str, chain_joints: tuple[str, ...], gravity: tuple[float, ...]):
    """Pinocchio's model of the URDF with the joints off the chain locked at zero, and the tip frame's id.

    Returns ``(model, frame_id, layout)``, ``layout`` giving for each chain joint
    its configuration index, its velocity index and whether it is stored as
    ``(cos, sin)`` (Pinocchio's continuous joints).
    """
    try:
        import pinocchio as pin
    except ImportError:  # pragma: no cover - the [urdf] extra installs it
        raise RuntimeError("the reference for a URDF arm needs Pinocchio: pip install 'fjm-codegen[urdf]'") from None
    full = pin.buildModelFromUrdf(urdf_path)
    keep = set(chain_joints)
    locked = [i for i in range(1, full.njoints) if full.names[i] not in keep]
    model = pin.buildReducedModel(full, locked, pin.neutral(full)) if locked else full
    model.gravity.linear = np.asarray(gravity, dtype=float)
    layout = []
    for name in chain_joints:
        jid = model.getJointId(name)
        joint = model.joints[jid]
        layout.append((joint.idx_q, joint.idx_v, joint.nq == 2))
    if model.nv != len(chain_joints):
        raise RuntimeError(f"Pinocchio's reduced model has {model.nv} velocities for {len(chain_joints)} joints")
    return model, model.getFrameId(tip), tuple(layout)


def _pinocchio_rigid_body(arm: Arm, q, dq, dynamics: bool, kinematics: bool) -> RigidBody:
    """:func:`rigid_body` of a URDF arm, state by state, from Pinocchio (M by CRBA, C q' + G by RNEA,
    the tip frame's placement, its Jacobian in the root-aligned frame and its classical acceleration at q'' = 0)."""
    import pinocchio as pin

    chain = arm.chain
    model, frame, layout = _pinocchio_model(arm.urdf_path, chain.tip, tuple(j.name for j in chain.joints),
                                            tuple(arm.gravity_vector))
    data = model.createData()
    n = arm.n
    lead = q.shape[:-1]
    qs, dqs = q.reshape(-1, n), dq.reshape(-1, n)
    count = qs.shape[0]
    M = np.empty((count, n, n)) if dynamics else None
    h = np.empty((count, n)) if dynamics else None
    if kinematics:
        tip, rot = np.empty((count, 3)), np.empty((count, 3, 3))
        jac, jac_ang = np.empty((count, 3, n)), np.empty((count, 3, n))
        jdot, jdot_ang = np.empty((count, 3)), np.empty((count, 3))
    vidx = [v for _, v, _ in layout]
    world = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    zero = np.zeros(model.nv)
    for k in range(count):
        x = pin.neutral(model)
        v = np.zeros(model.nv)
        for i, (iq, iv, circle) in enumerate(layout):
            if circle:
                x[iq], x[iq + 1] = np.cos(qs[k, i]), np.sin(qs[k, i])
            else:
                x[iq] = qs[k, i]
            v[iv] = dqs[k, i]
        if dynamics:
            full = pin.crba(model, data, x)
            full = np.triu(full) + np.triu(full, 1).T  # crba fills the upper triangle
            M[k] = full[np.ix_(vidx, vidx)]
            h[k] = pin.nonLinearEffects(model, data, x, v)[vidx]
        if kinematics:
            pin.forwardKinematics(model, data, x, v, zero)
            pin.updateFramePlacements(model, data)
            placement = data.oMf[frame]
            tip[k], rot[k] = placement.translation, placement.rotation
            J = pin.computeFrameJacobian(model, data, x, frame, world)
            jac[k], jac_ang[k] = J[:3, vidx], J[3:, vidx]
            pin.forwardKinematics(model, data, x, v, zero)
            acc = pin.getFrameClassicalAcceleration(model, data, frame, world)
            jdot[k], jdot_ang[k] = acc.linear, acc.angular
    shape = lambda a, core: None if a is None else a.reshape(*lead, *core)  # noqa: E731
    if not kinematics:
        return RigidBody(M=shape(M, (n, n)), h=shape(h, (n,)), tip=None, jac=None, jdot_dq=None)
    return RigidBody(M=shape(M, (n, n)), h=shape(h, (n,)), tip=shape(tip, (3,)), jac=shape(jac, (3, n)),
                     jdot_dq=shape(jdot, (3,)), rot=shape(rot, (3, 3)), jac_ang=shape(jac_ang, (3, n)),
                     jdot_ang=shape(jdot_ang, (3,)))


def tip_rows(task: Task, body: RigidBody, dq) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(p, J, J' q')`` of the quantities an end-effector task constrains, (..., m), (..., m, n), (..., m).

    The tip coordinates ``x, y`` (and ``z`` with ``z_d``), then with a tool axis
    ``a`` the root-frame direction ``d = R a``, whose rate is ``w x d``
    (``w = J_w q'``) and whose acceleration at ``q'' = 0`` is ``(J_w' q') x d + w x (w x d)``.
    """
    rows = len(task.position_d)
    p, J, Jdq = body.tip[..., :rows], body.jac[..., :rows, :], body.jdot_dq[..., :rows]
    if task.tool_axis is None:
        return p, J, Jdq
    d = _mv(body.rot, np.asarray(task.tool_axis, dtype=float))
    w = _mv(body.jac_ang, dq)
    # d x (J_w column) = -(column x d): the Jacobian of d is -[d]x J_w
    Jd = np.swapaxes(np.cross(np.swapaxes(body.jac_ang, -1, -2), d[..., None, :]), -1, -2)
    Jd_dq = np.cross(body.jdot_ang, d) + np.cross(w, np.cross(w, d))
    return (np.concatenate([p, d], axis=-1), np.concatenate([J, Jd], axis=-2),
            np.concatenate([Jdq, Jd_dq], axis=-1))


def mass_matrix(arm: Arm, q, payload=None) -> np.ndarray:
    """D(q), (..., n, n) (:func:`rigid_body`)."""
    return rigid_body(arm, q, None, payload, kinematics=False).M


def bias(arm: Arm, q, dq, payload=None) -> np.ndarray:
    """C(q, q') q' + G(q), (..., n) (:func:`rigid_body`)."""
    return rigid_body(arm, q, dq, payload, kinematics=False).h


def motor_friction(arm: Arm, w) -> np.ndarray:
    """Motor friction at motor rates ``w``: ``b_v w + f_c tanh(w / coulomb_smoothing)`` (N m)."""
    w = np.asarray(w, dtype=float)
    return (np.asarray(arm.motor_viscous) * w
            + np.asarray(arm.motor_coulomb) * np.tanh(w / arm.coulomb_smoothing))


def motor_friction_rate(arm: Arm, w, dw) -> np.ndarray:
    """The rate of :func:`motor_friction` when the rates ``w`` move at ``dw``:
    ``(b_v + f_c (1 - tanh^2(w / s)) / s) dw`` (N m/s)."""
    w, dw = np.asarray(w, dtype=float), np.asarray(dw, dtype=float)
    s = arm.coulomb_smoothing
    return (np.asarray(arm.motor_viscous) + np.asarray(arm.motor_coulomb) * (1.0 - np.tanh(w / s) ** 2) / s) * dw


def joint_damping(arm: Arm, dq_m, dq) -> np.ndarray:
    """Joint damping torque ``d_j (q_m' - q')`` (N m), acting on link and motor alike."""
    return np.asarray(arm.joint_damping) * (np.asarray(dq_m, dtype=float) - np.asarray(dq, dtype=float))


def end_effector(arm: Arm, q) -> np.ndarray:
    """Tip position, (..., 2) (:func:`rigid_body`)."""
    return rigid_body(arm, q, dynamics=False).tip


def end_effector_jacobian(arm: Arm, q) -> np.ndarray:
    """Tip Jacobian, (..., 2, n) (:func:`rigid_body`)."""
    return rigid_body(arm, q, dynamics=False).jac


def end_effector_bias(arm: Arm, q, dq) -> np.ndarray:
    """The J'(q, q') q' part of the end-effector acceleration, (..., 2) (:func:`rigid_body`)."""
    return rigid_body(arm, q, dq, dynamics=False).jdot_dq


# ---------------------------------------------------------------- tasks


def _lambdify(exprs, names):
    """NumPy functions of sympy expressions, vectorised: ``f(*args) -> (..., len(exprs))``.

    Each expression is lambdified on its own, so that a constant entry is
    broadcast to the batch like the others.
    """
    syms = [sp.Symbol(s, real=True) for s in names]
    funcs = [sp.lambdify(syms, e, modules="numpy") for e in exprs]

    def f(*args):
        shape = _shape(args)
        out = np.empty((*shape, len(funcs)))
        for j, g in enumerate(funcs):
            out[..., j] = g(*args)
        return out

    return f


def _shape(args) -> tuple[int, ...]:
    """The broadcast shape of ``args``."""
    return np.broadcast(*args).shape if 0 < len(args) <= 32 else np.broadcast_shapes(*(np.shape(a) for a in args))


def _to(a: np.ndarray, lead: tuple[int, ...], core: int) -> np.ndarray:
    """``a`` broadcast to ``lead`` plus its last ``core`` axes (itself if it has that shape)."""
    shape = (*lead, *a.shape[a.ndim - core:])
    return a if a.shape == shape else np.broadcast_to(a, shape)


def _col(v) -> np.ndarray:
    """A number or a batch (...,) as (..., 1), to scale rows of (..., n)."""
    return np.asarray(v, dtype=float)[..., None]


def _mv(A, x) -> np.ndarray:
    """Matrix times vector over a batch: (..., m, n) @ (..., n) -> (..., m)."""
    return (A @ np.asarray(x)[..., None])[..., 0]


def _approach(k, e, de, speed):
    """The feedback ``g(e)`` of a servo constraint and its rate ``(dg/de) e'``, (..., m) each.

    ``g = k e`` (eqs 48, 58), or with ``approach_speed = V``: ``g = k e / s`` with
    ``s = sqrt(1 + k^2 |e|^2 / V^2)``, whose Jacobian is ``(k / s) (I - (k^2 / (V^2 s^2)) e e^T)``.
    """
    e, de = np.asarray(e, dtype=float), np.asarray(de, dtype=float)
    if speed is None:
        return k * e, k * de
    a = (k / speed) ** 2
    s2 = 1.0 + a * np.sum(e * e, axis=-1, keepdims=True)
    s = np.sqrt(s2)
    return k * e / s, (k / s) * (de - (a / s2) * e * np.sum(e * de, axis=-1, keepdims=True))


@dataclass
class ReferenceTask:
    """A task evaluated numerically: ``(A, b, z)`` of eqs (22), (23), (31) and S.

    A task with run-time inputs is evaluated at a given ``r`` (value, rate and
    acceleration of each input): the inputs are sympy functions of ``t`` while
    the derivatives are taken, then replaced by the slots of ``r``.

    Every method takes a batch: ``t`` (...,), ``q`` and ``dq`` (..., n), ``r``
    (..., n_r) broadcast together (one state is a batch of one).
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
            exprs = [e.sym for e in task.position_d] + [e.sym for e in task.axis_d]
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
            self._m = phi.shape[0]
            self._raw = [_lambdify([to_slots(v) for v in M], self._names + self._signals) for M in (phi, A, b)]
        if task.S:
            self._S = _lambdify([e.sym for e in task.S], self._names + self._signals)

    def _r(self, r) -> list[np.ndarray]:
        """The slots of ``r`` (..., n_r) as a list of (...,) arrays."""
        if not self._signals:
            return []
        if r is None:
            raise ValueError(f"task {self.task.name} takes run-time inputs {', '.join(self.task.inputs)}: give r")
        r = np.asarray(r, dtype=float)
        if r.ndim == 0 or r.shape[-1] != len(self._signals):
            raise ValueError(f"r must have {len(self._signals)} entries, got {r.size if r.ndim < 2 else r.shape}")
        return list(np.moveaxis(r, -1, 0))

    def _ref_at(self, t, r=None):
        t = np.asarray(t, dtype=float)
        return [f(t, *self._r(r)) for f in self._ref]

    def desired(self, t, r=None):
        """``(f, f', f'')`` of the task's reference at ``t`` (``q_d``, ``q_d'`` or ``p_d``); ``None`` for raw."""
        return self._ref_at(t, r) if self.task.kind != "raw" else None

    def evaluate(self, t, q, dq, k, signals=None, body: RigidBody | None = None):
        """Return ``(A, b, z, S)`` at time ``t``; ``k`` is the slow constraint gain, ``signals`` the task's ``r``.

        ``A`` is (..., m, n), the others (..., m) and (..., n). ``body`` may pass
        the arm's :func:`rigid_body` at ``(q, q')`` in (an end-effector task needs its kinematics).
        """
        arm, n, kind = self.arm, self.arm.n, self.task.kind
        t = np.asarray(t, dtype=float)
        q, dq = np.asarray(q, dtype=float), np.asarray(dq, dtype=float)
        extra = self._r(signals)
        kk = _col(k)
        lead = _shape([t, q[..., 0], dq[..., 0], kk[..., 0], *extra])
        if kind == "joint_angle":
            r, dr, ddr = self._ref_at(t, signals)
            A = np.eye(n)
            g, dg = _approach(kk, r - q, dr - dq, self.task.approach_speed)
            z = dq - dr - g
            b = ddr + dg
        elif kind == "joint_velocity":
            r, dr, _ = self._ref_at(t, signals)
            A = np.eye(n)
            z = dq - r
            b = dr
        elif kind == "end_effector":
            p, dp, ddp = self._ref_at(t, signals)
            if body is None or body.jac is None:
                body = rigid_body(arm, q, dq, dynamics=False)
            tip, A, Adq_dot = tip_rows(self.task, body, dq)
            Adq = _mv(A, dq)
            rows = len(self.task.position_d)
            g, dg = _approach(kk, (p - tip)[..., :rows], (dp - Adq)[..., :rows], self.task.approach_speed)
            if p.shape[-1] > rows:  # a tool axis's rows keep k e
                g = np.concatenate([g, kk * (p - tip)[..., rows:]], axis=-1)
                dg = np.concatenate([dg, kk * (dp - Adq)[..., rows:]], axis=-1)
            z = Adq - dp - g
            b = ddp + dg - Adq_dot
        else:
            args = (t, *np.moveaxis(q, -1, 0), *np.moveaxis(dq, -1, 0), *extra)
            z = self._raw[0](*args)
            A = self._raw[1](*args).reshape(*z.shape[:-1], self._m, n)
            b = self._raw[2](*args)
        if self.task.S:
            args = (t, *np.moveaxis(q, -1, 0), *np.moveaxis(dq, -1, 0), *extra)
            S = self._S(*args)
        else:
            S = np.zeros((*lead, n))
        return _to(A, lead, 2), _to(b, lead, 1), _to(z, lead, 1), _to(S, lead, 1)


# ---------------------------------------------------------------- the law


def _pinv(Phi: np.ndarray, options: PinvOptions) -> np.ndarray:
    """Pseudo-inverse of (..., m, n) matrices."""
    if options.method == "svd" and options.singular_damping:
        # damped near a singularity: sigma / (sigma^2 + lambda(sigma)^2) below the band, Moore-Penrose above
        U, sv, Vt = np.linalg.svd(Phi, full_matrices=False)
        top = sv[..., :1]
        lam = options.singular_damping * top * np.maximum(0.0, 1.0 - (sv / (options.singular_band * top
                                                                              + (top == 0))) ** 2)
        keep = sv > options.rcond * top
        inv = np.zeros_like(sv)
        np.divide(sv, sv * sv + lam * lam, out=inv, where=keep)
        return np.swapaxes(Vt, -1, -2) @ (inv[..., :, None] * np.swapaxes(U, -1, -2))
    if options.method == "svd":
        return np.linalg.pinv(Phi, rcond=options.rcond)
    m = Phi.shape[-2]
    PhiT = np.swapaxes(Phi, -1, -2)
    return PhiT @ np.linalg.inv(Phi @ PhiT + options.damping**2 * np.eye(m))


#: How often :meth:`ReferenceController.slow_torque_rate` shrinks a stencil that straddles the cutoff.
STRADDLE_SHRINKS = 8
#: :meth:`ReferenceController.slow_torque_rate` takes its stencil at ``RATE_LEVELS`` steps, each
#: ``RATE_SHRINK`` times the one before, and keeps the level that differs least from the one before
#: (truncation falls as the step^4, rounding grows as 1 / step).
RATE_LEVELS = 4
RATE_SHRINK = 4.0


def _kept(Phi: np.ndarray, options: PinvOptions) -> np.ndarray:
    """How many singular values of each ``Phi`` the ``svd`` pseudo-inverse keeps (``sigma > rcond sigma_max``);
    the law jumps where this changes. The ``damped`` method keeps them all."""
    sv = np.linalg.svd(Phi, compute_uv=False)
    if options.method != "svd":
        return np.full(sv.shape[:-1], sv.shape[-1])
    return np.sum(sv > options.rcond * sv[..., :1], axis=-1)


class ReferenceController:
    """The paper's law, evaluated in NumPy, at one state or at a batch of them.

    Parameters
    ----------
    arm, task, pinv : config objects
        The arm, the task with its gains, and the pseudo-inverse options.
    r, p : array_like, optional
        The task's run-time inputs ``r`` and parameters ``p`` (layouts of
        :meth:`~fjm_codegen.config.schema.Task.reference_layout` and
        :meth:`~fjm_codegen.config.schema.Task.parameter_layout`); ``p`` defaults to the
        configured gains and no payload. :meth:`bind` gives the same law at other values.
        Either may hold one row per state of a batch, ``(N, n_r)`` and ``(N, n_p)``:
        the law is then evaluated at ``N`` states at once (``t`` (N,), ``x`` (N, 4 n)).

    Every method takes a batch (leading axes, broadcast together; one state is a
    batch of one) and returns arrays with the same leading axes.
    """

    def __init__(self, arm: Arm, task: Task, pinv: PinvOptions, r=None, p=None, _task: ReferenceTask | None = None):
        self.arm, self.task, self.pinv = arm, task, pinv
        self._task = _task or ReferenceTask(arm, task)
        self.J = np.diag(arm.motor_inertia)
        self.K = np.diag(arm.stiffness)
        self.B = np.eye(arm.n)
        # the fast system's matrices are constant: J^-1 K_mu and the pseudo-inverse of J^-1 K_mu B
        self._mu = 1.0 / np.min(arm.stiffness)
        self._Jinv_Kmu = np.linalg.inv(self.J) @ (self._mu * self.K)
        self._P_f = _pinv(self._Jinv_Kmu @ self.B, pinv)
        self.r = None if r is None else np.asarray(r, dtype=float)
        if self.r is not None and self.r.ndim == 0:
            self.r = self.r.reshape(1)
        #: the gains; with ``p`` rows bound, ``k`` and ``C1`` are arrays over the batch
        self.slow_gains, self.fast_gains, self.payload = task.slow, task.fast, None
        if p is not None:
            p = np.asarray(p, dtype=float)
            if p.ndim == 0:
                p = p.reshape(1)
            if p.shape[-1] != task.n_p:
                raise ValueError(f"p must have {task.n_p} entries, got {p.shape[-1]}")
            values = {name: p[..., i] for i, name in enumerate(task.parameter_layout())}
            if "gains" in task.runtime:
                self.slow_gains = type(task.slow)(k=values["k_slow"], C1=values["C1_slow"])
                self.fast_gains = type(task.fast)(k=values["k_fast"], C1=values["C1_fast"])
            if "payload" in task.runtime:
                self.payload = (values["payload_mass"], values["payload_com"], values["payload_inertia"])
        self.p = p

    def bind(self, r=None, p=None) -> "ReferenceController":
        """The same law at run-time inputs ``r`` and parameters ``p`` (the task's sympy work is shared).

        ``r`` (N, n_r) and ``p`` (N, n_p) bind one row to each state of a batch.
        """
        return ReferenceController(self.arm, self.task, self.pinv, r, p, _task=self._task)

    def take(self, index) -> "ReferenceController":
        """The law bound to the rows ``index`` of the bound ``r`` and ``p`` (itself when they are not rows)."""
        r = self.r[index] if self.r is not None and self.r.ndim > 1 else self.r
        p = self.p[index] if self.p is not None and self.p.ndim > 1 else self.p
        return self if r is self.r and p is self.p else self.bind(r, p)

    def constraint(self, t, q, dq, r=None, body: RigidBody | None = None):
        """``(A, b, z, S)`` of the task at ``(t, q, q')`` with the slow gain k (``r``: the bound inputs by default)."""
        return self._task.evaluate(t, q, dq, self.slow_gains.k, self.r if r is None else r, body)

    def desired(self, t):
        """The task's reference ``(f, f', f'')`` at ``t`` (``None`` for a raw task)."""
        return self._task.desired(t, self.r)

    def slow(self, t, q, dq, r=None, feedback=None, friction=None) -> dict[str, np.ndarray]:
        """The slow law, eq. (43), and the slow torque ``e_s = B u_s - J q''_s``.

        ``feedback`` replaces the violation feedback ``C1 z`` (shaped by the approach
        acceleration) and ``friction`` the motor friction ``F(q')``: e_s is linear in
        each (:meth:`slow_torque_rate`). The result's ``"feedback"`` is the one used.
        """
        n, arm = self.arm.n, self.arm
        q, dq = np.asarray(q, dtype=float), np.asarray(dq, dtype=float)
        body = rigid_body(arm, q, dq, self.payload)
        A, b, z, S = self.constraint(t, q, dq, r, body)
        M = self.J + body.M
        friction = motor_friction(arm, dq) if friction is None else friction  # on the slow manifold q_m' = q'
        h = body.h + friction
        Minv_B = np.linalg.solve(M, self.B)
        Minv_h = np.linalg.solve(M, h[..., None])[..., 0]
        Phi = A @ Minv_B
        P = _pinv(Phi, self.pinv)
        tau_n = _mv(P, b + _mv(A, Minv_h)) + _mv(np.eye(n) - P @ Phi, S)
        c1z = self.violation_feedback(z) if feedback is None else feedback
        tau_s = _mv(P, c1z)
        u_s = tau_n + tau_s
        qdd_s = _mv(Minv_B, u_s) - Minv_h
        e_s = _mv(self.B, u_s) - _mv(self.J, qdd_s) - friction
        return {"u_s": u_s, "e_s": e_s, "z": z, "A": A, "b": b, "Phi": Phi, "feedback": c1z}

    def violation_feedback(self, z, dz=None):
        """``C1 z``, or ``v / sqrt(1 + |v|^2 / a^2)`` of ``v = C1 z`` with ``approach_acceleration = a``;
        with ``dz``, the feedback's rate along it instead (the derivative written out)."""
        c1 = _col(self.slow_gains.C1)
        a = self.task.approach_acceleration
        v = c1 * z
        if dz is None:
            return v if a is None else v / np.sqrt(1.0 + np.sum(v * v, axis=-1, keepdims=True) / a ** 2)
        dv = c1 * dz
        if a is None:
            return dv
        scale = np.sqrt(1.0 + np.sum(v * v, axis=-1, keepdims=True) / a ** 2)
        return dv / scale - v * np.sum(v * dv, axis=-1, keepdims=True) / (a ** 2 * scale ** 3)

    def slow_torque_rate(self, t, q, dq, ddq, step: float = 1e-4, with_error: bool = False):
        """d e_s / dt along (1, q', q''); independent of the AD in law.py.

        e_s depends on (t, q, q') directly, through the violation feedback ``w``
        (``C1 z``, shaped by the approach acceleration) and through the motor friction
        ``F(q')`` (its Coulomb part a ``tanh`` of q'), so the rate is taken in parts,
        each as exactly as it can be:

        - along (1, q', 0) with ``w`` and ``F`` held, by a fourth-order central
          difference, the inputs moved along their own derivatives (jerk zero);
        - along (0, 0, q'') with ``w`` and ``F`` held: e_s is quadratic in q' there,
          so a central difference of any size is exact up to rounding (it moves q'
          by as much as q' is);
        - through ``w`` and through ``F``: e_s is linear in each, likewise exact, with
          ``w' = (dw/dz) z'`` (the shaping's derivative written out, ``z' = A q'' - b``
          from the constraint's second-order form (22)) and ``F' = (b_v + f_c (1 -
          tanh^2(q'/s)) / s) q''`` (:func:`motor_friction_rate`): no difference at
          all. A stencil through ``z`` would lose its digits (the pseudo-inverse near
          a singularity and the gain ``C1`` multiply z's rounding), and one through
          the Coulomb friction its accuracy (it bends within ``s`` of q' = 0).

        The stencil's step balances truncation (~step^4) against rounding
        (~eps/step); it is shrunk for fast motions so that no angle moves by
        more than ``step``, and taken at :data:`RATE_LEVELS` steps. Each state
        keeps the level that differs least from the one before, and that
        difference is its error estimate, returned per joint with
        ``with_error`` (``(rate, error)``): large slow gains make e_s bend within
        ``1 / |C1|`` s of the motion, where no step is both short enough for
        the truncation and long enough for the law's own rounding, and the
        estimate says how far the rate can be trusted (:meth:`parts`,
        ``"u_uncertainty"``).

        The ``svd`` pseudo-inverse's cutoff makes the law jump where a singular
        value of Phi crosses ``rcond sigma_max``; a stencil that straddles the
        crossing is shrunk by 8, up to :data:`STRADDLE_SHRINKS` times, so that
        the rate is the one on the state's own side (as the derivative of the
        generated code is).
        """
        r = self.r
        t = np.asarray(t, dtype=float)
        q, dq, ddq = (np.asarray(v, dtype=float) for v in (q, dq, ddq))

        def shifted(s):  # the inputs moved by s along their own derivatives, jerk zero
            if r is None or r.size == 0:
                return None
            out = np.array(np.broadcast_to(r, (*np.shape(s), r.shape[-1])))
            s = _col(s)
            out[..., 0::3] = r[..., 0::3] + s * r[..., 1::3] + 0.5 * s * s * r[..., 2::3]
            out[..., 1::3] = r[..., 1::3] + s * r[..., 2::3]
            return out

        here = self.slow(t, q, dq, r)
        w = here["feedback"]
        friction = motor_friction(self.arm, dq)

        def at(s):
            return self.slow(t + s, q + _col(s) * dq, dq, shifted(s), feedback=w, friction=friction)

        kept = _kept(here["Phi"], self.pinv)

        def motion(h):
            for _ in range(STRADDLE_SHRINKS + 1):
                points = {j: at(j * h) for j in (-2, -1, 1, 2)}
                straddles = np.any([_kept(p["Phi"], self.pinv) != kept for p in points.values()], axis=0)
                if not np.any(straddles):
                    break
                h = np.where(straddles, h / 8, h)
            return (8 * (points[1]["e_s"] - points[-1]["e_s"]) - (points[2]["e_s"] - points[-2]["e_s"])) / (12 * _col(h))

        h = step / np.maximum(1.0, np.max(np.abs(dq), axis=-1))
        levels = np.stack([motion(h / RATE_SHRINK ** j) for j in range(RATE_LEVELS)])
        errors = np.max(np.abs(np.diff(levels, axis=0)), axis=-1)  # errors[j]: level j + 1 against level j
        best = np.argmin(errors, axis=0)
        error = np.min(errors, axis=0)
        de_s = np.take_along_axis(levels[1:], best[None, ..., None], axis=0)[0]

        def exact(move, size):  # a central difference of a function linear or quadratic along ``move``
            eps = size / np.where(np.linalg.norm(move, axis=-1, keepdims=True) > 0,
                                  np.linalg.norm(move, axis=-1, keepdims=True), 1.0)
            return lambda f: (f(eps * move) - f(-eps * move)) / (2 * eps)

        along_rates = exact(ddq, np.maximum(1.0, np.linalg.norm(dq, axis=-1, keepdims=True)))
        de_s = de_s + along_rates(lambda v: self.slow(t, q, dq + v, r, feedback=w, friction=friction)["e_s"])
        dz = _mv(here["A"], ddq) - here["b"]
        dw = self.violation_feedback(here["z"], dz)
        along_w = exact(dw, np.linalg.norm(w, axis=-1, keepdims=True) + 1.0)
        de_s = de_s + along_w(lambda v: self.slow(t, q, dq, r, feedback=w + v, friction=friction)["e_s"])
        d_friction = motor_friction_rate(self.arm, dq, ddq)
        if np.any(d_friction):
            along_f = exact(d_friction, np.linalg.norm(friction, axis=-1, keepdims=True) + 1.0)
            de_s = de_s + along_f(lambda v: self.slow(t, q, dq, r, feedback=w, friction=friction + v)["e_s"])
        if with_error:
            return de_s, np.broadcast_to(error[..., None], de_s.shape)
        return de_s

    def parts(self, t, x, slow: dict[str, np.ndarray] | None = None, disturbance=None) -> dict[str, np.ndarray]:
        """Every intermediate of the law at ``(t, x)``; ``slow`` may pass ``self.slow(t, q, q')`` in.

        ``disturbance = [d_link, d_motor]`` (2n, N m) are the lumped torques a stateful controller
        estimates: on the slow manifold ``(D + J) q'' + C q' + G = u + d_m + d_l``, so the law takes
        ``u_s = u_s,UK - d_m - d_l`` and the spring torque the slow motion needs, ``e_s = e_s,nominal - d_l``;
        the link accelerations of the corrected fast law include ``d_l``.

        ``"u_uncertainty"`` (N m per joint) is how far the torques can be trusted: the error estimate
        of the corrected law's slow-torque rate (:meth:`slow_torque_rate`) carried through the fast
        law; zero for the paper's fast law.
        """
        n, arm = self.arm.n, self.arm
        x = np.asarray(x, dtype=float)
        q, dq, q_m, dq_m = x[..., :n], x[..., n:2 * n], x[..., 2 * n:3 * n], x[..., 3 * n:]
        fast = self.fast_gains
        if slow is None:
            slow = self.slow(t, q, dq)
        u_s, e_s = slow["u_s"], slow["e_s"]
        d_l = np.zeros_like(q)
        if disturbance is not None:
            disturbance = np.asarray(disturbance, dtype=float)
            d_l, d_m = disturbance[..., :n], disturbance[..., n:]
            u_s = u_s - np.linalg.solve(self.B, (d_l + d_m)[..., None])[..., 0]
            e_s = e_s - d_l
            slow = {**slow, "u_s": u_s, "e_s": e_s}
        # fast law, eq. (46)
        e = _mv(self.K, q_m - q)
        e_f = e - e_s
        mu = self._mu
        de = _mv(self.K, dq_m - dq)
        k_f, c1_f = _col(fast.k), _col(fast.C1)
        Jinv_Kmu, P_f = self._Jinv_Kmu, self._P_f
        uncertainty = np.zeros_like(q)
        if self.task.fast_law == "corrected":
            body = rigid_body(arm, q, dq, self.payload)
            ddq = np.linalg.solve(body.M, (e + joint_damping(arm, dq_m, dq) + d_l - body.h)[..., None])[..., 0]
            rate, rate_error = self.slow_torque_rate(t, q, dq, ddq, with_error=True)
            de = de - rate
            # u_f = P_f ((C1_f - k_f) sqrt(mu) de + ...): the rate's error estimate carried to the torques
            uncertainty = np.sqrt(mu) * _mv(np.abs(P_f), np.abs(c1_f - k_f) * rate_error)
        de_f = np.sqrt(mu) * de
        u_f = _mv(P_f, -k_f * de_f + _mv(Jinv_Kmu, e_f)) + c1_f * _mv(P_f, de_f + k_f * e_f)
        # what the motor loses beyond the slow model's friction
        u_f = u_f + motor_friction(arm, dq_m) - motor_friction(arm, dq) + joint_damping(arm, dq_m, dq)
        u_raw = u_s + u_f
        limit = np.asarray(arm.torque_limit, dtype=float)  # per joint
        u = np.clip(u_raw, -limit, limit)
        return {**slow, "u": u, "u_raw": u_raw, "u_f": u_f, "e_f": e_f, "de_f": de_f, "u_uncertainty": uncertainty}

    def __call__(self, t, x) -> np.ndarray:
        """Torques ``u`` (N m, clipped) at time ``t`` and state ``x``."""
        return self.parts(t, x)["u"]
