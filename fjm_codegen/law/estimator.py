"""The state estimator and delay predictor of a controller built for a real loop.

A controller for a loop model (``generate --loop NAME``) is given measured
angles only (and, with ``velocity = "measured"``, exact rates), once per sample,
and its torque acts ``delay`` samples later. At the sample ``t_k`` it

1. predicts the state from its last estimate over one period under the
   torque that acted during it: ``x_k^- = Phi(x_{k-1}, a_{k-1})``;
2. corrects the prediction with the measurement:
   ``x_k = x_k^- + L (y_k - C x_k^-)``, ``C`` selecting the measured
   quantities (a measurement that is not finite, or that jumps further than
   the arm can move, is not used: the estimate coasts on ``x_k^-``); with
   ``[loop.NAME] measurement_deadzone`` each encoder's residual first loses a
   dead zone of that many of its steps (:attr:`Estimator.deadzone`);
3. predicts ahead to when its torque will act, through the torques already
   committed for the next ``delay`` periods:
   ``z = Phi(... Phi(x_k, a_k) ..., a_{k+delay-1})``;
4. evaluates the law at ``(t_k + delay T, z)``; that torque is ``a_{k+delay}``.

``Phi`` is one classical RK4 step (or a few) of the same symbolic plant the
simulations run (:func:`fjm_codegen.model.plant.plant_function`, at the arm's nominal
parameters; with ``[loop.NAME] predictor = "frozen"`` its rigid-body terms are
taken at the start of each RK4 step and held over the four stages), and everything above is printed as straight-line C from the same
CasADi build as the law.

The gain ``L`` is the steady-state Kalman gain of the linearisation of ``Phi``
at the arm at rest in the pose ``[loop.NAME] estimator_pose`` (link angles;
default: hanging straight down), designed offline (SciPy's discrete algebraic
Riccati solver) from:

- measurement noise: the encoders' quantisation ``LSB^2 / 12`` plus the
  loop's white noise ``noise^2``, per measured angle (rates, when measured,
  are exact: a small floor);
- process noise: a white disturbance torque of standard deviation
  ``torque_noise`` (N m; ``[loop.NAME] process_noise``, default 1) on every
  link and motor, standing for model error. Larger moves the state estimate
  faster towards what the encoders say; this also keeps it with the arm when
  the torque reaches the arm a sample earlier or later than the controller was
  built for, which a model-trusting estimate takes for a disturbance torque.

With ``[loop.NAME] disturbance = "estimated"`` (the default) the state is
augmented with ``d = [d_link, d_motor]``: one lumped disturbance torque per
link and per motor, modelled as random walks. ``Phi`` carries ``d`` forward
unchanged and applies it in the plant (a torque on the links, one added to the
motor torque), and the law compensates it (:mod:`fjm_codegen.law.uk`). Both
are observable since link and motor angles are measured: a steady model
error, friction or payload shows up as a steady ``d``, which gives the
controller integral action. The random walks' intensity ``q_d`` ((N m)^2/s on
each link-side one, ``motor_disturbance_scale`` times that on each motor-side one) is chosen, by bisection on ``log q_d``, so that the estimate follows a
step of any one disturbance torque (link or motor side, the arm at rest) to
within ``1/e`` of it after ``1 / (2 pi disturbance_bandwidth)`` seconds and
stays there: the bandwidth of a first-order estimate with that time
constant.

What it assumes: the model is the plant (parameters, no unmodelled friction),
the applied torque is the commanded one (no drive rate limit or quantum in
the model), the delay is a whole number of samples, and the arm stays near
enough to the linearisation for a fixed gain (the correction is linear, the
prediction is the full nonlinear model).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from fjm_codegen.config.schema import PROCESS_NOISE, Arm, LoopModel
from fjm_codegen.model.plant import UNCERTAIN, plant_function

#: Largest RK4 step (s) of the predictor: one step per sample up to 1 kHz. At
#: the paper's joint mode (about 270 rad/s) omega h = 0.27, where one RK4 step
#: is accurate to about (omega h)^5 / 120 = 1e-5 of the mode per step.
MAX_PREDICT_STEP = 1e-3

#: Default standard deviation (N m) of the disturbance torque the gain is designed for (``[loop.NAME] process_noise``).
TORQUE_NOISE = PROCESS_NOISE

#: Measurement noise floor (rad or rad/s) for exact channels, so that the Riccati equation stays regular.
NOISE_FLOOR = 1e-9

#: The sampled-data rule of the stateful controller: its fast gains are taken to support a control period
#: ``T`` when ``|lambda_max| T <= STEP_RATE_BOUND`` (``lambda_max`` the fastest pole of the fast loop,
#: :func:`fjm_codegen.law.rate_guidance`). The stateless rule, :data:`fjm_codegen.law.RATE_BOUND` = 1, is
#: for a controller given the state at the sample; this one predicts over the delay through the torques
#: committed. Measured (``benchmarks/stateful_rate.py``: the ellipse through loops like ``fci`` at 1, 2
#: and 5 kHz, both fast laws, two pairs of slow gains): every case that tracks at all tracks up to
#: ``|lambda_max| T = 1.875`` with its error within 2x of that at 0.5, and none is ``ok`` at 2 (the
#: explicit-Euler limit of a held torque). 1.5 keeps a factor 1.33 in rate to that edge.
STEP_RATE_BOUND = 1.5

#: The largest Coulomb friction the stateful controller fits per motor (``[loop.NAME] friction = "adapted"``), as a
#: share of the joint's torque limit: a bound on a fit that a lost arm's motion could drive anywhere.
FRICTION_MAX_SHARE = 0.05


def friction_fit_rates(loop: LoopModel, period: float) -> tuple[float, float]:
    """``(gain, pass)`` per sample of the online Coulomb-friction fit (``[loop.NAME] friction = "adapted"``): the LMS
    gain ``ln 2 / (2 friction_window) T``, which halves the fit's error at each turn of a motor (the high-passed
    regressor's ``integral s_h^2 dt`` is ``2 friction_window`` there), and the low-passes' ``T / friction_window``."""
    return math.log(2.0) / (2.0 * loop.friction_window) * period, period / loop.friction_window


#: The largest error of each base parameter of the link dynamics the stateful controller fits (``[loop.NAME]
#: inertial = "adapted"``), as a share of its nominal value: a bound on a fit that a lost arm's motion could drive
#: anywhere, wide enough for any error identification would leave.
INERTIAL_MAX_SHARE = 0.5

#: Added to the squared norm of the high-passed regressor that normalises the fit's step ((N m)^2 per unit of the
#: base parameters squared): the fit stands still while the arm does, rather than dividing by nothing.
INERTIAL_FLOOR = 1e-6


def inertial_fit_rates(loop: LoopModel, period: float) -> tuple[float, float]:
    """``(gain, pass)`` per sample of the online fit of the link inertial parameters (``[loop.NAME] inertial =
    "adapted"``): the normalised-LMS gain ``T / inertial_window`` (its step is divided by the low-passed squared
    norm of the high-passed regressor, so the fit's time constant is about the window whatever the regressor's
    scale) and the low-passes' ``T / inertial_window``."""
    return period / loop.inertial_window, period / loop.inertial_window


@functools.lru_cache(maxsize=16)
def inertial_regressor(arm: Arm, nxe: int) -> ca.Function:
    """``x -> Y`` (n x p, column-major): the regressor of the nominal link dynamics in their base parameters at the
    estimate ``x`` (``nxe`` entries: the plant's 4n, then ``d = [d_link, d_motor]`` and any rates).

    ``Y`` is the Jacobian of ``D(q) q'' + C(q, q') q' + G(q)`` with respect to the base parameters
    (:func:`fjm_codegen.model.base_parameters.base_parameters`), taken by AD, at the link acceleration the nominal plant
    gives ``x`` under its link-side disturbance (``q''`` does not depend on the motor torque). A model whose base
    parameters are off by ``delta`` sees ``d_link = -Y delta`` on the links: ``[loop.NAME] inertial = "adapted"``
    fits ``theta = -delta`` with ``d_link = Y theta``. Planar arms.
    """
    from fjm_codegen.model.base_parameters import _link_jacobian, base_parameters, standard_parameters

    n = arm.n
    x = ca.SX.sym("x", nxe)
    plant = plant_function(arm, disturbance=True)
    xdot = plant(x[:4 * n], ca.DM.zeros(n), ca.DM.ones(len(UNCERTAIN) * n), x[4 * n:6 * n])
    ddq = xdot[n:2 * n]
    jac = _link_jacobian(arm)
    y_std = jac(x[:n], x[n:2 * n], ddq, standard_parameters(arm))
    y = y_std[:, list(base_parameters(arm).independent)]
    return ca.Function("inertial_regressor", [x], [ca.cse(ca.densify(ca.reshape(y, n * y.shape[1], 1)))], ["x"],
                       ["Y"])


#: The count of periods since the last measurement used saturates here (a C ``long`` has at least 32 bits):
#: at 10 kHz that is 2.5 days, after which the allowed jump (``max_rate`` times the elapsed time) has long
#: exceeded any angle.
SINCE_MAX = 2 ** 31 - 2



@dataclass(frozen=True)
class Estimator:
    """What the generated stateful controller runs besides the law.

    Attributes
    ----------
    loop : LoopModel
    n : int
        Links.
    substeps : int
        RK4 steps of ``Phi`` per sample.
    gain : ndarray (nxe, ny)
        ``L``; ``nxe`` is 4n, 6n with the disturbance states, and 8n or 7n with their rates (:func:`state_size`).
    measured : tuple of int
        Indices into the state ``x`` of the ``ny`` measured quantities, in the
        order of ``y``: ``[q_link, q_motor]`` and, with measured rates, ``[dq_link, dq_motor]``.
    max_jump : ndarray (ny,)
        Largest change from the last used measurement, per elapsed sample (rad, rad/s).
    jump_floor : ndarray (ny,)
        Change always accepted (a few encoder steps, or the noise).
    max_coast : int
        Samples the estimate may coast before the torque is zeroed.
    torque_noise : float
    poles : ndarray
        Eigenvalues of ``(I - L C) A`` (the estimator's error dynamics, per sample).
    disturbance : bool
        Whether the state carries the disturbance states ``d`` (2n, after the 4n of the plant).
    disturbance_noise : float
        Their random-walk intensity ``q_d`` ((N m)^2/s); 0 without them.
    """

    loop: LoopModel
    n: int
    substeps: int
    gain: np.ndarray
    measured: tuple[int, ...]
    max_jump: np.ndarray
    jump_floor: np.ndarray
    max_coast: int
    torque_noise: float
    poles: np.ndarray
    disturbance: bool = False
    disturbance_noise: float = 0.0
    disturbance_rate: bool = False
    #: sides whose disturbances carry rates: 2 (link and motor, ``disturbance_model = "ramp"``) or 1 (the link
    #: side only, ``"link_ramp"``: the motor side stays a random walk)
    rate_sides: int = 2
    #: with ``"link_ramp"``, the motor side's random-walk intensity ((N m)^2/s); 0 otherwise
    motor_noise: float = 0.0
    #: time (s) the estimate takes to follow a step of a link-side and of a motor-side disturbance to within 1/e
    #: (:func:`disturbance_time_constant` per side); nan without disturbance states
    side_time_constants: tuple[float, float] = (math.nan, math.nan)
    #: per measured quantity, the dead zone of its residual (rad; ``[loop.NAME] measurement_deadzone`` times the
    #: encoder's step, 0 on exact channels): ``x = x_prior + L dz(y - C x_prior)``, ``dz(r) = sign(r) max(|r| - w, 0)``;
    #: empty: none
    deadzone: tuple[float, ...] = ()

    @property
    def ny(self) -> int:
        return len(self.measured)

    @property
    def nxe(self) -> int:
        """Length of the estimated state: 4n, plus 2n disturbance states, plus the rates of 2n or n of them."""
        return state_size(self.n, self.disturbance, self.disturbance_rate, self.rate_sides)

    @property
    def bandwidth(self) -> float:
        """Rate of the slowest estimator pole, Hz."""
        return 1.0 / (2 * math.pi * self.time_constant())

    @property
    def period(self) -> float:
        return 1.0 / self.loop.rate

    def predictor(self, arm: Arm, payload: bool = False) -> ca.Function:
        """The controller's ``Phi`` for ``arm``: :func:`step_function` over one period with this estimator's
        substeps, disturbance states and ``[loop.NAME] predictor``."""
        return step_function(arm, self.period, self.substeps, payload=payload, disturbance=self.disturbance,
                             predictor=self.loop.predictor, disturbance_rate=self.disturbance_rate,
                             rate_sides=self.rate_sides)

    def time_constant(self) -> float:
        """Slowest estimator error time constant (s), from the per-sample poles."""
        mag = float(np.max(np.abs(self.poles)))
        return math.inf if mag >= 1 else -self.period / math.log(max(mag, 1e-300))


def predictor_smoothing(arm: Arm, step: float) -> float:
    """The Coulomb smoothing (rad/s) of the predictor's friction for RK4 steps of ``step`` seconds.

    ``f_c tanh(q_m' / s)`` has the slope ``f_c / s`` at rest, which decays a motor's rate at
    ``f_c / (s J)`` per second: with the arm's ``coulomb_smoothing`` of 1e-3 rad/s and 1 N m on a
    0.135 kg m^2 rotor that is 7400 /s, far beyond the about 2.8 / step an explicit RK4 step holds, and the
    prediction grows without bound within a few samples. The predictor takes ``s`` no smaller than
    ``max_i f_c,i step / J_i`` (the decay over a step at most 1, in RK4's stable region with margin);
    beyond a few ``s`` of rate the two frictions are the same, so a prediction that holds differs from the
    plant's only while a motor turns slower than that. The arm's own smoothing when it is larger, or when
    the arm has no Coulomb friction.
    """
    need = [f * step / j for f, j in zip(arm.motor_coulomb, arm.motor_inertia) if f]
    return max([arm.coulomb_smoothing, *need])


def state_size(n: int, disturbance: bool, disturbance_rate: bool = False, rate_sides: int = 2) -> int:
    """Entries of the estimate: the plant's 4n, the disturbances' 2n, and with ``disturbance_rate`` the rates of
    ``rate_sides`` of them (2: both sides, 2n; 1: the link side, n)."""
    return (4 + (2 if disturbance else 0) + (rate_sides if disturbance and disturbance_rate else 0)) * n


def step_function(arm: Arm, period: float, substeps: int, payload: bool = False,
                  disturbance: bool = False, predictor: str = "rk4", disturbance_rate: bool = False,
                  rate_sides: int = 2) -> ca.Function:
    """``(x, a[, payload]) -> x_next``: ``substeps`` RK4 steps over ``period`` of the nominal plant under torque ``a``.

    ``payload=True`` adds the input ``payload`` (mass, centre, inertia of a body
    on the last link, as in :func:`fjm_codegen.model.plant.plant_function`), so that
    the prediction uses the payload the controller is told at run time.
    ``disturbance=True`` makes ``x`` 6n long: the plant's 4n and the
    disturbance torques ``d = [d_link, d_motor]``, held constant over the step
    and applied in the plant. ``predictor="frozen"`` takes the rigid-body terms
    (mass matrix, its factor, Coriolis and gravity) at the start of each RK4
    step and holds them over its four stages (``plant_function(frozen=True)``).
    ``disturbance_rate=True`` (with ``disturbance``) makes ``x`` 8n long: the disturbances follow their
    rates ``d' = x[6n:8n]``, held constant (an integrated random walk), through the RK4 stages; with
    ``rate_sides=1`` only the link side's (``x`` 7n long, ``d_l' = x[6n:7n]``), the motor side's held.
    The motor friction's Coulomb part is smoothed as :func:`predictor_smoothing` of the RK4 step.
    """
    n = arm.n
    theta = ca.DM.ones(len(UNCERTAIN) * n)
    a = ca.SX.sym("a", n)
    frozen = predictor == "frozen"
    h = period / substeps
    # a Coulomb friction too stiff for the RK4 step would make the prediction diverge (predictor_smoothing)
    arm = dataclasses.replace(arm, coulomb_smoothing=predictor_smoothing(arm, h))
    plant = plant_function(arm, payload=payload, disturbance=disturbance, frozen=frozen)
    x = ca.SX.sym("x", state_size(n, disturbance, disturbance_rate, rate_sides))
    load = ca.SX.sym("payload", 3) if payload else None
    extra = [load] if payload else []
    z = x
    for _ in range(substeps):
        start = [z[:2 * n]] if frozen else []
        if disturbance and disturbance_rate:
            def f(v, start=start):
                rates = v[6 * n:] if rate_sides == 2 else ca.vertcat(v[6 * n:], ca.DM.zeros(n))
                return ca.vertcat(plant(v[:4 * n], a, theta, *extra, v[4 * n:6 * n], *start), rates,
                                  ca.DM.zeros(rate_sides * n))
        elif disturbance:
            d = z[4 * n:]

            def f(v, d=d, start=start):
                return ca.vertcat(plant(v[:4 * n], a, theta, *extra, d, *start), ca.DM.zeros(2 * n))
        else:
            def f(v, start=start):
                return plant(v, a, theta, *extra, *start)
        z = _rk4(f, z, h, 1)
    ins, names = [x, a] + extra, ["x", "a"] + (["payload"] if payload else [])
    return ca.Function("predict", ins, [ca.cse(z)], names, ["x_next"])


def _rk4(f, x, h: float, steps: int):
    """``steps`` classical RK4 steps of ``x' = f(x)`` of length ``h`` (symbolic)."""
    z = x
    for _ in range(steps):
        k1 = f(z)
        k2 = f(z + h / 2 * k1)
        k3 = f(z + h / 2 * k2)
        k4 = f(z + h * k3)
        z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return z


def design(arm: Arm, loop: LoopModel, torque_noise: float | None = None, max_rate: float | None = None,
           max_coast: float | None = None) -> Estimator:
    """The estimator of a controller for ``loop`` on ``arm`` (see the module docstring).

    ``torque_noise``, ``max_rate`` and ``max_coast`` default to the loop's (``process_noise``, ``max_rate``,
    ``max_coast``: the ``[loop.NAME]`` keys). Designs
    are kept per process (the bandwidth's bisection solves some tens of Riccati equations); the gain and
    poles of the returned estimator are read-only.
    """
    torque_noise = loop.process_noise if torque_noise is None else torque_noise
    return _design(arm, loop, float(torque_noise), max_rate, max_coast)


@functools.lru_cache(maxsize=64)
def _design(arm: Arm, loop: LoopModel, torque_noise: float, max_rate: float | None,
            max_coast: float | None) -> Estimator:
    max_rate = loop.max_rate if max_rate is None else max_rate
    max_coast = loop.max_coast if max_coast is None else max_coast
    from scipy.linalg import solve_discrete_are

    n = arm.n
    T = 1.0 / loop.rate
    substeps = max(1, math.ceil(T / MAX_PREDICT_STEP - 1e-9))
    disturbance = loop.disturbance == "estimated"
    rate = disturbance and loop.disturbance_model in ("ramp", "link_ramp")
    rate_sides = 1 if loop.disturbance_model == "link_ramp" else 2
    nxe = state_size(n, disturbance, rate, rate_sides)
    # the gain is designed without the Coulomb friction: at rest its smoothed slope looks like a stiff
    # damper that vanishes as soon as a motor turns (predictor_smoothing), and a gain that leans on it
    # lets the estimate run away in motion
    no_coulomb = dataclasses.replace(arm, motor_coulomb=(0.0,) * n)
    phi = step_function(no_coulomb, T, substeps, disturbance=disturbance, predictor=loop.predictor,
                        disturbance_rate=rate, rate_sides=rate_sides)
    x, a = ca.SX.sym("x", nxe), ca.SX.sym("a", n)
    lin = ca.Function("lin", [x, a], [ca.jacobian(phi(x, a), x), ca.jacobian(phi(x, a), a)])
    # the linearisation: at rest in the loop's estimator_pose (link and motor angles; default hanging)
    pose = np.zeros(n) if loop.estimator_pose is None else np.asarray(loop.estimator_pose, dtype=float)
    x_lin = np.zeros(nxe)
    x_lin[:n], x_lin[2 * n:3 * n] = pose, pose
    A, Ba = (np.array(m, dtype=float) for m in lin(x_lin, np.zeros(n)))
    measured = tuple(range(n)) + tuple(range(2 * n, 3 * n))
    if loop.velocity == "measured":
        measured += tuple(range(n, 2 * n)) + tuple(range(3 * n, 4 * n))
    C = np.zeros((len(measured), nxe))
    C[np.arange(len(measured)), measured] = 1.0
    angle_var = [loop.lsb("link") ** 2 / 12 + loop.noise ** 2] * n + [loop.lsb("motor") ** 2 / 12 + loop.noise ** 2] * n
    var = np.array(angle_var + [0.0] * (len(measured) - 2 * n))
    R = np.diag(np.maximum(var, NOISE_FLOOR ** 2))
    # a disturbance torque on every link and motor: the motor side enters like the input, the link
    # side through the same period's response to a torque on the links (the input matrix of the link
    # rows, by the symmetry of the spring)
    G = np.hstack([Ba[:4 * n], _link_input(no_coulomb, T, substeps, pose)])
    Q = np.zeros((nxe, nxe))
    Q[:4 * n, :4 * n] = torque_noise ** 2 * T * G @ G.T + 1e-18 * np.eye(4 * n)

    motor_walk = 0.0
    if rate and rate_sides == 1:
        # the motor side's random walks: the intensity the "constant" model gives them at this bandwidth,
        # times motor_disturbance_scale, so that the scale means on both models what it means on one
        constant = dataclasses.replace(loop, disturbance_model="constant", motor_disturbance_scale=1.0)
        motor_walk = _design(arm, constant, torque_noise, max_rate, max_coast).disturbance_noise \
            * loop.motor_disturbance_scale

    @functools.lru_cache(maxsize=None)  # the bisection asks for some intensities twice (solvable, then tau)
    def kalman(q_d):
        # SciPy's ordered QZ step can fail on an ill-conditioned pencil at an unlucky q_d; an intensity
        # 0.1 % off is as good a design, and the pencil differs enough to reorder
        Qd = Q.copy()
        side = np.repeat([1.0, loop.motor_disturbance_scale], n)  # link-side, then motor-side disturbances
        if rate and rate_sides == 1:  # the link side's rates and the motor side's random walks
            Qd[6 * n:, 6 * n:] = q_d * T * np.eye(n)
            Qd[4 * n:5 * n, 4 * n:5 * n] = 1e-18 * np.eye(n)
            Qd[5 * n:6 * n, 5 * n:6 * n] = motor_walk * T * np.eye(n)
        elif rate:  # the intensity drives the rates; the disturbances themselves only by their rates
            Qd[6 * n:, 6 * n:] = q_d * T * np.diag(side)
            Qd[4 * n:6 * n, 4 * n:6 * n] = 1e-18 * np.eye(2 * n)
        elif disturbance:
            Qd[4 * n:, 4 * n:] = q_d * T * np.diag(side)
        P = None
        for attempt in range(3):
            try:
                P = solve_discrete_are(A.T, C.T, Qd * 1.001 ** attempt, R)
                break
            except (ValueError, np.linalg.LinAlgError):
                pass
        if P is None:  # a pencil SciPy cannot reorder: the same equation by structured doubling
            P = _dare_doubling(A.T, C.T, Qd, R)
        L = P @ C.T @ np.linalg.inv(C @ P @ C.T + R)
        poles = np.linalg.eigvals((np.eye(nxe) - L @ C) @ A)
        if not (np.all(np.isfinite(L)) and np.max(np.abs(poles)) < 1.0):
            raise np.linalg.LinAlgError(f"no stable estimator at the disturbance intensity {q_d:.3g}")
        return L, poles

    q_d = 0.0
    if disturbance:
        # with link_ramp the motor side's intensity is set apart (motor_walk): the bisection sets the link side's
        q_d = _bandwidth_noise(kalman, A, C, n, T, loop.disturbance_bandwidth,
                               "link" if rate and rate_sides == 1 else "both")
    L, poles = kalman(q_d)
    sides = (math.nan, math.nan)
    if disturbance:
        horizon = 20.0 / (2 * math.pi * loop.disturbance_bandwidth)
        sides = tuple(disturbance_time_constant(L, A, C, n, T, horizon, side) for side in ("link", "motor"))
    floor = np.array([max(4 * loop.lsb("link"), 6 * loop.noise, 1e-9)] * n
                     + [max(4 * loop.lsb("motor"), 6 * loop.noise, 1e-9)] * n
                     + [max(4 * loop.lsb("link") * loop.rate, 1e-6)] * (len(measured) - 2 * n))
    jump = np.array([max_rate * T] * (2 * n) + [max_rate] * (len(measured) - 2 * n))
    zone = loop.measurement_deadzone
    deadzone = (tuple([zone * loop.lsb("link")] * n + [zone * loop.lsb("motor")] * n + [0.0] * (len(measured) - 2 * n))
                if zone else ())
    for array in (L, poles, floor, jump):
        array.setflags(write=False)
    return Estimator(loop=loop, n=n, substeps=substeps, gain=L, measured=measured, max_jump=jump,
                     jump_floor=floor, max_coast=max(1, round(max_coast * loop.rate)), torque_noise=torque_noise,
                     poles=poles, disturbance=disturbance, disturbance_noise=q_d, disturbance_rate=rate,
                     rate_sides=rate_sides, motor_noise=motor_walk,
                     side_time_constants=sides, deadzone=deadzone)


def _dare_doubling(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, steps: int = 200) -> np.ndarray:
    """``X = a^T X a - a^T X b (r + b^T X b)^-1 b^T X a + q`` by the structure-preserving doubling algorithm.

    The form ``X = a^T X (I + G X)^-1 a + q`` with ``G = b r^-1 b^T``: ``A_{k+1} = A_k W^-1 A_k``,
    ``G_{k+1} = G_k + A_k W^-1 G_k A_k^T``, ``H_{k+1} = H_k + A_k^T H_k W^-1 A_k`` with ``W = I + G_k H_k``,
    ``H_0 = q``; ``H_k`` converges quadratically to ``X`` for a stabilisable, detectable pair.
    """
    size = a.shape[0]
    Ak, Gk, Hk = a.copy(), b @ np.linalg.solve(r, b.T), q.copy()
    eye = np.eye(size)
    for _ in range(steps):
        W = eye + Gk @ Hk
        WA = np.linalg.solve(W, Ak)
        WG = np.linalg.solve(W, Gk)
        H_next = Hk + Ak.T @ Hk @ WA
        Gk = Gk + Ak @ WG @ Ak.T
        Ak = Ak @ WA
        done = np.linalg.norm(H_next - Hk) <= 1e-14 * np.linalg.norm(H_next)
        Hk = 0.5 * (H_next + H_next.T)
        if done:
            break
    return Hk


def disturbance_time_constant(L: np.ndarray, A: np.ndarray, C: np.ndarray, n: int, T: float,
                              horizon: float, sides: str = "both") -> float:
    """Time (s) after which the estimate of a unit step in any one disturbance torque stays within ``1/e`` of it.

    ``sides``: ``"both"``, or only the ``"link"`` or ``"motor"`` side's disturbances.

    The estimation error of the linearised estimator evolves as ``e_{k+1} = (I - L C) A e_k``; a step of
    disturbance ``i`` not yet seen is the error ``e_0`` with 1 in that state. ``inf`` when some step is
    not followed within ``horizon`` s.
    """
    nxe = A.shape[0]
    F = (np.eye(nxe) - L @ C) @ A
    lam, V = np.linalg.eig(F)
    steps = max(2, math.ceil(horizon / T))
    # lam^k by running products: numpy's complex power is a slow path, and k <= steps keeps the rounding
    # within about steps * eps of it
    powers = np.empty((steps + 1, nxe), dtype=complex)  # (steps+1, nxe)
    powers[0] = 1.0
    np.cumprod(np.broadcast_to(lam, (steps, nxe)), axis=0, out=powers[1:])
    Vinv = np.linalg.inv(V)
    worst = 0
    first, last = {"both": (4 * n, 6 * n), "link": (4 * n, 5 * n), "motor": (5 * n, 6 * n)}[sides]
    for i in range(first, last):  # the disturbances (not their rates, when the estimate carries them)
        coef = Vinv[:, i]
        err = np.real((powers * coef[None, :]) @ V[i, :])  # the error in disturbance i itself
        above = np.nonzero(np.abs(err) > math.exp(-1))[0]
        last = int(above[-1]) + 1 if above.size else 0
        if last > steps - 1:
            return math.inf
        worst = max(worst, last)
    return worst * T


def _bandwidth_noise(kalman, A, C, n: int, T: float, bandwidth: float, sides: str = "both") -> float:
    """The random-walk intensity ``q_d`` whose Kalman gain follows a disturbance step with ``1 / (2 pi bandwidth)`` s.

    The time constant (:func:`disturbance_time_constant`) falls as ``q_d`` grows; bisection on
    ``log10 q_d`` over [-10, 14]. A bandwidth beyond what the largest intensity reaches gets that one
    (the encoders bound how fast a disturbance can be told from noise).
    """
    target = 1.0 / (2 * math.pi * bandwidth)
    horizon = 20 * target

    def tau(log_q):
        return disturbance_time_constant(kalman(10.0 ** log_q)[0], A, C, n, T, horizon, sides)

    def solvable(log_q):
        try:
            kalman(10.0 ** log_q)
        except np.linalg.LinAlgError:
            return False
        return True

    # an intensity too large for the encoders' noise makes the Riccati equation too ill-conditioned to solve
    # (exact channels, a rigid mode): the upper end is the largest intensity with a stable solution
    lo, hi = -10.0, 14.0
    while not solvable(hi):
        hi -= 1.0
        if hi <= lo:
            raise np.linalg.LinAlgError("no disturbance intensity gives a stable estimator")
    if tau(hi) >= target:
        return 10.0 ** hi
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if not solvable(mid) or tau(mid) <= target:
            hi = mid
        else:
            lo = mid
        if hi - lo < 0.02:
            break
    return 10.0 ** hi


def _link_input(arm: Arm, T: float, substeps: int, pose=None) -> np.ndarray:
    """Response of one period to a torque on the links (at rest in ``pose``, default hanging), 4n x n."""
    n = arm.n
    plant = plant_function(arm)
    theta = ca.DM.ones(len(UNCERTAIN) * n)
    x, w = ca.SX.sym("x", 4 * n), ca.SX.sym("w", n)
    pose = np.zeros(n) if pose is None else np.asarray(pose, dtype=float)
    inv_mass = _inv_mass(arm, pose)

    def f(z):
        dz = plant(z, ca.DM.zeros(n), theta)
        # a link torque w adds D^-1 w to the link acceleration: at rest D = D(0), taken from the plant
        return dz + ca.vertcat(ca.DM.zeros(n), ca.mtimes(inv_mass, w), ca.DM.zeros(2 * n))

    z = _rk4(f, x, T / substeps, substeps)
    jac = ca.Function("jw", [x, w], [ca.jacobian(z, w)])
    x0 = np.concatenate([pose, np.zeros(n), pose, np.zeros(n)])
    return np.array(jac(x0, np.zeros(n)), dtype=float)


def _inv_mass(arm: Arm, pose) -> ca.DM:
    from fjm_codegen.model.planar import derive

    model = derive(arm)
    D = ca.Function("D", [model.q], [model.D])(ca.DM(pose))
    return ca.DM(np.linalg.inv(np.array(D, dtype=float)))


def error_radius(est: Estimator, arm: Arm, poses) -> np.ndarray:
    """Spectral radius of the estimator's error dynamics ``(I - L C) A(pose)`` at rest in each of ``poses``.

    ``A(pose)`` is the linearisation of the controller's ``Phi`` at the arm at rest with link and motor angles
    ``pose`` (rows of n link angles). Below 1 the fixed gain ``L`` is a stable estimator there; the nearer to 1,
    the slower its slowest error mode (and so the disturbance estimate) at that pose.
    """
    n = arm.n
    phi = est.predictor(arm)
    x, a = ca.SX.sym("x", est.nxe), ca.SX.sym("a", n)
    jac = ca.Function("error_jacobian", [x, a], [ca.jacobian(phi(x, a), x)])
    C = np.zeros((est.ny, est.nxe))
    C[np.arange(est.ny), est.measured] = 1.0
    F = np.eye(est.nxe) - est.gain @ C
    out = []
    for pose in np.atleast_2d(np.asarray(poses, dtype=float)):
        x0 = np.zeros(est.nxe)
        x0[:n], x0[2 * n:3 * n] = pose, pose
        A = np.array(jac(x0, np.zeros(n)), dtype=float)
        out.append(float(np.max(np.abs(np.linalg.eigvals(F @ A)))))
    return np.array(out)


def choose_pose(arm: Arm, loop: LoopModel, path, candidates: int = 8) -> tuple[tuple[float, ...], float]:
    """The ``estimator_pose`` for a task whose link angles run through ``path`` (rows of n angles).

    Each of ``candidates`` poses spread over the path is a design; each is judged by its worst
    :func:`error_radius` over 24 poses of the path. The design with the smallest worst radius among those
    that are also stable at the hanging pose (where the runs start; any design if none is) is returned,
    with that radius.
    """
    import dataclasses

    path = np.atleast_2d(np.asarray(path, dtype=float))
    judged = path[np.linspace(0, len(path) - 1, min(len(path), 24)).astype(int)]
    picks = path[np.linspace(0, len(path) - 1, min(len(path), candidates)).astype(int)]
    rest = np.zeros((1, arm.n))
    scored = []
    for pose in picks:
        pose = tuple(float(f"{v:.4g}") for v in np.arctan2(np.sin(pose), np.cos(pose)))  # revolute: within a turn
        try:
            est = design(arm, dataclasses.replace(loop, estimator_pose=pose))
        except np.linalg.LinAlgError:
            continue
        scored.append((float(error_radius(est, arm, rest)[0]) >= 1.0, float(np.max(error_radius(est, arm, judged))),
                       pose))
    if not scored:
        raise np.linalg.LinAlgError("no pose of the path gives a stable estimator")
    _, radius, pose = min(scored)
    return pose, radius
