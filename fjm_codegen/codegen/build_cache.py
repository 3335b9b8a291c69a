"""A cache of compiled object files, shared by every process of one user.

The loop engine compiles two units per controller (its own, at -O2, and the
controller's): a few seconds for a 7-joint arm. Their objects depend only on
the C text, the headers beside it and the compiler, so a second run of the same
controller (another ``simulate``, a ``sweep`` of the same gains in a new
process) links the stored objects instead.

- The key is the SHA-256 of the compiler's identity (``$CC --version`` and
  ``-dumpmachine``), its flags, the unit's text and the text of every header
  in its include directory. Paths of the build directory do not enter it.
- The store is ``$FJM_CODEGEN_CACHE`` if set and not empty, else ``$XDG_CACHE_HOME/fjm-codegen``
  (``~/.cache/fjm-codegen``). ``FJM_CODEGEN_CACHE=off`` turns it off.
- Entries are written to a temporary name and renamed, so concurrent processes
  never read half an object. The store keeps the :data:`MAX_ENTRIES` most
  recently used objects.
- The cache only saves time: a stored object that does not link is removed
  and the unit compiled again.
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

#: Most recently used objects kept in the store (a 7-joint engine unit is about 200 KB).
MAX_ENTRIES = 200

#: The value of ``FJM_CODEGEN_CACHE`` that turns the cache off.
OFF = ("off", "0", "no", "false")


def cache_dir() -> Path | None:
    """The store's directory, or None when the cache is off."""
    value = os.environ.get("FJM_CODEGEN_CACHE", "").strip()
    if value:
        return None if value.lower() in OFF else Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "fjm-codegen"


@functools.lru_cache(maxsize=8)
def compiler_identity(cc: tuple[str, ...]) -> str:
    """``cc --version`` and ``cc -dumpmachine``: what else the objects depend on."""
    parts = []
    for flag in ("--version", "-dumpmachine"):
        try:
            done = subprocess.run([*cc, flag], capture_output=True, text=True, timeout=30)
            parts.append(done.stdout + done.stderr)
        except (OSError, subprocess.TimeoutExpired):
            parts.append("?")
    return "\n".join(parts)


def unit_key(cc: tuple[str, ...], flags: tuple[str, ...], source: Path, include_dir: Path) -> str:
    """The key of one unit: compiler, flags (no paths), the unit's text and its include directory's headers."""
    h = hashlib.sha256()
    h.update(compiler_identity(cc).encode())
    h.update(b"\0".join(f.encode() for f in flags))
    h.update(b"\0\0" + source.read_bytes())
    for header in sorted(include_dir.glob("*.h")):
        h.update(b"\0\0" + header.name.encode() + b"\0" + header.read_bytes())
    return h.hexdigest()


def lookup(key: str, target: Path) -> bool:
    """Copy the stored object of ``key`` to ``target``; False when there is none (or the cache is off)."""
    root = cache_dir()
    if root is None:
        return False
    stored = root / "objects" / f"{key}.o"
    try:
        shutil.copyfile(stored, target)
        os.utime(stored)  # most recently used
    except OSError:
        return False
    return True


def store(key: str, built: Path) -> None:
    """Keep the object ``built`` under ``key``: write, rename, prune. A store that cannot be written is skipped."""
    root = cache_dir()
    if root is None:
        return
    objects = root / "objects"
    try:
        objects.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=objects, suffix=".part")
        with os.fdopen(fd, "wb") as out, open(built, "rb") as src:
            shutil.copyfileobj(src, out)
        os.replace(tmp, objects / f"{key}.o")
        _prune(objects)
    except OSError:
        return


def forget(key: str) -> None:
    """Remove the stored object of ``key`` (one that did not link)."""
    root = cache_dir()
    if root is not None:
        try:
            (root / "objects" / f"{key}.o").unlink()
        except OSError:
            pass


def _prune(objects: Path) -> None:
    entries = []
    for p in objects.glob("*.o"):
        try:
            entries.append((p.stat().st_mtime, p))
        except OSError:
            continue
    for _, p in sorted(entries, reverse=True)[MAX_ENTRIES:]:
        try:
            p.unlink()
        except OSError:
            pass
