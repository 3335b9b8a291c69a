"""Tuning of the slow gains (k, C1) by a global-then-local search on the compiled closed loop.

Cost of a run over the horizon ``T`` (from the arm at rest, hanging down):

    J(k, C1) = (1/T) int_0^T ||e(t)||^2 dt  +  rho (1/T) int_0^T sum_i (u_i(t) / u_max)^2 dt

with ``e`` the task error (the end-effector position error for the ellipse, m),
``u`` the applied (clipped) motor torques and ``rho`` the torque weight
(default 1, in the units of ``||e||^2``). Both integrals are the left Riemann
sums of :mod:`fjm_codegen.design.closed_loop` at its integration step.

Constraints, each checked on the simulated loop (fixed fast gains, the
given control rate or continuous control):

- the torque limit: the loop is simulated with the torques clipped as the
  generated C clips them, and the time during which some torque sits at the
  limit is at most ``max_saturation`` (default 0.1 s); gains that only work by
  riding the limit are rejected;
- stability at the given sample rate: the run must not diverge, and the
  frozen-time linearisation at the horizon must be stable
  (:meth:`fjm_codegen.design.closed_loop.ClosedLoop.stability`: eigenvalues in the left
  half plane for continuous control, spectral radius of the sample-period map
  below 1 for sampled-data control);
- tracking no worse than the configured gains' (unless
  ``allow_worse_tracking``): the tracking term and the task error at the
  horizon are at most those of the task's configured slow gains, so the torque
  weight can only buy less torque at equal or better tracking, never trade
  tracking away.

Search, in ``(log k, log -C1)`` inside the box ``k_bounds x C1_bounds``:

0. the configured gains are run first: they give the tracking bound and are a
   candidate themselves, so the result never costs more than they do;
1. global: a log-spaced ``grid x grid`` lattice over the box and ``grid``
   points on its diagonal ``k = -C1``, all run at once in compiled code on
   ``workers`` threads;
2. local: bounded Nelder-Mead (SciPy), with infeasible points given an
   infinite cost, from the best feasible point off the diagonal (the
   configured gains or the lattice) and from the best on it, half the budget
   each.

The closed loop is the same for ``(k, C1)`` and ``(-C1, -k)``: the slow law
enforces ``e'' + (k - C1) e' - k C1 e = 0`` on the task error, i.e. error poles
``-k`` and ``C1``, and uses the gains only through that polynomial. The cost is
therefore symmetric about the diagonal ``k = -C1``, and its minimum lies either
on it (a double pole) or at a mirrored pair of points (docs/sweep.md has the
numbers).

The cost is not smooth (the torque limit switches on and off, the saturation
time is counted in integration steps), which is why a derivative-free local
method follows the lattice rather than a gradient method.
"""

from __future__ import annotations

import csv
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

from fjm_codegen.config.schema import Config, Gains, LoopModel
from fjm_codegen.design.closed_loop import METRICS, closed_loop
from fjm_codegen.design.sweep import GRID_FIELDS
from fjm_codegen.progress import progress_enabled
from fjm_codegen.sim.scenario import Scenario
from fjm_codegen.sim.verdict import classify, reachability, task_scale, transient_end

_I = {name: i for i, name in enumerate(METRICS)}


class TuneError(ValueError):
    """Bad tuner settings, or no feasible gains in the box; the message says which."""


@dataclass(frozen=True)
class Evaluation:
    """One set of slow gains and what the loop did with them."""

    k: float
    C1: float
    cost: float  # inf if infeasible
    tracking: float  # (1/T) int ||e||^2
    torque: float  # (1/T) int sum (u/u_max)^2
    error: float  # task error norm at the horizon
    saturation_time: float
    stability: float  # < 0: stable (see ClosedLoop.stability)
    feasible: bool
    reason: str = ""
    verdict: str = "ok"  # see fjm_codegen.sim.verdict: a tuned result is always ok
    k_fast: float = math.nan  # the fast gains of the run
    C1_fast: float = math.nan


@dataclass(frozen=True)
class TuneResult:
    """The tuned gains, the configured gains for comparison, and how the search went."""

    task: str
    best: Evaluation
    configured: Evaluation
    evaluations: int
    torque_weight: float
    max_saturation: float
    horizon: float
    rate: float | None
    fast: Gains
    fast_law: str = "paper"
    #: ``(tracking, error at the horizon)`` no tuned gains may exceed (the configured gains'), or None
    tracking_bound: tuple[float, float] | None = None
    #: every gain set evaluated, in order (the configured gains first)
    history: tuple[Evaluation, ...] = ()
    loop: str | None = None
    #: the box searched, one :class:`Bound` per tuned gain (slow k, C1; with a loop also fast k, C1)
    bounds: tuple["Bound", ...] = ()
    #: what judged stability (see :data:`STABILITY_CHECKS`): "continuous", "sampled", "loop" or "redundant"
    stability_check: str = "continuous"

    #: Columns of :meth:`to_csv`.
    CSV_COLUMNS = ("k", "c1", "k_fast", "c1_fast", "cost", "tracking", "torque", "error", "saturation_time",
                   "stability", "feasible", "verdict", "reason")

    def to_csv(self, path) -> Path:
        """Every evaluation as CSV: slow gains ``k``, ``c1``; fast gains ``k_fast``, ``c1_fast``; ``cost``
        (empty if infeasible); ``tracking``
        ((1/T) int ||e||^2); ``torque`` ((1/T) int sum (u/u_max)^2); ``error`` (at the horizon);
        ``saturation_time`` (s at the limit); ``stability`` (< 0 stable; empty where no linearisation
        was made, see :data:`STABILITY_CHECKS`, or the run diverged); ``feasible`` (0/1); ``verdict``
        (ok, saturated, lost, diverged); ``reason`` (why infeasible)."""
        path = Path(path)
        with path.open("w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(self.CSV_COLUMNS)
            for e in self.history:
                writer.writerow([f"{e.k:.10g}", f"{e.C1:.10g}", f"{e.k_fast:.10g}", f"{e.C1_fast:.10g}",
                                 "" if math.isinf(e.cost) else f"{e.cost:.10g}",
                                 f"{e.tracking:.10g}", f"{e.torque:.10g}", f"{e.error:.10g}",
                                 f"{e.saturation_time:.10g}", "" if math.isnan(e.stability) else f"{e.stability:.6g}",
                                 int(e.feasible), e.verdict,
                                 e.reason])
        return path

    def summary(self) -> str:
        b, c = self.best, self.configured
        mode = f"loop {self.loop}" if self.loop else ("continuous" if self.rate is None else f"{self.rate:g} Hz")
        lines = [
            f"task {self.task} ({mode}, horizon {self.horizon:g} s, torque weight rho={self.torque_weight:g}, "
            f"{self.fast_law} fast law k={self.fast.k:g} C1={self.fast.C1:g}; {self.evaluations} runs)",
            "cost = tracking + rho x torque: tracking = (1/T) int ||e||^2 dt (m^2 for end-effector tasks), "
            "torque = (1/T) int sum (u_i/u_max)^2 dt",
        ]
        if self.tracking_bound is not None:
            lines.append(f"tracking bound (the configured gains'; --allow-worse-tracking lifts it): "
                         f"tracking <= {self.tracking_bound[0]:.6g}, error@T <= {self.tracking_bound[1]:.6g}")
        both = self.loop is not None
        lines.append(f"stability: {STABILITY_CHECKS[self.stability_check]}")
        lines += [_line("tuned", b, self.torque_weight, both), _line("configured", c, self.torque_weight, both)]
        if self.kept:
            lines.append("no feasible gains in the box beat the configured ones; they are kept")
        elif self.bounds:
            lines.append("tuned within: " + "; ".join(_bound_text(bd, _value(b, bd.gain)) for bd in self.bounds))
            if not self.loop:
                lines.append(f"not tuned: the fast gains k={self.fast.k:g} C1={self.fast.C1:g} (--fast-k, --fast-c1; "
                             f"--loop NAME tunes them too)")
            lines += [f"note: {text}" for text in self.edges()]
        return "\n".join(lines)

    @property
    def kept(self) -> bool:
        """The configured gains won (every tuned gain is the configured one)."""
        b, c = self.best, self.configured
        same = b.k == c.k and b.C1 == c.C1
        return same and (not self.loop or (b.k_fast == c.k_fast and b.C1_fast == c.C1_fast))

    def edges(self) -> list[str]:
        """One line per tuned gain that lies on the edge of its bounds (within :data:`EDGE_TOLERANCE`)."""
        if self.kept:
            return []
        out = []
        for bd in self.bounds:
            side = bd.edge(_value(self.best, bd.gain))
            if side:
                out.append(f"{bd.gain} = {_value(self.best, bd.gain):.4g} is on the {side} edge of {bd.option} "
                           f"{bd.lo:g}:{bd.hi:g} (within {100 * EDGE_TOLERANCE:g} %): the best gains may lie "
                           f"beyond it; widen {bd.option} to search there")
        return out


#: A tuned gain on the edge of its bounds: within this fraction of the bound (in |value|).
EDGE_TOLERANCE = 0.01

#: What judged the stability of a run, by mode (printed by :meth:`TuneResult.summary`).
STABILITY_CHECKS = {
    "continuous": "the loop linearised at the horizon (frozen time, unclipped law): the printed value is the "
                  "largest real part of its eigenvalues, rad/s, stable if < 0; and the run must not diverge",
    "sampled": "the one-sample map linearised at the horizon (frozen time, unclipped law): the printed value is "
               "its spectral radius - 1, stable if < 0; and the run must not diverge",
    "loop": "not linearised (a loop model's estimator and delay are not in the frozen-time linearisation): "
            "the run must not diverge and its verdict must be ok (no linearised margin is printed)",
    "redundant": "not linearised (the task constrains fewer rows than the arm has links: the linearisation "
                 "holds the self-motion the law leaves free): the run must not diverge and its verdict must be ok "
                 "(no linearised margin is printed)",
}


@dataclass(frozen=True)
class Bound:
    """The search range of one tuned gain: ``lo <= value <= hi``, and the option that sets it."""

    gain: str  # "k", "C1", "fast k", "fast C1"
    option: str
    lo: float
    hi: float

    def edge(self, value: float) -> str:
        """``"lower"`` or ``"upper"`` if ``value`` is within :data:`EDGE_TOLERANCE` of that bound, else ``""``."""
        for side, b in (("lower", self.lo), ("upper", self.hi)):
            if abs(value - b) <= EDGE_TOLERANCE * abs(b):
                return side
        return ""

    def contains(self, value: float) -> bool:
        return self.lo * (1 - 1e-12 * math.copysign(1, self.lo)) <= value <= self.hi * (1 + 1e-12 * math.copysign(1, self.hi))


def _value(e: Evaluation, gain: str) -> float:
    return {"k": e.k, "C1": e.C1, "fast k": e.k_fast, "fast C1": e.C1_fast}[gain]


def _bound_text(bd: Bound, value: float) -> str:
    where = bd.edge(value)
    if where:
        where = f", ON THE {where.upper()} EDGE"
    elif not bd.contains(value):
        where = ", OUTSIDE"
    return f"{bd.gain}={value:.4g} in [{bd.lo:g}, {bd.hi:g}] ({bd.option}{where})"


def _line(label: str, e: Evaluation, rho: float, with_fast: bool = False) -> str:
    """One gain set; the cost is printed as the sum of its weighted terms (they add up to it)."""
    fast = f" fast k={e.k_fast:.4g} C1={e.C1_fast:.4g}" if with_fast else ""
    text = (f"{label:>10}: {e.verdict}; k={e.k:.4g} C1={e.C1:.4g}{fast}  cost={_terms(e, rho)}  "
            f"rms error {math.sqrt(e.tracking):.3g}  "
            f"error@T={e.error:.3g}  saturated {e.saturation_time:.3g} s  {_stability_text(e)}")
    return text if e.feasible else f"{text}  INFEASIBLE: {e.reason}"


def _stability_text(e: Evaluation) -> str:
    if e.reason == "diverged":
        return "stability: diverged"
    if math.isnan(e.stability):
        return "stability: not linearised, did not diverge"
    return f"stability {e.stability:.3g}"


@dataclass(frozen=True)
class Search:
    """The options of one tuning run, as :func:`tune` checked them (bounds as ``(lo, hi, lo, hi)`` boxes)."""

    torque_weight: float
    max_saturation: float
    allow_worse_tracking: bool
    box: tuple[float, float, float, float]  # k_lo, k_hi, C1_lo, C1_hi of the slow gains
    fast_box: tuple[float, float, float, float] | None  # the fast gains' box (in a loop model)
    grid: int
    max_evaluations: int
    workers: int = 2
    progress: bool = False
    search_fast_law: bool = True


class _Problem:
    def __init__(self, scenario: Scenario, torque_weight: float, max_saturation: float, workers: int,
                 progress: bool = False):
        self.spec = scenario
        self.loop = closed_loop(self.spec)
        config, task, horizon = scenario.config, scenario.task, scenario.horizon
        loop, rate, fast = scenario.loop.model, scenario.sample_rate, scenario.fast_default
        task_obj = config.task(task)
        # the frozen-time linearisation judges stability, except in a loop model (it lacks the estimator and
        # the delay) and on a redundant arm (m < n constraint rows: it contains the self-motion the law
        # leaves free, which no slow gain moves); there the run's verdict judges it
        self.check_stability = loop is None and task_obj.m >= config.arm.n
        self.stability_check = ("loop" if loop is not None else "redundant" if not self.check_stability
                                else "continuous" if rate is None else "sampled")
        reach = reachability(config.arm, task_obj, horizon)
        self._judge = (task_scale(config.arm, task_obj), reach is None or reach.reachable)
        self.history: list[Evaluation] = []
        from tqdm import tqdm

        self.bar = tqdm(desc=f"tune {task}", unit="run", disable=not progress_enabled(progress), leave=False)
        self.fast = fast
        self.T = horizon
        self.rho = torque_weight
        self.max_sat = max_saturation
        self.workers = workers
        self.count = 0
        self.bound: tuple[float, float] | None = None  # (tracking, error at T), see tune()

    def evaluate(self, points: np.ndarray) -> list[Evaluation]:
        """Run slow gains ``(k, C1)`` with the fixed fast gains, or all four ``(k, C1, k_fast, C1_fast)``."""
        points = np.atleast_2d(np.asarray(points, dtype=float))
        if points.shape[1] == 2:
            gains = np.column_stack([points, np.tile([self.fast.k, self.fast.C1], (points.shape[0], 1))])
        else:
            gains = points
        points = gains[:, :2]
        metrics, x_final = self.loop.evaluate(gains, workers=self.workers)
        diverged = self.loop.diverged(metrics, x_final)
        self.count += points.shape[0]
        out = []
        self.bar.update(points.shape[0])
        for (k, c1), m, xf, div, g in zip(points, metrics, x_final, diverged, gains):
            if self.spec.loop.model is None:
                tracking, torque = m[_I["ise"]] / self.T, m[_I["torque_cost"]] / self.T
            else:  # in a loop: what the arm does after the start-up transient
                span = self.T - transient_end(self.T)
                tracking, torque = m[_I["ise_after"]] / span, m[_I["torque_cost_after"]] / span
            sat = m[_I["saturation_time"]]
            verdict = classify(dict(zip(METRICS, m)), self.T, *self._judge)
            fk, fc = float(g[2]), float(g[3])
            if div:
                out.append(Evaluation(k, c1, math.inf, tracking, torque, m[_I["error"]], sat, math.nan, False,
                                      "diverged", verdict, fk, fc))
                continue
            # in a loop model the estimator and the delay are not in the frozen-time linearisation: the run's
            # verdict judges it instead
            margin = self.loop.stability(xf, self.T, g) if self.check_stability else math.nan
            reason = ""
            if self.check_stability and not margin < 0:
                reason = "unstable linearisation at the horizon"
            elif sat > self.max_sat:
                reason = f"at the torque limit for {sat:.3g} s > {self.max_sat:g} s"
            elif self.bound is not None and tracking > self.bound[0]:
                reason = f"tracking {tracking:.4g} worse than the configured gains' {self.bound[0]:.4g}"
            elif self.bound is not None and m[_I["error"]] > self.bound[1]:
                reason = f"error@T {m[_I['error']]:.3g} worse than the configured gains' {self.bound[1]:.3g}"
            elif verdict != "ok":
                reason = f"verdict {verdict}"
            cost = tracking + self.rho * torque
            out.append(Evaluation(k, c1, cost if not reason else math.inf, tracking, torque, m[_I["error"]], sat,
                                  margin, not reason, reason, verdict, fk, fc))
        self.history += out
        return out


#: Bounds that keep a tuning run to minutes: lattice points per axis, local evaluations.
MAX_GRID = 100
MAX_EVALUATIONS = 10_000


def tune(scenario: Scenario, *, torque_weight: float = 1.0, max_saturation: float = 0.1, k_bounds=(0.5, 50.0),
         c1_bounds=(-1000.0, -1.0), grid: int = 9, max_evaluations: int = 150, workers: int = 2,
         allow_worse_tracking: bool = False, progress: bool = False, search_fast_law: bool = True,
         fast_k_bounds=None, fast_c1_bounds=None) -> TuneResult:
    """Find gains of the scenario's task that minimise the documented cost: ``(k, C1)``, or all four in a loop.

    Parameters
    ----------
    scenario : Scenario
        The runs of every evaluation: the config and task, the ``horizon``,
        an ideal ``rate`` (continuous if None) or a loop model (``loop``: tune
        all four gains in it, see below; it sets the rate), the simulated
        ``plant`` arm (the law keeps the config's), the RK4 ``step`` (see
        :mod:`fjm_codegen.design.closed_loop`) and the fast gains (``fast``;
        default: the task's). Other fields are refused.
    torque_weight : float
        ``rho`` of the cost.
    max_saturation : float
        Longest admissible time (s) with some torque at the limit.
    k_bounds, c1_bounds : (float, float)
        Search box of the slow gains; ``0 < k_lo < k_hi`` and ``c1_lo < c1_hi < 0``.
    fast_k_bounds, fast_c1_bounds : (float, float), optional
        With ``loop`` only: search box of the fast gains (default
        :func:`loop_fast_bounds`: poles from 0.02 to 2 rad per sample).
    grid : int
        Lattice points per axis of the global stage.
    max_evaluations : int
        Budget of the local stage (closed-loop runs).
    workers : int
        Threads for the lattice.
    allow_worse_tracking : bool
        Drop the default bound that the tuned gains track no worse than the
        configured ones (tracking term and error at the horizon).
    search_fast_law : bool
        With ``loop``: also try the other fast law.
    progress : bool
        Show a progress bar of the closed-loop runs (on a terminal only).

    Only gains whose run's verdict is ``ok`` (:mod:`fjm_codegen.sim.verdict`) are
    feasible, so the result is never flagged.

    Notes
    -----
    With a loop model in the scenario all four gains are tuned in it, with the
    stateful controller built for it (estimator, delay predictor): first the
    fast gains on a lattice over ``fast_k_bounds x fast_c1_bounds``, with the
    configured slow gains; then the slow gains with the best fast ones; then a
    four-dimensional Nelder-Mead from the best. Unless ``search_fast_law`` is
    false, this is done for both fast laws and the cheaper wins (it is written
    into the config).

    Raises
    ------
    TuneError
        For a bad box or settings, or if neither the configured gains nor any
        lattice point is feasible (the message says why, see
        :func:`_nothing_feasible`).
    """
    scenario.only(GRID_FIELDS, "the tuner")
    config, task, horizon = scenario.config, scenario.task, scenario.horizon
    rate, fast, step = scenario.loop.rate, scenario.fast_default, scenario.numerics.step
    loop = scenario.loop.model
    task_obj = config.task(task)
    if task_obj.kind == "joint_velocity":
        raise TuneError(f"task.{task}: a joint_velocity task has no slow gain k to tune")
    k_lo, k_hi, c_lo, c_hi = _slow_box(k_bounds, c1_bounds)
    if loop is None and (fast_k_bounds is not None or fast_c1_bounds is not None):
        raise TuneError("--fast-k-bounds/--fast-c1-bounds: only with --loop NAME (without a loop model the fast "
                        "gains are fixed: set them with --fast-k, --fast-c1)")
    if loop is not None:
        fk_lo, fk_hi, fc_lo, fc_hi = _fast_box(config, loop, fast_k_bounds, fast_c1_bounds)
    if not (math.isfinite(horizon) and horizon > 0):
        raise TuneError(f"--horizon: must be a positive number of seconds, got {horizon:g}")
    if loop is not None:
        rate = loop.rate
    if rate is not None and not (math.isfinite(rate) and rate * horizon >= 1):
        raise TuneError(f"--rate: must be a positive number of Hz with a sample in the horizon, got {rate:g}")
    if torque_weight < 0 or max_saturation < 0 or grid < 2 or max_evaluations < 0:
        raise TuneError("torque weight and max saturation must be >= 0, grid >= 2, evaluations >= 0")
    if max_saturation > horizon:
        raise TuneError(f"--max-saturation: {max_saturation:g} s is longer than the {horizon:g} s horizon")
    if grid > MAX_GRID or max_evaluations > MAX_EVALUATIONS:
        raise TuneError(f"--grid/--max-evaluations: at most {MAX_GRID} points per axis and "
                        f"{MAX_EVALUATIONS} local evaluations")
    fast = fast or task_obj.fast
    if step is not None and not (math.isfinite(step) and 0 < step <= horizon):
        raise TuneError(f"--step: must be positive and at most the horizon, got {step:g}")
    search = Search(torque_weight, max_saturation, allow_worse_tracking, (k_lo, k_hi, c_lo, c_hi),
                    (fk_lo, fk_hi, fc_lo, fc_hi) if loop is not None else None, grid, max_evaluations, workers,
                    progress, search_fast_law)
    scenario = scenario.replace(fast=fast)
    if loop is not None:
        return _tune_in_loop(scenario, task_obj, search)
    prob = _Problem(scenario, torque_weight, max_saturation, workers, progress)

    try:
        return _search(prob, scenario, task_obj, search)
    finally:
        prob.bar.close()


def _search(prob: _Problem, scenario: Scenario, task_obj, search: Search) -> TuneResult:
    """The slow gains ``(k, C1)``: the configured ones, a lattice, its diagonal, then Nelder-Mead."""
    config, task, horizon, fast = scenario.config, scenario.task, scenario.horizon, scenario.fast_default
    rate, loop = scenario.loop.rate, scenario.loop.model
    torque_weight, max_saturation, allow_worse_tracking = (search.torque_weight, search.max_saturation,
                                                           search.allow_worse_tracking)
    (k_lo, k_hi, c_lo, c_hi), grid, max_evaluations = search.box, search.grid, search.max_evaluations
    # 0. the configured gains: a candidate (the result is never worse), and the tracking bound
    g = task_obj.slow
    configured = prob.evaluate(np.array([[g.k, g.C1]]))[0]
    bound = None
    if not allow_worse_tracking and configured.reason != "diverged":
        bound = (configured.tracking, configured.error)
    prob.bound = bound

    lo = np.array([math.log(k_lo), math.log(-c_hi)])
    hi = np.array([math.log(k_hi), math.log(-c_lo)])

    def gains_of(z):
        return math.exp(z[0]), -math.exp(z[1])

    # 1. global lattice
    axes = [np.linspace(lo[i], hi[i], grid) for i in range(2)]
    Z = np.array([(a, b) for a in axes[0] for b in axes[1]])
    lattice = prob.evaluate(np.array([gains_of(z) for z in Z]))
    # the diagonal k = -C1 (a double error pole): the cost is symmetric about it, so it has no slope across
    # it there and the optimum is often on it, between lattice points
    d_lo, d_hi = max(lo[0], lo[1]), min(hi[0], hi[1])
    diagonal = prob.evaluate(np.array([gains_of((d, d)) for d in np.linspace(d_lo, d_hi, grid)])) \
        if d_lo < d_hi else []
    by_cost = lambda e: e.cost  # noqa: E731
    best = min([configured, *lattice, *diagonal], key=by_cost)  # the configured gains first: kept on a tie
    if not best.feasible:
        raise TuneError(_nothing_feasible([configured, *lattice, *diagonal], config, rate, fast))

    # 2. local Nelder-Mead in log coordinates from the best off the diagonal and the best on it (a coarse
    # lattice alone can start it in the wrong valley), cached so repeated vertices cost nothing
    cache: dict[tuple[float, float], Evaluation] = {}

    def cost(z):
        z = np.clip(z, lo, hi)
        key = (round(float(z[0]), 12), round(float(z[1]), 12))
        if key not in cache:
            cache[key] = prob.evaluate(np.array([gains_of(z)]))[0]
        return cache[key].cost

    starts = [e for e in (min([configured, *lattice], key=by_cost), min(diagonal, key=by_cost, default=None))
              if e is not None and e.feasible]
    if max_evaluations:
        for start in starts:
            z0 = np.clip([math.log(start.k), math.log(-start.C1)], lo, hi)
            step = (hi - lo) / (grid - 1) / 2  # half a lattice cell
            simplex = np.array([z0, np.clip(z0 + [step[0], 0], lo, hi), np.clip(z0 + [0, step[1]], lo, hi)])
            minimize(cost, z0, method="Nelder-Mead", bounds=list(zip(lo, hi)),
                     options={"initial_simplex": simplex, "maxfev": max(1, max_evaluations // len(starts)),
                              "xatol": 1e-3, "fatol": 1e-9})
        local_best = min(cache.values(), key=by_cost, default=best)
        if local_best.cost < best.cost:
            best = local_best

    if math.isinf(configured.cost):  # still show what it would cost
        configured = Evaluation(**{**configured.__dict__,
                                   "cost": configured.tracking + torque_weight * configured.torque})
    return TuneResult(task=task, best=best, configured=configured, evaluations=prob.count,
                      torque_weight=torque_weight, max_saturation=max_saturation, horizon=horizon, rate=rate,
                      fast=fast, fast_law=task_obj.fast_law, tracking_bound=bound, history=tuple(prob.history),
                      loop=loop.name if loop else None, bounds=_slow_bounds(k_lo, k_hi, c_lo, c_hi),
                      stability_check=prob.stability_check)


def _slow_box(k_bounds, c1_bounds) -> tuple[float, float, float, float]:
    """``(k_lo, k_hi, C1_lo, C1_hi)`` of the slow gains' search, checked."""
    (k_lo, k_hi), (c_lo, c_hi) = map(float, k_bounds), map(float, c1_bounds)
    if not 0 < k_lo < k_hi or not c_lo < c_hi < 0:
        raise TuneError(f"bounds: need 0 < k_lo < k_hi and C1_lo < C1_hi < 0, got k {k_bounds}, C1 {c1_bounds}")
    return k_lo, k_hi, c_lo, c_hi


def _fast_box(config, loop, fast_k_bounds, fast_c1_bounds) -> tuple[float, float, float, float]:
    """``(k_lo, k_hi, C1_lo, C1_hi)`` of the fast gains' search in ``loop``, checked (defaults from the loop)."""
    default_k, default_c = loop_fast_bounds(config, loop)
    fk_lo, fk_hi = map(float, fast_k_bounds or default_k)
    fc_lo, fc_hi = map(float, fast_c1_bounds or default_c)
    if not 0 < fk_lo < fk_hi:
        raise TuneError(f"--fast-k-bounds: need 0 < LO < HI, got {fk_lo:g}:{fk_hi:g}")
    if not fc_lo < fc_hi < 0:
        raise TuneError(f"--fast-c1-bounds: need LO < HI < 0, got {fc_lo:g}:{fc_hi:g}")
    return fk_lo, fk_hi, fc_lo, fc_hi


def _slow_bounds(k_lo, k_hi, c_lo, c_hi) -> tuple[Bound, Bound]:
    return Bound("k", "--k-bounds", k_lo, k_hi), Bound("C1", "--c1-bounds", c_lo, c_hi)


#: Fast gains searched in a loop: up to this many rad per sample at the fastest pole, down to 1/100 of it.
LOOP_FAST_REACH = 2.0


def loop_fast_bounds(config: Config, loop: LoopModel) -> tuple[tuple[float, float], tuple[float, float]]:
    """Default search range of the fast gains in ``loop``: ``((k_lo, k_hi), (C1_lo, C1_hi))``.

    The fast poles ``-k_fast / sqrt(mu)`` and ``C1_fast / sqrt(mu)`` (``mu = 1 / min K``) span
    ``LOOP_FAST_REACH / 100`` to ``LOOP_FAST_REACH`` rad per sample: ``k_hi = 2 sqrt(mu) rate``,
    ``k_lo = k_hi / 100``, and the same magnitudes for ``C1`` (0.2 to 20 for the paper's arm at 1 kHz).
    """
    mu = 1.0 / float(np.min(config.arm.stiffness))
    hi = LOOP_FAST_REACH * math.sqrt(mu) * loop.rate  # |lambda| T = LOOP_FAST_REACH
    return (hi / 100.0, hi), (-hi, -hi / 100.0)

#: Default horizon (s) of ``tune --loop``: the cost counts the error after the transient (min(1 s, 0.2 T)),
#: so the horizon must leave a few seconds of tracking after it.
LOOP_HORIZON = 4.0


def _tune_in_loop(scenario: Scenario, task_obj, search: Search) -> TuneResult:
    """All four gains in a loop model (see :func:`tune`)."""
    import dataclasses

    config, task, horizon, fast = scenario.config, scenario.task, scenario.horizon, scenario.fast_default
    loop = scenario.loop.model
    rho, max_saturation, allow_worse_tracking = search.torque_weight, search.max_saturation, search.allow_worse_tracking
    grid, max_evaluations, workers = search.grid, search.max_evaluations, search.workers
    progress, search_fast_law = search.progress, search.search_fast_law
    k_lo, k_hi, c_lo, c_hi = search.box
    fk_lo, fk_hi, fc_lo, fc_hi = search.fast_box
    laws = [task_obj.fast_law] + ([law for law in ("paper", "corrected") if law != task_obj.fast_law]
                                  if search_fast_law else [])
    g = task_obj.slow
    by_cost = lambda e: e.cost  # noqa: E731
    configured, bound, outcomes, total = None, None, [], 0
    history: list[Evaluation] = []
    for law in laws:
        cfg = dataclasses.replace(config, tasks={**config.tasks, task: dataclasses.replace(task_obj, fast_law=law)})
        prob = _Problem(dataclasses.replace(scenario, config=cfg), rho, max_saturation, workers, progress)
        try:
            here = prob.evaluate(np.array([[g.k, g.C1, fast.k, fast.C1]]))[0]
            if configured is None:  # the config as given: the bound, and what the result must beat
                configured = here
                if not allow_worse_tracking and here.reason != "diverged":
                    bound = (here.tracking, here.error)
            prob.bound = bound
            # 1. fast gains, slow gains as configured
            fa_k = np.exp(np.linspace(math.log(fk_lo), math.log(fk_hi), grid))
            fa_c = np.exp(np.linspace(math.log(-fc_hi), math.log(-fc_lo), grid))
            fast_runs = prob.evaluate(np.array([[g.k, g.C1, kf, -cf] for kf in fa_k for cf in fa_c]))
            best_fast = min([here, *fast_runs], key=by_cost)
            # 2. slow gains with the best fast ones (lattice and the diagonal k = -C1)
            lo = np.array([math.log(k_lo), math.log(-c_hi)])
            hi = np.array([math.log(k_hi), math.log(-c_lo)])
            axes = [np.linspace(lo[i], hi[i], grid) for i in range(2)]
            pts = [(math.exp(a), -math.exp(b)) for a in axes[0] for b in axes[1]]
            d_lo, d_hi = max(lo[0], lo[1]), min(hi[0], hi[1])
            if d_lo < d_hi:
                pts += [(math.exp(d), -math.exp(d)) for d in np.linspace(d_lo, d_hi, grid)]
            slow_runs = prob.evaluate(np.array([[k, c, best_fast.k_fast, best_fast.C1_fast] for k, c in pts]))
            best = min([best_fast, *slow_runs], key=by_cost)
            # 3. all four, Nelder-Mead in log coordinates
            if best.feasible and max_evaluations:
                lo4 = np.concatenate([lo, [math.log(fk_lo), math.log(-fc_hi)]])
                hi4 = np.concatenate([hi, [math.log(fk_hi), math.log(-fc_lo)]])
                cache: dict = {}

                def cost(z):
                    z = np.clip(z, lo4, hi4)
                    key = tuple(round(float(v), 12) for v in z)
                    if key not in cache:
                        cache[key] = prob.evaluate(np.array([[math.exp(z[0]), -math.exp(z[1]), math.exp(z[2]),
                                                              -math.exp(z[3])]]))[0]
                    return cache[key].cost

                z0 = np.clip([math.log(best.k), math.log(-best.C1), math.log(best.k_fast),
                              math.log(-best.C1_fast)], lo4, hi4)
                minimize(cost, z0, method="Nelder-Mead", bounds=list(zip(lo4, hi4)),
                         options={"maxfev": max_evaluations, "xatol": 1e-3, "fatol": 1e-9})
                best = min([best, *cache.values()], key=by_cost)
        finally:
            prob.bar.close()
        total += prob.count
        history += prob.history
        outcomes.append((best, law, [here, *fast_runs, *slow_runs]))
    best, law, tried = min(outcomes, key=lambda o: o[0].cost)
    if not best.feasible:
        raise TuneError(_nothing_feasible([e for o in outcomes for e in o[2]], config, None, fast))
    if math.isinf(configured.cost):
        configured = Evaluation(**{**configured.__dict__, "cost": configured.tracking + rho * configured.torque})
    return TuneResult(task=task, best=best, configured=configured, evaluations=total, torque_weight=rho,
                      max_saturation=max_saturation, horizon=horizon, rate=loop.rate,
                      fast=Gains(best.k_fast, best.C1_fast), fast_law=law, tracking_bound=bound,
                      history=tuple(history), loop=loop.name,
                      bounds=(*_slow_bounds(k_lo, k_hi, c_lo, c_hi), Bound("fast k", "--fast-k-bounds", fk_lo, fk_hi),
                              Bound("fast C1", "--fast-c1-bounds", fc_lo, fc_hi)),
                      stability_check="loop")


#: Fastest fast-loop pole, in rad per sample, that a sampled-data loop was seen to hold: with the paper's
#: arm and fast gains (10000 rad/s) the ellipse task is feasible at 6 kHz (1.67 rad per sample), only just
#: at 5.5 kHz (1.82: one point, spectral radius 1 - 9e-5) and not at 5 kHz (2.0), the bound
#: |lambda| T < 2 of a forward-Euler step.
RAD_PER_SAMPLE = 1.7


def fast_poles(config: Config, fast: Gains) -> tuple[float, float, float]:
    """``(mu, -k_fast / sqrt(mu), C1_fast / sqrt(mu))``: the fast loop's poles (rad/s), ``mu = 1 / min K``."""
    mu = 1.0 / float(np.min(config.arm.stiffness))
    return mu, -fast.k / math.sqrt(mu), fast.C1 / math.sqrt(mu)


def _nothing_feasible(evaluations: list[Evaluation], config: Config, rate, fast: Gains) -> str:
    """One line saying why no gains were feasible, naming the option to change."""
    reasons = "; ".join(sorted({e.reason for e in evaluations if not e.feasible}))
    if rate is not None:
        mu, p1, p2 = fast_poles(config, fast)
        fastest = max(abs(p1), abs(p2))
        if fastest / rate > RAD_PER_SAMPLE:
            return (f"--rate: no feasible gains at {rate:g} Hz: tune changes only the slow gains k, C1, and the fixed "
                    f"fast gains (k={fast.k:g}, C1={fast.C1:g}) place the fast loop's poles at -k_fast/sqrt(mu) = "
                    f"{p1:.6g} and C1_fast/sqrt(mu) = {p2:.6g} rad/s (mu = 1/min stiffness = {mu:.3g}), "
                    f"{fastest / rate:.3g} rad per sample at {rate:g} Hz, more than the about {RAD_PER_SAMPLE:g} "
                    f"a sampled loop holds (fastest pole below {RAD_PER_SAMPLE * rate:.4g} rad/s); raise --rate, "
                    f"lower --fast-k/--fast-c1, or tune all four gains for a loop model with --loop NAME "
                    f"({reasons})")
    if "worse than the configured" in reasons:
        return (f"no feasible gains in the box track as well as the configured gains ({reasons}); "
                f"--allow-worse-tracking accepts worse tracking for less torque")
    return f"no feasible gains in the box ({reasons})"


# ---------------------------------------------------------------- writing the config back


def tuned_config_text(source: str | Path, result: TuneResult) -> str:
    """The TOML of ``source`` with the tuned slow gains (and the fast gains and fast law used) in the task.

    Only those values change (:func:`fjm_codegen.config.write.update_text`): the
    user's comments and layout are kept; a header records the cost.
    """
    from fjm_codegen.config.write import update_text

    text = Path(source).read_text(encoding="utf-8")
    table = tomllib.loads(text)["task"][result.task]
    values = {"slow": {"k": float(f"{result.best.k:.6g}"), "C1": float(f"{result.best.C1:.6g}")},
              "fast": {"k": float(result.fast.k), "C1": float(result.fast.C1)}}
    if result.fast_law != table.get("fast_law", "paper"):  # tuned with a --fast-law override
        values["fast_law"] = result.fast_law
    mode = "continuous control" if result.rate is None else f"{result.rate:g} Hz"
    what = "Slow gains"
    if result.loop:
        mode, what = f"loop {result.loop}", f"Slow and fast gains ({result.fast_law} fast law)"
    head = [
        f"# {what} of task '{result.task}' tuned by fjm-codegen tune ({mode}, horizon {result.horizon:g} s,",
        f"# torque weight {result.torque_weight:g}): cost {_terms(result.best, result.torque_weight)},",
        f"# configured gains k={result.configured.k:g} C1={result.configured.C1:g}"
        + (f" fast k={result.configured.k_fast:g} C1={result.configured.C1_fast:g}" if result.loop else "") + ": "
        f"cost {_terms(result.configured, result.torque_weight)}.",
        *(f"# note: {note}" for note in result.edges()),
    ]
    return update_text(text, {f"task.{result.task}": values}, head)


def _terms(e: Evaluation, rho: float) -> str:
    return f"{e.cost:.6g} = tracking {e.tracking:.6g} + torque {rho * e.torque:.6g} ({rho:g} x {e.torque:.6g})"
