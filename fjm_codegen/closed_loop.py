"""The closed loop (full flexible plant plus the law) as one compiled CasADi Function.

A run starts the law at ``t = 0`` from a state ``x0`` (by default the arm at
rest, hanging straight down) and integrates the full 4n-state plant of eqs
(3)-(4) with a fixed-step classical Runge-Kutta (RK4) method up to the
horizon. Two ways of closing the loop:

- continuous (``rate=None``): the law is evaluated at every RK4 stage, as in
  the paper's simulations;
- sampled-data (``rate`` in Hz): the law is evaluated at the sample instants and
  its torque held (zero-order hold) while the plant is integrated with RK4
  sub-steps.

The whole horizon is rolled into one Function (CasADi ``fold``) and printed
as C by CasADi's code generator. A small driver (:data:`_DRIVER`) appended
to that C runs a batch of points on POSIX threads; the file is compiled with
the system compiler (``$CC``) and called through ctypes, which releases the
GIL. Every run is compiled code and no Python runs inside the time loop.
(CasADi's own ``map(..., "thread")`` ran serially in measurements here, and
its OpenMP map needs a CasADi built with OpenMP.)

Each run returns the metrics in :data:`METRICS` and the final state.

Step size. The fast law (eq. 46) places two closed-loop poles at
``-k_fast / sqrt(mu)`` and ``C1_fast / sqrt(mu)`` rad/s (-1000 and -10000 with
the paper's gains). RK4 is stable for real poles with ``h |lambda| < 2.78``;
the default step is ``2 / |lambda_max|`` capped at 2e-4 s, i.e. 2e-4 s for the
paper's gains. At that step the error at the horizon of the paper's ellipse
task agrees with SciPy's Radau and LSODA at rtol 1e-8 within 0.2 % over
k in [1, 10], C1 in [-100, -5] (``tests/test_sweep.py`` checks 2 %).

Plant uncertainty. The plant takes a vector ``theta`` of relative scale
factors, one per link for each entry of :data:`UNCERTAIN` (link mass, centre
of mass distance, link inertia, motor inertia, joint stiffness). ``theta = 1``
is the nominal plant; the law always uses the nominal parameters.
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import pickle
import subprocess
import tempfile
import threading
from dataclasses import dataclass, field, replace
from pathlib import Path

import casadi as ca
import numpy as np

from .config import Config, Gains
from .expressions import to_casadi
from .harness import CompileError, compiler
from .law import LawBuild, build_law, spd_solve
from .model import derive

#: Per-run outputs, in order.
#:
#: - ``error``: norm of the task error at the horizon (end-effector position
#:   error in m for ``end_effector`` tasks; link angle error in rad for
#:   ``joint_angle``; link rate error in rad/s for ``joint_velocity``; the
#:   constraint violation ``A q' - c`` for ``raw``);
#: - ``ise``: integral over the run of the squared task error norm;
#: - ``torque_cost``: integral of ``sum (u_i / limit)^2``;
#: - ``peak_torque``: largest applied ``|u_i|`` (N m);
#: - ``saturation_time``: time (s) during which some ``|u_raw_i|`` reached the limit;
#: - ``max_state``: largest ``|x_i|`` seen (rad, rad/s), for divergence detection.
METRICS = ("error", "ise", "torque_cost", "peak_torque", "saturation_time", "max_state")

#: Plant parameters that ``theta`` scales, each with one factor per link.
UNCERTAIN = ("mass", "com", "inertia", "motor_inertia", "stiffness")

#: A run counts as diverged if the state becomes non-finite or some |x_i| exceeds this.
DIVERGED_STATE = 1e4

#: Largest step (s) used even for slow fast-gains; measured accuracy bound, see module docstring.
MAX_STEP = 2e-4


#: Largest RK4 sub-step (s) of the plant between samples of a sampled-data loop. The
#: plant alone is not stiff; its fastest modes are the joint oscillations near
#: 300 rad/s for the paper's arm, so omega h <= 0.015.
MAX_PLANT_SUBSTEP = 5e-5


def fast_pole(model_stiffness, fast: Gains) -> float:
    """Magnitude (rad/s) of the fastest closed-loop pole the fast law places.

    With ``mu = 1 / min K`` the fast loop has poles at ``-k / sqrt(mu)`` and
    ``C1 / sqrt(mu)`` (fast time ``tau = t / sqrt(mu)``).
    """
    mu = 1.0 / float(np.min(model_stiffness))
    return max(abs(fast.k), abs(fast.C1)) / math.sqrt(mu)


def default_step(cfg: Config, task_name: str, fast: Gains | None = None) -> float:
    """Default RK4 step (s): ``2 / |lambda_fast|``, at most :data:`MAX_STEP`."""
    fast = fast or cfg.task(task_name).fast
    return min(MAX_STEP, 2.0 / fast_pole(cfg.arm.stiffness, fast))


# ---------------------------------------------------------------- symbolic pieces


def uncertain_plant(cfg: Config) -> ca.Function:
    """``(x, u, theta) -> x'``: the full plant with parameters scaled by ``theta``.

    ``theta`` has ``len(UNCERTAIN) * n`` entries, grouped by parameter
    (``theta[0:n]`` scales the masses, and so on). Link dynamics come from
    :func:`fjm_codegen.model.derive` on the scaled arm; the motor side is
    ``J q_m'' + K (q_m - q) = u``.
    """
    arm, n = cfg.arm, cfg.arm.n
    theta = ca.SX.sym("theta", len(UNCERTAIN) * n)
    scale = {name: [theta[j * n + i] for i in range(n)] for j, name in enumerate(UNCERTAIN)}
    scaled = replace(arm, **{name: tuple(getattr(arm, name)[i] * scale[name][i] for i in range(n))
                             for name in ("mass", "com", "inertia")})
    model = derive(scaled)
    q, dq = model.q, model.dq
    q_m, dq_m = ca.SX.sym("q_m", n), ca.SX.sym("dq_m", n)
    u = ca.SX.sym("u", n)
    x = ca.vertcat(q, dq, q_m, dq_m)
    K = ca.vertcat(*[arm.stiffness[i] * scale["stiffness"][i] for i in range(n)])
    J = ca.vertcat(*[arm.motor_inertia[i] * scale["motor_inertia"][i] for i in range(n)])
    spring = K * (q_m - q)
    ddq = spd_solve(model.D, spring - ca.mtimes(model.C, dq) - model.G)
    ddq_m = (u - spring) / J
    return ca.Function("uncertain_plant", [x, u, theta], [ca.cse(ca.vertcat(dq, ddq, dq_m, ddq_m))],
                       ["x", "u", "theta"], ["dx"])


def task_error(build: LawBuild) -> ca.Function:
    """``(t, x, p) -> e``: the task error vector whose norm is reported (see :data:`METRICS`)."""
    task, model, n = build.task, build.model, build.n
    t, x, p = build.t, build.x, build.p
    q, dq = x[:n], x[n:2 * n]

    def sx(exprs):
        return ca.vertcat(*[to_casadi(e.sym, {"t": t}) for e in exprs])

    if task.kind == "end_effector":
        e = model.end_effector(q) - sx((task.x_d, task.y_d))
    elif task.kind == "joint_angle":
        e = q - sx(task.q_d)
    elif task.kind == "joint_velocity":
        e = dq - sx(task.dq_d)
    else:
        e = build.constraint.phi
    # the law's q, dq symbols are the first 2n entries of x; phi is written in them
    return ca.Function("task_error", [t, x, p], [e], ["t", "x", "p"], ["e"])


# ---------------------------------------------------------------- the loop


@dataclass(frozen=True)
class LoopSpec:
    """Everything that defines a compiled closed loop (picklable, for remote workers).

    Parameters
    ----------
    config : Config
        Arm, tasks and pseudo-inverse options; the law uses these nominal values.
    task : str
        Task name.
    horizon : float
        Simulated time (s) after the law is switched on.
    rate : float or None
        Control rate (Hz) of a sampled-data loop; ``None`` for continuous control.
    step : float or None
        Largest RK4 step (s). ``None`` picks :func:`default_step` for a
        continuous loop and :data:`MAX_PLANT_SUBSTEP` for a sampled one, whose
        sample period is split into equal sub-steps no longer than this.
    fast : Gains or None
        Fast gains (fixed for the whole grid); ``None`` uses the task's.
    x0 : tuple or None
        Initial state; ``None`` is the arm at rest hanging down (all zeros).
    """

    config: Config
    task: str
    horizon: float = 2.0
    rate: float | None = None
    step: float | None = None
    fast: Gains | None = None
    x0: tuple[float, ...] | None = None

    def key(self) -> str:
        return hashlib.sha256(pickle.dumps(self)).hexdigest()[:16]


@dataclass
class ClosedLoop:
    """A closed loop over a fixed horizon, ready to evaluate many gain/plant points.

    Use :func:`closed_loop` to build one (cached per process).
    """

    spec: LoopSpec
    build: LawBuild
    step: float  # RK4 step (s)
    substeps: int  # RK4 steps per law evaluation (1 when continuous)
    n_periods: int  # number of folded periods
    step_function: ca.Function  # s -> s over one period, s = [x, t, accumulators, max_state, p, theta]
    run: ca.Function  # (p, theta) -> (metrics, x_final), symbolic
    _compiled: "_Library | None" = field(default=None, repr=False)
    _cache: dict = field(default_factory=dict, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _tmp: tempfile.TemporaryDirectory | None = field(default=None, repr=False)

    @property
    def n_theta(self) -> int:
        return len(UNCERTAIN) * self.build.n

    @property
    def gains(self) -> np.ndarray:
        """The gains ``[k_slow, C1_slow, k_fast, C1_fast]`` runs default to."""
        g = self.build.gains()
        if self.spec.fast is not None:
            g[2:] = (self.spec.fast.k, self.spec.fast.C1)
        return g

    def compiled(self) -> "_Library":
        """The run compiled from CasADi-generated C plus the threaded batch driver."""
        with self._lock:
            if self._compiled is None:
                self._tmp = tempfile.TemporaryDirectory(prefix="fjm-loop-")
                self._compiled = _compile(self.run, f"fjm_loop_{self.spec.key()}", Path(self._tmp.name))
            return self._compiled

    def evaluate(self, gains, theta=None, workers: int = 2) -> tuple[np.ndarray, np.ndarray]:
        """Run the closed loop at many points in compiled code.

        Parameters
        ----------
        gains : array (N, 4) or (4,)
            ``[k_slow, C1_slow, k_fast, C1_fast]`` per run.
        theta : array (N, n_theta) or (n_theta,), optional
            Plant scale factors per run (default: nominal plant).
        workers : int
            Threads that share the runs.

        Returns
        -------
        metrics : array (N, len(METRICS))
        x_final : array (N, 4n)
        """
        gains = np.ascontiguousarray(np.atleast_2d(np.asarray(gains, dtype=float)))
        count = gains.shape[0]
        if gains.shape[1] != 4:
            raise ValueError("gains must have 4 columns: k_slow, C1_slow, k_fast, C1_fast")
        if theta is None:
            theta = np.ones((count, self.n_theta))
        theta = np.ascontiguousarray(np.broadcast_to(np.atleast_2d(np.asarray(theta, dtype=float)),
                                                     (count, self.n_theta)))
        return self.compiled().batch(gains, theta, len(METRICS), 4 * self.build.n, workers)

    def diverged(self, metrics: np.ndarray, x_final: np.ndarray) -> np.ndarray:
        """Flag per run: non-finite state or some |x_i| above :data:`DIVERGED_STATE`."""
        metrics = np.atleast_2d(metrics)
        x_final = np.atleast_2d(x_final)
        bad = ~np.all(np.isfinite(x_final), axis=1) | ~np.all(np.isfinite(metrics), axis=1)
        return bad | (np.nan_to_num(metrics[:, METRICS.index("max_state")], nan=np.inf) > DIVERGED_STATE)

    def stability(self, x: np.ndarray, t: float, gains) -> float:
        """Frozen-time stability margin of the closed loop at state ``x`` and time ``t``.

        Continuous loop: the largest real part (rad/s) of the eigenvalues of the
        Jacobian of the plant driven by the unclipped law; stable if < 0.
        Sampled loop: ``rho - 1`` with ``rho`` the spectral radius of the
        Jacobian of one sample period's map; stable if < 0.
        """
        jac = self._jacobian()
        A = np.array(jac(x, t, gains), dtype=float)
        eig = np.linalg.eigvals(A)
        if self.spec.rate is None:
            return float(np.max(eig.real))
        return float(np.max(np.abs(eig)) - 1.0)

    def _jacobian(self) -> ca.Function:
        if "jacobian" not in self._cache:
            b = self.build
            theta1 = ca.DM.ones(self.n_theta)
            plant = uncertain_plant(self.spec.config)
            law = b.parametric()
            if self.spec.rate is None:
                dx = plant(b.x, law(b.t, b.x, b.p)[1], theta1)
                out = ca.jacobian(dx, b.x)
            else:
                u = law(b.t, b.x, b.p)[1]
                xk = b.x
                for _ in range(self.substeps):
                    xk = _rk4(lambda tt, xx: plant(xx, u, theta1), b.t, xk, self.step)
                out = ca.jacobian(xk, b.x)
            self._cache["jacobian"] = ca.Function("stability_jacobian", [b.x, b.t, b.p], [out])
        return self._cache["jacobian"]


_DRIVER = r"""
/* ---- batch driver: runs NAME at many points on POSIX threads ---- */
#include <pthread.h>
#include <stdlib.h>

typedef struct {
  long count, stride, first;
  const casadi_real *p, *theta;
  casadi_real *metrics, *x_final;
  long np, nth, nm, nx;
  int status;
} NAME_job;

static void* NAME_worker(void* data) {
  NAME_job* job = (NAME_job*) data;
  casadi_int sz_arg, sz_res, sz_iw, sz_w;
  const casadi_real** arg;
  casadi_real** res;
  casadi_int* iw;
  casadi_real* w;
  long i;
  NAME_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  arg = (const casadi_real**) malloc(sizeof(casadi_real*) * (size_t) (sz_arg + 1));
  res = (casadi_real**) malloc(sizeof(casadi_real*) * (size_t) (sz_res + 1));
  iw = (casadi_int*) malloc(sizeof(casadi_int) * (size_t) (sz_iw + 1));
  w = (casadi_real*) malloc(sizeof(casadi_real) * (size_t) (sz_w + 1));
  job->status = (!arg || !res || !iw || !w) ? -1 : 0;
  for (i = job->first; job->status == 0 && i < job->count; i += job->stride) {
    arg[0] = job->p + i * job->np;
    arg[1] = job->theta + i * job->nth;
    res[0] = job->metrics + i * job->nm;
    res[1] = job->x_final + i * job->nx;
    if (NAME(arg, res, iw, w, 0)) job->status = 1;
  }
  free(arg); free(res); free(iw); free(w);
  return 0;
}

CASADI_SYMBOL_EXPORT int NAME_batch(long count, const casadi_real* p, const casadi_real* theta,
                                    casadi_real* metrics, casadi_real* x_final,
                                    long np, long nth, long nm, long nx, int threads) {
  NAME_job jobs[64];
  pthread_t ids[64];
  int t, status = 0;
  if (threads < 1) threads = 1;
  if (threads > 64) threads = 64;
  for (t = 0; t < threads; ++t) {
    NAME_job job = {count, threads, t, p, theta, metrics, x_final, np, nth, nm, nx, 0};
    jobs[t] = job;
  }
  for (t = 1; t < threads; ++t)
    if (pthread_create(&ids[t], 0, NAME_worker, &jobs[t])) return -2;
  NAME_worker(&jobs[0]);
  for (t = 1; t < threads; ++t) pthread_join(ids[t], 0);
  for (t = 0; t < threads; ++t) if (jobs[t].status) status = jobs[t].status;
  return status;
}
"""


class _Library:
    """A compiled closed loop: ctypes handle of ``NAME_batch``."""

    def __init__(self, path: Path, name: str):
        self.path = path
        self._lib = ctypes.CDLL(str(path))
        self._batch = getattr(self._lib, f"{name}_batch")
        dbl = ctypes.POINTER(ctypes.c_double)
        self._batch.argtypes = [ctypes.c_long, dbl, dbl, dbl, dbl] + [ctypes.c_long] * 4 + [ctypes.c_int]
        self._batch.restype = ctypes.c_int

    def batch(self, gains, theta, nm, nx, workers):
        count = gains.shape[0]
        metrics = np.zeros((count, nm))
        x_final = np.zeros((count, nx))
        dbl = ctypes.POINTER(ctypes.c_double)
        status = self._batch(count, gains.ctypes.data_as(dbl), theta.ctypes.data_as(dbl),
                             metrics.ctypes.data_as(dbl), x_final.ctypes.data_as(dbl),
                             gains.shape[1], theta.shape[1], nm, nx, int(workers))
        if status:
            raise RuntimeError(f"compiled closed loop failed (status {status})")
        return metrics, x_final


def _compile(run: ca.Function, name: str, build_dir: Path) -> _Library:
    fn = ca.Function(name, run.mx_in(), run.call(run.mx_in()), run.name_in(), run.name_out())
    gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    gen.add(fn)
    gen.generate(str(build_dir) + "/")
    src = build_dir / f"{name}.c"
    src.write_text(src.read_text() + _DRIVER.replace("NAME", name))
    lib = build_dir / f"lib{name}.so"
    cmd = [*compiler(), "-O2", "-fPIC", "-shared", "-pthread", str(src), "-o", str(lib), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise CompileError(f"{' '.join(cmd)}\n{proc.stderr}")
    return _Library(lib, name)


def _rk4(f, t, x, h):
    k1 = f(t, x)
    k2 = f(t + h / 2, x + h / 2 * k1)
    k3 = f(t + h / 2, x + h / 2 * k2)
    k4 = f(t + h, x + h * k3)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


_CACHE: dict[str, ClosedLoop] = {}
_CACHE_LOCK = threading.Lock()


def closed_loop(spec: LoopSpec) -> ClosedLoop:
    """The :class:`ClosedLoop` of ``spec``, built once per process (compiled on first use)."""
    key = spec.key()
    with _CACHE_LOCK:
        if key not in _CACHE:
            _CACHE[key] = _build(spec)
        return _CACHE[key]


def _build(spec: LoopSpec) -> ClosedLoop:
    cfg = spec.config
    task = cfg.task(spec.task)
    if spec.fast is not None:
        cfg = cfg.with_gains(spec.task, fast=spec.fast)
    if not (math.isfinite(spec.horizon) and spec.horizon > 0):
        raise ValueError(f"horizon must be a positive number of seconds, got {spec.horizon!r}")
    build = build_law(derive(cfg.arm), cfg.task(spec.task), cfg.pinv)
    n, limit = build.n, cfg.arm.torque_limit
    if spec.step is not None:
        h_max = spec.step
    elif spec.rate is None:
        h_max = default_step(cfg, task.name, spec.fast)
    else:  # open-loop plant between samples: not stiff, resolve the joint oscillations
        h_max = MAX_PLANT_SUBSTEP
    if not (math.isfinite(h_max) and h_max > 0):
        raise ValueError(f"step must be a positive number of seconds, got {h_max!r}")
    if spec.rate is None:
        n_periods = max(1, math.ceil(spec.horizon / h_max - 1e-9))
        period = spec.horizon / n_periods
        substeps, h = 1, period
    else:
        if not (math.isfinite(spec.rate) and spec.rate > 0):
            raise ValueError(f"rate must be a positive number of Hz, got {spec.rate!r}")
        period = 1.0 / spec.rate
        n_periods = max(1, round(spec.horizon / period))
        substeps = max(1, math.ceil(period / h_max - 1e-9))
        h = period / substeps

    law = build.parametric()
    plant = uncertain_plant(cfg)
    err = task_error(build)
    x = ca.SX.sym("x", 4 * n)
    t = ca.SX.sym("t")
    acc = ca.SX.sym("acc", 4)  # ise, torque_cost, peak_torque, saturation_time
    max_state = ca.SX.sym("max_state")
    p = ca.SX.sym("p", 4)
    theta = ca.SX.sym("theta", len(UNCERTAIN) * n)

    u0, u_raw0 = law(t, x, p)
    e0 = err(t, x, p)
    if spec.rate is None:
        x_next = _rk4(lambda tt, xx: plant(xx, law(tt, xx, p)[0], theta), t, x, h)
    else:  # zero-order hold of the torque over the period
        x_next = x
        for i in range(substeps):
            x_next = _rk4(lambda tt, xx: plant(xx, u0, theta), t + i * h, x_next, h)
    # left Riemann sums over the period: the torque is what is applied at its start
    acc_next = ca.vertcat(
        acc[0] + period * ca.sumsqr(e0),
        acc[1] + period * ca.sumsqr(u0 / limit),
        ca.fmax(acc[2], ca.mmax(ca.fabs(u0))),
        acc[3] + period * (ca.mmax(ca.fabs(u_raw0)) >= limit),
    )
    max_next = ca.fmax(max_state, ca.mmax(ca.fabs(x_next)))
    # p and theta ride along in the folded state, so that each run needs no per-period copies
    s = ca.vertcat(x, t, acc, max_state, p, theta)
    s_next = ca.vertcat(x_next, t + period, acc_next, max_next, p, theta)
    step_fn = ca.Function("period", [s], [ca.cse(s_next)], ["s"], ["s_next"])

    x0 = np.zeros(4 * n) if spec.x0 is None else np.asarray(spec.x0, dtype=float)
    if x0.shape != (4 * n,):
        raise ValueError(f"x0 must have {4 * n} entries")
    P = ca.MX.sym("p", 4)
    TH = ca.MX.sym("theta", len(UNCERTAIN) * n)
    s0 = ca.vertcat(ca.DM(x0), 0, ca.DM.zeros(4), float(np.max(np.abs(x0))), P, TH)
    s_end = step_fn.fold(n_periods)(s0)
    x_end, t_end = s_end[:4 * n], s_end[4 * n]
    e_end = err.call([t_end, x_end, P])[0]
    metrics = ca.vertcat(ca.norm_2(e_end), s_end[4 * n + 1:4 * n + 5], s_end[4 * n + 5])
    run = ca.Function("run", [P, TH], [metrics, x_end], ["p", "theta"], ["metrics", "x_final"])
    return ClosedLoop(spec=spec, build=build, step=h, substeps=substeps, n_periods=n_periods,
                      step_function=step_fn, run=run)
