"""Is a task's reference inside the arm's workspace?

A planar serial arm of links ``l_1 .. l_n`` with unlimited revolute joints
reaches exactly the annulus

    r_min <= |p| <= r_max,   r_max = sum l_i,   r_min = max(0, l_max - (r_max - l_max))

around its shoulder (the config has no joint limits, so this annulus is the
whole workspace). On the outer circle the arm is stretched (every link
aligned); on the inner circle, when ``l_max >= r_max - l_max``, it is folded
(the longest link against all the others folded back). Both are singular
configurations: the end-effector Jacobian loses rank.

:func:`check_reachability` samples the reference ``p_d(t) = (x_d(t), y_d(t))``
of an ``end_effector`` task over a window of time and reports whether, where
and by how much it leaves the annulus. An unreachable reference still gives a
controller that runs; the arm then ends up as close as it can (stretched or
folded) with a steady error of about the distance outside, so the command line
only warns.

The reference is evaluated through the project's CasADi translation of the
parsed expressions (:func:`fjm_codegen.config.expressions.to_casadi`); user text is
never evaluated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from fjm_codegen.config.expressions import to_casadi
from fjm_codegen.config.schema import Arm, Config, Task

#: Default window of time checked, s: from the start of a run to 20 s, twice the
#: default simulation horizon and about three periods of the paper's ellipse.
WINDOW = (0.0, 20.0)

#: Default spacing of the samples, s. Between samples the reference is also
#: checked by a cubic Hermite interpolant of |p_d| (from its exact derivative);
#: where that interpolant leaves the annulus the interval is sampled densely.
STEP = 1e-3

#: Default tolerance, relative to r_max: a reference within ``TOL * r_max`` of a
#: boundary is on it (reachable, and touching it).
TOL = 1e-9

_MAX_SAMPLES = 1_000_000  # samples (and 7 interpolated points per interval) are held in memory at once
_MAX_REFINED = 10_000  # intervals sampled densely
_MAX_POLISHED = 50  # local extremes located exactly
_DENSE = 32  # points per densely sampled interval


@dataclass(frozen=True)
class Reach:
    """Whether a task's reference stays inside the workspace, over ``window``.

    Attributes
    ----------
    task, kind : str
        The task's name and kind.
    checked : bool
        False for ``raw`` tasks: an arbitrary constraint ``A q' = c`` has no
        reference position to check; False too for a task whose reference
        comes at run time (``inputs``). ``joint_angle`` and ``joint_velocity``
        tasks are checked trivially: without joint limits every joint
        trajectory is reachable.
    reachable : bool
        False when the reference was found outside the annulus at some sampled
        time in ``window`` (by more than ``tol``). True otherwise, also when the
        task was not checked (see ``checked``) or the reference is not finite
        (see ``nonfinite_at``).
    first_exit : float or None
        The first time in ``window`` at which the reference is outside, s
        (located to about 1e-12 s by bisection between samples); None when
        reachable. Equal to ``window[0]`` when it starts outside.
    excess : float
        The largest distance outside the annulus over ``window``, m
        (``|p_d| - r_max`` beyond the reach, ``r_min - |p_d|`` inside the
        hole); 0 when reachable.
    window : tuple of float
        The interval of time ``(t0, t1)`` checked, s.
    r_min, r_max : float
        The inner and outer radius of the workspace, m (0 and inf when no
        workspace applies).
    exit_radius : float or None
        ``|p_d(first_exit)|``, m.
    radius_range : tuple of float or None
        The smallest and largest ``|p_d|`` seen over the window, m.
    margin : float or None
        The smallest distance from the reference to a boundary of the
        workspace, m; negative (``-excess``) when it leaves.
    touches : tuple of str
        Informative only: ``"stretched"`` when the reference comes within
        ``tol`` of the outer circle, ``"folded"`` when it comes within ``tol``
        of the inner one (which exists when ``l_max >= sum of the others``;
        for two equal links it is the shoulder itself). The arm is singular
        there, and the law relies on its pseudo-inverse.
    first_touch : float or None
        The first time the reference is within ``tol`` of a boundary, s.
    nonfinite_at : float or None
        The first sampled time at which ``x_d`` or ``y_d`` is not finite (for
        example ``acos(t)`` once ``t > 1``); such samples are not judged.
    samples : int
        Number of times at which the reference was evaluated.
    note : str
        One line saying what was (not) checked.
    """

    task: str
    kind: str
    checked: bool
    reachable: bool
    first_exit: float | None
    excess: float
    window: tuple[float, float]
    r_min: float = 0.0
    r_max: float = math.inf
    exit_radius: float | None = None
    radius_range: tuple[float, float] | None = None
    margin: float | None = None
    touches: tuple[str, ...] = ()
    first_touch: float | None = None
    nonfinite_at: float | None = None
    samples: int = 0
    note: str = ""

    def warnings(self) -> list[str]:
        """Warning lines for the command line: one if the reference leaves, one if it is not finite."""
        out = []
        span = f"checked t in [{self.window[0]:g}, {self.window[1]:g}] s"
        if not self.reachable:
            r = self.exit_radius
            where = (f"|p_d| = {r:.4g} m > reach {self.r_max:.4g} m" if r > self.r_max
                     else f"|p_d| = {r:.4g} m < inner radius {self.r_min:.4g} m")
            out.append(f"warning: task {self.task}: x_d, y_d leave the workspace at t = {self.first_exit:.3f} s "
                       f"({where}; up to {self.excess:.3g} m outside); {span}")
        if self.nonfinite_at is not None:
            out.append(f"warning: task {self.task}: x_d, y_d are not finite at t = {self.nonfinite_at:.3f} s "
                       f"(the controller returns FJM_ERR_NONFINITE_OUTPUT there); {span}")
        return out


def workspace_radii(arm: Arm) -> tuple[float, float]:
    """``(r_min, r_max)`` of the annulus a planar serial arm reaches without joint limits.

    Parameters
    ----------
    arm : Arm
        The arm; only ``arm.length`` is used.

    Returns
    -------
    r_min, r_max : float
        ``r_max = sum l_i`` and ``r_min = max(0, l_max - (r_max - l_max))``, m.
    """
    r_max = math.fsum(arm.length)
    l_max = max(arm.length)
    return max(0.0, l_max - (r_max - l_max)), r_max


def check_reachability(arm: Arm, task: Task, window: tuple[float, float] = WINDOW,
                       step: float = STEP, tol: float = TOL) -> Reach:
    """Check that the reference of ``task`` stays in the workspace of ``arm`` over ``window``.

    Parameters
    ----------
    arm : Arm
        The arm; its link lengths fix the workspace annulus (see
        :func:`workspace_radii`).
    task : Task
        The task. Only ``end_effector`` tasks have a reference position;
        joint-space tasks are reported reachable and ``raw`` tasks as not
        checked.
    window : tuple of float, optional
        ``(t0, t1)``, the times checked, s (default :data:`WINDOW`, [0, 20] s).
        A simulation passes ``(0, horizon)``. Nothing outside it is checked.
    step : float, optional
        Spacing of the samples, s (default :data:`STEP`, 1 ms; widened if the
        window would need more than a million samples). Between samples a
        cubic Hermite interpolant of ``|p_d|`` built from its exact derivative
        flags intervals that may leave, and those are sampled densely; local
        extremes near or beyond a boundary are located exactly. An excursion
        much shorter than ``step`` that leaves no trace in ``|p_d|`` or its
        derivative at the samples can still be missed.
    tol : float, optional
        Tolerance relative to ``r_max`` (default :data:`TOL`, 1e-9): a
        reference within ``tol * r_max`` of a boundary counts as on it, which
        is reachable.

    Returns
    -------
    Reach
        What was found; ``reachable``, ``first_exit``, ``excess`` and
        ``window`` are the fields a caller usually needs.

    Raises
    ------
    ValueError
        When ``window`` is not a finite interval with ``t0 <= t1`` or
        ``step`` is not positive.
    """
    t0, t1 = float(window[0]), float(window[1])
    if not (math.isfinite(t0) and math.isfinite(t1) and t0 <= t1):
        raise ValueError(f"window must be a finite interval (t0, t1) with t0 <= t1, got {window!r}")
    if not (math.isfinite(step) and step > 0):
        raise ValueError(f"step must be positive, got {step!r}")
    span = (t0, t1)
    if task.kind in ("joint_angle", "joint_velocity"):
        return Reach(task.name, task.kind, checked=True, reachable=True, first_exit=None, excess=0.0,
                     window=span, note="joint-space reference: every joint trajectory is reachable "
                                       "(no joint limits)")
    if task.kind != "end_effector":
        return Reach(task.name, task.kind, checked=False, reachable=True, first_exit=None, excess=0.0,
                     window=span, note="raw constraint: the workspace is not checked")
    if arm.spatial:
        return Reach(task.name, task.kind, checked=False, reachable=True, first_exit=None, excess=0.0,
                     window=span, note="URDF arm: its workspace is not checked (the planar annulus does not apply)")
    if task.inputs:
        return Reach(task.name, task.kind, checked=False, reachable=True, first_exit=None, excess=0.0,
                     window=span, note=f"the reference comes at run time ({', '.join(task.inputs)}): "
                                       "the workspace is not checked when the code is generated")
    return _check_path(arm, task, span, step, tol)


def check_config(cfg: Config, names: list[str] | None = None, window: tuple[float, float] = WINDOW) -> list[Reach]:
    """:func:`check_reachability` for the tasks ``names`` of ``cfg`` (default: all), in order."""
    return [check_reachability(cfg.arm, cfg.task(name), window) for name in (names or list(cfg.tasks))]


def warnings(cfg: Config, names: list[str] | None = None, window: tuple[float, float] = WINDOW) -> list[str]:
    """The warning lines of :func:`check_config` (none when every reference is reachable and finite)."""
    return [line for reach in check_config(cfg, names, window) for line in reach.warnings()]


# ---------------------------------------------------------------- the path


class _Path:
    """``t -> (|p_d|, d|p_d|/dt)`` for arrays of ``t``, through CasADi."""

    def __init__(self, task: Task):
        t = ca.SX.sym("t")
        x = to_casadi(task.x_d.sym, {"t": t})
        y = to_casadi(task.y_d.sym, {"t": t})
        self._f = ca.Function("p_d", [t], [x, y, ca.jacobian(x, t), ca.jacobian(y, t)])
        self.count = 0

    def __call__(self, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ts = np.asarray(ts, dtype=float).ravel()
        self.count += ts.size
        if ts.size == 0:
            return ts.copy(), ts.copy()
        f = self._f.map(ts.size) if ts.size > 1 else self._f
        x, y, dx, dy = (np.asarray(v, dtype=float).ravel() for v in f(ts.reshape(1, -1)))
        with np.errstate(all="ignore"):
            r = np.hypot(x, y)
            speed = np.hypot(dx, dy)
            dr = np.where(r > 0, (x * dx + y * dy) / np.where(r > 0, r, 1.0), speed)
        bad = ~(np.isfinite(x) & np.isfinite(y))
        r[bad] = np.nan
        dr[bad | ~np.isfinite(dr)] = 0.0
        return r, dr


def _check_path(arm: Arm, task: Task, span: tuple[float, float], step: float, tol: float) -> Reach:
    r_min, r_max = workspace_radii(arm)
    l_max = max(arm.length)
    inner = l_max - (r_max - l_max)  # the folded radius; a boundary only when >= 0
    eps = tol * r_max
    has_inner = inner >= -eps
    path = _Path(task)
    t0, t1 = span

    def outside(r):
        with np.errstate(invalid="ignore"):
            return (r > r_max + eps) | (r < r_min - eps)

    def distance_out(r):  # > 0 outside, < 0 inside: minus the margin
        d = r - r_max
        return np.maximum(d, r_min - r) if has_inner else d

    count = 1 if t1 == t0 else min(_MAX_SAMPLES, int(math.ceil((t1 - t0) / step)) + 1)
    ts = np.linspace(t0, t1, count)
    r, dr = path(ts)

    # between samples: a cubic Hermite interpolant of |p_d| flags intervals that may leave
    if count > 1:
        h = np.diff(ts)
        s = np.linspace(0, 1, 9)[1:-1, None]
        h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
        with np.errstate(all="ignore"):
            guess = h00 * r[:-1] + h10 * h * dr[:-1] + h01 * r[1:] + h11 * h * dr[1:]
            suspect = np.any(outside(guess), axis=0) & ~outside(r[:-1]) & ~outside(r[1:])
        suspect |= ~np.isfinite(r[:-1]) ^ ~np.isfinite(r[1:])  # where the reference stops being finite
        (idx,) = np.nonzero(suspect)
        idx = idx[:_MAX_REFINED]
        if idx.size:
            frac = np.linspace(0, 1, _DENSE + 2)[1:-1]
            extra = (ts[idx, None] + h[idx, None] * frac).ravel()
            r_extra, dr_extra = path(extra)
            order = np.argsort(np.concatenate([ts, extra]), kind="stable")
            ts = np.concatenate([ts, extra])[order]
            r = np.concatenate([r, r_extra])[order]
            dr = np.concatenate([dr, dr_extra])[order]

    finite = np.isfinite(r)
    nonfinite_at = float(ts[np.argmax(~finite)]) if not finite.all() else None
    if not finite.any():
        return Reach(task.name, task.kind, checked=True, reachable=True, first_exit=None, excess=0.0,
                     window=span, r_min=r_min, r_max=r_max, nonfinite_at=nonfinite_at, samples=path.count,
                     note="x_d, y_d are not finite anywhere in the window")

    # local extremes of |p_d| near or beyond a boundary, located exactly
    polished_t, polished_r = _polish(path, ts, r, r_min, r_max, inner if has_inner else None, eps)
    all_t = np.concatenate([ts[finite], polished_t])
    all_r = np.concatenate([r[finite], polished_r])
    d = distance_out(all_r)
    excess = float(max(0.0, d.max())) if d.max() > eps else 0.0
    margin = 0.0 - float(d.max())
    radius_range = (float(all_r.min()), float(all_r.max()))
    touches = []
    near_outer = np.abs(all_r - r_max) <= eps
    near_inner = np.abs(all_r - inner) <= eps if has_inner else np.zeros_like(near_outer)
    if near_outer.any():
        touches.append("stretched")
    if near_inner.any():
        touches.append("folded")
    first_touch = float(all_t[near_outer | near_inner].min()) if touches else None

    out = outside(r) & finite
    if not out.any() and excess == 0.0:
        return Reach(task.name, task.kind, checked=True, reachable=True, first_exit=None, excess=0.0,
                     window=span, r_min=r_min, r_max=r_max, radius_range=radius_range, margin=margin,
                     touches=tuple(touches), first_touch=first_touch, nonfinite_at=nonfinite_at,
                     samples=path.count, note="x_d, y_d stay in the workspace")
    if out.any():
        i = int(np.argmax(out))
        t_out = float(ts[i])
        j = i - 1  # the last finite sample before it, inside
        while j >= 0 and not finite[j]:
            j -= 1
    else:  # only a located extreme lies outside
        k = int(np.argmax(distance_out(polished_r)))
        t_out = float(polished_t[k])
        j = int(np.searchsorted(ts, t_out)) - 1
        while j >= 0 and (not finite[j] or outside(r[j:j + 1])[0]):
            j -= 1
    if j >= 0:  # bisect between the last sample inside and the first outside
        lo, hi = float(ts[j]), t_out
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if not lo < mid < hi or hi - lo <= 1e-12 * max(1.0, abs(hi)):
                break
            rm, _ = path(np.array([mid]))
            if np.isfinite(rm[0]) and outside(rm)[0]:
                hi = mid
            else:
                lo = mid
        t_out = hi
    exit_radius = float(path(np.array([t_out]))[0][0])
    return Reach(task.name, task.kind, checked=True, reachable=False, first_exit=t_out, excess=max(excess, eps),
                 window=span, r_min=r_min, r_max=r_max, exit_radius=exit_radius, radius_range=radius_range,
                 margin=margin, touches=tuple(touches), first_touch=first_touch, nonfinite_at=nonfinite_at,
                 samples=path.count, note="x_d, y_d leave the workspace")


def _polish(path: _Path, ts, r, r_min, r_max, inner, eps) -> tuple[np.ndarray, np.ndarray]:
    """Exact local maxima of ``|p_d|`` near or beyond ``r_max`` and minima near or below the inner circle.

    A sampled local extreme within ``near`` of a boundary (or beyond it) is
    refined by golden-section search on the two intervals around it. The
    closest :data:`_MAX_POLISHED` of each kind are refined.
    """
    if ts.size < 3:
        return np.empty(0), np.empty(0)
    near = 1e-3 * r_max
    mid = r[1:-1]
    with np.errstate(invalid="ignore"):
        peaks = (mid >= r[:-2]) & (mid >= r[2:]) & (mid > r_max - near) & (np.abs(mid - r_max) > eps)
        lows = np.zeros_like(peaks)
        if inner is not None:
            bound = max(inner, r_min)
            lows = (mid <= r[:-2]) & (mid <= r[2:]) & (mid < bound + near) & (np.abs(mid - bound) > eps)
    found_t, found_r = [], []
    for mask, sign, key in ((peaks, 1.0, -mid), (lows, -1.0, mid)):
        (idx,) = np.nonzero(mask)
        idx = idx[np.argsort(key[idx], kind="stable")][:_MAX_POLISHED] + 1
        for i in idx:
            t_best, r_best = _golden(path, float(ts[i - 1]), float(ts[i + 1]), sign)
            if not math.isfinite(r_best):
                continue
            found_t.append(t_best)
            found_r.append(r_best)
    return np.array(found_t, dtype=float), np.array(found_r, dtype=float)


def _golden(path: _Path, a: float, b: float, sign: float, iterations: int = 60) -> tuple[float, float]:
    """Maximise ``sign * |p_d(t)|`` on ``[a, b]`` by golden-section search; returns ``(t, |p_d|)``."""
    g = (math.sqrt(5) - 1) / 2
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = (sign * v for v in path(np.array([c, d]))[0])
    for _ in range(iterations):
        if not (np.isfinite(fc) and np.isfinite(fd)):
            break
        if fc > fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = sign * path(np.array([c]))[0][0]
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = sign * path(np.array([d]))[0][0]
    t = 0.5 * (a + b)
    return t, float(path(np.array([t]))[0][0])
