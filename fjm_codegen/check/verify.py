"""Verification of compiled controllers against the independent NumPy reference.

States are drawn in three families (see :func:`sample_states`): most near the
slow manifold of the arm and task at hand (link angles where the task puts the
arm, rates on the constraint, the motor deflection close to what the slow law
asks for), scaled so that the torque stays below the limit and the comparison
is not masked by the clip; singular ones (second link stretched, exactly or
within 1e-9..1e-3 rad, where the end-effector Jacobian loses rank); and a few
far-off ones.

The error measure is ``max_i |u_c,i - u_ref,i| / max(max_i |u_ref,i|, 1e-3 * torque_limit)``:
relative to the torque, with a floor of one thousandth of the (largest
per-joint) limit so that torques that are almost zero do not divide by almost
nothing. A controller with ``fjm_<task>_control_raw`` is called through it,
and its torques before the clip, ``u_raw``, are compared the same way (with
``u_raw`` in place of ``u``): the clip hides any error of the law at a
saturated state, ``u_raw`` does not.

Everything runs on arrays of states (batches of up to :data:`CHUNK`): the
states are placed by the batched NumPy reference, the compiled controller is
called once for all of them through its batch harness, and the reference
evaluates the whole batch at once (``docs/verify.md`` has the time split).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from fjm_codegen.check.reference import ReferenceController, rigid_body, tip_rows
from fjm_codegen.codegen.harness import CompiledController
from fjm_codegen.config.schema import Config

TOLERANCE = 1e-9
#: The corrected fast law's reference differentiates e_s by finite differences
#: (fourth order), which are good to about 1e-10 relative; allow 1e-8.
TOLERANCE_CORRECTED = 1e-8
#: The same for the torque before the clip. Away from the limit u_raw is u; beyond it, where |u_raw| runs to
#: many times the limit, the reference's finite-difference rate of the slow torque is good to about 1e-8
#: of that rate, not of u_raw, and the two differ by up to 6.5e-8 of |u_raw| over 2,000 states.
RAW_TOLERANCE_CORRECTED = 1e-7
#: ``u_raw`` is not clipped, so near a singular pose it carries the full
#: sensitivity of the pseudo-inverse: two correct implementations differ by
#: about machine epsilon times cond(A M^-1 B) (at the 10,000 ellipse states of
#: ``fjm-codegen verify`` the C and the reference differ by up to 88 eps cond,
#: at cond up to 1.6e9, where |u_raw| reaches 4e11 N m). Its tolerance at a state is therefore
#: ``tolerance + RAW_COND_FACTOR * eps * cond``.
RAW_COND_FACTOR = 1000.0


@dataclass(frozen=True)
class VerifyResult:
    """Outcome of comparing one controller with the reference."""

    task: str
    samples: int
    singular: int
    unsaturated: int
    max_error: float
    max_error_unsaturated: float
    bad_status: int
    tolerance: float
    #: the same measure on u_raw (before the clip); None if the controller has no _control_raw
    max_error_raw: float | None = None
    #: largest ratio of the u_raw error to its per-state tolerance (see RAW_COND_FACTOR)
    raw_budget_used: float | None = None

    @property
    def passed(self) -> bool:
        raw_ok = self.raw_budget_used is None or self.raw_budget_used <= 1.0
        return self.bad_status == 0 and self.max_error <= self.tolerance and raw_ok

    def summary(self) -> str:
        flag = "PASS" if self.passed else "FAIL"
        raw = ("" if self.max_error_raw is None else
               f", before the clip {self.max_error_raw:.2e} using {self.raw_budget_used:.2f} of its budget")
        return (f"{flag} {self.task:<12} states={self.samples} singular={self.singular} "
                f"unsaturated={self.unsaturated} max_rel_err={self.max_error:.2e} "
                f"(unsaturated {self.max_error_unsaturated:.2e}{raw}, tol {self.tolerance:.0e})")


#: Shares of the far-off and of the singular states; the rest lie near the slow manifold.
FAR_SHARE = 0.05
SINGULAR_SHARE = 0.20
#: A near-manifold state's spread ``s`` is log-uniform in ``[SPREAD_MIN, 1]``.
SPREAD_MIN = 1e-3
#: Link rates placed on the constraint are scaled down to at most this (rad/s).
MAX_RATE = 10.0
#: The corrected law's reference is trusted only where cond(A M^-1 B) is at most this; the
#: condition is taken over the singular values above ``STRUCTURAL_RANK_RTOL`` of the largest, so
#: that rows dependent by construction (a tool axis's three components have rank 2) do not count.
MAX_COND_CORRECTED = 1e3
STRUCTURAL_RANK_RTOL = 1e-10
#: Redraws of ill-conditioned poses for the corrected law before giving up with an error.
MAX_REDRAWS = 200
#: States are placed and compared in batches of at most this many (memory stays bounded for any count).
CHUNK = 20_000


def _chunks(count: int, desc: str, progress: bool):
    """Slices of at most :data:`CHUNK` rows covering ``range(count)``, with a progress bar on a terminal
    when there is more than one."""
    from tqdm import tqdm

    from fjm_codegen.progress import progress_enabled

    starts = range(0, count, CHUNK)
    show = progress_enabled(progress) and len(starts) > 1
    for start in tqdm(starts, desc=desc, unit="batch", disable=not show):
        yield slice(start, min(start + CHUNK, count))


def torque_limits(arm) -> np.ndarray:
    """The torque limit of each joint (the config gives one number or one per joint)."""
    return np.broadcast_to(np.asarray(arm.torque_limit, dtype=float), (arm.n,)).copy()


def _task_angles(reference: ReferenceController, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Link angles (N, n) where the task puts the arm at times ``t`` (N,): on ``q_d(t)``, on ``p_d(t)``, or anywhere.

    On ``p_d(t)`` by damped least-squares inverse kinematics from a random
    pose, all states at once (each stops when its step falls below 1e-6 rad).
    """
    arm, n, kind = reference.arm, reference.arm.n, reference.task.kind
    count = len(t)
    if kind == "joint_angle":
        return np.array(np.broadcast_to(reference.desired(t)[0], (count, n)))
    if kind == "end_effector":
        m = reference.task.m
        p = np.broadcast_to(reference.desired(t)[0], (count, m))
        q = rng.uniform(-np.pi, np.pi, (count, n))
        damping = 1e-4 * max(sum(arm.length), 1e-12) ** 2
        active = np.arange(count)
        for _ in range(40):
            body = rigid_body(arm, q[active], dynamics=False)
            tip, jac, _ = tip_rows(reference.task, body, np.zeros((len(active), n)))
            err = p[active] - tip
            w = np.linalg.solve(jac @ np.swapaxes(jac, -1, -2) + damping * np.eye(m), err[..., None])
            step = (np.swapaxes(jac, -1, -2) @ w)[..., 0]
            size = np.max(np.abs(step), axis=-1)
            q[active] += step * np.minimum(1.0, 0.5 / np.maximum(size, 1e-300))[:, None]
            active = active[size >= 1e-6]  # the spread added next is far larger
            if not active.size:
                break
        return (q + np.pi) % (2 * np.pi) - np.pi
    if kind == "joint_velocity":  # q_d' fixes only the rates
        return rng.uniform(-np.pi, np.pi, (count, n))
    return rng.uniform(-1.0, 1.0, (count, n))  # raw: no position to aim at


def kept_condition(Phi: np.ndarray) -> np.ndarray:
    """cond of each ``Phi`` (..., m, n) over its singular values above :data:`STRUCTURAL_RANK_RTOL` of the largest.

    A task whose rows are dependent by construction has structural zeros
    (about 1e-16 of the largest) that ``np.linalg.cond`` would count as an
    infinite condition at every pose.
    """
    s = np.linalg.svd(Phi, compute_uv=False)
    top = s[..., :1]
    kept = np.where(s > STRUCTURAL_RANK_RTOL * top, s, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(top[..., 0] > 0, top[..., 0] / np.min(kept, axis=-1), np.inf)


def _stretch(q: np.ndarray, rng: np.random.Generator) -> None:
    """Make the second link of each row stretched: exactly (a quarter of those with every angle zero) or nearly."""
    count = q.shape[0]
    exact = rng.random(count) < 0.5
    zero = exact & (rng.random(count) < 0.25)
    near = rng.choice([-1, 1], count) * 10 ** rng.uniform(-9, -3, count)
    q[:, 1] = np.where(exact, 0.0, near)
    q[zero] = 0.0


def _near_manifold(reference: ReferenceController, t: np.ndarray, rng: np.random.Generator,
                   singular: np.ndarray) -> np.ndarray:
    """States (N, 4 n) near the slow manifold at times ``t`` (N,), all at once (see :func:`sample_states`).

    ``reference`` is the law, or the law bound to one row of ``r`` and ``p``
    per state; ``singular`` (N,) marks the states whose second link is stretched.
    """
    arm, n, count = reference.arm, reference.arm.n, len(t)
    K, limit = np.asarray(arm.stiffness), torque_limits(arm)
    corrected = reference.task.fast_law == "corrected"
    spread = 10 ** rng.uniform(np.log10(SPREAD_MIN), 0.0, count)
    q, dq = np.zeros((count, n)), np.zeros((count, n))

    def angles(rows):
        ref = reference.take(rows)
        qa = _task_angles(ref, t[rows], rng) + spread[rows, None] * rng.normal(0.0, 0.2, (len(rows), n))
        stretched = np.flatnonzero(singular[rows])
        if stretched.size:
            qs = qa[stretched]
            _stretch(qs, rng)
            qa[stretched] = qs
        return qa

    todo = np.arange(count)
    for _ in range(4):  # shrink the spread while the slow torque alone exceeds the limit
        qa = angles(todo)
        if corrected:  # redraw the poses where the reference's finite differences are not trusted
            ill = np.arange(len(todo))
            for _ in range(MAX_REDRAWS):
                zero = np.zeros((len(ill), n))
                cond = kept_condition(reference.take(todo[ill]).slow(t[todo[ill]], qa[ill], zero)["Phi"])
                ill = ill[~(cond <= MAX_COND_CORRECTED)]
                if not ill.size:
                    break
                qa[ill] = angles(todo[ill])
            else:
                raise RuntimeError(f"{len(ill)} state(s) found no pose with cond(A M^-1 B) <= "
                                   f"{MAX_COND_CORRECTED:g} in {MAX_REDRAWS} draws")
        ref = reference.take(todo)
        A, _, z0, _ = ref.constraint(t[todo], qa, np.zeros((len(todo), n)))
        dqa = (np.linalg.pinv(A) @ (-z0)[..., None])[..., 0]  # on the constraint (z = 0 for constraints linear in q')
        dqa *= np.minimum(1.0, MAX_RATE / np.maximum(np.max(np.abs(dqa), axis=-1), 1e-300))[:, None]
        dqa += spread[todo, None] * rng.normal(0.0, 0.2, (len(todo), n))
        q[todo], dq[todo] = qa, dqa
        within = np.all(np.abs(ref.slow(t[todo], qa, dqa)["u_s"]) < limit, axis=-1)
        todo = todo[~within]
        spread[todo] /= 4
        if not todo.size:
            break
    slow = reference.slow(t, q, dq)
    e_s = slow["e_s"]
    rate = np.zeros((count, n))  # deflection rate on the manifold: the corrected law's e_s'
    if corrected:
        body = rigid_body(arm, q, dq, reference.payload)
        ddq = np.linalg.solve(body.M, (e_s - body.h)[..., None])[..., 0]
        rate = reference.slow_torque_rate(t, q, dq, ddq)
    scale = spread[:, None] * limit
    e_f = scale * rng.normal(0.0, 1.0, (count, n))  # off the manifold: deflection and its rate
    de_f = scale * np.asarray(reference.fast_gains.k, dtype=float)[..., None] * rng.normal(0.0, 1.0, (count, n))

    def state(f):
        f = f[:, None]
        return np.concatenate([q, dq, q + (e_s + f * e_f) / K, dq + (rate + f * de_f) / K], axis=-1)

    # The fast torque is linear in (e_f, e_f'): scale them so that u_s + u_f stays below the limit.
    u_s = slow["u_s"]
    u_f = reference.parts(t, state(np.ones(count)), slow)["u_raw"] - u_s
    with np.errstate(divide="ignore", invalid="ignore"):
        room = np.where(u_f != 0, (limit - np.sign(u_f) * u_s) / np.abs(u_f), np.inf)
    f_max = np.min(room, axis=-1)
    f = np.where(f_max > 1.0, 1.0, np.maximum(f_max, 0.0) * rng.uniform(0.1, 0.9, count))
    return state(f)


#: Share of the states with run-time parameters at their defaults (configured gains, no payload).
DEFAULT_PARAMETER_SHARE = 0.1


def input_scale(reference: ReferenceController) -> float:
    """The size of a run-time input of the task: 0.7 of the reach (m) for an end-effector task, else 1 (rad, rad/s)."""
    return 0.7 * float(sum(reference.arm.length)) if reference.task.kind == "end_effector" else 1.0


def sample_runtime(reference: ReferenceController, count: int, rng: np.random.Generator):
    """Run-time inputs and parameters for ``count`` states: ``(r (count, n_r), p (count, n_p))``.

    Each input's value is uniform in ``[-L, L]`` and its rate and acceleration
    ``N(0, (L/2)^2)`` per s and s^2, with ``L`` of :func:`input_scale` (for the
    end effector, points within the reach). Gains are the configured ones times
    ``10^U(-0.5, 0.5)`` each; the payload mass, centre and inertia are uniform in
    ``[0, m]``, ``[0, l]`` and ``[0, I]`` of the last link. A tenth of the states
    keep the default parameters (configured gains, no payload).
    """
    task, arm = reference.task, reference.arm
    scale = input_scale(reference)
    r = np.zeros((count, task.n_r))
    r[:, 0::3] = rng.uniform(-scale, scale, (count, len(task.inputs)))
    r[:, 1::3] = rng.normal(0.0, scale / 2, (count, len(task.inputs)))
    r[:, 2::3] = rng.normal(0.0, scale / 2, (count, len(task.inputs)))
    columns = []
    if "gains" in task.runtime:
        base = np.array([task.slow.k, task.slow.C1, task.fast.k, task.fast.C1])
        if task.kind == "joint_velocity" and base[0] == 0:
            base[0] = 1.0  # unused by a velocity task
        columns.append(base * 10 ** rng.uniform(-0.5, 0.5, (count, 4)))
    if "payload" in task.runtime:
        top = np.array([arm.mass[-1], arm.length[-1], arm.inertia[-1]])
        columns.append(rng.uniform(0.0, 1.0, (count, 3)) * top)
    p = np.hstack(columns) if columns else np.zeros((count, 0))
    if task.runtime:
        keep = rng.random(count) < DEFAULT_PARAMETER_SHARE
        p[keep] = task.parameter_values()
    return r, p


def sample_states(reference: ReferenceController, count: int, rng: np.random.Generator,
                  bound: ReferenceController | None = None, progress: bool = False):
    """Draw ``count`` test states: returns ``(t, x, singular_mask)``.

    For a task with run-time inputs or parameters, draw them first with
    :func:`sample_runtime` and pass ``bound``, the reference bound to one row
    of ``r`` and ``p`` per state (``reference.bind(r, p)``;
    :func:`sample_states_runtime` does both).

    The states are placed in batches of up to :data:`CHUNK` (the reference
    takes arrays of states), not one by one; ``progress`` shows a bar on a
    terminal when there is more than one batch.

    ``t`` is uniform in [0, 20] s. Three families:

    - near the slow manifold (75 %, or 95 % when there are no singular states):
      link angles where the task puts the arm (on ``q_d(t)``; on ``p_d(t)`` by
      inverse kinematics from a random pose; uniform in [-pi, pi] for a
      velocity task and in [-1, 1] for a raw one) plus ``N(0, (0.2 s)^2)`` rad;
      link rates on the constraint (``z = 0``, scaled to at most 10 rad/s) plus
      ``N(0, (0.2 s)^2)`` rad/s; the motor side at the deflection the slow law
      asks for, ``q_m = q + (e_s + e_f) / K``, ``q_m' = q' + e_f' / K`` (plus
      ``e_s' / K`` for the corrected law), with ``e_f ~ N(0, (s limit)^2)``
      N m and ``e_f' ~ N(0, (s k_fast limit)^2)`` N m/s. The spread ``s`` is
      log-uniform in [1e-3, 1], divided by 4 (up to three times) while the slow
      torque alone exceeds the limit; ``e_f`` and ``e_f'`` are then scaled, by
      the linearity of the fast law, to a random 10-90 % of what keeps every
      unclipped torque below the limit. So most torques are compared
      unclipped, for any arm whose limit exceeds what the task needs.
    - singular (20 %, arms of two or more links): near-manifold states with the
      second link stretched, exactly (a quarter of those with every angle zero,
      where the paper's ellipse starts and A has rank 1) or within
      1e-9..1e-3 rad of it, where the end-effector Jacobian loses rank.
    - far off (5 %): angles uniform in [-pi, pi], rates ``N(0, 1.5^2)``, motor
      angles and rates off by ``N(0, 0.01^2)`` rad and ``N(0, 0.1^2)`` rad/s;
      mostly clipped.

    The states are placed with the NumPy reference only, never with the
    symbolic build under test. For the corrected fast law, whose reference
    differentiates e_s by finite differences, no singular states are drawn
    and near-manifold states with ``cond(A M^-1 B) > 1e3`` (over its singular values above 1e-10
    of the largest: see :func:`kept_condition`) are redrawn.
    """
    n = reference.arm.n
    corrected = reference.task.fast_law == "corrected"
    t = rng.uniform(0.0, 20.0, count)
    singular_share = 0.0 if corrected or n < 2 else SINGULAR_SHARE
    draw = rng.random(count)
    far = draw < FAR_SHARE
    singular = (draw >= FAR_SHARE) & (draw < FAR_SHARE + singular_share)
    x = np.zeros((count, 4 * n))
    rows = np.flatnonzero(far)
    q = rng.uniform(-np.pi, np.pi, (rows.size, n))
    dq = rng.normal(0.0, 1.5, (rows.size, n))
    x[rows] = np.concatenate([q, dq, q + rng.normal(0.0, 1e-2, (rows.size, n)),
                              dq + rng.normal(0.0, 0.1, (rows.size, n))], axis=-1)
    near = np.flatnonzero(~far)
    law = reference if bound is None else bound
    for part in _chunks(near.size, "placing states", progress):
        rows = near[part]
        x[rows] = _near_manifold(law.take(rows), t[rows], rng, singular[rows])
    return t, x, singular


def sample_states_runtime(reference: ReferenceController, count: int, rng: np.random.Generator,
                          progress: bool = False):
    """:func:`sample_runtime` then :func:`sample_states` at those values: ``(t, x, singular, r, p)``."""
    r, p = sample_runtime(reference, count, rng)
    bound = reference.bind(r, p if reference.task.runtime else None)
    t, x, singular = sample_states(reference, count, rng, bound, progress)
    return t, x, singular, r, p


def _kept_condition(Phi: np.ndarray, pinv) -> np.ndarray:
    """Condition number of the part of each ``Phi`` (..., m, n) its pseudo-inverse inverts, (...,).

    Moore-Penrose: the largest over the smallest singular value above the
    cutoff; damped least squares: the largest over max(smallest, damping).
    """
    sv = np.linalg.svd(Phi, compute_uv=False)
    top = sv[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        if pinv.method == "svd":
            kept = np.where(sv > pinv.rcond * top[..., None], sv, np.inf).min(axis=-1)
            cond = top / kept
        else:
            cond = top / np.maximum(sv[..., -1], pinv.damping)
    return np.where(top == 0, 1.0, cond)


def compare(controller: CompiledController, reference: ReferenceController, t, x, singular,
            tolerance: float = TOLERANCE, raw_tolerance: float | None = None, r=None, p=None,
            progress: bool = False) -> VerifyResult:
    """Compare at the states ``(t, x)`` (and run-time ``r``, ``p`` rows, for a controller that takes them).

    The controller is called once for all states; the reference once per
    batch of up to :data:`CHUNK` states.
    """
    raw = getattr(controller, "has_raw", False)
    task = reference.task
    rp = {}
    if task.inputs:
        rp["r"] = r
    if task.runtime:
        rp["p"] = p
    if raw:
        status, u_c, u_raw_c = controller.batch_raw(t, x, **rp)
    else:
        status, u_c = controller.batch(t, x, **rp)
    limit = torque_limits(reference.arm)
    floor = 1e-3 * float(np.min(limit))
    law = reference.bind(rp.get("r"), rp.get("p")) if rp else reference
    t, x = np.asarray(t, dtype=float), np.asarray(x, dtype=float)
    errors = np.zeros(len(t))
    raw_errors = np.zeros(len(t))
    raw_used = np.zeros(len(t))
    unsaturated = np.zeros(len(t), dtype=bool)
    for part in _chunks(len(t), "comparing", progress):
        rows = np.arange(len(t))[part]
        with np.errstate(all="ignore"):  # a non-finite torque counts as an infinite error below
            parts = law.take(rows).parts(t[part], x[part])
            u_r, u_raw_r = parts["u"], parts["u_raw"]
            # what the reference itself cannot resolve (the corrected law's rate, see ReferenceController.parts)
            unsure = parts["u_uncertainty"]
            beyond = lambda d: np.maximum(np.abs(d) - unsure, 0.0)
            errors[part] = np.max(beyond(u_c[part] - u_r), axis=-1) / np.maximum(np.max(np.abs(u_r), axis=-1), floor)
            unsaturated[part] = np.all(np.abs(u_raw_r) < limit, axis=-1)
            if raw:
                raw_scale = np.maximum(np.max(np.abs(u_raw_r), axis=-1), floor)
                raw_errors[part] = np.max(beyond(u_raw_c[part] - u_raw_r), axis=-1) / raw_scale
                cond = _kept_condition(parts["Phi"], reference.pinv)
                raw_used[part] = raw_errors[part] / ((raw_tolerance or tolerance)
                                                     + RAW_COND_FACTOR * np.finfo(float).eps * cond)
    errors[~np.isfinite(errors)] = np.inf
    raw_errors[~np.isfinite(raw_errors)] = np.inf
    raw_used[~np.isfinite(raw_used)] = np.inf
    return VerifyResult(
        task=controller.name,
        samples=len(t),
        singular=int(singular.sum()),
        unsaturated=int(unsaturated.sum()),
        max_error=float(errors.max()),
        max_error_unsaturated=float(errors[unsaturated].max()) if unsaturated.any() else 0.0,
        bad_status=int(np.count_nonzero(status)),
        tolerance=tolerance,
        max_error_raw=float(raw_errors.max()) if raw else None,
        raw_budget_used=float(raw_used.max()) if raw else None,
    )


def verify_controller(config: Config, task: str, controller: CompiledController, samples: int = 10_000,
                      seed: int = 0, tolerance: float | None = None, progress: bool = True) -> VerifyResult:
    """Compare ``controller`` with the reference for ``task`` at ``samples`` states.

    ``tolerance`` defaults to :data:`TOLERANCE`, or :data:`TOLERANCE_CORRECTED`
    for the corrected fast law. ``progress`` shows bars on a terminal when
    there are more than :data:`CHUNK` states.
    """
    reference = ReferenceController(config.arm, config.task(task), config.pinv)
    if tolerance is None:
        tolerance = TOLERANCE_CORRECTED if config.task(task).fast_law == "corrected" else TOLERANCE
    raw_tolerance = RAW_TOLERANCE_CORRECTED if config.task(task).fast_law == "corrected" else None
    rng = np.random.default_rng([seed, samples, *task.encode()])
    if reference.task.inputs or reference.task.runtime:
        t, x, singular, r, p = sample_states_runtime(reference, samples, rng, progress)
        return compare(controller, reference, t, x, singular, tolerance, raw_tolerance, r, p, progress)
    t, x, singular = sample_states(reference, samples, rng, progress=progress)
    return compare(controller, reference, t, x, singular, tolerance, raw_tolerance, progress=progress)


# ---------------------------------------------------------------- provenance of a generated controller

_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_LIST = rf"({_NUM}(?:\s*,\s*{_NUM})*)"
#: (label, pattern over the header comment joined into one line, unit printed after the values)
_ARM_FIELDS = (
    ("mass", rf"(?<!of )\bmass {_LIST} kg\b", "kg", "mass"),
    ("length", rf"\blength {_LIST} m\b", "m", "length"),
    ("centre of mass", rf"\bcentre of mass {_LIST} m\b", "m", "com"),
    ("inertia", rf"(?<!motor )\binertia {_LIST} kg\b", "kg m^2", "inertia"),
    ("motor inertia", rf"\bmotor inertia {_LIST} kg\b", "kg m^2", "motor_inertia"),
    ("joint stiffness", rf"\bstiffness {_LIST} N\b", "N m/rad", "stiffness"),
    ("gravity", rf"\bgravity ({_NUM}) m/s", "m/s^2", "gravity"),
)


@dataclass(frozen=True)
class Mismatch:
    """One thing a generated header records differently from the config: ``field``, both values as text."""

    field: str
    generated: str
    configured: str


def _numbers(text: str) -> list[float]:
    return [float(v) for v in re.findall(_NUM, text)]


def _fmt(v: float) -> str:
    return f"{v:.12g}"


def _same_numbers(recorded: list[float], configured, n: int | None = None) -> bool:
    """Equal to the 12 significant digits a header prints (one value may stand for all ``n``)."""
    configured = [float(v) for v in np.atleast_1d(np.asarray(configured, dtype=float))]
    if n is not None:  # a number or one per joint, on either side
        recorded = recorded * n if len(recorded) == 1 else recorded
        configured = configured * n if len(configured) == 1 else configured
    return len(recorded) == len(configured) and all(
        math.isclose(a, b, rel_tol=1e-11, abs_tol=0.0) for a, b in zip(recorded, configured))


def _squeeze(text: str) -> str:
    return re.sub(r"\s+", "", text)


def _task_lines(task) -> dict[str, str]:
    """The lines a header prints for the task's expressions, keyed by what they name."""
    def joined(exprs):
        return "[" + ", ".join(e.text for e in exprs) + "]"

    lines = {}
    if task.kind == "joint_angle":
        lines["q_d(t)"] = joined(task.q_d)
    elif task.kind == "joint_velocity":
        lines["q_d'(t)"] = joined(task.dq_d)
    elif task.kind == "end_effector":
        lines["x_d(t)"] = f"{task.x_d.text}, y_d(t) = {task.y_d.text}"
        if task.z_d is not None:
            lines["x_d(t)"] += f", z_d(t) = {task.z_d.text}"
        if task.tool_axis is not None:
            lines["x_d(t)"] += (f"; tool axis [{', '.join(_fmt(v) for v in task.tool_axis)}] along "
                                f"{joined(task.axis_d)}")
    else:
        for i, row in enumerate(task.A):
            lines[f"A[{i}]"] = f"{joined(row)}, c[{i}] = {task.c[i].text}"
    if task.S:
        lines["S"] = joined(task.S)
    return lines


def header_mismatches(header: str, config: Config, task_name: str) -> list[Mismatch] | None:
    """What the header of a generated controller records differently from ``config``'s task ``task_name``.

    The header states the link count, the arm, the task (kind and
    expressions), the gains, the fast law and the pseudo-inverse in its leading
    comment (``templates/controller.h.j2``). Returns ``None`` if ``header`` is
    not a fjm-codegen header, else the list of differences (empty when the
    controller was generated from this config). Lines the header does not
    have are not compared; lines it has beyond these are ignored.
    """
    comments = re.findall(r"/\*(.*?)\*/", header, flags=re.S)
    links = re.search(r"#define FJM_\w+_N_LINKS (\d+)", header)
    if not comments or not links:
        return None
    lines = [re.sub(r"^\s*\*\s?", "", ln).strip() for c in comments for ln in c.splitlines()]
    text = " ".join(ln for ln in lines if ln)
    arm, task, pinv = config.arm, config.task(task_name), config.pinv
    out: list[Mismatch] = []

    n = int(links.group(1))
    if n != arm.n:
        out.append(Mismatch("link count", f"a {n}-link arm", f"{arm.n} links"))
    found = re.search(r'Task "(\w+)" \((\w+)', text)
    if found and found.group(2) != task.kind:
        out.append(Mismatch("task kind", f"a {found.group(2)} task", f"a {task.kind} task"))
    elif found:
        recorded = {}
        for ln in lines:
            m = re.match(r"(q_d\(t\)|q_d'\(t\)|x_d\(t\)|A\[\d+\]|S) = (.*)$", ln)
            if m:
                recorded[m.group(1)] = m.group(2)
        for key, expected in _task_lines(task).items():
            got = recorded.get(key)
            if got is None and key.startswith("A[") and any(k.startswith("A[") for k in recorded):
                got = "(no such row)"
            if got is not None and _squeeze(got) != _squeeze(expected):
                out.append(Mismatch(key.split("(")[0].split("[")[0], f"{key} = {got}", f"{key} = {expected}"))
        extra = sorted(k for k in recorded if k not in _task_lines(task))
        for key in extra:
            out.append(Mismatch(key.split("(")[0].split("[")[0], f"{key} = {recorded[key]}", f"no {key}"))
    m = re.search(rf"slow gains k = ({_NUM}), C1 = ({_NUM}); fast gains k = ({_NUM}), C1 = ({_NUM})", text)
    if m:
        got = [float(v) for v in m.groups()]
        for which, pair, gains in (("slow", got[:2], task.slow), ("fast", got[2:], task.fast)):
            if not _same_numbers(pair, [gains.k, gains.C1]):
                out.append(Mismatch(f"{which} gains", f"{which} gains k = {_fmt(pair[0])}, C1 = {_fmt(pair[1])}",
                                    f"k = {_fmt(gains.k)}, C1 = {_fmt(gains.C1)}"))
    m = re.search(r"URDF chain digest ([0-9a-f]{12})", text)
    configured = arm.chain.digest() if arm.spatial else None
    if m and m.group(1) != configured:
        out.append(Mismatch("URDF chain", f"the URDF chain {m.group(1)}",
                            f"chain {configured}" if configured else "a planar arm"))
    elif m is None and configured:
        out.append(Mismatch("URDF chain", "a planar arm", f"a URDF arm (chain {configured})"))
    m = re.search(r"fast law: (\w+)", text)
    if m and m.group(1) != task.fast_law:
        out.append(Mismatch("fast law", f"the {m.group(1)} fast law", f"the {task.fast_law} one"))
    for label, pattern, unit, attr in _ARM_FIELDS:
        m = re.search(pattern, text)
        value = getattr(arm, attr)
        if m and not _same_numbers(_numbers(m.group(1)), value):
            shown = ", ".join(_fmt(v) for v in np.atleast_1d(value))
            out.append(Mismatch(label, f"{label} {m.group(1)} {unit}", f"{shown} {unit}"))
    limit_line = next((ln for ln in lines if re.search(r"\|u\S*\|\s*<=", ln)), None)
    if limit_line is not None:  # "|u_i| <= 1000." or one value per joint
        recorded = _numbers(re.sub(r"\bu(?:_\w+|\[\w+\])", "", limit_line.split("<=", 1)[1]))
        if recorded and not _same_numbers(recorded, arm.torque_limit, arm.n):
            limits = np.atleast_1d(arm.torque_limit)
            shown = _fmt(limits[0]) if len(set(limits.tolist())) == 1 else ", ".join(_fmt(v) for v in limits)
            out.append(Mismatch("torque limit", f"torque limit {', '.join(_fmt(v) for v in recorded)} N m",
                                f"{shown} N m"))
    m = re.search(rf"pseudo-inverse: (Moore-Penrose, rcond = ({_NUM})(?: \(configured ({_NUM}))?"
                  rf"|damped least squares, lambda = ({_NUM}))", text)
    if m:
        if m.group(4) is not None:
            method, value = "damped", float(m.group(4))
        else:
            method, value = "svd", float(m.group(3) or m.group(2))
        configured = pinv.damping if pinv.method == "damped" else pinv.rcond
        if method != pinv.method or not _same_numbers([value], configured):
            name = {"svd": "rcond", "damped": "damping"}
            out.append(Mismatch("pseudo-inverse", f"pinv {method}, {name[method]} = {_fmt(value)}",
                                f"{pinv.method}, {name[pinv.method]} = {_fmt(configured)}"))
    return out


def describe_mismatches(task_name: str, where: str, mismatches: list[Mismatch], regenerate: str,
                        others: list[str] = ()) -> str:
    """One line: what ``where`` was generated for, what the config has, and how to regenerate.

    ``others`` names further tasks whose controllers are stale too.
    """
    first, more = mismatches[0], mismatches[1:]
    also = f" (also differ: {', '.join(m.field for m in more)})" if more else ""
    too = f"; so were {', '.join(others)}" if others else ""
    return (f"{task_name}: {where} was generated for {first.generated} but the config has "
            f"{first.configured}{also}{too}: regenerate with {regenerate}")
