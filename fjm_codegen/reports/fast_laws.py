"""The paper's fast law against the corrected one (see docs/corrected_fast_law.md).

For each task of the config and both laws, in continuous time and sampled
at 10 kHz: steady error (max over the last 5 s of a 10 s run), error at 2 s,
peak torque; the per-step cost of the float32 build on the Cortex-M4F target;
and the error at the horizon under Monte-Carlo plant uncertainty, to show how
much of the gain survives a model that is not exact. For the paper preset
(:func:`fjm_codegen.reports.report.is_paper_preset`) the tasks are taken in the
paper's order and the Monte-Carlo runs cover velocity and ellipse, as in
docs/fast_law_comparison.md; for any other config every task is run.

With a loop model (``loop``, ``--loop NAME``) every tracking run and every
Monte-Carlo plant goes through it instead (the stateful controller built for
that loop, at the loop's rate); ``plant`` (``--plant FILE``) simulates another
arm under the controller designed for the config's.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from fjm_codegen.config.schema import Arm, Config, LoopModel
from fjm_codegen.progress import progress_enabled
from fjm_codegen.reports.runs import PAPER_TASKS, is_paper_preset, metrics, unit_of
from fjm_codegen.sim.scenario import Scenario
from fjm_codegen.sim.simulate import simulate

LAWS = ("paper", "corrected")
TASKS = PAPER_TASKS
#: Tasks of the Monte-Carlo runs for the paper preset (the angle task is exact under both laws).
PAPER_MC_TASKS = ("velocity", "ellipse")


def report_tasks(config: Config) -> tuple[str, ...]:
    """The tasks compared: the paper's three in order for the paper preset, else every task of ``config``."""
    return TASKS if is_paper_preset(config) else tuple(config.tasks)


def with_fast_law(config: Config, law: str) -> Config:
    """``config`` with every task on fast law ``law``."""
    return replace(config, tasks={k: replace(v, fast_law=law) for k, v in config.tasks.items()})


@dataclass(frozen=True)
class Row:
    task: str
    unit: str
    law: str
    mode: str  # "continuous", "<rate> Hz" or "loop <name>"
    steady_max: float | None
    error_at_2s: float | None
    peak_torque: float
    peak_torque_steady: float


def run_tracking(config: Config, rate: float = 10_000.0, horizon: float = 10.0, progress: bool = True,
                 tasks=None, loop: LoopModel | None = None, plant: Arm | None = None) -> list[Row]:
    """Simulate ``tasks`` (default :func:`report_tasks`) with both laws, continuous and at ``rate``.

    With a ``loop`` each task and law runs once, through it (its rate; ``rate`` is
    not used); ``plant`` is the arm simulated. The progress bar shows only when
    ``progress`` is set and standard error is a terminal.
    """
    from tqdm import tqdm

    tasks = report_tasks(config) if tasks is None else tuple(tasks)
    rates = (None, rate) if loop is None else (loop.rate,)
    jobs = [(task, law, r) for task in tasks for law in LAWS for r in rates]
    rows = []
    for task, law, r in tqdm(jobs, desc="fast-law runs", disable=not progress_enabled(progress)):
        result = simulate(with_fast_law(config, law), task, "uk", rate=r, horizon=horizon,
                          output_dt=1e-4 if r is None else None, loop=loop, plant=plant)
        m = metrics(result)
        steady = result.t >= horizon - 5.0
        mode = f"loop {loop.name}" if loop is not None else ("continuous" if r is None else f"{r:g} Hz")
        rows.append(Row(task, unit_of(result.task_kind) or "-", law, mode, m.steady_max, m.error_at_2s,
                        m.peak_torque, float(np.max(np.abs(result.u[steady])))))
    return rows


def run_target_cost(config: Config, count: int = 16, tasks=None) -> dict[tuple[str, str], tuple[float, bool]]:
    """Mean M4F instructions per float32 step and the on-target check, per (task, law)."""
    from fjm_codegen import target

    if target.missing_tools():
        return {}
    out = {}
    for task in (report_tasks(config) if tasks is None else tuple(tasks)):
        for law in LAWS:
            cfg = with_fast_law(config, law)
            run = target.run_on_target(target.emit_task(cfg, task, "float"),
                                       target.make_cases(cfg, task, "float", count))
            out[(task, law)] = (float(np.mean(run.instructions)), bool(run.passed))
    return out


def run_monte_carlo(config: Config, samples: int = 100, uncertainties=(0.001, 0.01, 0.1), horizon: float = 10.0,
                    progress: bool = True, tasks=None, loop: LoopModel | None = None,
                    plant: Arm | None = None) -> dict[tuple[str, str, float], dict[str, float]]:
    """Error at ``horizon`` on the nominal plant and on ``samples`` perturbed plants.

    Keyed by (task, law, uncertainty); the same plants are used for both laws. ``tasks`` defaults to
    velocity and ellipse for the paper preset and to every task otherwise. With a ``loop`` every
    plant runs through it (:func:`fjm_codegen.design.sweep.run_sweep`); ``plant`` is the nominal plant
    that is perturbed (default: the config's arm).
    """
    from fjm_codegen.design.sweep import run_sweep

    if tasks is None:
        tasks = PAPER_MC_TASKS if is_paper_preset(config) else tuple(config.tasks)
    out = {}
    for task in tasks:
        for uncertainty in uncertainties:
            for law in LAWS:
                cfg = with_fast_law(config, law)
                slow = cfg.task(task).slow
                res = run_sweep(Scenario.of(cfg, task, horizon=horizon, loop=loop, plant=plant),
                                [slow.k if slow.k > 0 else 1.0], [slow.C1], monte_carlo=samples,
                                uncertainty=uncertainty, progress=progress_enabled(progress))
                out[(task, law, uncertainty)] = {c: float(res.table[c][0]) for c in
                                                 ("error", "error_mean", "error_p95", "error_max",
                                                  "diverged_fraction")}
    return out


def _f(v, digits: int = 2) -> str:
    return "-" if v is None or not np.isfinite(v) else f"{v:.{digits}e}"


def markdown(rows: list[Row], cost: dict, mc: dict, samples: int, command: str, paper: bool = True,
             loop: LoopModel | None = None, plant: Arm | None = None) -> str:
    """The comparison as markdown; ``paper``: the config is the paper preset (else the config's gains are named).

    ``loop``, ``plant``: the runs went through that loop model, on that arm; the set-up says so.
    """
    gains = "paper's gains" if paper else "the config's gains (not the paper's preset)"
    lines = [
        "# Paper's fast law against the corrected fast law"
        + ("" if loop is None else f", through the loop `{loop.name}`"),
        "",
        f"Regenerate with `{command}`. Full flexible plant, {gains}, from the arm at rest hanging down.",
        "The derivation is in [corrected_fast_law.md](corrected_fast_law.md).",
        "",
    ]
    if loop is not None:
        lines += [f"Every run, on the nominal and on the perturbed plants, goes through the loop `{loop.name}` "
                  f"(`[loop.{loop.name}]` of the config: {loop.describe()}), with the stateful controller that "
                  f"`fjm-codegen generate --loop {loop.name}` emits for each law.", ""]
    if plant is not None:
        lines += [f"Simulated arm (`--plant`): masses {list(plant.mass)} kg, lengths {list(plant.length)} m, "
                  f"J = {list(plant.motor_inertia)} kg m^2, K = {list(plant.stiffness)} N m/rad; the "
                  "controllers keep the config's arm.", ""]
    lines += [
        "## Tracking",
        "",
        "Steady error: max over the last 5 s of a 10 s run. Peak torque: over the whole run (the start always",
        "saturates) and over the last 5 s.",
        "",
        "| task | unit | mode | steady error, paper | steady error, corrected | ratio | error at 2 s, paper | "
        "error at 2 s, corrected | peak torque, paper (last 5 s) | peak torque, corrected (last 5 s) |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    by = {(r.task, r.law, r.mode): r for r in rows}
    tasks = list(dict.fromkeys(r.task for r in rows))
    for task in tasks:
        for mode in dict.fromkeys(r.mode for r in rows):
            p, c = by[(task, "paper", mode)], by[(task, "corrected", mode)]
            ratio = p.steady_max / c.steady_max if p.steady_max and c.steady_max else None
            lines.append(
                f"| {task} | {p.unit} | {mode} | "
                f"{_f(p.steady_max)} | {_f(c.steady_max)} | {'-' if ratio is None else f'{ratio:.3g}x'} | "
                f"{_f(p.error_at_2s)} | {_f(c.error_at_2s)} | "
                f"{p.peak_torque:.4g} ({p.peak_torque_steady:.3g}) N m | {c.peak_torque:.4g} ({c.peak_torque_steady:.3g}) N m |")
    lines += ["", "## Per-step cost on the Cortex-M4F (float32)", ""]
    if cost:
        lines += ["Mean instructions per call of `fjm_<task>_control` under QEMU (`-icount shift=0`), and the "
                  "on-target check against the NumPy reference within the float error budget."
                  + ("" if loop is None else " This is the stateless law's step; the estimator and delay "
                     "predictor of the loop's stateful controller are not included."), "",
                  "| task | paper | corrected | on-target check (paper / corrected) |", "| --- | ---: | ---: | --- |"]
        for task in tasks:
            (ip, okp), (ic, okc) = cost[(task, "paper")], cost[(task, "corrected")]
            lines.append(f"| {task} | {ip:.0f} | {ic:.0f} | {'PASS' if okp else 'FAIL'} / {'PASS' if okc else 'FAIL'} |")
    else:
        lines.append("Not measured: the ARM toolchain or QEMU is not installed.")
    lines += [
        "", f"## Under plant uncertainty ({samples} plants per level)", "",
        "The controller keeps the nominal parameters; each of the plant's masses, lengths, centres of mass,",
        "inertias, motor inertias and stiffnesses is scaled by an independent factor uniform in",
        "[1 - u, 1 + u] (see `fjm-codegen sweep --monte-carlo`). Error at 10 s, "
        + ("continuous time (fixed-step\nRK4 of the sweep)." if loop is None else f"through the loop `{loop.name}`."),
        "",
        "| task | u | law | nominal plant | mean | 95th percentile | max | diverged |",
        "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for (task, law, u), s in mc.items():
        lines.append(f"| {task} | {u:g} | {law} | {_f(s['error'])} | {_f(s['error_mean'])} | {_f(s['error_p95'])} | "
                     f"{_f(s['error_max'])} | {s['diverged_fraction'] * 100:.0f} % |")
    lines += [""]
    if not paper or loop is not None or plant is not None:  # the conclusion below was drawn from the
        # paper preset's continuous runs on its own arm
        return "\n".join(lines)
    lines += [
        "The correction differentiates the model's slow torque. With an exact model it removes the residual",
        "error left by the paper's frozen-e_s assumption; with a perturbed plant the model error itself",
        "dominates, and the two laws end up alike: the correction does not make the law robust to parameter",
        "errors, which is the paper's stated future work.",
        "",
    ]
    return "\n".join(lines)


def build_fast_law_report(config: Config, out: Path, samples: int = 100, uncertainties=(0.001, 0.01, 0.1),
                          progress: bool = True, command: str = "fjm-codegen compare-fast-laws --out docs",
                          loop: LoopModel | str | None = None, plant: Arm | None = None,
                          horizon: float = 10.0, target: bool = True) -> dict:
    """Run everything and write ``fast_law_comparison.md`` into ``out``.

    ``loop`` (a :class:`LoopModel` or the name of one of the config's): every
    tracking and Monte-Carlo run goes through it; ``plant``: the arm simulated.
    """
    if isinstance(loop, str):
        loop = config.loop(loop)
    rows = run_tracking(config, horizon=horizon, progress=progress, loop=loop, plant=plant)
    cost = run_target_cost(config) if target else {}
    mc = run_monte_carlo(config, samples, uncertainties, horizon=horizon, progress=progress, loop=loop, plant=plant)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "fast_law_comparison.md"
    path.write_text(markdown(rows, cost, mc, samples, command, paper=is_paper_preset(config), loop=loop, plant=plant),
                    encoding="utf-8")
    return {"rows": rows, "cost": cost, "monte_carlo": mc, "path": path, "loop": loop}
