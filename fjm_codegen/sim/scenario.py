"""One closed-loop run as one value: the plant, the controller, the loop, the reference, the horizon.

Every closed-loop command builds a :class:`Scenario` and the loop engine runs
it: :func:`fjm_codegen.sim.simulate.simulate` takes one, the gain grids of
:mod:`fjm_codegen.design.closed_loop` (sweeps, Monte-Carlo, the tuner) take one as the
base of their points, and the report builds one per run. A new effect of the
plant or of the loop is a field of one of the groups here, and a keyword of
:meth:`Scenario.replace` at once.

The groups:

- :class:`Plant`: the arm that is simulated, its parameter scale factors, a
  payload and when it is picked up;
- :class:`Controller`: the task's U-K law with its gains, the paper's PID
  baseline, or a given C build;
- :class:`Loop`: an ideal sampled loop at a rate, or a loop model (delay,
  encoders, noise, torque effects), and injected faults;
- :class:`Numerics`: the backend and the integrator's settings;
- :class:`Output`: the spacing of the rows and the progress bar.

A scenario is frozen and picklable (a Dask worker gets one whole). Build one
from flat keywords with :meth:`Scenario.of`::

    sc = Scenario.of(config, "ellipse", loop="fci", horizon=10.0, theta=theta)
    sc.replace(dropout=(3.0, 2000)).horizon
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fjm_codegen.config.schema import Arm, Config, Gains, LoopModel
from fjm_codegen.sim.pid import FEEDBACKS

BACKENDS = ("c", "numpy")
CONTROLLERS = ("uk", "pid", "build")

class ScenarioError(ValueError):
    """A field of a scenario that cannot be run: ``str`` is ``"field: what is wrong"``."""

    def __init__(self, field: str, text: str):
        super().__init__(f"{field}: {text}")
        self.field, self.text = field, text

    def option(self) -> str:
        """The message as the command line names the field: ``--horizon: must be ...``."""
        return f"--{self.field.replace('_', '-')}: {self.text}"


#: Default tolerances of the continuous mode.
RTOL, ATOL = 1e-8, 1e-10


@dataclass(frozen=True)
class Plant:
    """The arm that is simulated.

    Attributes
    ----------
    arm : Arm or None
        The simulated arm when it is not the controller's own (same number of links).
    theta : tuple of float or None
        Scale factors of the plant's parameters (:data:`fjm_codegen.model.plant.UNCERTAIN`); 1 is the arm itself.
    payload : (float, float, float) or None
        ``(mass kg, centre m, inertia kg m^2)`` of a body on the last link.
    payload_at : float or None
        The plant picks the payload up at this time (s); before it, it carries none.
    payload_told : bool
        A controller with a run-time payload (``runtime = ["payload"]``) is told it through ``p[]``.
    """

    arm: Arm | None = None
    theta: tuple[float, ...] | None = None
    payload: tuple[float, float, float] | None = None
    payload_at: float | None = None
    payload_told: bool = True


@dataclass(frozen=True)
class Controller:
    """What closes the loop.

    Attributes
    ----------
    kind : {"uk", "pid", "build"}
        The task's U-K law emitted as C; the paper's PID baseline; or a given C build.
    gains : tuple or None
        ``"uk"``: ``(Gains slow, Gains fast)`` in place of the task's; ``"pid"``: a
        :class:`~fjm_codegen.sim.pid.PidGains` (default: the paper's).
    pid_feedback : {"motor", "link"}
        Which angles the PID feeds back.
    build : path or EmittedController or None
        ``"build"``: a folder holding one generated pair, the header of one build, or an emitted controller.
    stateless : bool
        Through a loop model: run the stateless controller (rates by backward
        differences, no delay compensation) instead of the stateful one.
    runtime_gains : bool
        The stateful U-K controller printed with its gains as run-time parameters, as the batch runs of
        sweeps, tuning and ensembles run it (:func:`fjm_codegen.design.closed_loop.law_engine`), instead of
        compiled in as ``generate --loop`` emits it. The two prints round differently, and encoder
        quantisation can carry that to other encoder steps; with this a run repeats a batch run exactly.
    """

    kind: str = "uk"
    gains: Any = None
    pid_feedback: str = "motor"
    build: Any = None
    stateless: bool = False
    runtime_gains: bool = False

    @classmethod
    def of(cls, controller: Any = "uk", **fields) -> "Controller":
        """From the ``controller=`` of :func:`~fjm_codegen.sim.simulate.simulate`: ``"uk"``, ``"pid"`` or a build."""
        if isinstance(controller, Controller):
            return dataclasses.replace(controller, **fields)
        if isinstance(controller, str) and controller in ("uk", "pid"):
            return cls(kind=controller, **fields)
        if isinstance(controller, (str, Path)) and not Path(controller).exists():
            raise ValueError(f"controller must be 'uk', 'pid', a directory or an EmittedController, "
                             f"got {controller!r}")
        return cls(kind="build", build=controller, **fields)

    def uk_gains(self) -> tuple[Gains, Gains] | None:
        """The U-K gains override as ``(slow, fast)``, or None."""
        g = self.gains
        if g is None:
            return None
        if isinstance(g, (tuple, list)) and len(g) == 2 and all(isinstance(v, Gains) for v in g):
            return tuple(g)
        values = np.asarray(g, dtype=float).reshape(-1)
        if values.size != 4:
            raise ValueError("U-K gains are (Gains slow, Gains fast) or [k_slow, C1_slow, k_fast, C1_fast]")
        return Gains(values[0], values[1]), Gains(values[2], values[3])


@dataclass(frozen=True)
class Loop:
    """How the controller meets the plant.

    Attributes
    ----------
    rate : float or None
        Control rate (Hz) of the ideal sampled loop (exact state, no delay); None: continuous.
    model : LoopModel or None
        A loop model (rate, delay, encoders, velocity source, noise, torque effects); it sets the rate.
    dropout : (float, int) or None
        ``(t0, count)``: the ``count`` measurements from ``t0`` on are not finite.
    encoder_noise : float
        White noise (rad) on every measured angle on top of the loop model's, which the controller is not built
        for (an uncertain plant's, :class:`fjm_codegen.config.uncertainty.Uncertainty`).
    noise_seed : int or None
        Seed of the run's measurement noise (default: the loop model's ``seed``).
    plant_delay : int or None
        The true delay (samples, 0 to 3) with which the torque reaches the plant, when it differs from
        the loop model's (which the controller is built for); None: the model's.
    delay_jitter : bool
        The torque reaches the plant ``plant_delay`` or ``plant_delay + 1`` samples late, drawn each
        sample (probability 1/2, seeded by the loop's seed).
    """

    rate: float | None = None
    model: LoopModel | None = None
    dropout: tuple[float, int] | None = None
    plant_delay: int | None = None
    delay_jitter: bool = False
    encoder_noise: float = 0.0
    noise_seed: int | None = None

    def run_model(self) -> LoopModel | None:
        """The loop model as the run sees it: with :attr:`encoder_noise` added to its noise (the two independent
        white noises as one of standard deviation ``hypot(noise, encoder_noise)``); the controller stays the
        one built for :attr:`model`."""
        return run_loop(self.model, self.encoder_noise)

    @property
    def sample_rate(self) -> float | None:
        """The control rate (Hz) of the run, None when continuous."""
        return self.model.rate if self.model is not None else self.rate


@dataclass(frozen=True)
class Numerics:
    """How the run is computed.

    Attributes
    ----------
    backend : {"c", "numpy"}
        The loop engine (compiled C), or the NumPy reference with a NumPy plant (ideal loops only).
    substeps : int or None
        RK4 steps per sample of a sampled run (default: a step of at most ``fjm_codegen.sim.loop.MAX_SUBSTEP``).
    step : float or None
        Largest RK4 step (s) of the gain grids' runs (:mod:`fjm_codegen.design.closed_loop`).
    rtol, atol : float
        Tolerances of the continuous mode (and of the NumPy sampled mode).
    method : str
        SciPy integrator of the continuous mode.
    """

    backend: str = "c"
    substeps: int | None = None
    step: float | None = None
    rtol: float = RTOL
    atol: float = ATOL
    method: str = "LSODA"


@dataclass(frozen=True)
class Output:
    """What a run gives back besides its metrics.

    Attributes
    ----------
    dt : float or None
        Spacing of the rows (s): default every sample, or 1 ms when continuous.
    progress : bool
        A progress bar (NumPy backend; only on a terminal).
    """

    dt: float | None = None
    progress: bool = False


def run_loop(loop: LoopModel | None, encoder_noise: float = 0.0) -> LoopModel | None:
    """``loop`` with ``encoder_noise`` (rad) more white noise on its measured angles (see :meth:`Loop.run_model`)."""
    if loop is None or not encoder_noise:
        return loop
    return dataclasses.replace(loop, noise=math.hypot(loop.noise, encoder_noise))


def _keywords() -> dict[str, tuple[str | None, str]]:
    table: dict[str, tuple[str | None, str]] = {}
    for group, cls in (("plant", Plant), ("controller", Controller), ("loop", Loop), ("numerics", Numerics),
                       ("output", Output)):
        for f in dataclasses.fields(cls):
            table[f.name] = (group, f.name)
    for name in ("reference", "horizon", "x0"):
        table[name] = (None, name)
    # names whose flat spelling differs from the field's
    table.pop("arm"), table.pop("model"), table.pop("dt"), table.pop("kind"), table.pop("build")
    table.update(plant=("plant", "arm"), loop=("loop", "model"), output_dt=("output", "dt"))
    return table


#: Flat keyword -> (group, field) for :meth:`Scenario.replace`; a group of None is a field of the scenario itself.
KEYWORDS: dict[str, tuple[str | None, str]] = _keywords()


@dataclass(frozen=True)
class Scenario:
    """A closed-loop run of ``task`` of ``config`` (see the module notes).

    Attributes
    ----------
    config : Config
        The controller's arm, tasks, pseudo-inverse options and loop models.
    task : str
        The task's name.
    controller, plant, loop, numerics, output
        The groups (:class:`Controller`, :class:`Plant`, :class:`Loop`, :class:`Numerics`, :class:`Output`).
    reference : ReferenceSignal or None
        The run-time inputs of a task that declares them (:mod:`fjm_codegen.sim.signals`).
    horizon : float
        Simulated time (s) from ``t = 0``.
    x0 : tuple of float or None
        Initial plant state ``[q, q', q_m, q_m']``; None is the arm at rest hanging down.
    """

    config: Config
    task: str
    controller: Controller = field(default_factory=Controller)
    plant: Plant = field(default_factory=Plant)
    loop: Loop = field(default_factory=Loop)
    reference: Any = None
    horizon: float = 10.0
    x0: tuple[float, ...] | None = None
    numerics: Numerics = field(default_factory=Numerics)
    output: Output = field(default_factory=Output)

    def __post_init__(self):
        self.config.task(self.task)  # an unknown task is bad input
        h = self.horizon
        if not (isinstance(h, (int, float)) and not isinstance(h, bool) and math.isfinite(h) and h > 0):
            raise ScenarioError("horizon", f"must be a positive number of seconds, got {h!r}")
        object.__setattr__(self, "horizon", float(h))
        rate = self.loop.rate
        if rate is not None and not (math.isfinite(rate) and rate > 0):
            raise ScenarioError("rate", f"must be a positive number of Hz, got {rate!r}")
        s = self.numerics.substeps
        if s is not None and (int(s) != s or s < 1):
            raise ScenarioError("substeps", f"must be a positive integer, got {s!r}")
        step = self.numerics.step
        if step is not None and not (math.isfinite(step) and step > 0):
            raise ScenarioError("step", f"must be positive, got {step!r}")
        dt = self.output.dt
        if dt is not None and not (math.isfinite(dt) and dt > 0):
            raise ScenarioError("output_dt", f"must be positive, got {dt!r}")
        if self.numerics.backend not in BACKENDS:
            raise ScenarioError("backend", f"must be one of {BACKENDS}, got {self.numerics.backend!r}")
        if self.controller.kind not in CONTROLLERS:
            raise ScenarioError("controller", f"must be one of {CONTROLLERS}, got {self.controller.kind!r}")
        if self.controller.pid_feedback not in FEEDBACKS:
            raise ScenarioError("pid_feedback", f"must be one of {FEEDBACKS}, got {self.controller.pid_feedback!r}")
        n = self.config.arm.n
        if self.x0 is not None:
            x0 = tuple(float(v) for v in np.asarray(self.x0, dtype=float).reshape(-1))
            if len(x0) != 4 * n:
                raise ScenarioError("x0", f"must have {4 * n} entries")
            object.__setattr__(self, "x0", x0)
        if self.plant.arm is not None and self.plant.arm.n != n:
            raise ScenarioError("plant", f"the plant has {self.plant.arm.n} links, the controller's arm {n}")
        if self.plant.theta is not None:
            object.__setattr__(self, "plant", dataclasses.replace(
                self.plant, theta=tuple(float(v) for v in np.asarray(self.plant.theta, dtype=float).reshape(-1))))

    # ------------------------------------------------------------ building

    @classmethod
    def of(cls, config: Config, task: str, controller: Any = "uk", **changes) -> "Scenario":
        """A scenario from flat keywords (:data:`KEYWORDS`: ``rate``, ``loop``, ``plant``, ``theta``, ...).

        ``loop`` may name one of ``config.loops``; ``fast`` sets the fast gains
        runs default to (the slow ones stay the task's); ``controller`` is
        ``"uk"``, ``"pid"`` or a build (:meth:`Controller.of`).
        """
        return cls(config, task, controller=Controller.of(controller)).replace(**changes)

    def replace(self, **changes) -> "Scenario":
        """A copy with fields changed, by their flat names (:data:`KEYWORDS`) or by group."""
        top: dict[str, Any] = {}
        groups: dict[str, dict[str, Any]] = {}
        for name, value in changes.items():
            if name == "controller" and isinstance(value, Controller):
                top["controller"] = value
                continue
            if name == "controller":  # "uk", "pid" or a build; the other controller fields are kept
                top["controller"] = Controller.of(value, **{f.name: getattr(self.controller, f.name)
                                                            for f in dataclasses.fields(Controller)
                                                            if f.name not in ("kind", "build")})
                continue
            if name in ("numerics", "output") or (name == "loop" and isinstance(value, Loop)) \
                    or (name == "plant" and isinstance(value, Plant)):
                top[name] = value
                continue
            if name == "fast":
                slow = (self.controller.uk_gains() or (self.config.task(self.task).slow, None))[0]
                groups.setdefault("controller", {})["gains"] = None if value is None else (slow, value)
                continue
            if name not in KEYWORDS:
                raise TypeError(f"Scenario has no field {name!r}")
            group, fname = KEYWORDS[name]
            if name == "loop" and isinstance(value, str):
                value = self.config.loop(value)
            if group is None:
                top[fname] = value
            else:
                groups.setdefault(group, {})[fname] = value
        base = dataclasses.replace(self, **top) if top else self
        parts = {g: dataclasses.replace(getattr(base, g), **v) for g, v in groups.items()}
        return dataclasses.replace(base, **parts) if parts else base

    # ------------------------------------------------------------ views

    @property
    def task_obj(self):
        """The task, with the controller's U-K gains if it overrides them."""
        g = self.controller.uk_gains() if self.controller.kind == "uk" else None
        if g is None:
            return self.config.task(self.task)
        return self.config.with_gains(self.task, *g).task(self.task)

    @property
    def fast_default(self) -> Gains | None:
        """The fast gains the controller's override sets (None: the task's)."""
        g = self.controller.uk_gains()
        return None if g is None else g[1]

    @property
    def plant_arm(self) -> Arm:
        """The simulated arm."""
        return self.plant.arm or self.config.arm

    @property
    def sample_rate(self) -> float | None:
        return self.loop.sample_rate

    @property
    def initial_state(self) -> np.ndarray:
        n = self.config.arm.n
        return np.zeros(4 * n) if self.x0 is None else np.asarray(self.x0, dtype=float)

    def only(self, allowed: set[str], user: str) -> None:
        """Refuse a scenario that sets a flat field (:data:`KEYWORDS`) outside ``allowed``: ``user`` does not use it."""
        default = Scenario(self.config, self.task)
        for name, (group, fname) in KEYWORDS.items():
            if name in allowed:
                continue
            have = getattr(self, fname) if group is None else getattr(getattr(self, group), fname)
            want = getattr(default, fname) if group is None else getattr(getattr(default, group), fname)
            if have is not want and have != want:
                raise ScenarioError(name, f"{user} does not take it (runs share {', '.join(sorted(allowed))})")
        if self.controller.kind != "uk":
            raise ScenarioError("controller", f"{user} runs the U-K law")

    @property
    def stateful(self) -> bool:
        """The U-K controller through a loop model is the stateful one, unless ``stateless``."""
        return self.controller.kind == "uk" and self.loop.model is not None and not self.controller.stateless


__all__ = ["Scenario", "ScenarioError", "Plant", "Controller", "Loop", "Numerics", "Output", "KEYWORDS", "RTOL", "ATOL"]
