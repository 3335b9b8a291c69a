"""Closed loops for grids of gains and plants: the law with its gains as inputs, on the loop engine.

A run starts the law at ``t = 0`` from a state ``x0`` (by default the arm at
rest, hanging straight down) and runs the full 4n-state plant of eqs (3)-(4)
up to the horizon in :class:`fjm_codegen.sim.loop.Engine`, the one loop engine of
the project. Three ways of closing the loop:

- continuous (``rate=None``, no loop model): the law is evaluated at every
  stage of a fixed-step classical Runge-Kutta (RK4) method, as in the paper's
  simulations;
- sampled data (``rate`` in Hz): the ideal sampled loop, the law evaluated on
  the exact state at the sample instants and its torque held (zero-order
  hold) while the plant is integrated with RK4 sub-steps;
- a loop model (``loop``): the sampled loop with delay, encoders, estimated
  rates, noise and torque effects (:class:`fjm_codegen.config.schema.LoopModel`).

The law is printed once with its gains ``[k_slow, C1_slow, k_fast, C1_fast]``
as a run-time parameter, so one compiled library evaluates any grid of gains
(and of plant scale factors ``theta``) on POSIX threads. Each run returns the
metrics in :data:`METRICS` and the final state.

Step size. The fast law (eq. 46) places two closed-loop poles at
``-k_fast / sqrt(mu)`` and ``C1_fast / sqrt(mu)`` rad/s (-1000 and -10000 with
the paper's gains). RK4 is stable for real poles with ``h |lambda| < 2.78``;
the default step is ``2 / |lambda_max|`` capped at 2e-4 s, i.e. 2e-4 s for the
paper's gains. At that step the error at the horizon of the paper's ellipse
task agrees with SciPy's Radau and LSODA at rtol 1e-8 within 0.2 % over
k in [1, 10], C1 in [-100, -5] (``tests/test_sweep.py`` checks 2 %).

Plant. The plant is the config's arm unless ``plant`` names another
(:class:`~fjm_codegen.config.schema.Arm`); its parameters are scaled by ``theta``
(:data:`fjm_codegen.model.plant.UNCERTAIN`), ``theta = 1`` being that arm. The law
always uses the config's nominal parameters; a task with a run-time payload
is evaluated with the payload it is told set to zero (the plant carries none).
Tasks with run-time inputs need a reference and are run by
:func:`fjm_codegen.sim.simulate.simulate` (``reference=``), not by these grids.
"""

from __future__ import annotations

import hashlib
import math
import pickle
import threading
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from fjm_codegen.config.schema import Arm, Config, Gains, LoopModel
from fjm_codegen.law.uk import LawBuild, build_law
from fjm_codegen.model.planar import derive
from fjm_codegen.model.plant import UNCERTAIN, plant_function
from fjm_codegen.sim.loop import (
    METRICS,
    Engine,
    engine,
    law_controller,
    task_error_function,
)
from fjm_codegen.sim.scenario import Scenario, run_loop

#: Largest step (s) used even for slow fast-gains; measured accuracy bound, see module docstring.
MAX_STEP = 2e-4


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


def uncertain_plant(cfg: Config, plant: Arm | None = None) -> ca.Function:
    """``(x, u, theta) -> x'``: :func:`fjm_codegen.model.plant.plant_function` of ``plant`` (default: the config's arm)."""
    return plant_function(plant or cfg.arm)


# ---------------------------------------------------------------- the loop


def grid_key(sc: Scenario) -> str:
    """What a compiled grid loop depends on: the fields of the scenario that the runs share."""
    parts = (sc.config, sc.task, sc.horizon, sc.loop.rate, sc.loop.model, sc.numerics.step,
             sc.controller.uk_gains(), sc.x0, sc.plant.arm,  # the gains: the defaults of the runs
             sc.loop.plant_delay, sc.loop.delay_jitter)
    return hashlib.sha256(pickle.dumps(parts)).hexdigest()[:16]


@dataclass
class ClosedLoop:
    """A closed loop over a fixed horizon, ready to evaluate many gain/plant points.

    Use :func:`closed_loop` to build one (cached per process).
    """

    scenario: Scenario
    build: LawBuild
    step: float  # RK4 step (s)
    substeps: int  # RK4 steps per law evaluation (1 when continuous)
    n_periods: int  # number of periods (law evaluations)
    engine: Engine
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def n_theta(self) -> int:
        return len(UNCERTAIN) * self.build.n

    @property
    def gains(self) -> np.ndarray:
        """The gains ``[k_slow, C1_slow, k_fast, C1_fast]`` runs default to."""
        g = self.build.gains()
        override = self.scenario.controller.uk_gains()
        if override is not None:
            g[:] = (override[0].k, override[0].C1, override[1].k, override[1].C1)
        return g

    def _options(self, seed: int | None = None, encoder_noise: float = 0.0) -> dict:
        sc = self.scenario
        if sc.sample_rate is None:
            return dict(step=self.step)
        out = dict(rate=None if sc.loop.model else sc.loop.rate, loop=run_loop(sc.loop.model, encoder_noise),
                   substeps=self.substeps, seed=seed)
        if sc.loop.plant_delay is not None or sc.loop.delay_jitter:  # the plant's true delay (the engine's option)
            out.update(plant_delay=sc.loop.plant_delay, delay_jitter=sc.loop.delay_jitter)
        return out

    def evaluate(self, gains, theta=None, workers: int = 2, *, seed: int | None = None,
                 encoder_noise: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Run the closed loop at many points in compiled code.

        Parameters
        ----------
        gains : array (N, 4) or (4,)
            ``[k_slow, C1_slow, k_fast, C1_fast]`` per run.
        theta : array (N, n_theta) or (n_theta,), optional
            Plant scale factors per run, optionally followed by unknown motor
            friction (:func:`fjm_codegen.model.plant.full_theta`; default: the plant as configured).
        workers : int
            Threads that share the runs.
        seed : int, optional
            Noise seed of the first run (run ``i`` uses ``seed + i``; default: the loop model's).
        encoder_noise : float
            White noise (rad) on the measured angles on top of the loop model's; the controller is
            still the one built for the loop model (see :meth:`fjm_codegen.sim.scenario.Loop.run_model`).

        Returns
        -------
        metrics : array (N, len(METRICS))
        x_final : array (N, 4n)
        """
        gains = np.ascontiguousarray(np.atleast_2d(np.asarray(gains, dtype=float)))
        if gains.shape[1] != 4:
            raise ValueError("gains must have 4 columns: k_slow, C1_slow, k_fast, C1_fast")
        x0 = None if self.scenario.x0 is None else np.asarray(self.scenario.x0, dtype=float)
        return self.engine.batch(self._p(gains), theta, y0=x0, horizon=self.scenario.horizon, workers=workers,
                                 **self._options(seed, encoder_noise))

    def _p(self, gains: np.ndarray) -> np.ndarray:
        """The engine's ``p`` for rows of gains: a law with a payload input is told none (zeros appended)."""
        gains = np.atleast_2d(gains)
        extra = self.engine.np - 4
        return np.hstack([gains, np.zeros((gains.shape[0], extra))]) if extra > 0 else gains

    def trajectory(self, gains=None, theta=None, stride: int = 1) -> dict:
        """One run with its trajectory (see :meth:`fjm_codegen.sim.loop.Engine.run`)."""
        gains = self.gains if gains is None else np.asarray(gains, dtype=float)
        x0 = np.zeros(4 * self.build.n) if self.scenario.x0 is None else np.asarray(self.scenario.x0, dtype=float)
        return self.engine.run(x0, horizon=self.scenario.horizon, p=self._p(gains)[0], theta=theta, stride=stride,
                               **self._options())

    def diverged(self, metrics: np.ndarray, x_final: np.ndarray) -> np.ndarray:
        """Flag per run: the run stopped diverging, or its state or metrics are not finite."""
        metrics = np.atleast_2d(metrics)
        x_final = np.atleast_2d(x_final)
        bad = ~np.all(np.isfinite(x_final), axis=1) | ~np.all(np.isfinite(metrics), axis=1)
        return bad | (metrics[:, METRICS.index("diverged_at")] >= 0)

    def stability(self, x: np.ndarray, t: float, gains) -> float:
        """Frozen-time stability margin of the closed loop at state ``x`` and time ``t``.

        Continuous loop: the largest real part (rad/s) of the eigenvalues of the
        Jacobian of the plant driven by the unclipped law; stable if < 0.
        Sampled loop: ``rho - 1`` with ``rho`` the spectral radius of the
        Jacobian of one sample period's map (exact state, no delay); stable if < 0.
        """
        jac = self._jacobian()
        A = np.array(jac(x, t, gains), dtype=float)
        eig = np.linalg.eigvals(A)
        if self.scenario.sample_rate is None:
            return float(np.max(eig.real))
        return float(np.max(np.abs(eig)) - 1.0)

    def _jacobian(self) -> ca.Function:
        if "jacobian" not in self._cache:
            b = self.build
            theta1 = ca.DM.ones(self.n_theta)
            plant = uncertain_plant(self.scenario.config, self.scenario.plant.arm)
            law = b.parametric()
            told = [ca.DM.zeros(3)] if b.payload is not None else []  # no payload (module notes)
            if self.scenario.sample_rate is None:
                dx = plant(b.x, law(b.t, b.x, b.p, *told)[1], theta1)
                out = ca.jacobian(dx, b.x)
            else:
                u = law(b.t, b.x, b.p, *told)[1]
                xk = b.x
                for _ in range(self.substeps):
                    xk = _rk4(lambda tt, xx: plant(xx, u, theta1), b.t, xk, self.step)
                out = ca.jacobian(xk, b.x)
            self._cache["jacobian"] = ca.Function("stability_jacobian", [b.x, b.t, b.p], [out])
        return self._cache["jacobian"]


def _rk4(f, t, x, h):
    k1 = f(t, x)
    k2 = f(t + h / 2, x + h / 2 * k1)
    k3 = f(t + h / 2, x + h / 2 * k2)
    k4 = f(t + h, x + h * k3)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


_CACHE: dict[str, ClosedLoop] = {}
_CACHE_LOCK = threading.Lock()


def closed_loop(sc: Scenario) -> ClosedLoop:
    """The :class:`ClosedLoop` of scenario ``sc``, built once per process (compiled on build).

    The runs share the scenario's config, task, horizon, rate or loop model,
    step, initial state and plant arm; each run brings its gains and plant
    scale factors (the scenario's ``fast`` gains are the default fast ones).
    """
    key = grid_key(sc)
    with _CACHE_LOCK:
        found = _CACHE.get(key)
    if found is None:
        found = _build(sc)
        with _CACHE_LOCK:
            found = _CACHE.setdefault(key, found)
    return found


def law_engine(config: Config, task: str, plant: Arm | None = None,
               loop: LoopModel | None = None) -> tuple[LawBuild, Engine]:
    """The law of ``task`` (gains as a run-time input) on the loop engine, for ``plant`` (default: the arm).

    With a ``loop`` the controller is the stateful one ``generate --loop``
    emits for it (estimator, delay predictor), printed with its gains as a
    run-time input; without, the bare law on the exact state.
    """
    task_obj = config.task(task)
    if task_obj.inputs:
        raise ValueError(f"task {task} takes its reference at run time ({', '.join(task_obj.inputs)}): "
                         f"gain grids and tuning need a task with its own reference")
    if loop is not None and task_obj.runtime:
        raise ValueError(f"task {task} takes run-time parameters ({', '.join(task_obj.runtime)}): "
                         f"through a loop model its stateful controller is not built with run-time gains")
    build = build_law(derive(config.arm), task_obj, config.pinv)
    plant = plant or config.arm
    err = task_error_function(derive(config.arm), config.task(task))
    if loop is not None:
        from fjm_codegen.codegen.emit import emit_controller
        from fjm_codegen.law.estimator import design

        def make():
            emitted = emit_controller(build, "double", config.source, estimator=design(config.arm, loop),
                                      tunable=True)
            return Engine(plant, err, source=emitted, limits=config.arm.torque_limit, label="uk-loop", task=task)
        return build, engine(("loop-law", config.arm, config.task(task), config.pinv, plant, loop), make)
    made = engine(("law", config.arm, config.task(task), config.pinv, plant),
                  lambda: Engine(plant, err, controller=law_controller(build), limits=config.arm.torque_limit,
                                 label="uk", task=task))
    return build, made


def _build(sc: Scenario) -> ClosedLoop:
    cfg = sc.config
    task = cfg.task(sc.task)
    rate = sc.sample_rate
    if sc.numerics.step is not None:
        h_max = sc.numerics.step
    elif rate is None:
        h_max = default_step(cfg, task.name, sc.fast_default)
    else:  # open-loop plant between samples: not stiff, resolve the joint oscillations
        from fjm_codegen.sim.loop import MAX_SUBSTEP
        h_max = MAX_SUBSTEP
    if rate is None:
        n_periods = max(1, math.ceil(sc.horizon / h_max - 1e-9))
        substeps, h = 1, sc.horizon / n_periods
    else:
        period = 1.0 / rate
        n_periods = max(1, int(math.floor(sc.horizon * rate + 1e-9)))
        substeps = max(1, math.ceil(period / h_max - 1e-9))
        h = period / substeps
    build, eng = law_engine(cfg, sc.task, sc.plant.arm, sc.loop.model)
    return ClosedLoop(scenario=sc, build=build, step=h, substeps=substeps, n_periods=n_periods, engine=eng)
