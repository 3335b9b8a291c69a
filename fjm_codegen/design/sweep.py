"""Gain sweeps over (k, C1) of the slow law: the paper's Fig. 11, and Monte-Carlo robustness.

Every run is the compiled closed loop of :mod:`fjm_codegen.design.closed_loop`; the
grid is cut into chunks that are evaluated with CasADi's threaded ``map``
locally, or as tasks on a Dask distributed cluster (``scheduler=``).

The result table (:class:`SweepResult`, written by :meth:`SweepResult.to_csv`)
has one row per grid point, with the columns of :data:`COLUMNS`, and with
``monte_carlo > 0`` also those of :data:`MC_COLUMNS`.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from fjm_codegen.config.schema import Config, Gains
from fjm_codegen.config.uncertainty import Uncertainty
from fjm_codegen.design.closed_loop import METRICS, closed_loop
from fjm_codegen.model.plant import full_theta, nominal_theta, sample_plants
from fjm_codegen.progress import progress_enabled
from fjm_codegen.sim.scenario import Scenario
from fjm_codegen.sim.verdict import VERDICTS, classify_rows, reachability, task_scale

#: CSV columns, in order: slow gains ``k`` and ``c1`` (C1); ``error``: task
#: error norm at the horizon (end-effector position error in m for
#: ``end_effector`` tasks, see :data:`fjm_codegen.design.closed_loop.METRICS`);
#: ``peak_torque`` (N m); ``saturation_time`` (s with some torque at the
#: limit); ``diverged`` (1 if the run blew up, then ``error`` is empty);
#: ``ise`` (integral of the squared error norm); ``torque_cost`` (integral of
#: ``sum (u_i / limit)^2``); ``saturation_after`` (s at the limit after the
#: transient); ``error_steady`` (largest error norm over the second half of the
#: run); ``verdict`` (``ok``, ``saturated``, ``lost`` or ``diverged``, see
#: :mod:`fjm_codegen.sim.verdict`).
COLUMNS = ("k", "c1", "error", "peak_torque", "saturation_time", "diverged", "ise", "torque_cost",
           "saturation_after", "error_steady", "verdict")

#: Extra columns of a Monte-Carlo sweep: statistics of ``error`` over the
#: perturbed plants (diverged samples excluded), the fraction that diverged,
#: and the fraction whose verdict is not ``ok`` (``verdict`` stays the nominal plant's).
MC_COLUMNS = ("error_mean", "error_std", "error_p95", "error_max", "diverged_fraction", "flagged_fraction")


#: Bounds on one sweep: values per grid axis, closed-loop runs (each a few ms).
MAX_AXIS = 10_000
MAX_RUNS = 10_000_000


class GridError(ValueError):
    """A grid or sweep argument that cannot be used; the message names it."""


def parse_grid(text: str, name: str) -> np.ndarray:
    """Parse ``start:stop:count`` (inclusive, evenly spaced) or a comma list ``a,b,c``.

    Raises
    ------
    GridError
        If the text is neither form, a value is not finite, or count < 1.
    """
    text = str(text).strip()
    try:
        if ":" in text:
            parts = text.split(":")
            if len(parts) != 3:
                raise GridError(f"{name}: expected start:stop:count, got {text!r}")
            start, stop = float(parts[0]), float(parts[1])
            try:
                count = int(parts[2])
            except ValueError:
                raise GridError(f"{name}: count must be a whole number, got {parts[2]!r}") from None
            if count < 1:
                raise GridError(f"{name}: count must be at least 1, got {count}")
            if count > MAX_AXIS:
                raise GridError(f"{name}: count must be at most {MAX_AXIS}, got {count}")
            if count == 1 and start != stop:
                raise GridError(f"{name}: a 1-point grid needs start == stop, got {text!r}")
            values = np.linspace(start, stop, count)
        else:
            if text.count(",") >= MAX_AXIS:
                raise GridError(f"{name}: at most {MAX_AXIS} values")
            values = np.array([float(v) for v in text.split(",")])
    except GridError:
        raise
    except ValueError:
        raise GridError(f"{name}: expected start:stop:count or a comma list of numbers, got {text!r}") from None
    if values.size == 0 or not np.all(np.isfinite(values)):
        raise GridError(f"{name}: values must be finite numbers, got {text!r}")
    return values


@dataclass
class SweepResult:
    """A finished sweep: the grid and one value per grid point and column."""

    task: str
    kind: str
    horizon: float
    k_values: np.ndarray
    c1_values: np.ndarray
    table: dict[str, np.ndarray]
    fast: Gains
    rate: float | None
    step: float
    monte_carlo: int = 0
    uncertainty: float = 0.0
    columns: tuple[str, ...] = field(default=COLUMNS)
    loop: str | None = None

    def grid(self, column: str = "error") -> np.ndarray:
        """``column`` as an array of shape (len(c1_values), len(k_values))."""
        return np.asarray(self.table[column], dtype=float).reshape(len(self.k_values), len(self.c1_values)).T

    def best(self) -> dict | None:
        """The row with the smallest error among the runs whose verdict is ``ok`` (``None`` if none is)."""
        ok = np.asarray(self.table["verdict"]) == "ok"
        if not ok.any():
            return None
        err = np.where(ok, np.nan_to_num(np.asarray(self.table["error"], dtype=float), nan=np.inf), np.inf)
        i = int(np.argmin(err))
        return {c: (self.table[c][i] if c == "verdict" else float(self.table[c][i])) for c in self.columns}

    def counts(self) -> dict[str, int]:
        """How many grid points got each verdict."""
        v = np.asarray(self.table["verdict"])
        return {name: int(np.count_nonzero(v == name)) for name in VERDICTS}

    def to_csv(self, path: str | Path) -> Path:
        """Write the table (header line with the column names, one row per grid point)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(self.columns)
            for i in range(len(self.table["k"])):
                row = []
                for c in self.columns:
                    if c == "verdict":
                        row.append(self.table[c][i])
                        continue
                    v = float(self.table[c][i])
                    row.append(int(v) if c == "diverged" else ("" if not math.isfinite(v) else f"{v:.10g}"))
                writer.writerow(row)
        return path

    def error_label(self) -> str:
        return {
            "end_effector": "end-effector position error (m)",
            "joint_angle": "link angle error (rad)",
            "joint_velocity": "link rate error (rad/s)",
        }.get(self.kind, "constraint violation")

    def plot(self, path: str | Path | None = None, column: str = "error", ax=None):
        """Heat map of ``column`` over (k, C1) with a log-scale colour bar; diverged runs hatched.

        Returns the matplotlib Figure (saved as PNG to ``path`` if given).
        """
        import matplotlib

        if path is not None and ax is None:
            matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
        from matplotlib.colors import LogNorm

        values = self.grid(column)
        diverged = self.grid("diverged") > 0
        shown = np.ma.masked_where(diverged | ~np.isfinite(values) | (values <= 0), values)
        if ax is None:
            fig, ax = plt.subplots(figsize=(6.4, 4.8), dpi=110)
        else:
            fig = ax.figure
        ax.set_facecolor("0.8")  # diverged cells show the background
        if shown.count():
            norm = LogNorm(vmin=float(shown.min()), vmax=float(shown.max()))
            mesh = ax.pcolormesh(self.k_values, self.c1_values, shown, norm=norm, shading="nearest",
                                 cmap="viridis")
            fig.colorbar(mesh, ax=ax, label=self.error_label() if column == "error" else column)
        if diverged.any() and min(diverged.shape) > 1:
            ax.contourf(self.k_values, self.c1_values, diverged.astype(float), levels=[0.5, 1.5],
                        hatches=["xx"], colors="none")
        verdicts = np.asarray(self.table["verdict"]).reshape(len(self.k_values), len(self.c1_values)).T
        kk, cc = np.meshgrid(self.k_values, self.c1_values)
        for name, marker, colour in (("saturated", "s", "orange"), ("lost", "x", "red"), ("diverged", "+", "black")):
            mask = verdicts == name
            if mask.any():
                ax.scatter(kk[mask], cc[mask], marker=marker, s=14, facecolors="none" if marker == "s" else colour,
                           edgecolors=colour if marker == "s" else None, linewidths=0.8,
                           label=f"{name} ({int(mask.sum())})")
        best = self.best()
        if best is not None:
            ax.scatter([best["k"]], [best["c1"]], marker="*", s=90, color="white", edgecolors="black",
                       label="smallest ok error")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=4, fontsize=7, frameon=False)
        ax.set_xlabel("slow constraint gain k")
        ax.set_ylabel("slow violation gain C1")
        mode = f"loop {self.loop}" if self.loop else ("continuous" if self.rate is None else f"{self.rate:g} Hz")
        what = f"{self.task}: error {self.horizon:g} s after switch-on ({mode})"
        if self.monte_carlo:
            what += f"\n{column}, {self.monte_carlo} plants, +/-{100 * self.uncertainty:g} %"
        ax.set_title(what, fontsize=10)
        fig.tight_layout()
        if path is not None:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            fig.savefig(path)
            plt.close(fig)
        return fig


# ---------------------------------------------------------------- running


def _evaluate_chunk(spec: Scenario, gains: np.ndarray, theta: np.ndarray, workers: int, seeds=None,
                    encoder_noise: float = 0.0):
    """Evaluate one chunk of runs (also the task a Dask worker runs).

    With ``seeds`` (one noise seed per run) the chunk is run in pieces of consecutive seeds, since the engine
    gives run ``i`` of a batch the seed ``seed + i``.
    """
    loop = closed_loop(spec)
    if seeds is None:
        metrics, x_final = loop.evaluate(gains, theta, workers=workers, encoder_noise=encoder_noise)
        return metrics, loop.diverged(metrics, x_final)
    seeds = np.asarray(seeds, dtype=np.int64)
    breaks = np.flatnonzero(np.diff(seeds) != 1) + 1
    metrics, x_final = [], []
    for idx in np.split(np.arange(len(seeds)), breaks):
        m, xf = loop.evaluate(gains[idx], theta[idx], workers=workers, seed=int(seeds[idx[0]]),
                              encoder_noise=encoder_noise)
        metrics.append(m)
        x_final.append(xf)
    metrics, x_final = np.vstack(metrics), np.vstack(x_final)
    return metrics, loop.diverged(metrics, x_final)


def _chunks(count: int, workers: int, target: int = 20) -> list[slice]:
    size = max(workers, math.ceil(count / target))
    size = workers * math.ceil(size / workers)
    return [slice(i, min(i + size, count)) for i in range(0, count, size)]


def evaluate_points(spec: Scenario, gains: np.ndarray, theta: np.ndarray | None = None, *, workers: int = 2,
                    scheduler=None, progress: bool = True, desc: str = "runs", seeds=None,
                    encoder_noise: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Run the closed loop of ``spec`` at many points; returns ``(metrics, diverged)``.

    Parameters
    ----------
    gains : array (N, 4)
        ``[k_slow, C1_slow, k_fast, C1_fast]`` per run.
    theta : array (N, n_theta), optional
        Plant scale factors (see :data:`fjm_codegen.design.closed_loop.UNCERTAIN`), optionally followed
        by unknown motor friction (:func:`fjm_codegen.model.plant.full_theta`).
    seeds : array (N,) of int, optional
        Noise seed per run (:attr:`fjm_codegen.model.plant.PlantSamples.seeds`); default: the loop's.
    encoder_noise : float
        Extra white noise (rad) on the measured angles (see :func:`fjm_codegen.design.closed_loop.run_loop`).
    workers : int
        Threads per chunk (locally, and on each Dask worker).
    scheduler : str or distributed.Client, optional
        Address of a Dask scheduler (``tcp://host:8786``) or a Client; runs the
        chunks as Dask tasks. Locally otherwise.
    progress : bool
        Show a tqdm progress bar over the runs.
    """
    gains = np.atleast_2d(np.asarray(gains, dtype=float))
    count = gains.shape[0]
    n = spec.config.arm.n
    theta = np.tile(nominal_theta(n), (count, 1)) if theta is None else full_theta(np.atleast_2d(theta), n)
    seeds = None if seeds is None else np.asarray(seeds, dtype=np.int64)
    metrics = np.empty((count, len(METRICS)))
    diverged = np.empty(count, dtype=bool)
    slices = _chunks(count, workers)
    bar = tqdm(total=count, desc=desc, unit="run", disable=not progress_enabled(progress), leave=False)
    try:
        if scheduler is None:
            closed_loop(spec)  # compile before the bar starts moving
            for sl in slices:
                metrics[sl], diverged[sl] = _evaluate_chunk(spec, gains[sl], theta[sl], workers,
                                                            None if seeds is None else seeds[sl], encoder_noise)
                bar.update(sl.stop - sl.start)
        else:
            from distributed import Client, as_completed

            if isinstance(scheduler, Client):
                client = scheduler
            else:
                try:
                    client = Client(scheduler, timeout="10s")
                except (ValueError, OSError, TimeoutError) as exc:
                    raise GridError(f"--scheduler: cannot connect to {scheduler!r} ({exc})") from None
            try:
                futures = {client.submit(_evaluate_chunk, spec, gains[sl], theta[sl], workers,
                                         None if seeds is None else seeds[sl], encoder_noise, pure=False): sl
                           for sl in slices}
                for future in as_completed(futures):
                    sl = futures[future]
                    metrics[sl], diverged[sl] = future.result()
                    bar.update(sl.stop - sl.start)
            finally:
                if client is not scheduler:
                    client.close()
    finally:
        bar.close()
    return metrics, diverged


#: The fields of a scenario that the runs of a gain grid share (:meth:`Scenario.only`).
GRID_FIELDS = {"horizon", "rate", "loop", "plant", "step", "gains"}


def run_sweep(scenario: Scenario, k_values, c1_values, *, monte_carlo: int = 0,
              uncertainty: float | Uncertainty = 0.1,
              seed: int = 0, workers: int = 2, scheduler=None, progress: bool = True) -> SweepResult:
    """Sweep the slow gains of the scenario's task over the grid ``k_values x c1_values``.

    Parameters
    ----------
    scenario : Scenario
        The runs' config and task, horizon, ideal ``rate`` or loop model
        (``loop``, which sets the rate), ``plant`` arm, RK4 ``step`` and fast
        gains (``Scenario.of(config, task, horizon=2.0, fast=Gains(10, -100))``;
        the fast gains default to the task's). Other fields are refused.
    k_values, c1_values : sequence of float
        Grid of the slow constraint gain (> 0) and violation gain (< 0).
    monte_carlo : int
        If > 0, also run each grid point on this many plants drawn by
        :func:`fjm_codegen.model.plant.sample_plants` from ``uncertainty``
        (parameters scaled per link, unknown motor friction, encoder noise).
        The controller keeps the nominal parameters. The same plants are used at
        every grid point.
    uncertainty : float or Uncertainty
        The description of what the controller does not know
        (:class:`fjm_codegen.config.uncertainty.Uncertainty`); a number ``U`` is
        every parameter ``±U`` and nothing else.
    seed : int
        The first plant-sample number: the plants are samples ``seed`` to
        ``seed + monte_carlo - 1`` (``simulate --plant-sample``).
    workers, scheduler, progress :
        See :func:`evaluate_points`.
    Raises
    ------
    GridError
        For gains of the wrong sign, a non-positive horizon, rate or step, or a
        bad Monte-Carlo setting.
    """
    scenario.only(GRID_FIELDS, "a sweep")
    config, task, horizon, loop = scenario.config, scenario.task, scenario.horizon, scenario.loop.model
    task_obj = config.task(task)
    k_values = np.atleast_1d(np.asarray(k_values, dtype=float))
    c1_values = np.atleast_1d(np.asarray(c1_values, dtype=float))
    if not isinstance(uncertainty, Uncertainty):
        if not 0 <= uncertainty < 1:
            raise GridError(f"--uncertainty: must lie in [0, 1), got {uncertainty:g}")
        uncertainty = Uncertainty.relative(config.arm.n, uncertainty)
    _check(k_values, c1_values, horizon, scenario.sample_rate, scenario.numerics.step, monte_carlo,
           uncertainty.largest_relative, task_obj.kind)
    if monte_carlo and uncertainty.payload[1] > 0:
        raise GridError("uncertainty.payload: Monte-Carlo sweeps do not sample a tip payload; leave it out "
                        "(simulate --payload runs one)")
    fast = scenario.fast_default or task_obj.fast
    if fast.k <= 0 or fast.C1 >= 0:
        raise GridError(f"--fast-k/--fast-c1: need k > 0 and C1 < 0, got k={fast.k:g}, C1={fast.C1:g}")
    spec = scenario.replace(fast=fast)
    judge = _judge(config, task_obj, float(horizon))
    kk, cc = np.meshgrid(k_values, c1_values, indexing="ij")
    kk, cc = kk.ravel(), cc.ravel()
    gains = np.column_stack([kk, cc, np.full_like(kk, fast.k), np.full_like(kk, fast.C1)])
    metrics, diverged = evaluate_points(spec, gains, workers=workers, scheduler=scheduler, progress=progress,
                                        desc=f"sweep {task}")
    table = _table(kk, cc, metrics, diverged, judge)
    columns = COLUMNS
    if monte_carlo:
        plants = sample_plants(uncertainty, monte_carlo, seed)
        mc_gains = np.repeat(gains, monte_carlo, axis=0)
        mc_theta = np.tile(plants.theta, (gains.shape[0], 1))
        mc_metrics, mc_div = evaluate_points(spec, mc_gains, mc_theta, workers=workers, scheduler=scheduler,
                                             progress=progress, desc=f"monte-carlo {task}",
                                             seeds=np.tile(plants.seeds, gains.shape[0]),
                                             encoder_noise=plants.encoder_noise)
        err = np.where(mc_div, np.nan, mc_metrics[:, METRICS.index("error")]).reshape(-1, monte_carlo)
        table.update(_statistics(err))
        flagged = np.array([v != "ok" for v in judge(mc_metrics)]).reshape(-1, monte_carlo)
        table["flagged_fraction"] = flagged.mean(axis=1)
        columns = COLUMNS + MC_COLUMNS
    built = closed_loop(spec)
    return SweepResult(task=task, kind=task_obj.kind, horizon=float(horizon), k_values=k_values,
                       c1_values=c1_values, table=table, fast=fast, rate=spec.sample_rate, step=built.step,
                       monte_carlo=monte_carlo, uncertainty=uncertainty.largest_relative if monte_carlo else 0.0,
                       columns=columns,
                       loop=loop.name if loop else None)


def _judge(config: Config, task, horizon: float):
    """``metrics (N, len(METRICS)) -> verdicts``: :func:`fjm_codegen.sim.verdict.classify` for this task."""
    reach = reachability(config.arm, task, horizon)
    scale = task_scale(config.arm, task)
    reachable = reach is None or reach.reachable
    return lambda metrics: classify_rows(np.atleast_2d(metrics), METRICS, horizon, scale, reachable)


def _statistics(err: np.ndarray) -> dict[str, np.ndarray]:
    ok = np.isfinite(err)
    frac = 1.0 - ok.mean(axis=1)
    stats = {c: np.full(err.shape[0], np.nan) for c in MC_COLUMNS}
    for i in range(err.shape[0]):
        e = err[i, ok[i]]
        if e.size:
            stats["error_mean"][i] = e.mean()
            stats["error_std"][i] = e.std(ddof=1) if e.size > 1 else 0.0
            stats["error_p95"][i] = np.percentile(e, 95)
            stats["error_max"][i] = e.max()
    stats["diverged_fraction"] = frac
    return stats


def _table(kk, cc, metrics, diverged, judge) -> dict[str, np.ndarray]:
    col = {name: metrics[:, i] for i, name in enumerate(METRICS)}
    error = np.where(diverged, np.nan, col["error"])
    return {
        "k": kk, "c1": cc, "error": error, "peak_torque": col["peak_torque"],
        "saturation_time": col["saturation_time"], "diverged": diverged.astype(float),
        "ise": np.where(diverged, np.nan, col["ise"]), "torque_cost": np.where(diverged, np.nan, col["torque_cost"]),
        "saturation_after": col["saturation_after"], "error_steady": np.where(diverged, np.nan, col["error_steady"]),
        "verdict": np.array(judge(metrics), dtype=object),
    }


def _check(k_values, c1_values, horizon, rate, step, monte_carlo, uncertainty, kind):
    if kind != "joint_velocity" and np.any(k_values <= 0):
        raise GridError(f"--k: the slow constraint gain must be positive, got {k_values.min():g}")
    if np.any(c1_values >= 0):
        raise GridError(f"--c1: C1 must be negative for the violation to decay (eq. 34), got {c1_values.max():g}")
    if not (math.isfinite(horizon) and horizon > 0):
        raise GridError(f"--horizon: must be a positive number of seconds, got {horizon:g}")
    if rate is not None and not (math.isfinite(rate) and rate > 0):
        raise GridError(f"--rate: must be a positive number of Hz, got {rate:g}")
    if rate is not None and rate * horizon < 1:
        raise GridError(f"--rate: {rate:g} Hz gives no sample within the {horizon:g} s horizon")
    if step is not None and not (math.isfinite(step) and 0 < step <= horizon):
        raise GridError(f"--step: must be positive and at most the horizon, got {step:g}")
    if monte_carlo < 0:
        raise GridError(f"--monte-carlo: must be >= 0, got {monte_carlo}")
    runs = len(k_values) * len(c1_values) * (1 + monte_carlo)
    if runs > MAX_RUNS:
        raise GridError(f"--monte-carlo/--k/--c1: {runs} runs; at most {MAX_RUNS} in one sweep")
    if not 0 <= uncertainty < 1:
        raise GridError(f"--uncertainty: must lie in [0, 1), got {uncertainty:g}")
