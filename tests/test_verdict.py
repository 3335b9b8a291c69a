"""Run verdicts: the rules on constructed metrics, and on real runs that lost control or rode the limit."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fjm_codegen.config import schema as config
from fjm_codegen.sim import verdict
from fjm_codegen.sim.loop import METRICS
from fjm_codegen.sim.simulate import simulate

CONFIGS = Path(__file__).parent / "configs"


def metrics(**over):
    m = dict.fromkeys(METRICS, 0.0)
    m["diverged_at"] = -1.0
    m.update(over)
    return m


@pytest.mark.parametrize("over, expected", [
    ({}, "ok"),
    ({"diverged_at": 0.8}, "diverged"),
    ({"error": np.nan}, "diverged"),
    ({"bad_status": 3}, "lost"),
    ({"error_steady": 0.051 * 1.2}, "lost"),           # above 5 % of the paper arm's 1.2 m reach
    ({"error_steady": 0.049 * 1.2}, "ok"),
    ({"error_steady": 0.01, "error_steady_early": 0.004, "error_steady_late": 0.01}, "lost"),  # growing
    ({"error_steady": 0.01, "error_steady_early": 0.006, "error_steady_late": 0.01}, "ok"),
    ({"error_steady": 0.005, "error_steady_early": 1e-4, "error_steady_late": 0.005}, "ok"),  # below 0.5 %
    ({"saturation_after": 0.051 * 9.0}, "saturated"),   # T = 10 s: 9 s after the 1 s transient
    ({"saturation_after": 0.049 * 9.0}, "ok"),
    ({"saturation_after": 5.0, "error_steady": 1.0}, "lost"),  # lost wins over saturated
])
def test_rules_on_constructed_metrics(over, expected):
    # horizon 10 s: transient min(1 s, 2 s) = 1 s, so 9 s after it; scale 1.2 m
    assert verdict.transient_end(10.0) == 1.0 and verdict.transient_end(2.0) == pytest.approx(0.4)
    assert verdict.classify(metrics(**over), 10.0, 1.2) == expected


def test_unreachable_reference_is_lost_even_with_a_small_error():
    assert verdict.classify(metrics(), 10.0, 1.2, reachable=False) == "lost"


def test_task_scales(paper):
    assert verdict.task_scale(paper.arm, paper.task("ellipse")) == pytest.approx(1.2)
    assert verdict.task_scale(paper.arm, paper.task("angle")) == pytest.approx(np.pi)
    assert verdict.task_scale(paper.arm, paper.task("velocity")) == 1.0


def test_runs_that_ride_the_limit_or_diverge_are_not_ok(paper):
    """The paper's gains need ~10 kHz: at 1 kHz the torque sits at the limit, through the fci loop it diverges."""
    r = simulate(paper, "ellipse", rate=1_000, horizon=4.0)
    after = 4.0 - 0.8
    at_limit = np.mean(np.any(np.abs(r.u[r.t >= 0.8]) >= 1000.0 * (1 - 1e-12), axis=1))
    assert at_limit > 0.5 and r.metrics["saturation_after"] == pytest.approx(at_limit * after, rel=0.02)
    # riding the limit 99.7 % of the time the run is chaotic: rounding in the law decides whether it also
    # drifts off the ellipse (lost, which the verdict names first) or stays near it (saturated)
    assert r.verdict in ("saturated", "lost")
    assert simulate(paper, "ellipse", loop="fci", horizon=4.0, stateless=True).verdict == "diverged"
    # the stateful controller built for the loop rides the limit instead: the paper's fast poles need 10 kHz
    # (with its disturbance estimate it also drifts off the ellipse, which the verdict names first)
    stateful = simulate(paper, "ellipse", loop="fci", horizon=4.0)
    assert stateful.verdict in ("saturated", "lost") and stateful.metrics["bad_status"] == 0
    assert stateful.metrics["saturation_after"] > 0.9 * after
    assert simulate(paper, "ellipse", rate=10_000, horizon=4.0).verdict == "ok"


def test_reference_outside_the_workspace_is_lost():
    far = simulate(config.load(CONFIGS / "far_circle.toml"), "far", rate=10_000, horizon=3.0)
    assert far.verdict == "lost" and far.reach is not None and not far.reach.reachable
    near = simulate(config.load(CONFIGS / "light_arm.toml"), "ellipse", rate=10_000, horizon=3.0)
    assert near.verdict == "ok" and near.reach.reachable


def test_engine_metrics_agree_with_the_recorded_trajectory(paper):
    """The C accumulators against row_metrics on the same sampled rows (every sample recorded)."""
    r = simulate(paper, "ellipse", rate=2_000, horizon=2.0)
    from fjm_codegen.sim.loop import default_windows

    rows = verdict.row_metrics(r.t, r.error, r.u, r.status, 1000.0, default_windows(2.0), None, 2.0)
    for name in ("ise", "torque_cost", "peak_torque", "saturation_time", "saturation_after",
                 "peak_torque_after", "error_steady", "error_steady_early", "error_steady_late", "error_max"):
        assert r.metrics[name] == pytest.approx(rows[name], rel=1e-9, abs=1e-12), name
    assert r.metrics["error"] == pytest.approx(r.error[-1], rel=1e-12)


def test_summary_line_carries_the_verdict_after_the_colon():
    proc = subprocess.run([sys.executable, "-m", "fjm_codegen", "simulate", "--task", "ellipse", "--rate", "1000",
                           "--horizon", "2"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split(": ", 1)[1].split(";")[0].split()[0] in ("saturated", "lost")
    proc = subprocess.run([sys.executable, "-m", "fjm_codegen", "simulate", "--config",
                           str(CONFIGS / "far_circle.toml"), "--task", "far", "--rate", "10000", "--horizon", "2"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split(": ", 1)[1].startswith("lost (the reference leaves the workspace at t = 0.000 s)")
