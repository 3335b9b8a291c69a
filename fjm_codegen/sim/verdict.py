"""The verdict of a closed-loop run: ``ok``, ``saturated``, ``lost`` or ``diverged``.

Every run of every command (``simulate``, ``sweep``, Monte-Carlo, ``tune``,
``report``) is judged by :func:`classify` from the metrics the loop engine
accumulates (:data:`fjm_codegen.sim.loop.METRICS`). For a run of horizon ``T``:

- the *transient* is ``[0, min(1 s, 0.2 T))`` (:func:`transient_end`): a run
  from rest may start at the torque limit;
- the *steady window* is ``[T/2, T]``.

The rules, first match wins:

1. ``diverged``: the state became non-finite or a link or motor rate exceeded
   :data:`fjm_codegen.sim.loop.DIVERGENCE_BOUND` (the run stops there).
2. ``lost``: the controller returned an error status at some sample (zero
   torque: it gave up, for instance after too long without a usable
   measurement); or the reference leaves the arm's workspace within the run; or the
   largest task error in the steady window exceeds :data:`LOST_FRACTION` of
   the task's scale (:func:`task_scale`); or the error does not settle: its
   maximum over the second half of the steady window exceeds
   :data:`GROWTH_FACTOR` times that over the first half while above
   :data:`SETTLED_FRACTION` of the scale.
3. ``saturated``: after the transient some commanded torque sits at its limit
   for more than :data:`SATURATED_FRACTION` of the time.
4. ``ok`` otherwise.
"""

from __future__ import annotations

import functools
import math

#: Longest transient (s), and its share of a shorter horizon.
TRANSIENT_MAX, TRANSIENT_FRACTION = 1.0, 0.2
#: A run is ``saturated`` if at the limit for more than this share of the time after the transient.
SATURATED_FRACTION = 0.05
#: A run is ``lost`` if its steady error exceeds this share of the task's scale.
LOST_FRACTION = 0.05
#: ... or if its error grows by this factor across the steady window while above SETTLED_FRACTION of the scale.
GROWTH_FACTOR, SETTLED_FRACTION = 2.0, 0.005

VERDICTS = ("ok", "saturated", "lost", "diverged")


def transient_end(horizon: float) -> float:
    """End of the transient (s): ``min(TRANSIENT_MAX, TRANSIENT_FRACTION * horizon)``."""
    return min(TRANSIENT_MAX, TRANSIENT_FRACTION * float(horizon))


def task_scale(arm, task) -> float:
    """The size errors are judged against, in the task error's unit.

    ``end_effector``: the arm's reach ``sum l_i`` (m); ``joint_angle``: pi rad
    (a half turn); ``joint_velocity``: 1 rad/s; ``raw``: 1 (the constraint's
    own unit).
    """
    if task.kind == "end_effector":
        return float(sum(arm.length))
    if task.kind == "joint_angle":
        return math.pi
    return 1.0


def classify(metrics: dict, horizon: float, scale: float, reachable: bool = True) -> str:
    """The verdict of one run from its metrics (a dict by :data:`fjm_codegen.sim.loop.METRICS`)."""
    values = [metrics.get(k, 0.0) for k in ("error", "error_steady")]
    if metrics.get("diverged_at", -1.0) >= 0 or not all(math.isfinite(v) for v in values):
        return "diverged"
    if metrics.get("bad_status", 0) > 0:
        return "lost"
    steady, early, late = metrics["error_steady"], metrics["error_steady_early"], metrics["error_steady_late"]
    if not reachable or steady > LOST_FRACTION * scale:
        return "lost"
    if late > GROWTH_FACTOR * early and late > SETTLED_FRACTION * scale:
        return "lost"
    after = horizon - transient_end(horizon)
    if after > 0 and metrics["saturation_after"] > SATURATED_FRACTION * after:
        return "saturated"
    return "ok"


def classify_rows(metrics, names, horizon: float, scale: float, reachable: bool = True) -> list[str]:
    """:func:`classify` for each row of a metrics array with columns ``names``."""
    return [classify(dict(zip(names, row)), horizon, scale, reachable) for row in metrics]


def row_metrics(t, error, u, status, limits, windows, diverged_at, horizon: float) -> dict:
    """The metrics of :data:`fjm_codegen.sim.loop.METRICS` from a recorded trajectory.

    For runs whose rows come from elsewhere than the loop engine's own
    accumulators (SciPy's continuous integration, the NumPy reference): each
    row's torque and error hold until the next row (left Riemann sums).
    """
    import numpy as np

    t, error = np.asarray(t, dtype=float), np.asarray(error, dtype=float)
    u = np.abs(np.asarray(u, dtype=float)).reshape(len(t), -1)
    limits = np.broadcast_to(np.asarray(limits, dtype=float), (u.shape[1],))
    dt = np.diff(t, append=t[-1]) if len(t) else np.zeros(0)
    sat = np.any(u >= limits * (1 - 1e-12), axis=1)
    after = t >= windows.t_transient
    steady = t >= windows.t_steady
    split = 0.5 * (windows.t_steady + (t[-1] if len(t) else horizon))
    peak = lambda mask: float(np.max(u[mask])) if np.any(mask) else 0.0  # noqa: E731
    top = lambda mask: float(np.max(error[mask])) if np.any(mask) else 0.0  # noqa: E731
    return {
        "error": float(error[-1]) if len(t) else math.nan,
        "ise": float(np.sum(dt * error ** 2)),
        "torque_cost": float(np.sum(dt[:, None] * (u / limits) ** 2)),
        "peak_torque": peak(np.ones(len(t), bool)),
        "saturation_time": float(np.sum(dt[sat])),
        "max_state": math.nan,
        "saturation_after": float(np.sum(dt[sat & after])),
        "peak_torque_after": peak(after),
        "error_steady": top(steady),
        "error_steady_early": top(steady & (t < split)),
        "error_steady_late": top(steady & (t >= split)),
        "diverged_at": -1.0 if diverged_at is None else float(diverged_at),
        "bad_status": float(np.count_nonzero(np.asarray(status))),
        "error_max": top(np.ones(len(t), bool)),
        "ise_after": float(np.sum((dt * error ** 2)[after])),
        "torque_cost_after": float(np.sum((dt[:, None] * (u / limits) ** 2)[after])),
        "peak_torque_share": float(np.max(u / limits)) if len(t) else 0.0,
    }


@functools.lru_cache(maxsize=256)
def reachability(arm, task, horizon: float):
    """:func:`fjm_codegen.model.workspace.check_reachability` of the task over the run ``[0, horizon]`` (cached)."""
    from fjm_codegen.model.workspace import check_reachability

    return check_reachability(arm, task, window=(0.0, float(horizon)))
