"""The options of a robust tuning run (``tune --monte-carlo N``) as value objects: the search
(:class:`RobustSearch`), the start-up shaping every candidate runs with (:class:`StartShaping`), the torque
bound a feasible one keeps (:class:`TorqueBound`) and the estimator setting searched with the gains
(:class:`EstimatorSetting`). :mod:`fjm_codegen.design.robust` runs the search.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from fjm_codegen.config.schema import FRICTION_WINDOW, INERTIAL_WINDOW
from fjm_codegen.design.tune import TuneError

#: Default horizon (s) of the robust tuner: 10 s runs from rest, the steady error the max over 5-10 s.
ROBUST_HORIZON = 10.0
#: Default range of the disturbance bandwidth, as factors of the loop's configured one (``grid`` log-spaced values).
BANDWIDTH_FACTORS = (0.25, 8.0)
#: Default range of the estimator's process noise (``[loop.NAME] process_noise``) the robust tuner searches:
#: the loop's configured value times these. Above 1 the state estimate follows the encoders faster and keeps
#: up with a torque that reaches the arm a sample off; below 1 it filters more of their noise.
PROCESS_NOISE_FACTORS = (0.1, 30.0)
#: Motor-side disturbance intensities (``[loop.NAME] motor_disturbance_scale``) the robust tuner tries with the
#: tuned gains, as multiples of the configured one: a faster motor-side estimate follows unknown friction.
MOTOR_SCALE_FACTORS = (1.0, 10.0, 30.0)
#: The disturbance models (``[loop.NAME] disturbance_model``) the robust tuner searches after the loop's own
#: by default, each from the best controller so far (:attr:`RobustSearch.disturbance_models`): the link side's
#: as ramps, which follows model error and a payload along the path better than random walks do.
FOLLOWING_DISTURBANCE_MODELS = ("link_ramp",)
#: Windows of the online Coulomb-friction fit (``[loop.NAME] friction_window``) the robust tuner tries with the
#: tuned gains when the candidates fit the friction, as multiples of the configured one: a longer window
#: averages more of the encoders' noise out of the fit, a shorter one learns the friction in fewer turns.
FRICTION_WINDOW_FACTORS = (0.5, 1.0, 2.0, 3.0, 4.0, 8.0)
#: Default largest steady error (m) of a delay case (:attr:`RobustSearch.delay_error`).
DELAY_ERROR = 1e-4
#: A bound (m) on the steady error of the nominal plant at the built delay, ``tune --nominal-error``'s default
#: (:attr:`RobustSearch.nominal_error`, which is off by default): the nominal-plant goal of docs/robustness.md.
NOMINAL_ERROR = 3e-6
#: Runs of the nominal plant that judge ``--nominal-error``: the one with the loop's own measurement and this
#: many minus one with :data:`NOMINAL_DITHER` more on every angle (noise seeds :data:`NOMINAL_SEED` on); their
#: median is judged. With quantised encoders one run's error is partly luck (which way the steps fall), and a
#: search on one run finds the lucky gains (docs/sweep.md).
NOMINAL_DRAWS = 5
#: White noise (rad) on the angles of the nominal plant's further runs: a hundredth of a 17-bit step, which moves
#: where the steps fall and nothing else.
NOMINAL_DITHER = 1e-7
#: The noise seed of the nominal plant's first dithered run (the same for every candidate).
NOMINAL_SEED = 1000
#: Dead zones of the encoders' residuals (``[loop.NAME] measurement_deadzone``, encoder steps) the robust tuner
#: tries with the tuned gains when the loop's encoders are quantised, each with every bandwidth of the grid: a
#: dead zone keeps the estimate from chasing the encoder's steps, which lets a faster disturbance estimate pass
#: less of them into the torque.
DEADZONES = (0.0, 0.2, 0.3)
#: Defaults of the start-up shaping the robust tuner puts into the task and ``[pinv]`` (:class:`StartShaping`).
APPROACH_SPEED = 1.0
APPROACH_ACCELERATION = 10.0

@dataclass(frozen=True)
class StartShaping:
    """How the tuned controller leaves a start far off the path: the task's ``approach_speed`` and
    ``approach_acceleration`` and ``[pinv] singular_damping`` below ``singular_band`` (docs/law.md, "Approach
    from far off the path"), for every candidate and in the config written."""

    approach_speed: float = APPROACH_SPEED
    approach_acceleration: float = APPROACH_ACCELERATION
    singular_damping: float = 0.1
    singular_band: float = 0.15
    unit: str = "m"  # of the task's error: m (end_effector), rad (joint_angle)

    @classmethod
    def of(cls, task, pinv) -> "StartShaping":
        """The task's and ``[pinv]``'s own values where configured, the defaults elsewhere."""
        from fjm_codegen.config.schema import SINGULAR_BAND, SINGULAR_DAMPING

        return cls(approach_speed=task.approach_speed or APPROACH_SPEED,
                   approach_acceleration=task.approach_acceleration or APPROACH_ACCELERATION,
                   singular_damping=pinv.singular_damping or SINGULAR_DAMPING,
                   singular_band=pinv.singular_band or SINGULAR_BAND,
                   unit="m" if task.kind == "end_effector" else "rad")

    def apply(self, config, task: str):
        """``config`` with this shaping in ``task`` and ``[pinv]``."""
        import dataclasses

        t = dataclasses.replace(config.task(task), approach_speed=self.approach_speed,
                                approach_acceleration=self.approach_acceleration)
        pinv = dataclasses.replace(config.pinv, singular_damping=self.singular_damping,
                                   singular_band=self.singular_band)
        return dataclasses.replace(config, tasks={**config.tasks, task: t}, pinv=pinv)

    def check(self, config, task: str) -> None:
        """Raise :class:`~fjm_codegen.design.tune.TuneError` when ``task`` of ``config`` cannot take the shaping
        (the message names the task and says to give ``--no-start-shaping``)."""
        from fjm_codegen.config.schema import APPROACH_KINDS

        task_obj = config.task(task)
        if task_obj.kind not in APPROACH_KINDS:
            raise TuneError(f"task.{task}: a {task_obj.kind} task takes no start-up shaping; give --no-start-shaping")
        rows = task_obj.m - (1 if task_obj.tool_axis is not None else 0)
        if config.pinv.method != "svd" or config.arm.n > rows >= 3:
            raise TuneError(f"task.{task}: the start-up shaping's damping needs [pinv] method = \"svd\" and a task "
                            f"of at most 2 rows; give --no-start-shaping")

    def config_updates(self, task: str) -> dict:
        """The keys a written config gets (:func:`fjm_codegen.config.write.update_text`'s ``updates``)."""
        return {f"task.{task}": {"approach_speed": self.approach_speed,
                                 "approach_acceleration": self.approach_acceleration},
                "pinv": {"singular_damping": self.singular_damping, "singular_band": self.singular_band}}

    def describe(self) -> str:
        """One line: the four values with their units."""
        return (f"approach speed {self.approach_speed:g} {self.unit}/s, acceleration "
                f"{self.approach_acceleration:g} {self.unit}/s^2, damping {self.singular_damping:g} below "
                f"{self.singular_band:g} sigma_max")


@dataclass(frozen=True)
class TorqueBound:
    """The largest torque a feasible controller may command, in any run, on every joint: ``value`` N m, or with
    ``share`` that fraction of the joint's own ``[arm] torque_limit`` (the bound of an arm whose joints differ).

    ``metric`` names the loop engine's metric it judges (``peak_torque`` or ``peak_torque_share``).
    """

    value: float
    share: bool = False

    def __post_init__(self):
        if not (math.isfinite(self.value) and self.value > 0) or (self.share and self.value > 1):
            raise TuneError(f"--torque-bound: must be a positive number of N m or a share in (0, 100] %, got "
                            f"{self.value * 100 if self.share else self.value:g}{' %' if self.share else ''}")

    @property
    def metric(self) -> str:
        return "peak_torque_share" if self.share else "peak_torque"

    def text(self, peak: float) -> str:
        """A peak of :attr:`metric` in the bound's unit."""
        return f"{peak * 100:.4g} % of its joint's limit" if self.share else f"{peak:.4g} N m"

    def describe(self) -> str:
        return f"{self.value * 100:g} % of each joint's torque limit" if self.share else f"{self.value:g} N m"


@dataclass(frozen=True)
class EstimatorSetting:
    """What the robust tuner searches of a loop's estimator besides the gains: the disturbance ``bandwidth``
    (Hz, ``[loop.NAME] disturbance_bandwidth``; None when the loop estimates no disturbance), the
    ``process_noise`` (N m), the motor-side ``motor_scale`` (``motor_disturbance_scale``), the disturbance
    ``model`` (``disturbance_model``), the motor ``friction`` (``friction``: "adapted" or "none"), the
    window of its online fit (``friction_window``, s), the encoders' ``deadzone``
    (``measurement_deadzone``, encoder steps) and the online fit of the link inertial parameters (``inertial``,
    ``inertial_window``)."""

    bandwidth: float | None
    process_noise: float
    motor_scale: float = 1.0
    #: ``[loop.NAME] disturbance_model``: "constant", "ramp" or "link_ramp"
    model: str = "constant"
    #: ``[loop.NAME] friction``: "adapted" or "none"
    friction: str = "none"
    #: ``[loop.NAME] friction_window`` (s), used when ``friction`` is "adapted"
    friction_window: float = FRICTION_WINDOW
    #: ``[loop.NAME] measurement_deadzone`` (encoder steps)
    deadzone: float = 0.0
    #: ``[loop.NAME] inertial``: "adapted" (the link inertial parameters fitted online) or "none"
    inertial: str = "none"
    #: ``[loop.NAME] inertial_window`` (s), used when ``inertial`` is "adapted"
    inertial_window: float = INERTIAL_WINDOW

    @classmethod
    def of(cls, model) -> "EstimatorSetting":
        """The loop model's own."""
        estimated = getattr(model, "disturbance", "none") != "none"
        return cls(float(model.disturbance_bandwidth) if estimated else None, float(model.process_noise),
                   float(model.motor_disturbance_scale), model.disturbance_model, model.friction,
                   float(model.friction_window), float(model.measurement_deadzone), model.inertial,
                   float(model.inertial_window))

    def but(self, **changes) -> "EstimatorSetting":
        """This setting with ``changes`` (field names) made."""
        return dataclasses.replace(self, **changes)

    def on(self, model):
        """``model`` (a loop model) with this setting; ``model`` itself when nothing differs."""
        changes = {}
        if self.bandwidth is not None and getattr(model, "disturbance", "none") != "none" \
                and self.bandwidth != model.disturbance_bandwidth:
            changes["disturbance_bandwidth"] = self.bandwidth
        if self.process_noise != model.process_noise:
            changes["process_noise"] = self.process_noise
        if self.motor_scale != model.motor_disturbance_scale:
            changes["motor_disturbance_scale"] = self.motor_scale
        if self.model != model.disturbance_model:
            changes["disturbance_model"] = self.model
        if self.friction != model.friction:
            changes["friction"] = self.friction
        if self.friction_window != model.friction_window:
            changes["friction_window"] = self.friction_window
        if self.deadzone != model.measurement_deadzone:
            changes["measurement_deadzone"] = self.deadzone
        if self.inertial != model.inertial:
            changes["inertial"] = self.inertial
        if self.inertial_window != model.inertial_window:
            changes["inertial_window"] = self.inertial_window
        return dataclasses.replace(model, **changes) if changes else model

    def loop_keys(self, configured: "EstimatorSetting") -> dict:
        """The ``[loop.NAME]`` keys a config written for this setting needs: the bandwidth, and the process
        noise and motor-side scale where they differ from ``configured``."""
        keys = {}
        if self.bandwidth is not None:
            keys["disturbance_bandwidth"] = float(f"{self.bandwidth:.10g}")
        if self.process_noise != configured.process_noise:
            keys["process_noise"] = float(f"{self.process_noise:.10g}")
        if self.motor_scale != configured.motor_scale:
            keys["motor_disturbance_scale"] = float(f"{self.motor_scale:.10g}")
        if self.model != configured.model:
            keys["disturbance_model"] = self.model
        if self.friction != configured.friction:
            keys["friction"] = self.friction
        if self.friction == "adapted" and self.friction_window != configured.friction_window:
            keys["friction_window"] = float(f"{self.friction_window:.10g}")
        if self.deadzone != configured.deadzone:
            keys["measurement_deadzone"] = float(f"{self.deadzone:.10g}")
        if self.inertial != configured.inertial:
            keys["inertial"] = self.inertial
        if self.inertial == "adapted" and self.inertial_window != configured.inertial_window:
            keys["inertial_window"] = float(f"{self.inertial_window:.10g}")
        return keys

    def describe(self) -> str:
        """`` bandwidth B Hz process noise P N m[ motor side xS]`` (empty parts left out)."""
        text = "" if self.model == "constant" else f" model {self.model}"
        text += "" if self.bandwidth is None else f" bandwidth {self.bandwidth:.4g} Hz"
        text += f" process noise {self.process_noise:.4g} N m"
        text += "" if self.motor_scale == 1.0 else f" motor side x{self.motor_scale:.4g}"
        if self.friction == "adapted":
            text += f" friction adapted (window {self.friction_window:.4g} s)"
        elif self.friction != "none":
            text += f" friction {self.friction}"
        if self.deadzone:
            text += f" encoder dead zone {self.deadzone:.4g} steps"
        if self.inertial == "adapted":
            text += f" link inertial adapted (window {self.inertial_window:.4g} s)"
        return text


@dataclass(frozen=True)
class RobustSearch:
    """The options of one robust tuning run (``tune --monte-carlo N``); :func:`robust_tune` checks them.

    Attributes
    ----------
    monte_carlo : int
        Number of plants (>= 1): the plant samples ``seed .. seed + monte_carlo - 1`` of
        :func:`fjm_codegen.model.plant.sample_plants`.
    percentile : float
        The cost is this percentile (0-100] of the steady error over the plants.
    seed : int
        The first plant-sample number.
    k_bounds, c1_bounds : (float, float)
        Search box of the slow gains, as in :func:`fjm_codegen.design.tune.tune`.
    fast_k_bounds, fast_c1_bounds : (float, float), optional
        Search box of the fast gains; default: :func:`fjm_codegen.design.tune.loop_fast_bounds`.
    bandwidth_bounds : (float, float), optional
        Range (Hz) of the disturbance bandwidth; default: the loop's configured one times
        :data:`BANDWIDTH_FACTORS`, at most a quarter of the rate. Ignored when the loop estimates no
        disturbance.
    process_noise_bounds : (float, float), optional
        Range (N m) of the estimator's process noise (``[loop.NAME] process_noise``); default: the loop's
        configured one times :data:`PROCESS_NOISE_FACTORS`; ``grid`` values log-spaced over it, besides the
        configured one, are searched with every bandwidth.
    motor_scales : tuple of float, optional
        The motor-side disturbance intensities over the link side's (``[loop.NAME] motor_disturbance_scale``)
        tried with the tuned gains, besides the configured one; default: the configured one times
        :data:`MOTOR_SCALE_FACTORS`. ``(configured,)`` tries none other.
    grid : int
        Lattice points per axis of the coarse stages (>= 2).
    max_evaluations : int
        Controllers evaluated by the local (Nelder-Mead) stage (>= 0).
    max_saturation : float
        Longest time (s) with a torque at the limit on any plant.
    workers : int
        Threads per batch (locally, and on each Dask worker).
    scheduler : str or distributed.Client, optional
        A Dask scheduler address (``tcp://HOST:PORT``) or Client, as ``sweep``; default: run locally.
    progress : bool
        Show a progress bar.
    search_fast_law : bool
        Run the search for both fast laws and keep the better (else the task's law only).
    choose_pose : bool
        When the loop names no ``estimator_pose``, run the search also with the estimator designed at a pose
        of the task's path (:func:`task_pose`) and keep the better; the tuned config names that pose.
    delay_cases : tuple of (int, bool), optional
        The torque's true delay (samples) and whether it jitters to one more, sample by sample, in the runs
        that judge delay tolerance; default (None): :func:`default_delay_cases` of the loop (its delay minus
        one and plus one, and jitter between it and one more); ``()``: none.
    delay_plants : int
        The delay cases run on the nominal plant and on this many of the ensemble's first plants.
    delay_error : float, optional
        Largest steady error (task units: m for an end-effector task) allowed in a delay case; None: the
        verdict alone judges.
    torque_bound : TorqueBound or float, optional
        Largest commanded torque (the whole run, on every joint: N m, or a share of the joint's own limit) on
        any plant and in any delay case; a candidate above it is infeasible (graded by how far above, so the
        search can walk down to it). A number is N m. None: not judged.
    start : StartShaping, optional
        The start-up shaping every candidate runs with and the written config gets; None: the task as
        configured.
    disturbance_models : tuple of str, optional
        The estimator's disturbance models (``[loop.NAME] disturbance_model``) to search: the loop's own (when
        among them) first, from the configured controller; each other one from the best controller so far, in
        the same boxes. The best is kept and written. None: the loop's own, then
        :data:`FOLLOWING_DISTURBANCE_MODELS` (when the loop estimates disturbances).
    friction : {"adapted", "none"}, optional
        The motor friction every candidate runs with (``[loop.NAME] friction``). None: ``"adapted"`` when the
        loop estimates disturbances and the ensemble has unknown Coulomb friction, else the loop's own.
    friction_windows : tuple of float, optional
        With the friction fitted, the fit's windows (s, ``[loop.NAME] friction_window``) tried with the tuned
        gains, besides the configured one. None: the configured window times :data:`FRICTION_WINDOW_FACTORS`.
    nominal_error : float, optional
        Bound (task units) on the nominal plant's steady error at the built delay: the median of
        :data:`NOMINAL_DRAWS` runs. It does not rank the search; a last stage starts from the cheapest controller
        found and, when that is above the bound, searches the estimator (bandwidths up to its own, each dead zone,
        the motor-side scales and process noises) and then the gains for the cheapest one within it, which is
        kept; when none is within it the cheapest controller is kept and the summary gives the closest. None (the
        default): not judged.
    deadzones : tuple of float, optional
        The encoders' residual dead zones (``[loop.NAME] measurement_deadzone``, encoder steps) tried with the
        tuned gains, each with every bandwidth of the grid, when the loop has a quantised encoder; besides the
        configured one. None: :data:`DEADZONES`. ``()``: the configured one alone.
    inertial : tuple of str, optional
        The online fit of the link inertial parameters (``[loop.NAME] inertial``: "adapted", "none") tried with
        the tuned gains and estimator, besides the configured one, when the loop estimates disturbances.
        None: both on a planar arm, the configured one on a spatial arm. ``()``: the configured one alone.
    """

    monte_carlo: int = 20
    percentile: float = 95.0
    seed: int = 0
    k_bounds: tuple[float, float] = (0.5, 50.0)
    c1_bounds: tuple[float, float] = (-1000.0, -1.0)
    fast_k_bounds: tuple[float, float] | None = None
    fast_c1_bounds: tuple[float, float] | None = None
    bandwidth_bounds: tuple[float, float] | None = None
    process_noise_bounds: tuple[float, float] | None = None
    motor_scales: tuple[float, ...] | None = None
    grid: int = 4
    max_evaluations: int = 40
    max_saturation: float = 0.1
    workers: int = 2
    scheduler: object = None
    progress: bool = False
    search_fast_law: bool = True
    choose_pose: bool = True
    delay_cases: tuple[tuple[int, bool], ...] | None = None
    delay_plants: int = 1
    delay_error: float | None = DELAY_ERROR
    torque_bound: TorqueBound | None = None
    start: StartShaping | None = None
    disturbance_models: tuple[str, ...] | None = None
    friction: str | None = None
    friction_windows: tuple[float, ...] | None = None
    nominal_error: float | None = None
    deadzones: tuple[float, ...] | None = None
    inertial: tuple[str, ...] | None = None

    def __post_init__(self):
        if self.torque_bound is not None and not isinstance(self.torque_bound, TorqueBound):
            object.__setattr__(self, "torque_bound", TorqueBound(float(self.torque_bound)))


def candidate_friction(requested: str | None, model, uncertainty) -> str:
    """The ``[loop.NAME] friction`` every robust candidate runs with: ``requested`` ("adapted" or "none") when given,
    else ``"adapted"`` when ``model`` (a loop model) estimates disturbances and ``uncertainty`` has unknown Coulomb
    friction (some range above zero), else the loop's own."""
    if requested is not None:
        return requested
    estimated = getattr(model, "disturbance", "none") != "none"
    unknown_coulomb = any(hi > 0 for _, hi in uncertainty.motor_coulomb)
    return "adapted" if estimated and unknown_coulomb else model.friction


def default_delay_cases(delay: int) -> tuple[tuple[int, bool], ...]:
    """The delay cases of a controller built for ``delay`` samples: ``delay - 1`` (when >= 0), ``delay + 1``,
    and jitter between ``delay`` and ``delay + 1``, as far as the loop engine holds them."""
    from fjm_codegen.sim.loop import MAX_PLANT_DELAY

    cases = [(delay - 1, False)] if delay >= 1 else []
    if delay + 1 <= MAX_PLANT_DELAY:
        cases += [(delay + 1, False), (delay, True)]
    return tuple(cases)
