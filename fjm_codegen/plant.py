"""The full flexible-joint plant, eqs (3)-(4), as a CasADi Function.

This is the system that is simulated: 4n states, never the reduced slow/fast
models, which exist only inside the controller.
"""

from __future__ import annotations

import casadi as ca

from .law import spd_solve
from .model import ArmModel


def plant_rhs(model: ArmModel) -> ca.Function:
    """``(x, u) -> x'`` for ``x = [q_link, dq_link, q_motor, dq_motor]``.

    Link side: ``D q'' + C q' + G = K (q_m - q)``; motor side:
    ``J q_m'' + K (q_m - q) = B u``.
    """
    n = model.n
    q, dq = model.q, model.dq
    q_m, dq_m = ca.SX.sym("q_m", n), ca.SX.sym("dq_m", n)
    u = ca.SX.sym("u", n)
    x = ca.vertcat(q, dq, q_m, dq_m)
    spring = ca.mtimes(ca.DM(model.K), q_m - q)
    ddq = spd_solve(model.D, spring - ca.mtimes(model.C, dq) - model.G)
    J_inv = ca.DM(1.0 / model.J.diagonal())  # J is diagonal
    ddq_m = J_inv * (ca.mtimes(ca.DM(model.B), u) - spring)
    dx = ca.cse(ca.vertcat(dq, ddq, dq_m, ddq_m))
    return ca.Function("plant", [x, u], [dx], ["x", "u"], ["dx"])
