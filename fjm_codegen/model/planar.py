"""Symbolic model of a planar elastic-joint arm, eqs (3)-(4).

The link dynamics ``D(q) q'' + C(q, q') q' + G(q) = K (q_m - q) + D_j (q_m' - q')`` come out of
the Lagrangian by CasADi's AD; the motor side is
``J q_m'' + K (q_m - q) + D_j (q_m' - q') + F(q_m') = B u`` with the motor friction
``F(w) = motor_viscous w + motor_coulomb tanh(w / coulomb_smoothing)`` and the joint
damping ``D_j`` (:func:`motor_friction`, :func:`joint_damping`; both zero by default).
Angles are relative joint angles measured from the downward vertical.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from fjm_codegen.config.schema import Arm


@dataclass(frozen=True)
class ArmModel:
    """D, C, G as SX in ``q``, ``dq`` (link angles and rates), plus J, K, B."""

    arm: Arm
    q: ca.SX
    dq: ca.SX
    D: ca.SX
    C: ca.SX
    G: ca.SX
    J: np.ndarray
    K: np.ndarray
    B: np.ndarray
    #: payload symbols (mass, centre, inertia) on the last link, or None
    payload: ca.SX | None = None

    @property
    def n(self) -> int:
        return self.arm.n

    def end_effector(self, q: ca.SX | None = None) -> ca.SX:
        """End-effector position ``[x, y]`` (y up, so the hanging arm has y < 0)."""
        q = self.q if q is None else q
        return _point(self.arm.length, _absolute_angles(q), self.arm.n, None)

    def functions(self) -> ca.Function:
        """``(q, dq) -> (D, C, G)`` as a CasADi Function, for inspection and tests."""
        return ca.Function("arm", [self.q, self.dq], [self.D, self.C, self.G], ["q", "dq"], ["D", "C", "G"])

    def inverse_dynamics(self, ddq: ca.SX) -> ca.SX:
        """``D(q) q'' + C(q, q') q' + G(q)`` by recursive Newton-Euler (:func:`inverse_dynamics`)."""
        return inverse_dynamics(self, ddq)

    def mass_matrix(self) -> ca.SX:
        """``D(q)`` by composite rigid bodies (:func:`mass_matrix`)."""
        return mass_matrix(self)


def motor_friction(arm: Arm, dq_m: ca.SX) -> ca.SX | None:
    """Motor friction ``motor_viscous * dq_m + motor_coulomb * tanh(dq_m / coulomb_smoothing)``.

    ``None`` when the arm has no motor friction, so that a frictionless arm
    builds exactly the expressions it built before friction existed. Links
    without friction get a structural zero.
    """
    if not any(arm.motor_viscous) and not any(arm.motor_coulomb):
        return None
    terms = []
    for i in range(arm.n):
        term = ca.SX(0)
        if arm.motor_viscous[i]:
            term = term + arm.motor_viscous[i] * dq_m[i]
        if arm.motor_coulomb[i]:
            term = term + arm.motor_coulomb[i] * ca.tanh(dq_m[i] / arm.coulomb_smoothing)
        terms.append(term)
    return ca.vertcat(*terms)


def joint_damping(arm: Arm, rate: ca.SX) -> ca.SX | None:
    """Joint damping torque ``joint_damping * (dq_m - dq)`` for ``rate = dq_m - dq``; ``None`` without damping."""
    if not any(arm.joint_damping):
        return None
    return ca.vertcat(*[arm.joint_damping[i] * rate[i] if arm.joint_damping[i] else ca.SX(0) for i in range(arm.n)])


def _absolute_angles(q: ca.SX) -> list[ca.SX]:
    theta, acc = [], 0
    for i in range(q.numel()):
        acc = q[i] if i == 0 else acc + q[i]
        theta.append(acc)
    return theta


def _point(length, theta, upto: int, last: float | None) -> ca.SX:
    """Position of the point at distance ``last`` along link ``upto`` (tip if None)."""
    x, y = 0, 0
    for j in range(upto):
        lj = length[j] if (last is None or j < upto - 1) else last
        x = x + lj * ca.sin(theta[j])
        y = y - lj * ca.cos(theta[j])
    return ca.vertcat(x, y)


def combined_last_link(arm: Arm, mass: float, com: float, inertia: float) -> Arm:
    """``arm`` with a payload merged into its last link (parallel-axis theorem).

    The payload is a rigid body of ``mass`` (kg) whose centre lies ``com`` (m)
    from the last joint along the last link, with ``inertia`` (kg m^2) about
    that centre. The merged link has mass ``m + M``, centre ``(m c + M C) / (m + M)``
    and inertia ``I + m (c - c')^2 + I_p + M (C - c')^2`` about the new centre ``c'``.
    """
    from dataclasses import replace

    m, c, i = arm.mass[-1], arm.com[-1], arm.inertia[-1]
    total = m + mass
    centre = (m * c + mass * com) / total
    merged = i + m * (c - centre) ** 2 + inertia + mass * (com - centre) ** 2
    return replace(arm, mass=(*arm.mass[:-1], total), com=(*arm.com[:-1], centre),
                   inertia=(*arm.inertia[:-1], merged))


def derive(arm: Arm, payload: ca.SX | None = None) -> ArmModel:
    """Derive the symbolic model of ``arm`` from its Lagrangian (a URDF arm: :func:`fjm_codegen.model.spatial.derive`).

    ``payload`` (SX of 3: mass, centre distance from the last joint along the
    last link, inertia about its centre) adds a rigid body fixed to the last
    link, as symbols; ``None`` derives the arm alone, exactly as configured.

    The kinetic energy uses the centre-of-mass velocities written through the
    relative angles (``u'(theta_a) . u'(theta_b) = cos(theta_a - theta_b)``),
    which keeps D in the compact form of eq. (6) rather than a sum of
    products of sines and cosines of absolute angles.
    """
    if arm.spatial:  # a URDF arm: recursive Newton-Euler on its chain
        from fjm_codegen.model.spatial import derive as derive_spatial

        return derive_spatial(arm, payload)
    n = arm.n
    q = ca.SX.sym("q", n)
    dq = ca.SX.sym("dq", n)
    theta = _absolute_angles(q)
    omega = _absolute_angles(dq)

    def relative(a: int, b: int) -> ca.SX:  # theta_a - theta_b for a > b, without cancellation
        acc = q[b + 1]
        for j in range(b + 2, a + 1):
            acc = acc + q[j]
        return acc

    kinetic = 0
    potential = 0
    bodies = [(i, arm.mass[i], arm.com[i], arm.inertia[i]) for i in range(n)]
    if payload is not None:
        bodies.append((n - 1, payload[0], payload[1], payload[2]))
    for i, mass, com, inertia in bodies:
        # centre of mass of a body on link i: sum_{a<i} l_a u(theta_a) + lc_i u(theta_i)
        arms = [(a, arm.length[a]) for a in range(i)] + [(i, com)]
        v2 = 0
        for a, la in arms:
            for b, lb in arms:
                if a == b:
                    v2 = v2 + la * lb * omega[a] * omega[a]
                else:
                    cos_ab = ca.cos(relative(max(a, b), min(a, b)))
                    v2 = v2 + la * lb * omega[a] * omega[b] * cos_ab
        kinetic = kinetic + 0.5 * mass * v2 + 0.5 * inertia * omega[i] * omega[i]
        y_com = _point(arm.length, theta, i + 1, com)[1]
        potential = potential + mass * arm.gravity * y_com

    D = ca.hessian(kinetic, dq)[0]
    G = ca.gradient(potential, q)
    # Christoffel symbols of the first kind give the C of eq. (6)
    dD = [ca.jacobian(D[:, j], q) for j in range(n)]  # dD[j][k, i] = dD_kj / dq_i
    C = ca.SX.zeros(n, n)
    for k in range(n):
        for j in range(n):
            acc = 0
            for i in range(n):
                gamma = 0.5 * (dD[j][k, i] + dD[i][k, j] - dD[j][i, k])
                acc = acc + gamma * dq[i]
            C[k, j] = acc
    return ArmModel(
        arm=arm,
        q=q,
        dq=dq,
        D=ca.simplify(D),
        C=ca.simplify(C),
        G=ca.simplify(G),
        J=np.diag(arm.motor_inertia),
        K=np.diag(arm.stiffness),
        B=np.eye(n),
        payload=payload,
    )


def inverse_dynamics(model: ArmModel, ddq: ca.SX) -> ca.SX:
    """``D(q) q'' + C(q, q') q' + G(q)`` of ``model`` by the recursive Newton-Euler algorithm.

    The same quantity as the Lagrangian's matrices give (to rounding), in
    O(n) operations and one sine and cosine per joint instead of O(n^3)
    terms. Link ``i`` has its own frame, x along the link; frame 0 has x
    pointing down (the angles are measured from the downward vertical), and
    gravity enters as an upward acceleration of the base. A payload of the
    model (mass, centre along the last link, inertia) rides on the last link.
    """
    arm, q, dq = model.arm, model.q, model.dq
    n = arm.n
    cs = [(ca.cos(q[i]), ca.sin(q[i])) for i in range(n)]
    bodies = [[(arm.mass[i], arm.com[i], arm.inertia[i])] for i in range(n)]
    if model.payload is not None:
        bodies[-1].append((model.payload[0], model.payload[1], model.payload[2]))
    omega, alpha, acc = ca.SX(0), ca.SX(0), (ca.SX(-arm.gravity), ca.SX(0))  # base: -g along "down"
    frames = []
    for i in range(n):
        c, s = cs[i]
        ax, ay = acc
        origin = (c * ax + s * ay, c * ay - s * ax)  # the joint's acceleration in frame i
        omega = omega + dq[i]
        alpha = alpha + ddq[i]
        w2 = omega * omega
        frames.append((origin, w2, alpha))
        acc = (origin[0] - w2 * arm.length[i], origin[1] + alpha * arm.length[i])
    tau = [None] * n
    force, moment = (ca.SX(0), ca.SX(0)), ca.SX(0)  # from link i + 1, in frame i + 1
    for i in reversed(range(n)):
        (ox, oy), w2, alpha = frames[i]
        if i + 1 < n:  # the next link's force in this frame, applied at the tip
            c, s = cs[i + 1]
            fx, fy = c * force[0] - s * force[1], s * force[0] + c * force[1]
            moment = moment + arm.length[i] * fy
        else:
            fx, fy = ca.SX(0), ca.SX(0)
        for mass, com, inertia in bodies[i]:
            mx, my = mass * (ox - w2 * com), mass * (oy + alpha * com)
            fx, fy = fx + mx, fy + my
            moment = moment + inertia * alpha + com * my
        force = (fx, fy)
        tau[i] = moment
    return ca.vertcat(*tau)


def mass_matrix(model: ArmModel) -> ca.SX:
    """``D(q)`` of ``model`` from the bodies' positions (composite rigid bodies), in O(n^2) operations.

    For ``i <= j``, ``D_ij = sum_{k >= j} I_k + m_k (c_k - p_i) . (c_k - p_j)`` with
    ``p_i`` the position of joint ``i`` and ``c_k`` the centre of body ``k``; the
    sums over ``k`` are the composite mass, first moment and second moment of
    the links from ``j`` outwards. The same matrix as the Lagrangian's (to rounding).
    """
    arm, q = model.arm, model.q
    n = arm.n
    bodies = [[(arm.mass[i], arm.com[i], arm.inertia[i])] for i in range(n)]
    if model.payload is not None:
        bodies[-1].append((model.payload[0], model.payload[1], model.payload[2]))
    # unit vectors of the links, [sin theta, -cos theta], composed joint by joint
    units, s_acc, c_acc = [], None, None
    for i in range(n):
        c, s = ca.cos(q[i]), ca.sin(q[i])
        if i == 0:
            s_acc, c_acc = s, c
        else:
            s_acc, c_acc = s_acc * c + c_acc * s, c_acc * c - s_acc * s
        units.append((s_acc, -c_acc))
    joints = [(ca.SX(0), ca.SX(0))]
    for i in range(n - 1):
        x, y = joints[-1]
        joints.append((x + arm.length[i] * units[i][0], y + arm.length[i] * units[i][1]))
    # composite mass, first moment (about the origin) and second moment of links j..n-1
    mass, mx, my, second = ca.SX(0), ca.SX(0), ca.SX(0), ca.SX(0)
    composite = [None] * n
    for j in reversed(range(n)):
        px, py = joints[j]
        for m, com, inertia in bodies[j]:
            cx, cy = px + com * units[j][0], py + com * units[j][1]
            mass, mx, my = mass + m, mx + m * cx, my + m * cy
            second = second + inertia + m * (cx * cx + cy * cy)
        composite[j] = (mass, mx, my, second)
    D = ca.SX.zeros(n, n)
    for j in range(n):
        mass, mx, my, second = composite[j]
        pjx, pjy = joints[j]
        for i in range(j + 1):
            pix, piy = joints[i]
            value = second - ((pix + pjx) * mx + (piy + pjy) * my) + (pix * pjx + piy * pjy) * mass
            D[i, j] = value
            D[j, i] = value
    return D
