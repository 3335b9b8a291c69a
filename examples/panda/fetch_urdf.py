"""Put the Franka Panda's URDF beside ``panda.toml``, from the installed ``example-robot-data`` package.

The package (``pip install 'fjm-codegen[panda]'``, or ``pip install
example-robot-data``) ships the description as
``panda_description/urdf/panda.urdf`` under its data directory in
site-packages; this script finds it through the package's installed file list,
copies it to ``panda.urdf`` in this directory (or ``--out``), and prints the
kinematic chain from the URDF's root to the tip frame, as the config reads it:
the revolute joints on the chain, the fixed joints merged into their links, and
the joints off the chain (held at zero). Mesh files are not needed and are not
opened.

Run from the repository root::

    python3 examples/panda/fetch_urdf.py                  # writes examples/panda/panda.urdf
    python3 examples/panda/fetch_urdf.py --out my.urdf    # somewhere else
    python3 examples/panda/fetch_urdf.py --urdf my_arm.urdf --tip tool0   # only print another URDF's chain

Exit code 0 on success; 2, with one line on stderr, if the package is not
installed, the URDF is not found or not XML, or the tip frame is missing.
"""

from __future__ import annotations

import argparse
import filecmp
import importlib.metadata
import shutil
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

PACKAGE = "example-robot-data"
#: Where the package keeps the Panda's URDF, relative to its data directory.
URDF_IN_PACKAGE = "robots/panda_description/urdf/panda.urdf"
HERE = Path(__file__).resolve().parent


class FetchError(RuntimeError):
    """What went wrong, in one line."""


@dataclass
class Chain:
    """The kinematic chain from a URDF's root link to ``tip``.

    ``joints`` are ``(name, type)`` of the joints on the chain, root first;
    ``off_chain`` those of the other joints.
    """

    root: str
    tip: str
    joints: list[tuple[str, str]]
    off_chain: list[tuple[str, str]]

    @property
    def moving(self) -> list[str]:
        """The joints on the chain that move (not fixed), root first."""
        return [name for name, kind in self.joints if kind != "fixed"]

    def describe(self) -> str:
        kinds = sorted({kind for _, kind in self.joints if kind != "fixed"})
        fixed = [name for name, kind in self.joints if kind == "fixed"]
        off = ", ".join(f"{name} ({kind})" for name, kind in self.off_chain) or "none"
        return (f"chain {self.root} -> {self.tip}: {len(self.moving)} {'/'.join(kinds) or 'moving'} joints "
                f"({', '.join(self.moving)}); {len(fixed)} fixed, merged ({', '.join(fixed) or 'none'}); "
                f"off the chain (moving ones held at zero): {off}")


def find_urdf() -> Path:
    """The Panda's URDF inside the installed ``example-robot-data``; raises :class:`FetchError`."""
    try:
        dist = importlib.metadata.distribution(PACKAGE)
    except importlib.metadata.PackageNotFoundError:
        raise FetchError(f"{PACKAGE} is not installed (pip install 'fjm-codegen[panda]' or "
                         f"pip install {PACKAGE})") from None
    for entry in dist.files or ():
        if str(entry).replace("\\", "/").endswith(URDF_IN_PACKAGE):
            path = Path(entry.locate())
            if path.is_file():
                return path
    raise FetchError(f"{PACKAGE} {dist.version} is installed but ships no {URDF_IN_PACKAGE}")


def read_chain(urdf: Path, tip: str) -> Chain:
    """Parse ``urdf`` (plain XML, no meshes) and walk from ``tip`` up to the root link."""
    try:
        robot = ET.parse(urdf).getroot()
    except ET.ParseError as exc:
        raise FetchError(f"{urdf}: not XML ({exc})") from None
    except OSError as exc:
        raise FetchError(f"{urdf}: {exc.strerror or exc}") from None
    if robot.tag != "robot":
        raise FetchError(f"{urdf}: the root element is <{robot.tag}>, not <robot>")
    links = {link.get("name") for link in robot.findall("link")}
    parent_joint = {}
    joints = []
    for joint in robot.findall("joint"):
        name, kind = joint.get("name"), joint.get("type")
        parent, child = joint.find("parent"), joint.find("child")
        if parent is None or child is None:
            raise FetchError(f"{urdf}: joint '{name}' lacks its parent or child link")
        joints.append((name, kind))
        parent_joint[child.get("link")] = (name, kind, parent.get("link"))
    if tip not in links:
        raise FetchError(f"{urdf}: no link '{tip}' (the tip frame); links: {', '.join(sorted(links))}")
    chain, link, seen = [], tip, set()
    while link in parent_joint:
        if link in seen:
            raise FetchError(f"{urdf}: the joints form a loop at link '{link}'")
        seen.add(link)
        name, kind, link = parent_joint[link]
        chain.append((name, kind))
    chain.reverse()
    on = {name for name, _ in chain}
    return Chain(root=link, tip=tip, joints=chain, off_chain=[j for j in joints if j[0] not in on])


def fetch(out: Path) -> tuple[Path, bool]:
    """Copy the package's URDF to ``out``; returns ``(source, copied)`` (``False``: ``out`` was already it)."""
    source = find_urdf()
    if out.is_dir():
        raise FetchError(f"--out: {out} is a directory, expected a file name")
    if not out.parent.is_dir():
        raise FetchError(f"--out: directory {out.parent} does not exist")
    if out.is_file() and filecmp.cmp(source, out, shallow=False):
        return source, False
    shutil.copyfile(source, out)
    return source, True


def panda_config(directory: Path) -> Path:
    """Put ``panda.toml`` (the config beside this script) and the package's URDF into ``directory``.

    Returns the path of the config there, which loads as is (its ``urdf = "panda.urdf"`` is relative to it).
    This is how the tests and the benchmarks get the one Panda config; raises :class:`FetchError` when the
    package is not installed.
    """
    directory = Path(directory)
    fetch(directory / "panda.urdf")
    config = directory / "panda.toml"
    shutil.copyfile(HERE / "panda.toml", config)
    return config


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=HERE / "panda.urdf",
                        help="where to put the URDF (default: panda.urdf beside this script and panda.toml)")
    parser.add_argument("--tip", default="panda_hand",
                        help="the tip frame whose chain is printed (default: panda_hand)")
    parser.add_argument("--urdf", type=Path, default=None,
                        help="print the chain of this URDF instead of fetching the Panda's")
    args = parser.parse_args(argv)
    try:
        if args.urdf is not None:
            path = args.urdf
        else:
            source, copied = fetch(args.out)
            path = args.out
            print(f"{'copied' if copied else 'up to date'}: {args.out} (from {PACKAGE}: {source.name})")
        print(f"{path.name}: {read_chain(path, args.tip).describe()}")
    except FetchError as exc:
        print(f"fetch_urdf: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
