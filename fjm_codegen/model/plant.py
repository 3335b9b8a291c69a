"""The full flexible-joint plant, eqs (3)-(4), as a CasADi Function: the one plant every loop runs.

This is the system that is simulated: 4n states, never the reduced slow/fast
models, which exist only inside the controller. Its parameters can be scaled
by a vector ``theta`` (one factor per link for each entry of :data:`UNCERTAIN`),
which Monte-Carlo runs use; ``theta = 1`` is the arm as configured. With
``unknown_friction=True`` (the loop engine's plant) ``theta`` carries after
the scale factors the motor friction the controller does not know, one
additive viscous and one Coulomb coefficient per joint (:data:`UNKNOWN`;
:func:`nominal_theta` is the arm itself). The plant may be a different arm
from the one the controller was designed for (``--plant OTHER.toml``).

:func:`sample_plants` is the one sampler of perturbed plants: Monte-Carlo
sweeps, the robust tuner, ``simulate --plant-sample`` and the robustness
report all draw from it, driven by an
:class:`~fjm_codegen.config.uncertainty.Uncertainty`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from fjm_codegen.config.schema import Arm
from fjm_codegen.config.uncertainty import Uncertainty
from fjm_codegen.model.linalg import spd_solve
from fjm_codegen.model.planar import ArmModel, derive, joint_damping, motor_friction

#: Plant parameters that ``theta`` scales, each with one factor per link, in this order.
UNCERTAIN = ("mass", "com", "inertia", "motor_inertia", "stiffness")
#: Motor friction the controller does not know, additive entries of ``theta`` after the scale factors (one per
#: joint each, in this order): viscous (N m s/rad) and Coulomb (N m, smoothed as the arm's own).
UNKNOWN = ("motor_viscous", "motor_coulomb")


def theta_size(n: int, unknown_friction: bool = True) -> int:
    """Entries of ``theta`` for ``n`` links: the scale factors, and with ``unknown_friction`` the friction."""
    return (len(UNCERTAIN) + (len(UNKNOWN) if unknown_friction else 0)) * n


def nominal_theta(n: int, unknown_friction: bool = True) -> np.ndarray:
    """``theta`` of the arm as configured: scale factors 1, unknown friction 0."""
    return np.concatenate([np.ones(len(UNCERTAIN) * n), np.zeros(len(UNKNOWN) * n if unknown_friction else 0)])


def full_theta(theta, n: int) -> np.ndarray:
    """``theta`` rows with the unknown friction: rows of scale factors alone get zero friction appended.

    ``theta`` is (len(UNCERTAIN) n,), (theta_size(n),) or rows of either; other sizes are a ValueError.
    """
    theta = np.asarray(theta, dtype=float)
    short, full = theta_size(n, False), theta_size(n)
    if theta.shape[-1] == short:
        theta = np.concatenate([theta, np.zeros(theta.shape[:-1] + (full - short,))], axis=-1)
    if theta.shape[-1] != full:
        raise ValueError(f"theta must have {short} or {full} entries, got {theta.shape[-1]}")
    return theta


@functools.lru_cache(maxsize=16)
def rigid_terms(arm: Arm, payload: bool = False) -> ca.Function:
    """``(q, dq, theta[, payload]) -> (D, C q', G)`` of ``arm`` with its rigid-body parameters scaled by ``theta``.

    Derived once per arm (and payload option) and shared by every plant Function built from it.
    """
    n = arm.n
    theta = ca.SX.sym("theta", len(UNCERTAIN) * n)
    scale = {name: [theta[j * n + i] for i in range(n)] for j, name in enumerate(UNCERTAIN)}
    load = ca.SX.sym("payload", 3) if payload else None
    if arm.spatial:  # each joint's carried mass, centre-of-mass offset and inertia tensor
        from fjm_codegen.model.spatial import derive as derive_spatial

        model = derive_spatial(arm, scale=scale)
    else:
        scaled = replace(arm, **{name: tuple(getattr(arm, name)[i] * scale[name][i] for i in range(n))
                                 for name in ("mass", "com", "inertia")})
        model = derive(scaled, load)
    ins = [model.q, model.dq, theta] + ([load] if payload else [])
    return ca.Function("rigid", ins, [model.D, ca.mtimes(model.C, model.dq), model.G])


@functools.lru_cache(maxsize=32)
def plant_function(arm: Arm, payload: bool = False, unknown_friction: bool = False,
                   disturbance: bool = False, frozen: bool = False) -> ca.Function:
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

    ``unknown_friction=True`` appends to ``theta`` the motor friction of
    :data:`UNKNOWN` (``2 n`` entries: viscous ``b_i``, then Coulomb ``f_i``),
    added to the arm's own: ``b_i dq_m,i + f_i tanh(dq_m,i / coulomb_smoothing)``.

    ``disturbance=True`` adds the last input ``d`` (2n, N m): a torque
    ``d[:n]`` on the links (added to the link side's right-hand side) and
    ``d[n:]`` on the motors (added to ``u``), the lumped disturbances a
    stateful controller estimates.

    ``frozen=True`` adds the last input ``x0`` (2n: link angles and rates) at
    which the rigid-body terms are taken: ``D(q0) q'' = K (q_m - q) + D_j (q_m'
    - q') - C(q0, q0') q0' - G(q0)``, the elastic joints, motors and friction
    at ``x`` itself. With ``x0`` equal to the link part of ``x`` it is the
    plant above; a predictor that holds ``x0`` over a step evaluates the mass
    matrix, its factor and the bias once instead of at every stage.

    Each (arm, options) is derived once per process: later calls return the same Function.
    """
    n = arm.n
    theta = ca.SX.sym("theta", theta_size(n, unknown_friction))
    scale = {name: [theta[j * n + i] for i in range(n)] for j, name in enumerate(UNCERTAIN)}
    load = ca.SX.sym("payload", 3) if payload else None
    if arm.spatial and payload:
        raise ValueError("a run-time payload needs a planar arm")
    rigid = rigid_terms(arm, payload)
    q0, dq0 = ca.SX.sym("q", n), ca.SX.sym("dq", n)
    D, coriolis, gravity = rigid(q0, dq0, theta[:len(UNCERTAIN) * n], *([load] if payload else []))
    q, dq = q0, dq0
    x0 = None
    if frozen:  # the rigid-body terms at x0 = (q0, dq0); the state's own link part is new
        x0 = ca.vertcat(q0, dq0)
        q, dq = ca.SX.sym("q_s", n), ca.SX.sym("dq_s", n)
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
    link = spring - coriolis - gravity
    if disturbance:
        link, u_in = link + d[:n], u + d[n:]
    ddq = spd_solve(D, link)
    friction = motor_friction(arm, dq_m)
    if unknown_friction:
        base = len(UNCERTAIN) * n
        extra = theta[base:base + n] * dq_m + theta[base + n:base + 2 * n] * ca.tanh(dq_m / arm.coulomb_smoothing)
        friction = extra if friction is None else friction + extra
    u_m = u_in if disturbance else u
    ddq_m = (u_m - spring if friction is None else u_m - spring - friction) / J
    dx = ca.cse(ca.vertcat(dq, ddq, dq_m, ddq_m))
    if frozen:
        ins = [x, u, theta] + ([load] if payload else []) + ([d] if disturbance else []) + [x0]
        names = ["x", "u", "theta"] + (["payload"] if payload else []) + (["d"] if disturbance else []) + ["x0"]
        return ca.Function("plant", ins, [dx], names, ["dx"])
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


# ---------------------------------------------------------------- sampled plants


@dataclass(frozen=True)
class PlantSamples:
    """Perturbed plants drawn by :func:`sample_plants`, one row each.

    Attributes
    ----------
    seeds : array (N,) of int
        The plant-sample number of each row (``simulate --plant-sample SEED`` runs that one plant); it is also
        the seed of the row's encoder noise.
    theta : array (N, theta_size(n))
        Scale factors and unknown motor friction (:func:`plant_function` with ``unknown_friction=True``).
    payload : array (N,)
        Unknown point mass (kg) at the tip.
    encoder_noise : float
        White noise (rad) on every measured angle, on top of the loop's own.
    """

    seeds: np.ndarray
    theta: np.ndarray
    payload: np.ndarray
    encoder_noise: float

    def __len__(self) -> int:
        return len(self.seeds)


def sample_plant(uncertainty: Uncertainty, seed: int) -> tuple[np.ndarray, float]:
    """Plant sample number ``seed``: ``(theta, payload mass)``, drawn from ``numpy.random.default_rng(seed)``.

    Each parameter of :data:`UNCERTAIN` of link ``i`` is scaled by a factor uniform in ``[1 - b_i, 1 + b_i]``
    (``b`` the bound of :class:`~fjm_codegen.config.uncertainty.Uncertainty`), each joint's unknown viscous and
    Coulomb friction is uniform in its range, and the payload is uniform in its range. The numbers are drawn in
    that order, always all of them, so a sample does not change when another bound does.
    """
    if seed < 0:
        raise ValueError(f"plant sample numbers are >= 0, got {seed}")
    n = uncertainty.n
    rng = np.random.default_rng(int(seed))
    unit = rng.uniform(-1.0, 1.0, size=(len(UNCERTAIN), n))
    bounds = np.array([getattr(uncertainty, key) for key in UNCERTAIN])
    scale = 1.0 + bounds * unit
    friction = []
    for key in UNKNOWN:
        ranges = np.array(getattr(uncertainty, key))
        friction.append(ranges[:, 0] + (ranges[:, 1] - ranges[:, 0]) * rng.uniform(0.0, 1.0, size=n))
    lo, hi = uncertainty.payload
    payload = lo + (hi - lo) * rng.uniform(0.0, 1.0)
    return np.concatenate([scale.ravel(), *friction]), float(payload)


def sample_plants(uncertainty: Uncertainty, count: int, seed: int = 0) -> PlantSamples:
    """``count`` plants: the plant samples ``seed, seed + 1, ..., seed + count - 1`` (see :func:`sample_plant`)."""
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    seeds = np.arange(int(seed), int(seed) + int(count))
    rows = [sample_plant(uncertainty, int(s)) for s in seeds]
    theta = np.array([r[0] for r in rows]).reshape(len(rows), theta_size(uncertainty.n))
    return PlantSamples(seeds=seeds, theta=theta, payload=np.array([r[1] for r in rows]),
                        encoder_noise=uncertainty.encoder_noise)
