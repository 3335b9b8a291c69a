"""``fjm-codegen target``: build controllers for a Cortex-M4F, run them under QEMU, report their size.

``target run`` cross-compiles each controller, runs it at host-written states
on QEMU's mps2-an386 and compares the torques with the NumPy reference (and
with the host's build); ``target size`` prints the footprint. Exit code 1 if a
controller fails its check.
"""

from __future__ import annotations

import sys
from pathlib import Path

from tqdm import tqdm


def _check_tools():
    from ..cli import UsageError
    from ..target import missing_tools

    missing = missing_tools()
    if missing:
        raise UsageError(f"target: {', '.join(missing)} not found (install gcc-arm-none-eabi, "
                         "libnewlib-arm-none-eabi and qemu-system-arm)")


def _reals(args) -> list[str]:
    return ["float", "double"] if args.real == "both" else [args.real]


def cmd_target(args) -> int:
    from ..cli import _load_config, _tasks
    from ..target import TargetError, check_on_target, emit_task, footprint

    _check_tools()
    cfg = _load_config(args)
    jobs = [(task, real) for real in _reals(args) for task in _tasks(args, cfg)]
    failed = 0
    try:
        if args.action == "size":
            print(f"{'task':<12} {'real':<6} {'text':>6} {'data':>5} {'bss':>4} {'linked text':>11} "
                  f"{'linked data':>11} {'stack':>6}  heap  recursion")
            for task, real in jobs:
                keep = Path(args.keep) / f"{task}_{real}" if args.keep else None
                fp = footprint(emit_task(cfg, task, real), keep)
                print(f"{task:<12} {real:<6} {fp.text:>6} {fp.data:>5} {fp.bss:>4} {fp.linked_text:>11} "
                      f"{fp.linked_data:>11} {fp.stack:>6}  {'no' if fp.heap_free else 'YES'}   "
                      f"{'no' if fp.recursion_free else 'YES'}")
                failed += not (fp.heap_free and fp.recursion_free)
        else:
            for task, real in tqdm(jobs, desc="on target", unit="controller", file=sys.stderr,
                                   disable=not sys.stderr.isatty()):
                keep = Path(args.keep) / f"{task}_{real}" if args.keep else None
                check = check_on_target(cfg, task, real, count=args.states, reps=args.reps, seed=args.seed,
                                        directory=keep)
                print(check.summary())
                failed += not check.passed
    except TargetError as exc:
        print(f"fjm-codegen: target: {exc}", file=sys.stderr)
        return 1
    if failed:
        print(f"fjm-codegen: {failed} controller(s) failed on the target", file=sys.stderr)
        return 1
    return 0


def register(subparsers, common):
    from ..cli import _positive_int

    p = subparsers.add_parser("target", help="cross-compile for a Cortex-M4F, run under QEMU, report the footprint")
    p.add_argument("action", nargs="?", choices=("run", "size"), default="run",
                   help="run: check on QEMU against the reference (default); size: footprint")
    common(p)
    p.add_argument("--real", choices=("float", "double", "both"), default="both", help="arithmetic (default: both)")
    p.add_argument("--states", type=_positive_int, default=48, help="states per controller (default: 48)")
    p.add_argument("--reps", type=_positive_int, default=8, help="timed calls per state (default: 8)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the states")
    p.add_argument("--keep", help="keep the build files (sources, objects, firmware images) under this directory")
    p.set_defaults(func=cmd_target)
