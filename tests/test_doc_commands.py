"""Every command sequence of the docs runs as written.

The ```` ```sh ```` blocks of ``docs/*.md`` are pulled out of the pages. Each
page's blocks run in order, in one temporary folder holding a copy of
``examples/`` (the docs name it relative to the repository root), with
``bash -e``: a command that fails fails the test, and a later block sees the
files an earlier one wrote, as a reader's shell would.

A block whose fence reads ```` ```sh long ```` takes minutes (tuning, a
report, QEMU, the test suite, a dask cluster). By default its ``fjm-codegen``
commands are only parsed by the command line's own parser (a wrong
subcommand or option fails); with ``FJM_DOC_LONG=1`` in the environment it
runs too. The identification chain of docs/identification.md is not long:
it runs for real.
"""
from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FENCE = re.compile(r"^```sh([^\n]*)\n(.*?)^```", re.M | re.S)
LONG = os.environ.get("FJM_DOC_LONG") == "1"


def blocks(page: Path) -> list[tuple[bool, str]]:
    """``(long, text)`` of each sh block of ``page``."""
    return [("long" in info.split(), body) for info, body in FENCE.findall(page.read_text(encoding="utf-8"))]


PAGES = sorted(p for p in (ROOT / "docs").glob("*.md") if blocks(p))


def commands(text: str) -> list[list[str]]:
    """The ``fjm-codegen`` command lines of a block, split as the shell splits them."""
    out = []
    for line in text.replace("\\\n", " ").splitlines():
        words = shlex.split(line, comments=True)
        current: list[str] = []
        for w in words + ["&&"]:
            if w in ("&&", "||", ";", "&", "|"):
                if current and current[0] == "fjm-codegen":
                    out.append(current[1:])
                current = []
            else:
                current.append(w)
    return out


def test_the_docs_have_blocks_and_the_identification_chain_is_run():
    names = [p.name for p in PAGES]
    assert "identification.md" in names
    chain = [b for long, b in blocks(ROOT / "docs" / "identification.md") if not long]
    assert any("fjm-codegen identify" in b and "fjm-codegen simulate" in b and "fjm-codegen excite" in b
               for b in chain)


@pytest.mark.parametrize("page", PAGES, ids=[p.stem for p in PAGES])
def test_every_fjm_codegen_command_parses(page):
    from fjm_codegen.cli.main import build_parser

    parser = build_parser()
    for _, text in blocks(page):
        for argv in commands(text):
            try:
                parser.parse_args(argv)
            except SystemExit as exc:
                pytest.fail(f"{page.name}: fjm-codegen {' '.join(argv)}: does not parse (exit {exc.code})")


@pytest.mark.parametrize("page", PAGES, ids=[p.stem for p in PAGES])
def test_the_blocks_run_as_written(page, tmp_path):
    todo = [(long, text) for long, text in blocks(page) if LONG or not long]
    if not todo:
        pytest.skip(f"{page.name}: only long blocks (FJM_DOC_LONG=1 runs them)")
    shutil.copytree(ROOT / "examples", tmp_path / "examples")
    if LONG:
        for name in ("benchmarks", "tests"):
            shutil.copytree(ROOT / name, tmp_path / name)
        (tmp_path / "docs").mkdir()
        for body in re.findall(r"^```c\n(.*?)^```", page.read_text(encoding="utf-8"), re.M | re.S):
            named = re.match(r"/\* (\w+\.c):", body)
            if named:
                (tmp_path / named.group(1)).write_text(body)
    bindir = Path(sys.executable).parent
    env = dict(os.environ, PATH=f"{bindir}{os.pathsep}{os.environ.get('PATH', '')}", MPLBACKEND="Agg")
    for k, (_, text) in enumerate(todo):
        proc = subprocess.run(["bash", "-e", "-o", "pipefail", "-c", text], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=900)
        assert proc.returncode == 0, (f"{page.name}, block {k + 1} exited {proc.returncode}:\n{text}\n"
                                      f"--- stderr:\n{proc.stderr[-3000:]}")
