"""When to draw progress bars: only for a person watching a terminal."""

from __future__ import annotations

import sys


def progress_enabled(requested: bool = True) -> bool:
    """``requested`` and standard error is a terminal (bars would clutter logs and pipes)."""
    try:
        return bool(requested) and sys.stderr.isatty()
    except (AttributeError, ValueError):  # no stderr, or it is closed
        return False
