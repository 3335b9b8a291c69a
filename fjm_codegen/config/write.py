"""Write a config that differs from its source only in the values changed, comments and layout kept.

``fjm-codegen excite``, ``identify`` (and ``tune``) write the user's config back with a few values
replaced or a table added. :func:`update_text` does that on the TOML text with :mod:`tomlkit`, which
keeps every comment, blank line, key order and alignment of the source: a key that is replaced keeps
its place and its trailing comment, a new key is put after its table's last key (before the comments
that end the table and lead into the next one), a new table at the end of its parent's tables (or of
the file).

``updates`` maps a table, as a dotted path (``"arm"``, ``"task.excite"``), to the keys to set in it.
A value may be a number, a string, a list of them, or a dict (written as an inline table, as the
presets write ``slow = { k = 5.0, C1 = -20.0 }``).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path

import tomlkit
from tomlkit.items import InlineTable, Table


def _value(v):
    if isinstance(v, Mapping):
        table = tomlkit.inline_table()
        table.update({k: _value(x) for k, x in v.items()})
        return table
    if isinstance(v, (list, tuple)):
        return [_value(x) for x in v]
    return v


def _table(doc, path: str):
    node = doc
    parts = path.split(".")
    for k, part in enumerate(parts):
        if part not in node:
            new = tomlkit.table(is_super_table=k < len(parts) - 1)
            node[part] = new
        node = node[part]
        if not isinstance(node, (Table, InlineTable, tomlkit.TOMLDocument)):
            raise ValueError(f"{'.'.join(parts[:k + 1])} is not a table")
    return node


def _set(table, key: str, value) -> None:
    """``table[key] = value``; a new key goes after the table's last key, before the comments and blank
    lines that end it (those introduce what follows in the file, such as the next table)."""
    body = table.value.body if isinstance(table, Table) else None
    if key in table or not body:
        table[key] = value
        return
    last = max((i for i, (k, _) in enumerate(body) if k is not None), default=-1)
    if last == len(body) - 1:
        table[key] = value
        return
    try:
        table.value._insert_at(last + 1, key, value)
    except (AttributeError, TypeError, ValueError):  # a tomlkit without it: append, as TOML allows
        table[key] = value


def update_text(text: str, updates: Mapping[str, Mapping[str, object]], header: Iterable[str] = ()) -> str:
    """``text`` (TOML) with the keys of ``updates`` set, and ``header`` comment lines put on top.

    Each line of ``header`` is written as it is (give the ``#``); a blank line separates them from
    the source.
    """
    doc = tomlkit.parse(text)
    for path, values in updates.items():
        table = _table(doc, path)
        new_table = len(table) == 0
        for key, value in values.items():
            _set(table, key, _value(value))
        if new_table and isinstance(table, Table):
            table.add(tomlkit.nl())
    out = tomlkit.dumps(doc)
    lines = list(header)
    return ("\n".join(lines) + "\n\n" if lines else "") + out


def update_config(src_path: str | os.PathLike, dst_path: str | os.PathLike,
                  updates: Mapping[str, Mapping[str, object]], header: Iterable[str] = ()) -> Path:
    """Write ``dst_path``: the TOML file ``src_path`` with ``updates`` (see :func:`update_text`).

    The file is written to a temporary file beside it and renamed over ``dst_path``, so a reader
    never sees half of it. Returns ``dst_path``.
    """
    text = update_text(Path(src_path).read_text(encoding="utf-8"), updates, header)
    return write_text(dst_path, text)


def relocate_urdf(text: str, src_dir: str | os.PathLike, dst_dir: str | os.PathLike) -> str:
    """``text`` with a relative ``[arm] urdf`` rewritten for a config written in ``dst_dir`` instead of ``src_dir``.

    A URDF path is relative to its config file; a config derived from another
    and written elsewhere must still find the same URDF. Absolute paths and
    configs without a URDF come back unchanged.
    """
    doc = tomlkit.parse(text)
    arm = doc.get("arm")
    if arm is None or not isinstance(arm.get("urdf"), str) or Path(arm["urdf"]).is_absolute():
        return text
    target = (Path(src_dir) / str(arm["urdf"])).resolve()
    new = Path(os.path.relpath(target, Path(dst_dir).resolve())).as_posix()
    if new == str(arm["urdf"]):
        return text
    arm["urdf"] = new
    return tomlkit.dumps(doc)


def write_text(dst_path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``dst_path`` by an atomic rename."""
    dst = Path(dst_path)
    fd, tmp = tempfile.mkstemp(dir=dst.parent, prefix=f".{dst.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, dst)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return dst
