"""The report's settling times at the end of a run: a run that does not settle before the end shows n/a."""
import csv
import re
import subprocess
import sys

import numpy as np
import pytest

from fjm_codegen.config import schema as config
from fjm_codegen.reports import runs
from fjm_codegen.sim.simulate import SimulationResult

HOLD = 0.1  # the documented hold: a settling time must then last 10 % of the run


def synthetic(t, err, u):
    return SimulationResult(
        t=t, x=np.zeros((len(t), 8)), u=u, error=err, task_error=err[:, None], status=np.zeros(len(t), dtype=int),
        task="x", task_kind="joint_angle", controller="test", backend="c", rate=None, horizon=float(t[-1]),
        torque_limit=1000.0)


def test_a_torque_at_the_limit_to_the_end_has_not_settled():
    t = np.linspace(0, 10, 10_001)
    u = np.zeros((len(t), 2))
    u[:, 0] = 1000.0 * np.sign(np.sin(300 * t))  # chatters between the limits ...
    u[-8:, 0] = 1000.0  # ... and is held at the limit over the last samples (zero rate there)
    m = runs.metrics(synthetic(t, np.exp(-t), u))
    assert m.time_saturated > 9.9 and m.torque_settling_time is None
    u[:, 0] = 1000.0  # pinned at the limit all along: zero rate, but saturated
    assert runs.metrics(synthetic(t, np.exp(-t), u)).torque_settling_time is None
    u[t >= 8.5, 0] = 10.0  # off the limit from 8.5 s: 1.5 s before the end, more than 10 % of the run
    assert runs.metrics(synthetic(t, np.exp(-t), u)).torque_settling_time == pytest.approx(8.5, abs=2e-3)
    u[t >= 9.5, 0] = 10.0
    u[t < 9.5, 0] = 1000.0  # off the limit only for the last 0.5 s: not shown to have settled
    assert runs.metrics(synthetic(t, np.exp(-t), u)).torque_settling_time is None


def test_an_error_that_enters_the_band_at_the_end_has_not_settled():
    t = np.linspace(0, 10, 10_001)
    u = np.zeros((len(t), 2))
    err = np.where(t < 9.99, 1.0, 0.01)  # within 2 % only over the last 10 ms
    assert runs.metrics(synthetic(t, err, u)).settling_time is None
    err = np.where(t < 8.0, 1.0, 0.01)
    assert runs.metrics(synthetic(t, err, u)).settling_time == pytest.approx(8.0, abs=2e-3)


def _one_task_config(path):
    text = config.preset_path("paper").read_text()
    parts = re.split(r"(?m)^(?=\[)", text)
    path.write_text("".join(p for p in parts if not p.startswith(("[task.angle]", "[task.velocity]"))))


def test_report_through_a_saturating_loop_shows_no_settling_at_the_end(tmp_path):
    cfg = tmp_path / "ellipse.toml"
    _one_task_config(cfg)
    horizon = 2.0
    proc = subprocess.run([sys.executable, "-m", "fjm_codegen", "report", "--config", str(cfg), "--loop", "fci",
                           "--horizon", str(horizon), "--out", str(tmp_path / "r")], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    rows = list(csv.DictReader((tmp_path / "r" / "metrics.csv").open()))
    # the paper's fast gains at 1 kHz ride the limit: some run is saturated almost to the end
    assert max(float(r["time_saturated"]) for r in rows) > 0.9 * horizon
    for r in rows:
        for name in ("settling_time", "torque_settling_time"):
            if r[name]:
                # a reported settling time leaves the documented hold (10 % of the run) before the end
                assert horizon - float(r[name]) >= HOLD * horizon - 1e-9, r
        if r["torque_settling_time"]:  # settled torques are off the limit: it was reached before, if at all
            assert float(r["time_saturated"]) <= float(r["torque_settling_time"]) + 1e-9, r
    text = (tmp_path / "r" / "report.md").read_text()
    assert "at least 10 % of the run" in text
