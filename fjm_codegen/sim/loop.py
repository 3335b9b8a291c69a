"""The one loop engine: plant, controller and loop model compiled into one C library.

Every closed-loop command (``simulate``, ``sweep``, ``tune``, Monte-Carlo,
``report``, ``compare-fast-laws``) runs through :class:`Engine`, so a loop
effect added here applies everywhere. An engine is the C text of
``templates/loop_engine.c.j2`` filled with three printed pieces:

- the plant (:func:`fjm_codegen.model.plant.plant_function`: full 4n-state model,
  parameters scaled by ``theta``, which also carries motor friction the
  controller does not know; its arm may differ from the controller's);
- a controller: a generated controller source (gains baked in, any ``real``;
  compiled as a unit of its own at :func:`controller_opt`, at the same time as
  the engine's unit, and linked with it), or a printed CasADi Function
  ``(t, x, xi, p[, r]) -> (u, dxi)`` such as the law with its gains (and
  payload) as the parameter ``p`` (:func:`law_controller`) or the PID baseline;
- the task error ``(t, x[, r]) -> (norm, components)``.

A task with run-time inputs gets its reference ``r(t)`` from a table (start
``t0``, spacing ``dt``, one row of ``r`` per time; linear interpolation between
rows, held at the first and last row) that the controller and the task error
both read, so both see the same reference. A stateful controller is given
``r(t + delay / rate)``, the reference at the time its torque acts. The plant
may carry a payload ``[mass, centre, inertia]`` on its last link
(:func:`fjm_codegen.model.plant.plant_function` with ``payload=True``), and a run may
have one :class:`Switch` event: from the first sample at or after its time on,
the controller parameters ``p``, the plant factors ``theta`` and the payload
take new values (an arm that picks up a load, a controller that is told).

A run is either **sampled** through a :class:`~fjm_codegen.config.schema.LoopModel`
(the controller runs at ``t_k = k / rate`` on measured angles: white noise of
the configured standard deviation, then encoder quantisation
``round(angle / LSB) * LSB`` with ``LSB = 2 pi / 2^bits``; rates exact
(``velocity = "measured"``) or backward differences of the measured angles
(``"estimated"``); the torque is rate limited, rounded to the torque
resolution, clipped, and acts from ``t_k + delay / rate``, zero torque before
the first one arrives; the plant is integrated by RK4 sub-steps no longer than
:data:`MAX_SUBSTEP`), or **continuous** (one classical RK4 step of the closed
loop per period, the controller at every stage, on the exact state).

Each run accumulates the metrics of :data:`METRICS` in C and can record its
trajectory. :meth:`Engine.batch` runs many (gains, plant) points on POSIX
threads; ctypes releases the GIL while it runs.
"""

from __future__ import annotations

import ctypes
import hashlib
import itertools
import math
import os
import re
import subprocess
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from fjm_codegen.codegen import build_cache
from fjm_codegen.codegen.emit import (
    EmittedController,
    c_array_names,
    print_body,
    template_environment,
)
from fjm_codegen.codegen.harness import STRICT_CFLAGS, CompileError, compiler
from fjm_codegen.config.expressions import to_casadi
from fjm_codegen.config.schema import Arm, LoopModel, Task
from fjm_codegen.model.constraints import servo_constraint
from fjm_codegen.model.planar import ArmModel
from fjm_codegen.model.plant import full_theta, nominal_theta, plant_function, theta_size

#: Largest RK4 sub-step (s) of the plant between samples. The plant alone is not
#: stiff; its fastest modes are the joint oscillations near 300 rad/s for the
#: paper's arm, so omega h <= 0.015 and the RK4 phase error per step is below 1e-11.
MAX_SUBSTEP = 5e-5

#: A link or motor rate beyond this (rad/s, about 10,000 rpm) counts as divergence;
#: the run stops there. Angles are not bounded: an end-effector task around the
#: base winds them up.
DIVERGENCE_BOUND = 1e3

#: Per-run metrics, in order (indices of the C ``metrics`` array):
#:
#: - ``error``: task error norm at the end of the run (end-effector position
#:   error in m, link angle error in rad, link rate error in rad/s, or the
#:   constraint violation ``A q' - c`` for raw tasks);
#: - ``ise``: integral of the squared error norm; ``torque_cost``: integral of
#:   ``sum (u_i / limit_i)^2`` (left Riemann sums over the periods);
#: - ``peak_torque``: largest commanded ``|u_i|`` (N m);
#: - ``saturation_time``: time (s) with some commanded ``|u_i|`` at its limit;
#: - ``max_state``: largest ``|x_i|`` seen;
#: - ``saturation_after``, ``peak_torque_after``: the same after the transient
#:   (``t >= t_transient``);
#: - ``error_steady``: largest error norm in the steady window ``[t_steady, T]``,
#:   and ``error_steady_early`` / ``error_steady_late`` over its two halves;
#: - ``diverged_at``: time the run stopped diverging, -1 if it did not;
#: - ``bad_status``: number of controller calls that returned an error status;
#: - ``error_max``: largest error norm over the run;
#: - ``ise_after``, ``torque_cost_after``: ``ise`` and ``torque_cost`` over ``t >= t_transient``;
#: - ``peak_torque_share``: largest ``|u_i| / limit_i`` (the commanded torque as a share of its joint's limit).
METRICS = ("error", "ise", "torque_cost", "peak_torque", "saturation_time", "max_state", "saturation_after",
           "peak_torque_after", "error_steady", "error_steady_early", "error_steady_late", "diverged_at",
           "bad_status", "error_max", "ise_after", "torque_cost_after", "peak_torque_share")

#: Status of a stateful controller that did not use a measurement but computed its torque: not an error.
COASTING = 3

#: Loop options passed to C, in order (see ``templates/loop_engine.c.j2``).
OPTIONS = ("sampled", "period", "substeps", "periods", "delay", "lsb_link", "lsb_motor", "velocity_measured",
           "noise", "torque_resolution", "torque_rate_limit", "t_transient", "t_steady", "seed", "bound",
           "stride", "dropout_start", "dropout_samples", "switch", "switch_at", "plant_delay", "delay_jitter")

#: Optimisation of a generated controller's own translation unit in an engine, when its source is larger than
#: :data:`CONTROLLER_OPT_LIMIT`. GCC's register allocation grows badly with the size of one straight-line
#: function (a 7-joint stateful controller: about 1 MB of C, 20 s at ``-O2``, 3 s at ``-O0``), and there the
#: run time is the plant's (compiled at ``-O2`` in the engine's unit, called tens of times per sample). The
#: optimisation level does not change a result: ISO C mode (no contraction into FMA) on the same SSE2
#: arithmetic.
CONTROLLER_OPT = "-O0"

#: Optimisation of a controller's unit whose source is at most :data:`CONTROLLER_OPT_LIMIT` bytes. A small
#: stateful controller's estimator and predictor are a good part of a run: the paper's arm in ``mcu`` (49 kB
#: of C with run-time gains) runs a 10 s ellipse about 2x faster at ``-O2`` than at ``-O0`` (0.22 against
#: 0.44 s on one thread) and builds no slower (``benchmarks/robust_run_speed.py``).
CONTROLLER_OPT_SMALL = "-O2"

#: Size (bytes of C) up to which a controller's unit is compiled at :data:`CONTROLLER_OPT_SMALL`.
CONTROLLER_OPT_LIMIT = 200_000


def controller_opt(size: int) -> str:
    """The optimisation flag of a generated controller's unit of ``size`` bytes of C."""
    return CONTROLLER_OPT_SMALL if size <= CONTROLLER_OPT_LIMIT else CONTROLLER_OPT

#: Largest true delay (samples) of the torque on its way to the plant (a loop's delay plus its jitter).
MAX_PLANT_DELAY = 3

_counter = itertools.count()
_CACHE: dict[str, "Engine"] = {}
_CACHE_LOCK = threading.Lock()


# ---------------------------------------------------------------- controllers


def law_controller(build) -> ca.Function:
    """``(t, x, xi, p, r) -> (u, dxi)`` of a :class:`~fjm_codegen.law.uk.LawBuild`.

    ``p`` is the gains ``[k_slow, C1_slow, k_fast, C1_fast]``, followed by the
    payload ``[mass, centre, inertia]`` the law assumes when the build has one
    (a task with a run-time payload): 4 or 7 entries. ``r`` is the task's
    reference vector (empty for a task without inputs).
    """
    xi = ca.SX.sym("xi", 0)
    u = ca.densify(build.u)
    p = build.p if build.payload is None else ca.vertcat(build.p, build.payload)
    r = build.r if build.r is not None and build.r.numel() else ca.SX.sym("r", 0)
    return ca.Function("law", [build.t, build.x, xi, p, r], [ca.cse(u), ca.SX(0, 1)],
                       ["t", "x", "xi", "p", "r"], ["u", "dxi"])


def pid_controller(pid: ca.Function) -> ca.Function:
    """``(t, x, xi, p) -> (u, dxi)`` from a PID ``(t, x, xi) -> (u, dxi)`` (``p`` is empty)."""
    t, x, xi = pid.sx_in()
    p = ca.SX.sym("p", 0)
    return ca.Function("pid", [t, x, xi, p], pid.call([t, x, xi]), ["t", "x", "xi", "p"], ["u", "dxi"])


# ---------------------------------------------------------------- task error


def task_error_function(model: ArmModel, task: Task) -> ca.Function:
    """``(t, x[, r]) -> (error, components)``, the task error measured on the link side.

    A task with run-time inputs compares with its reference ``r`` (value, rate
    and acceleration input by input, as the controller gets it); the Function
    then takes ``r`` as its third input. A task without inputs has ``(t, x)``.
    """
    n = model.n
    t = ca.SX.sym("t")
    x = ca.SX.sym("x", 4 * n)
    q, dq = x[:n], x[n:2 * n]
    names = {"t": t}
    r = ca.SX.sym("r", task.n_r) if task.inputs else None
    if r is not None:
        names.update({s: r[3 * i] for i, s in enumerate(task.inputs)})
    if task.kind == "joint_angle":
        e = q - ca.vertcat(*[to_casadi(v.sym, names) for v in task.q_d])
    elif task.kind == "joint_velocity":
        e = dq - ca.vertcat(*[to_casadi(v.sym, names) for v in task.dq_d])
    elif task.kind == "end_effector":
        # the tip's position error (a tool axis is not part of the reported error)
        e = model.end_effector(q)[:len(task.position_d)] - ca.vertcat(*[to_casadi(v.sym, names)
                                                                        for v in task.position_d])
    else:  # raw: the constraint violation A q' - c, built on this function's symbols
        t_raw = ca.SX.sym("t_raw")
        phi = servo_constraint(task, model, t_raw, 0.0, r).phi
        e = ca.substitute([phi], [ca.vertcat(t_raw, model.q, model.dq)], [ca.vertcat(t, q, dq)])[0]
    e = ca.densify(e)
    if r is not None:
        return ca.Function("task_error", [t, x, r], [ca.norm_2(e), e], ["t", "x", "r"], ["error", "e"])
    return ca.Function("task_error", [t, x], [ca.norm_2(e), e], ["t", "x"], ["error", "e"])



# ---------------------------------------------------------------- the engine


@dataclass(frozen=True)
class Switch:
    """A switch event of a run: from the first sample at or after ``at`` (s) on, new values.

    ``p`` (controller parameters), ``theta`` (plant scale factors) and
    ``payload`` (``[mass, centre, inertia]`` on the plant's last link) are the
    values from then on; ``None`` keeps the run's value.
    """

    at: float
    p: tuple[float, ...] | None = None
    theta: tuple[float, ...] | None = None
    payload: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class Windows:
    """Time windows of a run's metrics: transient end and steady window start (s)."""

    t_transient: float
    t_steady: float


class Engine:
    """Plant + controller + task error compiled into one private shared library.

    Parameters
    ----------
    plant_arm : Arm
        The arm that is simulated (its full flexible model).
    task_error : casadi.Function
        ``(t, x) -> (error, components)``, or ``(t, x, r) -> ...`` for a task with inputs.
    controller : casadi.Function, optional
        ``(t, x, xi, p) -> (u, dxi)`` or ``(t, x, xi, p, r) -> (u, dxi)`` (see
        :func:`law_controller`, :func:`pid_controller`).
    source : path or EmittedController, optional
        Instead of ``controller``: a generated controller (a directory with one
        ``fjm_<stem>.h``/``.c`` pair, the header of one build in a directory
        holding several, or an in-memory build; any ``real``).
    limits : sequence of float
        Torque limit per joint (N m), for the saturation metrics.
    label : str
        Name of the controller, for messages.
    payload : bool
        The plant carries a payload on its last link, given per run
        (``payload=[mass, centre, inertia]``; zero by default).

    The number of reference entries ``nr`` comes from the task error and the
    controller (they must agree); runs of an engine with ``nr > 0`` need a
    ``reference`` table ``(t0, dt, rows)``.
    """

    def __init__(self, plant_arm: Arm, task_error: ca.Function, *, controller: ca.Function | None = None,
                 source=None, limits=None, label: str = "", task: str = "", payload: bool = False):
        if (controller is None) == (source is None):
            raise ValueError("give exactly one of controller and source")
        n = plant_arm.n
        self.n, self.nx = n, 4 * n
        self.n_theta = theta_size(n)  # scale factors, unknown friction (rows without friction get zeros)
        self.payload = bool(payload)
        self._tmp = tempfile.TemporaryDirectory(prefix="fjm-loop-")
        build = Path(self._tmp.name)
        plant_f = plant_function(plant_arm, payload=self.payload, unknown_friction=True)
        plant_in = ["x", "u", "theta", "payload"] if self.payload else ["x", "u", "theta"]
        plant_body, plant_work = print_body(plant_f, c_array_names(plant_f, plant_in), ["dx"], "double")
        err_in = ["t", "x", "r"] if task_error.n_in() == 3 else ["t", "x"]
        err_body, err_work = print_body(task_error, c_array_names(task_error, err_in), ["error", "e"], "double")
        err_nr = task_error.nnz_in(2) if task_error.n_in() == 3 else 0
        self.n_err = task_error.nnz_out(1)
        limits = np.broadcast_to(np.asarray(limits if limits is not None else plant_arm.torque_limit,
                                            dtype=float), (n,))
        self.stateful = False
        ctx = dict(task=task, label=label or "given", n=n, nx=self.nx, nth=self.n_theta, nm=len(METRICS),
                   stateful=False, coasting=COASTING,
                   plant_body=plant_body, plant_work=max(1, plant_work), plant_ops=plant_f.n_instructions(),
                   include=None, control_call=None, real="double", ctrl_body=[], ctrl_work=1, err_body=err_body,
                   err_work=max(1, err_work), n_err=self.n_err, err_ops=task_error.n_instructions(),
                   limits=", ".join(repr(float(v)) for v in limits), payload=self.payload, err_r=err_nr > 0,
                   src_r=False, src_p=False)
        ctrl_nr = 0
        include_dir = build
        controller_source = None
        if source is not None:
            directory, emitted = (None, source) if isinstance(source, EmittedController) else (Path(source), None)
            if emitted is not None:
                for rel, text in emitted.files.items():
                    p = build / rel
                    p.parent.mkdir(parents=True, exist_ok=True)
                    p.write_text(text, encoding="utf-8")
                directory = build / emitted.task
            if directory.is_file():  # one header picks one of several builds in its directory
                directory, headers = directory.parent, [directory]
            else:
                headers = sorted(directory.glob("fjm_*.h"))
            if len(headers) != 1:
                raise FileNotFoundError(f"expected one fjm_*.h in {directory} (give the header of the build to run)")
            from fjm_codegen.codegen.harness import controller_info

            header = headers[0].read_text(encoding="utf-8")
            info = controller_info(header)
            name, n_links, real = info.stem, info.n_links, info.real
            if n_links != n:
                raise ValueError(f"controller {name} is for {n_links} links, the arm has {n}")
            self.real, self.ni = real, 0
            ctrl_nr, self.np = info.n_r, info.n_p
            ctx.update(include=f"fjm_{name}.h", control_call=f"fjm_{name}_control", real=real,
                       src_r=ctrl_nr > 0, src_p=self.np > 0)
            controller_source = directory / f"fjm_{name}.c"
            self.stateful = f"int fjm_{name}_step(" in header
            if self.stateful:
                self.delay = int(re.search(rf"#define FJM_{name.upper()}_DELAY (\d+)", header).group(1))
                self.loop_rate = float(re.search(rf"#define FJM_{name.upper()}_RATE_HZ ([0-9.eE+-]+)f?",
                                                 header).group(1))
                n_meas = int(re.search(rf"#define FJM_{name.upper()}_N_MEASURED (\d+)", header).group(1))
                tunable = f"int fjm_{name}_step_p(" in header
                if tunable:
                    self.np = 4
                ctx.update(stateful=True, state_type=f"fjm_{name}_state", init_call=f"fjm_{name}_init",
                           step_call=f"fjm_{name}_step_p" if tunable else f"fjm_{name}_step", n_meas=n_meas)
            include_dir = directory
        else:
            self.real = "double"
            self.ni, self.np = controller.nnz_in(2), controller.nnz_in(3)
            names = ["t", "x", "xi", "p", "r"][:controller.n_in()]
            ctrl_nr = controller.nnz_in(4) if controller.n_in() == 5 else 0
            body, work = print_body(controller, c_array_names(controller, names), ["u", "dxi"], "double")
            ctx.update(ctrl_body=body, ctrl_work=max(1, work))
        if err_nr and ctrl_nr and err_nr != ctrl_nr:
            raise ValueError(f"the controller takes {ctrl_nr} reference entries, the task error {err_nr}")
        self.nr = max(err_nr, ctrl_nr)
        self.ny = self.nx + self.ni
        ctx.update(ni=self.ni, ny=self.ny, np=self.np, nr=self.nr)
        text = template_environment().get_template("loop_engine.c.j2").render(**ctx)
        src = build / "fjm_loop.c"
        src.write_text(text, encoding="utf-8")
        self.library = build / f"libfjm_loop_{os.getpid()}_{next(_counter)}.so"
        _compile_and_link(build, src, controller_source, include_dir, self.library)
        self.source_text = text
        lib = ctypes.CDLL(str(self.library))
        dp, ip = ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_int)
        self._rhs = lib.fjm_loop_rhs
        self._rhs.argtypes = [ctypes.c_double] + [dp] * 8
        self._rhs.restype = ctypes.c_int
        self._outputs = lib.fjm_loop_outputs
        self._outputs.argtypes = [ctypes.c_long, dp, dp, dp, dp, dp, dp, ip]
        self._errors = lib.fjm_loop_errors
        self._errors.argtypes = [ctypes.c_long, dp, dp, dp, dp, dp, dp]
        self._run = lib.fjm_loop_run
        self._run.argtypes = [dp] * 16 + [ip]
        self._run.restype = ctypes.c_long
        self._batch = lib.fjm_loop_batch
        self._batch.argtypes = [dp, ctypes.c_long, dp, dp, dp, dp, dp, dp, dp, dp, ctypes.c_int]
        self._batch.restype = ctypes.c_int
        self._lib = lib

    # ---- argument helpers

    def _p(self, p) -> np.ndarray:
        p = np.zeros(0) if p is None else np.asarray(p, dtype=float).reshape(-1)
        if p.size != self.np:
            raise ValueError(f"controller parameters must have {self.np} entries, got {p.size}")
        return np.ascontiguousarray(np.concatenate([p, [0.0]]))

    def _theta(self, theta) -> np.ndarray:
        theta = nominal_theta(self.n) if theta is None else full_theta(np.ravel(theta), self.n)
        if theta.size != self.n_theta:
            raise ValueError(f"theta must have {self.n_theta} entries, got {theta.size}")
        return np.ascontiguousarray(np.concatenate([theta, [0.0]]))

    def _payload(self, payload) -> np.ndarray:
        if payload is None:
            payload = np.zeros(3)
        payload = np.asarray(payload, dtype=float).reshape(-1)
        if payload.size != 3:
            raise ValueError(f"payload must be [mass, centre, inertia], got {payload.size} entries")
        if not self.payload and np.any(payload != 0.0):
            raise ValueError("this engine's plant has no payload input: build it with payload=True")
        return np.ascontiguousarray(np.concatenate([payload, [0.0]]))

    def _reference(self, reference) -> tuple[np.ndarray, np.ndarray]:
        """``(head, rows)`` for C from ``(t0, dt, rows)``; a dummy table when the engine takes no reference."""
        if reference is None:
            if self.nr:
                raise ValueError(f"this loop takes a reference of {self.nr} entries: give reference=(t0, dt, rows)")
            return np.array([0.0, 1.0, 1.0]), np.zeros(1)
        t0, dt, rows = reference
        rows = np.asarray(rows, dtype=float)
        if rows.ndim != 2 or rows.shape[1] != self.nr or rows.shape[0] < 1:
            raise ValueError(f"reference rows must be (count >= 1, {self.nr}), got shape {rows.shape}")
        if not (math.isfinite(t0) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"reference t0 must be finite and dt positive, got {t0!r}, {dt!r}")
        if not np.all(np.isfinite(rows)):
            raise ValueError("reference rows must be finite")
        return (np.array([float(t0), float(dt), float(rows.shape[0])]),
                np.ascontiguousarray(np.concatenate([rows.reshape(-1), [0.0]])))

    def options(self, *, horizon: float, rate: float | None = None, loop: LoopModel | None = None,
                step: float | None = None, substeps: int | None = None, windows: Windows | None = None,
                stride: int = 0, seed: int | None = None, dropout: tuple[float, int] | None = None,
                plant_delay: int | None = None, delay_jitter: bool = False) -> tuple[np.ndarray, float, int]:
        """The C option vector of a run: ``(options, period, periods)``.

        A ``loop`` sets the rate and every loop effect; a bare ``rate`` is the
        ideal sampled loop (exact state, no delay); neither is continuous time
        with RK4 steps of ``step`` s (required then). ``plant_delay`` is the
        true delay (samples) of the torque on its way to the plant when it
        differs from the loop's (the controller keeps the loop's), and
        ``delay_jitter`` adds one more sample of it at random, sample by sample.
        """
        if not (math.isfinite(horizon) and horizon > 0):
            raise ValueError(f"horizon must be a positive number of seconds, got {horizon!r}")
        if loop is not None:
            rate = loop.rate
        if self.stateful:
            if loop is None:
                raise ValueError("a stateful controller runs in a loop model: give loop=")
            if loop.rate != self.loop_rate or loop.delay != self.delay:
                raise ValueError(f"the controller is built for {self.loop_rate:g} Hz with delay {self.delay}, "
                                 f"the loop {loop.name} runs at {loop.rate:g} Hz with delay {loop.delay}")
        o = dict.fromkeys(OPTIONS, 0.0)
        if dropout is not None:
            o.update(dropout_start=float(dropout[0]), dropout_samples=float(dropout[1]))
        if rate is None:
            if step is None or not (math.isfinite(step) and step > 0):
                raise ValueError(f"step must be a positive number of seconds, got {step!r}")
            periods = max(1, math.ceil(horizon / step - 1e-9))
            period = horizon / periods
            o.update(sampled=0.0, substeps=1.0)
        else:
            if not (math.isfinite(rate) and rate > 0):
                raise ValueError(f"rate must be a positive number of Hz, got {rate!r}")
            period = 1.0 / rate
            periods = max(1, int(math.floor(horizon * rate + 1e-9)))
            h_max = MAX_SUBSTEP if step is None else step
            subs = substeps or max(1, math.ceil(period / h_max - 1e-9))
            o.update(sampled=1.0, substeps=float(subs), velocity_measured=1.0)
            if loop is not None:
                o.update(delay=float(loop.delay), lsb_link=loop.lsb("link"), lsb_motor=loop.lsb("motor"),
                         velocity_measured=1.0 if loop.velocity == "measured" else 0.0, noise=loop.noise,
                         torque_resolution=loop.torque_resolution or 0.0,
                         torque_rate_limit=loop.torque_rate_limit or 0.0)
                seed = loop.seed if seed is None else seed
        if plant_delay is not None or delay_jitter:
            if rate is None:
                raise ValueError("a plant-side delay needs a sampled loop")
            true_delay = int(o["delay"]) if plant_delay is None else plant_delay
            top = MAX_PLANT_DELAY - (1 if delay_jitter else 0)
            if isinstance(true_delay, bool) or int(true_delay) != true_delay or not 0 <= true_delay <= top:
                raise ValueError(f"the plant's delay must be a whole number of samples from 0 to {top}, "
                                 f"got {plant_delay!r}")
            o.update(plant_delay=float(true_delay), delay_jitter=1.0 if delay_jitter else 0.0)
        else:
            o.update(plant_delay=o["delay"])
        windows = windows or default_windows(horizon)
        o.update(period=period, periods=float(periods), t_transient=windows.t_transient,
                 t_steady=windows.t_steady, seed=float(seed or 0), bound=DIVERGENCE_BOUND, stride=float(stride))
        return np.ascontiguousarray([o[k] for k in OPTIONS], dtype=float), period, periods

    # ---- runs

    def run(self, y0, *, horizon: float, p=None, theta=None, payload=None, reference=None,
            switch: Switch | None = None, stride: int = 1, **options) -> dict:
        """One run with its trajectory (rows every ``stride`` periods).

        ``payload`` is the plant's ``[mass, centre, inertia]`` (engines built
        with ``payload=True``), ``reference`` the table ``(t0, dt, rows)`` of
        ``r`` (engines with ``nr > 0``), ``switch`` an optional :class:`Switch`.

        Returns a dict with ``t``, ``y`` (rows, 4n + ni), ``u``, ``meas`` (the
        measured angles ``[q_link, q_motor]`` the controller saw), ``status``,
        ``metrics`` (dict by :data:`METRICS`), ``y_final``, ``period``, ``substeps``.
        """
        opt, period, periods = self.options(horizon=horizon, stride=max(1, int(stride)), **options)
        pp, th, pl = self._p(p), self._theta(theta), self._payload(payload)
        head, ref_rows = self._reference(reference)
        if switch is not None:
            if not math.isfinite(switch.at):
                raise ValueError(f"the switch time must be finite, got {switch.at!r}")
            opt[OPTIONS.index("switch")], opt[OPTIONS.index("switch_at")] = 1.0, float(switch.at)
            sp = pp if switch.p is None else self._p(switch.p)
            sth = th if switch.theta is None else self._theta(switch.theta)
            spl = pl if switch.payload is None else self._payload(switch.payload)
        else:
            sp, sth, spl = pp, th, pl
        y0 = np.ascontiguousarray(np.asarray(y0, dtype=float).reshape(-1))
        if y0.size != self.ny:
            raise ValueError(f"initial state must have {self.ny} entries")
        rows = periods // max(1, int(stride)) + 1
        t = np.empty(rows)
        y, u = np.empty((rows, self.ny)), np.empty((rows, self.n))
        meas, status = np.empty((rows, 2 * self.n)), np.empty(rows, dtype=np.intc)
        metrics, y_final = np.empty(len(METRICS)), np.empty(self.ny)
        dp, ip = ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_int)
        ptr = [a.ctypes.data_as(dp) for a in (opt, y0, pp, th, pl, head, ref_rows, sp, sth, spl)]
        got = self._run(*ptr, metrics.ctypes.data_as(dp), y_final.ctypes.data_as(dp), t.ctypes.data_as(dp),
                        y.ctypes.data_as(dp), u.ctypes.data_as(dp), meas.ctypes.data_as(dp),
                        status.ctypes.data_as(ip))
        return dict(t=t[:got], y=y[:got], u=u[:got], meas=meas[:got], status=status[:got],
                    metrics=dict(zip(METRICS, metrics.tolist())), y_final=y_final, period=period,
                    substeps=int(opt[OPTIONS.index("substeps")]))

    def batch(self, p, theta=None, *, payload=None, reference=None, y0=None, horizon: float, workers: int = 2,
              **options):
        """Many runs without trajectories: ``(metrics (N, len(METRICS)), y_final (N, ny))``.

        ``p`` is (N, np) (or (np,)); ``theta`` (N, n_theta), (n_theta,) or None
        (the plant as configured); ``payload`` (N, 3), (3,) or None (none).
        All runs share one ``reference`` table. Run ``i`` uses noise seed ``seed + i``.
        """
        p = np.atleast_2d(np.asarray(p, dtype=float))
        if self.np == 0 and p.size == 0:
            p = np.zeros((p.shape[0] or 1, 0))
        count = p.shape[0]
        if p.shape[1] != self.np:
            raise ValueError(f"controller parameters must have {self.np} columns")
        theta = nominal_theta(self.n) if theta is None else full_theta(np.atleast_2d(theta), self.n)
        theta = np.broadcast_to(np.atleast_2d(theta), (count, self.n_theta))
        pp = np.ascontiguousarray(np.hstack([p, np.zeros((count, 1))]))
        th = np.ascontiguousarray(np.hstack([theta, np.zeros((count, 1))]))
        loads = np.broadcast_to(np.atleast_2d(np.zeros(3) if payload is None else np.asarray(payload, dtype=float)),
                                (count, 3))
        pl = np.ascontiguousarray(np.vstack([self._payload(row) for row in loads]))
        head, ref_rows = self._reference(reference)
        y0 = np.zeros(self.ny) if y0 is None else np.asarray(y0, dtype=float).reshape(-1)
        y0 = np.ascontiguousarray(y0)
        opt, _, _ = self.options(horizon=horizon, **options)
        metrics, y_final = np.zeros((count, len(METRICS))), np.zeros((count, self.ny))
        dp = ctypes.POINTER(ctypes.c_double)
        status = self._batch(opt.ctypes.data_as(dp), count, y0.ctypes.data_as(dp), pp.ctypes.data_as(dp),
                             th.ctypes.data_as(dp), pl.ctypes.data_as(dp), head.ctypes.data_as(dp),
                             ref_rows.ctypes.data_as(dp), metrics.ctypes.data_as(dp), y_final.ctypes.data_as(dp),
                             int(workers))
        if status:
            raise RuntimeError(f"compiled closed loop failed (status {status})")
        return metrics, y_final

    # ---- pieces, for SciPy's continuous integration and for tests

    def rhs_callable(self, p=None, theta=None, payload=None, reference=None):
        """A fast ``f(t, y) -> dy`` for SciPy (buffers reused)."""
        dp = ctypes.POINTER(ctypes.c_double)
        pp, th, pl = self._p(p), self._theta(theta), self._payload(payload)
        head, ref_rows = self._reference(reference)
        u = np.empty(self.n)
        args = tuple(a.ctypes.data_as(dp) for a in (pp, th, pl, head, ref_rows))
        u_ptr = u.ctypes.data_as(dp)
        fn, ny = self._rhs, self.ny

        def f(t, y):
            y = np.ascontiguousarray(y, dtype=float)
            dy = np.empty(ny)
            fn(t, y.ctypes.data_as(dp), *args, dy.ctypes.data_as(dp), u_ptr)
            return dy
        f._keep = (pp, th, pl, head, ref_rows, u)
        return f

    def outputs(self, t, y, p=None, reference=None) -> tuple[np.ndarray, np.ndarray]:
        """Controller torques at many rows: ``(u (N, n), status (N,))``."""
        t = np.ascontiguousarray(t, dtype=float)
        y = np.ascontiguousarray(y, dtype=float).reshape(len(t), self.ny)
        u, status = np.zeros((len(t), self.n)), np.zeros(len(t), dtype=np.intc)
        dp, ip = ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_int)
        pp = self._p(p)
        head, ref_rows = self._reference(reference)
        self._outputs(len(t), t.ctypes.data_as(dp), y.ctypes.data_as(dp), pp.ctypes.data_as(dp),
                      head.ctypes.data_as(dp), ref_rows.ctypes.data_as(dp), u.ctypes.data_as(dp),
                      status.ctypes.data_as(ip))
        return u, status

    def errors(self, t, y, reference=None) -> tuple[np.ndarray, np.ndarray]:
        """Task error at many rows: ``(error (N,), components (N, m))``."""
        t = np.ascontiguousarray(t, dtype=float)
        y = np.ascontiguousarray(y, dtype=float).reshape(len(t), self.ny)
        err, comps = np.zeros(len(t)), np.zeros((len(t), self.n_err))
        dp = ctypes.POINTER(ctypes.c_double)
        head, ref_rows = self._reference(reference)
        self._errors(len(t), t.ctypes.data_as(dp), y.ctypes.data_as(dp), head.ctypes.data_as(dp),
                     ref_rows.ctypes.data_as(dp), err.ctypes.data_as(dp), comps.ctypes.data_as(dp))
        return err, comps


def _compile_and_link(build: Path, engine_source: Path, controller_source: Path | None, include_dir: Path,
                      library: Path) -> None:
    """Compile the engine and (if given) the controller as two units, at once, and link ``library``.

    A unit whose object is in the build cache (:mod:`fjm_codegen.codegen.build_cache`) is not compiled
    again. Raises :class:`~fjm_codegen.codegen.harness.CompileError` with the failing command and its messages.
    """
    cc = tuple(compiler())
    base = (*STRICT_CFLAGS, "-fPIC")
    units = [(base + ("-O2", "-pthread"), engine_source, build / "fjm_loop.o")]
    if controller_source is not None:
        units.append((base + (controller_opt(controller_source.stat().st_size),), controller_source,
                      build / "fjm_controller.o"))
    keys = [build_cache.unit_key(cc, flags, source, include_dir) for flags, source, _ in units]
    hits = [build_cache.lookup(key, obj) for key, (_, _, obj) in zip(keys, units)]
    try:
        _compile_units(cc, include_dir, [u for u, hit in zip(units, hits) if not hit])
        for key, (_, _, obj), hit in zip(keys, units, hits):
            if not hit:
                build_cache.store(key, obj)
        _link(cc, [obj for _, _, obj in units], library)
    except CompileError:
        if not any(hits):
            raise
        for key, hit in zip(keys, hits):  # a stored object that does not link: build everything afresh
            if hit:
                build_cache.forget(key)
        _compile_units(cc, include_dir, units)
        _link(cc, [obj for _, _, obj in units], library)


def _compile_units(cc: tuple[str, ...], include_dir: Path, units) -> None:
    """Compile ``units`` (flags, source, object) at the same time."""
    procs = []
    for flags, source, obj in units:
        cmd = [*cc, *flags, f"-I{include_dir}", "-c", str(source), "-o", str(obj)]
        procs.append((cmd, subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)))
    failed = []
    for cmd, proc in procs:
        _, err = proc.communicate()
        if proc.returncode != 0:
            failed.append(f"{' '.join(cmd)}\n{err}")
    if failed:
        raise CompileError("\n".join(failed))


def _link(cc: tuple[str, ...], objects: list[Path], library: Path) -> None:
    cmd = [*cc, "-shared", "-pthread", *(str(obj) for obj in objects), "-o", str(library), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise CompileError(f"{' '.join(cmd)}\n{proc.stderr}")


def default_windows(horizon: float) -> Windows:
    """The metric windows of :mod:`fjm_codegen.sim.verdict`: transient ``min(1 s, 0.2 T)``, steady ``[T/2, T]``."""
    from fjm_codegen.sim.verdict import transient_end

    return Windows(t_transient=transient_end(horizon), t_steady=0.5 * horizon)


def engine(key_parts, make) -> Engine:
    """The engine for ``key_parts`` (any repr-stable value), built once per process by ``make()``."""
    key = hashlib.sha256(repr(key_parts).encode()).hexdigest()
    with _CACHE_LOCK:
        found = _CACHE.get(key)
    if found is not None:
        return found
    made = make()
    with _CACHE_LOCK:
        if len(_CACHE) > 64:
            _CACHE.pop(next(iter(_CACHE)))
        return _CACHE.setdefault(key, made)
