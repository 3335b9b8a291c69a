"""``fjm-codegen sweep``: the error over a grid of slow gains (the paper's Fig. 11)."""

from __future__ import annotations

import argparse

from fjm_codegen.cli.common import grid_scenario, values_may_be_negative
from fjm_codegen.config.schema import Gains

HELP_EPILOG = """\
grids: START:STOP:COUNT (COUNT evenly spaced values, both ends included) or a
comma list, e.g. --k 1,2,5,10.

CSV columns: k, c1 (slow gains); error (task error norm at the horizon: the
end-effector position error in m for end-effector tasks, the link angle /
link rate error for joint tasks, the constraint violation for raw tasks;
empty if the run diverged); peak_torque (N m); saturation_time (s with some
torque at the limit); diverged (0/1); ise (integral of the squared error
norm); torque_cost (integral of sum (u_i/limit)^2); saturation_after (s at the
limit after the transient); error_steady (largest error over the second half
of the run); verdict (ok, saturated, lost or diverged: docs/verdicts.md).
With --monte-carlo also error_mean, error_std, error_p95, error_max (over the
perturbed plants that did not diverge), diverged_fraction and flagged_fraction
(perturbed plants whose verdict is not ok); verdict stays the nominal plant's.

The smallest error reported is the smallest among runs whose verdict is ok;
the heat map marks saturated, lost and diverged points.
"""


def _task(args, cfg) -> str:
    from fjm_codegen.cli.common import UsageError

    tasks = args.task or (["ellipse"] if "ellipse" in cfg.tasks else [])
    if len(tasks) != 1:
        raise UsageError(f"--task: give exactly one task (known: {', '.join(cfg.tasks)})")
    task = cfg.task(tasks[0])
    if task.inputs:
        raise UsageError(f"--task: '{tasks[0]}' takes its reference at run time ({', '.join(task.inputs)}); "
                         f"sweep and tune need a reference in closed form (a task whose expressions use t only)")
    return tasks[0]


def _fast(args, cfg, task) -> Gains:
    base = cfg.task(task).fast
    return Gains(k=base.k if args.fast_k is None else args.fast_k,
                 C1=base.C1 if args.fast_c1 is None else args.fast_c1)


def add_loop_options(p: argparse.ArgumentParser) -> None:
    """Options shared by sweep and tune: horizon, fast gains, rate, loop model, plant, step."""
    from fjm_codegen.cli.common import add_loop_arguments

    p.add_argument("--horizon", type=float, default=None,
                   help="seconds after the law is switched on (default: 2; tune --loop: 4)")
    p.add_argument("--fast-k", type=float, help="fast-law gain k for every run (default: the task's)")
    p.add_argument("--fast-c1", type=float, help="fast-law gain C1 for every run (default: the task's)")
    p.add_argument("--rate", type=float,
                   help="control rate in Hz (sampled data, zero-order hold); default: continuous control")
    add_loop_arguments(p)
    p.add_argument("--step", type=float,
                   help="RK4 step in s (default: 2/|fastest pole|, at most 2e-4)")
    p.add_argument("--workers", type=int, default=2, help="threads (default: 2)")


def add_uncertainty_option(p) -> None:
    """``--uncertainty U``: every relative bound of the plants' uncertainty ±U."""
    p.add_argument("--uncertainty", type=float, default=None, metavar="U",
                   help="every parameter of every link within +/-U (relative); friction, payload and encoder "
                        "noise stay as the config's [uncertainty] table gives them (default: the table, or "
                        "+/-0.1 without one)")


def cmd_sweep(args) -> int:
    from fjm_codegen.cli.common import (
        UsageError,
        _load_config,
        loop_and_plant,
        output_file,
        uncertainty_of,
    )
    from fjm_codegen.design.sweep import GridError, parse_grid, run_sweep

    output_file(args.out, "--out")
    output_file(args.plot, "--plot")
    cfg = _load_config(args)
    task = _task(args, cfg)
    loop, plant = loop_and_plant(args, cfg)
    try:
        k_values = parse_grid(args.k, "--k")
        c1_values = parse_grid(args.c1, "--c1")
        if args.workers < 1:
            raise GridError(f"--workers: must be at least 1, got {args.workers}")
        horizon = 2.0 if args.horizon is None else args.horizon
        scenario = grid_scenario(cfg, task, horizon=horizon, fast=_fast(args, cfg, task), rate=args.rate,
                                 step=args.step, loop=loop, plant=plant)
        result = run_sweep(scenario, k_values, c1_values, monte_carlo=args.monte_carlo,
                           uncertainty=uncertainty_of(args, cfg), seed=args.seed, workers=args.workers,
                           scheduler=args.scheduler, progress=not args.quiet)
    except GridError as exc:
        raise UsageError(str(exc)) from None
    out = result.to_csv(args.out)
    best = result.best()
    points = len(result.table["k"])
    extra = f" (+{points * result.monte_carlo} on perturbed plants)" if result.monte_carlo else ""
    counts = ", ".join(f"{v} {c}" for c, v in result.counts().items())
    print(f"{out}: {points} runs{extra} of {result.horizon:g} s (RK4 step {result.step:.3g} s): {counts}")
    if best is None:
        print("no run was ok: every point saturated, lost the task or diverged")
    else:
        print(f"smallest error {best['error']:.4g} at k={best['k']:g}, C1={best['c1']:g} (verdict ok)")
    if result.monte_carlo and best is not None:
        t = result.table
        i = int(((t["k"] == best["k"]) & (t["c1"] == best["c1"])).argmax())
        print(f"monte-carlo ({result.monte_carlo} plants, +/-{100 * result.uncertainty:g} %) at that point: "
              f"mean {t['error_mean'][i]:.4g}, std {t['error_std'][i]:.4g}, p95 {t['error_p95'][i]:.4g}, "
              f"max {t['error_max'][i]:.4g}, diverged {100 * t['diverged_fraction'][i]:.3g} %")
    if args.plot:
        result.plot(args.plot)
        print(f"{args.plot}: heat map")
    return 0


def register(subparsers, common) -> None:
    p = subparsers.add_parser("sweep", help="error after the horizon over a grid of slow gains (Fig. 11)",
                              description="Sweep the slow gains k and C1 of one task and record the error at "
                                          "the horizon, from the arm at rest hanging down.",
                              epilog=HELP_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    common(p, one_task=True, default_task="ellipse")
    values_may_be_negative(p)
    p.add_argument("--k", default="1:10:21", help="grid of the slow gain k (default: 1:10:21)")
    p.add_argument("--c1", default="-100:-5:21", help="grid of the slow gain C1 (default: -100:-5:21)")
    add_loop_options(p)
    p.add_argument("--out", default="sweep.csv", help="CSV file (default: sweep.csv)")
    p.add_argument("--plot", help="PNG heat map of the error (log colour scale)")
    p.add_argument("--scheduler", help="Dask scheduler address (tcp://HOST:PORT); default: run locally")
    p.add_argument("--monte-carlo", type=int, default=0, metavar="N",
                   help="also run every point on N plants drawn from the config's [uncertainty] table")
    add_uncertainty_option(p)
    p.add_argument("--seed", type=int, default=0,
                   help="first plant-sample number: the plants are SEED .. SEED+N-1 (simulate --plant-sample)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_sweep)
