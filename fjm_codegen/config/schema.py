"""TOML configuration to validated, immutable objects.

Every error raised here is a :class:`ConfigError` whose message starts with the
dotted path of the offending field (``arm.mass[1]``, ``task.ellipse.x_d``), so
that the CLI can print one line that names it.
"""

from __future__ import annotations

import difflib
import math
import re
import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path

from fjm_codegen.config.expressions import Expression, ExpressionError, parse
from fjm_codegen.config.uncertainty import Uncertainty, UncertaintyError, parse_uncertainty
from fjm_codegen.config.urdf import Chain, UrdfError, read_chain


class ConfigError(ValueError):
    """A config that cannot be accepted; ``str()`` names the field."""

    def __init__(self, where: str, message: str):
        super().__init__(f"{where}: {message}")
        self.where = where


TASK_KINDS = ("joint_angle", "joint_velocity", "end_effector", "raw")
PINV_METHODS = ("svd", "damped")
FAST_LAWS = ("paper", "corrected")  # "corrected": slow-manifold correction, see law.py
#: Groups a task may declare in ``runtime = [...]`` and the ``p[]`` slots of each, in layout order.
RUNTIME_GROUPS = {
    "gains": ("k_slow", "C1_slow", "k_fast", "C1_fast"),
    "payload": ("payload_mass", "payload_com", "payload_inertia"),
}
_INPUT_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,31}$")
_NAME = re.compile(r"^[a-z][a-z0-9_]{0,31}$")
#: Optional per-link friction and damping keys of ``[arm]`` (all default to 0).
FRICTION_KEYS = ("motor_viscous", "motor_coulomb", "joint_damping")


@dataclass(frozen=True)
class Arm:
    """A planar serial arm with elastic joints (SI units, per-link tuples)."""

    mass: tuple[float, ...]
    length: tuple[float, ...]
    com: tuple[float, ...]
    inertia: tuple[float, ...]
    motor_inertia: tuple[float, ...]
    stiffness: tuple[float, ...]
    gravity: float = 9.81
    #: Per-joint torque limits, N m: always a tuple of n floats. A single
    #: number given here (or in the config) is broadcast to every joint.
    torque_limit: tuple[float, ...] = 1000.0
    #: Motor viscous friction, N m s/rad (per link; acts on the motor rate).
    motor_viscous: tuple[float, ...] = ()
    #: Motor Coulomb friction, N m (per link): ``motor_coulomb * tanh(dq_motor / coulomb_smoothing)``.
    motor_coulomb: tuple[float, ...] = ()
    #: Joint damping, N m s/rad (per link; acts on ``dq_motor - dq_link``).
    joint_damping: tuple[float, ...] = ()
    #: Rate (rad/s) that smooths the sign of the Coulomb friction.
    coulomb_smoothing: float = 1e-3
    #: A URDF arm (``[arm] urdf = ...``): its chain from the root to the tip frame, else None (planar).
    #: For a URDF arm ``mass`` holds each joint's carried mass, ``length`` the distances between joints
    #: (:meth:`~fjm_codegen.config.urdf.Chain.lengths`), ``com`` and ``inertia`` the distance of each
    #: centre of mass from its joint and a third of the inertia's trace: summaries, not the model.
    chain: Chain | None = None
    #: Gravity of a URDF arm as a vector in the root frame, m/s^2 (``gravity`` is then its norm).
    gravity_vector: tuple[float, float, float] | None = None
    #: The URDF file's name as the config gives it (``chain`` holds what it says).
    urdf: str | None = None
    #: The URDF file resolved (for the reference library that reads it again).
    urdf_path: str | None = field(default=None, compare=False, repr=False)

    def __post_init__(self):
        for key in FRICTION_KEYS:  # absent: no friction (zeros)
            values = tuple(float(v) for v in getattr(self, key)) or (0.0,) * len(self.mass)
            if len(values) != len(self.mass):
                raise ValueError(f"{key} has {len(values)} values for {len(self.mass)} links")
            object.__setattr__(self, key, values)
        object.__setattr__(self, "coulomb_smoothing", float(self.coulomb_smoothing))
        limit = self.torque_limit
        if isinstance(limit, (int, float)):
            limit = (float(limit),) * len(self.mass)
        limit = tuple(float(v) for v in limit)
        if len(limit) != len(self.mass):
            raise ValueError(f"torque_limit has {len(limit)} values for {len(self.mass)} links")
        object.__setattr__(self, "torque_limit", limit)

    @property
    def n(self) -> int:
        return len(self.mass)

    @property
    def spatial(self) -> bool:
        """Whether the arm is described by a URDF (a spatial chain) rather than planar links."""
        return self.chain is not None

    @property
    def has_friction(self) -> bool:
        """Whether any friction or damping coefficient is nonzero."""
        return any(v != 0 for key in FRICTION_KEYS for v in getattr(self, key))

    @property
    def max_torque_limit(self) -> float:
        """The largest per-joint limit: no ``|u_i|`` exceeds it."""
        return max(self.torque_limit)


@dataclass(frozen=True)
class Gains:
    """Gains of one subsystem: constraint gain ``k`` and violation gain ``C1`` (< 0)."""

    k: float
    C1: float


@dataclass(frozen=True)
class PinvOptions:
    """How the pseudo-inverse of A M^-1 B is formed.

    ``svd``: Moore-Penrose, singular values <= ``rcond * sigma_max`` dropped
    (the semantics of ``numpy.linalg.pinv(a, rcond)``). ``damped``: damped
    least squares ``P = Phi^T (Phi Phi^T + damping^2 I)^-1``.
    """

    method: str = "svd"
    rcond: float = 1e-10
    damping: float = 1e-2
    sweeps: int = 0  # Jacobi sweeps; 0 picks a default from the matrix size
    #: ``svd`` only: damping near a singularity (0: none). A singular value ``sigma < singular_band * sigma_max``
    #: is inverted as ``sigma / (sigma^2 + lambda^2)`` with ``lambda = singular_damping * sigma_max *
    #: (1 - (sigma / (singular_band * sigma_max))^2)``, which vanishes with its slope at the band's edge.
    singular_damping: float = 0.0
    singular_band: float = 0.0


@dataclass(frozen=True)
class Task:
    """A servo constraint (eq. 23) with its slow and fast gains.

    Which expression fields are set depends on ``kind``:
    ``joint_angle`` uses ``q_d``; ``joint_velocity`` uses ``dq_d``;
    ``end_effector`` uses ``x_d`` and ``y_d`` (and on a URDF arm optionally
    ``z_d``, and ``tool_axis`` with ``axis_d``); ``raw`` uses ``A`` and ``c``.
    ``S`` (optional, any kind) is the null-space torque of eq. (29).
    """

    name: str
    kind: str
    slow: Gains
    fast: Gains
    q_d: tuple[Expression, ...] = ()
    dq_d: tuple[Expression, ...] = ()
    x_d: Expression | None = None
    y_d: Expression | None = None
    #: URDF arms: the tip's height in the root frame; without it the task constrains x and y only.
    z_d: Expression | None = None
    #: URDF arms: a unit vector in the tip frame whose direction in the root frame follows ``axis_d``.
    tool_axis: tuple[float, float, float] | None = None
    axis_d: tuple[Expression, ...] = ()
    A: tuple[tuple[Expression, ...], ...] = ()
    c: tuple[Expression, ...] = ()
    S: tuple[Expression, ...] = ()
    fast_law: str = "paper"
    #: Names of the run-time reference signals (``inputs = [...]``): each ``s`` reaches
    #: the controller as ``r[] = [..., s, s', s'', ...]`` (:func:`reference_layout`).
    inputs: tuple[str, ...] = ()
    #: Run-time parameters (``runtime = [...]``), a subset of :data:`RUNTIME_GROUPS` in that order.
    runtime: tuple[str, ...] = ()
    #: ``approach_speed = V`` (end_effector: m/s, joint_angle: rad/s): the feedback ``k e`` of the servo
    #: constraint becomes ``k e / sqrt(1 + (k |e| / V)^2)``, bounded by V far from the path; None: eq. (58)/(48).
    approach_speed: float | None = None
    #: ``approach_acceleration = a`` (m/s^2, rad/s^2): the violation's feedback ``C1 z`` of the slow law becomes
    #: ``C1 z / sqrt(1 + (|C1 z| / a)^2)``; None: eq. (43) as published.
    approach_acceleration: float | None = None

    @property
    def n_r(self) -> int:
        """Length of the controller's ``r[]`` (three slots per input)."""
        return 3 * len(self.inputs)

    @property
    def n_p(self) -> int:
        """Length of the controller's ``p[]``."""
        return sum(len(RUNTIME_GROUPS[g]) for g in self.runtime)

    def reference_layout(self) -> tuple[str, ...]:
        """Slot names of ``r[]``: ``s``, ``s_dot``, ``s_ddot`` input by input."""
        return tuple(f"{s}{suffix}" for s in self.inputs for suffix in ("", "_dot", "_ddot"))

    def parameter_layout(self) -> tuple[str, ...]:
        """Slot names of ``p[]``: the gains, then the payload, as declared."""
        return tuple(name for g in self.runtime for name in RUNTIME_GROUPS[g])

    def parameter_values(self, payload=None) -> tuple[float, ...]:
        """``p[]`` of the configured gains and ``payload`` (mass, centre, inertia; none by default), as laid out."""
        values = {"k_slow": self.slow.k, "C1_slow": self.slow.C1, "k_fast": self.fast.k, "C1_fast": self.fast.C1}
        values.update(zip(RUNTIME_GROUPS["payload"], (0.0, 0.0, 0.0) if payload is None else payload))
        return tuple(float(values[name]) for name in self.parameter_layout())

    @property
    def position_d(self) -> tuple[Expression, ...]:
        """The desired tip coordinates of an end-effector task: ``(x_d, y_d)`` or ``(x_d, y_d, z_d)``."""
        return tuple(e for e in (self.x_d, self.y_d, self.z_d) if e is not None)

    @property
    def m(self) -> int:
        """Number of constraint rows."""
        if self.kind == "end_effector":
            return len(self.position_d) + (3 if self.tool_axis is not None else 0)
        if self.kind == "raw":
            return len(self.c)
        return len(self.q_d or self.dq_d)


VELOCITY_MODES = ("measured", "estimated")

#: ``[loop.NAME] disturbance``: ``"estimated"`` augments the stateful controller's estimator with lumped
#: random-walk disturbance torques (one link-side, one motor-side per joint) that the law compensates;
#: ``"none"`` is the controller without them.
DISTURBANCE_MODES = ("estimated", "none")

#: ``[loop.NAME] disturbance_model``: how the estimator models each disturbance torque between samples.
#: ``"constant"``: a random walk (its rate is zero to the controller); ``"ramp"``: an integrated random walk
#: (the estimate also carries the disturbance's rate, so a disturbance that changes steadily, as model error
#: along a trajectory does, is followed without a lag); ``"link_ramp"``: the link side's disturbances ramps,
#: the motor side's random walks (model error and payload act on the links and change smoothly along the
#: path; unknown motor friction steps where a motor turns round).
DISTURBANCE_MODELS = ("constant", "ramp", "link_ramp")

#: ``[loop.NAME] friction``: ``"adapted"`` steps the stateful controller's motor-side disturbance estimate by a
#: Coulomb friction where a motor's rate changes sign (the disturbance's random walk follows such a step only with a
#: lag), the friction fitted online to the estimate's own steps at each turn; ``"none"`` leaves the random walk
#: alone. Needs ``disturbance = "estimated"``.
FRICTION_MODES = ("adapted", "none")

#: ``[loop.NAME] inertial``: ``"adapted"`` carries the stateful controller's link-side disturbance estimate along the
#: regressor of the link dynamics in their base parameters (mass, first moment and inertia of each link, as
#: identification groups them), ``d_link = Y(q, q', q'') theta``: the estimate steps by the regressor's change
#: times ``theta`` at each sample, and ``theta`` (the model's error in the base parameters) is fitted online to the
#: estimate. A wrong mass or inertia then shows up as a disturbance that follows the path without the random walk's
#: lag. ``"none"`` (the default) leaves the random walk alone. Needs ``disturbance = "estimated"`` and a planar arm.
INERTIAL_MODES = ("adapted", "none")

#: Default ``[loop.NAME] inertial_window`` (s): the high-pass time constant of the online fit and the time constant
#: of its gain (the fit moves ``1/e`` of the way to the estimate's least-squares parameters in about this long
#: when the path excites them all).
INERTIAL_WINDOW = 1.0

#: Defaults of ``[loop.NAME] friction_speed`` (rad/s: the motor rate over which the Coulomb regressor goes from
#: -1 to 1) and ``friction_window`` (s: the high-pass time constant of the online fit).
FRICTION_SPEED = 0.01
FRICTION_WINDOW = 0.05


#: ``[loop.NAME] measurement_deadzone`` takes values (encoder steps) in ``[0, MEASUREMENT_DEADZONE_MAX)``: the true
#: angle of a rounded reading lies within half a step of it, so a larger dead zone would discard residuals the
#: reading does tell.
MEASUREMENT_DEADZONE_MAX = 0.5


def friction_window_range(rate: float) -> tuple[float, float]:
    """The ``friction_window`` values (s) a loop at ``rate`` Hz takes: from two periods to 10 s."""
    return 2.0 / rate, 10.0

#: ``[loop.NAME] predictor``: how the stateful controller's predictor integrates the plant over a period.
#: ``"rk4"`` evaluates the whole plant at each of RK4's four stages; ``"frozen"`` evaluates the rigid-body
#: terms (mass matrix, its factor, Coriolis and gravity) once, at the start of each RK4 step, and the elastic
#: joints, motors and friction at every stage: about a quarter of the cost for a many-joint arm.
PREDICTORS = ("rk4", "frozen")

#: Default ``[loop.NAME] disturbance_bandwidth`` (Hz): the rate of the slowest pole of the estimator's
#: error dynamics once the disturbance states are added (see :mod:`fjm_codegen.law.estimator`).
DISTURBANCE_BANDWIDTH = 10.0

#: Default ``[loop.NAME] process_noise`` (N m): the standard deviation of the white torque on every link and
#: motor that the estimator's gain is designed for (see :mod:`fjm_codegen.law.estimator`).
PROCESS_NOISE = 1.0


@dataclass(frozen=True)
class LoopModel:
    """How the controller meets the arm: a ``[loop.NAME]`` table.

    Attributes
    ----------
    name : str
    rate : float
        Control rate, Hz.
    delay : int
        Computation delay in samples (0, 1 or 2): the torque computed from the
        sample at ``t_k`` acts from ``t_k + delay / rate``.
    link_encoder_bits, motor_encoder_bits : int or None
        Encoder resolution: an angle is measured as ``round(angle / LSB) * LSB``
        with ``LSB = 2 pi / 2^bits``; ``None`` is exact.
    velocity : {"measured", "estimated"}
        ``measured``: the controller is given the exact rates; ``estimated``:
        only angles are measured.
    noise : float
        Standard deviation (rad) of white noise added to every measured angle.
    torque_resolution, torque_rate_limit : float or None
        Torque quantum (N m) and slew-rate limit (N m/s) of the drives.
    seed : int
        Seed of the noise (runs are deterministic).
    max_rate : float
        For the stateful controller: the fastest an angle can move (rad/s); a
        measurement that moved further since the last one used is rejected.
    max_coast : float
        For the stateful controller: the longest it coasts on its prediction
        without a usable measurement before it returns zero torque (s).
    disturbance : {"estimated", "none"}
        For the stateful controller: ``estimated`` (the default) estimates a
        link-side and a motor-side disturbance torque per joint as random
        walks and compensates them in the law (integral action against model
        error, friction and payload); ``none`` does not.
    disturbance_bandwidth : float
        Bandwidth of the disturbance estimate (Hz): the random-walk intensity
        of the disturbance states is chosen so that the slowest pole of the
        estimator's error dynamics lies at ``2 pi disturbance_bandwidth`` rad/s.
        Higher follows a changing disturbance faster, at the price of more
        measurement noise in the torque.
    predictor : {"rk4", "frozen"}
        How the stateful controller's predictor integrates the plant over a
        period (:data:`PREDICTORS`): the whole plant at each RK4 stage, or the
        rigid-body terms frozen at the start of each RK4 step.
    process_noise : float
        For the stateful controller: the standard deviation (N m) of the white
        torque on every link and motor, standing for model error, that the
        estimator's Kalman gain is designed for. Larger trusts the encoders
        more than the model's prediction (a faster state estimate, which also
        follows a torque that reaches the arm a sample early or late); smaller
        filters more of the encoders' noise and quantisation.
    motor_disturbance_scale : float
        For the stateful controller with disturbance estimation: the motor-side
        disturbances' random-walk intensity relative to the link side's. 1 (the
        default) models both alike; above 1 the motor-side estimate (unknown
        motor friction, drive torque error) is faster than the link side's,
        whose estimate carries most of the encoders' noise. The bandwidth
        stays that of the slowest disturbance estimate.
    friction : {"adapted", "none"}
        For the stateful controller with disturbance estimation (:data:`FRICTION_MODES`): ``adapted`` steps
        the motor-side disturbance estimate by ``f_c`` times the change of ``sigma(q_m')`` (unknown Coulomb
        friction followed where a motor turns round, not after it), ``f_c`` fitted online to the estimate's
        steps; ``none`` (the default) does not.
    friction_speed : float
        Motor rate (rad/s) at which the Coulomb regressor ``sigma`` (``q_m' / friction_speed`` clipped to
        [-1, 1]) reaches 1.
    friction_window : float
        High-pass time constant (s) of the online fit: the estimate and ``sigma`` are compared over about
        this long around each turn of a motor.
    measurement_deadzone : float
        For the stateful controller: a dead zone on each encoder's residual, in steps of that encoder
        (0, the default, to :data:`MEASUREMENT_DEADZONE_MAX`, exclusive). A residual within it corrects
        nothing, a larger one corrects by what lies beyond it: the reading of a rounding encoder tells the
        angle to within half a step, and the estimate then stops chasing the steps while a joint moves slowly.
        Channels without quantisation (exact encoders, measured rates) have none.
    """

    name: str
    rate: float
    delay: int = 0
    link_encoder_bits: int | None = None
    motor_encoder_bits: int | None = None
    velocity: str = "measured"
    noise: float = 0.0
    torque_resolution: float | None = None
    torque_rate_limit: float | None = None
    seed: int = 0
    max_rate: float = 100.0
    max_coast: float = 0.01
    disturbance: str = "estimated"
    disturbance_bandwidth: float = DISTURBANCE_BANDWIDTH
    predictor: str = "rk4"
    disturbance_model: str = "constant"
    estimator_pose: tuple[float, ...] | None = None
    process_noise: float = PROCESS_NOISE
    motor_disturbance_scale: float = 1.0
    friction: str = "none"
    friction_speed: float = FRICTION_SPEED
    friction_window: float = FRICTION_WINDOW
    measurement_deadzone: float = 0.0
    inertial: str = "none"
    inertial_window: float = INERTIAL_WINDOW

    def lsb(self, side: str) -> float:
        """Encoder quantum (rad) of ``side`` (``"link"`` or ``"motor"``); 0 when exact."""
        bits = self.link_encoder_bits if side == "link" else self.motor_encoder_bits
        return 0.0 if bits is None else 2.0 * math.pi / 2.0 ** bits

    @property
    def ideal(self) -> bool:
        """Exact full-state measurement, no delay, no torque effects."""
        return (self.delay == 0 and self.link_encoder_bits is None and self.motor_encoder_bits is None
                and self.velocity == "measured" and self.noise == 0 and self.torque_resolution is None
                and self.torque_rate_limit is None)

    def describe(self) -> str:
        """One line: rate, delay, encoders, velocity source, noise, torque effects."""
        enc = lambda b: "exact" if b is None else f"{b}-bit"  # noqa: E731
        parts = [f"{self.rate:g} Hz", f"delay {self.delay}", f"link {enc(self.link_encoder_bits)}",
                 f"motor {enc(self.motor_encoder_bits)}", f"velocity {self.velocity}"]
        if self.noise:
            parts.append(f"noise {self.noise:g} rad")
        if self.torque_resolution:
            parts.append(f"torque resolution {self.torque_resolution:g} N m")
        if self.torque_rate_limit:
            parts.append(f"torque rate limit {self.torque_rate_limit:g} N m/s")
        return ", ".join(parts)

    def describe_disturbance(self) -> str:
        """One line on the stateful controller's disturbance estimation."""
        zone = f", encoder dead zone {self.measurement_deadzone:g} steps" if self.measurement_deadzone else ""
        if self.disturbance == "none":
            return "disturbance estimation off" + zone
        text = f"disturbance estimated, bandwidth {self.disturbance_bandwidth:g} Hz"
        if self.disturbance_model != "constant":
            text += {"ramp": ", as ramps", "link_ramp": ", the link side's as ramps"}[self.disturbance_model]
        if self.motor_disturbance_scale != 1.0:
            text += f", motor side x{self.motor_disturbance_scale:g}"
        if self.friction == "adapted":
            text += f", Coulomb friction adapted ({self.friction_speed:g} rad/s, {self.friction_window:g} s)"
        if self.inertial == "adapted":
            text += f", link inertial parameters adapted ({self.inertial_window:g} s)"
        text += zone
        return text if self.process_noise == PROCESS_NOISE else f"{text}, process noise {self.process_noise:g} N m"


#: Defaults of the optional ``[excite]`` table: joint angle limit (rad, from the
#: hanging pose), joint rate limit (rad/s) and the fraction of ``arm.torque_limit``
#: the excitation may use (the rest is left to the controller that tracks it).
EXCITE_ANGLE_LIMIT = 1.5
EXCITE_RATE_LIMIT = 3.0
EXCITE_TORQUE_FRACTION = 0.5


@dataclass(frozen=True)
class ExciteLimits:
    """Limits of an excitation trajectory (``[excite]``), one value per joint.

    ``torque_limit`` bounds the rigid-body torque ``M q'' + C q' + G + F(q')``
    of the nominal model along the trajectory.
    """

    angle_limit: tuple[float, ...]
    rate_limit: tuple[float, ...]
    torque_limit: tuple[float, ...]


@dataclass(frozen=True)
class Config:
    arm: Arm
    tasks: dict[str, Task]
    pinv: PinvOptions = field(default_factory=PinvOptions)
    source: str = "<built-in>"
    loops: dict[str, LoopModel] = field(default_factory=dict)
    #: ``[excite]``: limits of ``fjm-codegen excite`` (defaults when the table is absent).
    excite: ExciteLimits | None = None
    #: ``[uncertainty]``: what the controller does not know (:mod:`fjm_codegen.config.uncertainty`), or None.
    uncertainty: Uncertainty | None = None

    def excite_limits(self) -> ExciteLimits:
        """The ``[excite]`` limits, or the documented defaults."""
        if self.excite is not None:
            return self.excite
        n = self.arm.n
        return ExciteLimits(angle_limit=(EXCITE_ANGLE_LIMIT,) * n, rate_limit=(EXCITE_RATE_LIMIT,) * n,
                            torque_limit=tuple(EXCITE_TORQUE_FRACTION * v for v in self.arm.torque_limit))

    def task(self, name: str) -> Task:
        if name not in self.tasks:
            raise ConfigError("task", _unknown(name, self.tasks, "task"))
        return self.tasks[name]

    def loop(self, name: str) -> LoopModel:
        """The loop model ``[loop.NAME]``; an unknown name is a ConfigError naming ``--loop``."""
        if name not in self.loops:
            known = f"known: {', '.join(sorted(self.loops))}" if self.loops else "the config defines no [loop.NAME]"
            hint = _unknown(name, self.loops, "loop") if self.loops else f"unknown loop '{name}' ({known})"
            raise ConfigError("--loop", hint)
        return self.loops[name]

    def with_gains(self, name: str, slow: Gains | None = None, fast: Gains | None = None) -> "Config":
        """A copy with the gains of task ``name`` replaced."""
        task = self.task(name)
        new = replace(task, slow=slow or task.slow, fast=fast or task.fast)
        return replace(self, tasks={**self.tasks, name: new})


# ---------------------------------------------------------------- loading


def preset_path(name: str = "paper") -> Path:
    """Path of a built-in preset (works from a checkout and from a wheel)."""
    return Path(str(resources.files("fjm_codegen.config.presets").joinpath(f"{name}.toml")))


def load(path: str | Path | None = None) -> Config:
    """Load and validate a config file; ``None`` loads the built-in paper preset."""
    path = Path(path) if path is not None else preset_path("paper")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(str(path), "config file does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(str(path), f"cannot read config file ({exc.__class__.__name__})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"not valid TOML: {exc}") from None
    return from_dict(data, source=path.name, base=path.parent)


def from_dict(data: dict, source: str = "<dict>", base: str | Path | None = None) -> Config:
    """Validate a parsed config; ``base`` is the directory a URDF path is relative to (default: the current one)."""
    _check_keys(data, {"arm", "task", "pinv", "loop", "excite", "uncertainty"}, "")
    arm = _arm(_table(data, "arm", ""), Path(base) if base is not None else Path("."))
    pinv = _pinv(data.get("pinv", {}))
    tasks_table = _table(data, "task", "")
    if not tasks_table:
        raise ConfigError("task", "at least one [task.NAME] table is required")
    tasks = {}
    for name, table in tasks_table.items():
        where = f"task.{name}"
        if not _NAME.match(name):
            raise ConfigError(where, "task names must be lower-case C identifiers (a-z, 0-9, _)")
        if not isinstance(table, dict):
            raise ConfigError(where, "must be a table")
        tasks[name] = _task(name, table, arm.n, where, spatial=arm.spatial)
    if pinv.singular_damping:
        for name, task in tasks.items():
            rows = task.m - (1 if task.tool_axis is not None else 0)  # a tool axis's rows lose one (law.md)
            if arm.n > rows >= 3:
                raise ConfigError("pinv.singular_damping", f"acts on tasks of at most 2 rows (their singular "
                                                           f"values are exact); task.{name} has {rows}")
    loops_table = data.get("loop", {})
    if not isinstance(loops_table, dict):
        raise ConfigError("loop", "must be a table of [loop.NAME] tables")
    loops = {}
    for name, table in loops_table.items():
        where = f"loop.{name}"
        if not _NAME.match(name):
            raise ConfigError(where, "loop names must be lower-case identifiers (a-z, 0-9, _)")
        if not isinstance(table, dict):
            raise ConfigError(where, "must be a table")
        loops[name] = _loop(name, table, where, arm.n)
        if loops[name].inertial == "adapted" and arm.spatial:
            raise ConfigError(f"{where}.inertial", '"adapted" needs a planar arm (its regressor is that of the '
                                                   "planar link dynamics); this arm is spatial")
    excite = _excite(data["excite"], arm) if "excite" in data else None

    try:
        uncertainty = parse_uncertainty(data["uncertainty"], arm.n) if "uncertainty" in data else None
    except UncertaintyError as exc:
        raise ConfigError(exc.where, exc.reason) from None
    return Config(arm=arm, tasks=tasks, pinv=pinv, source=source, loops=loops, excite=excite,
                  uncertainty=uncertainty)


def _excite(table, arm: Arm) -> ExciteLimits:
    if not isinstance(table, dict):
        raise ConfigError("excite", "must be a table")
    _check_keys(table, {"angle_limit", "rate_limit", "torque_limit"}, "excite")
    defaults = {"angle_limit": (EXCITE_ANGLE_LIMIT,) * arm.n, "rate_limit": (EXCITE_RATE_LIMIT,) * arm.n,
                "torque_limit": tuple(EXCITE_TORQUE_FRACTION * v for v in arm.torque_limit)}
    units = {"angle_limit": "rad", "rate_limit": "rad/s", "torque_limit": "N m"}
    values = {}
    for key, default in defaults.items():
        where = f"excite.{key}"
        value = table.get(key, list(default))
        if isinstance(value, list):
            if len(value) != arm.n:
                raise ConfigError(where, f"has {len(value)} values but arm.mass has {arm.n} "
                                         "(give one number for every joint, or one per link)")
            got = tuple(_number(v, f"{where}[{i}]") for i, v in enumerate(value))
        else:
            got = (_number(value, where),) * arm.n
        for i, v in enumerate(got):
            if v <= 0:
                raise ConfigError(where if not isinstance(value, list) else f"{where}[{i}]",
                                  f"must be positive ({units[key]}), got {v:g}")
        values[key] = got
    return ExciteLimits(**values)


#: Largest control rate accepted, Hz (a sample every microsecond).
MAX_RATE = 1e6


def _loop(name: str, table: dict, where: str, n_links: int) -> LoopModel:
    _check_keys(table, {"rate", "delay", "link_encoder_bits", "motor_encoder_bits", "velocity", "noise",
                        "torque_resolution", "torque_rate_limit", "seed", "max_rate", "max_coast", "disturbance",
                        "disturbance_bandwidth", "predictor", "disturbance_model", "estimator_pose",
                        "process_noise", "motor_disturbance_scale", "friction", "friction_speed",
                        "friction_window", "measurement_deadzone", "inertial", "inertial_window"}, where)
    if "rate" not in table:
        raise ConfigError(f"{where}.rate", "missing (control rate in Hz)")
    rate = _number(table["rate"], f"{where}.rate")
    if not 0 < rate <= MAX_RATE:
        raise ConfigError(f"{where}.rate", f"must be a positive rate in Hz up to {MAX_RATE:g}, got {rate:g}")

    def integer(key, lo, hi, default):
        value = table.get(key, default)
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}.{key}", f"must be a whole number from {lo} to {hi}, got {value!r}")
        if not lo <= value <= hi:
            raise ConfigError(f"{where}.{key}", f"must be from {lo} to {hi}, got {value}")
        return value

    delay = integer("delay", 0, 2, 0)
    link_bits = integer("link_encoder_bits", 8, 32, None)
    motor_bits = integer("motor_encoder_bits", 8, 32, None)
    seed = integer("seed", 0, 2 ** 31 - 1, 0)
    velocity = table.get("velocity", "measured")
    if velocity not in VELOCITY_MODES:
        raise ConfigError(f"{where}.velocity", _unknown(str(velocity), VELOCITY_MODES, "velocity mode"))
    noise = _number(table.get("noise", 0.0), f"{where}.noise")
    if noise < 0:
        raise ConfigError(f"{where}.noise", f"must be >= 0 (standard deviation, rad), got {noise:g}")
    optional = {}
    for key, unit in (("torque_resolution", "N m"), ("torque_rate_limit", "N m/s")):
        if key in table:
            value = _number(table[key], f"{where}.{key}")
            if value <= 0:
                raise ConfigError(f"{where}.{key}", f"must be positive ({unit}), got {value:g}")
            optional[key] = value
    max_rate = _number(table.get("max_rate", 100.0), f"{where}.max_rate")
    if max_rate <= 0:
        raise ConfigError(f"{where}.max_rate", f"must be positive (rad/s), got {max_rate:g}")
    max_coast = _number(table.get("max_coast", 0.01), f"{where}.max_coast")
    if not 0 < max_coast <= 1.0:
        raise ConfigError(f"{where}.max_coast", f"must lie in (0, 1] s, got {max_coast:g}")
    disturbance = table.get("disturbance", "estimated")
    if not isinstance(disturbance, str) or disturbance not in DISTURBANCE_MODES:
        raise ConfigError(f"{where}.disturbance", f'must be "estimated" or "none", got {disturbance!r}')
    bandwidth = _number(table.get("disturbance_bandwidth", DISTURBANCE_BANDWIDTH), f"{where}.disturbance_bandwidth")
    if not 0 < bandwidth <= rate / 4:
        raise ConfigError(f"{where}.disturbance_bandwidth",
                          f"must be a positive bandwidth in Hz up to a quarter of the rate ({rate / 4:g}), "
                          f"got {bandwidth:g}")
    predictor = table.get("predictor", "rk4")
    if not isinstance(predictor, str) or predictor not in PREDICTORS:
        raise ConfigError(f"{where}.predictor", f'must be "rk4" or "frozen", got {predictor!r}')
    disturbance_model = table.get("disturbance_model", "constant")
    if not isinstance(disturbance_model, str) or disturbance_model not in DISTURBANCE_MODELS:
        raise ConfigError(f"{where}.disturbance_model",
                          f'must be "constant", "ramp" or "link_ramp", got {disturbance_model!r}')
    if "estimator_pose" in table:
        pose = table["estimator_pose"]
        if (not isinstance(pose, list) or len(pose) != n_links
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in pose)):
            raise ConfigError(f"{where}.estimator_pose",
                              f"must be a list of {n_links} finite link angles (rad), got {pose!r}")
        optional["estimator_pose"] = tuple(float(v) for v in pose)
    process_noise = _number(table.get("process_noise", PROCESS_NOISE), f"{where}.process_noise")
    if not 0 < process_noise <= 1e6:
        raise ConfigError(f"{where}.process_noise",
                          f"must be a positive torque (N m, standard deviation) up to 1e6, got {process_noise:g}")
    optional["process_noise"] = process_noise
    scale = _number(table.get("motor_disturbance_scale", 1.0), f"{where}.motor_disturbance_scale")
    if not 1e-6 <= scale <= 1e6:
        raise ConfigError(f"{where}.motor_disturbance_scale",
                          f"must lie in [1e-6, 1e6] (the motor side's intensity over the link side's), got {scale:g}")
    optional["motor_disturbance_scale"] = scale
    optional["friction"] = _fit_mode(table, "friction", disturbance, "it splits the motor-side disturbance estimate",
                                     where)
    speed = _number(table.get("friction_speed", FRICTION_SPEED), f"{where}.friction_speed")
    if not 0 < speed <= 1e3:
        raise ConfigError(f"{where}.friction_speed", f"must be a positive motor rate (rad/s) up to 1e3, got {speed:g}")
    optional["friction_speed"] = speed
    optional["friction_window"] = _fit_window(table, "friction_window", FRICTION_WINDOW, rate, where)
    deadzone = _number(table.get("measurement_deadzone", 0.0), f"{where}.measurement_deadzone")
    if not 0 <= deadzone < MEASUREMENT_DEADZONE_MAX:
        raise ConfigError(f"{where}.measurement_deadzone",
                          f"must lie in [0, {MEASUREMENT_DEADZONE_MAX:g}) encoder steps, got {deadzone:g}")
    if deadzone and link_bits is None and motor_bits is None:
        raise ConfigError(f"{where}.measurement_deadzone",
                          "needs a quantised encoder (link_encoder_bits or motor_encoder_bits): it is in encoder "
                          f"steps, got {deadzone:g} with exact angles")
    optional["measurement_deadzone"] = deadzone
    optional["inertial"] = _fit_mode(table, "inertial", disturbance, "it carries the link-side disturbance estimate",
                                     where)
    optional["inertial_window"] = _fit_window(table, "inertial_window", INERTIAL_WINDOW, rate, where)
    return LoopModel(name=name, rate=rate, delay=delay, link_encoder_bits=link_bits, motor_encoder_bits=motor_bits,
                     velocity=velocity, noise=noise, seed=seed, max_rate=max_rate, max_coast=max_coast,
                     disturbance=disturbance, disturbance_bandwidth=bandwidth, predictor=predictor,
                     disturbance_model=disturbance_model, **optional)


def _fit_mode(table: dict, key: str, disturbance: str, why: str, where: str) -> str:
    """An online fit's ``[loop.NAME]`` mode (``friction``, ``inertial``): "adapted" or "none" (the default);
    "adapted" needs the disturbance estimate, ``why`` says what it does with it."""
    mode = table.get(key, "none")
    if not isinstance(mode, str) or mode not in ("adapted", "none"):
        raise ConfigError(f"{where}.{key}", f'must be "adapted" or "none", got {mode!r}')
    if mode == "adapted" and disturbance != "estimated":
        raise ConfigError(f"{where}.{key}", f'"adapted" needs disturbance = "estimated" ({why})')
    return mode


def _fit_window(table: dict, key: str, default: float, rate: float, where: str) -> float:
    """An online fit's time constant (s, ``friction_window``, ``inertial_window``): two periods to 10 s."""
    window = _number(table.get(key, default), f"{where}.{key}")
    lo, hi = friction_window_range(rate)
    if not lo <= window <= hi:
        raise ConfigError(f"{where}.{key}",
                          f"must be a time constant (s) from two periods ({lo:g} s) to {hi:g} s, got {window:g}")
    return window


# ---------------------------------------------------------------- pieces


def _unknown(key: str, known, what: str) -> str:
    # compare case-insensitively: 'c1' must point to 'C1'
    lower = {k.lower(): k for k in known}
    hint = [lower[h] for h in difflib.get_close_matches(key.lower(), list(lower), n=1)]
    msg = f"unknown {what} '{key}'"
    return msg + (f" (did you mean '{hint[0]}'?)" if hint else f" (known: {', '.join(sorted(known))})")


def _check_keys(table: dict, allowed: set[str], where: str) -> None:
    for key in table:
        if key not in allowed:
            raise ConfigError(_join(where, key), _unknown(key, allowed, "key"))


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _table(data: dict, key: str, where: str) -> dict:
    if key not in data:
        raise ConfigError(_join(where, key), "missing")
    value = data[key]
    if not isinstance(value, dict):
        raise ConfigError(_join(where, key), "must be a table")
    return value


#: Largest magnitude accepted for any number in a config. Nothing physical comes
#: near it, and beyond it products in the law (m l^2, C1 k, ...) can overflow.
MAX_MAGNITUDE = 1e12


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(where, f"must be a number, got {value!r}")
    try:
        value = float(value)
    except OverflowError:  # a TOML integer beyond the range of a double
        raise ConfigError(where, "must be finite") from None
    if not math.isfinite(value):
        raise ConfigError(where, "must be finite")
    if abs(value) > MAX_MAGNITUDE:
        raise ConfigError(where, f"magnitude {abs(value):g} exceeds {MAX_MAGNITUDE:g}")
    return value


_ARM_LISTS = ("mass", "length", "com", "inertia", "motor_inertia", "stiffness")


#: Keys of a URDF arm's ``[arm]`` besides the friction keys, torque_limit and coulomb_smoothing.
_URDF_KEYS = ("urdf", "tip", "gravity", "motor_inertia", "stiffness")


def _urdf_arm(table: dict, base: Path) -> dict:
    """The fields of a URDF arm: its chain, the per-joint lists checked against its length, gravity as a vector."""
    for key in ("mass", "length", "com", "inertia"):
        if key in table:
            raise ConfigError(f"arm.{key}", "cannot be given with arm.urdf (the URDF gives the links' inertial data)")
    _check_keys(table, set(_URDF_KEYS) | set(FRICTION_KEYS) | {"torque_limit", "coulomb_smoothing"}, "arm")
    urdf = table["urdf"]
    if not isinstance(urdf, str) or not urdf:
        raise ConfigError("arm.urdf", f"must be the URDF file's path (relative to the config), got {urdf!r}")
    tip = table.get("tip")
    if tip is None:
        raise ConfigError("arm.tip", "missing (the URDF link that ends the chain, such as the end-effector frame)")
    if not isinstance(tip, str) or not tip:
        raise ConfigError("arm.tip", f"must be a link name, got {tip!r}")
    path = Path(urdf) if Path(urdf).is_absolute() else base / urdf
    try:
        chain = read_chain(path, tip)
    except UrdfError as exc:
        where = f"arm.urdf ({exc.where})" if exc.where != "arm.tip" else exc.where
        raise ConfigError(where, str(exc)) from None
    n = chain.n
    lists = {}
    for key in ("motor_inertia", "stiffness"):
        where = f"arm.{key}"
        if key not in table:
            raise ConfigError(where, "missing")
        values = table[key]
        if not isinstance(values, list) or not values:
            raise ConfigError(where, f"must be a non-empty list with one value per joint ({n} in the chain)")
        if len(values) != n:
            raise ConfigError(where, f"has {len(values)} values but the chain to '{tip}' has {n} joints")
        lists[key] = tuple(_number(v, f"{where}[{i}]") for i, v in enumerate(values))
        for i, v in enumerate(lists[key]):
            if v <= 0:
                raise ConfigError(f"{where}[{i}]", f"must be positive, got {v:g}")
    gravity = table.get("gravity", [0.0, 0.0, -9.81])
    if not isinstance(gravity, list) or len(gravity) != 3:
        raise ConfigError("arm.gravity", f"must be 3 numbers (a vector in the root frame, m/s^2), got {gravity!r}")
    vector = tuple(_number(v, f"arm.gravity[{i}]") for i, v in enumerate(gravity))
    summaries = {
        "mass": tuple(j.mass for j in chain.joints),
        "length": chain.lengths(),
        "com": tuple(math.hypot(*j.com) for j in chain.joints),
        "inertia": tuple((j.inertia[0][0] + j.inertia[1][1] + j.inertia[2][2]) / 3.0 for j in chain.joints),
    }
    return {**summaries, **lists, "gravity": math.hypot(*vector), "gravity_vector": vector, "chain": chain,
            "urdf": urdf, "urdf_path": str(path.resolve())}


def _arm(table: dict, base: Path = Path(".")) -> Arm:
    if "urdf" in table:
        fields = _urdf_arm(table, base)
        return _arm_rest(table, fields, fields["chain"].n, "the chain has")
    _check_keys(table, set(_ARM_LISTS) | set(FRICTION_KEYS) | {"gravity", "torque_limit", "coulomb_smoothing"},
                "arm")
    lists = {}
    for key in _ARM_LISTS:
        where = f"arm.{key}"
        if key not in table:
            raise ConfigError(where, "missing")
        values = table[key]
        if not isinstance(values, list) or not values:
            raise ConfigError(where, "must be a non-empty list with one value per link")
        lists[key] = tuple(_number(v, f"{where}[{i}]") for i, v in enumerate(values))
    n = len(lists["mass"])
    for key, values in lists.items():
        if len(values) != n:
            raise ConfigError(f"arm.{key}", f"has {len(values)} values but arm.mass has {n} (one per link)")
    for key in ("mass", "length", "inertia", "motor_inertia", "stiffness"):
        for i, v in enumerate(lists[key]):
            if v <= 0:
                raise ConfigError(f"arm.{key}[{i}]", f"must be positive, got {v:g}")
    for i, (c, l) in enumerate(zip(lists["com"], lists["length"])):
        if not 0 <= c <= l:
            raise ConfigError(f"arm.com[{i}]", f"centre of mass {c:g} m lies outside the link (0..{l:g} m)")
    if isinstance(table.get("gravity"), list):
        raise ConfigError("arm.gravity", "a planar arm takes one number (acting along -y); a gravity vector "
                                         "needs a URDF arm (arm.urdf)")
    gravity = _number(table.get("gravity", 9.81), "arm.gravity")
    if gravity < 0:
        raise ConfigError("arm.gravity", "must be >= 0 (it acts along -y)")
    return _arm_rest(table, {**lists, "gravity": gravity}, n, "arm.mass has")


def _arm_rest(table: dict, fields: dict, n: int, counted: str) -> Arm:
    """The keys every arm shares (friction, torque limit, smoothing), checked against ``n`` joints."""
    friction = {}
    for key in FRICTION_KEYS:
        if key not in table:
            continue
        where = f"arm.{key}"
        values = table[key]
        if not isinstance(values, list):
            raise ConfigError(where, f"must be a list with one value per link, got {values!r}")
        if len(values) != n:
            raise ConfigError(where, f"has {len(values)} values but {counted} {n} (one per link)")
        friction[key] = tuple(_number(v, f"{where}[{i}]") for i, v in enumerate(values))
        for i, v in enumerate(friction[key]):
            if v < 0:
                raise ConfigError(f"{where}[{i}]", f"must be >= 0, got {v:g}")
    smoothing = _number(table.get("coulomb_smoothing", 1e-3), "arm.coulomb_smoothing")
    if smoothing <= 0:
        raise ConfigError("arm.coulomb_smoothing", f"must be positive (rad/s), got {smoothing:g}")
    return Arm(**fields, torque_limit=_torque_limit(table.get("torque_limit", 1000.0), n, counted),
               coulomb_smoothing=smoothing, **friction)


def _torque_limit(value, n: int, counted: str = "arm.mass has") -> tuple[float, ...]:
    """``arm.torque_limit``: one positive number for every joint, or a list of n of them."""
    where = "arm.torque_limit"
    if isinstance(value, list):
        if len(value) != n:
            raise ConfigError(where, f"has {len(value)} values but {counted} {n} "
                                     "(give one number for every joint, or one per link)")
        limits = tuple(_number(v, f"{where}[{i}]") for i, v in enumerate(value))
        for i, v in enumerate(limits):
            if v <= 0:
                raise ConfigError(f"{where}[{i}]", f"must be positive, got {v:g}")
        return limits
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(where, f"must be a number or a list with one number per link, got {value!r}")
    limit = _number(value, where)
    if limit <= 0:
        raise ConfigError(where, f"must be positive, got {limit:g}")
    return (limit,) * n


def _pinv(table) -> PinvOptions:
    if not isinstance(table, dict):
        raise ConfigError("pinv", "must be a table")
    _check_keys(table, {"method", "rcond", "damping", "sweeps", "singular_damping", "singular_band"}, "pinv")
    method = table.get("method", "svd")
    if method not in PINV_METHODS:
        raise ConfigError("pinv.method", _unknown(str(method), PINV_METHODS, "method"))
    rcond = _number(table.get("rcond", 1e-10), "pinv.rcond")
    if not 1e-15 <= rcond < 1:
        raise ConfigError("pinv.rcond", "must lie in [1e-15, 1)")
    damping = _number(table.get("damping", 1e-2), "pinv.damping")
    if damping < 1e-15:
        raise ConfigError("pinv.damping", f"must be at least 1e-15, got {damping:g}")
    sweeps = table.get("sweeps", 0)
    if isinstance(sweeps, bool) or not isinstance(sweeps, int) or not 0 <= sweeps <= 30:
        raise ConfigError("pinv.sweeps", "must be an integer in 0..30 (0 = automatic)")
    singular = {}
    if "singular_damping" in table or "singular_band" in table:
        if method != "svd":
            key = "singular_damping" if "singular_damping" in table else "singular_band"
            raise ConfigError(f"pinv.{key}", "damps the svd method near a singularity; "
                                             "\"damped\" already damps everywhere")
        lam = _number(table.get("singular_damping", SINGULAR_DAMPING), "pinv.singular_damping")
        if not 0 < lam <= 1:
            raise ConfigError("pinv.singular_damping", f"must lie in (0, 1] (a fraction of sigma_max), got {lam:g}")
        band = _number(table.get("singular_band", SINGULAR_BAND), "pinv.singular_band")
        if not rcond < band < 1:
            raise ConfigError("pinv.singular_band", f"must lie in (rcond, 1) (a fraction of sigma_max), got {band:g}")
        singular = {"singular_damping": lam, "singular_band": band}
    return PinvOptions(method=method, rcond=rcond, damping=damping, sweeps=sweeps, **singular)


#: Defaults of ``[pinv] singular_damping`` and ``singular_band`` when only the other one is given.
SINGULAR_DAMPING = 0.1
SINGULAR_BAND = 0.15


def _gains(table, where: str, needs_k: bool) -> Gains:
    if not isinstance(table, dict):
        raise ConfigError(where, "must be a table with k and C1")
    _check_keys(table, {"k", "C1"}, where)
    if "C1" not in table:
        raise ConfigError(f"{where}.C1", "missing")
    c1 = _number(table["C1"], f"{where}.C1")
    if c1 >= 0:
        raise ConfigError(f"{where}.C1", f"must be negative for the violation to decay (eq. 34), got {c1:g}")
    if needs_k and "k" not in table:
        raise ConfigError(f"{where}.k", "missing")
    k = _number(table.get("k", 0.0), f"{where}.k")
    if k < 0 or (needs_k and k == 0):
        raise ConfigError(f"{where}.k", f"must be positive, got {k:g}")
    return Gains(k=k, C1=c1)


def _expr_list(value, where: str, allowed: set[str], length: int | None) -> tuple[Expression, ...]:
    if not isinstance(value, list) or not value:
        raise ConfigError(where, "must be a non-empty list of expressions")
    if length is not None and len(value) != length:
        raise ConfigError(where, f"has {len(value)} entries, expected {length} (one per link)")
    return tuple(_expr(v, f"{where}[{i}]", allowed) for i, v in enumerate(value))


def _expr(value, where: str, allowed: set[str]) -> Expression:
    try:
        return parse(value, allowed)
    except ExpressionError as exc:
        raise ConfigError(where, str(exc)) from None


_KIND_FIELDS = {
    "joint_angle": {"q_d"},
    "joint_velocity": {"dq_d"},
    "end_effector": {"x_d", "y_d"},
    "raw": {"A", "c"},
}


def state_symbols(n: int) -> set[str]:
    """Names usable in raw constraints: ``t``, link angles ``q1..qn`` and rates ``dq1..dqn``."""
    return {"t"} | {f"q{i + 1}" for i in range(n)} | {f"dq{i + 1}" for i in range(n)}


#: Optional keys of an end-effector task on a URDF arm.
_SPATIAL_FIELDS = {"z_d", "tool_axis", "axis_d"}


def _task(name: str, table: dict, n: int, where: str, spatial: bool = False) -> Task:
    kind = table.get("kind")
    if kind not in TASK_KINDS:
        raise ConfigError(f"{where}.kind", "missing" if kind is None else _unknown(str(kind), TASK_KINDS, "kind"))
    fields = _KIND_FIELDS[kind]
    optional = _SPATIAL_FIELDS if kind == "end_effector" else set()
    if not spatial:
        for key in sorted(optional & set(table)):
            raise ConfigError(f"{where}.{key}", "needs a URDF arm (arm.urdf): a planar arm's tip moves in x and y")
    _check_keys(table, fields | optional | {"kind", "slow", "fast", "S", "fast_law", "inputs", "runtime",
                                            "approach_speed", "approach_acceleration"}, where)
    for f in sorted(fields):
        if f not in table:
            raise ConfigError(f"{where}.{f}", f"missing (a {kind} task needs {', '.join(sorted(fields))})")
    for sub in ("slow", "fast"):
        if sub not in table:
            raise ConfigError(f"{where}.{sub}", "missing (gains k and C1)")
    slow = _gains(table["slow"], f"{where}.slow", needs_k=kind != "joint_velocity")
    fast = _gains(table["fast"], f"{where}.fast", needs_k=True)
    fast_law = table.get("fast_law", "paper")
    if fast_law not in FAST_LAWS:
        raise ConfigError(f"{where}.fast_law", _unknown(str(fast_law), FAST_LAWS, "fast law"))
    inputs = _inputs(table.get("inputs", []), f"{where}.inputs", n)
    runtime = _runtime(table.get("runtime", []), f"{where}.runtime")
    if spatial and "payload" in runtime:
        raise ConfigError(f"{where}.runtime", "a run-time payload needs a planar arm (on a URDF arm, "
                                              "add the load to the tip link's inertial data)")
    time = {"t", *inputs}  # an input may stand wherever t may
    state = state_symbols(n) | set(inputs)
    kw: dict = {}
    if kind == "joint_angle":
        kw["q_d"] = _expr_list(table["q_d"], f"{where}.q_d", time, n)
    elif kind == "joint_velocity":
        kw["dq_d"] = _expr_list(table["dq_d"], f"{where}.dq_d", time, n)
    elif kind == "end_effector":
        kw["x_d"] = _expr(table["x_d"], f"{where}.x_d", time)
        kw["y_d"] = _expr(table["y_d"], f"{where}.y_d", time)
        if "z_d" in table:
            kw["z_d"] = _expr(table["z_d"], f"{where}.z_d", time)
        kw.update(_tool_axis(table, where, time))
    else:
        c = _expr_list(table["c"], f"{where}.c", state, None)
        rows = table["A"]
        if not isinstance(rows, list) or len(rows) != len(c):
            got = len(rows) if isinstance(rows, list) else "no"
            raise ConfigError(f"{where}.A", f"has {got} rows but c has {len(c)} (A q' = c needs one row per entry of c)")
        kw["A"] = tuple(_expr_list(r, f"{where}.A[{i}]", state, n) for i, r in enumerate(rows))
        kw["c"] = c
    if "S" in table:
        kw["S"] = _expr_list(table["S"], f"{where}.S", state, n)
    if "approach_speed" in table:
        kw["approach_speed"] = _approach_speed(table["approach_speed"], f"{where}.approach_speed", kind)
    if "approach_acceleration" in table:
        kw["approach_acceleration"] = _approach_speed(table["approach_acceleration"],
                                                      f"{where}.approach_acceleration", kind, per_second=True)
    return Task(name=name, kind=kind, slow=slow, fast=fast, fast_law=fast_law, inputs=inputs, runtime=runtime, **kw)


#: Task kinds whose servo constraint has a feedback ``k e`` that ``approach_speed`` bounds, with its unit.
APPROACH_KINDS = {"end_effector": "m/s", "joint_angle": "rad/s"}


def _approach_speed(value, where: str, kind: str, per_second: bool = False) -> float:
    """``approach_speed = V`` (or ``approach_acceleration``, ``per_second``): a positive number, on a task
    whose constraint has a feedback ``k e``."""
    if kind not in APPROACH_KINDS:
        raise ConfigError(where, f"a {kind} task has no feedback k e to bound (only "
                                 f"{' and '.join(APPROACH_KINDS)} tasks take it)")
    speed = _number(value, where)
    if not speed > 0:
        unit = APPROACH_KINDS[kind] + ("^2" if per_second else "")
        raise ConfigError(where, f"must be a positive {'acceleration' if per_second else 'speed'} in {unit}, "
                                 f"got {speed:g}")
    return speed


def _tool_axis(table: dict, where: str, time: set[str]) -> dict:
    """``tool_axis`` (3 numbers, not all zero; normalised) and ``axis_d`` (3 expressions in t), given together."""
    if ("tool_axis" in table) != ("axis_d" in table):
        missing = "axis_d" if "tool_axis" in table else "tool_axis"
        raise ConfigError(f"{where}.{missing}", "missing (tool_axis and axis_d are given together)")
    if "tool_axis" not in table:
        return {}
    axis = table["tool_axis"]
    if not isinstance(axis, list) or len(axis) != 3:
        raise ConfigError(f"{where}.tool_axis", f"must be 3 numbers (a vector in the tip frame), got {axis!r}")
    axis = tuple(_number(v, f"{where}.tool_axis[{i}]") for i, v in enumerate(axis))
    norm = math.sqrt(sum(v * v for v in axis))
    if not norm > 1e-9:
        raise ConfigError(f"{where}.tool_axis", "has zero length (give a direction in the tip frame)")
    value = table["axis_d"]
    if not isinstance(value, list) or len(value) != 3:
        raise ConfigError(f"{where}.axis_d", f"must be 3 expressions in t (a unit vector in the root frame), "
                                             f"got {value!r}")
    return {"tool_axis": tuple(v / norm for v in axis),
            "axis_d": tuple(_expr(v, f"{where}.axis_d[{i}]", time) for i, v in enumerate(value))}


def _inputs(value, where: str, n: int) -> tuple[str, ...]:
    """``inputs = [...]``: distinct identifiers that clash with no state, time, function or constant name."""
    from fjm_codegen.config.expressions import CONSTANTS, FUNCTIONS

    if not isinstance(value, list):
        raise ConfigError(where, "must be a list of names, such as [\"px\", \"py\"]")
    reserved = state_symbols(n)
    seen: list[str] = []
    for i, name in enumerate(value):
        at = f"{where}[{i}]"
        if not isinstance(name, str) or not _INPUT_NAME.match(name):
            raise ConfigError(at, f"{name!r} is not a name (a letter, then letters, digits or _; at most 32)")
        if name in reserved or re.fullmatch(r"d?q\d+", name):
            raise ConfigError(at, f"'{name}' is the time or a state of the arm (t, q1.., dq1..); choose another name")
        if name in FUNCTIONS or name in CONSTANTS:
            raise ConfigError(at, f"'{name}' is a function or constant of expressions; choose another name")
        if name in seen:
            raise ConfigError(at, f"'{name}' is declared twice")
        twin = next((other for other in seen if other.upper() == name.upper()), None)
        if twin is not None:
            raise ConfigError(at, f"'{name}' and '{twin}' differ only in case; the header's macros "
                                  f"(FJM_<TASK>_R_{name.upper()}) would clash")
        if any(name.endswith(suffix) and name[: -len(suffix)] in seen + list(value) for suffix in ("_dot", "_ddot")):
            raise ConfigError(at, f"'{name}' clashes with the derivative slot of another input")
        seen.append(name)
    return tuple(seen)


def _runtime(value, where: str) -> tuple[str, ...]:
    """``runtime = [...]``: a subset of :data:`RUNTIME_GROUPS`, kept in its layout order."""
    if not isinstance(value, list):
        raise ConfigError(where, f"must be a list drawn from {', '.join(RUNTIME_GROUPS)}")
    for i, group in enumerate(value):
        if group not in RUNTIME_GROUPS:
            raise ConfigError(f"{where}[{i}]", _unknown(str(group), RUNTIME_GROUPS, "runtime entry"))
        if value.index(group) != i:
            raise ConfigError(f"{where}[{i}]", f"'{group}' is declared twice")
    return tuple(g for g in RUNTIME_GROUPS if g in value)
