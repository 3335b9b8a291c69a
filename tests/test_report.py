"""The section 4 report: metric definitions, the paper's claims, the command."""
import subprocess
import sys

import numpy as np
import pytest

from fjm_codegen import report
from fjm_codegen.simulate import SimulationResult


def synthetic(t, components, u=None, limit=1000.0, horizon=None):
    components = np.asarray(components, dtype=float).reshape(len(t), -1)
    u = np.zeros((len(t), 2)) if u is None else np.asarray(u, dtype=float)
    return SimulationResult(
        t=t, x=np.zeros((len(t), 8)), u=u, error=np.linalg.norm(components, axis=1), task_error=components,
        status=np.zeros(len(t), dtype=int), task="x", task_kind="joint_angle", controller="test", backend="c",
        rate=None, horizon=horizon or float(t[-1]), torque_limit=limit)


# ---------------------------------------------------------------- metric definitions


def test_settling_time_of_an_exponential():
    tau = 0.5
    t = np.linspace(0, 10, 100_001)
    m = report.metrics(synthetic(t, 0.3 * np.exp(-t / tau)))
    assert m.settling_time == pytest.approx(tau * np.log(1 / 0.02), abs=2e-4)  # 2 % band
    assert m.overshoot_percent == 0
    assert m.error_at_2s == pytest.approx(0.3 * np.exp(-2 / tau), rel=1e-6)
    assert m.steady_max == pytest.approx(0.3 * np.exp(-5 / tau), rel=1e-6)


def test_overshoot_of_a_damped_oscillation():
    zeta, wn = 0.3, 4.0
    wd = wn * np.sqrt(1 - zeta**2)
    t = np.linspace(0, 10, 200_001)
    # error of a second-order step response: starts at 1, first swing past zero is the classic overshoot
    e = np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / np.sqrt(1 - zeta**2) * np.sin(wd * t))
    m = report.metrics(synthetic(t, e))
    assert m.overshoot_percent == pytest.approx(100 * np.exp(-zeta * np.pi / np.sqrt(1 - zeta**2)), rel=1e-4)


def test_saturation_and_torque_settling():
    t = np.linspace(0, 10, 10_001)  # 1 ms rows
    u = np.zeros((len(t), 2))
    u[t < 0.25, 0] = 1000.0  # at the limit for 0.25 s
    u[:, 1] = np.where(t < 1.0, 50 * np.sin(60 * t), 0.0)  # oscillates at 3000 N m/s until 1 s
    m = report.metrics(synthetic(t, np.exp(-t), u))
    assert m.time_saturated == pytest.approx(0.25, abs=1.5e-3)
    assert m.peak_torque == 1000.0
    assert 0.9 < m.torque_settling_time <= 1.002


# ---------------------------------------------------------------- the paper's claims, measured


@pytest.fixture(scope="module")
def built(paper, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    return out, report.build_report(paper, out, rates=(5_000, 10_000), progress=False)


def test_report_files(built):
    out, _ = built
    text = (out / "report.md").read_text()
    for name, _caption in report.FIGURES:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"({name})" in text
    assert "rate_effect.png" in text
    header = (out / "metrics.csv").read_text().splitlines()[0]
    assert header.startswith("task,controller,rate_hz,settling_time,overshoot_percent,error_at_2s")


def test_uk_beats_motor_side_pid_where_the_paper_says(built):
    _, res = built
    m = res["metrics"]
    for task in ("angle", "velocity", "ellipse"):
        uk, pid = m[(task, "U-K")], m[(task, "PID (motor)")]
        assert uk.diverged_at is None and pid.diverged_at is None
        assert uk.steady_max < pid.steady_max / 5, task          # better error
        assert uk.settling_time < pid.settling_time, task         # faster convergence
        assert uk.overshoot_percent < pid.overshoot_percent, task  # less overshoot
        assert uk.error_at_2s < pid.error_at_2s, task
        assert uk.torque_settling_time < pid.torque_settling_time, task


def test_link_side_pid_is_reported_as_diverging(built):
    out, res = built
    for task in ("angle", "velocity", "ellipse"):
        assert res["metrics"][(task, "PID (link)")].diverged_at < 0.5
    assert "PID (link): diverges at t = " in (out / "report.md").read_text()


def test_velocity_error_claim_is_not_met_and_the_report_says_so(built):
    # The paper: U-K velocity error "only 1e-4 rad/s". Measured on the full plant with the
    # paper's fast law it is about ten times larger; the report must say so, not hide it.
    out, res = built
    v = res["metrics"][("velocity", "U-K")]
    assert v.steady_max > 2e-4
    claim = next(c for c in res["claims"] if "1e-4" in c.paper)
    assert not claim.holds
    text = (out / "report.md").read_text()
    assert "Where the measurement differs from the paper" in text
    assert "| **no** |" in text


def test_claims_that_hold_are_marked_as_holding(built):
    _, res = built
    held = {c.paper: c.holds for c in res["claims"]}
    assert held["better error accuracy than PID"]
    assert held["faster convergence than PID"]
    assert held["less overshoot than PID"]
    assert held["smaller end-effector tracking error than PID"]
    assert held["better in both x and y"]


def test_sampled_rates_in_report(built):
    _, res = built
    m = res["metrics"]
    # below ~10 kHz the sampled fast loop chatters; at 10 kHz it matches the continuous run
    assert m[("rate", "ellipse", 5_000)].time_saturated > 1.0
    assert m[("rate", "ellipse", 10_000)].steady_max == pytest.approx(m[("ellipse", "U-K")].steady_max, rel=0.05)


def test_report_command_rejects_a_config_without_the_paper_tasks(three_link, tmp_path):
    from fjm_codegen.config import preset_path

    proc = subprocess.run([sys.executable, "-m", "fjm_codegen", "report", "--config", str(preset_path("three_link")),
                           "--out", str(tmp_path / "r")], capture_output=True, text=True)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "--config" in proc.stderr
