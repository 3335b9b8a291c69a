"""What the subcommands share: the parser, config loading, loop options, output paths, errors."""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
from pathlib import Path

from fjm_codegen.config import schema as config_mod
from fjm_codegen.config.schema import ConfigError

PROG = "fjm-codegen"


class UsageError(Exception):
    """Bad command-line input; exits with code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not usage + message
        raise UsageError(message)


def _load_config(args) -> config_mod.Config:
    cfg = config_mod.load(args.config)
    for name in getattr(args, "task", None) or []:
        cfg.task(name)
    fast_law = getattr(args, "fast_law", None)
    if fast_law:  # the command line overrides every task's fast_law
        tasks = {k: dataclasses.replace(t, fast_law=fast_law) for k, t in cfg.tasks.items()}
        cfg = dataclasses.replace(cfg, tasks=tasks)
    return cfg


def loop_and_plant(args, cfg) -> tuple:
    """``(LoopModel or None, plant Arm or None)`` from ``--loop NAME`` and ``--plant FILE``.

    ``--loop`` names a ``[loop.NAME]`` of the config and sets the rate, so it
    excludes ``--rate``; ``--plant`` takes the ``[arm]`` of another config (the
    controller designed for one arm, run on another) with the same link count.
    """
    loop = plant = None
    if getattr(args, "loop", None) is not None:
        if getattr(args, "rate", None) is not None:
            raise UsageError("--rate: a loop model sets its own rate; give --loop or --rate, not both")
        loop = cfg.loop(args.loop)
    if getattr(args, "plant", None) is not None:
        try:
            plant = config_mod.load(args.plant).arm
        except ConfigError as exc:
            raise UsageError(f"--plant: {exc}") from None
        if plant.n != cfg.arm.n:
            raise UsageError(f"--plant: {args.plant} has {plant.n} links, the controller's arm {cfg.arm.n}")
    return loop, plant


def load_reference_option(path, inputs):
    """``--reference FILE.csv`` read for a task's ``inputs`` (:func:`fjm_codegen.sim.signals.load_reference`).

    A file that cannot be used is bad input: one line naming the column.
    """
    from fjm_codegen.sim.signals import ReferenceError, load_reference

    try:
        return load_reference(path, inputs)
    except ReferenceError as exc:
        raise UsageError(f"--reference: {exc}") from None


def add_loop_arguments(p) -> None:
    """``--loop NAME`` and ``--plant FILE``, shared by every closed-loop command."""
    p.add_argument("--loop", default=None, metavar="NAME",
                   help="run through the config's [loop.NAME] model (rate, delay, encoders, velocity "
                        "estimation, noise, torque effects); it sets the rate")
    p.add_argument("--plant", default=None, metavar="FILE",
                   help="simulate the [arm] of another config (same number of links) under the controller "
                        "designed for this one")


def closed_form_tasks(cfg, command: str):
    """``cfg`` without the tasks whose reference comes at run time (``inputs``), with a warning per run.

    The closed-loop commands that run every task of a config (``report``,
    ``compare-fast-laws``) need each reference as a function of ``t``; a task
    with inputs is replayed by ``simulate --reference FILE`` instead. When no
    task is left the input is bad (exit 2).
    """
    skipped = [name for name, task in cfg.tasks.items() if task.inputs]
    if not skipped:
        return cfg
    kept = {name: task for name, task in cfg.tasks.items() if not task.inputs}
    if not kept:
        name = skipped[0]
        raise ConfigError(f"task.{name}.inputs", f"'{command}' needs references in closed form and every task of "
                                                 f"the config takes its reference at run time; replay one with "
                                                 f"'fjm-codegen simulate --task {name} --reference FILE'")
    print(f"{PROG}: warning: {command} skips task(s) {', '.join(skipped)}: their references come at run time "
          f"(replay one with 'fjm-codegen simulate --task NAME --reference FILE')", file=sys.stderr)
    return dataclasses.replace(cfg, tasks=kept)


def _tasks(args, cfg) -> list[str]:
    return list(dict.fromkeys(args.task)) if args.task else list(cfg.tasks)  # '--task a --task a' once


def _output_dir(text: str) -> Path:
    out = Path(text)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} exists and is not a directory")
    return out


def output_file(text: str | None, option: str, make_parent: bool = False) -> Path | None:
    """Check before any work that ``text`` can be written as a file (``None`` passes)."""
    if text is None:
        return None
    path = Path(text)
    if path.is_dir():
        raise UsageError(f"{option}: {path} is a directory, expected a file name")
    if not make_parent and not path.parent.is_dir():
        raise UsageError(f"{option}: directory {path.parent} does not exist")
    return path


def regenerate_command(args) -> str:
    """The ``generate`` command line that rewrites what ``args`` checked, ready to copy and paste."""
    import shlex

    parts = [PROG, "generate"]
    if args.config:
        parts += ["--config", args.config]
    parts += ["--out", args.out]
    if args.real != "double":
        parts += ["--real", args.real]
    if getattr(args, "loop", None):
        parts += ["--loop", args.loop]
    for name in list(dict.fromkeys(args.task)) if args.task else []:
        parts += ["--task", name]
    if args.fast_law:
        parts += ["--fast-law", args.fast_law]
    return " ".join(shlex.quote(str(p)) for p in parts)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {value}")
    return value


#: An argument that starts with a minus sign and a digit (``-1``, ``-1e3``, ``-.5``, ``-1,0.6,0``,
#: ``-100:-5:21``) is a value, never an option: no option of fjm-codegen starts so.
_NEGATIVE_VALUE = re.compile(r"^-\.?\d")


def values_may_be_negative(parser) -> None:
    """Let every option of ``parser`` take a value that starts with a minus sign: ``--payload -1,0.6,0``.

    argparse takes an argument that starts with ``-`` for an option unless it
    looks like a plain negative number (``-1``, ``-0.5``); ``-1e3``, ``-1,0.6,0``
    or ``-100:-5:21`` would leave the option without its value ("expected one
    argument") and never reach the option's own check. Each subcommand's
    parser calls this once; ``--opt=VALUE`` keeps working.
    """
    parser._negative_number_matcher = _NEGATIVE_VALUE


def grid_scenario(cfg, task: str, *, horizon: float, rate=None, fast=None, step=None, loop=None, plant=None):
    """The scenario of a gain grid's runs (sweep, tune); a field it cannot take is bad input naming its option."""
    from fjm_codegen.sim.scenario import Scenario, ScenarioError

    try:
        return Scenario.of(cfg, task, horizon=horizon, rate=None if loop else rate, fast=fast, step=step,
                           loop=loop, plant=plant)
    except ScenarioError as exc:
        raise UsageError(exc.option()) from None


def uncertainty_of(args, cfg):
    """The :class:`~fjm_codegen.config.uncertainty.Uncertainty` of a run: the config's ``[uncertainty]``
    table with every relative bound set to ``--uncertainty U`` when given; without the option the table as
    it is, or every parameter within :data:`DEFAULT_UNCERTAINTY` when the config has none."""
    from fjm_codegen.config.uncertainty import Uncertainty, UncertaintyError

    base = cfg.uncertainty if cfg.uncertainty is not None else Uncertainty(cfg.arm.n)
    value = getattr(args, "uncertainty", None)
    if value is None:
        return base if cfg.uncertainty is not None else base.with_relative(DEFAULT_UNCERTAINTY)
    if not 0 <= value < 1:  # also nan
        raise UsageError(f"--uncertainty: must lie in [0, 1), got {value:g}")
    try:
        return base.with_relative(value)
    except UncertaintyError as exc:
        raise UsageError(str(exc)) from None


#: ``--uncertainty`` without an ``[uncertainty]`` table: every parameter within +/-10 %.
DEFAULT_UNCERTAINTY = 0.1
