"""``fjm-codegen tune``: the gains (slow, or all four in a loop) by a global-then-local search, written back as a config."""

from __future__ import annotations

import argparse
from pathlib import Path

from fjm_codegen.cli.common import grid_scenario, values_may_be_negative
from fjm_codegen.cli.sweep import _fast, _task, add_loop_options
from fjm_codegen.config.schema import preset_path

HELP_EPILOG = """\
what is tuned:
  without --loop: the slow gains k, C1 only, within --k-bounds x --c1-bounds;
    the fast gains stay fixed (the task's, or --fast-k/--fast-c1). A --rate
    too slow for them finds nothing and says so (exit 2).
  with --loop NAME: all four gains, through that loop model (its rate, delay,
    encoders, ...) on the stateful controller built for it: the slow gains
    within --k-bounds x --c1-bounds, the fast gains within --fast-k-bounds x
    --fast-c1-bounds, whose default puts the fast poles -k_fast/sqrt(mu) and
    C1_fast/sqrt(mu) (mu = 1/min stiffness) between 0.02 and 2 rad per sample:
    HI = 2 sqrt(mu) rate, LO = HI/100 (0.2:20 and -20:-0.2 for the paper's arm
    at 1 kHz); and both fast laws unless --fast-law is given.
  The summary prints every tuned gain against its bounds and notes one that
  lies on an edge (within 1 %): the best gains may lie beyond it.

cost: (1/T) int ||e||^2 dt + rho (1/T) int sum (u_i/u_max)^2 dt over the
horizon T, e the task error (end-effector position error for end-effector
tasks), u the applied torques, rho = --torque-weight; with --loop both
integrals start after the transient. The printed cost is the sum of the
printed terms. Feasible gains keep some torque at the limit for at most
--max-saturation s, do not diverge, get the verdict ok (docs/verdicts.md)
and, unless --allow-worse-tracking, track no worse than the configured gains
(tracking term and error at the horizon). Stability: without --loop, and when
the task constrains as many rows as the arm has links, the loop linearised at
the horizon must be stable (printed: the largest real part of its
eigenvalues, or with --rate the spectral radius of the one-sample map minus
1; < 0 stable); with --loop, or on a redundant arm, no linearisation is made
and the run itself judges it (it must not diverge, verdict ok): the summary
says which. Search: the configured gains, a --grid x --grid log-spaced
lattice over the bounds, then bounded Nelder-Mead from the best feasible
point; the result never costs more than the configured gains. The config
written to --out is the input config with the task's tuned gains (and with
--loop the fast law) replaced; the command printed last regenerates the C
that was tuned (with --loop NAME the stateful controller for that loop).

CSV columns (--log): k, c1 (slow gains); k_fast, c1_fast (fast gains);
cost (empty if infeasible); tracking, torque (the two terms, unweighted);
error (at the horizon); saturation_time (s at the limit); stability (< 0:
stable; empty if not linearised or diverged); feasible (0/1); verdict (ok,
saturated, lost, diverged); reason (why infeasible).
"""


def _bounds(text: str, name: str) -> tuple[float, float]:
    from fjm_codegen.cli.common import UsageError

    parts = text.split(":")
    try:
        lo, hi = (float(v) for v in parts)
    except ValueError:
        raise UsageError(f"{name}: expected LO:HI, got {text!r}") from None
    return lo, hi


def generate_command(args, task: str) -> str:
    """The ``generate`` command that builds the C that was tuned: the written config (the path as given),
    an output directory beside it (not the default ``generated``), the task and, with ``--loop``, the
    stateful controller for that loop."""
    import shlex

    from fjm_codegen.cli.common import PROG

    out = Path(args.out)
    parts = [PROG, "generate", "--config", args.out, "--out", str(out.with_name(f"{out.stem}_generated")),
             "--task", task]
    if args.loop:
        parts += ["--loop", args.loop]
    return shlex.join(parts)


def cmd_tune(args) -> int:
    from fjm_codegen.cli.common import (
        UsageError,
        _load_config,
        loop_and_plant,
        output_file,
    )
    from fjm_codegen.config.write import relocate_urdf, write_text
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
        from fjm_codegen.design.tune import LOOP_HORIZON

        horizon = args.horizon if args.horizon is not None else (LOOP_HORIZON if loop else 2.0)
        rho = args.torque_weight if args.torque_weight is not None else (0.0 if loop else 1.0)
        scenario = grid_scenario(cfg, task, horizon=horizon, rate=args.rate, fast=_fast(args, cfg, task),
                                 step=args.step, loop=loop, plant=plant)
        result = tune(scenario, torque_weight=rho, max_saturation=args.max_saturation,
                      k_bounds=_bounds(args.k_bounds, "--k-bounds"), c1_bounds=_bounds(args.c1_bounds, "--c1-bounds"),
                      grid=args.grid, max_evaluations=args.max_evaluations, workers=args.workers,
                      allow_worse_tracking=args.allow_worse_tracking,
                      progress=not args.quiet, search_fast_law=args.fast_law is None,
                      fast_k_bounds=None if args.fast_k_bounds is None else _bounds(args.fast_k_bounds,
                                                                                      "--fast-k-bounds"),
                      fast_c1_bounds=None if args.fast_c1_bounds is None else _bounds(args.fast_c1_bounds,
                                                                                        "--fast-c1-bounds"))
    except TuneError as exc:
        raise UsageError(str(exc)) from None
    print(result.summary())
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_text(out, relocate_urdf(tuned_config_text(source, result), Path(source).parent, out.parent))
    what = f"the stateful controller for the loop {args.loop}" if args.loop else "the C"
    print(f"{args.out}: config with the tuned gains; regenerate {what} with: {generate_command(args, task)}")
    if args.log:
        print(f"{result.to_csv(args.log)}: {len(result.history)} evaluations (CSV)")
    return 0


def register(subparsers, common) -> None:
    p = subparsers.add_parser("tune", help="tune the slow gains k, C1 (with --loop all four gains) and write "
                                           "them back as a config",
                              description="Minimise tracking error plus a torque penalty over the slow gains of "
                                          "one task (with --loop NAME over the slow and the fast gains, in that "
                                          "loop model), subject to the torque limit and closed-loop stability.",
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
    p.add_argument("--k-bounds", default="0.5:50", help="search range of the slow k, LO:HI (default: 0.5:50)")
    p.add_argument("--c1-bounds", default="-1000:-1",
                   help="search range of the slow C1, LO:HI (default: -1000:-1)")
    p.add_argument("--fast-k-bounds", default=None,
                   help="with --loop: search range of the fast k, LO:HI (default: from the loop's rate, "
                        "2 sqrt(mu) rate / 100 : 2 sqrt(mu) rate, see below)")
    p.add_argument("--fast-c1-bounds", default=None,
                   help="with --loop: search range of the fast C1, LO:HI (default: the negatives of the fast k's)")
    p.add_argument("--grid", type=int, default=9, help="lattice points per axis of the global stage (default: 9)")
    p.add_argument("--max-evaluations", type=int, default=150,
                   help="closed-loop runs of the local stage (default: 150)")
    p.add_argument("--out", default="tuned.toml", help="config to write (default: tuned.toml)")
    p.add_argument("--log", default=None, help="write every evaluation as CSV (columns below)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_tune)
