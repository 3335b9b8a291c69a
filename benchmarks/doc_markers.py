"""Write a benchmark's output into a docs page, between markers, so that the benchmark is its only source.

A block in a Markdown page::

    <!-- begin NAME: written by benchmarks/SCRIPT.py, do not edit -->
    ...
    <!-- end NAME -->

:func:`replace` puts new text between the two lines; :func:`read` gives what is there.
"""
from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _pattern(name: str) -> re.Pattern:
    return re.compile(rf"(<!-- begin {re.escape(name)}: [^\n]*-->\n)(.*?)(<!-- end {re.escape(name)} -->)", re.S)


def read(page: str | Path, name: str) -> str:
    """The text between the markers ``name`` of ``page`` (a path, or relative to the repository root)."""
    text = (ROOT / page).read_text(encoding="utf-8")
    found = _pattern(name).search(text)
    if not found:
        raise KeyError(f"{page}: no block {name!r}")
    return found.group(2)


def replace(page: str | Path, name: str, body: str) -> None:
    """Put ``body`` between the markers ``name`` of ``page``."""
    path = ROOT / page
    text = path.read_text(encoding="utf-8")
    pattern = _pattern(name)
    if not pattern.search(text):
        raise KeyError(f"{page}: no block {name!r}")
    body = body if body.endswith("\n") else body + "\n"
    path.write_text(pattern.sub(lambda m: m.group(1) + body + m.group(3), text, count=1), encoding="utf-8")
    print(f"wrote the block {name!r} of {page}")
