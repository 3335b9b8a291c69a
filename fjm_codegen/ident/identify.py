"""Identification of the flexible-joint arm from a logged run.

Input: a CSV log with a header and the columns ``t``, ``q_link_i``,
``q_motor_i``, ``u_i`` (``u_i`` is the torque applied from that sample on);
other columns are ignored. Only angles and torques are used.

Method (docs/identification.md has the details and the measured figures):

1. **Signals.** ``t`` must be increasing and uniformly sampled. The held torque
   ``u_k`` acts over ``[t_k, t_{k+1})``; the torque centred on ``t_k`` is
   ``(u_{k-1} + u_k) / 2``. Angles and torques go through the same zero-phase
   low-pass filter (:func:`scipy.signal.filtfilt` of a 4th-order Butterworth at
   ``cutoff`` Hz, so an 8th-order magnitude response and no phase lag), and the
   rates and accelerations are central differences (:func:`numpy.gradient`) of
   the filtered angles. Filtering and differentiation are linear and
   time-invariant, so they commute: the linear terms of the equations
   (``J q_m''``, ``K (q_m - q)``, ...) see exactly the same filter on both sides.
   The Coulomb term is nearly a sign, and the filtered sign is not the sign
   of the filtered rate: around each reversal of a motor's rate (within
   :data:`REVERSAL_GUARD` cutoff periods) that motor's equation is left out.
   ``edge`` samples at each end (filter transients) are dropped, and the rest
   is decimated to about four samples per cutoff period, so that neighbouring
   residuals are roughly independent.
2. **Regressor.** :mod:`fjm_codegen.ident.regressor`: motor and link equations per
   joint, by AD from the symbolic model, linear in ``theta = [base parameters,
   J, K, d_j, b_v, f_c]``.
3. **Weighted least squares.** An ordinary least-squares fit gives the residual
   standard deviation of each of the 2n equations; each row is weighted by the
   inverse of its equation's, and the fit repeated. Standard errors are the
   square roots of the diagonal of ``s^2 (Y_w^T Y_w)^-1``.
4. **What is determined.** A parameter whose column is not excited, or whose
   relative standard error exceeds ``max_rel_error``, is *not determined*: it
   is reported as such, held at its nominal value and the fit repeated without
   it. If a link combination, a motor inertia or a stiffness is not determined,
   the log excites too little (:class:`IdentifyError`).
5. **Back to an arm.** ``generate`` takes masses, centres of mass and
   inertias, the data only their base combinations. Lengths and gravity are
   known; the masses keep their nominal values (raised where needed to keep
   the centre of mass on the link and the inertia positive), and the first
   moments ``h_i = m_i c_i`` and joint inertias ``Io_i = I_i + m_i c_i^2`` are
   solved from the identified combinations. The arm written reproduces the
   identified ``D(q)`` and ``G(q)`` exactly.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from fjm_codegen.config.schema import Arm, Config
from fjm_codegen.ident.regressor import JOINT_GROUPS, Layout, layout, stacked, standard_parameters

#: Default low-pass cutoff (Hz) of the zero-phase filter, capped at :data:`CUTOFF_FRACTION` of the
#: sample rate (docs/identification.md has the errors at other cutoffs).
CUTOFF = 20.0
CUTOFF_FRACTION = 0.2
#: Half-width, in cutoff periods, of the window around a motor rate reversal whose motor rows are dropped.
REVERSAL_GUARD = 2.0
#: Relative standard error above which a parameter counts as not determined.
MAX_REL_ERROR = 0.1
#: Butterworth order of the filter (filtfilt doubles it).
FILTER_ORDER = 4
#: Parameters without which no controller can be generated (groups of :data:`JOINT_GROUPS`).
CORE_GROUPS = ("motor_inertia", "stiffness")


class IdentifyError(ValueError):
    """A log or option that cannot be used; the message is one line naming the problem (exit 2)."""


@dataclass
class Log:
    t: np.ndarray
    q: np.ndarray
    qm: np.ndarray
    u: np.ndarray

    @property
    def rate(self) -> float:
        return 1.0 / float(np.median(np.diff(self.t)))


def read_log(path: str | Path, n: int, rate: float | None = None) -> Log:
    """Read and check a log for an arm of ``n`` links (see the module docstring)."""
    path = Path(path)
    name = path.name
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            rows = list(reader)
    except FileNotFoundError:
        raise IdentifyError(f"--log: {path} does not exist") from None
    except IsADirectoryError:
        raise IdentifyError(f"--log: {path} is a directory, expected a CSV file") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise IdentifyError(f"--log: cannot read {path} ({exc.__class__.__name__})") from None
    if not header:
        raise IdentifyError(f"{name}: empty file (expected a header with t, q_link_i, q_motor_i, u_i)")
    header = [h.strip() for h in header]
    links = sorted(int(h[len("q_link_"):]) for h in header
                   if h.startswith("q_link_") and h[len("q_link_"):].isdigit())
    if links and max(links) != n:
        raise IdentifyError(f"{name}: the log has columns for {max(links)} links (q_link_1..q_link_{max(links)}) "
                            f"but the config's arm has {n}")
    needed = ["t"] + [f"{g}_{i + 1}" for g in ("q_link", "q_motor", "u") for i in range(n)]
    for col in needed:
        if col not in header:
            raise IdentifyError(f"{name}: missing column {col} (needed: t, q_link_i, q_motor_i, u_i for i = 1..{n})")
    index = [header.index(c) for c in needed]
    data = np.empty((len(rows), len(needed)))
    for r, row in enumerate(rows):
        if len(row) != len(header):
            raise IdentifyError(f"{name}: row {r + 2} has {len(row)} fields, the header {len(header)}")
        for j, c in enumerate(index):
            try:
                data[r, j] = float(row[c])
            except ValueError:
                raise IdentifyError(f"{name}: row {r + 2}, column {needed[j]}: not a number ({row[c]!r})") from None
    bad = ~np.isfinite(data)
    if bad.any():
        r, j = np.argwhere(bad)[0]
        raise IdentifyError(f"{name}: row {r + 2}, column {needed[j]}: non-finite value {data[r, j]}")
    if len(data) < 3:
        raise IdentifyError(f"{name}: {len(data)} samples; a log needs many more")
    t = data[:, 0]
    dt = np.diff(t)
    if np.any(dt <= 0):
        r = int(np.argmax(dt <= 0))
        raise IdentifyError(f"{name}: t is not increasing at row {r + 3} (t = {t[r + 1]:.9g} after {t[r]:.9g})")
    step = float(np.median(dt))
    off = np.abs(dt - step)
    if off.max() > 1e-6 * step + 1e-12:
        r = int(np.argmax(off))
        raise IdentifyError(f"{name}: t is not uniformly sampled (step {dt[r]:.9g} s at row {r + 3}, "
                            f"median step {step:.9g} s)")
    if rate is not None and abs(rate * step - 1.0) > 1e-6:
        raise IdentifyError(f"--rate: {rate:g} Hz does not match the log's t (step {step:.9g} s, {1 / step:.9g} Hz)")
    q, qm, u = data[:, 1:1 + n], data[:, 1 + n:1 + 2 * n], data[:, 1 + 2 * n:1 + 3 * n]
    return Log(t=t, q=q, qm=qm, u=u)


@dataclass
class Signals:
    """Filtered, differentiated, trimmed and decimated signals: (N, 7n) in the order of :func:`regressor.stacked`."""

    t: np.ndarray
    values: np.ndarray
    cutoff: float
    edge: int
    step: int
    #: (N, n): whether joint i's motor rate reverses nearby (its motor equation is then left out).
    near_reversal: np.ndarray | None = None


def prepare(log: Log, cutoff: float | None = None, full: bool = False):
    """Zero-phase filtering and differentiation (module docstring, step 1).

    With ``full``, returns instead ``{"x": (N, 4n)}``: the filtered state
    ``[q, q', q_m, q_m']`` at every sample (initial states for :mod:`fjm_codegen.ident.refine`).
    """
    from scipy.signal import butter, filtfilt

    fs = log.rate
    if cutoff is None:
        cutoff = min(CUTOFF, CUTOFF_FRACTION * fs)
    if not (0 < cutoff < 0.45 * fs):
        raise IdentifyError(f"--cutoff: must lie in (0, {0.45 * fs:g}) Hz for a log at {fs:g} Hz, got {cutoff:g}")
    h = 1.0 / fs
    u_mid = np.vstack([log.u[:1], 0.5 * (log.u[:-1] + log.u[1:])])  # torque centred on each sample
    b, a = butter(FILTER_ORDER, cutoff / (0.5 * fs))
    edge = int(math.ceil(6 * fs / cutoff))  # filter transients: about six cutoff periods
    step = max(1, int(fs / (4 * cutoff)))
    if len(log.t) < 2 * edge + 3 * (FILTER_ORDER + 1):
        raise IdentifyError(f"log: {len(log.t)} samples are too few for the filter at {cutoff:g} Hz "
                            f"(need more than {2 * edge + 3 * (FILTER_ORDER + 1)}: {edge} are dropped at each end)")

    def smooth(x):
        return filtfilt(b, a, x, axis=0)

    q, qm, u = smooth(log.q), smooth(log.qm), smooth(u_mid)
    dq, ddq = _derivatives(q, h)
    dqm, ddqm = _derivatives(qm, h)
    if full:
        return {"x": np.hstack([q, dq, qm, dqm])}
    keep = slice(edge, len(log.t) - edge, step)
    values = np.hstack([q, dq, ddq, qm, dqm, ddqm, u])[keep]
    # motor rate reversals: within REVERSAL_GUARD / cutoff of one, joint i's motor equation is left out
    guard = int(math.ceil(REVERSAL_GUARD * fs / cutoff))
    near = np.zeros(dqm.shape, bool)
    for i in range(dqm.shape[1]):
        for k in np.flatnonzero(np.sign(dqm[1:, i]) != np.sign(dqm[:-1, i])):
            near[max(0, k - guard):k + guard + 1, i] = True
    return Signals(t=log.t[keep], values=values, cutoff=cutoff, edge=edge, step=step, near_reversal=near[keep])


def prepare_full(log: Log, cutoff: float) -> dict:
    """The filtered state at every sample: ``prepare(log, cutoff, full=True)``."""
    return prepare(log, cutoff, full=True)


def _derivatives(x: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """First and second derivatives by fourth-order central differences (5-point stencils).

    Their gain error at ``w`` is ``(w h)^4 / 30`` and ``(w h)^4 / 90``: 1.3e-4 and
    4e-5 at 40 Hz sampled at 1 kHz. The two samples at each end (one-sided)
    fall in the dropped edges.
    """
    d1, d2 = np.zeros_like(x), np.zeros_like(x)
    d1[2:-2] = (-x[4:] + 8 * x[3:-1] - 8 * x[1:-3] + x[:-4]) / (12 * h)
    d2[2:-2] = (-x[4:] + 16 * x[3:-1] - 30 * x[2:-2] + 16 * x[1:-3] - x[:-4]) / (12 * h * h)
    return d1, d2


@dataclass
class Identification:
    """Result: ``theta`` with standard errors, what is determined, the residuals and the arm."""

    layout: Layout
    nominal: np.ndarray
    theta: np.ndarray
    std_error: np.ndarray
    determined: np.ndarray
    excited: np.ndarray
    #: For parameters that are not determined: the estimate and standard error of the fit that dropped them.
    dropped: np.ndarray
    dropped_se: np.ndarray
    residual_rms: np.ndarray
    torque_rms: float
    rows: int
    dropped_rows: int
    arm: Arm
    wall_time: float
    signals: Signals = field(repr=False)
    #: Set by :func:`fjm_codegen.ident.refine.refine`: IPOPT status, angle residual RMS (rad), windows, wall time.
    refinement: dict | None = None

    def table(self) -> str:
        names, units = self.layout.names(), self.layout.units()
        width = max(len(s) for s in names)
        lines = [f"{'parameter':<{width}}  {'unit':<9}  {'nominal':>12}  {'identified':>12}  {'std. error':>10}  "
                 f"{'rel.':>8}  status"]
        for j, name in enumerate(names):
            rel = self.std_error[j] / abs(self.theta[j]) if self.theta[j] else math.inf
            if not self.excited[j]:
                status = "not determined (not excited): nominal kept"
            elif not self.determined[j]:
                status = (f"not determined (fit gave {self.dropped[j]:.3g} +- {self.dropped_se[j]:.2g}): "
                          "nominal kept")
            else:
                status = "determined"
            if self.determined[j]:
                values = f"{self.theta[j]:>12.6g}  {self.std_error[j]:>10.3g}  {100 * rel:>7.3g}%"
            else:
                values = f"{'-':>12}  {'-':>10}  {'-':>8}"
            lines.append(f"{name:<{width}}  {units[j]:<9}  {self.nominal[j]:>12.6g}  {values}  {status}")
        n = self.layout.n
        res = ", ".join(f"motor {i + 1} {self.residual_rms[i]:.3g}" for i in range(n))
        res += ", " + ", ".join(f"link {i + 1} {self.residual_rms[n + i]:.3g}" for i in range(n))
        if self.refinement:
            ref = self.refinement
            lines.append(f"refined by output error over the full plant ({ref['segments']} windows of "
                         f"{ref['samples']} samples, IPOPT {ref['status']}): angle residual RMS "
                         f"{ref['rms_rad']:.3g} rad (least squares: {ref['rms_rad_start']:.3g}); "
                         f"{ref['wall_time']:.1f} s")
        lines.append(f"least-squares residual RMS (N m): {res}; torque RMS {self.torque_rms:.4g} N m; {self.rows} samples used "
                     f"(filter {self.signals.cutoff:g} Hz, 1 in {self.signals.step} samples; {self.dropped_rows} motor "
                     f"equations left out near rate reversals); "
                     f"wall {self.wall_time:.2f} s")
        return "\n".join(lines)


def _wls(Y, y, blocks, nb):
    """Two-step weighted least squares; returns theta, covariance, per-block residual RMS."""
    scale = np.linalg.norm(Y, axis=0)
    scale[scale == 0] = 1.0
    Ys = Y / scale
    theta = np.linalg.lstsq(Ys, y, rcond=None)[0]
    r = y - Ys @ theta
    sigma = np.array([np.sqrt(np.mean(r[blocks == b] ** 2)) for b in range(nb)])
    sigma[sigma == 0] = 1.0
    w = 1.0 / sigma[blocks]
    Yw, yw = Ys * w[:, None], y * w
    theta, *_ = np.linalg.lstsq(Yw, yw, rcond=None)
    rw = yw - Yw @ theta
    dof = max(1, len(y) - Y.shape[1])
    s2 = float(rw @ rw) / dof
    cov = s2 * np.linalg.pinv(Yw.T @ Yw)
    r = y - Ys @ theta
    rms = np.array([np.sqrt(np.mean(r[blocks == b] ** 2)) for b in range(nb)])
    return theta / scale, cov / np.outer(scale, scale), rms


def identify(config: Config, log: Log, cutoff: float | None = None,
             max_rel_error: float = MAX_REL_ERROR, refine: bool = False) -> Identification:
    """Identify the arm of ``config`` (the nominal model) from ``log``."""
    start = time.perf_counter()
    arm = config.arm
    n = arm.n
    lay = layout(arm)
    p = lay.size
    if len(log.t) < p:
        raise IdentifyError(f"log: {len(log.t)} samples are fewer than the {p} parameters")
    if not 0 < max_rel_error < 1:
        raise IdentifyError(f"--max-rel-error: must lie in (0, 1), got {max_rel_error:g}")
    sig = prepare(log, cutoff)
    Y, y = stacked(arm, sig.values)
    motor_rows = np.arange(len(sig.t))[:, None] * 2 * n + np.arange(n)[None, :]  # (N, n): row of joint i
    drop = motor_rows[sig.near_reversal]
    rows = np.setdiff1d(np.arange(len(y)), drop)
    Y, y = Y[rows], y[rows]
    blocks = np.tile(np.arange(2 * n), len(sig.t))[rows]
    N = len(sig.t)
    nominal = lay.of(arm)
    norms = np.linalg.norm(Y, axis=0)
    excited = norms > 1e-9 * max(norms.max(), 1e-300)
    determined = excited.copy()
    theta = nominal.copy()
    std = np.full(p, np.inf)
    dropped, dropped_se = np.full(p, np.nan), np.full(p, np.nan)  # the estimate when it was dropped
    for _ in range(p):  # drop the undetermined parameters one pass at a time
        free = np.flatnonzero(determined)
        if free.size == 0:
            break
        fixed = np.flatnonzero(~determined)
        rhs = y - Y[:, fixed] @ nominal[fixed]
        est, cov, rms = _wls(Y[:, free], rhs, blocks, 2 * n)
        err = np.sqrt(np.clip(np.diag(cov), 0, None))
        theta = nominal.copy()
        theta[free] = est
        std = np.full(p, np.inf)
        std[free] = err
        rel = np.where(est != 0, err / np.abs(np.where(est != 0, est, 1)), np.inf)
        bad = free[rel > max_rel_error]
        if bad.size == 0:
            break
        dropped[bad] = est[rel > max_rel_error]
        dropped_se[bad] = err[rel > max_rel_error]
        determined[bad] = False
    fixed = np.flatnonzero(~determined)
    r = y - Y @ theta
    rms = np.array([np.sqrt(np.mean(r[blocks == b] ** 2)) for b in range(2 * n)])
    core = list(range(lay.n_base)) + [j for key in CORE_GROUPS for j in range(*lay.group(key).indices(p))]
    missing = [lay.names()[j] for j in core if not determined[j]]
    if missing:
        raise IdentifyError(f"log: excites too little to identify {', '.join(missing)} (not excited, or a relative "
                            f"standard error above {100 * max_rel_error:g} %): log a run of the task written by fjm-codegen excite")
    new_arm = arm_from(arm, lay, theta, determined)
    u_rms = float(np.sqrt(np.mean(sig.values[:, 6 * n:] ** 2)))
    result = Identification(layout=lay, nominal=nominal, theta=theta, std_error=std, determined=determined,
                            excited=excited, dropped=dropped, dropped_se=dropped_se, residual_rms=rms, torque_rms=u_rms, rows=N,
                            dropped_rows=int(sig.near_reversal.sum()), arm=new_arm,
                            wall_time=0.0, signals=sig)
    del fixed
    if refine:
        from fjm_codegen.ident.refine import refine as output_error

        result = output_error(config, log, result)
    result.wall_time = time.perf_counter() - start
    return result


def _link_moments(beta: np.ndarray, lay: Layout, mass: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First moments ``h`` and joint inertias ``Io`` that give the base parameters ``beta`` with masses ``mass``."""
    n, base = lay.n, lay.base
    values = beta - (base.K_d @ mass[list(base.dependent)] if base.dependent else 0.0)
    h, io = np.zeros(n), np.zeros(n)
    for row, j in enumerate(base.independent):
        (io if j >= 2 * n else h)[j % n] = values[row]
    return h, io


def arm_from(nominal: Arm, lay: Layout, theta: np.ndarray, determined: np.ndarray) -> Arm:
    """An :class:`Arm` whose link dynamics have the base parameters of ``theta`` (module docstring, step 5).

    The masses start at their nominal values. From the tip to the base (a
    link's combinations hold the masses beyond it), a link whose centre of mass
    would fall beyond its tip (``h_i / m_i > l_i``) or whose inertia would not be
    positive (``Io_i - h_i^2 / m_i <= 0``) gets the smallest mass, plus 1 %,
    that avoids both. Per-joint parameters that are not determined keep their
    nominal values.
    """
    n, base = nominal.n, lay.base
    if sorted(base.independent) != list(range(n, 3 * n)):
        raise IdentifyError("this arm's base parameters are not the planar chain's h_i, Io_i: cannot map back")
    beta = theta[:lay.n_base]
    mass = np.asarray(nominal.mass, dtype=float).copy()
    for i in reversed(range(n)):
        h, io = _link_moments(beta, lay, mass)
        if h[i] > 0 and io[i] > 0:
            need = max(h[i] / nominal.length[i], h[i] ** 2 / io[i])
            if need >= mass[i]:
                mass[i] = 1.01 * need
    h, io = _link_moments(beta, lay, mass)
    com, inertia = h / mass, io - h * h / mass
    if np.any(h < 0) or np.any(inertia <= 0):
        raise IdentifyError("the identified link combinations are not physical (a negative first moment or "
                            "inertia about the joint): the log does not fit this arm")
    values = {"mass": tuple(mass), "com": tuple(com), "inertia": tuple(inertia)}
    for key, _, _ in JOINT_GROUPS:
        s = lay.group(key)
        values[key] = tuple(float(theta[j]) if determined[j] else float(getattr(nominal, key)[j - s.start])
                            for j in range(s.start, s.stop))
    for key in ("joint_damping", "motor_viscous", "motor_coulomb"):  # a friction estimated below 0 is 0
        values[key] = tuple(max(0.0, v) for v in values[key])
    if any(v <= 0 for key in CORE_GROUPS for v in values[key]):
        raise IdentifyError("an identified motor inertia or stiffness is not positive: the log does not fit this arm")
    out = replace(nominal, **values)
    if not np.allclose(base.of(standard_parameters(out)), beta, rtol=1e-9, atol=1e-12):  # pragma: no cover
        raise IdentifyError("the identified link combinations cannot be written as an arm")
    return out


def identified_config(source: dict, result: Identification) -> dict:
    """The nominal config (parsed TOML) with ``[arm]`` replaced by the identified arm."""
    data = dict(source)
    arm_table = dict(data["arm"])
    a = result.arm
    for key in ("mass", "com", "inertia", "motor_inertia", "stiffness", "motor_viscous", "motor_coulomb",
                "joint_damping"):
        arm_table[key] = [float(f"{v:.12g}") for v in getattr(a, key)]
    data["arm"] = arm_table
    return data


def header_lines(result: Identification) -> list[str]:
    """Comment lines for the written config: what was identified and what was kept."""
    names = result.layout.names()
    kept = [names[j] for j in range(len(names)) if not result.determined[j]]
    lines = ["# Arm identified by fjm-codegen identify. Link masses are not identifiable: they keep their",
             "# nominal values, and centres of mass and inertias are chosen to reproduce the identified",
             "# combinations " + "; ".join(result.layout.base.names) + "."]
    if kept:
        lines.append("# Not determined by the log (nominal values kept): " + ", ".join(kept) + ".")
    return lines + [""]
