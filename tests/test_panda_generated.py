"""examples/panda/generated/ is what ``generate`` writes today for examples/panda/panda.toml (not stale).

The URDF is not committed: the test puts the config beside the URDF of the
installed ``example-robot-data`` (a test dependency) and runs
``generate --check`` against the committed tree, as a user regenerating it
would (examples/panda/README.md). Skipped when the package is absent.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path


from test_spatial import panda_config_or_skip

ROOT = Path(__file__).resolve().parent.parent
GENERATED = ROOT / "examples" / "panda" / "generated"


def test_committed_panda_controllers_are_not_stale(tmp_path):
    config = panda_config_or_skip(tmp_path)
    assert sorted(p.relative_to(GENERATED).as_posix() for p in GENERATED.rglob("*") if p.is_file()) == [
        "circle/fjm_circle.c", "circle/fjm_circle.h", "joints/fjm_joints.c", "joints/fjm_joints.h"]
    run = subprocess.run([sys.executable, "-m", "fjm_codegen", "generate", "--config", str(config),
                          "--out", str(GENERATED), "--check"], capture_output=True, text=True)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr
    assert "up to date (4 files)" in run.stdout
