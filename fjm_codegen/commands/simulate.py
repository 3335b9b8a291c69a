"""``fjm-codegen simulate``: closed-loop simulation of the full flexible-joint arm."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from ..verdict import transient_end

EPILOG = """\
modes:
  without --rate the controller is evaluated inside the right-hand side
  (continuous; SciPy LSODA, --rtol/--atol); with --rate HZ it runs at the
  sample instants and its torque is held between them (zero-order hold) while
  the plant is integrated by fixed-step RK4.

CSV columns (--out):
  t                  time, s
  q_link_i           link angle i, rad (i = 1..n; paper: q2)
  dq_link_i          link rate i, rad/s
  q_motor_i          motor angle i, rad (paper: q1)
  dq_motor_i         motor rate i, rad/s
  u_i                motor torque i the controller commanded, N m (with --loop the drive
                     applies it after its rate limit, quantum and delay)
  error              task error norm: ||q_link - q_d|| (rad, joint_angle),
                     ||q_link' - q_d'|| (rad/s, joint_velocity),
                     ||p - p_d|| (m, end_effector), ||A q' - c|| (raw)
  ex, ey             end_effector tasks only: p - p_d, m
  meas_q_link_i      with --loop: link angle i as the controller measured it, rad
  meas_q_motor_i     with --loop: motor angle i as the controller measured it, rad

summary line: TASK LABEL backend=B: VERDICT; ... where VERDICT is ok, saturated,
lost or diverged (rules: fjm_codegen.verdict; README, "Verdicts").
"""


#: Limits that keep a run within memory: trajectory rows held at once, control samples.
MAX_ROWS = 5e7
MAX_SAMPLES = 1e9


def _positive_float(what: str):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number of {what}, got {text!r}") from None
        if not math.isfinite(value) or value <= 0:
            raise argparse.ArgumentTypeError(f"must be a positive number of {what}, got {text}")
        return value
    return parse


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def summary_line(result, backend: str = "c") -> str:
    """``TASK LABEL backend=B: VERDICT; ...``: the verdict is the word after the colon."""
    unit = {"joint_angle": "rad", "joint_velocity": "rad/s", "end_effector": "m"}.get(result.task_kind, "")
    m = result.metrics
    what = result.verdict
    if result.diverged:
        what += f" at t = {result.diverged_at:.4g} s"
    elif m.get("bad_status", 0) > 0:
        what += f" ({int(m['bad_status'])} sample(s) with a controller error and zero torque)"
    elif result.reach is not None and not result.reach.reachable:
        what += f" (the reference leaves the workspace at t = {result.reach.first_exit:.3f} s)"
    after = result.horizon - transient_end(result.horizon)
    sat = 100 * m.get("saturation_after", 0.0) / after if after > 0 else 0.0
    return (f"{result.task} {result.label} backend={backend}: {what}; final error {result.error[-1]:.3e} {unit}; "
            f"steady max {m.get('error_steady', float('nan')):.3e} {unit}; max |u| {abs(result.u).max():.4g} N m; "
            f"at the limit {sat:.3g} % after {transient_end(result.horizon):.3g} s; {len(result.t)} rows; "
            f"wall {result.wall_time:.3f} s")


def register(subparsers, common) -> None:
    from ..cli import add_loop_arguments

    p = subparsers.add_parser(
        "simulate", help="simulate the full flexible-joint arm in closed loop (U-K or PID)",
        description="Simulate the full 4n-state flexible-joint arm in closed loop from the zero state.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    common(p, one_task=True)
    p.add_argument("--controller", choices=("uk", "pid"), default="uk",
                   help="uk: the generated U-K controller; pid: the section 4.1 baseline (default: uk)")
    p.add_argument("--backend", choices=("c", "numpy"), default="c",
                   help="c: compiled closed loop; numpy: the NumPy reference and plant (slow; default: c)")
    p.add_argument("--rate", type=_positive_float("Hz"), default=None,
                   help="control rate in Hz for sampled data with zero-order hold (default: continuous)")
    add_loop_arguments(p)
    p.add_argument("--stateless", action="store_true",
                   help="with --loop: run today's stateless controller through the loop (rates by differencing, "
                        "no delay compensation) instead of the stateful one built for it")
    p.add_argument("--dropout", default=None, metavar="T,N",
                   help="with --loop: the N measurements from time T (s) on are not finite (an injected fault)")
    p.add_argument("--horizon", type=_positive_float("seconds"), default=10.0, help="simulated time, s (default: 10)")
    p.add_argument("--pid-feedback", choices=("motor", "link"), default="motor",
                   help="angles the PID feeds back: motor (collocated, stable; default) or link (diverges)")
    p.add_argument("--dir", default=None,
                   help="run the controller generated in DIR/<task>/ (for instance a --real float build) "
                        "instead of building it from the config")
    p.add_argument("--real", choices=("double", "float"), default=None,
                   help="with --dir: which build to run when DIR/<task>/ holds both (default: the one there)")
    p.add_argument("--substeps", type=_positive_int, default=None,
                   help="RK4 steps per sample (default: step <= 50 us)")
    p.add_argument("--output-dt", type=_positive_float("seconds"), default=None,
                   help="output spacing, s (default: every sample; 1 ms when continuous)")
    p.add_argument("--rtol", type=_positive_float("(relative)"), default=1e-8, help="continuous mode rtol (1e-8)")
    p.add_argument("--atol", type=_positive_float("(absolute)"), default=1e-10, help="continuous mode atol (1e-10)")
    p.add_argument("--out", default=None, help="write the trajectory as CSV (columns below)")
    p.add_argument("--plot", default=None, help="write a PNG of error, angles (or rates) and torques")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..cli import UsageError, _load_config, loop_and_plant, output_file

    output_file(args.out, "--out")
    output_file(args.plot, "--plot")
    rows = args.horizon / (args.output_dt or (1.0 / args.rate if args.rate else 1e-3))
    if args.rate and args.rate * args.horizon > MAX_SAMPLES:
        raise UsageError(f"--rate: {args.rate:g} Hz over {args.horizon:g} s is more than {MAX_SAMPLES:.0e} samples")
    if rows > MAX_ROWS:
        option = "--output-dt" if args.output_dt else "--horizon"
        raise UsageError(f"{option}: {args.horizon:g} s of output gives more than {MAX_ROWS:.0e} rows "
                         f"(raise --output-dt)")
    cfg = _load_config(args)
    if not args.task or len(args.task) != 1:
        raise UsageError(f"--task: give exactly one task (known: {', '.join(sorted(cfg.tasks))})")
    name = args.task[0]
    task = cfg.task(name)
    loop, plant = loop_and_plant(args, cfg)
    if (loop is not None and not loop.ideal or plant is not None) and args.backend != "c":
        raise UsageError("--backend: loop effects and --plant run on the compiled loop only (--backend c)")
    controller = args.controller
    if args.dir is not None:
        from ..emit import REALS, controller_stem

        if args.controller != "uk" or args.backend != "c":
            raise UsageError("--dir: runs a generated U-K controller, only with --controller uk --backend c")
        directory = Path(args.dir) / name
        reals = [r for r in ((args.real,) if args.real else REALS)
                 if (directory / f"fjm_{controller_stem(name, r)}.c").exists()]
        if not reals:
            what = f"{args.real} " if args.real else ""
            raise UsageError(f"--dir: no generated {what}controller for task '{name}' in {args.dir}")
        if len(reals) > 1:
            raise UsageError(f"--real: {directory} holds a double and a float build; say which to run")
        controller = directory / f"fjm_{controller_stem(name, reals[0])}.h"
    if args.controller == "pid":
        from ..pid import check_task
        check_task(task)
    dropout = None
    if args.dropout is not None:
        if loop is None:
            raise UsageError("--dropout: needs --loop (faults are injected into the loop's measurements)")
        try:
            t0, count = args.dropout.split(",")
            dropout = (float(t0), int(count))
        except ValueError:
            raise UsageError(f"--dropout: expected T,N (seconds, samples), got {args.dropout!r}") from None
        if not (math.isfinite(dropout[0]) and dropout[0] >= 0 and dropout[1] >= 1):
            raise UsageError(f"--dropout: need T >= 0 and N >= 1, got {args.dropout!r}")
    if args.stateless and loop is None:
        raise UsageError("--stateless: needs --loop (without a loop the controller is the stateless one)")
    rate = args.rate
    if loop is not None and args.rate is None and args.output_dt is None and loop.rate * args.horizon > MAX_ROWS:
        raise UsageError(f"--output-dt: {args.horizon:g} s at {loop.rate:g} Hz gives more than {MAX_ROWS:.0e} rows")
    result = _run(args, cfg, name, controller, rate, loop, plant, dropout)  # IntegrationGaveUp: exit 1, one line
    print(summary_line(result, args.backend))
    if args.out:
        print(f"wrote {result.to_csv(args.out)}")
    if args.plot:
        result.plot(args.plot)
        print(f"wrote {args.plot}")
    return 0


def _run(args, cfg, name, controller, rate, loop, plant, dropout):
    from ..simulate import simulate

    return simulate(cfg, name, controller, rate=rate, horizon=args.horizon, backend=args.backend,
                    pid_feedback=args.pid_feedback, substeps=args.substeps, output_dt=args.output_dt,
                    rtol=args.rtol, atol=args.atol, progress=args.backend == "numpy", loop=loop, plant=plant,
                    stateless=args.stateless, dropout=dropout)
