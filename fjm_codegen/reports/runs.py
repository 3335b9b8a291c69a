"""The report's runs: which controllers and tasks, the paper preset recognised by content, the metrics of a run."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from fjm_codegen.config.schema import Arm, Config, LoopModel
from fjm_codegen.progress import progress_enabled
from fjm_codegen.sim.scenario import Scenario
from fjm_codegen.sim.simulate import SimulationResult, simulate

#: The controllers of the report: label -> (controller, pid_feedback).
CONTROLLERS = {"U-K": ("uk", "motor"), "PID (motor)": ("pid", "motor"), "PID (link)": ("pid", "link")}


#: Sampled-data rates shown in the report, Hz.
RATES = (2_000, 5_000, 10_000, 20_000)


SETTLING_BAND = 0.02
#: A settling time counts only if the condition then holds for at least this fraction of the run.
SETTLE_HOLD = 0.1


TORQUE_RATE = 0.2  # torque limits per second, see torque_settling_time


UNITS = {"joint_angle": "rad", "joint_velocity": "rad/s", "end_effector": "m"}


#: The paper's tasks, in the order of section 4.
PAPER_TASKS = ("angle", "velocity", "ellipse")


CORRECTED = "U-K (corrected fast law)"


#: The stateless controller through the loop model (tables of a report with a loop only).
STATELESS = "U-K, stateless, through the loop"


def unit_of(kind: str) -> str:
    """Unit of the task error of a task of ``kind`` (``""`` for ``raw``: the units of its ``c``)."""
    return UNITS.get(kind, "")


def _task_key(task) -> tuple:
    """What makes a task the same task: every field but the fast law, expressions by their sympy form."""
    from dataclasses import fields

    from fjm_codegen.config.expressions import Expression

    def norm(v):
        if isinstance(v, Expression):
            return v.sym
        if isinstance(v, tuple):
            return tuple(norm(x) for x in v)
        return v
    return tuple((f.name, norm(getattr(task, f.name))) for f in fields(task) if f.name != "fast_law")


#: The paper preset, loaded once.
_PAPER: Config | None = None


def _paper_preset() -> Config:
    global _PAPER
    if _PAPER is None:
        from fjm_codegen.config.schema import load

        _PAPER = load()
    return _PAPER


def is_paper_preset(config: Config) -> bool:
    """Whether ``config`` has the built-in paper preset's arm and tasks.

    Decided by content, not by file name: the same arm parameters, the same
    task names, kinds, gains and expressions (compared as sympy expressions, so
    ``0.20`` and ``0.2`` are alike). The fast law is a run option
    (``--fast-law``) and is not compared; nor are the pseudo-inverse options.
    Only such a config gets the paper's figure numbering and claims.
    """
    paper = _paper_preset()
    if config.arm != paper.arm or set(config.tasks) != set(paper.tasks):
        return False
    return all(_task_key(config.tasks[name]) == _task_key(task) for name, task in paper.tasks.items())


def controllers_for(task) -> dict:
    """The controllers run on ``task``: U-K and, except for ``raw`` tasks (no PID baseline), both PIDs."""
    return dict(CONTROLLERS) if task.kind != "raw" else {"U-K": CONTROLLERS["U-K"]}


@dataclass(frozen=True)
class Metrics:
    """Tracking metrics of one run (see the module docstring); units those of the task error."""

    settling_time: float | None
    overshoot_percent: float
    error_at_2s: float | None
    steady_max: float | None
    steady_rms: float | None
    peak_torque: float
    time_saturated: float
    torque_settling_time: float | None
    diverged_at: float | None
    verdict: str = "ok"  # ok / saturated / lost / diverged, see fjm_codegen.sim.verdict

    def as_dict(self) -> dict:
        return asdict(self)


def _at(result: SimulationResult, t: float) -> float | None:
    if result.t[-1] < t - 1e-9:
        return None
    return float(np.interp(t, result.t, result.error))


def settled_from(t: np.ndarray, unsettled: np.ndarray) -> float | None:
    """The first time after which ``unsettled`` is false to the end, if that lasts ``SETTLE_HOLD`` of the run.

    ``None`` when the condition never holds to the end, or holds only over
    less than ``SETTLE_HOLD * (t[-1] - t[0])`` before the end (the run ended
    before it could show that it settled).
    """
    bad = np.nonzero(unsettled)[0]
    if len(bad) == 0:
        since = float(t[0])
    elif bad[-1] + 1 < len(t):
        since = float(t[bad[-1] + 1])
    else:
        return None
    return since if float(t[-1]) - since >= SETTLE_HOLD * float(t[-1] - t[0]) - 1e-12 else None


def metric_definitions(steady: str = "over the last 5 s (5-10 s)") -> str:
    """The one text of the metric definitions, for the paper's report and the generic one."""
    return ("Metric definitions: settling time is the first time after which the error norm stays within 2 % "
            "of its initial value to the end of the run; overshoot is how far an error component that starts "
            f"non-zero swings past zero, in % of the initial error norm; steady error is {steady}; time "
            "saturated counts time with some |u_i| at the limit; torque settling is the first time after "
            f"which every |du_i/dt| stays below {TORQUE_RATE:g} torque limits per second and no |u_i| is at "
            "the limit (the torque has stopped oscillating). A settling time counts only if it then holds for "
            f"at least {100 * SETTLE_HOLD:g} % of the run; a run that does not settle before that shows "
            "'not settled' (settling time) or n/a (torque settling), as does a run that diverged.")


def metrics(result: SimulationResult, steady_window: float = 5.0) -> Metrics:
    """Compute :class:`Metrics` of ``result``."""
    t, err, comps = result.t, result.error, result.task_error
    e0 = err[0]
    settling = None
    if not result.diverged and e0 > 0:
        settling = settled_from(t, err > SETTLING_BAND * e0)
    overshoot = 0.0
    if e0 > 0:
        for i in range(comps.shape[1]):
            c0 = comps[0, i]
            if abs(c0) > 1e-9 * e0:
                overshoot = max(overshoot, float(np.max(np.maximum(0.0, -np.sign(c0) * comps[:, i]))) / e0 * 100)
    steady_max = steady_rms = None
    if not result.diverged and t[-1] >= result.horizon - 1e-9 and result.horizon > steady_window:
        window = t >= result.horizon - steady_window - 1e-12
        steady_max = float(np.max(err[window]))
        steady_rms = float(np.sqrt(np.mean(err[window] ** 2)))
    limits = np.broadcast_to(np.asarray(result.torque_limit, dtype=float), (result.u.shape[1],))
    saturated = np.any(np.abs(result.u) >= limits * (1 - 1e-9), axis=1)
    dt = np.diff(t, append=t[-1])  # row k holds from t_k to t_k+1
    torque_settling = None
    if not result.diverged and len(t) > 2:
        rate = np.max(np.abs(np.gradient(result.u, t, axis=0)) / limits, axis=1)
        torque_settling = settled_from(t, (rate > TORQUE_RATE) | saturated)
    return Metrics(
        settling_time=settling, overshoot_percent=overshoot, error_at_2s=_at(result, 2.0),
        steady_max=steady_max, steady_rms=steady_rms, peak_torque=float(np.max(np.abs(result.u))),
        time_saturated=float(np.sum(dt[saturated])), torque_settling_time=torque_settling,
        diverged_at=result.diverged_at, verdict=result.verdict)


def scenarios(config: Config, horizon: float = 10.0, rates=RATES, loop: LoopModel | None = None,
              plant: Arm | None = None) -> dict[tuple, Scenario]:
    """Every run of the report as a scenario: ``{(task, label): Scenario}`` (see :func:`run_all`)."""
    paper = is_paper_preset(config)
    if paper:
        jobs = [(task, label) for task in PAPER_TASKS for label in CONTROLLERS]
        if loop is None:
            jobs += [("rate", "ellipse", hz) for hz in rates] + [("rate", "velocity", hz) for hz in rates]
        else:
            jobs += [(task, STATELESS) for task in PAPER_TASKS]
    else:
        from fjm_codegen.config.schema import FAST_LAWS

        jobs = []
        for name, task in config.tasks.items():
            jobs += [(name, label) for label in controllers_for(task)]
            if "corrected" in FAST_LAWS and task.fast_law != "corrected":
                jobs.append((name, CORRECTED))
            if loop is not None:
                jobs.append((name, STATELESS))
    corrected = None
    out = {}
    for job in jobs:
        if job[0] == "rate":
            _, task, hz = job
            out[job] = Scenario.of(config, task, rate=hz, horizon=horizon, output_dt=1e-4, plant=plant)
            continue
        task, label = job
        base, controller, feedback = config, "uk", "motor"
        if label == CORRECTED:
            base = corrected = corrected or corrected_config(config)
        elif label != STATELESS:
            controller, feedback = CONTROLLERS[label]
        out[job] = Scenario.of(base, task, controller, horizon=horizon, pid_feedback=feedback, output_dt=1e-4,
                               loop=loop, plant=plant, stateless=label == STATELESS)
    return out


def run_all(config: Config, horizon: float = 10.0, rates=RATES, progress: bool = True,
            loop: LoopModel | None = None, plant: Arm | None = None) -> dict:
    """Every simulation of the report: ``{(task, label): result}``, the runs of :func:`scenarios`.

    For the paper preset: U-K and both PIDs on the three tasks plus the rate runs
    ``{("rate", task, hz): ...}`` (the corrected-law rows are added by
    :func:`build_report`). For any other config: the controllers of
    :func:`controllers_for` on every task, and ``U-K (corrected fast law)`` for
    the tasks on the paper's fast law; ``rates`` is not used. With a ``loop``
    every run goes through it (no rate runs) and each task also gets the
    :data:`STATELESS` row; ``plant`` is the arm simulated (default: the
    config's). The progress bar shows only when ``progress`` is set and
    standard error is a terminal.
    """
    from tqdm import tqdm

    planned = scenarios(config, horizon, rates, loop, plant)
    return {key: simulate(sc) for key, sc in tqdm(planned.items(), desc="report simulations",
                                                   disable=not progress_enabled(progress))}


def corrected_config(config: Config) -> Config:
    """``config`` with every task switched to the corrected fast law (for comparison rows)."""
    from dataclasses import replace

    return replace(config, tasks={k: replace(v, fast_law="corrected") for k, v in config.tasks.items()})


#: What the error norm of each task kind measures.
ERROR_OF = {"joint_angle": "||q_link - q_d||", "joint_velocity": "||q_link' - q_d'||",
            "end_effector": "||p - p_d||", "raw": "||A q' - c||, the constraint violation"}


GENERIC_LABELS = tuple(CONTROLLERS) + (CORRECTED,)


def _task_runs(runs: dict, name: str, task) -> list[tuple[str, SimulationResult]]:
    """The figure runs of task ``name``: its controllers in order (the corrected law is in the tables only)."""
    return [(label, runs[(name, label)]) for label in controllers_for(task) if (name, label) in runs]


def run_corrected(config: Config, horizon: float = 10.0, loop: LoopModel | None = None,
                  plant: Arm | None = None) -> dict:
    """The paper's tasks with the corrected fast law: the report's comparison rows ``(task, CORRECTED)``."""
    from fjm_codegen.config.schema import FAST_LAWS

    if "corrected" not in FAST_LAWS:
        return {}
    corrected = corrected_config(config)
    return {(task, CORRECTED): simulate(Scenario.of(corrected, task, horizon=horizon, output_dt=1e-4, loop=loop,
                                                    plant=plant)) for task in PAPER_TASKS}
