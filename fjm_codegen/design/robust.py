"""Robust tuning: all four gains and the disturbance bandwidth of a loop's stateful controller, for a
high percentile of the tracking error over an ensemble of sampled plants (``tune --monte-carlo N``).

The plants come from the config's ``[uncertainty]`` (:func:`fjm_codegen.model.plant.sample_plants`, the
sampler ``sweep --monte-carlo`` uses); every candidate runs through the one loop engine
(:func:`fjm_codegen.design.closed_loop.closed_loop`), in batches on its threads or on a Dask cluster. The
nominal tuner (:mod:`fjm_codegen.design.tune`) gives the bounds checks and the result's vocabulary; the
options are value objects of :mod:`fjm_codegen.design.robust_options`, imported here.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

from fjm_codegen.design.closed_loop import METRICS, closed_loop
from fjm_codegen.design.sweep import GRID_FIELDS
from fjm_codegen.design.tune import (
    _I,
    Bound,
    TuneError,
    _fast_box,
    _slow_bounds,
    _slow_box,
)
from fjm_codegen.design.robust_options import (  # the options are part of this module's API (__all__)
    APPROACH_ACCELERATION,
    APPROACH_SPEED,
    BANDWIDTH_FACTORS,
    DEADZONES,
    DELAY_ERROR,
    FOLLOWING_DISTURBANCE_MODELS,
    FRICTION_WINDOW_FACTORS,
    MOTOR_SCALE_FACTORS,
    NOMINAL_DITHER,
    NOMINAL_DRAWS,
    NOMINAL_ERROR,
    NOMINAL_SEED,
    PROCESS_NOISE_FACTORS,
    ROBUST_HORIZON,
    EstimatorSetting,
    RobustSearch,
    StartShaping,
    TorqueBound,
    candidate_friction,
    default_delay_cases,
)
from fjm_codegen.progress import progress_enabled
from fjm_codegen.sim.scenario import Scenario
from fjm_codegen.sim.verdict import classify, reachability, task_scale

#: Nelder-Mead's cost of a controller that only the delay cases' error bound rejects: this plus how far
#: beyond the bound it is (feasible costs, steady errors, lie far below it).
PENALTY = 1e3
#: Nelder-Mead's cost of a feasible controller above the nominal plant's bound: this plus how far above (in
#: bounds, capped below ``PENALTY``): more than any controller within the bound, less than any infeasible one.
NOMINAL_RANK = 1.0

__all__ = [
    "APPROACH_ACCELERATION", "APPROACH_SPEED", "BANDWIDTH_FACTORS", "DEADZONES", "DELAY_ERROR",
    "FOLLOWING_DISTURBANCE_MODELS", "FRICTION_WINDOW_FACTORS", "MOTOR_SCALE_FACTORS", "NOMINAL_DITHER", "NOMINAL_DRAWS",
    "NOMINAL_ERROR", "NOMINAL_RANK", "NOMINAL_SEED",
    "NOMINAL_LADDER", "PENALTY",
    "PROCESS_NOISE_FACTORS", "REFINE_ROUNDS", "ROBUST_HORIZON", "EstimatorSetting", "RobustEvaluation",
    "RobustResult", "RobustSearch", "SearchBoxes", "StartShaping", "TorqueBound", "default_delay_cases",
    "robust_config_text",
    "robust_tune", "task_pose",
]


@dataclass(frozen=True)
class RobustEvaluation:
    """One controller (gains and :class:`EstimatorSetting`) over the ensemble of sampled plants.

    ``cost`` is the ``percentile``-th percentile of the steady error (``error_steady``: the largest task error
    over the second half of each run) over the plants, inf if infeasible; ``worst``, ``median`` are of the same
    errors; ``peak_torque`` (the largest commanded torque) and ``saturation_time`` are the largest over the
    plants, ``peak_torque`` also over the delay cases when they ran.
    """

    k: float
    C1: float
    k_fast: float
    C1_fast: float
    setting: EstimatorSetting  # the estimator's bandwidth, process noise and motor-side scale it ran with
    cost: float
    percentile_error: float
    median: float
    worst: float
    peak_torque: float
    saturation_time: float
    feasible: bool
    reason: str = ""
    fast_law: str = "paper"
    #: the largest steady error over the delay cases (:attr:`RobustSearch.delay_cases`); nan when none ran
    delay_worst: float = math.nan
    #: the largest commanded |u_i| / limit_i over the plants (and the delay cases when they ran)
    peak_share: float = math.nan
    #: how far from feasible: 0 when feasible; the delay cases' largest steady error over the bound when that
    #: alone rejects it (> 1; the search moves down it towards feasible controllers); inf otherwise
    violation: float = 0.0
    #: the nominal plant's steady error at the built delay, the median of NOMINAL_DRAWS runs (the last stage of
    #: :attr:`RobustSearch.nominal_error`); nan when not run
    nominal_error: float = math.nan
    #: how far above the nominal plant's bound, in bounds (``nominal_error / bound - 1``); 0 within it or unjudged
    nominal_excess: float = 0.0

    def gains(self) -> tuple[float, float, float, float]:
        return self.k, self.C1, self.k_fast, self.C1_fast

    @property
    def bandwidth(self) -> float | None:
        """The disturbance bandwidth (Hz); None: the loop estimates no disturbance."""
        return self.setting.bandwidth

    @property
    def process_noise(self) -> float:
        """The estimator's process noise (N m, ``[loop.NAME] process_noise``)."""
        return self.setting.process_noise

    @property
    def motor_scale(self) -> float:
        """The motor-side disturbance intensity over the link side's (``[loop.NAME] motor_disturbance_scale``)."""
        return self.setting.motor_scale


@dataclass(frozen=True)
class RobustResult:
    """The robust gains and bandwidth, the configured controller for comparison, and the search."""

    task: str
    loop: str
    best: RobustEvaluation
    configured: RobustEvaluation
    nominal: dict  # metrics of the best controller on the nominal plant (keys of METRICS)
    plants: int
    percentile: float
    horizon: float
    uncertainty: str  # Uncertainty.describe()
    seed: int
    history: tuple[RobustEvaluation, ...] = ()
    fast_law: str = "paper"
    #: the box searched: slow k, C1, fast k, C1 and (with disturbance estimation) the bandwidth
    bounds: tuple[Bound, ...] = ()
    #: the delay cases every feasible controller passed, ((true delay, jitter), ...), and on how many of the
    #: ensemble's plants besides the nominal one they ran
    delay_cases: tuple[tuple[int, bool], ...] = ()
    delay_plants: int = 0
    delay_built: int = 0  # the delay (samples) the controller is built for
    #: the start-up shaping every candidate ran with and the config gets (None: the task's law as configured)
    start: StartShaping | None = None
    torque_bound: TorqueBound | None = None  # the largest torque a feasible controller may command
    #: the link angles the estimator's gain is designed at ([loop.NAME] estimator_pose; None: hanging at rest),
    #: and whether the tuner chose it from the task's path (:func:`task_pose`)
    estimator_pose: tuple[float, ...] | None = None
    pose_chosen: bool = False
    #: the bound on the nominal plant's steady error (the median of NOMINAL_DRAWS runs) of the last stage (None:
    #: not judged), the cheapest controller that stage started from, and the closest to the bound it found
    nominal_bound: float | None = None
    cheapest: RobustEvaluation | None = None
    nominal_closest: RobustEvaluation | None = None

    @property
    def nominal_met(self) -> bool | None:
        """Whether the best controller keeps the nominal plant within :attr:`nominal_bound` (None: not judged)."""
        return None if self.nominal_bound is None else self.best.nominal_excess == 0

    def edges(self) -> list[str]:
        """Notes on tuned values that lie on an edge of their range (within 1 %): the best may lie beyond."""
        e = self.best
        values = {"k": e.k, "C1": e.C1, "fast k": e.k_fast, "fast C1": e.C1_fast, "bandwidth": e.bandwidth,
                  "process noise": e.process_noise, "motor scale": e.motor_scale}
        return [f"{bd.gain}={values[bd.gain]:.4g} is on the {bd.edge(values[bd.gain])} edge of {bd.option} "
                f"[{bd.lo:g}, {bd.hi:g}]" for bd in self.bounds
                if values.get(bd.gain) is not None and bd.edge(values[bd.gain])]

    #: Columns of :meth:`to_csv`.
    CSV_COLUMNS = ("k", "c1", "k_fast", "c1_fast", "fast_law", "disturbance_model", "bandwidth", "process_noise",
                   "motor_scale", "friction_window", "deadzone", "inertial", "cost", "percentile_error", "median", "worst",
                   "peak_torque", "saturation_time", "delay_worst", "nominal_error", "feasible", "reason")

    def to_csv(self, path) -> Path:
        """Every evaluation: the gains ``k``, ``c1``, ``k_fast``, ``c1_fast``; ``fast_law``; ``disturbance_model``
        (``[loop.NAME] disturbance_model``); ``bandwidth`` (Hz,
        empty without
        disturbance estimation); ``process_noise`` (N m, the estimator's); ``motor_scale`` (the motor-side
        disturbance intensity over the link side's); ``friction_window`` (s, the online Coulomb-friction fit's
        window; empty when the friction is not fitted); ``deadzone`` (encoder steps, the residuals' dead zone); ``inertial`` ("adapted" when the link inertial
        parameters are fitted online, else "none"); ``cost`` (the percentile's steady error, m; empty if infeasible);
        ``percentile_error``, ``median``, ``worst`` (steady errors over the plants, m); ``peak_torque`` (N m,
        also over the delay cases) and ``saturation_time`` (s), the largest over the plants; ``delay_worst`` (m, the largest steady error of
        the delay cases; empty when none ran); ``nominal_error`` (m, the nominal plant's steady error at the built
        delay, the median of NOMINAL_DRAWS runs; only the last stage's candidates); ``feasible`` (0/1); ``reason``."""
        path = Path(path)
        with path.open("w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(self.CSV_COLUMNS)
            for e in self.history:
                writer.writerow([f"{e.k:.10g}", f"{e.C1:.10g}", f"{e.k_fast:.10g}", f"{e.C1_fast:.10g}", e.fast_law,
                                 e.setting.model, "" if e.bandwidth is None else f"{e.bandwidth:.10g}",
                                 f"{e.process_noise:.10g}", f"{e.motor_scale:.10g}",
                                 f"{e.setting.friction_window:.10g}" if e.setting.friction == "adapted" else "",
                                 f"{e.setting.deadzone:.10g}", e.setting.inertial,
                                 f"{e.cost:.10g}" if e.feasible else "", f"{e.percentile_error:.10g}",
                                 f"{e.median:.10g}", f"{e.worst:.10g}", f"{e.peak_torque:.10g}",
                                 f"{e.saturation_time:.10g}",
                                 "" if math.isnan(e.delay_worst) else f"{e.delay_worst:.10g}",
                                 "" if math.isnan(e.nominal_error) else f"{e.nominal_error:.10g}", int(e.feasible),
                                 e.reason])
        return path

    def summary(self) -> str:
        p = f"p{self.percentile:g}"

        def line(label, e):
            text = (f"{label:>10}: k={e.k:.4g} C1={e.C1:.4g} fast k={e.k_fast:.4g} C1={e.C1_fast:.4g} "
                    f"({e.fast_law} fast law){e.setting.describe()}  "
                    f"steady error {p} {e.percentile_error:.3g} m, median {e.median:.3g}, worst {e.worst:.3g}, "
                    f"peak torque {e.peak_torque:.4g} N m")
            return text if e.feasible else f"{text}  INFEASIBLE: {e.reason}"

        nominal = self.nominal
        return "\n".join([
            f"robust tune of task '{self.task}' in loop {self.loop}: {self.plants} plants "
            f"({self.uncertainty}; plant samples {self.seed}..{self.seed + self.plants - 1}), {self.horizon:g} s "
            f"runs from rest, cost = {p} of the steady error (max over {self.horizon / 2:g}-{self.horizon:g} s), "
            f"{len(self.history)} controllers evaluated",
            line("configured", self.configured),
            line("robust", self.best),
            f"{'nominal':>10}: the robust controller on the nominal plant: steady error "
            f"{nominal['error_steady']:.3g} m, peak torque {nominal['peak_torque']:.4g} N m "
            f"({nominal['peak_torque_after']:.4g} N m after the start-up transient)",
            *([self.delay_text()] if self.delay_cases else []),
            *([f"{'start':>10}: {self.start.describe()}"] if self.start is not None else []),
            *([f"{'torque':>10}: every run's peak torque at most {self.torque_bound.describe()}"]
              if self.torque_bound is not None else []),
            *([f"{'estimator':>10}: gain designed at the link angles {list(self.estimator_pose)} rad"
               + (" (chosen from the task's path)" if self.pose_chosen else "")] if self.estimator_pose else []),
            *([self.nominal_text()] if self.nominal_bound is not None else []),
            *(f"note: {note}: the best may lie beyond it" for note in self.edges()),
        ])

    def nominal_text(self) -> str:
        """What the last stage (``--nominal-error``) found, one line."""
        p, bound, e = f"p{self.percentile:g}", self.nominal_bound, self.best
        runs = f"the median of {NOMINAL_DRAWS} runs"
        if not self.nominal_met:
            c = self.nominal_closest or e
            return (f"note: no controller kept the nominal plant within {bound:g} ({runs}, --nominal-error): the "
                    f"closest found from the cheapest one, k={c.k:.4g} C1={c.C1:.4g} fast k={c.k_fast:.4g} "
                    f"C1={c.C1_fast:.4g}{c.setting.describe()}, has {c.nominal_error:.3g} there at a {p} of "
                    f"{c.percentile_error:.3g}; the cheapest one ({e.nominal_error:.3g}) is kept")
        c = self.cheapest
        if c is None or c.gains() == e.gains() and c.setting == e.setting:
            return f"{'nominal':>10}: {runs} of the nominal plant {e.nominal_error:.3g}, within {bound:g}"
        return (f"{'nominal':>10}: {runs} of the nominal plant {e.nominal_error:.3g}, within {bound:g}; the "
                f"cheapest controller found (k={c.k:.4g} C1={c.C1:.4g} fast k={c.k_fast:.4g} C1={c.C1_fast:.4g}"
                f"{c.setting.describe()}, {p} {c.percentile_error:.3g}) was above it")

    def delay_text(self) -> str:
        """The delay cases of the robust controller, one line."""
        cases = ", ".join(f"{d}-{d + 1} (jitter)" if j else f"{d}" for d, j in self.delay_cases)
        return (f"{'delays':>10}: the robust controller with a true delay of {cases} samples (built for "
                f"{self.delay_built}) on the nominal plant and {self.delay_plants} of the plants: ok, no error "
                f"status, steady error at most {self.best.delay_worst:.3g} m")


def _log_grid(lo: float, hi: float, count: int, extra) -> tuple[float, ...]:
    """``count`` values log-spaced over ``[lo, hi]`` (4 significant digits) and ``extra``, sorted, unique."""
    return tuple(sorted({float(f"{v:.4g}") for v in np.exp(np.linspace(math.log(lo), math.log(hi), max(count, 2)))}
                        | set(extra)))


@dataclass(frozen=True)
class SearchBoxes:
    """What the robust tuner searches, checked: the gains' box and the estimator's values.

    Built by :meth:`of` from a loop model and :class:`RobustSearch`; every stage of :func:`robust_tune` (and a
    stage run alone, as ``benchmarks/nominal_stage.py`` does) reads its boxes from one of these.

    Attributes
    ----------
    k, c1, fast_k, fast_c1 : (float, float)
        The slow and fast gains' ranges (``C1`` negative).
    grid : int
        Lattice points per axis of the coarse stages.
    bandwidth_range : (float, float) or None
        The disturbance bandwidth's range (Hz); None when the loop estimates no disturbance.
    bandwidths : tuple of float
        ``grid`` bandwidths log-spaced over the range and the configured one; ``(None,)`` without disturbances.
    noise_range : (float, float)
        The process noise's range (N m).
    noises : tuple of float
        ``grid`` process noises log-spaced over the range and the configured one.
    scales : tuple of float
        The motor-side scales tried (``motor_disturbance_scale``).
    windows : tuple of float
        The friction fit's windows tried (s).
    zones : tuple of float
        The residuals' dead zones tried (encoder steps); the configured one alone without quantised encoders.
    inertial : tuple of str
        The online fits of the link inertial parameters tried (``[loop.NAME] inertial``).
    models : tuple of str
        The disturbance models searched (``--disturbance-models``), the loop's own first.
    """

    k: tuple[float, float]
    c1: tuple[float, float]
    fast_k: tuple[float, float]
    fast_c1: tuple[float, float]
    grid: int
    bandwidth_range: tuple[float, float] | None
    bandwidths: tuple
    noise_range: tuple[float, float]
    noises: tuple[float, ...]
    scales: tuple[float, ...]
    windows: tuple[float, ...]
    zones: tuple[float, ...]
    inertial: tuple[str, ...] = ("none",)
    models: tuple[str, ...] = ("constant",)

    @classmethod
    def of(cls, config, model, search: RobustSearch, centre=None) -> "SearchBoxes":
        """The boxes of ``search`` for the loop ``model`` (a loop model of ``config``).

        The default ranges are centred on ``centre``'s configured values (a loop model; default ``model``: the
        tuner's case; a tuned config's stage is centred on the preset's loop), and ``model``'s own values are
        always among those tried. Raises :class:`TuneError` naming the option when a box is bad.
        """
        from fjm_codegen.config.schema import MEASUREMENT_DEADZONE_MAX, friction_window_range

        centre = model if centre is None else centre
        k_lo, k_hi, c_lo, c_hi = _slow_box(search.k_bounds, search.c1_bounds)
        fk_lo, fk_hi, fc_lo, fc_hi = _fast_box(config, model, search.fast_k_bounds, search.fast_c1_bounds)
        grid = search.grid
        estimated = getattr(model, "disturbance", "none") != "none"
        if estimated:
            bw0 = float(centre.disturbance_bandwidth)
            b_lo, b_hi = map(float, search.bandwidth_bounds or (bw0 * BANDWIDTH_FACTORS[0],
                                                                min(bw0 * BANDWIDTH_FACTORS[-1], model.rate / 4)))
            if not (math.isfinite(b_lo) and math.isfinite(b_hi) and 0 < b_lo <= b_hi <= model.rate / 4):
                raise TuneError(f"--bandwidth-bounds: need 0 < LO <= HI <= a quarter of the rate "
                                f"({model.rate / 4:g} Hz), got {b_lo:g}:{b_hi:g}")
            bandwidth_range = (b_lo, b_hi)
            bandwidths = _log_grid(b_lo, b_hi, grid, {float(model.disturbance_bandwidth)})
        else:
            bandwidth_range, bandwidths = None, (None,)
        pn0 = float(centre.process_noise)
        p_lo, p_hi = map(float, search.process_noise_bounds or (pn0 * PROCESS_NOISE_FACTORS[0],
                                                                pn0 * PROCESS_NOISE_FACTORS[-1]))
        if not (math.isfinite(p_lo) and math.isfinite(p_hi) and 0 < p_lo <= p_hi <= 1e6):
            raise TuneError(f"--process-noise-bounds: need 0 < LO <= HI <= 1e6 N m, got {p_lo:g}:{p_hi:g}")
        noises = _log_grid(p_lo, p_hi, grid, {float(model.process_noise)})
        w0, w_own = float(centre.friction_window), float(model.friction_window)
        windows = tuple(sorted(({float(f"{w0 * f:.4g}") for f in FRICTION_WINDOW_FACTORS}
                                if search.friction_windows is None else {float(v) for v in search.friction_windows})
                               | {w_own}))
        w_lo, w_hi = friction_window_range(model.rate)
        bad = [v for v in windows if not w_lo <= v <= w_hi]
        if bad:
            raise TuneError(f"--friction-windows: each must lie in [{w_lo:g}, {w_hi:g}] s (two periods to "
                            f"{w_hi:g} s), got {', '.join(f'{v:g}' for v in bad)}")
        quantised = model.link_encoder_bits is not None or model.motor_encoder_bits is not None
        z_own = float(model.measurement_deadzone)
        zones = tuple(sorted(({float(v) for v in (DEADZONES if search.deadzones is None else search.deadzones)}
                              | {z_own}) if quantised else {z_own}))
        bad = [v for v in zones if not 0 <= v < MEASUREMENT_DEADZONE_MAX]
        if bad:
            raise TuneError(f"--deadzones: each must lie in [0, {MEASUREMENT_DEADZONE_MAX:g}) encoder steps, got "
                            f"{', '.join(f'{v:g}' for v in bad)}")
        sc0 = float(centre.motor_disturbance_scale)
        scales = tuple(sorted(({float(f"{sc0 * f:.4g}") for f in MOTOR_SCALE_FACTORS} if search.motor_scales is None
                               else {float(v) for v in search.motor_scales}) | {float(model.motor_disturbance_scale)}))
        if not all(1e-6 <= v <= 1e6 for v in scales):
            raise TuneError(f"motor_scales: each must lie in [1e-6, 1e6], got {list(scales)}")
        from fjm_codegen.config.schema import INERTIAL_MODES

        own = model.inertial
        if search.inertial is None:
            inertial = ("none", "adapted") if estimated and not config.arm.spatial else (own,)
        else:
            inertial = tuple(dict.fromkeys((own, *search.inertial)))
        bad = [m for m in inertial if m not in INERTIAL_MODES]
        if bad:
            raise TuneError(f"--inertial: each must be one of {', '.join(INERTIAL_MODES)}, got {bad[0]!r}")
        if "adapted" in inertial and not (estimated and not config.arm.spatial):
            raise TuneError('--inertial adapted: needs a loop that estimates disturbances and a planar arm')
        return cls((k_lo, k_hi), (c_lo, c_hi), (fk_lo, fk_hi), (fc_lo, fc_hi), grid, bandwidth_range, bandwidths,
                   (p_lo, p_hi), noises, scales, windows, zones, tuple(sorted(inertial)),
                   tuple(_disturbance_models(search, model, centre)))

    @property
    def estimated(self) -> bool:
        """Whether the loop estimates disturbances (a bandwidth is searched)."""
        return self.bandwidth_range is not None

    @property
    def lo(self) -> np.ndarray:
        """The gains' box in Nelder-Mead's log coordinates ``(log k, log -C1, log k_fast, log -C1_fast)``: low."""
        return np.array([math.log(self.k[0]), math.log(-self.c1[1]), math.log(self.fast_k[0]),
                         math.log(-self.fast_c1[1])])

    @property
    def hi(self) -> np.ndarray:
        """The same, high."""
        return np.array([math.log(self.k[1]), math.log(-self.c1[0]), math.log(self.fast_k[1]),
                         math.log(-self.fast_c1[0])])

    def settings(self, start: EstimatorSetting) -> list[EstimatorSetting]:
        """``start`` at every bandwidth and process noise pair of the grid."""
        return [start.but(bandwidth=bw, process_noise=pn) for bw in self.bandwidths for pn in self.noises]

    def bounds(self) -> tuple[Bound, ...]:
        """The ranges as :class:`fjm_codegen.design.tune.Bound` (the summary's notes on edges)."""
        return (*_slow_bounds(*self.k, *self.c1), Bound("fast k", "--fast-k-bounds", *self.fast_k),
                Bound("fast C1", "--fast-c1-bounds", *self.fast_c1),
                *([Bound("bandwidth", "--bandwidth-bounds", *self.bandwidth_range)] if self.estimated else []),
                Bound("process noise", "--process-noise-bounds", *self.noise_range))


class _RobustProblem:
    """Evaluates controllers over the ensemble; one compiled loop per disturbance bandwidth and process noise."""

    def __init__(self, scenario: Scenario, plants, search: RobustSearch, delay_cases=(), nominal_bound=None):
        """``search`` gives the cost's percentile and bounds and where the runs go; ``delay_cases`` are its
        delay cases resolved for the loop (:func:`default_delay_cases`); ``nominal_bound``, when given, is judged
        on the nominal plant (the last stage's problem, :func:`_nominal_stage`)."""
        self.base, self.plants, self.q = scenario, plants, search.percentile
        self.torque_bound = search.torque_bound
        self._peak_metric = None if self.torque_bound is None else self.torque_bound.metric
        self.delay_cases = tuple(delay_cases)
        self.delay_plants, self.delay_error = search.delay_plants, search.delay_error
        self.nominal_bound = nominal_bound
        self.law = scenario.config.task(scenario.task).fast_law
        self.max_sat, self.workers, self.scheduler = search.max_saturation, search.workers, search.scheduler
        self.history: list[RobustEvaluation] = []
        self._seen: dict = {}  # (gains, setting) -> its evaluation
        task_obj = scenario.config.task(scenario.task)
        reach = reachability(scenario.config.arm, task_obj, scenario.horizon)
        self._judge = (task_scale(scenario.config.arm, task_obj), reach is None or reach.reachable)
        from tqdm import tqdm

        self.bar = tqdm(desc=f"robust tune {scenario.task}", unit="run", disable=not progress_enabled(search.progress),
                        leave=False)

    def scenario(self, setting: EstimatorSetting) -> Scenario:
        """The base scenario with the loop's estimator set to ``setting``."""
        model = self.base.loop.model
        new = setting.on(model)
        if new is model:
            return self.base
        cfg = dataclasses.replace(self.base.config, loops={**self.base.config.loops, model.name: new})
        return dataclasses.replace(self.base, config=cfg).replace(loop=new)

    def evaluate(self, points, setting: EstimatorSetting | None = None) -> list[RobustEvaluation]:
        """Controllers ``points`` (M, 4) at one estimator ``setting`` (None: the loop's), every one over every
        plant (one batch of runs). A controller this problem has already run (the same gains and setting) is
        not run again: its evaluation is returned, and :attr:`history` holds each controller once."""
        points = np.atleast_2d(np.asarray(points, dtype=float))
        setting = EstimatorSetting.of(self.base.loop.model) if setting is None else setting
        keys = [(tuple(map(float, g)), setting) for g in points]
        new = list(dict.fromkeys(k for k in keys if k not in self._seen))
        if new:
            for key, e in zip(new, self._run(np.array([k[0] for k in new]), setting)):
                self._seen[key] = e
        return [self._seen[k] for k in keys]

    def _run(self, points: np.ndarray, setting: EstimatorSetting) -> list[RobustEvaluation]:
        """:meth:`evaluate` of controllers not run before."""
        from fjm_codegen.design.sweep import evaluate_points

        m, count = points.shape[0], len(self.plants)
        spec = self.scenario(setting)
        try:
            closed_loop(spec)  # builds the stateful controller for this setting
        except (ValueError, np.linalg.LinAlgError) as exc:  # its estimator cannot be designed there
            reason = f"no estimator at{setting.describe()} ({str(exc).splitlines()[0][:80]})"
            out = [RobustEvaluation(*map(float, g), setting, math.inf, math.inf, math.inf, math.inf, math.nan,
                                    math.nan, False, reason, self.law, violation=math.inf)
                   for g in points]
            self.history += out
            return out
        metrics, diverged = evaluate_points(
            spec, np.repeat(points, count, axis=0), np.tile(self.plants.theta, (m, 1)), workers=self.workers,
            scheduler=self.scheduler, progress=False, seeds=np.tile(self.plants.seeds, m),
            encoder_noise=self.plants.encoder_noise)
        self.bar.update(m * count)
        out = []
        horizon = self.base.horizon
        for i, g in enumerate(points):
            rows, div = metrics[i * count:(i + 1) * count], diverged[i * count:(i + 1) * count]
            err = rows[:, _I["error_steady"]]
            verdicts = [classify(dict(zip(METRICS, r)), horizon, *self._judge) for r in rows]
            sat = float(np.max(rows[:, _I["saturation_time"]]))
            reason = ""
            if div.any():
                reason = f"{int(div.sum())} of {count} plants diverged"
            elif any(v != "ok" for v in verdicts):
                bad = sorted({v for v in verdicts if v != "ok"})
                reason = f"{sum(v != 'ok' for v in verdicts)} of {count} plants {'/'.join(bad)}"
            elif np.any(rows[:, _I["bad_status"]] > 0):
                reason = f"error status on {int(np.sum(rows[:, _I['bad_status']] > 0))} of {count} plants"
            elif sat > self.max_sat:
                reason = f"at the torque limit for {sat:.3g} s > {self.max_sat:g} s"
            peak = float(np.max(rows[:, _I["peak_torque"]]))
            share = float(np.max(rows[:, _I["peak_torque_share"]]))
            violation = math.inf if reason else 0.0
            bound = self.torque_bound
            judged = None if bound is None else share if bound.share else peak
            if not reason and bound is not None and judged > bound.value:
                # graded, as the delay cases' error bound: the search can walk down the peak
                reason, violation = f"peak torque {bound.text(judged)} > {bound.describe()}", judged / bound.value
            finite = np.where(np.isfinite(err), err, np.inf)
            q = float(np.percentile(finite, self.q)) if np.all(np.isfinite(finite)) else math.inf
            out.append(RobustEvaluation(*map(float, g), setting, math.inf if reason else q, q,
                                        float(np.median(finite)), float(np.max(finite)), peak, sat, not reason,
                                        reason, self.law, violation=violation, peak_share=share))
        out = self._delays(spec, points, out)
        out = self._nominal(spec, points, out)
        self.history += out
        return out

    def _nominal(self, spec: Scenario, points: np.ndarray, out: list[RobustEvaluation]) -> list[RobustEvaluation]:
        """The controllers still feasible on the nominal plant at the built delay, judged against
        :attr:`nominal_bound`: the median steady error of :data:`NOMINAL_DRAWS` runs (the loop's own measurement,
        then :data:`NOMINAL_DITHER` more) and how far above the bound it is; a run that is not ``ok`` rejects the
        controller."""
        from fjm_codegen.design.sweep import evaluate_points
        from fjm_codegen.model.plant import nominal_theta

        alive = [i for i, e in enumerate(out) if e.feasible]
        if self.nominal_bound is None or not alive:
            return out
        m, n, extra = len(alive), self.base.config.arm.n, NOMINAL_DRAWS - 1
        theta = nominal_theta(n)[None, :]
        runs = [evaluate_points(spec, points[alive], np.tile(theta, (m, 1)), workers=self.workers,
                                scheduler=self.scheduler, progress=False)]
        if extra:
            seeds = np.arange(NOMINAL_SEED, NOMINAL_SEED + extra)
            runs.append(evaluate_points(spec, np.repeat(points[alive], extra, axis=0), np.tile(theta, (m * extra, 1)),
                                        workers=self.workers, scheduler=self.scheduler, progress=False,
                                        seeds=np.tile(seeds, m), encoder_noise=NOMINAL_DITHER))
        self.bar.update(m * NOMINAL_DRAWS)
        out = list(out)
        for j, i in enumerate(alive):
            rows = [runs[0][0][j], *(runs[1][0][j * extra:(j + 1) * extra] if extra else [])]
            div = [runs[0][1][j], *(runs[1][1][j * extra:(j + 1) * extra] if extra else [])]
            errs = [math.inf if d else float(r[_I["error_steady"]]) for r, d in zip(rows, div)]
            verdicts = ["diverged" if d else classify(dict(zip(METRICS, r)), self.base.horizon, *self._judge)
                        for r, d in zip(rows, div)]
            err = float(np.median(errs))
            bad = sorted({v for v in verdicts if v != "ok"})
            if bad or any(r[_I["bad_status"]] > 0 for r in rows):
                why = "/".join(bad) if bad else "error status"
                out[i] = dataclasses.replace(out[i], nominal_error=err, feasible=False, cost=math.inf,
                                             reason=f"nominal plant: {why}", violation=math.inf)
                continue
            excess = max(0.0, err / self.nominal_bound - 1.0)
            out[i] = dataclasses.replace(out[i], nominal_error=err, nominal_excess=excess)
        return out

    def _delays(self, spec: Scenario, points: np.ndarray, out: list[RobustEvaluation]) -> list[RobustEvaluation]:
        """The controllers still feasible, run with the torque's true delay off the built one
        (:attr:`RobustSearch.delay_cases`) on the nominal plant and the first ``delay_plants`` of the ensemble;
        a non-ok verdict, an error status or a steady error above ``delay_error`` in any case rejects one."""
        import dataclasses

        from fjm_codegen.design.sweep import evaluate_points
        from fjm_codegen.model.plant import nominal_theta

        alive = [i for i, e in enumerate(out) if e.feasible]
        if not self.delay_cases or not alive:
            return out
        pts = points[alive]
        m, n = len(alive), self.base.config.arm.n
        count = min(self.delay_plants, len(self.plants.seeds))
        groups = [(nominal_theta(n)[None, :], None, 0.0)]  # the nominal plant, the loop's own noise
        if count:
            groups.append((self.plants.theta[:count], self.plants.seeds[:count], self.plants.encoder_noise))
        worst = np.zeros(m)
        peaks = np.array([out[i].peak_torque for i in alive], dtype=float)
        shares = np.array([out[i].peak_share for i in alive], dtype=float)
        bound = self.torque_bound
        judged = lambda j: shares[j] if bound.share else peaks[j]  # noqa: E731
        reasons = [""] * m
        graded = [True] * m  # rejected, if at all, by the steady-error bound alone
        for delay, jitter in self.delay_cases:
            label = f"delay {delay}" + (f"-{delay + 1} (jitter)" if jitter else "")
            case = spec.replace(plant_delay=delay, delay_jitter=jitter)
            for theta, seeds, noise in groups:
                k = theta.shape[0]
                metrics, diverged = evaluate_points(
                    case, np.repeat(pts, k, axis=0), np.tile(theta, (m, 1)), workers=self.workers,
                    scheduler=self.scheduler, progress=False, encoder_noise=noise,
                    seeds=None if seeds is None else np.tile(seeds, m))
                self.bar.update(m * k)
                for j in range(m):
                    rows, div = metrics[j * k:(j + 1) * k], diverged[j * k:(j + 1) * k]
                    err = np.where(div, np.inf, rows[:, _I["error_steady"]])
                    worst[j] = max(worst[j], float(np.max(err)))
                    peaks[j] = max(peaks[j], float(np.max(rows[:, _I["peak_torque"]])))
                    shares[j] = max(shares[j], float(np.max(rows[:, _I["peak_torque_share"]])))
                    if reasons[j]:
                        continue
                    verdicts = [classify(dict(zip(METRICS, r)), self.base.horizon, *self._judge) for r in rows]
                    if div.any() or any(v != "ok" for v in verdicts):
                        bad = sorted({"diverged" if d else v for v, d in zip(verdicts, div) if d or v != "ok"})
                        reasons[j], graded[j] = f"{label}: {'/'.join(bad)}", False
                    elif np.any(rows[:, _I["bad_status"]] > 0):
                        reasons[j], graded[j] = f"{label}: error status", False
                    elif self.delay_error is not None and np.max(err) > self.delay_error:
                        reasons[j] = f"{label}: steady error {np.max(err):.3g} > {self.delay_error:g}"
                    elif bound is not None and judged(j) > bound.value:
                        reasons[j] = f"{label}: peak torque {bound.text(judged(j))} > {bound.describe()}"
        out = list(out)
        for j, i in enumerate(alive):
            e = out[i]
            grades = [worst[j] / self.delay_error if self.delay_error is not None else 0.0,
                      judged(j) / bound.value if bound is not None else 0.0]
            violation = 0.0 if not reasons[j] else max(grades) if graded[j] else math.inf
            out[i] = dataclasses.replace(e, delay_worst=worst[j], peak_torque=float(peaks[j]),
                                         peak_share=float(shares[j]),
                                         feasible=not reasons[j], cost=math.inf if reasons[j] else e.cost,
                                         reason=reasons[j], violation=violation)
        return out


#: Rounds of :func:`_refine_bandwidth`: each halves the log-interval around the best bandwidth.
REFINE_ROUNDS = 3


def _refine_bandwidth(prob: _RobustProblem, best: RobustEvaluation, bandwidths, by_cost) -> RobustEvaluation:
    """The best controller's gains at bandwidths between its own and its neighbours on the grid: the
    geometric midpoints on either side, then around the better of the three, :data:`REFINE_ROUNDS` times
    (at the best one's process noise)."""
    if best.bandwidth is None or not math.isfinite(best.violation):
        return best
    grid = sorted(bandwidths)
    i = grid.index(best.bandwidth) if best.bandwidth in grid else None
    if i is None:
        return best
    lo = grid[i - 1] if i > 0 else grid[0]
    hi = grid[i + 1] if i + 1 < len(grid) else grid[-1]
    step_lo, step_hi = math.log(best.bandwidth / lo) / 2, math.log(hi / best.bandwidth) / 2
    for _ in range(REFINE_ROUNDS):
        centre = best.bandwidth
        tried = [float(f"{centre * math.exp(-step_lo):.4g}"), float(f"{centre * math.exp(step_hi):.4g}")]
        for bw in tried:
            if bw != centre:
                best = min([best, *prob.evaluate([best.gains()], best.setting.but(bandwidth=bw))], key=by_cost)
        step_lo, step_hi = (step_lo / 2, step_hi / 2) if best.bandwidth == centre else (
            (step_lo / 2, step_lo / 2) if best.bandwidth < centre else (step_hi / 2, step_hi / 2))
    return best


def _nelder_mead(prob: _RobustProblem, best: RobustEvaluation, lo, hi, grid: int, budget: int,
                 by_cost) -> RobustEvaluation:
    """All four gains from ``best``'s by bounded Nelder-Mead in log coordinates (at most ``budget`` controllers),
    at ``best``'s bandwidth, process noise and motor-side scale; the best of ``best`` and those tried."""
    if not (math.isfinite(best.violation) and budget):
        return best
    setting = best.setting
    cache: dict = {}

    def gains_of(z):
        z = np.clip(z, lo, hi)
        return [math.exp(z[0]), -math.exp(z[1]), math.exp(z[2]), -math.exp(z[3])]

    def cost(z):
        key = tuple(round(float(v), 10) for v in np.clip(z, lo, hi))
        if key not in cache:
            cache[key] = prob.evaluate([gains_of(z)], setting)[0]
        e = cache[key]
        # a controller rejected by the delay cases' error bound alone costs more than any feasible one and less
        # the nearer it comes to the bound: the simplex can walk into the feasible set; one above the nominal
        # plant's bound costs more than any within it, the less the nearer it comes
        if e.feasible:
            return e.cost if not e.nominal_excess else NOMINAL_RANK + min(e.nominal_excess, PENALTY / 2)
        return PENALTY + e.violation if math.isfinite(e.violation) else 1e300

    z0 = np.clip([math.log(best.k), math.log(-best.C1), math.log(best.k_fast), math.log(-best.C1_fast)], lo, hi)
    step = (hi - lo) / (grid - 1) / 2
    simplex = np.array([z0] + [np.clip(z0 + step * np.eye(4)[i], lo, hi) for i in range(4)])
    minimize(cost, z0, method="Nelder-Mead", bounds=list(zip(lo, hi)),
             options={"initial_simplex": simplex, "maxfev": budget, "xatol": 1e-3, "fatol": 1e-12})
    return min([best, *cache.values()], key=by_cost)


def _settings_pass(prob: _RobustProblem, best: RobustEvaluation, boxes: SearchBoxes, by_cost) -> RobustEvaluation:
    """``best``'s gains at every bandwidth and process noise pair of ``boxes`` (the rest of its setting kept)."""
    start, gains = best.setting, best.gains()
    for other in boxes.settings(start):
        if other != start:
            best = min([best, *prob.evaluate([gains], other)], key=by_cost)
    return best


def _gains_stage(prob: _RobustProblem, best: RobustEvaluation, boxes: SearchBoxes, budget: int,
                 by_cost) -> RobustEvaluation:
    """The gains at ``best``'s setting: the fast ones on a ``grid x grid`` lattice (slow ones as they are), the
    slow ones on a lattice and the diagonal ``k = -C1`` (the best fast ones), then Nelder-Mead over all four
    (:func:`_nelder_mead`, ``budget`` controllers)."""
    at, grid = best.setting, boxes.grid
    (fk_lo, fk_hi), (fc_lo, fc_hi) = boxes.fast_k, boxes.fast_c1
    fa_k = np.exp(np.linspace(math.log(fk_lo), math.log(fk_hi), grid))
    fa_c = -np.exp(np.linspace(math.log(-fc_hi), math.log(-fc_lo), grid))
    best = min([best, *prob.evaluate([[best.k, best.C1, kf, cf] for kf in fa_k for cf in fa_c], at)], key=by_cost)
    lo, hi = boxes.lo, boxes.hi
    axes = [np.linspace(lo[i], hi[i], grid) for i in range(2)]
    pts = [(math.exp(a), -math.exp(b)) for a in axes[0] for b in axes[1]]
    d_lo, d_hi = max(lo[0], lo[1]), min(hi[0], hi[1])
    if d_lo < d_hi:
        pts += [(math.exp(d), -math.exp(d)) for d in np.linspace(d_lo, d_hi, grid)]
    best = min([best, *prob.evaluate([[k, c, best.k_fast, best.C1_fast] for k, c in pts], at)], key=by_cost)
    return _nelder_mead(prob, best, lo, hi, grid, budget, by_cost)


def _estimator_stage(prob: _RobustProblem, best: RobustEvaluation, boxes: SearchBoxes, budget: int,
                     by_cost) -> RobustEvaluation:
    """With the tuned gains: every bandwidth and process noise pair again, the bandwidth refined between the best
    and its neighbours (:func:`_refine_bandwidth`); then the motor-side scales with each process noise at that
    bandwidth, and when that moves the estimator, Nelder-Mead once more there (half the ``budget``) and the
    bandwidth refined again."""
    best = _settings_pass(prob, best, boxes, by_cost)
    if not boxes.estimated:
        return best
    best = _refine_bandwidth(prob, best, boxes.bandwidths, by_cost)
    if len(boxes.scales) < 2:
        return best
    before = best.motor_scale
    for sc in boxes.scales:
        for pn in boxes.noises:
            if sc != before:
                best = min([best, *prob.evaluate([best.gains()], best.setting.but(process_noise=pn, motor_scale=sc))],
                           key=by_cost)
    return _retune(prob, best, best.setting.but(motor_scale=before), boxes, budget, by_cost)


def _retune(prob: _RobustProblem, best: RobustEvaluation, before: EstimatorSetting, boxes: SearchBoxes, budget: int,
            by_cost) -> RobustEvaluation:
    """When a stage moved the estimator off ``before``: Nelder-Mead over the gains once more there (half the
    ``budget``) and the bandwidth refined; else ``best`` as it is."""
    if best.setting == before:
        return best
    best = _nelder_mead(prob, best, boxes.lo, boxes.hi, boxes.grid, budget // 2, by_cost)
    if boxes.estimated:
        best = _refine_bandwidth(prob, best, sorted(set(boxes.bandwidths) | {best.bandwidth}), by_cost)
    return best


def _window_stage(prob: _RobustProblem, best: RobustEvaluation, boxes: SearchBoxes, by_cost) -> RobustEvaluation:
    """With the friction fitted, the fit's windows with the tuned gains and estimator."""
    if best.setting.friction != "adapted":
        return best
    start = best.setting
    for w in boxes.windows:
        if w != start.friction_window:
            best = min([best, *prob.evaluate([best.gains()], start.but(friction_window=w))], key=by_cost)
    return best


def _inertial_stage(prob: _RobustProblem, best: RobustEvaluation, boxes: SearchBoxes, budget: int,
                    by_cost) -> RobustEvaluation:
    """The online fit of the link inertial parameters on (or off) with the tuned gains and estimator; when that
    moves the estimator, Nelder-Mead once more there (half the ``budget``) and the bandwidth refined."""
    before = best.setting
    for mode in boxes.inertial:
        if mode != before.inertial:
            best = min([best, *prob.evaluate([best.gains()], before.but(inertial=mode))], key=by_cost)
    return _retune(prob, best, before, boxes, budget, by_cost)


def _deadzone_stage(prob: _RobustProblem, best: RobustEvaluation, boxes: SearchBoxes, budget: int,
                    by_cost) -> RobustEvaluation:
    """With quantised encoders, the residuals' dead zones with the tuned gains, each at every bandwidth of the
    grid; when that moves the estimator, Nelder-Mead once more there (half the ``budget``) and the bandwidth
    refined."""
    if len(boxes.zones) < 2:
        return best
    before = best.setting
    for zone in boxes.zones:
        for bw in (boxes.bandwidths if boxes.estimated else [before.bandwidth]):
            other = before.but(deadzone=zone, bandwidth=bw)
            if other != before:
                best = min([best, *prob.evaluate([best.gains()], other)], key=by_cost)
    return _retune(prob, best, before, boxes, budget, by_cost)


def _search(prob: _RobustProblem, start: RobustEvaluation, boxes: SearchBoxes, budget: int,
            by_cost) -> RobustEvaluation:
    """Stages 1-7 of :func:`robust_tune` from ``start`` (an evaluated controller) in one problem: the estimator
    at the start's gains, the gains, the estimator again, the friction fit's window, the fit of the link inertial
    parameters, the dead zones."""
    best = _settings_pass(prob, start, boxes, by_cost)  # 1
    best = _gains_stage(prob, best, boxes, budget, by_cost)  # 2-4
    best = _estimator_stage(prob, best, boxes, budget, by_cost)  # 5
    best = _window_stage(prob, best, boxes, by_cost)  # 6
    best = _inertial_stage(prob, best, boxes, budget, by_cost)  # 6b
    return _deadzone_stage(prob, best, boxes, budget, by_cost)  # 7


#: Bandwidths of the last stage (``--nominal-error``, :func:`_nominal_stage`): this many log-spaced from the
#: bottom of the searched range to the cheapest controller's own.
NOMINAL_LADDER = 8


def _nominal_stage(prob: _RobustProblem, start: RobustEvaluation, boxes: SearchBoxes,
                   budget: int) -> tuple[RobustEvaluation, RobustEvaluation]:
    """The last stage of a search with a bound on the nominal plant (``prob.nominal_bound``), from ``start``, the
    cheapest controller found: when it is above the bound, its gains with each disturbance model of ``boxes``
    at :data:`NOMINAL_LADDER` bandwidths from the bottom of ``boxes``' range up to its own, each with every dead
    zone of ``boxes``; the motor-side scales with each process noise and each online inertial fit at the best of
    those; Nelder-Mead over the gains there (half the ``budget``) and the bandwidth refined, all ranked by
    (violation, excess over the bound, cost). Returns the controller to keep (the cheapest within the bound, else
    ``start`` as judged here) and the closest to the bound found.

    The disturbance model is searched here because it sets what the encoders' steps cost the nominal plant: a
    ``link_ramp`` estimator, which also tracks the disturbance's rate, passes more of the quantisation to the
    torque than a ``constant`` one at the same bandwidth and process noise."""
    by_bound = lambda e: (e.violation, e.nominal_excess, e.cost)  # noqa: E731
    first = prob.evaluate([start.gains()], start.setting)[0]
    if not first.feasible or first.nominal_excess == 0:
        return first, first
    best, bw0 = first, first.bandwidth
    b_lo = boxes.bandwidth_range[0] if boxes.estimated else bw0
    ladder = [None] if bw0 is None else sorted(
        {float(f"{v:.4g}") for v in np.exp(np.linspace(math.log(min(b_lo, bw0)), math.log(bw0), NOMINAL_LADDER))}
        | {bw0})
    models = dict.fromkeys((first.setting.model, *boxes.models))
    for kind in models:
        for bw in ladder:
            for zone in boxes.zones:
                other = first.setting.but(model=kind, bandwidth=bw, deadzone=zone)
                if other != first.setting:
                    best = min([best, *prob.evaluate([first.gains()], other)], key=by_bound)
    at = best.setting
    for sc in boxes.scales:
        for pn in boxes.noises:
            for fit in dict.fromkeys((at.inertial, *boxes.inertial)):
                other = at.but(motor_scale=sc, process_noise=pn, inertial=fit)
                if other != at:
                    best = min([best, *prob.evaluate([best.gains()], other)], key=by_bound)
    best = _nelder_mead(prob, best, boxes.lo, boxes.hi, boxes.grid, budget // 2, by_bound)
    if bw0 is not None:
        best = _refine_bandwidth(prob, best, sorted(set(ladder) | {best.bandwidth}), by_bound)
    if best.feasible and best.nominal_excess == 0:
        return best, best
    return first, best


def task_pose(scenario: Scenario, model, gains) -> tuple[float, ...] | None:
    """Link angles to design the loop's estimator at: :func:`fjm_codegen.law.estimator.choose_pose` over the
    path of the task's second half, from one run of the law with ``gains`` on the nominal plant with the
    exact state (no loop; the path the task asks for, not one through the loop's noise). None when that run
    does not track (its steady error above a tenth of the task's scale) or no pose gives a stable estimator.
    """
    from fjm_codegen.law.estimator import choose_pose

    free = scenario.replace(loop=None, rate=None)
    run = closed_loop(free).trajectory(np.asarray(gains, dtype=float))
    task_obj = scenario.config.task(scenario.task)
    scale = task_scale(scenario.config.arm, task_obj)
    if not run["metrics"]["error_steady"] <= 0.1 * scale:
        return None
    n = scenario.config.arm.n
    path = run["y"][run["t"] >= scenario.horizon / 2, :n]
    try:
        return choose_pose(scenario.config.arm, model, path)[0]
    except np.linalg.LinAlgError:
        return None


def _check_search(search: RobustSearch, model) -> tuple[tuple[int, bool], ...]:
    """Raises :class:`TuneError` naming the first bad option of ``search`` for the loop ``model``; returns the
    delay cases resolved for the loop."""
    from fjm_codegen.config.schema import DISTURBANCE_MODELS, FRICTION_MODES
    from fjm_codegen.sim.loop import MAX_PLANT_DELAY

    if search.monte_carlo < 1:
        raise TuneError(f"--monte-carlo: must be at least 1, got {search.monte_carlo}")
    if not 0 < search.percentile <= 100:
        raise TuneError(f"--percentile: must lie in (0, 100], got {search.percentile:g}")
    if search.grid < 2 or search.max_evaluations < 0:
        raise TuneError("--grid must be >= 2 and --max-evaluations >= 0")
    if search.delay_plants < 0:
        raise TuneError(f"--delay-plants: must be >= 0, got {search.delay_plants}")
    if search.delay_error is not None and not search.delay_error > 0:
        raise TuneError(f"--delay-error: must be > 0, got {search.delay_error:g}")
    if search.nominal_error is not None and not search.nominal_error > 0:
        raise TuneError(f"--nominal-error: must be > 0 (inf: not judged), got {search.nominal_error:g}")
    delay_cases = default_delay_cases(model.delay) if search.delay_cases is None else tuple(search.delay_cases)
    for delay, jitter in delay_cases:
        if not 0 <= delay <= MAX_PLANT_DELAY - (1 if jitter else 0):
            raise TuneError(f"delay_cases: a true delay of {delay} samples{' with jitter' if jitter else ''} is "
                            f"outside what the loop engine holds (0 to {MAX_PLANT_DELAY})")
    estimated = getattr(model, "disturbance", "none") != "none"
    if search.friction is not None and search.friction not in FRICTION_MODES:
        raise TuneError(f"--friction: must be one of {', '.join(FRICTION_MODES)}, got {search.friction!r}")
    if search.friction == "adapted" and not estimated:
        raise TuneError('--friction adapted: the loop estimates no disturbance (disturbance = "none")')
    for m in search.disturbance_models or ():
        if m not in DISTURBANCE_MODELS:
            raise TuneError(f"--disturbance-models: each must be one of {', '.join(DISTURBANCE_MODELS)}, got {m!r}")
    return delay_cases


def _disturbance_models(search: RobustSearch, model, centre=None) -> list[str]:
    """The disturbance models searched, the loop's own first when it is among them; by default ``centre``'s (a
    loop model; default ``model``) and :data:`FOLLOWING_DISTURBANCE_MODELS`."""
    estimated = getattr(model, "disturbance", "none") != "none"
    centre = model if centre is None else centre
    default = (centre.disturbance_model, model.disturbance_model,
               *(FOLLOWING_DISTURBANCE_MODELS if estimated else ()))
    models = list(dict.fromkeys(search.disturbance_models or default))
    if model.disturbance_model in models:
        models.remove(model.disturbance_model)
        models.insert(0, model.disturbance_model)
    if not estimated and models != [model.disturbance_model]:
        raise TuneError("--disturbance-models: the loop estimates no disturbance (disturbance = \"none\")")
    return models


def robust_tune(scenario: Scenario, uncertainty, search: RobustSearch = RobustSearch()) -> RobustResult:
    """Tune all four gains, the disturbance bandwidth and the estimator's process noise of a loop's stateful
    controller for an ensemble.

    Parameters
    ----------
    scenario : Scenario
        Config, task, loop model (required), horizon (10 s is the documented choice) and RK4 step.
    uncertainty : Uncertainty
        What the plants may be (:class:`fjm_codegen.config.uncertainty.Uncertainty`).
    search : RobustSearch
        The ensemble's size and seed, the cost's percentile, the search boxes and effort, where it runs.

    Raises
    ------
    TuneError
        A bad option (the message names it), or no feasible controller in the box.

    Notes
    -----
    A controller is feasible when no plant diverges, every plant's verdict is ``ok``, no controller call returns
    an error status and no plant rides the torque limit for longer than ``max_saturation``; and, run with the
    true delays of ``delay_cases`` on the nominal plant and ``delay_plants`` of the ensemble, none diverges,
    every verdict is ``ok``, no call returns an error status and no steady error exceeds ``delay_error``.

    The boxes are a :class:`SearchBoxes`. The search (:func:`_search`), in one problem per estimator pose and
    fast law: the configured controller; the bandwidths and process noises (``grid`` of each log-spaced over its
    range, every pair, configured gains); the fast gains on a ``grid x grid`` lattice; the slow gains on a
    lattice and the diagonal ``k = -C1``; Nelder-Mead over all four gains in log coordinates; a last pass over
    the pairs with the tuned gains, the bandwidth refined between the best and its neighbours
    (:func:`_refine_bandwidth`), and the motor-side scales; the friction fit's windows; the online fit of the link
    inertial parameters on and off; the dead zones. The
    fast laws are both searched with ``search_fast_law``, the estimator poses with ``choose_pose``; then the same
    stages once for each further disturbance model of ``search.disturbance_models``, started from the best
    controller so far (its gains, estimator setting, pose and fast law). With ``search.nominal_error``, a last
    stage from the cheapest controller towards the nominal plant's bound (:func:`_nominal_stage`). The result
    never costs more than the configured controller. Every stage runs its controllers x plants as one batch of
    runs, and no controller runs twice in one problem.
    """
    scenario.only(GRID_FIELDS, "the tuner")
    model = scenario.loop.model
    if model is None:
        raise TuneError("--monte-carlo: robust tuning runs in a loop model: give --loop NAME")
    delay_cases = _check_search(search, model)
    if uncertainty.payload[1] > 0:
        raise TuneError("uncertainty.payload: the robust tuner does not yet sample a tip payload; "
                        "leave it out (the robustness report runs the payload step separately)")
    config, task = scenario.config, scenario.task
    task_obj = config.task(task)
    if task_obj.kind == "joint_velocity":
        raise TuneError(f"task.{task}: a joint_velocity task has no slow gain k to tune")
    if search.start is not None:
        search.start.check(config, task)
        config = search.start.apply(config, task)
        task_obj = config.task(task)
        scenario = dataclasses.replace(scenario, config=config)
    boxes = SearchBoxes.of(config, model, search)
    setting0 = EstimatorSetting.of(model).but(friction=candidate_friction(search.friction, model, uncertainty))
    from fjm_codegen.model.plant import sample_plants

    fast = scenario.fast_default or task_obj.fast
    scenario = scenario.replace(fast=fast)

    # the estimator's design pose: the loop's, and when it names none, a pose of the task's path besides
    # the hanging one (each searched in full; the better is kept)
    variants = [(model.estimator_pose, False)]
    if search.choose_pose and model.estimator_pose is None:
        pose = task_pose(scenario, model, [task_obj.slow.k, task_obj.slow.C1, fast.k, fast.C1])
        if pose is not None:
            variants.append((pose, True))
    plants = sample_plants(uncertainty, search.monte_carlo, search.seed)
    laws = [task_obj.fast_law] + ([law for law in ("paper", "corrected") if law != task_obj.fast_law]
                                  if search.search_fast_law else [])
    models = list(boxes.models)
    # feasible controllers within the nominal plant's bound by cost, then the feasible ones nearest to that bound;
    # before any is feasible, the ones nearest to the delay cases' bound
    by_cost = lambda e: (e.violation, e.nominal_excess, e.cost)  # noqa: E731
    g = task_obj.slow
    outcomes, history, first = [], [], None
    # the first model: every estimator pose and fast law from the configured gains; each later model once,
    # from the best controller so far (its gains, estimator setting, pose and law), in the same boxes
    runs = [(models[0], v, law) for v in variants for law in laws] + [(m, None, None) for m in models[1:]]
    for kind, variant, law in runs:
        if variant is None:
            so_far, law, _, pose, chosen = min(outcomes, key=lambda o: by_cost(o[0]))
            start_gains, start_setting = list(so_far.gains()), so_far.setting.but(model=kind)
        else:
            (pose, chosen), start_gains = variant, [g.k, g.C1, fast.k, fast.C1]
            start_setting = setting0.but(model=kind)
        model_v = dataclasses.replace(model, estimator_pose=pose, disturbance_model=kind)
        cfg_law = dataclasses.replace(config, tasks={**config.tasks, task: dataclasses.replace(task_obj,
                                                                                               fast_law=law)},
                                      loops={**config.loops, model.name: model_v})
        prob = _RobustProblem(dataclasses.replace(scenario, config=cfg_law).replace(loop=model_v), plants,
                              search, delay_cases)
        try:
            configured = prob.evaluate([start_gains], start_setting)[0]
            best = _search(prob, configured, boxes, search.max_evaluations, by_cost)
        finally:
            prob.bar.close()
        history += prob.history
        first = first or configured  # the configured controller (the first run's start)
        outcomes.append((best, law, prob, pose, chosen))
    best, law, prob, pose, chosen = min(outcomes, key=lambda o: by_cost(o[0]))
    if not best.feasible:
        reasons = "; ".join(sorted({e.reason for e in history if not e.feasible}))
        raise TuneError(f"no controller in the box is feasible on every plant ({reasons})")
    # 8. with a bound on the nominal plant, the cheapest controller within it found from the cheapest one
    cheapest, closest = best, None
    if search.nominal_error is not None:
        stage = _RobustProblem(prob.base, plants, search, delay_cases, nominal_bound=search.nominal_error)
        try:
            best, closest = _nominal_stage(stage, best, boxes, search.max_evaluations)
        finally:
            stage.bar.close()
        history += stage.history
        cheapest = stage.history[0]  # the cheapest controller, judged on the nominal plant
    nominal_loop = closed_loop(prob.scenario(best.setting))
    m, _ = nominal_loop.evaluate(np.array([best.gains()]), workers=1)
    return RobustResult(task=task, loop=model.name, best=best, configured=first,
                        nominal=dict(zip(METRICS, m[0].tolist())), plants=search.monte_carlo,
                        percentile=search.percentile, horizon=scenario.horizon, uncertainty=uncertainty.describe(),
                        seed=search.seed, history=tuple(history), fast_law=law, bounds=boxes.bounds(),
                        delay_cases=delay_cases, delay_plants=min(search.delay_plants, search.monte_carlo),
                        delay_built=model.delay, estimator_pose=pose, pose_chosen=chosen, start=search.start,
                        torque_bound=search.torque_bound, nominal_bound=search.nominal_error,
                        cheapest=cheapest, nominal_closest=closest)


def robust_config_text(source: str | Path, result: RobustResult) -> str:
    """The TOML of ``source`` with the robust gains in the task and the bandwidth in ``[loop.NAME]``."""
    from fjm_codegen.config.write import update_text

    text = Path(source).read_text(encoding="utf-8")
    e, c = result.best, result.configured
    updates = {f"task.{result.task}": {"slow": {"k": float(f"{e.k:.10g}"), "C1": float(f"{e.C1:.10g}")},
                                       "fast": {"k": float(f"{e.k_fast:.10g}"), "C1": float(f"{e.C1_fast:.10g}")}}}
    table = tomllib.loads(text)
    if result.fast_law != table["task"][result.task].get("fast_law", "paper"):
        updates[f"task.{result.task}"]["fast_law"] = result.fast_law
    # against the source's loop: the configured controller ran with the first model searched, not the source's
    source_loop = table.get("loop", {}).get(result.loop, {})
    keys = e.setting.loop_keys(c.setting.but(model=source_loop.get("disturbance_model", "constant"),
                                             friction=source_loop.get("friction", "none")))
    if keys:
        updates[f"loop.{result.loop}"] = keys
    if result.pose_chosen:
        updates.setdefault(f"loop.{result.loop}", {})["estimator_pose"] = [float(v) for v in result.estimator_pose]
    if result.start is not None:
        shaping = result.start.config_updates(result.task)
        updates[f"task.{result.task}"].update(shaping[f"task.{result.task}"])
        updates["pinv"] = shaping["pinv"]
    p = f"p{result.percentile:g}"
    head = [
        f"# Gains of task '{result.task}' and disturbance bandwidth of loop '{result.loop}' tuned by fjm-codegen tune",
        f"# for {result.plants} plants ({result.uncertainty}), {result.horizon:g} s runs: steady error {p} "
        f"{e.percentile_error:.3g} m, worst {e.worst:.3g} m",
        f"# (configured: {p} {c.percentile_error:.3g} m, worst {c.worst:.3g} m); "
        f"nominal plant {result.nominal['error_steady']:.3g} m.",
    ]
    return update_text(text, updates, head)
