"""``fjm-codegen simulate``: closed-loop simulation of the full flexible-joint arm."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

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
  u_i                motor torque i, N m (held until the next sample)
  error              task error norm: ||q_link - q_d|| (rad, joint_angle),
                     ||q_link' - q_d'|| (rad/s, joint_velocity),
                     ||p - p_d|| (m, end_effector), ||A q' - c|| (raw)
  ex, ey             end_effector tasks only: p - p_d, m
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


def register(subparsers, common) -> None:
    p = subparsers.add_parser(
        "simulate", help="simulate the full flexible-joint arm in closed loop (U-K or PID)",
        description="Simulate the full 4n-state flexible-joint arm in closed loop from the zero state.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    common(p)
    p.add_argument("--controller", choices=("uk", "pid"), default="uk",
                   help="uk: the generated U-K controller; pid: the section 4.1 baseline (default: uk)")
    p.add_argument("--backend", choices=("c", "numpy"), default="c",
                   help="c: compiled closed loop; numpy: the NumPy reference and plant (slow; default: c)")
    p.add_argument("--rate", type=_positive_float("Hz"), default=None,
                   help="control rate in Hz for sampled data with zero-order hold (default: continuous)")
    p.add_argument("--horizon", type=_positive_float("seconds"), default=10.0, help="simulated time, s (default: 10)")
    p.add_argument("--pid-feedback", choices=("motor", "link"), default="motor",
                   help="angles the PID feeds back: motor (collocated, stable; default) or link (diverges)")
    p.add_argument("--dir", default=None,
                   help="run the controller generated in DIR/<task>/ (for instance a --real float build) "
                        "instead of building it from the config")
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
    from ..cli import UsageError, _load_config, output_file
    from ..simulate import simulate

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
    controller = args.controller
    if args.dir is not None:
        if args.controller != "uk" or args.backend != "c":
            raise UsageError("--dir: runs a generated U-K controller, only with --controller uk --backend c")
        directory = Path(args.dir) / name
        if not (directory / f"fjm_{name}.c").exists():
            raise UsageError(f"--dir: no generated controller for task '{name}' in {args.dir}")
        controller = directory
    if args.controller == "pid":
        from ..pid import check_task
        check_task(task)
    result = simulate(cfg, name, controller, rate=args.rate, horizon=args.horizon, backend=args.backend,
                      pid_feedback=args.pid_feedback, substeps=args.substeps, output_dt=args.output_dt,
                      rtol=args.rtol, atol=args.atol, progress=args.backend == "numpy")
    unit = {"joint_angle": "rad", "joint_velocity": "rad/s", "end_effector": "m"}.get(result.task_kind, "")
    status = f"DIVERGED at t = {result.diverged_at:.4g} s" if result.diverged else "ok"
    print(f"{name} {result.label} backend={args.backend}: {status}; final error {result.error[-1]:.3e} {unit}; "
          f"max |u| {abs(result.u).max():.4g} N m; {len(result.t)} rows; wall {result.wall_time:.3f} s")
    if args.out:
        print(f"wrote {result.to_csv(args.out)}")
    if args.plot:
        result.plot(args.plot)
        print(f"wrote {args.plot}")
    return 0
