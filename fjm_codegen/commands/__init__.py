"""Subcommands beyond generate/verify, one module each.

A module here defines ``register(subparsers, common)``: it adds its parser with
``subparsers.add_parser(...)``, calls ``common(parser)`` for ``--config`` and
``--task``, and sets ``func`` to a function ``(args) -> exit code``. Raise
``fjm_codegen.cli.UsageError`` or ``ConfigError`` for bad input (exit 2).
"""
