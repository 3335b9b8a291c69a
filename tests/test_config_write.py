"""Writing a config back (``tune``, ``excite``, ``identify``): values change, the file's layout stays.

A key new to a table goes after that table's last key, not after the comments that end it: those
lead into the next table, and a key below them would read as if it belonged there.
"""
from __future__ import annotations

import tomllib

from fjm_codegen.config import schema
from fjm_codegen.config.write import update_text


def _preset() -> str:
    return schema.preset_path("paper").read_text(encoding="utf-8")


def test_new_key_goes_after_the_last_key_not_after_the_next_tables_comments():
    text = _preset()
    out = update_text(text, {"loop.mcu": {"disturbance_bandwidth": 31.75}})
    lines = out.splitlines()
    at = lines.index("disturbance_bandwidth = 31.75")
    assert lines[at - 1].startswith("velocity")  # right after the table's last key
    comment = next(i for i, line in enumerate(lines) if line.startswith("# What a controller is not told"))
    assert at < comment < lines.index("[uncertainty]")
    assert tomllib.loads(out)["loop"]["mcu"]["disturbance_bandwidth"] == 31.75
    # everything else is the source, line for line
    assert lines[:at] + lines[at + 1:] == text.splitlines()


def test_replaced_values_keep_their_place_and_new_tables_go_at_the_end():
    text = _preset()
    out = update_text(text, {"task.ellipse": {"slow": {"k": 3.0, "C1": -2.0}}, "loop.lab": {"rate": 500.0}})
    data = tomllib.loads(out)
    assert data["task"]["ellipse"]["slow"] == {"k": 3.0, "C1": -2.0}
    assert data["loop"]["lab"] == {"rate": 500.0}
    assert data["task"]["angle"] == tomllib.loads(text)["task"]["angle"]
    old, new = text.splitlines(), out.splitlines()
    changed = [line for line in new if line not in old]
    assert changed[0].replace(" ", "").startswith("slow={k=3.0") and "[loop.lab]" in changed
