"""The full flexible-joint plant, eqs (3)-(4), as a CasADi Function: the one plant every loop runs.

This is the system that is simulated: 4n states, never the reduced slow/fast
models, which exist only inside the controller. Its parameters can be scaled
by a vector ``theta`` (one factor per link for each entry of :data:`UNCERTAIN`),
which Monte-Carlo runs use; ``theta = 1`` is the arm as configured. The plant
may be a different arm from the one the controller was designed for
(``--plant OTHER.toml``).
"""

from __future__ import annotations

from dataclasses import replace

import casadi as ca

from fjm_codegen.config.schema import Arm
from fjm_codegen.model.linalg import spd_solve
from fjm_codegen.model.planar import ArmModel, derive, joint_damping, motor_friction

#: Plant parameters that ``theta`` scales, each with one factor per link, in this order.
UNCERTAIN = ("mass", "com", "inertia", "motor_inertia", "stiffness")


def plant_function(arm: Arm, payload: bool = False, disturbance: bool = False) -> ca.Function:
    """``(x, u, theta[, payload]) -> x'`` for ``x = [q_link, dq_link, q_motor, dq_motor]``.

    Link side: ``D q'' + C q' + G = K (q_m - q) + D_j (q_m' - q')``; motor side:
    ``J q_m'' + K (q_m - q) + D_j (q_m' - q') + F(q_m') = u``, with the motor
    friction ``F`` and joint damping ``D_j`` of the arm
    (:func:`fjm_codegen.model.planar.motor_friction`, :func:`~fjm_codegen.model.planar.joint_damping`;
    ``theta`` does not scale them). ``theta`` has ``len(UNCERTAIN) * n`` relative
    scale factors grouped by parameter (``theta[0:n]`` scales the masses, and so
    on); the link dynamics come from :func:`fjm_codegen.model.planar.derive` on the
    scaled arm.

    ``payload=True`` adds the input ``payload`` (3: mass in kg, centre distance
    from the last joint along the last link in m, inertia about its centre in
    kg m^2): a rigid body fixed to the last link, derived as symbols
    (:func:`fjm_codegen.model.planar.derive`; ``theta`` does not scale it). Without it
    the Function is the arm alone, exactly as before payloads existed.

    ``disturbance=True`` adds the last input ``d`` (2n, N m): a torque
    ``d[:n]`` on the links (added to the link side's right-hand side) and
    ``d[n:]`` on the motors (added to ``u``), the lumped disturbances a
    stateful controller estimates.
    """
    n = arm.n
    theta = ca.SX.sym("theta", len(UNCERTAIN) * n)
    scale = {name: [theta[j * n + i] for i in range(n)] for j, name in enumerate(UNCERTAIN)}
    load = ca.SX.sym("payload", 3) if payload else None
    if arm.spatial:  # each joint's carried mass, centre-of-mass offset and inertia tensor
        from fjm_codegen.model.spatial import derive as derive_spatial

        if payload:
            raise ValueError("a run-time payload needs a planar arm")
        model = derive_spatial(arm, scale=scale)
    else:
        scaled = replace(arm, **{name: tuple(getattr(arm, name)[i] * scale[name][i] for i in range(n))
                                 for name in ("mass", "com", "inertia")})
        model = derive(scaled, load)
    q, dq = model.q, model.dq
    q_m, dq_m = ca.SX.sym("q_m", n), ca.SX.sym("dq_m", n)
    u = ca.SX.sym("u", n)
    x = ca.vertcat(q, dq, q_m, dq_m)
    K = ca.vertcat(*[arm.stiffness[i] * scale["stiffness"][i] for i in range(n)])
    J = ca.vertcat(*[arm.motor_inertia[i] * scale["motor_inertia"][i] for i in range(n)])
    spring = K * (q_m - q)
    damping = joint_damping(arm, dq_m - dq)
    if damping is not None:
        spring = spring + damping
    d = ca.SX.sym("d", 2 * n) if disturbance else None
    link = spring - ca.mtimes(model.C, dq) - model.G
    if disturbance:
        link, u_in = link + d[:n], u + d[n:]
    ddq = spd_solve(model.D, link)
    friction = motor_friction(arm, dq_m)
    u_m = u_in if disturbance else u
    ddq_m = (u_m - spring if friction is None else u_m - spring - friction) / J
    dx = ca.cse(ca.vertcat(dq, ddq, dq_m, ddq_m))
    if disturbance:
        ins, names = [x, u, theta] + ([load] if payload else []) + [d], ["x", "u", "theta"] + (
            ["payload"] if payload else []) + ["d"]
        return ca.Function("plant", ins, [dx], names, ["dx"])
    if payload:
        return ca.Function("plant", [x, u, theta, load], [dx], ["x", "u", "theta", "payload"], ["dx"])
    return ca.Function("plant", [x, u, theta], [dx], ["x", "u", "theta"], ["dx"])


def plant_rhs(model: ArmModel) -> ca.Function:
    """``(x, u) -> x'``: :func:`plant_function` of ``model``'s arm at its configured parameters."""
    f = plant_function(model.arm)
    x, u = ca.SX.sym("x", 4 * model.n), ca.SX.sym("u", model.n)
    return ca.Function("plant", [x, u], [f(x, u, ca.DM.ones(len(UNCERTAIN) * model.n))], ["x", "u"], ["dx"])
