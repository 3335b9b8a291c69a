"""Symbolic model of a spatial elastic-joint arm read from a URDF, eqs (3)-(4) with 3-D links.

The rigid-body part comes from the recursive Newton-Euler algorithm (RNEA) on
the chain of :class:`fjm_codegen.config.urdf.Chain`, written in CasADi:

- ``C(q, q') q' + G(q)`` is one RNEA pass at ``q'' = 0`` with the base
  accelerating at ``-g`` (gravity as a base acceleration); ``G`` is the pass at
  ``q' = 0``;
- ``M(q)`` comes from the composite-rigid-body algorithm (:func:`crba`),
  sharing the kinematics (one rotation per joint);
- ``C = 1/2 d(C q')/d q'``, exact since ``C q'`` is quadratic in ``q'``
  (``C q'`` is what the law and the plant use; this ``C`` is not the
  Christoffel form).

The elastic joints and motors are those of :mod:`fjm_codegen.model.planar`
(same ``J``, ``K``, ``B``, friction and damping). Joint ``i`` turns the frame of
its child link about its unit ``axis`` (in that frame); the frame sits at the
joint's fixed placement ``(R_i, p_i)`` in the previous joint's frame, so
``x_prev = R_i Rot(axis_i, q_i) x + p_i``. The tip frame sits at the chain's
fixed ``tip`` placement in the last joint's frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from fjm_codegen.config.schema import Arm
from fjm_codegen.config.urdf import Chain


@dataclass(frozen=True)
class SpatialArmModel:
    """The model of a URDF arm: the interface of :class:`fjm_codegen.model.planar.ArmModel` (D, C, G in
    ``q``, ``dq``; J, K, B; ``inverse_dynamics``, ``mass_matrix``, ``end_effector``, ``functions``), with
    the tip frame's pose in the root frame. (Not a subclass: the planar module hands URDF arms to this
    one, and imports do not go back.)"""

    arm: Arm
    q: ca.SX
    dq: ca.SX
    D: ca.SX
    C: ca.SX
    G: ca.SX
    J: np.ndarray
    K: np.ndarray
    B: np.ndarray
    #: always None: a run-time payload needs a planar arm
    payload: ca.SX | None = None
    #: tip frame origin in the root frame (3,)
    tip_position: ca.SX = None
    #: tip frame orientation in the root frame (3 x 3: its columns are the tip axes)
    tip_rotation: ca.SX = None
    #: the tip's motion by the kinematic recursion (:func:`tip_motion`): Jacobian, rates and bias accelerations
    tip: "TipMotion" = field(default=None, repr=False, compare=False)
    #: ``D q'' + C q' + G`` by recursive Newton-Euler in ``q``, ``dq`` and the symbol ``ddq_symbol``
    rnea_torque: ca.SX = field(default=None, repr=False, compare=False)
    ddq_symbol: ca.SX = field(default=None, repr=False, compare=False)

    @property
    def n(self) -> int:
        return self.arm.n

    def functions(self) -> ca.Function:
        """``(q, dq) -> (D, C, G)`` as a CasADi Function, for inspection and tests."""
        return ca.Function("arm", [self.q, self.dq], [self.D, self.C, self.G], ["q", "dq"], ["D", "C", "G"])

    def inverse_dynamics(self, ddq: ca.SX) -> ca.SX:
        """``D(q) q'' + C(q, q') q' + G(q)`` by one recursive Newton-Euler pass (O(n), no matrices)."""
        return ca.substitute(self.rnea_torque, self.ddq_symbol, ddq)

    def mass_matrix(self) -> ca.SX:
        """``D(q)`` by composite rigid bodies (:func:`crba`)."""
        return self.D

    def end_effector(self, q: ca.SX | None = None) -> ca.SX:
        """Tip frame origin ``[x, y, z]`` in the root frame (a planar task uses ``x, y``)."""
        return self.tip_position if q is None else ca.substitute(self.tip_position, self.q, q)

    def tool_axis(self, axis, q: ca.SX | None = None) -> ca.SX:
        """The direction in the root frame of the unit vector ``axis`` fixed in the tip frame."""
        v = ca.mtimes(self.tip_rotation, ca.DM(np.asarray(axis, dtype=float)))
        return v if q is None else ca.substitute(v, self.q, q)


#: A fixed rotation's entry this close to 0 or +-1 is taken as exactly that (:func:`exact_rotation`).
SNAP = 1e-15


def exact_rotation(R) -> np.ndarray:
    """A fixed rotation in numbers with the rounding of its quarter turns removed.

    A URDF's ``rpy = "-1.5708 0 0"``-style quarter turns come out of the sines and
    cosines as entries of about ``6e-17`` where the rotation has an exact 0 (and
    ``1 - 1e-16`` for 1). Kept, they make every product with them an operation in the
    emitted code (CasADi folds multiplications by exact 0 and 1); the snapped matrix
    differs from the URDF's by less than :data:`SNAP` per entry, far below the
    torques' 1e-9 tolerance.
    """
    R = np.array(R, dtype=float)
    R[np.abs(R) <= SNAP] = 0.0
    unit = np.abs(np.abs(R) - 1.0) <= SNAP
    R[unit] = np.sign(R[unit])
    return R


def _skew(a) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def axis_rotation(axis, angle: ca.SX) -> ca.SX:
    """Rotation by ``angle`` about the unit ``axis`` (Rodrigues); exact elementary form for a coordinate axis."""
    a = np.asarray(axis, dtype=float)
    c, s = ca.cos(angle), ca.sin(angle)
    nonzero = np.flatnonzero(a)
    if len(nonzero) == 1 and abs(abs(a[nonzero[0]]) - 1.0) < 1e-15:
        k = int(nonzero[0])
        s = s if a[k] > 0 else -s
        i, j = (k + 1) % 3, (k + 2) % 3
        R = ca.SX.zeros(3, 3)
        R[k, k] = 1
        R[i, i], R[j, j] = c, c
        R[i, j], R[j, i] = -s, s
        return R
    K = _skew(a)
    return ca.DM.eye(3) * c + ca.DM(K) * s + ca.DM(np.outer(a, a)) * (1 - c)


def _cross(a: ca.SX, b: ca.SX) -> ca.SX:
    return ca.vertcat(a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@dataclass(frozen=True)
class _Bodies:
    """The chain's numbers, possibly scaled by symbols (the plant's uncertain parameters)."""

    mass: list
    com: list  # SX (3,) per joint
    inertia: list  # SX (3, 3) per joint


def _bodies(chain: Chain, scale: dict | None) -> _Bodies:
    mass, com, inertia = [], [], []
    for i, j in enumerate(chain.joints):
        f = {k: (scale[k][i] if scale else 1.0) for k in ("mass", "com", "inertia")}
        mass.append(j.mass * f["mass"])
        com.append(ca.DM(j.com) * f["com"])
        inertia.append(ca.DM(np.asarray(j.inertia)) * f["inertia"])
    return _Bodies(mass, com, inertia)


def _kinematics(chain: Chain, q: ca.SX):
    """Per joint: ``R`` (child to parent, with the joint turned) and ``p`` (child origin in the parent)."""
    Rs, ps = [], []
    for i, j in enumerate(chain.joints):
        Rs.append(ca.mtimes(ca.DM(exact_rotation(j.rotation)), axis_rotation(j.axis, q[i])))
        ps.append(ca.DM(j.translation))
    return Rs, ps


def rnea(chain: Chain, bodies: _Bodies, Rs, ps, dq, ddq, base_acc) -> ca.SX:
    """Joint torques by recursive Newton-Euler: ``M q'' + C q' q'`` plus gravity when ``base_acc = -g``.

    ``dq`` may be None (at rest), and ``base_acc`` a 3-vector in the root frame or None (no gravity).
    """
    n = chain.n
    axes = [ca.DM(j.axis) for j in chain.joints]
    w = ca.SX.zeros(3)
    dw = ca.SX.zeros(3)
    a = ca.SX.zeros(3) if base_acc is None else ca.SX(ca.DM(base_acc))
    forces, moments = [], []
    for i in range(n):
        Rt = Rs[i].T
        p = ps[i]
        a = ca.mtimes(Rt, a + _cross(dw, p) + _cross(w, _cross(w, p)))
        w_prev = ca.mtimes(Rt, w)
        dw = ca.mtimes(Rt, dw)
        if dq is not None:
            w = w_prev + axes[i] * dq[i]
            dw = dw + _cross(w_prev, axes[i] * dq[i])
        else:
            w = w_prev
        if ddq is not None:
            dw = dw + axes[i] * ddq[i]
        c, inertia, m = bodies.com[i], bodies.inertia[i], bodies.mass[i]
        a_c = a + _cross(dw, c) + _cross(w, _cross(w, c))
        F = m * a_c
        N = ca.mtimes(inertia, dw) + _cross(w, ca.mtimes(inertia, w))
        forces.append(F)
        moments.append(N + _cross(c, F))
    tau = [None] * n
    f_next = ca.SX.zeros(3)
    n_next = ca.SX.zeros(3)
    for i in reversed(range(n)):
        f = forces[i]
        nn = moments[i]
        if i + 1 < n:
            Rf = ca.mtimes(Rs[i + 1], f_next)
            f = f + Rf
            nn = nn + ca.mtimes(Rs[i + 1], n_next) + _cross(ps[i + 1], Rf)
        tau[i] = ca.dot(axes[i], nn)
        f_next, n_next = f, nn
    return ca.vertcat(*tau)


def _skew_sx(a) -> ca.SX:
    return ca.vertcat(ca.horzcat(0, -a[2], a[1]), ca.horzcat(a[2], 0, -a[0]), ca.horzcat(-a[1], a[0], 0))


def crba(chain: Chain, bodies: _Bodies, Rs, ps) -> ca.SX:
    """``M(q)`` by the composite-rigid-body algorithm (O(n^2), symmetric by construction).

    Composite ``i`` (links ``i..n-1``) is kept in joint ``i``'s frame as its mass,
    first moment ``h`` and rotational inertia ``I_o`` about the frame's origin; a
    child's moves in by ``h' = R h + m p`` and
    ``I_o' = R I_o R^T - m [p]^2 - [p][R h] - [R h][p]`` (``[.]`` the cross-product
    matrix). A unit rate of joint ``i`` gives the composite the force
    ``a_i x h`` and moment ``I_o a_i``, carried to the root as in the backward
    Newton-Euler pass; ``M[k, i]`` is the moment about joint ``k``'s axis.
    """
    n = chain.n
    axes = [ca.DM(j.axis) for j in chain.joints]
    mass, first, rot = [None] * n, [None] * n, [None] * n
    for i in reversed(range(n)):
        m, c, inertia = bodies.mass[i], ca.SX(bodies.com[i]), ca.SX(bodies.inertia[i])
        h = m * c
        cx = _skew_sx(c)
        I_o = inertia - m * ca.mtimes(cx, cx)
        if i + 1 < n:
            R, p = Rs[i + 1], ca.SX(ps[i + 1])
            Rh = ca.mtimes(R, first[i + 1])
            px, Rhx = _skew_sx(p), _skew_sx(Rh)
            m_c = mass[i + 1]
            I_o = (I_o + ca.mtimes(ca.mtimes(R, rot[i + 1]), R.T) - m_c * ca.mtimes(px, px)
                   - ca.mtimes(px, Rhx) - ca.mtimes(Rhx, px))
            h = h + Rh + m_c * p
            m = m + m_c
        mass[i], first[i], rot[i] = m, h, I_o
    D = ca.SX.zeros(n, n)
    for i in range(n):
        F = _cross(axes[i], first[i])
        N = ca.mtimes(rot[i], axes[i])
        D[i, i] = ca.dot(axes[i], N)
        for k in reversed(range(i)):
            F = ca.mtimes(Rs[k + 1], F)
            N = ca.mtimes(Rs[k + 1], N) + _cross(ca.SX(ps[k + 1]), F)
            D[k, i] = D[i, k] = ca.dot(axes[k], N)
    return D


@dataclass(frozen=True)
class TipMotion:
    """The tip frame's motion in the root frame, from the kinematic recursion.

    ``J_v`` and ``J_w`` (3 x n) map ``q'`` to the tip origin's velocity and the
    frame's angular velocity ``omega``; ``a_bias`` and ``alpha_bias`` are the
    origin's and the frame's accelerations at ``q'' = 0`` (``J_v' q'`` and ``J_w' q'``).
    """

    J_v: ca.SX
    J_w: ca.SX
    omega: ca.SX
    a_bias: ca.SX
    alpha_bias: ca.SX


def tip_motion(chain: Chain, Rs, ps, dq: ca.SX) -> TipMotion:
    """The tip's Jacobian and bias accelerations by one forward pass in the root frame (O(n)).

    Joint ``i``'s axis ``z_i`` and the offset ``r_i`` to its frame are fixed in
    the previous frame, so they turn at ``omega_{i-1}``:
    ``omega_i = omega_{i-1} + z_i q_i'``,
    ``alpha_i = alpha_{i-1} + omega_{i-1} x z_i q_i'`` and
    ``a_i = a_{i-1} + alpha_{i-1} x r_i + omega_{i-1} x (omega_{i-1} x r_i)`` at ``q'' = 0``;
    the Jacobian's column ``i`` is ``z_i x (p_tip - o_i)`` over ``z_i``.
    """
    W = ca.SX.eye(3)
    o = ca.SX.zeros(3)
    w, alpha, a = ca.SX.zeros(3), ca.SX.zeros(3), ca.SX.zeros(3)
    zs, origins = [], []
    for i, j in enumerate(chain.joints):
        r = ca.mtimes(W, ca.DM(ps[i]))
        W_fixed = ca.mtimes(W, ca.DM(exact_rotation(j.rotation)))
        z = ca.mtimes(W_fixed, ca.DM(j.axis))
        a = a + _cross(alpha, r) + _cross(w, _cross(w, r))
        o = o + r
        alpha = alpha + _cross(w, z * dq[i])
        w = w + z * dq[i]
        W = ca.mtimes(W, Rs[i])
        zs.append(z)
        origins.append(o)
    r = ca.mtimes(W, ca.DM(chain.tip_translation))
    a = a + _cross(alpha, r) + _cross(w, _cross(w, r))
    p_tip = o + r
    J_v = ca.horzcat(*[_cross(z, p_tip - oi) for z, oi in zip(zs, origins)])
    J_w = ca.horzcat(*zs)
    return TipMotion(J_v=J_v, J_w=J_w, omega=w, a_bias=a, alpha_bias=alpha)


def tip_pose(chain: Chain, Rs, ps) -> tuple[ca.SX, ca.SX]:
    """Tip frame orientation and origin in the root frame."""
    R = ca.SX.eye(3)
    p = ca.SX.zeros(3)
    for Ri, pi in zip(Rs, ps):
        p = p + ca.mtimes(R, pi)
        R = ca.mtimes(R, Ri)
    p = p + ca.mtimes(R, ca.DM(chain.tip_translation))
    R = ca.mtimes(R, ca.DM(exact_rotation(chain.tip_rotation)))
    return R, p


def derive(arm: Arm, payload: ca.SX | None = None, scale: dict | None = None) -> SpatialArmModel:
    """Derive the symbolic model of the URDF arm ``arm`` (``arm.chain``).

    ``scale`` (optional) maps ``"mass"``, ``"com"`` and ``"inertia"`` to one factor
    per joint (numbers or SX) that multiply each joint's carried mass, centre-of-mass
    offset and inertia tensor (the plant's uncertain parameters). A run-time
    payload is not supported on a URDF arm (the config refuses it).
    """
    if payload is not None:
        raise ValueError("a run-time payload needs a planar arm")
    chain = arm.chain
    n = chain.n
    q = ca.SX.sym("q", n)
    dq = ca.SX.sym("dq", n)
    bodies = _bodies(chain, scale)
    Rs, ps = _kinematics(chain, q)
    gravity = -np.asarray(arm.gravity_vector, dtype=float)
    G = rnea(chain, bodies, Rs, ps, None, None, gravity)
    h = rnea(chain, bodies, Rs, ps, dq, None, gravity)
    D = crba(chain, bodies, Rs, ps)
    Cdq = h - G
    C = 0.5 * ca.jacobian(Cdq, dq)
    R_tip, p_tip = tip_pose(chain, Rs, ps)
    ddq = ca.SX.sym("ddq", n)
    return SpatialArmModel(
        arm=arm, q=q, dq=dq, D=D, C=C, G=G,
        J=np.diag(arm.motor_inertia), K=np.diag(arm.stiffness), B=np.eye(n),
        payload=None, tip_position=p_tip, tip_rotation=R_tip, tip=tip_motion(chain, Rs, ps, dq),
        rnea_torque=rnea(chain, bodies, Rs, ps, dq, ddq, gravity), ddq_symbol=ddq,
    )
