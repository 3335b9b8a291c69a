"""Subcommands beyond generate/verify, one module each.

A module here defines ``register(subparsers, common)``: it adds its parser with
``subparsers.add_parser(...)``, calls ``common(parser)`` for ``--config`` and
``--task``, and sets ``func`` to a function ``(args) -> exit code``. Raise
``fjm_codegen.cli.UsageError`` or ``ConfigError`` for bad input (exit 2).
"""

import re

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
