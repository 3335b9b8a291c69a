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
3. **Generalised least squares.** An ordinary least-squares fit gives the
   residuals and from them the covariance of the 2n equations of a sample; each
   sample's rows are whitened by it and the fit repeated (the noise of the
   deflection enters a joint's motor and link equations with opposite signs).
   Standard errors are the square roots of the diagonal of ``s^2 (Y_w^T Y_w)^-1``.
   A periodic log (the ``excite`` task) is first averaged over its settled
   periods (:func:`find_period`, :func:`_settled_periods`), which divides the
   noise variance and the bias it causes by their number; the averaged period
   is filtered and differentiated circularly.
4. **What is determined.** A parameter whose column is not excited, or whose
   relative standard error exceeds ``max_rel_error`` (:data:`MAX_REL_ERROR`,
   1 %), is *not determined*: it is reported as such, held at its nominal
   value and the fit repeated without it. If a link combination, a motor
   inertia or a stiffness is not determined, :class:`IdentifyError` says
   whether the angle noise (:func:`angle_noise`, estimated from the log) or
   the excitation is at fault.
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
from fjm_codegen.ident.regressor import (
    JOINT_GROUPS,
    Layout,
    layout,
    stacked,
    standard_parameters,
)

#: Default low-pass cutoff (Hz) of the zero-phase filter, capped at :data:`CUTOFF_FRACTION` of the
#: sample rate (docs/identification.md has the errors at other cutoffs).
CUTOFF = 20.0
CUTOFF_FRACTION = 0.2
#: Half-width, in cutoff periods, of the window around a motor rate reversal whose motor rows are dropped.
REVERSAL_GUARD = 2.0
#: Relative standard error above which a parameter counts as not determined: 1 %, the accuracy
#: identification aims at (docs/identification.md).
MAX_REL_ERROR = 0.01
#: Angle noise (rad RMS) of 20-bit encoders (LSB / sqrt(12) = 1.7e-6 rad) with 1e-5 rad of loop
#: noise: what a real arm's log carries. A log much noisier than this whose parameters would be
#: determined at this noise is told that the noise, not the excitation, is at fault.
NOISE_REFERENCE = 1e-5
#: Fewest motor equations of a joint that may be left after those near rate reversals are left out.
MIN_MOTOR_ROWS = 40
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


def read_log(path: str | Path, n: int, rate: float | None = None, measured: bool = False) -> Log:
    """Read and check a log for an arm of ``n`` links (see the module docstring).

    With ``measured`` the angles come from the columns ``meas_q_link_i`` and
    ``meas_q_motor_i`` (what ``simulate --loop`` writes as measured) instead of
    ``q_link_i`` and ``q_motor_i``. Messages name a place in the file by its
    line number, as an editor shows it (the header is line 1).
    """
    path = Path(path)
    name = path.name
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            rows, lines = [], []
            for row in reader:
                rows.append(row)
                lines.append(reader.line_num)
    except FileNotFoundError:
        raise IdentifyError(f"--log: {path} does not exist") from None
    except IsADirectoryError:
        raise IdentifyError(f"--log: {path} is a directory, expected a CSV file") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise IdentifyError(f"--log: cannot read {path} ({exc.__class__.__name__})") from None
    if not header:
        raise IdentifyError(f"{name}: empty file (expected a header with t, q_link_i, q_motor_i, u_i)")
    header = [h.strip() for h in header]
    prefix = "meas_" if measured else ""
    links = sorted(int(h[len("q_link_"):]) for h in header
                   if h.startswith("q_link_") and h[len("q_link_"):].isdigit())
    if links and max(links) != n:
        raise IdentifyError(f"{name}: the log has columns for {max(links)} links (q_link_1..q_link_{max(links)}) "
                            f"but the config's arm has {n}")
    needed = ["t"] + [f"{prefix}{g}_{i + 1}" for g in ("q_link", "q_motor") for i in range(n)] \
        + [f"u_{i + 1}" for i in range(n)]
    for col in needed:
        if col not in header:
            what = (f"t, {prefix}q_link_i, {prefix}q_motor_i, u_i for i = 1..{n}"
                    + ("; --measured takes the angles from the meas_ columns of simulate --loop" if measured else ""))
            raise IdentifyError(f"{name}: missing column {col} (needed: {what})")
    index = [header.index(c) for c in needed]
    data = np.empty((len(rows), len(needed)))
    for r, row in enumerate(rows):
        if len(row) != len(header):
            raise IdentifyError(f"{name}: line {lines[r]} has {len(row)} fields, the header {len(header)}")
        for j, c in enumerate(index):
            try:
                data[r, j] = float(row[c])
            except ValueError:
                raise IdentifyError(f"{name}: line {lines[r]}, column {needed[j]}: not a number ({row[c]!r})") from None
    bad = ~np.isfinite(data)
    if bad.any():
        r, j = np.argwhere(bad)[0]
        raise IdentifyError(f"{name}: line {lines[r]}, column {needed[j]}: non-finite value {data[r, j]}")
    if len(data) < 3:
        raise IdentifyError(f"{name}: {len(data)} samples; a log needs many more")
    t = data[:, 0]
    dt = np.diff(t)
    if np.any(dt <= 0):
        r = int(np.argmax(dt <= 0))
        raise IdentifyError(f"{name}: t is not increasing at line {lines[r + 1]} (t = {t[r + 1]:.9g} after {t[r]:.9g})")
    step = float(np.median(dt))
    off = np.abs(dt - step)
    if off.max() > 1e-6 * step + 1e-12:
        r = int(np.argmax(off))
        raise IdentifyError(f"{name}: t is not uniformly sampled (step {dt[r]:.9g} s at line {lines[r + 1]}, "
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
    #: Whole periods averaged (1: the log is used as it is) and the period, s (0 when not averaged).
    periods: int = 1
    period: float = 0.0


#: A log is periodic when, at some lag, its link angles repeat to within this fraction of their
#: variance (mean square difference over twice the variance).
PERIODIC_MISMATCH = 1e-3
#: Shortest period looked for, s.
MIN_PERIOD = 0.2


def angle_noise(log: Log) -> np.ndarray:
    """RMS noise (rad) of each angle column ``q_link_1..n, q_motor_1..n``, estimated from the log.

    For white noise of standard deviation ``s`` the fourth difference
    ``x_{k+2} - 4 x_{k+1} + 6 x_k - 4 x_{k-1} + x_{k-2}`` has variance
    ``70 s^2``, while that of the arm's own motion, sampled at the loop rate,
    is far smaller (a fourth derivative times ``h^4``). Encoder quantisation
    counts as noise: a 20-bit encoder alone gives ``LSB / sqrt(12) = 1.7e-6`` rad.
    """
    x = np.hstack([log.q, log.qm])
    d = np.diff(x, 4, axis=0)
    return np.sqrt(np.mean(d * d, axis=0) / 70.0) if len(d) else np.zeros(x.shape[1])


def find_period(log: Log) -> int:
    """The period of the log in samples (0 if it is not periodic with at least two whole periods).

    The smallest lag ``L`` (at least :data:`MIN_PERIOD`) at which the link
    angles repeat, ``mean |q(t + L) - q(t)|^2 <= 2 PERIODIC_MISMATCH var(q)``,
    refined to the best lag nearby.
    """
    x = log.q - log.q.mean(axis=0)
    N = len(x)
    var = float(np.sum(x * x)) / N
    if N < 8 or var == 0:
        return 0
    size = 1 << int(2 * N - 1).bit_length()
    f = np.fft.rfft(x, size, axis=0)
    corr = np.fft.irfft(np.sum(f * np.conj(f), axis=1), size)[:N]  # sum_t x_t . x_{t+L}
    sq = np.cumsum(np.sum(x * x, axis=1))
    lags = np.arange(1, N // 2 + 1)
    head = sq[N - 1 - lags]  # sum of |x_t|^2 over t < N - L
    tail = sq[-1] - sq[lags - 1]  # over t >= L
    mismatch = (head + tail - 2 * corr[lags]) / (N - lags) / (2 * var)
    lo = max(1, int(MIN_PERIOD * log.rate))
    above = np.flatnonzero((lags >= lo) & (mismatch > 0.1))
    if above.size == 0:
        return 0
    ok = np.flatnonzero((np.arange(len(lags)) > above[0]) & (mismatch < PERIODIC_MISMATCH))
    if ok.size == 0:
        return 0
    first = ok[0]
    run = first
    while run + 1 < len(lags) and mismatch[run + 1] < PERIODIC_MISMATCH:
        run += 1
    return int(lags[first + int(np.argmin(mismatch[first:run + 1]))])


#: A period is averaged with the last one when their link angles differ by at most this many times
#: the difference the angle noise alone gives (RMS), plus :data:`SETTLED_FRACTION` of the angles' RMS.
SETTLED_NOISE = 3.0
SETTLED_FRACTION = 1e-4


def _settled_periods(log: Log, lag: int) -> int:
    """How many whole periods at the end of the log repeat the last one (the closed loop has settled).

    Going back from the last period, a period counts while the RMS difference
    of its link angles from the last period's is at most ``SETTLED_NOISE *
    sqrt(2) * noise + SETTLED_FRACTION * RMS(q)``; the first one that differs
    more (a start transient) ends the count.
    """
    N = len(log.t)
    m = N // lag
    x = log.q
    noise = float(np.max(angle_noise(log)[:x.shape[1]]))
    spread = float(np.sqrt(np.mean((x - x.mean(axis=0)) ** 2)))
    tol = SETTLED_NOISE * math.sqrt(2) * noise + SETTLED_FRACTION * spread
    last = x[N - lag:]
    count = 1
    for j in range(2, m + 1):
        block = x[N - j * lag:N - (j - 1) * lag]
        if np.sqrt(np.mean((block - last) ** 2)) > tol:
            break
        count += 1
    return count


def prepare(log: Log, cutoff: float | None = None, full: bool = False, period: float | None = None):
    """Zero-phase filtering and differentiation (module docstring, step 1).

    ``period`` (s): average the log over its whole periods first (None: find
    the period, :func:`find_period`; 0: do not average). The averaged period
    is filtered and differentiated circularly, so no filter transient is
    dropped. With ``full``, returns instead ``{"x": (N, 4n)}``: the filtered state
    ``[q, q', q_m, q_m']`` at every sample of the log as it is (initial states
    for :mod:`fjm_codegen.ident.refine`).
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
    if full:
        period = 0.0
    if period is None:  # from the later half, where the loop has settled, else from the whole log
        half = len(log.t) // 2
        lag = find_period(Log(t=log.t[half:], q=log.q[half:], qm=log.qm[half:], u=log.u[half:])) \
            or find_period(log)
    elif period == 0:
        lag = 0
    else:
        lag = int(round(period * fs))
        if not (period > 0 and abs(lag - period * fs) < 1e-6 * period * fs and 2 * lag <= len(log.t)):
            raise IdentifyError(f"--period: must be a whole number of samples and at most half the log "
                                f"({len(log.t) / fs:g} s at {fs:g} Hz), got {period:g} s")
    m = _settled_periods(log, lag) if lag else 1
    if m < 2:
        m, lag = 1, 0
    if lag and lag < 3 * (FILTER_ORDER + 1):
        raise IdentifyError(f"--period: {lag} samples are too few for the filter")
    if not lag and len(log.t) < 2 * edge + 3 * (FILTER_ORDER + 1):
        raise IdentifyError(f"log: {len(log.t)} samples are too few for the filter at {cutoff:g} Hz "
                            f"(need more than {2 * edge + 3 * (FILTER_ORDER + 1)}: {edge} are dropped at each end)")

    if lag:  # the last m whole periods, averaged; then filtered as one period of a periodic signal
        first = len(log.t) - m * lag
        mean = lambda x: x[first:].reshape(m, lag, -1).mean(axis=0)  # noqa: E731
        t = log.t[first:first + lag]
        q0, qm0, u0 = mean(log.q), mean(log.qm), mean(u_mid)
        reps = 1 + 2 * int(math.ceil(edge / lag))

        def smooth(x):
            y = filtfilt(b, a, np.tile(x, (reps, 1)), axis=0)
            return y[(reps // 2) * lag:(reps // 2 + 1) * lag]

        q, qm, u = smooth(q0), smooth(qm0), smooth(u0)
        dq, ddq = _derivatives(q, h, circular=True)
        dqm, ddqm = _derivatives(qm, h, circular=True)
        keep = slice(0, lag, step)
    else:
        t = log.t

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
    count = len(dqm)
    for i in range(dqm.shape[1]):
        nxt = np.roll(dqm[:, i], -1) if lag else dqm[1:, i]
        flips = np.flatnonzero(np.sign(nxt) != np.sign(dqm[:len(nxt), i]))
        for k in flips:
            if lag:
                near[np.arange(k - guard, k + guard + 1) % count, i] = True
            else:
                near[max(0, k - guard):k + guard + 1, i] = True
    return Signals(t=t[keep], values=values, cutoff=cutoff, edge=edge, step=step, near_reversal=near[keep],
                   periods=m, period=lag / fs)


def prepare_full(log: Log, cutoff: float) -> dict:
    """The filtered state at every sample: ``prepare(log, cutoff, full=True)``."""
    return prepare(log, cutoff, full=True)


def _derivatives(x: np.ndarray, h: float, circular: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """First and second derivatives by fourth-order central differences (5-point stencils).

    Their gain error at ``w`` is ``(w h)^4 / 30`` and ``(w h)^4 / 90``: 1.3e-4 and
    4e-5 at 40 Hz sampled at 1 kHz. The two samples at each end (one-sided)
    fall in the dropped edges; with ``circular`` ``x`` is one period of a
    periodic signal and the stencils wrap around.
    """
    if circular:
        r = lambda k: np.roll(x, -k, axis=0)  # noqa: E731  r(k)[i] = x[i + k]
        d1 = (-r(2) + 8 * r(1) - 8 * r(-1) + r(-2)) / (12 * h)
        d2 = (-r(2) + 16 * r(1) - 30 * x + 16 * r(-1) - r(-2)) / (12 * h * h)
        return d1, d2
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
    #: Estimated RMS noise of each angle column, rad (:func:`angle_noise`): links 1..n, then motors 1..n.
    noise: np.ndarray | None = None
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
        sig = self.signals
        if self.noise is not None:
            lines.append("angle noise (RMS, from the log's fourth differences): link "
                         + ", ".join(f"{v:.2g}" for v in self.noise[:n]) + " rad, motor "
                         + ", ".join(f"{v:.2g}" for v in self.noise[n:]) + " rad; "
                         + (f"averaged over the last {sig.periods} periods of {sig.period:.6g} s (the settled ones)"
                            if sig.periods > 1 else "not averaged over periods (no two settled periods found)"))
        lines.append(f"least-squares residual RMS (N m): {res}; torque RMS {self.torque_rms:.4g} N m; {self.rows} samples used "
                     f"(filter {self.signals.cutoff:g} Hz, 1 in {self.signals.step} samples; {self.dropped_rows} motor "
                     f"equations left out near rate reversals); "
                     f"wall {self.wall_time:.2f} s")
        return "\n".join(lines)


def _whiten(Y, y, sample, blocks, sigma):
    """``Y`` and ``y`` premultiplied, sample by sample, by ``L^-1`` with ``L L^T`` the covariance of the rows present.

    The equations of one sample are correlated: the noise of the deflection
    ``K (q_m - q)`` enters the motor and the link equation of a joint with
    opposite signs. Whitening with the full covariance (generalised least
    squares) lets the fit use their sum, in which ``K (q_m - q)`` cancels.
    """
    Yw, yw = np.empty_like(Y), np.empty_like(y)
    nb = sigma.shape[0]
    present = np.zeros((sample.max() + 1, nb), bool)
    present[sample, blocks] = True
    code = present @ (1 << np.arange(nb))  # which equations each sample has
    for c in np.unique(code):
        idx = np.flatnonzero((1 << np.arange(nb)) & c)
        L = np.linalg.cholesky(sigma[np.ix_(idx, idx)])
        sel = np.flatnonzero(code[sample] == c)  # rows of these samples, sample-major, blocks ascending
        k = len(idx)
        Ys = Y[sel].reshape(-1, k, Y.shape[1])
        ys = y[sel].reshape(-1, k)
        Yw[sel] = np.linalg.solve(L, Ys).reshape(-1, Y.shape[1])
        yw[sel] = np.linalg.solve(L, ys[..., None])[..., 0].reshape(-1)
    return Yw, yw


def _wls(Y, y, blocks, nb, sample=None):
    """Two-step generalised least squares; returns theta, covariance, per-block residual RMS.

    An ordinary least-squares fit (columns scaled to unit norm) gives the
    residuals, and from them the covariance of the ``nb`` equations of a
    sample (over the samples that have all of them); the rows are whitened
    with it (:func:`_whiten`) and the fit repeated.
    """
    scale = np.linalg.norm(Y, axis=0)
    scale[scale == 0] = 1.0
    Ys = Y / scale
    theta = np.linalg.lstsq(Ys, y, rcond=None)[0]
    r = y - Ys @ theta
    if sample is None:
        sample = np.arange(len(y)) // nb
    full = np.bincount(sample, minlength=sample.max() + 1) == nb
    if full.sum() > 4 * nb:
        R = r[full[sample]].reshape(-1, nb)
        sigma = R.T @ R / len(R)
    else:
        sigma = np.diag([np.mean(r[blocks == b] ** 2) if np.any(blocks == b) else 1.0 for b in range(nb)])
    d = np.sqrt(np.diag(sigma))
    d[d == 0] = 1.0
    sigma = sigma + np.diag(1e-12 * d * d)  # a block that fits exactly
    Yw, yw = _whiten(Ys, y, sample, blocks, sigma)
    theta, *_ = np.linalg.lstsq(Yw, yw, rcond=None)
    rw = yw - Yw @ theta
    dof = max(1, len(y) - Y.shape[1])
    s2 = float(rw @ rw) / dof
    cov = s2 * np.linalg.pinv(Yw.T @ Yw)
    r = y - Ys @ theta
    rms = np.array([np.sqrt(np.mean(r[blocks == b] ** 2)) for b in range(nb)])
    return theta / scale, cov / np.outer(scale, scale), rms


def identify(config: Config, log: Log, cutoff: float | None = None,
             max_rel_error: float = MAX_REL_ERROR, period: float | None = None) -> Identification:
    """Identify the arm of ``config`` (the nominal model) from ``log`` by least squares.

    :func:`fjm_codegen.ident.refine.refine` refines the result by output error over the full plant.
    """
    start = time.perf_counter()
    arm = config.arm
    n = arm.n
    lay = layout(arm)
    p = lay.size
    if len(log.t) < p:
        raise IdentifyError(f"log: {len(log.t)} samples are fewer than the {p} parameters")
    if not 0 < max_rel_error < 1:
        raise IdentifyError(f"--max-rel-error: must lie in (0, 1), got {max_rel_error:g}")
    sig = prepare(log, cutoff, period=period)
    Y, y = stacked(arm, sig.values)
    motor_rows = np.arange(len(sig.t))[:, None] * 2 * n + np.arange(n)[None, :]  # (N, n): row of joint i
    drop = motor_rows[sig.near_reversal]
    rows = np.setdiff1d(np.arange(len(y)), drop)
    Y, y = Y[rows], y[rows]
    blocks = np.tile(np.arange(2 * n), len(sig.t))[rows]
    sample = rows // (2 * n)
    N = len(sig.t)
    kept = N - sig.near_reversal.sum(axis=0)
    for i in range(n):
        if kept[i] < MIN_MOTOR_ROWS:
            raise IdentifyError(f"log: only {kept[i]} of {N} motor equations of joint {i + 1} are left at "
                                f"--cutoff {sig.cutoff:g} Hz (the others lie within {REVERSAL_GUARD:g} cutoff "
                                f"periods of a reversal of its motor rate); J{i + 1} needs at least "
                                f"{MIN_MOTOR_ROWS}: raise --cutoff")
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
        est, cov, rms = _wls(Y[:, free], rhs, blocks, 2 * n, sample)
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
    noise = angle_noise(log)
    missing = [j for j in core if not determined[j]]
    if missing:
        raise IdentifyError(_too_little(lay, missing, excited, dropped, dropped_se, noise, max_rel_error, sig))
    new_arm = arm_from(arm, lay, theta, determined)
    u_rms = float(np.sqrt(np.mean(sig.values[:, 6 * n:] ** 2)))
    result = Identification(layout=lay, nominal=nominal, theta=theta, std_error=std, determined=determined,
                            excited=excited, dropped=dropped, dropped_se=dropped_se, residual_rms=rms, torque_rms=u_rms, rows=N,
                            dropped_rows=int(sig.near_reversal.sum()), arm=new_arm, noise=noise,
                            wall_time=0.0, signals=sig)
    del fixed
    result.wall_time = time.perf_counter() - start
    return result


def _too_little(lay: Layout, missing: list[int], excited, estimate, std_error, noise, max_rel_error: float,
                sig: Signals) -> str:
    """The one-line message when core parameters are not determined: the noise or the excitation at fault.

    The standard errors grow in proportion to the angle noise. When the log
    is much noisier than :data:`NOISE_REFERENCE` and, scaled down to it, every
    missing parameter's relative standard error would be within the
    threshold, the run excites enough and the noise is the cause.
    """
    names = lay.names()
    level = float(np.max(noise)) if len(noise) else 0.0
    rel = [abs(std_error[j] / estimate[j]) if excited[j] and np.isfinite(estimate[j]) and estimate[j] else math.inf
           for j in missing]
    listed = ", ".join(names[j] for j in missing)
    at_ref = [r * NOISE_REFERENCE / level if level > 0 else math.inf for r in rel]
    periods = (f"{sig.periods} settled periods of {sig.period:.6g} s averaged" if sig.periods > 1
               else "no two settled periods to average")
    if level > 2 * NOISE_REFERENCE and all(r <= max_rel_error for r in at_ref):
        return (f"log: the angle noise, not the excitation, keeps {listed} from being determined (relative standard "
                f"error {', '.join(f'{100 * r:.2g} %' for r in rel)}, above {100 * max_rel_error:g} %): the log's "
                f"angles carry about {level:.2g} rad RMS of noise (estimated from their fourth differences), and "
                f"at {NOISE_REFERENCE:g} rad (20-bit encoders with {NOISE_REFERENCE:g} rad of loop noise) this run "
                f"would give about {', '.join(f'{100 * r:.2g} %' for r in at_ref)}; reduce the noise, or log more "
                f"periods of the excitation (identify averages the settled ones; {periods})")
    return (f"log: excites too little to identify {listed} (not excited, or a relative standard error above "
            f"{100 * max_rel_error:g} %; the angle noise, about {level:.2g} rad RMS, is not the cause): log a run of "
            f"the task written by fjm-codegen excite")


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


def identified_updates(result: Identification) -> dict:
    """The keys of ``[arm]`` the identification changes (for :func:`fjm_codegen.config.write.update_text`)."""
    a = result.arm
    return {"arm": {key: [float(f"{v:.12g}") for v in getattr(a, key)]
                    for key in ("mass", "com", "inertia", "motor_inertia", "stiffness", "motor_viscous",
                                "motor_coulomb", "joint_damping")}}


def identified_config(source: dict, result: Identification) -> dict:
    """The nominal config (parsed TOML) with ``[arm]`` replaced by the identified arm."""
    data = dict(source)
    data["arm"] = {**data["arm"], **identified_updates(result)["arm"]}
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
