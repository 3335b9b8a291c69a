"""The loop engine compiles a generated controller as a unit of its own, at ``loop.controller_opt`` of its size:
``-O2`` up to ``CONTROLLER_OPT_LIMIT`` bytes of C, ``-O0`` (fast to compile) above.

The optimisation level of that unit must not change a run: the stateful
controller of the paper's ellipse for ``[loop.fci]`` (estimator, predictor and
law) gives bit for bit the same trajectory, torques and measurements at
``-O0`` and at ``-O2``.
"""
from __future__ import annotations

import numpy as np

from fjm_codegen.codegen.emit import emit_controller
from fjm_codegen.config import schema
from fjm_codegen.law.estimator import design
from fjm_codegen.law.uk import build_law
from fjm_codegen.model.planar import derive
from fjm_codegen.sim import loop


def _run(opt: str, monkeypatch):
    monkeypatch.setattr(loop, "controller_opt", lambda size: opt)
    cfg = schema.load(None)
    model, task, fci = derive(cfg.arm), cfg.task("ellipse"), cfg.loop("fci")
    emitted = emit_controller(build_law(model, task, cfg.pinv), "double", cfg.source, estimator=design(cfg.arm, fci))
    eng = loop.Engine(cfg.arm, loop.task_error_function(model, task), source=emitted, task="ellipse")
    assert eng.stateful
    return eng.run(np.zeros(eng.ny), horizon=0.5, loop=fci)


def test_controller_unit_optimisation_does_not_change_a_run(monkeypatch):
    assert loop.controller_opt(28_000) == "-O2" and loop.controller_opt(850_000) == "-O0"
    fast, optimised = _run("-O0", monkeypatch), _run("-O2", monkeypatch)
    assert len(fast["t"]) == 501 and np.all(fast["status"] == 0)
    assert np.max(np.abs(fast["u"])) > 1.0  # the controller acts
    for key in ("y", "u", "meas", "status", "y_final"):
        assert np.array_equal(fast[key], optimised[key]), key
