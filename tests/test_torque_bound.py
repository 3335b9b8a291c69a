"""The robust tuner's torque bound per joint: ``--torque-bound P%`` bounds each joint by a share of its own
``[arm] torque_limit``, through the loop engine's ``peak_torque_share`` metric.

The paper's arm is given unequal limits (300 and 1000 N m) so that the share and the N m bound disagree: the
commanded torques of a run are recorded sample by sample and the metric is recomputed from them here.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fjm_codegen.cli.common import grid_scenario
from fjm_codegen.cli.tune import _torque_bound
from fjm_codegen.config.schema import Gains, load, preset_path
from fjm_codegen.config.uncertainty import Uncertainty
from fjm_codegen.design.robust import RobustSearch, StartShaping, TorqueBound, _RobustProblem
from fjm_codegen.model.plant import sample_plants
from fjm_codegen.sim.simulate import simulate

LIMITS = (300.0, 1000.0)


def _config():
    """The paper preset with unequal limits, and the delay-tolerant robust gains with the tuner's start-up shaping
    (no saturation: the peak is set by tracking, not by the limit)."""
    cfg = load(preset_path("paper"))
    cfg = dataclasses.replace(cfg, arm=dataclasses.replace(cfg.arm, torque_limit=LIMITS))
    task = dataclasses.replace(cfg.task("ellipse"), fast_law="corrected")
    cfg = dataclasses.replace(cfg, tasks={**cfg.tasks, "ellipse": task})
    cfg = cfg.with_gains("ellipse", Gains(47.24, -325.3), Gains(1.339, -1.205))
    return StartShaping.of(cfg.task("ellipse"), cfg.pinv).apply(cfg, "ellipse")


def test_engine_reports_the_largest_share_of_each_joints_limit():
    run = simulate(_config(), "ellipse", loop="fci", horizon=2.0)
    u = np.abs(np.asarray(run.u))
    assert u.shape[0] >= 2000  # every sample recorded
    share = float(np.max(u / np.asarray(LIMITS)))
    assert run.metrics["peak_torque_share"] == pytest.approx(share, rel=1e-12)
    assert run.metrics["peak_torque"] == pytest.approx(float(np.max(u)), rel=1e-12)
    # the joints differ: the first joint, nearer its 300 N m, sets the share; the peak over both does not
    assert share > run.metrics["peak_torque"] / max(LIMITS)


def _evaluate(bound):
    cfg = _config()
    scenario = grid_scenario(cfg, "ellipse", horizon=2.0, loop=cfg.loop("fci"))
    plants = sample_plants(Uncertainty.relative(cfg.arm.n, 0.05), 1, 0)
    prob = _RobustProblem(scenario, plants, RobustSearch(torque_bound=bound, progress=False))
    task = cfg.task("ellipse")
    e = prob.evaluate([[task.slow.k, task.slow.C1, task.fast.k, task.fast.C1]], None)[0]
    prob.bar.close()
    return e


def test_a_share_bound_judges_each_joint_by_its_own_limit():
    """The same run judged by a bound in N m that only the strong joint's limit would make sense of, and by
    a share: the share rejects it when some joint goes past that share of its own limit; a share just above
    the run's largest passes it."""
    free = _evaluate(None)
    assert free.peak_share > 0 and free.peak_torque > 0
    share = 0.9 * free.peak_share
    by_share = _evaluate(TorqueBound(share, share=True))
    assert not by_share.feasible and "% of its joint's limit" in by_share.reason, by_share.reason
    assert by_share.violation == pytest.approx(free.peak_share / share, rel=1e-9)
    loose = _evaluate(TorqueBound(1.01 * free.peak_share, share=True))
    assert loose.reason == free.reason and loose.feasible == free.feasible


@pytest.mark.parametrize("text, expect", [(None, TorqueBound(0.15, True)), ("15%", TorqueBound(0.15, True)),
                                          ("150", TorqueBound(150.0)), ("none", None), (" 40 % ", TorqueBound(0.4, True))])
def test_option_reads_n_m_shares_and_none(text, expect):
    assert _torque_bound(text) == expect
