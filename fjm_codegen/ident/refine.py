"""Output-error refinement of an identification over the full flexible plant, by IPOPT.

The least-squares fit (:mod:`fjm_codegen.ident.identify`) works on filtered
derivatives of the logged angles. This step instead simulates the full 4n-state
plant (the equations of :mod:`fjm_codegen.model.plant`, written here with the
parameters as symbols) under the logged torques and fits its angles to the
logged ones, as measured:

- ``segments`` windows of ``samples`` samples each, spread evenly over the
  log (past the filter edges), are simulated from a free initial state each
  (multiple shooting without continuity: the windows are short, so the
  open-loop plant does not drift away from the data), by classical RK4 with
  ``substeps`` steps per sample and the logged torque held over each sample;
- the residuals are the differences between the simulated and logged link and
  motor angles, in units of ``scale`` rad;
- the decision variables are the relative changes of the determined
  parameters (the link combinations with the masses held, J, K, friction) and
  the windows' initial states, started from the least-squares estimates and the
  filtered signals;
- IPOPT minimises half the sum of squared residuals, given the Gauss-Newton
  Hessian ``Jac^T Jac`` of the residuals (CasADi AD) as the Hessian of its
  Lagrangian. Standard errors are those of the Gauss-Newton approximation at the
  solution, ``s^2 (Jac^T Jac)^-1``, for the parameter block.
"""

from __future__ import annotations

import dataclasses
import math
import time

import casadi as ca
import numpy as np

from fjm_codegen.config.schema import Config
from fjm_codegen.ident.identify import (
    Identification,
    IdentifyError,
    Log,
    arm_from,
    prepare_full,
)
from fjm_codegen.ident.regressor import JOINT_GROUPS
from fjm_codegen.model.linalg import spd_solve
from fjm_codegen.model.planar import derive


def _plant(arm, lay, theta: ca.SX, mass: np.ndarray):
    """``x' = f(x, u)`` with the parameters ``theta`` (layout order) as symbols, masses fixed."""
    n, base = arm.n, lay.base
    beta = theta[:lay.n_base]
    known = base.K_d @ mass[list(base.dependent)] if base.dependent else np.zeros(lay.n_base)
    h, io = [None] * n, [None] * n
    for row, j in enumerate(base.independent):
        value = beta[row] - float(known[row])
        if j >= 2 * n:
            io[j - 2 * n] = value
        else:
            h[j - n] = value
    sym = dataclasses.replace(arm, mass=tuple(float(m) for m in mass),
                              com=tuple(h[i] / mass[i] for i in range(n)),
                              inertia=tuple(io[i] - h[i] * h[i] / mass[i] for i in range(n)))
    model = derive(sym)
    q, dq = model.q, model.dq
    qm, dqm = ca.SX.sym("qm", n), ca.SX.sym("dqm", n)
    u = ca.SX.sym("u", n)
    J, K, Dj, Bv, Fc = (theta[lay.group(key)] for key, _, _ in JOINT_GROUPS)
    joint = K * (qm - q) + Dj * (dqm - dq)
    ddq = spd_solve(model.D, joint - ca.mtimes(model.C, dq) - model.G)
    ddqm = (u - joint - Bv * dqm - Fc * ca.tanh(dqm / arm.coulomb_smoothing)) / J
    x = ca.vertcat(q, dq, qm, dqm)
    return x, u, ca.vertcat(dq, ddq, dqm, ddqm)


def refine(config: Config, log: Log, result: Identification, segments: int = 20, samples: int = 50,
           substeps: int = 2, scale: float = 1e-5, max_iter: int = 30) -> Identification:
    """Refine ``result`` by output error (module docstring); returns a new :class:`Identification`."""
    start = time.perf_counter()
    arm, lay = config.arm, result.layout
    n = arm.n
    mass = np.asarray(result.arm.mass, dtype=float)
    free = np.flatnonzero(result.determined)
    theta0 = result.theta.copy()
    full = prepare_full(log, result.signals.cutoff)
    usable = np.arange(result.signals.edge, len(log.t) - result.signals.edge - samples - 1)
    if usable.size < segments:
        raise IdentifyError(f"--refine: the log is too short for {segments} windows of {samples} samples")
    starts = usable[np.linspace(0, usable.size - 1, segments).round().astype(int)]

    delta = ca.SX.sym("delta", free.size)
    theta = ca.SX(ca.DM(theta0))
    for k, j in enumerate(free):
        theta[j] = theta0[j] * (1 + delta[k])
    x, u, xdot = _plant(arm, lay, theta, mass)
    f = ca.Function("f", [x, u, delta], [xdot])
    h = (log.t[1] - log.t[0]) / substeps
    xk, uk, dk = ca.SX.sym("x", 4 * n), ca.SX.sym("u", n), ca.SX.sym("d", free.size)
    y = xk
    for _ in range(substeps):
        k1 = f(y, uk, dk)
        k2 = f(y + h / 2 * k1, uk, dk)
        k3 = f(y + h / 2 * k2, uk, dk)
        k4 = f(y + h * k3, uk, dk)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    step = ca.Function("step", [xk, uk, dk], [y])
    window = step.mapaccum("window", samples)

    x_scale = np.maximum(np.abs(full["x"]).max(axis=0), 1e-3)
    D = ca.MX.sym("delta", free.size)
    X0 = ca.MX.sym("x0", 4 * n, segments)
    residuals = []
    for s_idx, k0 in enumerate(starts):
        U = ca.DM(log.u[k0:k0 + samples].T)
        X = window(X0[:, s_idx] * ca.DM(x_scale), U, ca.repmat(D, 1, samples))
        meas = np.hstack([log.q[k0 + 1:k0 + samples + 1], log.qm[k0 + 1:k0 + samples + 1]]).T
        sim = ca.vertcat(X[:n, :], X[2 * n:3 * n, :])
        residuals.append(ca.vec(sim - ca.DM(meas)) / scale)
    r = ca.vertcat(*residuals)
    z = ca.vertcat(D, ca.vec(X0))
    z0 = np.concatenate([np.zeros(free.size), (full["x"][starts] / x_scale).T.reshape(-1, order="F")])
    # Gauss-Newton Hessian of the Lagrangian, lam_f Jac^T Jac (upper triangle), for IPOPT
    Jr = ca.jacobian(r, z)
    lam_f, empty = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", 0)
    gauss_newton = ca.Function("nlp_hess_l", [z, ca.MX.sym("p", 0), lam_f, empty],
                               [ca.triu(lam_f * ca.mtimes(Jr.T, Jr))],
                               ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])
    solver = ca.nlpsol("refine", "ipopt", {"x": z, "f": 0.5 * ca.sumsqr(r)},
                       {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                        "ipopt.max_iter": max_iter, "hess_lag": gauss_newton, "ipopt.tol": 1e-8,
                        "ipopt.acceptable_tol": 1e-3, "ipopt.acceptable_obj_change_tol": 1e-9,
                        "ipopt.acceptable_iter": 3})
    rms = ca.Function("refine_rms", [z], [ca.sqrt(ca.sumsqr(r) / r.numel()) * scale])
    rms_start = float(rms(z0))
    sol = solver(x0=z0)
    zs = np.array(sol["x"]).ravel()
    jac = ca.Function("refine_jacobian", [z], [ca.jacobian(r, z), r])
    Jm, rv = (np.array(v) for v in jac(zs))
    rv = rv.ravel()
    dof = max(1, rv.size - zs.size)
    s2 = float(rv @ rv) / dof
    cov = s2 * np.linalg.pinv(Jm.T @ Jm)
    d = zs[:free.size]
    theta_new = theta0.copy()
    theta_new[free] = theta0[free] * (1 + d)
    std = result.std_error.copy()
    std[free] = np.abs(theta0[free]) * np.sqrt(np.clip(np.diag(cov)[:free.size], 0, None))
    new_arm = arm_from(arm, lay, theta_new, result.determined)
    info = {"status": solver.stats()["return_status"], "rms_rad": math.sqrt(float(rv @ rv) / rv.size) * scale,
            "rms_rad_start": rms_start, "segments": segments, "samples": samples,
            "wall_time": time.perf_counter() - start}
    out = dataclasses.replace(result, theta=theta_new, std_error=std, arm=new_arm,
                              wall_time=result.wall_time + time.perf_counter() - start)
    out.refinement = info
    return out
