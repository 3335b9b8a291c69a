"""Progress bars show on a terminal only: fjm_codegen.progress and its use in the report commands."""
import io
import sys

import numpy as np
import pytest

from fjm_codegen.progress import progress_enabled
from fjm_codegen.reports import fast_laws as fast_law_report
from fjm_codegen.reports import runs as report_runs
from fjm_codegen.sim.simulate import SimulationResult


class Terminal(io.StringIO):
    def isatty(self):
        return True


class Closed(io.StringIO):
    def isatty(self):
        raise ValueError("I/O operation on closed file")


def test_progress_enabled_only_when_requested_and_on_a_terminal(monkeypatch):
    monkeypatch.setattr(sys, "stderr", Terminal())
    assert progress_enabled(True) is True
    assert progress_enabled(False) is False
    monkeypatch.setattr(sys, "stderr", io.StringIO())  # a file or a pipe
    assert progress_enabled(True) is False
    monkeypatch.setattr(sys, "stderr", None)  # no stream at all
    assert progress_enabled(True) is False
    monkeypatch.setattr(sys, "stderr", Closed())
    assert progress_enabled(True) is False


def fake_simulate(sc, *args, **kwargs):
    if args or kwargs or not hasattr(sc, "controller"):  # simulate(config, task, ...): its scenario
        from fjm_codegen.sim.scenario import Scenario

        sc = Scenario.of(sc, *args, **kwargs)
    config, task, controller, rate, horizon = sc.config, sc.task, sc.controller.kind, sc.loop.rate, sc.horizon
    t = np.linspace(0, horizon, 11)
    n = config.arm.n
    return SimulationResult(t=t, x=np.zeros((len(t), 4 * n)), u=np.zeros((len(t), n)), error=np.exp(-t),
                            task_error=np.exp(-t)[:, None], status=np.zeros(len(t), dtype=int), task=task,
                            task_kind=config.task(task).kind, controller=str(controller), backend="c", rate=rate,
                            horizon=horizon, torque_limit=config.arm.torque_limit)


@pytest.mark.parametrize("stream, shown", [(io.StringIO, False), (Terminal, True)])
def test_report_bar_only_on_a_terminal(paper, monkeypatch, stream, shown):
    monkeypatch.setattr(report_runs, "simulate", fake_simulate)
    err = stream()
    monkeypatch.setattr(sys, "stderr", err)
    runs = report_runs.run_all(paper, horizon=1.0, rates=(10_000,), progress=True)
    assert len(runs) == 9 + 2
    assert ("report simulations" in err.getvalue()) is shown


@pytest.mark.parametrize("stream, shown", [(io.StringIO, False), (Terminal, True)])
def test_fast_law_bar_only_on_a_terminal(paper, monkeypatch, stream, shown):
    monkeypatch.setattr(fast_law_report, "simulate", fake_simulate)
    err = stream()
    monkeypatch.setattr(sys, "stderr", err)
    rows = fast_law_report.run_tracking(paper, horizon=6.0, progress=True)
    assert len(rows) == 3 * 2 * 2
    assert ("fast-law runs" in err.getvalue()) is shown
