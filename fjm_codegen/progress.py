"""When to show progress bars: only on a terminal, so that logs and CI output stay clean."""

from __future__ import annotations

import sys


def progress_enabled(requested: bool) -> bool:
    """``requested``, and standard error is a terminal.

    A progress bar written to a file or a pipe (a CI log, ``2> log``) is a
    stream of carriage returns; pass the result as tqdm's ``disable=not ...``.
    """
    if not requested:
        return False
    stream = sys.stderr
    try:
        return bool(stream is not None and stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False
