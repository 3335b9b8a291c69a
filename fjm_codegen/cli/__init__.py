"""Stage: the command line. ``fjm-codegen`` (main), what the subcommands share (common), one module per subcommand.

A subcommand module defines ``register(subparsers, common)``: it adds its parser
with ``subparsers.add_parser(...)``, calls ``common(parser)`` for ``--config``
and ``--task``, and sets ``func`` to a function ``(args) -> exit code``. Raise
``fjm_codegen.cli.common.UsageError`` or ``ConfigError`` for bad input (exit 2).
"""
