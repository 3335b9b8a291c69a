"""The generated stateful C step against its Python mirror (``fjm_codegen.target.steps.reference_steps``) on the
host, over measurements recorded in a closed-loop run: the checks of the estimator's options (dead zone,
friction fit, inertial fit) share this run and state their own tolerances."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MirroredSteps:
    """One sequence of steps: the build's (``host``: status, u, x per step), the mirror's run free from the zero
    state (``status``, ``u_ref``, ``x_ref``) and the mirror's steps from the build's own states (``u_step``,
    ``x_step``), with what they ran on (``x0``, ``t``, ``y``)."""

    host: object
    status: np.ndarray
    u_ref: np.ndarray
    x_ref: np.ndarray
    u_step: np.ndarray
    x_step: np.ndarray
    x0: np.ndarray
    t: np.ndarray
    y: np.ndarray


def mirror_steps(cfg, loop: str, t, y, task: str = "ellipse") -> MirroredSteps:
    """The double-precision stateful controller of ``task`` for ``loop``, emitted from ``cfg``, and its mirror,
    each fed the measurements ``y`` at the times ``t``."""
    from fjm_codegen.codegen.emit import emit_controller
    from fjm_codegen.law.estimator import design
    from fjm_codegen.law.uk import build_law
    from fjm_codegen.model.planar import derive
    from fjm_codegen.target.steps import StepCases, reference_steps, run_steps_on_host

    est = design(cfg.arm, cfg.loop(loop))
    emitted = emit_controller(build_law(derive(cfg.arm), cfg.task(task), cfg.pinv), "double", cfg.source,
                              estimator=est)
    x0 = np.zeros(4 * cfg.arm.n)
    status, u_ref, x_ref = reference_steps(cfg, task, "double", loop, x0, t, y)
    scale = np.maximum(np.abs(u_ref).max(axis=1), 1.0)
    host = run_steps_on_host(emitted, StepCases(task, "double", loop, x0, t, y, status, u_ref, x_ref, scale))
    _, u_step, x_step = reference_steps(cfg, task, "double", loop, x0, t, y, observed=(host.u, host.x))
    return MirroredSteps(host, status, u_ref, x_ref, u_step, x_step, x0, t, y)
