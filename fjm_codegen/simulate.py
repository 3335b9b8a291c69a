"""Closed-loop simulation of the full flexible-joint arm, eqs (3)-(4).

The plant is always the full 4n-state model (:func:`fjm_codegen.plant.plant_rhs`,
or an independent NumPy version for the NumPy backend), never the reduced
slow/fast models that live inside the controller.

Two modes:

- **continuous** (``rate=None``): the controller is evaluated inside the
  right-hand side. The fast loop of the U-K law has poles near -1e3 and -1e4
  rad/s while the slow motion takes seconds, so the closed loop is stiff;
  it is integrated by SciPy's LSODA (automatic stiff/non-stiff switching,
  finite-difference Jacobian) with ``rtol=1e-8``, ``atol=1e-10`` by default.
- **sampled data** (``rate=HZ``): the controller runs at ``t_k = k / rate``
  and its torque is held (zero-order hold). Between samples the plant runs
  open loop, which is not stiff (its fastest modes are the joint oscillations
  near 300 rad/s for the paper's arm), so a fixed-step classical RK4 with
  ``substeps`` steps per sample is accurate: the step is at most
  :data:`MAX_SUBSTEP` s, i.e. ``omega h <= 0.015`` for the paper's arm, where
  the RK4 phase error per step is below 1e-11.

With ``backend="c"`` the controller is compiled C: the generated controller
source (or a PID printed from SX) is compiled together with the plant printed
by :func:`fjm_codegen.emit.print_body` into one shared library that runs the
whole sampled-data loop in C and returns the trajectory. In continuous mode
SciPy drives the compiled closed-loop right-hand side.
``backend="numpy"`` uses :class:`fjm_codegen.reference.ReferenceController`
(or :class:`fjm_codegen.pid.NumpyPid`) and an independent NumPy plant (Newton-Euler
dynamics), integrated by SciPy: ``solve_ivp`` over the whole horizon in
continuous mode, over each sample interval (DOP853, ``rtol=1e-10``) in
sampled-data mode. It is slow and exists to check the compiled path.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import itertools
import math
import os
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp

from . import reference
from .config import Config, ConfigError, Gains, Task
from .emit import EmittedController, emit_controller, print_body, template_environment
from .harness import STRICT_CFLAGS, CompileError, compiler
from .law import build_law
from .model import ArmModel, derive
from .pid import FEEDBACKS, NumpyPid, PidGains, check_task, n_outputs, pid_function
from .plant import plant_rhs

#: Largest RK4 step between samples, s (see the module docstring).
MAX_SUBSTEP = 5e-5
#: A link or motor rate beyond this (rad/s, about 10,000 rpm) counts as divergence.
#: Angles are not bounded: an end-effector task around the base winds them up.
DIVERGENCE_BOUND = 1e3
#: Default tolerances of the continuous mode.
RTOL, ATOL = 1e-8, 1e-10
#: Output step of the continuous mode when none is given, s.
CONTINUOUS_OUTPUT_STEP = 1e-3

BACKENDS = ("c", "numpy")
CONTROLLERS = ("uk", "pid")
_counter = itertools.count()
_cache: dict[str, "CompiledLoop"] = {}


# ---------------------------------------------------------------- result


@dataclass
class SimulationResult:
    """A closed-loop trajectory (rows are time samples).

    Attributes
    ----------
    t : ndarray (N,)
        Time, s.
    x : ndarray (N, 4n)
        Plant state ``[q_link, dq_link, q_motor, dq_motor]`` (rad, rad/s).
    u : ndarray (N, n)
        Motor torques applied from ``t`` on, N m (held until the next sample in
        sampled-data mode).
    error : ndarray (N,)
        Task error norm: ``||q_link - q_d||`` (rad) for ``joint_angle``,
        ``||q_link' - q_d'||`` (rad/s) for ``joint_velocity``, ``||p - p_d||``
        (m) for ``end_effector``, ``||A q' - c||`` for ``raw``.
    task_error : ndarray (N, m)
        The components of the error (``ex, ey`` in m for an end-effector task).
    status : ndarray (N,) of int
        Controller status at each row (0 = ok; see the C API).
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    error: np.ndarray
    task_error: np.ndarray
    status: np.ndarray
    task: str
    task_kind: str
    controller: str
    backend: str
    rate: float | None
    horizon: float
    torque_limit: float
    substeps: int = 0
    diverged: bool = False
    diverged_at: float | None = None
    wall_time: float = 0.0
    info: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        """Number of links."""
        return self.u.shape[1]

    @property
    def mode(self) -> str:
        return "continuous" if self.rate is None else "sampled"

    @property
    def q_link(self) -> np.ndarray:
        return self.x[:, :self.n]

    @property
    def dq_link(self) -> np.ndarray:
        return self.x[:, self.n:2 * self.n]

    @property
    def q_motor(self) -> np.ndarray:
        return self.x[:, 2 * self.n:3 * self.n]

    @property
    def dq_motor(self) -> np.ndarray:
        return self.x[:, 3 * self.n:]

    @property
    def ex(self) -> np.ndarray | None:
        """x error of the end effector, m (``None`` for other tasks)."""
        return self.task_error[:, 0] if self.task_kind == "end_effector" else None

    @property
    def ey(self) -> np.ndarray | None:
        """y error of the end effector, m (``None`` for other tasks)."""
        return self.task_error[:, 1] if self.task_kind == "end_effector" else None

    @property
    def label(self) -> str:
        rate = "continuous" if self.rate is None else f"{self.rate / 1000:g} kHz"
        return f"{self.controller} ({rate})"

    def columns(self) -> list[str]:
        """CSV column names (see :meth:`to_csv`)."""
        n = self.n
        cols = ["t"]
        for group in ("q_link", "dq_link", "q_motor", "dq_motor"):
            cols += [f"{group}_{i + 1}" for i in range(n)]
        cols += [f"u_{i + 1}" for i in range(n)] + ["error"]
        if self.task_kind == "end_effector":
            cols += ["ex", "ey"]
        return cols

    def table(self) -> np.ndarray:
        """The rows of the CSV as one array, in the order of :meth:`columns`."""
        parts = [self.t[:, None], self.x, self.u, self.error[:, None]]
        if self.task_kind == "end_effector":
            parts.append(self.task_error[:, :2])
        return np.hstack(parts)

    def to_csv(self, path: str | Path) -> Path:
        """Write the trajectory as CSV.

        Columns: ``t`` (s); ``q_link_i``, ``dq_link_i``, ``q_motor_i``,
        ``dq_motor_i`` (rad, rad/s) and ``u_i`` (N m) for links ``i = 1..n``;
        ``error`` (the task error norm, see :attr:`error`); for end-effector
        tasks also ``ex``, ``ey`` (``p - p_d``, m).
        """
        path = Path(path)
        # %.17g reads back to the same double
        np.savetxt(path, self.table(), fmt="%.17g", delimiter=",", header=",".join(self.columns()), comments="")
        return path

    def plot(self, path: str | Path | None = None):
        """A figure with the task error, the link angles or rates and the torques.

        Returns the matplotlib Figure; with ``path`` also writes it as PNG.
        """
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True, layout="constrained")
        unit = {"joint_angle": "rad", "joint_velocity": "rad/s", "end_effector": "m"}.get(self.task_kind, "")
        axes[0].semilogy(self.t, np.maximum(self.error, 1e-16), label="||error||")
        axes[0].set_ylabel(f"task error norm ({unit})" if unit else "constraint violation")
        if self.task_kind == "joint_velocity":
            values, name, unit2 = self.dq_link, "dq_link", "rad/s"
        else:
            values, name, unit2 = self.q_link, "q_link", "rad"
        for i in range(self.n):
            axes[1].plot(self.t, values[:, i], label=f"{name}_{i + 1}")
        axes[1].set_ylabel(f"{name} ({unit2})")
        for i in range(self.n):
            axes[2].plot(self.t, self.u[:, i], label=f"u_{i + 1}")
        axes[2].axhline(self.torque_limit, color="0.6", lw=0.8, ls="--", label="torque limit")
        axes[2].axhline(-self.torque_limit, color="0.6", lw=0.8, ls="--")
        axes[2].set_ylabel("motor torque (N m)")
        axes[2].set_xlabel("time t (s)")
        for ax in axes:
            ax.grid(True, alpha=0.3)
            ax.legend(loc="best", fontsize=8)
        title = f"task {self.task}: {self.label}"
        if self.diverged:
            title += f", diverged at t = {self.diverged_at:.3g} s"
        fig.suptitle(title)
        if path is not None:
            fig.savefig(path, dpi=110)
            plt.close(fig)
        return fig


# ---------------------------------------------------------------- task error


def task_error_function(model: ArmModel, task: Task) -> ca.Function:
    """``(t, x) -> (error, components)``, the task error measured on the link side."""
    from .constraints import servo_constraint
    from .expressions import to_casadi

    n = model.n
    t = ca.SX.sym("t")
    x = ca.SX.sym("x", 4 * n)
    q, dq = x[:n], x[n:2 * n]
    names = {"t": t}
    if task.kind == "joint_angle":
        e = q - ca.vertcat(*[to_casadi(v.sym, names) for v in task.q_d])
    elif task.kind == "joint_velocity":
        e = dq - ca.vertcat(*[to_casadi(v.sym, names) for v in task.dq_d])
    elif task.kind == "end_effector":
        e = model.end_effector(q) - ca.vertcat(to_casadi(task.x_d.sym, names), to_casadi(task.y_d.sym, names))
    else:  # raw: the constraint violation A q' - c, built on this function's symbols
        t_raw = ca.SX.sym("t_raw")
        phi = servo_constraint(task, model, t_raw, 0.0).phi
        e = ca.substitute([phi], [ca.vertcat(t_raw, model.q, model.dq)], [ca.vertcat(t, q, dq)])[0]
    e = ca.densify(e)
    return ca.Function("task_error", [t, x], [ca.norm_2(e), e], ["t", "x"], ["error", "e"])


def numpy_task_error(arm, task: Task, t, x) -> tuple[np.ndarray, np.ndarray]:
    """The task error in NumPy (independent of :func:`task_error_function`): ``(norm (N,), components (N, m))``."""
    n = arm.n
    ref = reference.ReferenceTask(arm, task)
    comps = []
    for tk, xk in zip(np.asarray(t, dtype=float), np.asarray(x, dtype=float)):
        q, dq = xk[:n], xk[n:2 * n]
        if task.kind == "raw":
            comps.append(ref.evaluate(tk, q, dq, task.slow.k)[2])
            continue
        r = ref._ref_at(tk)[0]
        if task.kind == "joint_angle":
            comps.append(q - r)
        elif task.kind == "joint_velocity":
            comps.append(dq - r)
        else:
            comps.append(reference.end_effector(arm, q) - r)
    m = len(task.c) if task.kind == "raw" else n_outputs(task, n)
    comps = np.array(comps, dtype=float).reshape(len(comps), m)
    return np.linalg.norm(comps, axis=1), comps


@functools.lru_cache(maxsize=16)
def _derive_cached(arm) -> ArmModel:
    return derive(arm)


@functools.lru_cache(maxsize=64)
def _task_error_cached(arm, task: Task) -> ca.Function:
    return task_error_function(_derive_cached(arm), task)


@functools.lru_cache(maxsize=64)
def _emit_cached(arm, task: Task, pinv, source: str) -> EmittedController:
    return emit_controller(build_law(_derive_cached(arm), task, pinv), "double", source)


# ---------------------------------------------------------------- compiled closed loop


def _as_emitted(controller) -> tuple[Path | None, EmittedController | None]:
    if isinstance(controller, EmittedController):
        return None, controller
    return Path(controller), None


class CompiledLoop:
    """The closed loop (plant + controller) compiled into a private shared library.

    Parameters
    ----------
    model : ArmModel
        The arm (its plant is printed into the library).
    source : path or EmittedController, optional
        A generated controller: a directory with ``fjm_<task>.h`` and ``.c``
        (any ``real``), or an in-memory :class:`EmittedController`.
    pid : casadi.Function, optional
        Instead of ``source``: a PID ``(t, x, xi) -> (u, e)`` (see
        :func:`fjm_codegen.pid.pid_function`), printed into the library.
    label : str
        Name of the controller, for messages.
    task_error : casadi.Function, optional
        ``(t, x) -> (error, components)`` (see :func:`task_error_function`),
        printed into the library for :meth:`errors`; default: a zero error.
    cflags : tuple of str
        Extra compiler flags.
    """

    def __init__(self, model: ArmModel, source=None, pid: ca.Function | None = None, label: str = "",
                 task_error: ca.Function | None = None, cflags: tuple[str, ...] = ("-O2",)):
        if (source is None) == (pid is None):
            raise ValueError("give exactly one of source and pid")
        n = model.n
        self.n, self.nx = n, 4 * n
        self._tmp = tempfile.TemporaryDirectory(prefix="fjm-sim-")
        build = Path(self._tmp.name)
        plant_f = plant_rhs(model)
        plant_body, plant_work = print_body(plant_f, ["x", "u"], ["dx"], "double")
        if task_error is None:
            t_sym, x_sym = ca.SX.sym("t"), ca.SX.sym("x", self.nx)
            task_error = ca.Function("task_error", [t_sym, x_sym], [ca.SX(1, 1), ca.SX.zeros(1)])
        err_body, err_work = print_body(task_error, ["t", "x"], ["error", "e"], "double")
        self.n_err = task_error.nnz_out(1)
        ctx = dict(task="", label=label or "given", n=n, nx=self.nx, plant_body=plant_body,
                   plant_work=plant_work, plant_ops=plant_f.n_instructions(), include=None,
                   control_call=None, real="double", ctrl_body=[], ctrl_work=1, err_body=err_body,
                   err_work=max(1, err_work), n_err=self.n_err, err_ops=task_error.n_instructions())
        sources = []
        if source is not None:
            directory, emitted = _as_emitted(source)
            if emitted is not None:
                for rel, text in emitted.files.items():
                    p = build / rel
                    p.parent.mkdir(parents=True, exist_ok=True)
                    p.write_text(text, encoding="utf-8")
                directory = build / emitted.task
            headers = sorted(directory.glob("fjm_*.h"))
            if len(headers) != 1:
                raise FileNotFoundError(f"expected one fjm_*.h in {directory}")
            from .harness import controller_meta

            name, n_links, _, real = controller_meta(headers[0].read_text(encoding="utf-8"))
            if n_links != n:
                raise ValueError(f"controller {name} is for {n_links} links, the arm has {n}")
            self.real = real
            ctx.update(task=name, include=f"fjm_{name}.c", control_call=f"fjm_{name}_control", real=real)
            self.ni = 0
            include_dir = directory
        else:
            ctrl_body, ctrl_work = print_body(pid, ["t", "x", "xi"], ["u", "dxi"], "double")
            self.real = "double"
            self.ni = pid.nnz_in(2)
            ctx.update(task=label, ctrl_body=ctrl_body, ctrl_work=ctrl_work)
            include_dir = build
        self.ny = self.nx + self.ni
        ctx.update(ni=self.ni, ny=self.ny)
        text = template_environment().get_template("sim_closed_loop.c.j2").render(**ctx)
        src = build / "fjm_sim.c"
        src.write_text(text, encoding="utf-8")
        sources.append(src)
        self.library = build / f"libfjm_sim_{os.getpid()}_{next(_counter)}.so"
        cmd = [*compiler(), *STRICT_CFLAGS, *cflags, "-fPIC", "-shared", f"-I{include_dir}",
               *map(str, sources), "-o", str(self.library), "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise CompileError(f"{' '.join(cmd)}\n{proc.stderr}")
        lib = ctypes.CDLL(str(self.library))
        dp, ip = ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_int)
        self._rhs = lib.fjm_sim_rhs
        self._rhs.argtypes = [ctypes.c_double, dp, dp, dp]
        self._rhs.restype = ctypes.c_int
        self._outputs = lib.fjm_sim_outputs
        self._outputs.argtypes = [ctypes.c_long, dp, dp, dp, ip]
        self._outputs.restype = ctypes.c_int
        self._errors = lib.fjm_sim_errors
        self._errors.argtypes = [ctypes.c_long, dp, dp, dp, dp]
        self._errors.restype = ctypes.c_int
        self._sampled = lib.fjm_sim_sampled
        self._sampled.argtypes = [ctypes.c_long, ctypes.c_double, ctypes.c_int, ctypes.c_long, ctypes.c_double,
                                  dp, dp, dp, dp, ip, ip]
        self._sampled.restype = ctypes.c_long
        self._lib = lib
        self.source_text = text

    def rhs(self, t: float, y) -> tuple[np.ndarray, np.ndarray, int]:
        """Closed-loop derivative: ``(dy, u, status)`` at ``(t, y)``, ``y = [x, xi]``."""
        y = np.ascontiguousarray(y, dtype=float)
        dy, u = np.empty(self.ny), np.empty(self.n)
        dp = ctypes.POINTER(ctypes.c_double)
        status = self._rhs(t, y.ctypes.data_as(dp), dy.ctypes.data_as(dp), u.ctypes.data_as(dp))
        return dy, u, status

    def rhs_callable(self):
        """A fast ``f(t, y) -> dy`` for SciPy (buffers reused, no u returned)."""
        dp = ctypes.POINTER(ctypes.c_double)
        u = np.empty(self.n)
        u_ptr = u.ctypes.data_as(dp)
        fn = self._rhs

        def f(t, y):
            y = np.ascontiguousarray(y, dtype=float)
            dy = np.empty(self.ny)
            fn(t, y.ctypes.data_as(dp), dy.ctypes.data_as(dp), u_ptr)
            return dy
        return f

    def outputs(self, t, y) -> tuple[np.ndarray, np.ndarray]:
        """Controller torques at many rows: ``(u (N, n), status (N,))``."""
        t = np.ascontiguousarray(t, dtype=float)
        y = np.ascontiguousarray(y, dtype=float).reshape(len(t), self.ny)
        u = np.zeros((len(t), self.n))
        status = np.zeros(len(t), dtype=np.intc)
        dp, ip = ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_int)
        self._outputs(len(t), t.ctypes.data_as(dp), y.ctypes.data_as(dp), u.ctypes.data_as(dp),
                      status.ctypes.data_as(ip))
        return u, status

    def errors(self, t, y) -> tuple[np.ndarray, np.ndarray]:
        """Task error at many rows: ``(error (N,), components (N, m))``."""
        t = np.ascontiguousarray(t, dtype=float)
        y = np.ascontiguousarray(y, dtype=float).reshape(len(t), self.ny)
        err, comps = np.zeros(len(t)), np.zeros((len(t), self.n_err))
        dp = ctypes.POINTER(ctypes.c_double)
        self._errors(len(t), t.ctypes.data_as(dp), y.ctypes.data_as(dp), err.ctypes.data_as(dp),
                     comps.ctypes.data_as(dp))
        return err, comps

    def sampled(self, y0, samples: int, h: float, substeps: int, stride: int = 1,
                bound: float = DIVERGENCE_BOUND):
        """Run the sampled-data loop in C: ``(t, y, u, status, diverged)``."""
        rows = samples // stride + 1
        y0 = np.ascontiguousarray(y0, dtype=float)
        t = np.empty(rows)
        y = np.empty((rows, self.ny))
        u = np.empty((rows, self.n))
        status = np.empty(rows, dtype=np.intc)
        diverged = ctypes.c_int(0)
        dp, ip = ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_int)
        got = self._sampled(samples, h, substeps, stride, bound, y0.ctypes.data_as(dp), t.ctypes.data_as(dp),
                            y.ctypes.data_as(dp), u.ctypes.data_as(dp), status.ctypes.data_as(ip),
                            ctypes.byref(diverged))
        return t[:got], y[:got], u[:got], status[:got], bool(diverged.value)


def _compiled(key_text: str, make) -> CompiledLoop:
    """Reuse a compiled loop for identical inputs (sweeps simulate one build many times)."""
    key = hashlib.sha256(key_text.encode()).hexdigest()
    loop = _cache.get(key)
    if loop is None:
        loop = make()
        if len(_cache) > 64:
            _cache.pop(next(iter(_cache)))
        _cache[key] = loop
    return loop


# ---------------------------------------------------------------- NumPy closed loop


def numpy_plant(arm, x, u) -> np.ndarray:
    """The full plant in NumPy: Newton-Euler ``D``, ``C q' + G`` from :mod:`fjm_codegen.reference`."""
    n = arm.n
    q, dq, qm, dqm = x[:n], x[n:2 * n], x[2 * n:3 * n], x[3 * n:4 * n]
    spring = np.asarray(arm.stiffness) * (qm - q)
    ddq = np.linalg.solve(reference.mass_matrix(arm, q), spring - reference.bias(arm, q, dq))
    ddqm = (np.asarray(u) - spring) / np.asarray(arm.motor_inertia)
    return np.concatenate([dq, ddq, dqm, ddqm])


# ---------------------------------------------------------------- the API


def _gains_for_uk(gains) -> tuple[Gains, Gains] | None:
    if gains is None:
        return None
    if isinstance(gains, (tuple, list)) and len(gains) == 2 and all(isinstance(g, Gains) for g in gains):
        return tuple(gains)
    values = np.asarray(gains, dtype=float).reshape(-1)
    if values.size != 4:
        raise ValueError("U-K gains are (Gains slow, Gains fast) or [k_slow, C1_slow, k_fast, C1_fast]")
    return Gains(values[0], values[1]), Gains(values[2], values[3])


def _check_args(horizon, rate, substeps, output_dt):
    if not (isinstance(horizon, (int, float)) and math.isfinite(horizon) and horizon > 0):
        raise ValueError(f"horizon must be a positive number of seconds, got {horizon!r}")
    if rate is not None and not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"rate must be a positive number of Hz, got {rate!r}")
    if substeps is not None and (int(substeps) != substeps or substeps < 1):
        raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
    if output_dt is not None and not (math.isfinite(output_dt) and output_dt > 0):
        raise ValueError(f"output_dt must be positive, got {output_dt!r}")


def simulate(config: Config, task: str, controller="uk", rate: float | None = None, horizon: float = 10.0, *,
             backend: str = "c", gains=None, pid_feedback: str = "motor", x0=None, substeps: int | None = None,
             output_dt: float | None = None, rtol: float = RTOL, atol: float = ATOL,
             method: str = "LSODA", progress: bool = False) -> SimulationResult:
    """Simulate the full flexible-joint arm of ``config`` in closed loop.

    Parameters
    ----------
    config : Config
        Arm, tasks and pseudo-inverse options.
    task : str
        Name of a task of ``config``.
    controller : {"uk", "pid"}, path or EmittedController
        ``"uk"``: the U-K law of the task, emitted as C (double) and compiled;
        ``"pid"``: the section 4.1 PID baseline. A directory holding a
        generated ``fjm_<task>.h``/``.c`` pair (for instance a ``--real float``
        build) or an :class:`~fjm_codegen.emit.EmittedController` puts that
        exact code in the loop (``backend="c"`` only).
    rate : float, optional
        Control rate in Hz for sampled-data mode (ZOH); ``None`` for continuous.
    horizon : float
        Simulated time, s (from ``t = 0``).
    backend : {"c", "numpy"}
        Compiled closed loop, or the NumPy reference with a NumPy plant.
    gains : optional
        For ``"uk"``: ``(Gains slow, Gains fast)`` or ``[k_slow, C1_slow,
        k_fast, C1_fast]`` instead of the configured gains. For ``"pid"``: a
        :class:`~fjm_codegen.pid.PidGains` (default: the paper's).
    pid_feedback : {"motor", "link"}
        Which angles the PID feeds back (see :mod:`fjm_codegen.pid`).
    x0 : array_like, optional
        Initial plant state (default zero, as in the paper).
    substeps : int, optional
        RK4 steps per sample (default: enough for a step <= :data:`MAX_SUBSTEP`).
    output_dt : float, optional
        Output spacing, s. Default: every sample (sampled data) or
        :data:`CONTINUOUS_OUTPUT_STEP` (continuous). In sampled-data mode it is
        rounded to a whole number of samples.
    rtol, atol : float
        Tolerances of the continuous mode (and of the NumPy sampled mode).
    method : str
        SciPy integrator of the continuous mode (``"LSODA"``, ``"Radau"``, ``"BDF"``).
    progress : bool
        Show a progress bar (NumPy backend only; the C loop is one call).

    Returns
    -------
    SimulationResult
    """
    _check_args(horizon, rate, substeps, output_dt)
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if pid_feedback not in FEEDBACKS:
        raise ValueError(f"pid_feedback must be one of {FEEDBACKS}, got {pid_feedback!r}")
    task_obj = config.task(task)
    model = _derive_cached(config.arm)
    n = config.arm.n
    x0 = np.zeros(4 * n) if x0 is None else np.asarray(x0, dtype=float).reshape(-1)
    if x0.shape != (4 * n,):
        raise ValueError(f"x0 must have {4 * n} entries")

    is_pid = isinstance(controller, str) and controller == "pid"
    is_uk = isinstance(controller, str) and controller == "uk"
    if isinstance(controller, str) and not (is_pid or is_uk) and not Path(controller).is_dir():
        raise ValueError(f"controller must be 'uk', 'pid', a directory or an EmittedController, got {controller!r}")
    if not (is_pid or is_uk) and backend != "c":
        raise ValueError("a given controller build runs with backend='c' only")
    label = "uk" if is_uk else (f"pid-{pid_feedback}" if is_pid else "uk-build")
    ni = 0
    if is_pid:
        if gains is not None and not isinstance(gains, PidGains):
            raise ValueError("PID gains must be a fjm_codegen.pid.PidGains")
        check_task(task_obj)
        ni = n_outputs(task_obj, n)
        q0 = x0[:n] if pid_feedback == "link" else x0[2 * n:3 * n]
    if is_uk:
        g = _gains_for_uk(gains)
        if g is not None:
            task_obj = config.with_gains(task, *g).task(task)
    if not (is_pid or is_uk):
        if isinstance(controller, EmittedController):
            label = f"uk-{'float' if 'float t' in next(iter(controller.files.values())) else 'build'}"
        else:
            header = next(iter(sorted(Path(controller).glob("fjm_*.h"))), None)
            if header is not None and "float t" in header.read_text(encoding="utf-8"):
                label = "uk-float"

    y0 = np.concatenate([x0, np.zeros(ni)])
    start = time.perf_counter()
    info: dict = {}
    if backend == "c":
        err_f = _task_error_cached(config.arm, task_obj)
        if is_pid:
            f_pid = pid_function(model, task_obj, gains, pid_feedback, q0)
            key = repr((config.arm, "pid", f_pid.serialize(), err_f.serialize()))
            loop = _compiled(key, lambda: CompiledLoop(model, pid=f_pid, label=label, task_error=err_f))
        else:
            emitted = _emit_cached(config.arm, task_obj, config.pinv, config.source) if is_uk else controller
            if isinstance(emitted, EmittedController):
                files = emitted.files
            else:
                files = {p.name: p.read_text(encoding="utf-8") for p in sorted(Path(emitted).glob("fjm_*.[ch]"))}
            key = repr((config.arm, "source", files, err_f.serialize()))
            loop = _compiled(key, lambda: CompiledLoop(model, source=emitted, label=label, task_error=err_f))
        info["compile_time"] = time.perf_counter() - start
        if rate is None:
            t, y, nfev, diverged_at = _continuous(loop.rhs_callable(), y0, n, horizon, output_dt, rtol, atol, method)
            u, status = loop.outputs(t, y)
            info["nfev"] = nfev
        else:
            h = 1.0 / rate
            samples = int(math.floor(horizon * rate + 1e-9))
            substeps = substeps or max(1, math.ceil(h / MAX_SUBSTEP - 1e-9))
            stride = 1 if output_dt is None else max(1, int(round(output_dt * rate)))
            t, y, u, status, diverged = loop.sampled(y0, samples, h, substeps, stride)
            diverged_at = float(t[-1] + h) if diverged else None
    else:
        ctrl = _numpy_controller(config, task_obj, is_pid, gains, pid_feedback, q0 if is_pid else None)
        if rate is None:
            from tqdm import tqdm

            bar = tqdm(total=round(horizon, 6), disable=not progress, desc="numpy continuous",
                       bar_format="{desc}: {percentage:3.0f}%|{bar}| t = {n:.3f}/{total:.3g} s [{elapsed}<{remaining}]")

            def rhs(tt, yy):
                if tt > bar.n:
                    bar.update(round(tt - bar.n, 6))
                uu, dxi = ctrl(tt, yy)
                return np.concatenate([numpy_plant(config.arm, yy[:4 * n], uu), dxi])
            try:
                t, y, nfev, diverged_at = _continuous(rhs, y0, n, horizon, output_dt, rtol, atol, method)
            finally:
                bar.close()
            u = np.array([ctrl(tt, yy)[0] for tt, yy in zip(t, y)]).reshape(len(t), n)
            status = np.zeros(len(t), dtype=np.intc)
            info["nfev"] = nfev
        else:
            t, y, u, diverged = _numpy_sampled(config, ctrl, y0, horizon, rate, output_dt, progress)
            diverged_at = float(t[-1] + 1.0 / rate) if diverged else None
            status = np.zeros(len(t), dtype=np.intc)
    x = y[:, :4 * n]
    if backend == "c":
        error, comps = loop.errors(t, y)
    else:
        error, comps = numpy_task_error(config.arm, task_obj, t, x)
    wall = time.perf_counter() - start - info.get("compile_time", 0.0)
    if is_pid:
        info["xi"] = y[:, 4 * n:]
    return SimulationResult(
        t=t, x=x, u=u, error=error, task_error=comps, status=np.asarray(status), task=task,
        task_kind=task_obj.kind, controller=label, backend=backend, rate=rate, horizon=float(horizon),
        torque_limit=config.arm.torque_limit, substeps=(substeps or 0) if rate is not None else 0,
        diverged=diverged_at is not None, diverged_at=diverged_at, wall_time=wall, info=info)


def _continuous(fun, y0, n4, horizon, output_dt, rtol, atol, method):
    dt = output_dt or CONTINUOUS_OUTPUT_STEP
    t_eval = np.linspace(0.0, horizon, int(round(horizon / dt)) + 1)

    def blow_up(t, y):
        rates = np.concatenate([y[n4:2 * n4], y[3 * n4:4 * n4]])
        return DIVERGENCE_BOUND - np.max(np.abs(rates))
    blow_up.terminal = True
    sol = solve_ivp(fun, (0.0, horizon), y0, method=method, t_eval=t_eval, rtol=rtol, atol=atol, events=blow_up)
    y = sol.y.T
    ok = np.all(np.isfinite(y), axis=1)
    diverged_at = None
    if sol.status == 1 and len(sol.t_events[0]):
        diverged_at = float(sol.t_events[0][0])
    elif sol.status == -1 or not ok.all():  # the integrator gave up: the state ran away
        diverged_at = float(sol.t[ok][-1]) if ok.any() else 0.0
    return sol.t[ok], y[ok], sol.nfev, diverged_at


def _numpy_controller(config, task_obj, is_pid, gains, feedback, q0):
    n = config.arm.n
    if is_pid:
        pid = NumpyPid(config.arm, task_obj, gains if isinstance(gains, PidGains) else None, feedback, q0)

        def ctrl(t, y):
            return pid(t, y[:4 * n], y[4 * n:])
    else:
        ref = reference.ReferenceController(config.arm, task_obj, config.pinv)

        def ctrl(t, y):
            return ref(t, y[:4 * n]), np.zeros(0)
    return ctrl


def _numpy_sampled(config, ctrl, y0, horizon, rate, output_dt, progress):
    from tqdm import tqdm

    n = config.arm.n
    h = 1.0 / rate
    samples = int(math.floor(horizon * rate + 1e-9))
    stride = 1 if output_dt is None else max(1, int(round(output_dt * rate)))
    y = y0.copy()
    ts, ys, us = [], [], []
    diverged = False
    for k in tqdm(range(samples + 1), disable=not progress, desc="numpy sampled", unit="sample"):
        t = k * h
        u, dxi = ctrl(t, y)
        if k % stride == 0:
            ts.append(t), ys.append(y.copy()), us.append(np.asarray(u, dtype=float))
        if k == samples:
            break
        sol = solve_ivp(lambda tt, xx: numpy_plant(config.arm, xx, u), (t, t + h), y[:4 * n],
                        method="DOP853", rtol=1e-10, atol=1e-12)
        y = np.concatenate([sol.y[:, -1], y[4 * n:] + h * np.asarray(dxi)])
        if not np.all(np.abs(y[:4 * n]) <= DIVERGENCE_BOUND):
            diverged = True
            break
    return np.array(ts), np.array(ys).reshape(len(ts), -1), np.array(us).reshape(len(ts), n), diverged


__all__ = ["simulate", "SimulationResult", "CompiledLoop", "task_error_function", "numpy_plant",
           "MAX_SUBSTEP", "RTOL", "ATOL", "ConfigError"]
