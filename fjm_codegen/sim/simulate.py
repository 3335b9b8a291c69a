"""Closed-loop simulation of the full flexible-joint arm, eqs (3)-(4).

The plant is always the full 4n-state model (:func:`fjm_codegen.model.plant.plant_rhs`,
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
by :func:`fjm_codegen.codegen.emit.print_body` into one shared library that runs the
whole sampled-data loop in C and returns the trajectory. In continuous mode
SciPy drives the compiled closed-loop right-hand side.
``backend="numpy"`` uses :class:`fjm_codegen.check.reference.ReferenceController`
(or :class:`fjm_codegen.sim.pid.NumpyPid`) and an independent NumPy plant (Newton-Euler
dynamics), integrated by SciPy: ``solve_ivp`` over the whole horizon in
continuous mode, over each sample interval (DOP853, ``rtol=1e-10``) in
sampled-data mode. It is slow and exists to check the compiled path.

Run-time inputs and payloads (compiled loop only). A task with inputs
(``inputs = ["px", ...]``) follows a :class:`~fjm_codegen.sim.signals.ReferenceSignal`
(``reference=``): it is sampled into a table (every sample period for a
sampled run, every :data:`REFERENCE_STEP` s for a continuous one) that the loop
engine interpolates linearly, and the controller and the task error both read
it. ``payload=(M, C, I)`` puts a rigid body on the plant's last link (mass
``M`` in kg, centre ``C`` m from the last joint along the link, inertia ``I``
in kg m^2 about its centre), from the start or from ``payload_at`` s on (a
pick-up). A controller whose task declares ``runtime = ["payload"]`` is told
the payload through its ``p[]`` at the same instant, unless
``payload_told=False``; any other controller is never told.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp

from fjm_codegen.check import reference
from fjm_codegen.codegen.emit import EmittedController, emit_controller
from fjm_codegen.config.schema import Config, ConfigError, LoopModel, Task
from fjm_codegen.law.uk import build_law
from fjm_codegen.model.planar import ArmModel, derive
from fjm_codegen.progress import progress_enabled
from fjm_codegen.sim.loop import (
    DIVERGENCE_BOUND,
    MAX_SUBSTEP,
    Engine,
    Switch,
    default_windows,
    engine,
    pid_controller,
    task_error_function,
)
from fjm_codegen.sim.pid import NumpyPid, PidGains, check_task, n_outputs, pid_function
from fjm_codegen.sim.scenario import ATOL, RTOL, Scenario
from fjm_codegen.sim.verdict import classify, reachability, row_metrics, task_scale

#: Right-hand-side evaluations after which the continuous mode gives up: a loop that chatters between the
#: torque limits (a saturated PID on an unreachable path, say) makes LSODA take ever smaller steps.
MAX_CONTINUOUS_EVALUATIONS = 1_000_000


class IntegrationGaveUp(RuntimeError):
    """The continuous integrator stopped at ``t`` after ``evaluations`` right-hand sides (the loop chatters)."""

    def __init__(self, t: float, evaluations: int):
        super().__init__(f"the continuous integrator gave up at t = {t:.4g} s after {evaluations} evaluations: "
                         f"the closed loop chatters between the torque limits; run it sampled (--rate)")
        self.t, self.evaluations = t, evaluations


#: Output step of the continuous mode when none is given, s.
CONTINUOUS_OUTPUT_STEP = 1e-3

#: Spacing (s) of the reference table of a continuous run. Linear interpolation
#: between rows is off by at most ``dt^2 / 8 max |s''|`` (for the rate and
#: acceleration entries: the next derivatives), 1.25e-9 max |s''| at 1e-4 s.
REFERENCE_STEP = 1e-4
#: Most rows of a reference table; a longer run spaces its rows further (by whole sample periods).
MAX_REFERENCE_ROWS = 2_000_000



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
        Motor torques the controller commanded at ``t``, N m. In the ideal
        sampled loop they act from ``t`` until the next sample; through a loop
        model the drive applies them after its rate limit and torque quantum,
        ``delay`` samples later.
    error : ndarray (N,)
        Task error norm: ``||q_link - q_d||`` (rad) for ``joint_angle``,
        ``||q_link' - q_d'||`` (rad/s) for ``joint_velocity``, ``||p - p_d||``
        (m) for ``end_effector``, ``||A q' - c||`` for ``raw``.
    task_error : ndarray (N, m)
        The components of the error (``ex, ey`` in m for an end-effector task).
    status : ndarray (N,) of int
        Controller status at each row (0 = ok; see the C API).
    verdict : str
        ``ok``, ``saturated``, ``lost`` or ``diverged`` (rules in :mod:`fjm_codegen.sim.verdict`).
    metrics : dict
        The run's metrics (:data:`fjm_codegen.sim.loop.METRICS`).
    meas : ndarray (N, 2n) or None
        The angles the controller measured, ``[q_link, q_motor]`` (sampled runs).
    loop : LoopModel or None
        The loop model of the run, if one was given.
    reference : ndarray (N, 3 m) or None
        For a task with run-time inputs, ``r`` at each row's time (value, first
        and second derivative per input, as the task's ``reference_layout()``),
        evaluated from the signal given to :func:`simulate`.
    reference_names : tuple of str
        The slot names of ``reference`` (``px``, ``px_dot``, ``px_ddot``, ...).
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
    torque_limit: tuple[float, ...]
    substeps: int = 0
    diverged: bool = False
    diverged_at: float | None = None
    wall_time: float = 0.0
    info: dict = field(default_factory=dict)
    verdict: str = "ok"
    metrics: dict = field(default_factory=dict)
    meas: np.ndarray | None = None
    loop: LoopModel | None = None
    reach: object = None
    reference: np.ndarray | None = None
    reference_names: tuple[str, ...] = ()
    scenario: Scenario | None = None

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
        if self.loop is not None:
            return f"{self.controller} (loop {self.loop.name})"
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
            cols += ["ex", "ey", "ez"][:self.task_error.shape[1]]
        if self.loop is not None and self.meas is not None:
            cols += [f"meas_q_link_{i + 1}" for i in range(n)] + [f"meas_q_motor_{i + 1}" for i in range(n)]
        if self.reference is not None:
            cols += [f"r_{name}" for name in self.reference_names]
        return cols

    def table(self) -> np.ndarray:
        """The rows of the CSV as one array, in the order of :meth:`columns`."""
        parts = [self.t[:, None], self.x, self.u, self.error[:, None]]
        if self.task_kind == "end_effector":
            parts.append(self.task_error[:, :3])
        if self.loop is not None and self.meas is not None:
            parts.append(self.meas)
        if self.reference is not None:
            parts.append(self.reference)
        return np.hstack(parts)

    def to_csv(self, path: str | Path) -> Path:
        """Write the trajectory as CSV.

        Columns: ``t`` (s); ``q_link_i``, ``dq_link_i``, ``q_motor_i``,
        ``dq_motor_i`` (rad, rad/s) and ``u_i`` (N m) for links ``i = 1..n``;
        ``error`` (the task error norm, see :attr:`error`); for end-effector
        tasks also ``ex``, ``ey`` (``p - p_d``, m; and ``ez`` for a 3-D task on a URDF arm); for runs through a loop
        model also ``meas_q_link_i``, ``meas_q_motor_i`` (rad), the angles the
        controller measured at that sample; for a task with run-time inputs
        also ``r_<slot>`` for every slot of ``r`` (``r_px``, ``r_px_dot``,
        ``r_px_ddot``, ...; the input's unit, per s, per s^2), the reference at
        the row's time.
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
        for j, lim in enumerate(sorted(set(np.atleast_1d(self.torque_limit).tolist()))):
            axes[2].axhline(lim, color="0.6", lw=0.8, ls="--", label="torque limit" if j == 0 else None)
            axes[2].axhline(-lim, color="0.6", lw=0.8, ls="--")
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
            rows = len(task.position_d)  # the tip's position error (a tool axis is not part of it)
            comps.append(reference.end_effector(arm, q)[:rows] - r[:rows])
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
def _emit_loop_cached(arm, task: Task, pinv, source: str, loop: LoopModel,
                      tunable: bool = False) -> EmittedController:
    from fjm_codegen.law.estimator import design

    return emit_controller(build_law(_derive_cached(arm), task, pinv), "double", source,
                           estimator=design(arm, loop), tunable=tunable)


def _check_runtime_gains(sc: Scenario, task_obj: Task) -> None:
    """``runtime_gains`` is for the stateful U-K controller of a task without run-time inputs (the batch runs')."""
    if not sc.stateful:
        raise ValueError("runtime_gains: the stateful U-K controller through a loop model only")
    if task_obj.runtime or task_obj.inputs:
        raise ValueError(f"runtime_gains: task {task_obj.name} takes run-time parameters or inputs; its batch "
                         f"runs do not go through a loop model")


@functools.lru_cache(maxsize=64)
def _emit_cached(arm, task: Task, pinv, source: str) -> EmittedController:
    return emit_controller(build_law(_derive_cached(arm), task, pinv), "double", source)


# ---------------------------------------------------------------- NumPy closed loop


def numpy_plant(arm, x, u) -> np.ndarray:
    """The full plant in NumPy: Newton-Euler ``D``, ``C q' + G`` from :mod:`fjm_codegen.check.reference`,
    with the arm's motor friction and joint damping."""
    n = arm.n
    q, dq, qm, dqm = x[:n], x[n:2 * n], x[2 * n:3 * n], x[3 * n:4 * n]
    spring = np.asarray(arm.stiffness) * (qm - q) + reference.joint_damping(arm, dqm, dq)
    ddq = np.linalg.solve(reference.mass_matrix(arm, q), spring - reference.bias(arm, q, dq))
    ddqm = (np.asarray(u) - spring - reference.motor_friction(arm, dqm)) / np.asarray(arm.motor_inertia)
    return np.concatenate([dq, ddq, dqm, ddqm])


# ---------------------------------------------------------------- the API


def simulate(scenario: Scenario | Config, task: str | None = None, controller=None, **changes) -> SimulationResult:
    """Run a closed-loop :class:`~fjm_codegen.sim.scenario.Scenario` on the full flexible-joint arm.

    Parameters
    ----------
    scenario : Scenario or Config
        The run. A :class:`~fjm_codegen.config.schema.Config` with ``task`` (and
        optionally ``controller``) builds one by :meth:`Scenario.of
        <fjm_codegen.sim.scenario.Scenario.of>` from the flat keywords in
        ``changes``: ``rate``, ``horizon``, ``loop`` (a loop model or the name
        of one of ``config.loops``), ``stateless``, ``dropout``, ``plant``,
        ``theta``, ``payload``, ``payload_at``, ``payload_told``,
        ``reference``, ``gains``, ``pid_feedback``, ``x0``, ``backend``,
        ``substeps``, ``output_dt``, ``rtol``, ``atol``, ``method``,
        ``progress`` (each documented on its group in
        :mod:`fjm_codegen.sim.scenario`).
    task, controller : optional
        With a Config: the task's name, and ``"uk"`` (default), ``"pid"`` or a build.
    **changes
        Flat keywords applied to the scenario (:meth:`Scenario.replace <fjm_codegen.sim.scenario.Scenario.replace>`).

    Returns
    -------
    SimulationResult
        With the run's :attr:`~SimulationResult.verdict`.

    Examples
    --------
    >>> simulate(config, "ellipse", loop="fci", horizon=10.0)        # doctest: +SKIP
    >>> simulate(Scenario.of(config, "ellipse", rate=10_000))         # doctest: +SKIP
    """
    if isinstance(scenario, Scenario):
        if task is not None or controller is not None:
            raise TypeError("simulate(scenario) takes no task or controller: they are fields of the scenario")
        sc = scenario.replace(**changes) if changes else scenario
    else:
        if task is None:
            raise TypeError("simulate(config, task, ...) needs a task")
        sc = Scenario.of(scenario, task, "uk" if controller is None else controller, **changes)
    return run(sc)


@dataclass
class _Rows:
    """What a run produced, before it is judged (:func:`_result`)."""

    t: np.ndarray
    y: np.ndarray
    u: np.ndarray
    status: np.ndarray
    diverged_at: float | None
    meas: np.ndarray | None = None
    metrics: dict | None = None  # the engine's accumulators (sampled runs), else from the rows
    substeps: int = 0
    error: np.ndarray | None = None
    comps: np.ndarray | None = None


def run(sc: Scenario) -> SimulationResult:
    """The closed loop of ``sc``: the controller on the engine (or the NumPy reference), judged."""
    task_obj = sc.task_obj
    reference, payload, payload_at = _check_signals(task_obj, sc.reference, sc.plant.payload, sc.plant.payload_at)
    sc = sc.replace(reference=reference, payload=payload, payload_at=payload_at)
    _check_scenario(sc, task_obj)
    n = sc.config.arm.n
    ni = n_outputs(task_obj, n) if sc.controller.kind == "pid" else 0
    y0 = np.concatenate([sc.initial_state, np.zeros(ni)])
    start = time.perf_counter()
    info: dict = {}
    if sc.numerics.backend == "c":
        eng, label = _engine(sc, task_obj)
        info["compile_time"] = time.perf_counter() - start
        rows, table = _run_engine(sc, task_obj, eng, y0, info)
        rows.error, rows.comps = eng.errors(rows.t, rows.y, reference=table)
    else:
        label = _label(sc)
        rows = _run_numpy(sc, task_obj, y0, info)
        rows.error, rows.comps = numpy_task_error(sc.config.arm, task_obj, rows.t, rows.y[:, :4 * n])
    return _result(sc, task_obj, label, rows, info, time.perf_counter() - start - info.get("compile_time", 0.0))


def _check_scenario(sc: Scenario, task_obj: Task) -> None:
    """What a scenario's groups cannot say alone: combinations that this runner does not take."""
    c, backend = sc.controller, sc.numerics.backend
    if c.runtime_gains:
        _check_runtime_gains(sc, task_obj)
    if backend != "c":
        if sc.reference is not None or sc.plant.payload is not None:
            raise ValueError("a task with run-time inputs and a payload run on the compiled loop (backend='c') only")
        if (sc.loop.model is not None and not sc.loop.model.ideal) or sc.plant.arm is not None \
                or sc.plant.theta is not None:
            raise ValueError("loop effects, another plant and plant scale factors need backend='c'")
        if c.kind == "build":
            raise ValueError("a given controller build runs with backend='c' only")
    if c.kind == "pid":
        if c.gains is not None and not isinstance(c.gains, PidGains):
            raise ValueError("PID gains must be a fjm_codegen.sim.pid.PidGains")
        check_task(task_obj)
        if task_obj.inputs:
            raise ValueError(f"the PID baseline follows a task's own reference; task {task_obj.name} takes its "
                             f"reference at run time ({', '.join(task_obj.inputs)})")


def _label(sc: Scenario) -> str:
    c = sc.controller
    if c.kind == "pid":
        return f"pid-{c.pid_feedback}"
    if c.kind == "uk":
        return "uk-loop" if sc.stateful else "uk"
    if isinstance(c.build, EmittedController):
        return f"uk-{'float' if 'float t' in next(iter(c.build.files.values())) else 'build'}"
    path = Path(c.build)
    header = path if path.is_file() else next(iter(sorted(path.glob("fjm_*.h"))), None)
    return "uk-float" if header is not None and "float t" in header.read_text(encoding="utf-8") else "uk-build"


def _pid_q0(sc: Scenario) -> np.ndarray:
    n, x0 = sc.config.arm.n, sc.initial_state
    return x0[:n] if sc.controller.pid_feedback == "link" else x0[2 * n:3 * n]


def _engine(sc: Scenario, task_obj: Task) -> tuple[Engine, str]:
    """The compiled loop engine of the scenario's plant and controller (cached), and the run's label."""
    cfg, c = sc.config, sc.controller
    err_f = _task_error_cached(cfg.arm, task_obj)
    limits, plant_arm, label = cfg.arm.torque_limit, sc.plant_arm, _label(sc)
    loaded = ("payload",) if sc.plant.payload is not None else ()  # the plant with a payload input, else the arm
    if c.kind == "pid":
        f_pid = pid_controller(pid_function(_derive_cached(cfg.arm), task_obj, c.gains, c.pid_feedback, _pid_q0(sc)))
        key = ("pid", plant_arm, limits, f_pid.serialize(), err_f.serialize()) + loaded
        return engine(key, lambda: Engine(plant_arm, err_f, controller=f_pid, limits=limits, label=label,
                                          task=sc.task, payload=bool(loaded))), label
    if c.kind == "uk":
        emitted = (_emit_loop_cached(cfg.arm, task_obj, cfg.pinv, cfg.source, sc.loop.model,
                                     tunable=c.runtime_gains) if sc.stateful
                   else _emit_cached(cfg.arm, task_obj, cfg.pinv, cfg.source))
    else:
        emitted = c.build
    if isinstance(emitted, EmittedController):
        files = emitted.files
    else:
        folder = Path(emitted).parent if Path(emitted).is_file() else Path(emitted)
        files = {p.name: p.read_text(encoding="utf-8") for p in sorted(folder.glob("fjm_*.[ch]"))}
        files["<run>"] = str(Path(emitted).name)
    key = ("source", plant_arm, limits, files, err_f.serialize()) + loaded
    return engine(key, lambda: Engine(plant_arm, err_f, source=emitted, limits=limits, label=label,
                                      task=sc.task, payload=bool(loaded))), label


def _run_engine(sc: Scenario, task_obj: Task, eng: Engine, y0: np.ndarray, info: dict):
    """The scenario on the compiled engine: sampled (one C call) or continuous (SciPy on the engine's rhs)."""
    plant, num = sc.plant, sc.numerics
    rate, horizon, theta = sc.sample_rate, sc.horizon, plant.theta
    if sc.controller.runtime_gains:  # the gains as p, as the batch runs pass them (checked by _check_scenario)
        p_before = p_after = np.array([task_obj.slow.k, task_obj.slow.C1, task_obj.fast.k, task_obj.fast.C1])
    else:
        p_before, p_after = _runtime_p(eng, task_obj, plant.payload, plant.payload_told)
    table = _reference_table(sc.reference, horizon, rate, sc.loop.model, eng)
    if sc.reference is not None:
        info["reference"] = dict(t_start=sc.reference.t_start, t_end=sc.reference.t_end,
                                 covered=sc.reference.covers(0.0, horizon), table_dt=table[1])
    if plant.payload is not None:
        info["payload"] = dict(value=tuple(plant.payload), at=plant.payload_at or 0.0,
                               told=bool(plant.payload_told and "payload" in task_obj.runtime))
    switching = plant.payload_at is not None
    load_before = (0.0, 0.0, 0.0) if switching else None
    if rate is None:
        args = (y0, sc.config.arm.n, horizon, sc.output.dt, num.rtol, num.atol, num.method)
        if not switching:
            fun = eng.rhs_callable(p=p_after, theta=theta, payload=plant.payload, reference=table)
            t, y, nfev, diverged_at = _continuous(fun, *args)
            u, status = eng.outputs(t, y, p=p_after, reference=table)
        else:
            segments = [(0.0, plant.payload_at, p_before, load_before),
                        (plant.payload_at, horizon, p_after, plant.payload)]
            t, y, nfev, diverged_at = _continuous_segments(eng, segments, theta, table, *args)
            after = t >= plant.payload_at
            u, status = eng.outputs(t, y, p=p_before, reference=table)
            if after.any():
                u[after], status[after] = eng.outputs(t[after], y[after], p=p_after, reference=table)
        info["nfev"] = nfev
        return _Rows(t, y, u, status, diverged_at), table
    stride = 1 if sc.output.dt is None else max(1, int(round(sc.output.dt * rate)))
    switch = Switch(at=plant.payload_at, p=p_after, payload=plant.payload) if switching else None
    out = eng.run(y0, horizon=horizon, rate=rate, loop=sc.loop.run_model(), seed=sc.loop.noise_seed,
                  substeps=num.substeps, theta=theta,
                  stride=stride, windows=default_windows(horizon), dropout=sc.loop.dropout,
                  plant_delay=sc.loop.plant_delay, delay_jitter=sc.loop.delay_jitter,
                  p=p_before if switching else p_after, payload=load_before if switching else plant.payload,
                  reference=table, switch=switch)
    metrics = out["metrics"]
    diverged_at = metrics["diverged_at"] if metrics["diverged_at"] >= 0 else None
    return _Rows(out["t"], out["y"], out["u"], out["status"], diverged_at, meas=out["meas"], metrics=metrics,
                 substeps=out["substeps"]), table


def _run_numpy(sc: Scenario, task_obj: Task, y0: np.ndarray, info: dict):
    """The scenario with the NumPy reference controller (or PID) on the NumPy plant, integrated by SciPy."""
    cfg, num, rate, horizon = sc.config, sc.numerics, sc.sample_rate, sc.horizon
    c, n = sc.controller, cfg.arm.n
    ctrl = _numpy_controller(cfg, task_obj, c.kind == "pid", c.gains, c.pid_feedback,
                             _pid_q0(sc) if c.kind == "pid" else None)
    if rate is not None:
        t, y, u, diverged = _numpy_sampled(cfg, ctrl, y0, horizon, rate, sc.output.dt, sc.output.progress)
        return _Rows(t, y, u, np.zeros(len(t), dtype=np.intc), float(t[-1] + 1.0 / rate) if diverged else None)
    from tqdm import tqdm

    bar = tqdm(total=round(horizon, 6), disable=not progress_enabled(sc.output.progress), desc="numpy continuous",
               bar_format="{desc}: {percentage:3.0f}%|{bar}| t = {n:.3f}/{total:.3g} s [{elapsed}<{remaining}]")

    def rhs(tt, yy):
        if tt > bar.n:
            bar.update(round(tt - bar.n, 6))
        uu, dxi = ctrl(tt, yy)
        return np.concatenate([numpy_plant(cfg.arm, yy[:4 * n], uu), dxi])
    try:
        t, y, nfev, diverged_at = _continuous(rhs, y0, n, horizon, sc.output.dt, num.rtol, num.atol, num.method)
    finally:
        bar.close()
    u = np.array([ctrl(tt, yy)[0] for tt, yy in zip(t, y)]).reshape(len(t), n)
    info["nfev"] = nfev
    return _Rows(t, y, u, np.zeros(len(t), dtype=np.intc), diverged_at)


def _result(sc: Scenario, task_obj: Task, label: str, rows: _Rows, info: dict, wall: float) -> SimulationResult:
    """The run's rows, metrics (from the engine, else from the rows) and verdict."""
    cfg, n, horizon, rate = sc.config, sc.config.arm.n, sc.horizon, sc.sample_rate
    t, y, u, status, diverged_at, metrics = rows.t, rows.y, rows.u, rows.status, rows.diverged_at, rows.metrics
    if metrics is None:  # continuous runs and the NumPy backend: metrics from the rows
        metrics = row_metrics(t, rows.error, u, status, cfg.arm.torque_limit, default_windows(horizon), diverged_at,
                              horizon)
    if diverged_at is not None:  # the run stopped before its steady window: no steady error (as the sweep's CSV)
        metrics = {**metrics, **dict.fromkeys(("error_steady", "error_steady_early", "error_steady_late"), math.nan)}
    reach = reachability(cfg.arm, task_obj, horizon)
    verdict = classify(metrics, horizon, task_scale(cfg.arm, task_obj), reach is None or reach.reachable)
    if sc.controller.kind == "pid":
        info["xi"] = y[:, 4 * n:]
    limits = np.broadcast_to(np.asarray(cfg.arm.torque_limit, dtype=float), (n,))
    return SimulationResult(
        t=t, x=y[:, :4 * n], u=u, error=rows.error, task_error=rows.comps, status=np.asarray(status), task=sc.task,
        task_kind=task_obj.kind, controller=label, backend=sc.numerics.backend, rate=rate, horizon=horizon,
        torque_limit=tuple(limits.tolist()), substeps=(rows.substeps or 0) if rate is not None else 0,
        diverged=diverged_at is not None, diverged_at=diverged_at, wall_time=wall, info=info,
        verdict=verdict, metrics=metrics, meas=rows.meas, loop=sc.loop.model, reach=reach,
        reference=None if sc.reference is None else np.asarray(sc.reference(t)).reshape(len(t), task_obj.n_r),
        reference_names=task_obj.reference_layout() if sc.reference is not None else (), scenario=sc)


def _check_signals(task: Task, reference, payload, payload_at):
    """Validate the run-time reference and the payload of a run; ``(reference, payload tuple, payload_at)``."""
    from fjm_codegen.sim.signals import ReferenceSignal

    if task.inputs and reference is None:
        raise ValueError(f"task {task.name} takes its reference at run time ({', '.join(task.inputs)}): "
                         f"give reference= (fjm_codegen.sim.signals.load_reference or from_function)")
    if reference is not None:
        if not task.inputs:
            raise ValueError(f"task {task.name} has no run-time inputs: it follows its own reference")
        if not isinstance(reference, ReferenceSignal):
            raise ValueError(f"reference must be a fjm_codegen.sim.signals.ReferenceSignal, got {type(reference).__name__}")
        if tuple(reference.inputs) != tuple(task.inputs):
            raise ValueError(f"the reference gives {', '.join(reference.inputs)}, task {task.name} takes "
                             f"{', '.join(task.inputs)}")
    if payload is not None:
        payload = check_payload(payload)
    if payload_at is not None:
        if payload is None:
            raise ValueError("payload_at needs a payload")
        payload_at = float(payload_at)
        if not (math.isfinite(payload_at) and payload_at >= 0):
            raise ValueError(f"payload_at must be a time >= 0 s, got {payload_at!r}")
    return reference, payload, payload_at


def check_payload(payload) -> tuple[float, float, float]:
    """``(mass, centre, inertia)`` as floats, or ValueError naming the entry at fault."""
    try:
        values = [float(v) for v in payload]
    except (TypeError, ValueError):
        raise ValueError(f"payload must be three numbers: mass (kg), centre (m), inertia (kg m^2); "
                         f"got {payload!r}") from None
    if len(values) != 3:
        raise ValueError(f"payload must be three numbers: mass (kg), centre (m), inertia (kg m^2); "
                         f"got {len(values)}")
    for name, v in zip(("mass", "centre", "inertia"), values):
        if not math.isfinite(v):
            raise ValueError(f"payload {name} must be finite, got {v!r}")
    if values[0] < 0:
        raise ValueError(f"payload mass must be >= 0 kg, got {values[0]!r}")
    if values[2] < 0:
        raise ValueError(f"payload inertia must be >= 0 kg m^2, got {values[2]!r}")
    return tuple(values)


def _runtime_p(eng: Engine, task: Task, payload, told: bool):
    """The controller's ``p[]`` before and after the payload arrives (``None`` when it takes none).

    Generated controllers take the task's layout (:meth:`~fjm_codegen.config.schema.Task.parameter_layout`);
    the gains are the task's (with any override already applied).
    """
    if eng.np == 0:
        return None, None
    layout = task.parameter_layout()
    if len(layout) != eng.np:
        raise ValueError(f"the controller takes {eng.np} parameters, task {task.name} declares {len(layout)}")
    before = np.array(task.parameter_values())
    after = np.array(task.parameter_values(payload if told else None))
    return before, after


def _reference_table(reference, horizon: float, rate, loop, eng: Engine):
    """``(t0, dt, rows)`` of ``reference`` for the engine, or None.

    A sampled run gets one row per sample period (the controller and the task
    error are evaluated at the samples, a stateful controller ``delay`` periods
    ahead), so they see the signal's own values; a continuous run one row every
    :data:`REFERENCE_STEP` s. Either grid reaches past the horizon.
    """
    if reference is None:
        return None
    from fjm_codegen.sim.signals import table

    if rate is None:
        count = int(math.ceil(horizon / REFERENCE_STEP)) + 2
        dt = REFERENCE_STEP
        if count > MAX_REFERENCE_ROWS:
            count = MAX_REFERENCE_ROWS
            dt = horizon / (count - 2)
    else:
        period = 1.0 / rate
        delay = loop.delay if loop is not None else 0
        samples = int(math.floor(horizon * rate + 1e-9)) + delay + 2
        every = max(1, math.ceil(samples / MAX_REFERENCE_ROWS))
        dt, count = every * period, samples // every + 2
    return 0.0, dt, table(reference, 0.0, dt, count)


def _continuous_segments(eng, segments, theta, table, y0, n4, horizon, output_dt, rtol, atol, method):
    """:func:`_continuous` over consecutive segments ``(t0, t1, p, payload)`` (a switch between them).

    The rows are those of the output grid of the whole run; each segment
    starts from the state the one before ended in.
    """
    ts, ys, nfev, y = [], [], 0, y0
    for a, b, p, load in segments:
        if b <= a:
            continue
        fun = eng.rhs_callable(p=p, theta=theta, payload=load, reference=table)
        t, yy, count, diverged_at, on_grid = _continuous(fun, y, n4, horizon, output_dt, rtol, atol, method,
                                                         span=(a, min(b, horizon)))
        nfev += count
        if diverged_at is not None or len(t) == 0 or b >= horizon:
            ts.append(t[on_grid]), ys.append(yy[on_grid])
            return np.concatenate(ts), np.vstack(ys), nfev, diverged_at
        keep = on_grid & (t < b)  # a grid row at b belongs to the next segment
        ts.append(t[keep]), ys.append(yy[keep])
        y = yy[-1]
    return np.concatenate(ts), np.vstack(ys), nfev, None


def _continuous(fun, y0, n4, horizon, output_dt, rtol, atol, method, span=None):
    dt = output_dt or CONTINUOUS_OUTPUT_STEP
    t_eval = np.linspace(0.0, horizon, int(round(horizon / dt)) + 1)
    t0 = 0.0
    if span is not None:  # one segment of the run: its grid points and both ends; which rows are on the grid
        t0, t1 = span
        inner = t_eval[(t_eval > t0) & (t_eval < t1)]
        grid_ends = [v for v in (t0, t1) if np.any(np.abs(t_eval - v) <= 1e-12 * max(1.0, horizon))]
        t_eval = np.unique(np.concatenate([[t0], inner, [t1]]))
        grid = set(inner.tolist()) | set(grid_ends)
        horizon = t1

    def blow_up(t, y):
        rates = np.concatenate([y[n4:2 * n4], y[3 * n4:4 * n4]])
        return DIVERGENCE_BOUND - np.max(np.abs(rates))
    blow_up.terminal = True
    count = [0]

    def counted(t, y):  # a loop that chatters between the torque limits makes a stiff integrator crawl
        count[0] += 1
        if count[0] > MAX_CONTINUOUS_EVALUATIONS:
            raise IntegrationGaveUp(float(t), count[0] - 1)
        return fun(t, y)

    sol = solve_ivp(counted, (t0, horizon), y0, method=method, t_eval=t_eval, rtol=rtol, atol=atol, events=blow_up)
    y = sol.y.T
    ok = np.all(np.isfinite(y), axis=1)
    diverged_at = None
    if sol.status == 1 and len(sol.t_events[0]):
        diverged_at = float(sol.t_events[0][0])
    elif sol.status == -1 or not ok.all():  # the integrator gave up: the state ran away
        diverged_at = float(sol.t[ok][-1]) if ok.any() else 0.0
    if span is not None:
        on_grid = np.array([v in grid for v in sol.t[ok].tolist()], dtype=bool)
        return sol.t[ok], y[ok], sol.nfev, diverged_at, on_grid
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


__all__ = ["simulate", "run", "Scenario", "SimulationResult", "task_error_function", "numpy_plant",
           "MAX_SUBSTEP", "RTOL", "ATOL", "ConfigError"]
