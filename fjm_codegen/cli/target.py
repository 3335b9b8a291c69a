"""``fjm-codegen target``: build controllers for a Cortex-M4F or M7, run them under QEMU, report their size.

``target run`` cross-compiles each controller, runs it at host-written states
on QEMU's mps2-an386 (``--cpu cortex-m7``: mps2-an500, with the
double-precision FPU) and compares the torques with the NumPy reference (and
with the host's build); ``target size`` prints the footprint. Exit code 1 if a
controller fails its check. With ``--dir DIR`` the controllers are the files
under ``DIR`` (as ``generate --out DIR`` wrote them), used exactly as they
are, instead of a fresh emission from the config. With ``--loop NAME`` the
controller is the stateful one for the config's ``[loop.NAME]`` (``generate
--loop NAME``): ``run`` feeds it a sequence of measurements recorded in a
closed-loop run, through ``init``/``step`` on the target and on the host, and
prints the instructions per step; ``size`` measures the image of ``step``.

Every check prints how many of its cases compared torques below the limit
(``unclipped=K/N``): a clipped torque shows the clip, not the law. ``run``
fails a stateless check with fewer than half its sampled states unclipped
(``target.MIN_UNCLIPPED_FRACTION``). ``run --loop`` also checks the build's
law (the function ``step`` calls) at sampled states the same way, and warns
when fewer than a quarter of the recorded steps' torques are unclipped
(``target.MIN_STEP_UNCLIPPED_FRACTION``), as from rest at 1 kHz.

A controller that takes run-time inputs ``r`` or parameters ``p`` is checked
at sampled ``r`` and ``p`` and at error cases (non-finite or invalid entries);
for the float ones ``run`` also measures the paper preset's baked ellipse and
prints the ratio of the costs (``cost:`` lines). ``run --loop`` of such a task
records its closed-loop run on the reference of ``--reference FILE.csv`` (for
a task with inputs) and, with a runtime payload, with half the last link's
mass at its tip in the plant and in ``p``.
"""

from __future__ import annotations

import sys
from pathlib import Path

from tqdm import tqdm

from fjm_codegen.cli.common import values_may_be_negative

#: ``--cpu`` values, the default first: the names of ``fjm_codegen.target.CPUS`` (not imported here, to keep
#: the command line quick to start).
CPU_NAMES = ("cortex-m4", "cortex-m7")


def _check_tools():
    from fjm_codegen.cli.common import UsageError
    from fjm_codegen.target.toolchain import missing_tools

    missing = missing_tools()
    if missing:
        raise UsageError(f"target: {', '.join(missing)} not found (install gcc-arm-none-eabi, "
                         "libnewlib-arm-none-eabi and qemu-system-arm)")


def _reals(args) -> list[str]:
    return ["float", "double"] if args.real == "both" else [args.real]


def _jobs_from_dir(args, cfg) -> list[tuple[str, str, object]]:
    """``(task, real, emitted)`` for the controllers under ``--dir``; bad input is a UsageError."""
    from fjm_codegen.cli.common import PROG, UsageError
    from fjm_codegen.codegen.emit import controller_stem
    from fjm_codegen.codegen.harness import controller_info
    from fjm_codegen.target.toolchain import load_emitted

    directory = Path(args.dir)
    if not directory.is_dir():
        raise UsageError(f"--dir: {directory} is not a directory (run '{PROG} generate --out {directory}' first)")
    names = list(dict.fromkeys(args.task)) if args.task else list(cfg.tasks)
    jobs = []
    for task in names:
        reals = [r for r in _reals(args) if (directory / task / f"fjm_{controller_stem(task, r)}.h").is_file()]
        if not reals and (args.task or args.real != "both"):
            what = "" if args.real == "both" else f"{args.real} "
            raise UsageError(f"--dir: no generated {what}controller for task '{task}' in {directory}")
        for real in reals:
            try:
                emitted = load_emitted(directory, task, real)
            except (OSError, ValueError) as exc:
                raise UsageError(f"--dir: {directory / task}: {exc}") from None
            info = controller_info(emitted.header)
            n = info.n_links
            if n != cfg.arm.n:
                raise UsageError(f"--dir: {directory / task}: the controller is for a {n}-link arm but the config "
                                 f"has {cfg.arm.n} links (give the --config it was generated from)")
            spec = cfg.task(task)
            if (info.n_r, info.n_p) != (spec.n_r, spec.n_p):
                raise UsageError(f"--dir: {directory / task}: the controller takes r[{info.n_r}] and p[{info.n_p}] "
                                 f"but the config's task '{task}' has r[{spec.n_r}] and p[{spec.n_p}] (give the "
                                 "--config it was generated from)")
            jobs.append((task, real, emitted))
    if not jobs:
        raise UsageError(f"--dir: no generated controller in {directory} for the tasks "
                         f"{', '.join(names)} (run '{PROG} generate --out {directory}' first)")
    return jobs


def _check_loop_builds(args, jobs) -> None:
    """With ``--loop`` and ``--dir``: every controller found must be the stateful one for that loop."""
    from fjm_codegen.cli.common import UsageError

    for task, _real, emitted in jobs:
        where = Path(args.dir) / task
        if f"int fjm_{emitted.stem}_step(" not in emitted.header:
            raise UsageError(f"--loop: {where}: fjm_{emitted.stem}.h has no stateful API "
                             f"(generate it with --loop {args.loop})")
        if f'Loop "{args.loop}":' not in emitted.header:
            raise UsageError(f"--loop: {where}: fjm_{emitted.stem}.h is not built for the loop '{args.loop}'")


def _loop_references(args, cfg, jobs, loop) -> dict:
    """``run --loop``: the reference of each task with run-time inputs, from ``--reference FILE.csv``.

    The recorded closed-loop run, and the steps fed from it, follow that
    reference; a task without inputs ignores it.
    """
    from fjm_codegen.cli.common import UsageError

    refs = {}
    for task, _real, _emitted in jobs:
        spec = cfg.task(task)
        if not spec.inputs:
            continue
        if args.reference is None:
            raise UsageError(f"--reference: run --loop {loop} of task '{task}' records a closed-loop run, and the "
                             f"task takes its reference at run time ({', '.join(spec.inputs)}); give "
                             f"--reference FILE.csv with columns t, {', '.join(spec.inputs)}")
        if task not in refs:
            from fjm_codegen.cli.common import load_reference_option

            refs[task] = load_reference_option(args.reference, spec.inputs)
    return refs


def print_runtime_cost(checks, reps: int, states: int, seed: int, cpu: str | None = None) -> None:
    """For float controllers that take r or p: their cost against the baked ellipse of the paper preset.

    The baseline is measured in the same way, in the same firmware, on the same ``cpu``, now.
    """
    from fjm_codegen.target.checks import RUNTIME_COST_GOAL, baked_baseline

    runtime = [c for c in checks if c.cases.real == "float" and (c.cases.r.shape[1] or c.cases.p.shape[1])]
    if not runtime:
        return
    base = baked_baseline(count=states, reps=reps, seed=seed, cpu=cpu)
    b = base.instructions.mean()
    print(f"baseline: the paper preset's baked ellipse, float: instructions/step mean={b:.0f} "
          f"({'PASS' if base.passed else 'FAIL'} on the target)")
    for check in runtime:
        mean = check.instructions.mean()
        ratio = mean / b
        verdict = "met" if ratio <= RUNTIME_COST_GOAL else "NOT met"
        print(f"cost: {check.cases.task} float r[{check.cases.r.shape[1]}] p[{check.cases.p.shape[1]}] "
              f"{mean:.0f} instructions/step = {ratio:.3f} x the baked ellipse ({100 * (ratio - 1):+.1f} %); "
              f"goal <= {RUNTIME_COST_GOAL:.2f} x: {verdict}")


def cmd_target(args) -> int:
    from fjm_codegen.cli.common import _load_config, _tasks
    from fjm_codegen.target.checks import check_on_target
    from fjm_codegen.target.cost import footprint
    from fjm_codegen.target.steps import check_steps_on_target, emit_loop_task
    from fjm_codegen.target.toolchain import TargetError, emit_task

    _check_tools()
    cfg = _load_config(args)
    loop = args.loop
    if loop is not None:
        cfg.loop(loop)  # an unknown name is bad input
    if args.dir is not None:
        jobs = _jobs_from_dir(args, cfg)
        if loop is not None:
            _check_loop_builds(args, jobs)
    else:
        jobs = [(task, real, None) for real in _reals(args) for task in _tasks(args, cfg)]
    refs = _loop_references(args, cfg, jobs, loop) if loop is not None and args.action == "run" else {}
    if args.reference is not None and not refs:
        from fjm_codegen.cli.common import UsageError

        raise UsageError("--reference: only 'run --loop NAME' of a task with run-time inputs uses it")

    def emit(task, real):
        return emit_task(cfg, task, real) if loop is None else emit_loop_task(cfg, task, real, loop)

    cpu = args.cpu
    failed = 0
    try:
        if args.action == "size":
            print(f"{'task':<12} {'real':<6} {'text':>6} {'data':>5} {'bss':>4} {'linked text':>11} "
                  f"{'linked data':>11} {'stack':>6}  heap  recursion")
            for task, real, emitted in jobs:
                keep = Path(args.keep) / f"{task}_{real}" if args.keep else None
                built = emitted or emit(task, real)
                entry = dict(entry=f"fjm_{built.stem}_step", keep=(f"fjm_{built.stem}_init",)) if loop else {}
                fp = footprint(built, keep, cpu=cpu, **entry)
                print(f"{task:<12} {real:<6} {fp.text:>6} {fp.data:>5} {fp.bss:>4} {fp.linked_text:>11} "
                      f"{fp.linked_data:>11} {fp.stack:>6}  {'no' if fp.heap_free else 'YES'}   "
                      f"{'no' if fp.recursion_free else 'YES'}")
                failed += not (fp.heap_free and fp.recursion_free)
        else:
            checks = []
            for task, real, emitted in tqdm(jobs, desc="on target", unit="controller", file=sys.stderr,
                                            disable=not sys.stderr.isatty()):
                keep = Path(args.keep) / f"{task}_{real}" if args.keep else None
                if loop is None:
                    check = check_on_target(cfg, task, real, count=args.states, reps=args.reps, seed=args.seed,
                                            directory=keep, emitted=emitted, cpu=cpu)
                else:
                    check = check_steps_on_target(cfg, task, real, loop, count=args.states, reps=args.reps,
                                                  directory=keep, emitted=emitted, reference=refs.get(task),
                                                  seed=args.seed, cpu=cpu)
                print(check.summary())
                failed += not check.passed
                checks.append(check)
            if loop is None and args.cost_baseline:
                print_runtime_cost(checks, args.reps, args.states, args.seed, cpu)
    except TargetError as exc:
        print(f"fjm-codegen: target: {exc}", file=sys.stderr)
        return 1
    if failed:
        print(f"fjm-codegen: {failed} controller(s) failed on the target", file=sys.stderr)
        return 1
    return 0


def register(subparsers, common):
    from fjm_codegen.cli.common import _positive_int

    p = subparsers.add_parser("target", help="cross-compile for a Cortex-M4F or M7, run under QEMU, report the "
                                             "footprint")
    p.add_argument("action", nargs="?", choices=("run", "size"), default="run",
                   help="run: check on QEMU against the reference (default); size: footprint")
    common(p)
    p.add_argument("--real", choices=("float", "double", "both"), default="both", help="arithmetic (default: both)")
    p.add_argument("--cpu", choices=CPU_NAMES, default=CPU_NAMES[0],
                   help="the core: cortex-m4 (Cortex-M4F, single-precision FPU, QEMU mps2-an386) or cortex-m7 "
                        "(double-precision FPU fpv5-d16, QEMU mps2-an500) (default: cortex-m4)")
    p.add_argument("--states", type=_positive_int, default=48,
                   help="states per controller; with --loop, samples of the measured sequence (default: 48)")
    p.add_argument("--reps", type=_positive_int, default=8, help="timed calls per state (default: 8)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the states")
    p.add_argument("--keep", help="keep the build files (sources, objects, firmware images) under this directory")
    p.add_argument("--dir", help="check the controllers generated in DIR/<task>/ (for instance by 'generate "
                                 "--real float --out DIR') exactly as they are, instead of emitting them afresh; "
                                 "--real picks the builds (default: every build found)")
    p.add_argument("--loop", default=None, metavar="NAME",
                   help="the stateful controller for the config's [loop.NAME] (as 'generate --loop NAME'): run "
                        "feeds it measurements recorded in a closed-loop run (with a dropout) through init/step "
                        "on QEMU and on the host; size measures the image of its step")
    p.add_argument("--reference", default=None, metavar="FILE.csv",
                   help="run --loop of a task with run-time inputs: the reference the recorded run and the steps "
                        "follow (the format of 'simulate --reference'; each step gets r at the time its torque "
                        "acts)")
    p.add_argument("--no-cost-baseline", dest="cost_baseline", action="store_false",
                   help="run: do not measure the paper preset's baked ellipse to compare the cost of float "
                        "controllers that take r or p with (by default it is measured, and one 'cost:' line "
                        "per such controller gives the ratio)")
    values_may_be_negative(p)
    p.set_defaults(func=cmd_target)
