"""``fjm-codegen tune``: slow gains by a global-then-local search, written back as a config."""

from __future__ import annotations

import argparse
from pathlib import Path

from fjm_codegen.cli.common import values_may_be_negative
from fjm_codegen.cli.sweep import _fast, _task, add_loop_options
from fjm_codegen.config.schema import preset_path
from fjm_codegen.design.tune import LOOP_HORIZON

HELP_EPILOG = """\
cost: (1/T) int ||e||^2 dt + rho (1/T) int sum (u_i/u_max)^2 dt over the
horizon T, e the task error (end-effector position error for end-effector
tasks), u the applied torques, rho = --torque-weight; the printed cost is the
sum of the printed terms. Feasible gains keep some torque at the limit for at
most --max-saturation s, do not diverge, give a stable linearised loop at the
horizon (at --rate if given), get the verdict ok (README, "Verdicts") and,
unless --allow-worse-tracking, track no worse than the configured gains
(tracking term and error at the horizon). With --loop NAME every run goes
through that loop model (its rate, delay, encoders, ...). Search:
the configured gains, a --grid x --grid log-spaced lattice over the bounds,
then bounded Nelder-Mead from the best feasible point; the result never costs
more than the configured gains. Only the slow gains are tuned: a --rate too
slow for the fixed fast gains finds nothing and says so (exit 2). The config
written to --out is the input config with the task's slow gains replaced: pass
it to 'fjm-codegen generate --config'.

CSV columns (--log): k, c1 (slow gains); cost (empty if infeasible);
tracking, torque (the two terms, unweighted); error (at the horizon);
saturation_time (s at the limit); stability (< 0: stable); feasible (0/1);
verdict (ok, saturated, lost, diverged); reason (why infeasible).
"""


def _bounds(text: str, name: str) -> tuple[float, float]:
    from fjm_codegen.cli.common import UsageError

    parts = text.split(":")
    try:
        lo, hi = (float(v) for v in parts)
    except ValueError:
        raise UsageError(f"{name}: expected LO:HI, got {text!r}") from None
    return lo, hi


def cmd_tune(args) -> int:
    from fjm_codegen.cli.common import (
        UsageError,
        _load_config,
        loop_and_plant,
        output_file,
    )
    from fjm_codegen.design.tune import TuneError, tune, tuned_config_text

    output_file(args.out, "--out", make_parent=True)
    output_file(args.log, "--log")
    cfg = _load_config(args)
    task = _task(args, cfg)
    loop, plant = loop_and_plant(args, cfg)
    source = Path(args.config) if args.config else preset_path("paper")
    if args.workers < 1:
        raise UsageError(f"--workers: must be at least 1, got {args.workers}")
    try:
        horizon = args.horizon if args.horizon is not None else (LOOP_HORIZON if loop else 2.0)
        rho = args.torque_weight if args.torque_weight is not None else (0.0 if loop else 1.0)
        result = tune(cfg, task, horizon=horizon, rate=args.rate, fast=_fast(args, cfg, task), step=args.step,
                      torque_weight=rho, max_saturation=args.max_saturation,
                      k_bounds=_bounds(args.k_bounds, "--k-bounds"), c1_bounds=_bounds(args.c1_bounds, "--c1-bounds"),
                      grid=args.grid, max_evaluations=args.max_evaluations, workers=args.workers,
                      allow_worse_tracking=args.allow_worse_tracking, loop=loop, plant=plant,
                      progress=not args.quiet, search_fast_law=args.fast_law is None)
    except TuneError as exc:
        raise UsageError(str(exc)) from None
    print(result.summary())
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(tuned_config_text(source, result), encoding="utf-8")
    print(f"{out}: config with the tuned gains; regenerate the C with: "
          f"fjm-codegen generate --config {out} --task {task}")
    if args.log:
        print(f"{result.to_csv(args.log)}: {len(result.history)} evaluations (CSV)")
    return 0


def register(subparsers, common) -> None:
    p = subparsers.add_parser("tune", help="tune the slow gains k, C1 and write them back as a config",
                              description="Minimise tracking error plus a torque penalty over the slow gains of "
                                          "one task, subject to the torque limit and closed-loop stability.",
                              epilog=HELP_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    common(p, one_task=True, default_task="ellipse")
    values_may_be_negative(p)
    add_loop_options(p)
    p.add_argument("--torque-weight", type=float, default=None,
                   help="rho of the cost (default: 1; with --loop 0: steady tracking only)")
    p.add_argument("--allow-worse-tracking", action="store_true",
                   help="let the cost trade tracking for torque; by default the tuned gains track no worse than "
                        "the configured ones (tracking term and error at the horizon)")
    p.add_argument("--max-saturation", type=float, default=0.1,
                   help="longest time in s with a torque at the limit (default: 0.1)")
    p.add_argument("--k-bounds", default="0.5:50", help="search range of k, LO:HI (default: 0.5:50)")
    p.add_argument("--c1-bounds", default="-1000:-1", help="search range of C1, LO:HI (default: -1000:-1)")
    p.add_argument("--grid", type=int, default=9, help="lattice points per axis of the global stage (default: 9)")
    p.add_argument("--max-evaluations", type=int, default=150,
                   help="closed-loop runs of the local stage (default: 150)")
    p.add_argument("--out", default="tuned.toml", help="config to write (default: tuned.toml)")
    p.add_argument("--log", default=None, help="write every evaluation as CSV (columns below)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_tune)
