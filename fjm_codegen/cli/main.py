"""The ``fjm-codegen`` command line.

Bad input of any kind (config, expressions, arguments) ends with exit code 2
and a single line on stderr naming what is wrong; nothing is written then.
A reader of stdout that goes away early (``| head``) ends the run quietly with
exit code 141 (128 + SIGPIPE).
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import re
import shlex
import sys
import time
from pathlib import Path

from fjm_codegen.cli.common import (
    PROG,
    UsageError,
    _load_config,
    _output_dir,
    _Parser,
    _positive_int,
    _tasks,
    regenerate_command,
)
from fjm_codegen.config import schema as config_mod
from fjm_codegen.config.schema import ConfigError

#: Modules of this package that are not subcommands (this one and the shared helpers).
NOT_SUBCOMMANDS = {"main", "common"}


# ---------------------------------------------------------------- generate


def _emit(cfg, real: str, names: list[str], loop: str | None = None):
    """Emit the controllers of ``names``; a law that folds to an unprintable constant names its task."""
    from fjm_codegen.codegen.emit import emit_all

    if loop is not None:
        cfg.loop(loop)  # an unknown name is bad input
    try:
        return emit_all(cfg, real=real, tasks=names, loop=loop)
    except ValueError as exc:
        if "constant" not in str(exc):  # only the printer's literal checks are bad input
            raise
        for name in names:  # find the task: emission is deterministic
            try:
                emit_all(cfg, real=real, tasks=[name], loop=loop)
            except ValueError as one:
                raise ConfigError(f"task.{name}", f"{one}: a constant of the task, its gains or the arm "
                                                  f"is out of the range of {real}") from None
        raise


def cmd_generate(args) -> int:
    from fjm_codegen.codegen.emit import render_tree, stale_diff, write_tree

    cfg = _load_config(args)
    out = _output_dir(args.out)
    start = time.perf_counter()
    controllers = _emit(cfg, args.real, _tasks(args, cfg), getattr(args, "loop", None))
    tree = render_tree(controllers)
    elapsed = time.perf_counter() - start
    from fjm_codegen.model.workspace import (
        warnings as reach_warnings,  # an unreachable reference is generated all the same
    )

    for line in reach_warnings(cfg, _tasks(args, cfg)):
        print(f"{PROG}: {line}", file=sys.stderr)
    if args.check:
        diff = stale_diff(tree, out)
        if diff:
            sys.stdout.write(diff)
            print(f"{PROG}: {out} is stale; regenerate it, then commit the result: {regenerate_command(args)}",
                  file=sys.stderr)
            return 1
        print(f"{out}: up to date ({len(tree)} files)")
        return 0
    try:
        write_tree(tree, out)
    except OSError as exc:
        where = exc.filename or out
        raise UsageError(f"--out: cannot write {where}: {exc.strerror or exc}") from None
    for c in controllers:
        print(f"generated {out / c.task}/fjm_{c.stem}.[ch]  ({c.n_instructions} operations, {args.real})")
        for line in c.rate_lines:  # what the header says
            print(f"  {line}")
        for line in c.warnings:
            print(f"{PROG}: {line}", file=sys.stderr)
    print(f"{len(controllers)} controller(s) in {elapsed:.2f} s")
    return 0


# ---------------------------------------------------------------- verify


def _compile(src: Path, stem: str | None = None):
    """Compile the controller in ``src``; problems with it or with $CC are bad input (exit 2)."""
    from fjm_codegen.codegen.harness import CompiledController, CompileError, compiler

    cc = compiler()
    try:
        return CompiledController(src, stem=stem)
    except OSError as exc:
        if cc and exc.filename == cc[0]:
            raise UsageError(f"$CC: the C compiler {cc[0]!r} cannot be run: {exc.strerror}") from None
        raise UsageError(f"{src}: {exc.strerror or exc}") from None
    except ValueError as exc:  # header without the controller's declarations
        raise UsageError(f"{src}: {exc}") from None
    except CompileError as exc:
        lines = [ln for ln in str(exc).splitlines()[1:] if "error" in ln] or ["see the compiler output"]
        raise UsageError(f"{src}: the controller does not compile: {lines[0].strip()}") from None


MAX_SAMPLES = 10_000_000
FLOAT_SAMPLES = 2000  # the float budget is computed per state, which is slower


def _stale_controllers(args, cfg, directory: Path, names: list[str]) -> str | None:
    """One line naming what differs if a controller in ``directory`` was generated from another config."""
    from fjm_codegen.check.verify import describe_mismatches, header_mismatches

    stale = []
    for name in names:
        for path in sorted((directory / name).glob("fjm_*.h")):  # a double and a float build may sit together
            try:
                header = path.read_text(encoding="utf-8")
            except (OSError, UnicodeDecodeError):
                continue  # compiling it reports the problem
            mismatches = header_mismatches(header, cfg, name)
            if mismatches:
                stale.append((name, mismatches, re.search(r"\bint fjm_\w+\((float|double) t\b", header)))
    if not stale:
        return None
    name, mismatches, real = stale[0]
    command = [PROG, "generate", *(["--config", args.config] if args.config else []), "--out", str(directory)]
    if real and real.group(1) == "float":
        command += ["--real", "float"]
    if args.fast_law:
        command += ["--fast-law", args.fast_law]
    return describe_mismatches(name, str(directory / name), mismatches, shlex.join(command),
                               others=[s[0] for s in stale[1:]])


def cmd_verify(args) -> int:
    from fjm_codegen.check.verify import verify_controller

    cfg = _load_config(args)
    if args.seed < 0:
        raise UsageError(f"--seed: must be >= 0, got {args.seed}")
    if args.samples > MAX_SAMPLES:  # the states are held in memory at once
        raise UsageError(f"--samples: at most {MAX_SAMPLES}, got {args.samples}")
    directory = Path(args.dir)
    if not directory.is_dir():
        raise UsageError(f"--dir: {directory} is not a directory (run '{PROG} generate' first)")
    from fjm_codegen.codegen.emit import REALS, controller_stem

    names = _tasks(args, cfg)
    builds = []
    for name in names:
        src = directory / name
        stems = [controller_stem(name, real) for real in REALS if (src / f"fjm_{controller_stem(name, real)}.c").exists()]
        if not stems:
            raise UsageError(f"{src}: no generated controller for task '{name}' (run '{PROG} generate' first)")
        builds += [(name, src, stem) for stem in stems]
    stale = _stale_controllers(args, cfg, directory, names)
    if stale:  # a failed verification (exit 1), like 'generate --check' on a stale tree
        print(f"{PROG}: {stale}", file=sys.stderr)
        return 1
    failed = 0
    for name, src, stem in builds:  # a task directory may hold a double and a float build: both are checked
        controller = _compile(src, stem)
        if controller.n != cfg.arm.n:
            raise UsageError(f"{src}: the controller is for a {controller.n}-link arm but the config "
                             f"has {cfg.arm.n} links (generate it from this config)")
        if controller.real == "float":  # judged by the float error budget of docs/target.md
            from fjm_codegen.target.cases import (
                MIN_UNCLIPPED_FRACTION,
                unclipped_needed,
            )
            from fjm_codegen.target.checks import check_float_on_host

            count = min(args.samples, FLOAT_SAMPLES)
            error, used, cases = check_float_on_host(cfg, name, controller, count=count, seed=args.seed)
            valid, unclipped = int(cases.valid.sum()), int(cases.unclipped.sum())
            needed = unclipped_needed(valid, MIN_UNCLIPPED_FRACTION)  # a clipped torque shows only the clip
            passed = used <= 1.0 and unclipped >= needed
            few = "" if unclipped >= needed else f" (TOO FEW: at least {needed} must be compared below the limit)"
            print(f"{'PASS' if passed else 'FAIL'} {name:<12} float states={count} max_rel_err={error:.2e} "
                  f"budget_used={used:.2f} unclipped={unclipped}/{valid}{few} (float budget, limit 1)")
            failed += not passed
            continue
        result = verify_controller(cfg, name, controller, samples=args.samples, seed=args.seed)
        print(result.summary())
        failed += not result.passed
    if failed:
        print(f"{PROG}: {failed} controller(s) disagree with the reference", file=sys.stderr)
        return 1
    return 0


# ---------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="Symbolic U-K control of flexible-joint arms, emitted as verified C.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def common(p, one_task: bool = False, default_task: str | None = None):
        p.add_argument("--config", help="TOML config (default: the built-in paper preset)")
        if one_task:
            default = f"; default: {default_task} if the config has it" if default_task else ""
            p.add_argument("--task", action="append", help=f"the task to run (exactly one{default})")
        else:
            p.add_argument("--task", action="append", help="only this task (repeatable; default: all)")
        p.add_argument("--fast-law", choices=config_mod.FAST_LAWS, default=None,
                       help="fast law for every task: 'paper' (eq. 46, as published) or 'corrected' "
                            "(with the slow-torque rate; default: each task's fast_law)")

    p = sub.add_parser("generate", help="emit C controllers for the tasks of a config",
                       description="Emit one C controller per task. A task that declares inputs = [...] takes "
                                   "its reference at run time as const double r[] (per input: value, first and "
                                   "second derivative); one that declares runtime = [\"gains\", \"payload\"] "
                                   "takes const double p[] (k_slow, C1_slow, k_fast, C1_fast, then payload mass, "
                                   "centre and inertia). The header defines the layouts (FJM_<TASK>_N_R, "
                                   "FJM_<TASK>_R_*, FJM_<TASK>_N_P, FJM_<TASK>_P_*); see docs/runtime_inputs.md.")
    common(p)
    p.add_argument("--out", default="generated", help="output directory (default: generated)")
    p.add_argument("--real", choices=("double", "float"), default="double", help="C arithmetic type")
    p.add_argument("--loop", default=None, metavar="NAME",
                   help="also emit the stateful API (estimator, delay predictor, fault handling) for the "
                        "config's [loop.NAME]")
    p.add_argument("--check", action="store_true", help="exit 1 with a diff if --out is stale; write nothing")
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("verify", help="compile generated controllers and compare them with the NumPy reference",
                       description="Compile each generated controller and compare its torques with the NumPy "
                                   "reference on random states, singular ones included. For a task with run-time "
                                   "inputs, references of the task's size are drawn with each state; with runtime "
                                   "gains, gains around the configured ones; with a runtime payload, payloads "
                                   "from none up to the last link's mass, centre and inertia.")
    common(p)
    p.add_argument("--dir", default="generated", help="directory of generated controllers (default: generated)")
    p.add_argument("--samples", type=_positive_int, default=10_000, help="states per task (default: 10000)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the states")
    p.set_defaults(func=cmd_verify)

    import fjm_codegen.cli as commands

    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name in NOT_SUBCOMMANDS:
            continue
        importlib.import_module(f"{commands.__name__}.{info.name}").register(sub, common)
    return parser


#: Exit code when the reader of stdout goes away (``... | head``): 128 + SIGPIPE, as a shell reports it.
EXIT_BROKEN_PIPE = 141


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        code = args.func(args)
        sys.stdout.flush()  # a pipe closed early fails here rather than at interpreter exit
        return code
    except BrokenPipeError:
        # the Python docs' recipe: point stdout at devnull so that the flush at exit cannot fail again
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return EXIT_BROKEN_PIPE
    except (ConfigError, UsageError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:
        from fjm_codegen.sim.simulate import IntegrationGaveUp

        if not isinstance(exc, IntegrationGaveUp):
            raise
        print(f"{PROG}: {exc}", file=sys.stderr)  # a run that could not be finished: a failure, not bad input
        return 1
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
