"""Reference inputs of a task, replayed from a CSV file for simulation.

A task that declares run-time reference inputs, for instance
``inputs = ["px", "py"]``, gets a C controller that takes ``const double r[]``
holding, input by input, the value and its first and second time
derivatives::

    r = [px, px', px'', py, py', py'']

:func:`load_reference` reads a trajectory from a CSV file and returns a
:class:`ReferenceSignal`, which gives this vector at any time; :func:`table`
samples a signal on a fixed time grid; :func:`from_function` wraps a Python
function in the same interface.

Routine listings
----------------
load_reference
    Read a CSV file into a :class:`ReferenceSignal`.
ReferenceSignal
    The vector ``r(t)``; ``signal(t)``, ``signal.covers(t0, t1)``.
table
    Samples of a signal at ``t0 + k dt``, ``k = 0 .. count - 1``.
from_function
    A signal computed by a Python function, for tests and scripts.
ReferenceError
    A file that cannot be read as a reference; names the column or the file.

Notes
-----
**File format.** The file is UTF-8 text (a byte-order mark is allowed) of
comma-separated values. Lines whose first non-blank character is ``#`` are
comments and blank lines are skipped; both may appear anywhere. The first
other line is the header, which names the columns; every line after it is a
data row. Messages name a row by its line number in the file, as an editor
shows it (the first line is 1; the header, comments and blank lines count),
the convention of every CSV reader of fjm-codegen. Whitespace around a name
or a value is ignored.

- Column ``t`` is the time in seconds. It must be strictly increasing.
- Every input of the task has a column of its own name: ``px`` for the input
  ``px``. Names are matched exactly, case included (``PX`` is not ``px``).
- Column ``<name>_dot`` (optional) holds the first time derivative of the
  input and ``<name>_ddot`` (optional) the second. ``<name>_ddot`` may only
  be given together with ``<name>_dot``.
- Any other column is ignored, and so are its cells, which may hold anything.
- Every cell of a column that is used must hold a finite number (as Python's
  ``float`` reads it: ``1``, ``-0.5``, ``2.5e-3``). An empty cell, text,
  ``nan`` and ``inf`` are errors.
- At least 5 data rows are needed (a smoothing spline needs 5 points).

For example, a file for the inputs ``px, py`` that gives the derivatives of
``px`` but not those of ``py``::

    # ellipse, 1 kHz
    t,px,px_dot,px_ddot,py
    0.000,0.3,0.0,-0.3,-0.6
    0.001,...

**Interpolation.** Each input is interpolated between the rows as follows,
and its derivatives are those of the spline named (so the value, the first
and the second derivative of one input may come from different splines):

===========================  ====================================  =========================================  =====================================
columns in the file          value                                 first derivative                           second derivative
===========================  ====================================  =========================================  =====================================
``x``, ``x_dot``, ``x_ddot``  cubic Hermite spline of ``x``,        cubic Hermite spline of ``x_dot``,          derivative of the spline of ``x_dot``
                              ``x_dot``                             ``x_ddot``
``x``, ``x_dot``              cubic Hermite spline of ``x``,        cubic spline of ``x_dot``                   derivative of the spline of ``x_dot``
                              ``x_dot``                             (not-a-knot ends)
``x``                         smoothing spline of ``x``             first derivative of the smoothing spline   second derivative of the smoothing
                                                                                                               spline
===========================  ====================================  =========================================  =====================================

The splines are SciPy's :class:`~scipy.interpolate.CubicHermiteSpline`,
:class:`~scipy.interpolate.CubicSpline` and
:func:`~scipy.interpolate.make_smoothing_spline`. The first two pass through
the samples of the file. The smoothing spline does not: it minimises
``sum_k (x_k - s(t_k))**2 + lam * integral(s''(t)**2 dt)`` (``t`` in seconds),
with ``lam`` the ``smoothing`` argument of :func:`load_reference`, or, by
default, the ``lam`` that minimises the generalised cross-validation score
(GCV) of the column. Choosing ``lam`` by GCV is costly: SciPy takes of the
order of a millisecond per row and column (about 10 s for a 10,000-row
column); give ``smoothing`` to skip it.

The smoothing spline is a natural spline: its second derivative is zero at
the first and the last row whatever the data. Near the two ends its
derivatives (and, to a lesser degree, its values) are therefore biased. For
exact samples of ``0.3 sin t`` at 1 kHz the second derivative is off by up to
0.6 at the ends and the first derivative by 7e-3, and both settle below 1e-4
about 0.1 s from the ends. A file whose inputs have no derivative columns
should therefore begin a little before, and end a little after, the interval
it is used on, or give the derivatives.

**Outside the time range of the file.** Before the first row the value of
each input is held at its value at the first row, after the last row at its
value at the last row, and both derivatives are zero: the reference stands
still. :meth:`ReferenceSignal.covers` tells whether an interval lies within
the file.

**Errors.** Every problem with the file raises :class:`ReferenceError` with a
one-line message that starts with the path of the file and names the column
at fault, and the line of the file where there is one::

    traj.csv: column 'py' is missing (the task's inputs are px, py)
    traj.csv: column 't' is not increasing at line 17 (t = 0.5 after 0.5)
    traj.csv: column 'px' has a non-finite value at line 3 (nan)

A file that is missing, cannot be read, is not UTF-8 text or has no header
row gives a message that names the file only.

Examples
--------
A signal from a function (from a file it is ``load_reference("traj.csv",
("px", "py"))``):

>>> import numpy as np
>>> from fjm_codegen.sim import signals
>>> sig = signals.from_function(
...     ("px", "py"),
...     lambda t: [0.3 * np.sin(t), 0.3 * np.cos(t), -0.3 * np.sin(t),
...                -0.6 * np.cos(t), 0.6 * np.sin(t), 0.6 * np.cos(t)])
>>> sig(0.0)
array([ 0. ,  0.3, -0. , -0.6,  0. ,  0.6])
>>> signals.table(sig, 0.0, 1e-3, 4).shape
(4, 6)
"""

from __future__ import annotations

import csv
import math
import operator
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicHermiteSpline, CubicSpline, make_smoothing_spline

#: Name of the time column (seconds).
TIME = "t"
#: Fewest data rows a file may have (the smoothing spline needs 5 points).
MIN_ROWS = 5
#: Suffixes of the columns that give the first and second time derivatives.
DOT, DDOT = "_dot", "_ddot"
#: Entries of :attr:`ReferenceSignal.source`.
FILE, SPLINE, FUNCTION = "file", "spline", "function"


class ReferenceError(ValueError):  # noqa: A001 - the name is the module's API
    """A reference file that cannot be used; ``str()`` is one line naming the fault.

    (This shadows Python's built-in ``ReferenceError``, which is about weak
    references, inside modules that import it by name.)

    Attributes
    ----------
    column : str or None
        The column at fault, or None when the fault is the file as a whole
        (missing, unreadable, not UTF-8, no header).
    line : int or None
        The line of the file at fault (1-based, the header and comments
        counted), when there is one.
    """

    def __init__(self, message: str, column: str | None = None, line: int | None = None):
        super().__init__(message)
        self.column = column
        self.line = line


@dataclass(frozen=True, eq=False)
class ReferenceSignal:
    """The reference vector ``r(t)`` of a task's inputs.

    Call it with a time (a float) or with an array of times. Times outside
    ``[t_start, t_end]`` give the value at the nearest end with zero
    derivatives (see the module notes).

    Attributes
    ----------
    inputs : tuple of str
        The input names, in the order of ``r``.
    t_start, t_end : float
        The time range of the data, in seconds (``-inf`` and ``inf`` for a
        signal made by :func:`from_function`).
    source : dict
        For each input, a tuple ``(value, first derivative, second
        derivative)`` saying where each came from: ``"file"`` (interpolated
        from a column of the file), ``"spline"`` (differentiated from the
        spline of a lower derivative) or ``"function"``.
    """

    inputs: tuple[str, ...]
    t_start: float
    t_end: float
    source: Mapping[str, tuple[str, str, str]]
    _evaluate: Callable[[np.ndarray], np.ndarray] = field(repr=False)

    def __call__(self, t) -> np.ndarray:
        """``r`` at time(s) ``t``.

        Parameters
        ----------
        t : float or array_like of float, 0 or 1 dimensions
            Time(s) in seconds. NaN is refused; ``-inf`` and ``inf`` are
            allowed (outside the range of a file they hold its ends).

        Returns
        -------
        numpy.ndarray
            Shape ``(3 * len(inputs),)`` for a scalar ``t`` and
            ``(len(t), 3 * len(inputs))`` for a 1-D ``t``: per input its
            value, first and second derivative.
        """
        times = np.asarray(t, dtype=np.float64)
        if times.ndim > 1:
            raise ValueError(f"t must be a scalar or 1-D, not of shape {times.shape}")
        if np.isnan(times).any():
            raise ValueError("t must not be NaN")
        out = self._evaluate(np.atleast_1d(times))
        return out[0] if times.ndim == 0 else out

    def covers(self, t0: float, t1: float) -> bool:
        """True when ``[t0, t1]`` lies within ``[t_start, t_end]``.

        Outside that range the signal holds the end values (see the module
        notes), which is rarely what a simulation wants. ``t0 <= t1`` is
        required. The comparison is exact: a grid ``t0 + k dt`` whose last
        time rounds a little past ``t_end`` is not covered.
        """
        t0, t1 = float(t0), float(t1)
        if math.isnan(t0) or math.isnan(t1) or t0 > t1:
            raise ValueError(f"covers() needs t0 <= t1, got t0 = {t0!r}, t1 = {t1!r}")
        return self.t_start <= t0 and t1 <= self.t_end


def load_reference(path: str | os.PathLike, inputs: Sequence[str], *,
                   smoothing: float | None = None) -> ReferenceSignal:
    """Read a reference trajectory from a CSV file.

    Parameters
    ----------
    path : str or os.PathLike
        The CSV file; its format is in the module notes.
    inputs : sequence of str
        The task's input names, in the order of ``r``.
    smoothing : float or None, optional
        ``lam`` of the smoothing spline fitted to an input that has no
        ``_dot`` column (``lam >= 0``; ``0`` interpolates). None (default)
        chooses it per column by generalised cross-validation.

    Returns
    -------
    ReferenceSignal
        ``t_start`` and ``t_end`` are the first and last times of the file.

    Raises
    ------
    ReferenceError
        The file is missing, unreadable or not UTF-8, has no header, lacks
        ``t`` or an input column, gives ``<name>_ddot`` without
        ``<name>_dot``, has fewer than 5 rows, a cell of a used column that
        is not a finite number, or times that do not increase.
    ValueError
        ``inputs`` or ``smoothing`` is not valid (a fault of the caller, not
        of the file).
    """
    names = _check_inputs(inputs)
    if smoothing is not None:
        if isinstance(smoothing, bool) or not isinstance(smoothing, (int, float, np.floating, np.integer)) \
                or not math.isfinite(smoothing) or smoothing < 0:
            raise ValueError(f"smoothing must be None or a finite number >= 0, not {smoothing!r}")
        smoothing = float(smoothing)
    shown = os.fspath(path)
    header, rows = _read(path, shown)

    index = {}
    for k, name in enumerate(header):
        if name and name in index and _used(name, names):
            raise ReferenceError(
                f"{shown}: column {name!r} appears twice in the header "
                f"(columns {index[name] + 1} and {k + 1})", column=name)
        index.setdefault(name, k)
    if TIME not in index:
        raise ReferenceError(f"{shown}: column {TIME!r} is missing (the time in seconds"
                             f"{_case_hint(TIME, header)})", column=TIME)
    for name in names:
        if name not in index:
            raise ReferenceError(f"{shown}: column {name!r} is missing (the task's inputs are "
                                 f"{', '.join(names)}{_case_hint(name, header)})", column=name)
    for name in names:
        if name + DDOT in index and name + DOT not in index:
            raise ReferenceError(f"{shown}: column {name + DOT!r} is missing: given "
                                 f"{name + DDOT!r} without {name + DOT!r}", column=name + DOT)

    used = [TIME]
    for name in names:
        used += [c for c in (name, name + DOT, name + DDOT) if c in index]
    data = _parse(shown, rows, used, [index[c] for c in used], len(header))
    lines = [lineno for lineno, _ in rows]

    t = data[TIME]
    if t.size < MIN_ROWS:
        raise ReferenceError(f"{shown}: column {TIME!r} has {t.size} data row"
                             f"{'' if t.size == 1 else 's'}, at least {MIN_ROWS} are needed",
                             column=TIME)
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        k = int(bad[0]) + 1
        raise ReferenceError(f"{shown}: column {TIME!r} is not increasing at line {lines[k]} "
                             f"(t = {float(t[k])!r} after {float(t[k - 1])!r})",
                             column=TIME, line=lines[k])

    splines, source = [], {}
    for name in names:
        x, dot, ddot = data[name], data.get(name + DOT), data.get(name + DDOT)
        if dot is not None:
            value = CubicHermiteSpline(t, x, dot)
            if ddot is not None:
                first = CubicHermiteSpline(t, dot, ddot)
                source[name] = (FILE, FILE, FILE)
            else:
                first = CubicSpline(t, dot)
                source[name] = (FILE, FILE, SPLINE)
            second = first.derivative()
        else:
            try:
                value = make_smoothing_spline(t, x, lam=smoothing)
            except (ValueError, np.linalg.LinAlgError) as exc:
                raise ReferenceError(f"{shown}: column {name!r} cannot be fitted by a smoothing "
                                     f"spline ({exc})", column=name) from None
            first, second = value.derivative(1), value.derivative(2)
            source[name] = (FILE, SPLINE, SPLINE)
        splines.append((value, first, second))

    t_start, t_end = float(t[0]), float(t[-1])

    def evaluate(times: np.ndarray) -> np.ndarray:
        held = np.clip(times, t_start, t_end)
        inside = (times >= t_start) & (times <= t_end)
        out = np.empty((times.size, 3 * len(splines)))
        for i, (value, first, second) in enumerate(splines):
            out[:, 3 * i] = value(held)
            out[:, 3 * i + 1] = np.where(inside, first(held), 0.0)
            out[:, 3 * i + 2] = np.where(inside, second(held), 0.0)
        return out

    return ReferenceSignal(names, t_start, t_end, source, evaluate)


def table(signal: ReferenceSignal, t0: float, dt: float, count: int) -> np.ndarray:
    """Samples of ``signal`` at ``t0 + k * dt`` for ``k = 0, 1, ..., count - 1``.

    Parameters
    ----------
    signal : ReferenceSignal
    t0 : float
        First time, seconds (finite).
    dt : float
        Time step, seconds (finite, > 0).
    count : int
        Number of samples (>= 0).

    Returns
    -------
    numpy.ndarray
        C-contiguous float64 of shape ``(count, 3 * len(signal.inputs))``;
        row ``k`` is ``signal(t0 + k * dt)``.
    """
    count = operator.index(count)
    t0, dt = float(t0), float(dt)
    if count < 0:
        raise ValueError(f"count must be >= 0, not {count}")
    if not math.isfinite(t0):
        raise ValueError(f"t0 must be finite, not {t0!r}")
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and > 0, not {dt!r}")
    times = t0 + np.arange(count, dtype=np.float64) * dt
    out = signal(times).reshape(count, 3 * len(signal.inputs))
    return np.ascontiguousarray(out, dtype=np.float64)


def from_function(inputs: Sequence[str], f: Callable[[float], Sequence[float]]) -> ReferenceSignal:
    """A signal whose ``r(t)`` is ``f(t)``, for tests and scripts.

    Parameters
    ----------
    inputs : sequence of str
        The input names, in the order of ``r``.
    f : callable
        ``f(t)``, ``t`` a float, returns the ``3 * len(inputs)`` entries of
        ``r`` (per input its value, first and second derivative). It is
        called once per time.

    Returns
    -------
    ReferenceSignal
        ``t_start = -inf``, ``t_end = inf``; every ``source`` entry is
        ``"function"``. A call raises ValueError if ``f`` returns the wrong
        number of entries or a non-finite one.
    """
    names = _check_inputs(inputs)
    width = 3 * len(names)

    def evaluate(times: np.ndarray) -> np.ndarray:
        out = np.empty((times.size, width))
        for k, tk in enumerate(times.tolist()):
            row = np.asarray(f(tk), dtype=np.float64)
            if row.shape != (width,):
                raise ValueError(f"f({tk!r}) returned shape {row.shape}, expected ({width},) "
                                 f"for the inputs {', '.join(names)}")
            if not np.isfinite(row).all():
                raise ValueError(f"f({tk!r}) returned a non-finite value: {row.tolist()}")
            out[k] = row
        return out

    return ReferenceSignal(names, -math.inf, math.inf,
                           {name: (FUNCTION,) * 3 for name in names}, evaluate)


# --------------------------------------------------------------------------- helpers


def _check_inputs(inputs: Sequence[str]) -> tuple[str, ...]:
    if isinstance(inputs, str) or not all(isinstance(n, str) for n in inputs):
        raise ValueError(f"inputs must be a sequence of names, not {inputs!r}")
    names = tuple(inputs)
    if not names:
        raise ValueError("inputs must name at least one input")
    for k, name in enumerate(names):
        if not name or name != name.strip():
            raise ValueError(f"input name {name!r} is empty or has surrounding blanks")
        if name == TIME:
            raise ValueError(f"input name {name!r} is the time column")
        if name in names[:k]:
            raise ValueError(f"input {name!r} is given twice")
    for name in names:
        for other in names:
            if other in (name + DOT, name + DDOT):
                raise ValueError(f"inputs {name!r} and {other!r} clash: {other!r} is also "
                                 f"the column of a derivative of {name!r}")
    return names


def _used(column: str, names: tuple[str, ...]) -> bool:
    return column == TIME or any(column in (n, n + DOT, n + DDOT) for n in names)


def _case_hint(name: str, header: list[str]) -> str:
    near = [c for c in header if c != name and c.lower() == name.lower()]
    return f"; the header has {near[0]!r} and names are case-sensitive" if near else ""


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _read(path, shown: str) -> tuple[list[str], list[tuple[int, list[str]]]]:
    """Header cells and ``(line number, cells)`` of the data rows."""
    try:
        with open(path, encoding="utf-8-sig", newline="") as fh:
            text = fh.read()
    except FileNotFoundError:
        raise ReferenceError(f"{shown}: no such file") from None
    except IsADirectoryError:
        raise ReferenceError(f"{shown}: is a directory, not a CSV file") from None
    except UnicodeDecodeError as exc:
        raise ReferenceError(f"{shown}: is not UTF-8 text (byte 0x{exc.object[exc.start]:02x} "
                             f"at offset {exc.start})") from None
    except OSError as exc:
        raise ReferenceError(f"{shown}: cannot be read ({exc.strerror or exc})") from None

    header, rows = None, []
    for lineno, line in enumerate(text.split("\n"), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        try:
            cells = [c.strip() for c in next(csv.reader([line]))]
        except csv.Error as exc:
            raise ReferenceError(f"{shown}: line {lineno} is not CSV ({exc})") from None
        if header is None:
            header = cells
            if all(_is_number(c) for c in cells):
                raise ReferenceError(f"{shown}: has no header row (its first row, line {lineno}, "
                                     f"holds numbers, not column names)")
        else:
            rows.append((lineno, cells))
    if header is None:
        raise ReferenceError(f"{shown}: has no header row (the file is empty or all comments)")
    return header, rows


def _parse(shown: str, rows, columns: list[str], positions: list[int],
           width: int) -> dict[str, np.ndarray]:
    data = np.empty((len(rows), len(columns)))
    for r, (row, cells) in enumerate(rows):  # row: the line number in the file
        if len(cells) > width and any(cells[width:]):
            raise ReferenceError(f"{shown}: line {row} has {len(cells)} cells but the header "
                                 f"names {width} columns", line=row)
        for j, (column, pos) in enumerate(zip(columns, positions)):
            if pos >= len(cells):
                raise ReferenceError(f"{shown}: column {column!r} has no cell at line {row} "
                                     f"(the row has {len(cells)} cells, the header {width})",
                                     column=column, line=row)
            cell = cells[pos]
            if not cell:
                raise ReferenceError(f"{shown}: column {column!r} has an empty cell at line {row}",
                                     column=column, line=row)
            try:
                value = float(cell)
            except ValueError:
                raise ReferenceError(f"{shown}: column {column!r} has a value that is not a "
                                     f"number at line {row} ({cell!r})",
                                     column=column, line=row) from None
            if not math.isfinite(value):
                raise ReferenceError(f"{shown}: column {column!r} has a non-finite value at "
                                     f"line {row} ({cell})", column=column, line=row)
            data[r, j] = value
    return {column: data[:, j].copy() for j, column in enumerate(columns)}
