"""Closed-loop report: U-K against the PID baseline on the full flexible plant.

For the paper's preset (:func:`is_paper_preset`: the config's arm and tasks
are those of the built-in ``paper`` preset) this is section 4 of the paper
reproduced: Figs 3-10, a metrics table, the sampled-data rates and the paper's
claims checked. For any other config (1 to 4 links, tasks of any kind) it is a
generic report of the tasks the config has: per task the error norm, the link
angles (rates for a ``joint_velocity`` task), the torques, the end-effector
path for an ``end_effector`` task, and the metrics table; no claims.

Every run starts from the paper's initial state (zero) on the full flexible
plant. The main runs are continuous (controller inside the right-hand side,
LSODA at rtol 1e-8, atol 1e-10), like the paper's MATLAB simulation; the
effect of a sampled-data implementation is shown separately for a few rates.

With a loop model (``loop``, ``--loop NAME``: a ``[loop.NAME]`` of the config)
every run goes through it instead: the U-K runs use the stateful controller
built for that loop (``generate --loop NAME``), the PIDs the same loop, and the
row ``U-K, stateless, through the loop`` runs the stateless controller through
it, to show what the estimator does. The report states the loop; the rate
section is left out (the loop sets the rate) and the paper's claims, which are
about the ideal loop, are not checked. ``plant`` (``--plant FILE``) simulates
another arm under the controller designed for the config's; the claims are
then not checked either.

Metrics (all from the task error ``e(t)`` of :class:`~fjm_codegen.simulate.SimulationResult`):

- settling time: the first time after which ``||e||`` stays within 2 % of
  ``||e(0)||`` until the end of the run, provided that it then stays there
  for at least 10 % of the run (``SETTLE_HOLD``: 1 s of a 10 s run);
  ``None`` (not settled) otherwise, and for a diverged run. A run that only
  enters the band in its last moments has not shown that it settled;
- overshoot: for each error component that starts non-zero, how far it swings
  past zero to the other side, in % of ``||e(0)||``; the largest is reported;
- error at 2 s: ``||e(2 s)||``;
- steady error: the largest and the RMS ``||e||`` over the last 5 s of a 10 s run;
- peak torque: ``max |u_i|``;
- time saturated: total time during which some ``|u_i|`` is at the torque limit;
- torque settling time: the first time after which every ``|u_i'|`` stays
  below 0.2 torque limits per second (200 N m/s for the paper's arm; the
  torques that follow the paper's references change at most about 100 N m/s)
  and no ``|u_i|`` is at the limit, i.e. when the torque has stopped
  oscillating (the claim of Figs 9-10); under the same rule as the settling
  time: it must then hold for at least 10 % of the run, else ``None``. A
  torque that rides the limit to the end has not settled, even where it is
  held at the limit (zero rate) for the last samples.

``metrics.csv`` has one row per run: ``task``, ``controller`` (the labels of
the tables), ``rate_hz`` (``continuous``, the sampled-data rate in Hz, or the
loop model's rate for a report through a loop), then
the fields of :class:`Metrics` in order, in SI units and the units of the task
error (rad, rad/s, m, or those of ``c`` for a ``raw`` task); empty where a
metric is undefined (``n/a`` in the tables). The ``verdict`` column is the
run's verdict (``ok``, ``saturated``, ``lost``, ``diverged``;
:mod:`fjm_codegen.verdict`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .config import Arm, Config, LoopModel
from .progress import progress_enabled
from .simulate import SimulationResult, simulate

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

    from .expressions import Expression

    def norm(v):
        if isinstance(v, Expression):
            return v.sym
        if isinstance(v, tuple):
            return tuple(norm(x) for x in v)
        return v
    return tuple((f.name, norm(getattr(task, f.name))) for f in fields(task) if f.name != "fast_law")


def _paper_preset() -> Config:
    global _PAPER
    if _PAPER is None:
        from .config import load

        _PAPER = load()
    return _PAPER


_PAPER: Config | None = None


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
    verdict: str = "ok"  # ok / saturated / lost / diverged, see fjm_codegen.verdict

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


# ---------------------------------------------------------------- runs


def run_all(config: Config, horizon: float = 10.0, rates=RATES, progress: bool = True,
            loop: LoopModel | None = None, plant: Arm | None = None) -> dict:
    """Every simulation of the report: ``{(task, label): result}``.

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

    paper = is_paper_preset(config)
    if paper:
        jobs = [(task, label) for task in PAPER_TASKS for label in CONTROLLERS]
        if loop is None:
            jobs += [("rate", "ellipse", hz) for hz in rates] + [("rate", "velocity", hz) for hz in rates]
        else:
            jobs += [(task, STATELESS) for task in PAPER_TASKS]
    else:
        from .config import FAST_LAWS

        jobs = []
        for name, task in config.tasks.items():
            jobs += [(name, label) for label in controllers_for(task)]
            if "corrected" in FAST_LAWS and task.fast_law != "corrected":
                jobs.append((name, CORRECTED))
            if loop is not None:
                jobs.append((name, STATELESS))
    corrected = None
    through = {"loop": loop, "plant": plant}
    runs = {}
    for job in tqdm(jobs, desc="report simulations", disable=not progress_enabled(progress)):
        if job[0] == "rate":
            _, task, hz = job
            runs[job] = simulate(config, task, "uk", rate=hz, horizon=horizon, output_dt=1e-4, plant=plant)
        elif job[1] == CORRECTED:
            corrected = corrected or corrected_config(config)
            runs[job] = simulate(corrected, job[0], "uk", horizon=horizon, output_dt=1e-4, **through)
        elif job[1] == STATELESS:
            runs[job] = simulate(config, job[0], "uk", horizon=horizon, output_dt=1e-4, stateless=True, **through)
        else:
            task, label = job
            controller, feedback = CONTROLLERS[label]
            runs[job] = simulate(config, task, controller, horizon=horizon, pid_feedback=feedback, output_dt=1e-4,
                                 **through)
    return runs


def corrected_config(config: Config) -> Config:
    """``config`` with every task switched to the corrected fast law (for comparison rows)."""
    from dataclasses import replace

    return replace(config, tasks={k: replace(v, fast_law="corrected") for k, v in config.tasks.items()})


# ---------------------------------------------------------------- figures

COLORS = {"U-K": "tab:blue", "PID (motor)": "tab:red", "PID (link)": "tab:orange", "reference": "k"}


def _style(label: str, result: SimulationResult | None = None) -> dict:
    style = {"color": COLORS[label], "lw": 1.6 if label == "U-K" else 1.3}
    if label == "PID (link)":
        style.update(lw=1.0, ls=":")
    if label == "reference":
        style.update(ls="--", lw=1.2)
    return style


def _legend_label(label: str, result: SimulationResult) -> str:
    names = {"U-K": "U-K (paper's law)", "PID (motor)": "PID, motor-side feedback",
             "PID (link)": "PID, link-side feedback"}
    text = names[label]
    if result.diverged:
        text += f" (diverges, t = {result.diverged_at:.2f} s)"
    return text


def _limits(ax, arrays, pad=0.08):
    lo = min(float(np.nanmin(a)) for a in arrays)
    hi = max(float(np.nanmax(a)) for a in arrays)
    span = hi - lo or 1.0
    ax.set_ylim(lo - pad * span, hi + pad * span)


def _joint_figure(runs, task, column, what, unit, ref, fig_no, title):
    import matplotlib.pyplot as plt

    fig, (ax, ax_err) = plt.subplots(2, 1, figsize=(7.5, 6.2), sharex=True, height_ratios=(3, 2),
                                     layout="constrained")
    shown = []
    for label in CONTROLLERS:
        r = runs[(task, label)]
        values = (r.q_link if what == "angle" else r.dq_link)[:, column]
        ax.plot(r.t, values, label=_legend_label(label, r), **_style(label))
        err = np.abs(r.task_error[:, column])
        ax_err.semilogy(r.t, np.maximum(err, 1e-12), **_style(label))
        if not r.diverged:
            shown.append(values)
    t = runs[(task, "U-K")].t
    ref_values = ref(t)
    ax.plot(t, ref_values, label="reference", **_style("reference"))
    _limits(ax, shown + [ref_values])
    symbol = f"q_link_{column + 1}" if what == "angle" else f"dq_link_{column + 1}"
    paper = ["q^(2)", "q^(4)"][column] if what == "angle" else ["q^(2)'", "q^(4)'"][column]
    ax.set_ylabel(f"{symbol} = {paper} ({unit})")
    ax.set_title(f"Fig. {fig_no}: {title}")
    ax.legend(loc="best", fontsize=8)
    ax_err.set_ylabel(f"|{symbol} error| ({unit})")
    ax_err.set_xlabel("time t (s)")
    ax_err.set_ylim(1e-10, None)
    for a in (ax, ax_err):
        a.grid(True, alpha=0.3)
    return fig


def _ellipse_path(runs, config):
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 7.4), layout="constrained")
    for label in CONTROLLERS:
        r = runs[("ellipse", label)]
        from .reference import end_effector

        p = np.array([end_effector(config.arm, q) for q in r.q_link[::10]])
        ax.plot(p[:, 0], p[:, 1], label=_legend_label(label, r), **_style(label))
    s = np.linspace(0, 2 * np.pi, 400)
    ax.plot(0.3 * np.sin(s), -0.6 * np.cos(s), label="desired ellipse", **_style("reference"))
    ax.plot([0], [-1.2], "ks", ms=5, label="start (arm hanging, q = 0)")
    ax.set_xlim(-0.9, 0.9)
    ax.set_ylim(-1.3, 0.75)
    ax.set_aspect("equal")
    ax.set_xlabel("end-effector x (m)")
    ax.set_ylabel("end-effector y (m)")
    ax.set_title("Fig. 7: end-effector path, 0-10 s")
    fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncol=2, fontsize=8)
    ax.grid(True, alpha=0.3)
    return fig


def _ellipse_error(runs):
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(7.5, 8), sharex=True, layout="constrained")
    for label in ("U-K", "PID (motor)"):
        r = runs[("ellipse", label)]
        axes[0].plot(r.t, r.ex * 1000, label=_legend_label(label, r), **_style(label))
        axes[1].plot(r.t, r.ey * 1000, **_style(label))
        axes[2].semilogy(r.t, np.maximum(r.error, 1e-12), **_style(label))
    axes[0].set_ylabel("x error ex = x - x_d (mm)")
    axes[1].set_ylabel("y error ey = y - y_d (mm)")
    axes[2].set_ylabel("||p - p_d|| (m)")
    axes[2].set_xlabel("time t (s)")
    axes[0].set_ylim(-60, 100)
    axes[1].set_ylim(-620, 250)
    axes[0].set_title("Fig. 8: end-effector position error (x panel clipped)")
    axes[0].legend(loc="upper right", fontsize=8)
    for a in axes:
        a.grid(True, alpha=0.3)
    return fig


def _torque_figure(runs, column, fig_no, limit):
    import matplotlib.pyplot as plt

    fig, (ax, ax_zoom) = plt.subplots(2, 1, figsize=(7.5, 6.5), layout="constrained")
    for label in ("U-K", "PID (motor)"):
        r = runs[("ellipse", label)]
        for a in (ax, ax_zoom):
            a.plot(r.t, r.u[:, column], label=_legend_label(label, r), **_style(label))
    for a in (ax, ax_zoom):
        a.axhline(limit, color="0.5", ls="--", lw=0.8)
        a.axhline(-limit, color="0.5", ls="--", lw=0.8, label="torque limit")
        a.set_ylabel(f"u_{column + 1} (N m)")
        a.grid(True, alpha=0.3)
    ax.set_ylim(-150, 150)
    ax.set_title(f"Fig. {fig_no}: motor torque u_{column + 1}, ellipse task (y axis clipped; "
                 "first 0.3 s below)")
    ax.set_xlabel("time t (s)")
    ax_zoom.set_xlim(0, 0.3)
    ax_zoom.set_ylim(-1.1 * limit, 1.1 * limit)
    ax_zoom.set_xlabel("time t (s), first 0.3 s")
    ax_zoom.legend(loc="upper right", fontsize=8)
    return fig


def _rate_figure(runs, rates):
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(7.5, 7), sharex=True, layout="constrained")
    cmap = plt.get_cmap("viridis")
    for ax, task, unit in ((axes[0], "ellipse", "m"), (axes[1], "velocity", "rad/s")):
        cont = runs[(task, "U-K")]
        ax.semilogy(cont.t, np.maximum(cont.error, 1e-12), color="0.6", lw=4, label="continuous")
        styles = ["--", "-.", "-", ":"]
        for i, hz in enumerate(rates):
            r = runs[("rate", task, hz)]
            ax.semilogy(r.t, np.maximum(r.error, 1e-12), color=cmap(0.9 * i / max(1, len(rates) - 1)), lw=1.1,
                        ls=styles[i % len(styles)], label=f"{hz / 1000:g} kHz sampled, ZOH")
        ax.set_ylabel(f"{task} task: error norm ({unit})")
        ax.grid(True, alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=3, fontsize=8)
    axes[0].set_title("Sampled-data U-K controller: effect of the control rate")
    axes[1].set_xlabel("time t (s)")
    return fig


def figures(runs: dict, config: Config, out: Path, rates=RATES, loop: LoopModel | None = None) -> list[Path]:
    """Write Figs 3-10 and the rate figure as PNG into ``out``; returns the paths.

    With a ``loop`` (the runs went through it) the titles name it and there is no rate figure.
    """
    import matplotlib.pyplot as plt

    q_d = [float(e.sym) for e in config.task("angle").q_d]
    made = {
        "fig03_angle_q1.png": _joint_figure(runs, "angle", 0, "angle", "rad", lambda t: np.full_like(t, q_d[0]), 3,
                                            "link 1 angle, angle task q_d = [0.2, 0.3] rad"),
        "fig04_angle_q2.png": _joint_figure(runs, "angle", 1, "angle", "rad", lambda t: np.full_like(t, q_d[1]), 4,
                                            "link 2 angle, angle task"),
        "fig05_velocity_dq1.png": _joint_figure(runs, "velocity", 0, "velocity", "rad/s", lambda t: -np.sin(t), 5,
                                                "link 1 rate, velocity task q_d' = [-sin t, cos t]"),
        "fig06_velocity_dq2.png": _joint_figure(runs, "velocity", 1, "velocity", "rad/s", np.cos, 6,
                                                "link 2 rate, velocity task"),
        "fig07_ellipse_path.png": _ellipse_path(runs, config),
        "fig08_ellipse_error.png": _ellipse_error(runs),
        "fig09_torque_u1.png": _torque_figure(runs, 0, 9, config.arm.torque_limit[0]),
        "fig10_torque_u2.png": _torque_figure(runs, 1, 10, config.arm.torque_limit[1]),
    }
    if loop is None:
        made["rate_effect.png"] = _rate_figure(runs, rates)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, fig in made.items():
        if loop is not None:
            fig.axes[0].set_title(f"{fig.axes[0].get_title()}; loop {loop.name}")
        path = out / name
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths


# ---------------------------------------------------------------- claims


@dataclass(frozen=True)
class Claim:
    """One statement of the paper, what was measured, and whether it holds here."""

    where: str
    paper: str
    measured: str
    holds: bool


def _fmt(v, unit: str = "") -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float) and (abs(v) >= 1e4 or (abs(v) < 1e-2 and v != 0)):
        text = f"{v:.2e}"
    else:
        text = f"{v:.3g}"
    return f"{text} {unit}".strip()


def _steady_component_max(r: SimulationResult, column: int, window: float = 5.0) -> float:
    sel = r.t >= r.horizon - window - 1e-12
    return float(np.max(np.abs(r.task_error[sel, column])))


def _sooner(a: float | None, b: float | None) -> bool:
    """``a`` settled, and before ``b`` (``None``: never settled)."""
    return a is not None and (b is None or a < b)


def claims(runs: dict, table: dict) -> list[Claim]:
    """Check each claim of section 4 against the runs (``table``: ``{(task, label): Metrics}``)."""
    out = []
    uk, pid = (lambda task: table[(task, "U-K")]), (lambda task: table[(task, "PID (motor)")])

    a_uk, a_pid = uk("angle"), pid("angle")
    out.append(Claim("4.1, Figs 3-4", "better error accuracy than PID",
                     f"steady error (max over 5-10 s): U-K {_fmt(a_uk.steady_max, 'rad')}, "
                     f"PID {_fmt(a_pid.steady_max, 'rad')}", a_uk.steady_max < a_pid.steady_max))
    out.append(Claim("4.1, Figs 3-4", "faster convergence than PID",
                     f"2 % settling time: U-K {_fmt(a_uk.settling_time, 's')}, PID {_fmt(a_pid.settling_time, 's')}",
                     a_pid.settling_time is None or (a_uk.settling_time is not None
                                                     and a_uk.settling_time < a_pid.settling_time)))
    out.append(Claim("4.1, Figs 3-4", "less overshoot than PID",
                     f"overshoot: U-K {a_uk.overshoot_percent:.3g} %, PID {a_pid.overshoot_percent:.3g} %",
                     a_uk.overshoot_percent < a_pid.overshoot_percent))

    v_uk, v_pid = uk("velocity"), pid("velocity")
    corrected = table.get(("velocity", "U-K (corrected fast law)"))
    extra = (f"; with the corrected fast law (not the paper's) {_fmt(corrected.steady_max, 'rad/s')}"
             if corrected else "")
    r_v = runs[("velocity", "U-K")]
    v_min = float(np.min(r_v.error[r_v.t >= r_v.horizon - 5.0 - 1e-12]))
    out.append(Claim("4.2, Figs 5-6", "the U-K tracking error is only 1e-4 rad/s",
                     f"steady error (max over 5-10 s) of the paper's law: {_fmt(v_uk.steady_max, 'rad/s')}, "
                     f"RMS {_fmt(v_uk.steady_rms, 'rad/s')}; the error oscillates with the reference and only "
                     f"dips to {_fmt(v_min, 'rad/s')} at its minima{extra}. Counted as holding only within a "
                     "factor 2 (<= 2e-4 rad/s)", v_uk.steady_max <= 2e-4))
    out.append(Claim("4.2, Figs 5-6", "PID has a large tracking error where U-K does not",
                     f"steady error: PID {_fmt(v_pid.steady_max, 'rad/s')} vs U-K {_fmt(v_uk.steady_max, 'rad/s')}; "
                     f"error at 2 s: PID {_fmt(v_pid.error_at_2s, 'rad/s')} vs U-K {_fmt(v_uk.error_at_2s, 'rad/s')}",
                     v_pid.steady_max > v_uk.steady_max and v_pid.error_at_2s > v_uk.error_at_2s))
    out.append(Claim("4.2, Figs 5-6", "U-K suppresses the oscillation of the flexible joints",
                     f"torque settling time (oscillation over): U-K {_fmt(v_uk.torque_settling_time, 's')}, "
                     f"PID {_fmt(v_pid.torque_settling_time, 's')}",
                     _sooner(v_uk.torque_settling_time, v_pid.torque_settling_time)))

    e_uk, e_pid = uk("ellipse"), pid("ellipse")
    r_uk, r_pid = runs[("ellipse", "U-K")], runs[("ellipse", "PID (motor)")]
    out.append(Claim("4.3, Figs 7-8", "smaller end-effector tracking error than PID",
                     f"steady error: U-K {_fmt(e_uk.steady_max, 'm')}, PID {_fmt(e_pid.steady_max, 'm')}; "
                     f"at 2 s: U-K {_fmt(e_uk.error_at_2s, 'm')}, PID {_fmt(e_pid.error_at_2s, 'm')}",
                     e_uk.steady_max < e_pid.steady_max and e_uk.error_at_2s < e_pid.error_at_2s))
    ex = [_steady_component_max(r, 0) for r in (r_uk, r_pid)]
    ey = [_steady_component_max(r, 1) for r in (r_uk, r_pid)]
    out.append(Claim("4.3, Fig 8", "better in both x and y",
                     f"max |ex| over 5-10 s: U-K {_fmt(ex[0], 'm')}, PID {_fmt(ex[1], 'm')}; "
                     f"max |ey|: U-K {_fmt(ey[0], 'm')}, PID {_fmt(ey[1], 'm')}", ex[0] < ex[1] and ey[0] < ey[1]))
    limit = max(r_uk.torque_limit)
    early = [float(np.max(np.abs(r.u[r.t <= 0.1]))) for r in (r_uk, r_pid)]
    out.append(Claim("4.3, Figs 9-10", "both controllers reach the torque limit at the start",
                     f"max |u| in the first 0.1 s: U-K {early[0]:.4g} N m, PID {early[1]:.4g} N m "
                     f"(limit {limit:g} N m)", min(early) >= limit * (1 - 1e-9)))
    out.append(Claim("4.3, Figs 9-10", "the U-K torque settles sooner than the PID torque",
                     f"torque settling time: U-K {_fmt(e_uk.torque_settling_time, 's')}, "
                     f"PID {_fmt(e_pid.torque_settling_time, 's')}",
                     _sooner(e_uk.torque_settling_time, e_pid.torque_settling_time)))
    sel_uk, sel_pid = r_uk.t >= 5.0 - 1e-12, r_pid.t >= 5.0 - 1e-12
    diff = float(np.sqrt(np.mean((r_uk.u[sel_uk] - r_pid.u[sel_pid]) ** 2)))
    size = float(np.sqrt(np.mean(r_uk.u[sel_uk] ** 2)))
    out.append(Claim("4.3, Figs 9-10", "once settled, both torques are about the same",
                     f"RMS torque difference over 5-10 s: {diff:.3g} N m, {100 * diff / size:.2g} % of the RMS "
                     "U-K torque (counted as holding below 10 %)", diff < 0.1 * size))
    return out


# ---------------------------------------------------------------- markdown


def _metric_columns(unit: str) -> list[tuple[str, object]]:
    """The columns of every metrics table after ``controller``: ``(header, cell of a Metrics)``.

    This list is the one place that defines them, for the paper's report and
    the generic one alike. A per-run verdict (ok / saturated / lost / diverged)
    is one more entry here, fed by a field of :class:`Metrics` (which also puts
    it in ``metrics.csv``).
    """
    u = f" ({unit})" if unit else ""
    return [
        ("verdict", lambda m: m.verdict),
        ("settling time (s)", lambda m: "not settled" if m.settling_time is None else _fmt(m.settling_time)),
        ("overshoot (%)", lambda m: f"{m.overshoot_percent:.3g}"),
        (f"error at 2 s{u}", lambda m: _fmt(m.error_at_2s)),
        (f"steady error, max{u}", lambda m: _fmt(m.steady_max)),
        (f"steady error, RMS{u}", lambda m: _fmt(m.steady_rms)),
        ("peak torque (N m)", lambda m: f"{m.peak_torque:.4g}"),
        ("time saturated (s)", lambda m: f"{m.time_saturated:.3g}"),
        ("torque settling (s)", lambda m: _fmt(m.torque_settling_time)),
    ]


def _metrics_table(table: dict, task: str, unit: str, labels) -> list[str]:
    columns = _metric_columns(unit)
    lines = ["| controller | " + " | ".join(header for header, _ in columns) + " |",
             "| --- |" + " ---: |" * len(columns)]
    for label in labels:
        m = table.get((task, label))
        if m is None:
            continue
        name = label if m.diverged_at is None else f"{label}: diverges at t = {m.diverged_at:.3f} s"
        lines.append(f"| {name} | " + " | ".join(cell(m) for _, cell in columns) + " |")
    return lines


FIGURES = [
    ("fig03_angle_q1.png", "Fig. 3: link 1 angle, angle task"),
    ("fig04_angle_q2.png", "Fig. 4: link 2 angle, angle task"),
    ("fig05_velocity_dq1.png", "Fig. 5: link 1 rate, velocity task"),
    ("fig06_velocity_dq2.png", "Fig. 6: link 2 rate, velocity task"),
    ("fig07_ellipse_path.png", "Fig. 7: end-effector path"),
    ("fig08_ellipse_error.png", "Fig. 8: end-effector position error"),
    ("fig09_torque_u1.png", "Fig. 9: torque u_1, ellipse task"),
    ("fig10_torque_u2.png", "Fig. 10: torque u_2, ellipse task"),
]


def _arm_text(arm: Arm) -> str:
    return (f"masses {list(arm.mass)} kg, lengths {list(arm.length)} m, J = {list(arm.motor_inertia)} kg m^2, "
            f"K = {list(arm.stiffness)} N m/rad")


def _through_lines(loop: LoopModel | None, plant: Arm | None, generic: bool) -> list[str]:
    """The set-up bullets of a report through a loop model and/or on another plant (none without either)."""
    lines = []
    if plant is not None:
        lines.append(f"- Simulated arm (`--plant`): {_arm_text(plant)}, torque limit {_limit_text(plant.torque_limit)} "
                     "N m; every controller keeps the parameters of the config's arm, above.")
    if loop is not None:
        lines += [
            f"- Loop `{loop.name}` (`[loop.{loop.name}]` of the config): {loop.describe()}. Every run goes "
            "through it: the controller runs at its rate on what it measures, the torque acts after its delay "
            "and is held between samples, and the plant is integrated by RK4 with steps of at most 50 us; "
            "output every 0.1 ms or every sample if slower.",
            f"- U-K: the stateful C controller that `fjm-codegen generate --loop {loop.name}` emits "
            + ("for each task (the task's gains and fast law" if generic else
               "(paper's law, eqs 43 and 46, gains of section 4")
            + ", behind a state estimator and a predictor over the loop's delay). The PIDs run through the "
            "same loop.",
            f"- **{STATELESS}**: the stateless controller of `fjm-codegen generate` (rates by backward "
            "differences of the measured angles, no delay compensation) through the same loop, in the tables "
            "only: the difference from the U-K row is what the estimator and the predictor do.",
        ]
    return lines


def _labels(loop: LoopModel | None, labels) -> list[str]:
    """The table rows: ``labels``, with :data:`STATELESS` after U-K for a report through a loop."""
    labels = list(labels)
    return labels[:1] + [STATELESS] + labels[1:] if loop is not None else labels


def markdown(runs: dict, table: dict, claim_list: list[Claim], config: Config, rates=RATES,
             command: str = "fjm-codegen report --out docs/report", loop: LoopModel | None = None,
             plant: Arm | None = None) -> str:
    """The report as markdown (figures referenced by file name, next to it).

    Without ``loop`` and ``plant``: section 4 of the paper with the rate section
    and the claims. With a ``loop`` (the runs went through it) the report states
    it, has no rate section and checks no claims; with another ``plant`` it
    checks no claims either.
    """
    from .pid import PAPER_GAINS

    arm = config.arm
    labels = _labels(loop, list(CONTROLLERS) + ["U-K (corrected fast law)"])
    title = "Section 4 of the paper " + ("reproduced" if loop is None else f"through the loop `{loop.name}`")
    lines = [
        f"# {title}: U-K against PID on the full flexible-joint arm",
        "",
        f"Regenerate with `{command}`. Every number and figure below comes from that run.",
        "",
        "## Set-up",
        "",
        "- Plant: the full 4n-state flexible-joint model, eqs (3)-(4), with the Table 1 arm "
        f"({_arm_text(arm)}); never the reduced slow/fast models.",
    ]
    lines += _through_lines(loop, plant, generic=False)
    lines += ["- Initial state zero (arm hanging, at rest), as in the paper; 10 s per run."]
    if loop is None:
        lines += [
            "- Continuous mode for the main runs (controller inside the right-hand side, SciPy LSODA, "
            "rtol 1e-8, atol 1e-10), like the paper's MATLAB simulation; output every 0.1 ms.",
            "- U-K: the generated C controller (paper's law, eqs 43 and 46, gains of section 4).",
        ]
    lines += [
        f"- PID (section 4.1): Kp = diag{PAPER_GAINS.kp}, Ki = diag{PAPER_GAINS.ki}, Kd = diag{PAPER_GAINS.kd}, "
        f"torque limit {_limit_text(arm.torque_limit)} N m as for U-K. `u = -A^+ (Kp e + Ki int e + Kd e')`, with "
        "`e` the task error (joint angles; for the velocity task the integral of the rate reference; "
        "for the ellipse the end-effector position, mapped through the pseudo-inverse of the Jacobian A).",
        "- The paper does not say which angles its PID feeds back. **PID (motor)** feeds back the motor "
        "angles and rates (collocated): stable, and the baseline used in the claims. **PID (link)** feeds "
        "back the link angles and rates across the elastic joints (non-collocated): with the paper's gains "
        f"it diverges within 0.3 s on every task{'' if loop is None else ' in continuous time'}. Both are reported.",
        "- **U-K (corrected fast law)** is not the paper's law; it is shown in the tables only, for "
        "comparison (see [corrected_fast_law.md](../corrected_fast_law.md)).",
        "",
        metric_definitions(),
        "",
        "## Metrics",
        "",
    ]
    for task, title in (("angle", "Angle task (4.1), error ||q_link - q_d|| in rad"),
                        ("velocity", "Velocity task (4.2), error ||q_link' - q_d'|| in rad/s"),
                        ("ellipse", "Ellipse task (4.3), error ||p - p_d|| in m")):
        kind = config.task(task).kind
        lines += [f"### {title}", ""] + _metrics_table(table, task, UNITS[kind], labels) + [""]
    if loop is None:
        lines += _rate_section(runs, table, config, rates)
    lines += ["## The paper's claims", ""]
    if loop is not None or plant is not None:
        about = (f"about the ideal loop (the exact state, no delay, continuous time as the paper simulates), "
                 f"not the loop `{loop.name}`" if loop is not None else
                 "about the paper's arm simulated exactly, not another plant (`--plant`)")
        lines += [f"The claims of section 4 are {about}, so this report does not check them; the metrics "
                  "tables above show what happens here. `fjm-codegen report --out DIR` without "
                  f"`{'--loop' if loop is not None else '--plant'}` checks them.", ""]
    else:
        lines += ["| where | the paper says | measured here | holds? |", "| --- | --- | --- | --- |"]
        for c in claim_list:
            cell = c.measured.replace("|", "\\|")  # a bare | would end the table cell
            lines.append(f"| {c.where} | {c.paper} | {cell} | {'yes' if c.holds else '**no**'} |")
        failed = [c for c in claim_list if not c.holds]
        lines += [""]
        if failed:
            lines += ["Where the measurement differs from the paper:", ""]
            for c in failed:
                lines.append(f"- {c.where}, \"{c.paper}\": {c.measured}.")
            lines.append("")
    lines += ["## Figures", "",
              "U-K and PID on the same axes; the lower panels show the error on a log scale. "
              "The link-side PID is drawn dotted up to where it diverges."
              + ("" if loop is None else f" Every run through the loop `{loop.name}`."), ""]
    for name, caption in FIGURES:
        lines += [f"![{caption}]({name})", ""]
    return "\n".join(lines)


def _rate_section(runs: dict, table: dict, config: Config, rates) -> list[str]:
    lines = [
        "## Sampled data: the control rate",
        "",
        "The U-K controller runs at the sample instants and its torque is held between them (zero-order "
        "hold); the plant is integrated by RK4 with steps of at most 50 us. The fast loop of the law has "
        "poles near -1e3 and -1e4 rad/s, so the rate matters: where the sampled fast loop is no longer "
        "stable the torque chatters between the limits (the time-saturated column) and the error grows. "
        "The last column is the largest difference from the continuous run's error over the whole run.",
        "",
    ]
    for task in ("ellipse", "velocity"):
        unit = UNITS[config.task(task).kind]
        lines += [f"**{task}**", "",
                  f"| rate | error at 2 s ({unit}) | steady error, max ({unit}) | time saturated (s) | "
                  f"max deviation from continuous ({unit}) |",
                  "| --- | ---: | ---: | ---: | ---: |"]
        cont = runs[(task, "U-K")]
        rows = [("continuous", table[(task, "U-K")], None)]
        for hz in rates:
            r = runs[("rate", task, hz)]
            gap = float(np.max(np.abs(r.error - np.interp(r.t, cont.t, cont.error))))
            rows.append((f"{hz / 1000:g} kHz", table[("rate", task, hz)], gap))
        for name, m, gap in rows:
            lines.append(f"| {name} | {_fmt(m.error_at_2s)} | {_fmt(m.steady_max)} | {m.time_saturated:.3g} | "
                         f"{'-' if gap is None else _fmt(gap)} |")
        lines.append("")
    return lines + ["![effect of the control rate](rate_effect.png)", ""]


def build_report(config: Config, out: Path, horizon: float = 10.0, rates=RATES, progress: bool = True,
                 command: str = "fjm-codegen report --out docs/report", loop: LoopModel | str | None = None,
                 plant: Arm | None = None) -> dict:
    """Run every simulation and write ``report.md``, ``metrics.csv`` and the PNG figures into ``out``.

    The paper preset (:func:`is_paper_preset`) gets section 4 of the paper with
    its claims; any other config the generic report of its own tasks
    (``claims`` is then empty). With a ``loop`` (a :class:`LoopModel` or the
    name of one of the config's) every run goes through it; with a ``plant``
    that arm is simulated; either way the paper's claims are not checked.
    Returns ``{"runs", "metrics", "claims", "paper", "figures", "loop"}``.
    """
    out = Path(out)
    if isinstance(loop, str):
        loop = config.loop(loop)
    paper = is_paper_preset(config)
    runs = run_all(config, horizon, rates, progress, loop=loop, plant=plant)
    if paper:
        from .config import FAST_LAWS

        if "corrected" in FAST_LAWS:  # comparison rows only; the figures show the paper's law
            corrected = corrected_config(config)
            for task in PAPER_TASKS:
                runs[(task, CORRECTED)] = simulate(corrected, task, "uk", horizon=horizon, output_dt=1e-4,
                                                   loop=loop, plant=plant)
    table = {key: metrics(r) for key, r in runs.items()}
    claim_list = claims(runs, table) if paper and loop is None and plant is None and horizon == 10.0 else []
    out.mkdir(parents=True, exist_ok=True)
    if paper:
        paths = figures(runs, config, out, rates, loop=loop)
        text = markdown(runs, table, claim_list, config, rates, command, loop=loop, plant=plant)
    else:
        paths = generic_figures(runs, config, out, loop=loop)
        text = generic_markdown(table, config, command, horizon, loop=loop, plant=plant)
    (out / "report.md").write_text(text, encoding="utf-8")
    _metrics_csv(table, out / "metrics.csv", None if loop is None else loop.rate)
    return {"runs": runs, "metrics": table, "claims": claim_list, "paper": paper, "figures": paths, "loop": loop}


def _metrics_csv(table: dict, path: Path, rate: float | None = None) -> None:
    """One row per run; ``rate``: the loop model's rate of a report through a loop (else ``continuous``)."""
    fields = list(Metrics.__dataclass_fields__)
    rows = [",".join(["task", "controller", "rate_hz"] + fields)]
    main = "continuous" if rate is None else f"{rate:g}"
    for key, m in table.items():
        task, label, hz = (key[1], "U-K", str(key[2])) if key[0] == "rate" else (key[0], key[1], main)
        values = ["" if v is None else (v if isinstance(v, str) else repr(float(v)))
                  for v in (getattr(m, f) for f in fields)]
        rows.append(",".join([task, f'"{label}"', hz] + values))
    path.write_text("\n".join(rows) + "\n", encoding="utf-8")


# ---------------------------------------------------------------- any other config

#: What the error norm of each task kind measures.
ERROR_OF = {"joint_angle": "||q_link - q_d||", "joint_velocity": "||q_link' - q_d'||",
            "end_effector": "||p - p_d||", "raw": "||A q' - c||, the constraint violation"}
GENERIC_LABELS = tuple(CONTROLLERS) + (CORRECTED,)


def _generic_legend(label: str, result: SimulationResult, task) -> str:
    names = {"U-K": f"U-K ({task.fast_law} fast law)", "PID (motor)": "PID, motor-side feedback",
             "PID (link)": "PID, link-side feedback"}
    text = names[label]
    if result.diverged:
        text += f" (diverges, t = {result.diverged_at:.2f} s)"
    return text


def _task_runs(runs: dict, name: str, task) -> list[tuple[str, SimulationResult]]:
    """The figure runs of task ``name``: its controllers in order (the corrected law is in the tables only)."""
    return [(label, runs[(name, label)]) for label in controllers_for(task) if (name, label) in runs]


def _finite_span(arrays, log: bool = False) -> tuple[float, float] | None:
    values = [np.asarray(a, dtype=float).ravel() for a in arrays]
    values = np.concatenate(values) if values else np.array([])
    values = values[np.isfinite(values) & ((values > 0) if log else True)]
    if values.size == 0:
        return None
    return float(values.min()), float(values.max())


def _error_figure(name, task, task_runs):
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2), layout="constrained")
    for label, r in task_runs:
        ax.semilogy(r.t, np.maximum(r.error, 1e-12), label=_generic_legend(label, r, task), **_style(label))
    span = _finite_span([np.maximum(r.error, 1e-12) for _, r in task_runs if not r.diverged], log=True)
    if span is not None:
        ax.set_ylim(max(1e-12, span[0] / 3), span[1] * 3)
    unit = unit_of(task.kind)
    ax.set_ylabel(f"error {ERROR_OF[task.kind].split(',')[0]}" + (f" ({unit})" if unit else ""))
    ax.set_xlabel("time t (s)")
    ax.set_title(f"task {name} ({task.kind}): error norm")
    ax.legend(loc="best", fontsize=8)
    ax.grid(True, alpha=0.3)
    return fig


def _reference_of(task, r: SimulationResult) -> np.ndarray | None:
    """The joint reference, recovered exactly from a run: ``q_d = q - e`` (angles) or ``q_d' = q' - e`` (rates)."""
    if task.kind == "joint_angle":
        return r.q_link - r.task_error
    if task.kind == "joint_velocity":
        return r.dq_link - r.task_error
    return None


def _links_figure(name, task, task_runs, n):
    import matplotlib.pyplot as plt

    rates = task.kind == "joint_velocity"
    symbol, unit = ("dq_link", "rad/s") if rates else ("q_link", "rad")
    fig, axes = plt.subplots(n, 1, figsize=(7.5, 1.2 + 2.2 * n), sharex=True, layout="constrained", squeeze=False)
    axes = axes[:, 0]
    uk = dict(task_runs)["U-K"]
    ref = _reference_of(task, uk)
    for i, ax in enumerate(axes):
        shown = []
        for label, r in task_runs:
            values = (r.dq_link if rates else r.q_link)[:, i]
            ax.plot(r.t, values, label=_generic_legend(label, r, task), **_style(label))
            if not r.diverged:
                shown.append(values)
        if ref is not None:
            ax.plot(uk.t, ref[:, i], label="reference", **_style("reference"))
            shown.append(ref[:, i])
        span = _finite_span(shown)
        if span is not None:
            pad = 0.08 * ((span[1] - span[0]) or 1.0)
            ax.set_ylim(span[0] - pad, span[1] + pad)
        ax.set_ylabel(f"{symbol}_{i + 1} ({unit})")
        ax.grid(True, alpha=0.3)
    axes[0].set_title(f"task {name}: link {'rates' if rates else 'angles'}")
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("time t (s)")
    return fig


def _limit_text(limits) -> str:
    """``1000`` for equal per-joint limits, ``[50, 30]`` otherwise."""
    limits = tuple(limits)
    return f"{limits[0]:g}" if len(set(limits)) == 1 else "[" + ", ".join(f"{v:g}" for v in limits) + "]"


def _torques_figure(name, task, task_runs, n, limit):
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(n, 1, figsize=(7.5, 1.2 + 2.2 * n), sharex=True, layout="constrained", squeeze=False)
    axes = axes[:, 0]
    for i, ax in enumerate(axes):
        for label, r in task_runs:
            ax.plot(r.t, r.u[:, i], label=_generic_legend(label, r, task), **_style(label))
        ax.axhline(limit[i], color="0.5", ls="--", lw=0.8)
        ax.axhline(-limit[i], color="0.5", ls="--", lw=0.8, label="torque limit")
        ax.set_ylim(-1.1 * limit[i], 1.1 * limit[i])
        ax.set_ylabel(f"u_{i + 1} (N m)")
        ax.grid(True, alpha=0.3)
    axes[0].set_title(f"task {name}: motor torques")
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("time t (s)")
    return fig


def _path_figure(name, task, task_runs, arm):
    import matplotlib.pyplot as plt

    from .reference import end_effector

    fig, ax = plt.subplots(figsize=(6.4, 6.8), layout="constrained")
    shown = []
    for label, r in task_runs:
        p = np.array([end_effector(arm, q) for q in r.q_link[::10]])
        ax.plot(p[:, 0], p[:, 1], label=_generic_legend(label, r, task), **_style(label))
        if not r.diverged:
            shown.append(p)
    uk = dict(task_runs)["U-K"]
    stride = slice(None, None, 10)
    p_uk = np.array([end_effector(arm, q) for q in uk.q_link[stride]])
    desired = p_uk - uk.task_error[stride, :2]  # p_d(t) = p - e, exactly
    ax.plot(desired[:, 0], desired[:, 1], label="desired path", **_style("reference"))
    start = end_effector(arm, uk.q_link[0])
    ax.plot([start[0]], [start[1]], "ks", ms=5, label="start (arm hanging, q = 0)")
    shown += [desired, np.array([start])]
    pts = np.vstack(shown)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.08 * max(float(np.max(hi - lo)), 1e-3)
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("end-effector x (m)")
    ax.set_ylabel("end-effector y (m)")
    ax.set_title(f"task {name}: end-effector path, 0-{uk.t[-1]:g} s")
    fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncol=2, fontsize=8)
    ax.grid(True, alpha=0.3)
    return fig


def generic_figure_names(config: Config) -> dict[str, list[tuple[str, str]]]:
    """``{task: [(file name, caption), ...]}`` of the generic report's figures."""
    out = {}
    for name, task in config.tasks.items():
        rows = [(f"{name}_error.png", f"task {name}: error norm"),
                (f"{name}_{'rates' if task.kind == 'joint_velocity' else 'angles'}.png",
                 f"task {name}: link {'rates' if task.kind == 'joint_velocity' else 'angles'}"),
                (f"{name}_torques.png", f"task {name}: motor torques")]
        if task.kind == "end_effector":
            rows.append((f"{name}_path.png", f"task {name}: end-effector path"))
        out[name] = rows
    return out


def generic_figures(runs: dict, config: Config, out: Path, loop: LoopModel | None = None) -> list[Path]:
    """Write the figures of every task of ``config`` as PNG into ``out`` (see :func:`generic_figure_names`).

    With a ``loop`` (the runs went through it) the titles name it.
    """
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    n, limit = config.arm.n, config.arm.torque_limit
    paths = []
    for name, names in generic_figure_names(config).items():
        task = config.task(name)
        task_runs = _task_runs(runs, name, task)
        makers = [lambda: _error_figure(name, task, task_runs), lambda: _links_figure(name, task, task_runs, n),
                  lambda: _torques_figure(name, task, task_runs, n, limit)]
        if task.kind == "end_effector":
            makers.append(lambda: _path_figure(name, task, task_runs, config.arm))
        for (file_name, _caption), make in zip(names, makers):
            fig = make()
            if loop is not None:
                fig.axes[0].set_title(f"{fig.axes[0].get_title()}; loop {loop.name}")
            path = out / file_name
            fig.savefig(path, dpi=100)
            plt.close(fig)
            paths.append(path)
    return paths


def _task_definition(task) -> str:
    if task.kind == "joint_angle":
        text = "q_d = [" + ", ".join(e.text for e in task.q_d) + "]"
    elif task.kind == "joint_velocity":
        text = "q_d' = [" + ", ".join(e.text for e in task.dq_d) + "]"
    elif task.kind == "end_effector":
        text = f"x_d = {task.x_d.text}, y_d = {task.y_d.text}"
    else:
        rows = "; ".join(", ".join(e.text for e in row) for row in task.A)
        text = f"A = [{rows}], c = [" + ", ".join(e.text for e in task.c) + "]"
    return f"`{text}`".replace("|", "\\|")


def generic_markdown(table: dict, config: Config, command: str, horizon: float = 10.0,
                     loop: LoopModel | None = None, plant: Arm | None = None) -> str:
    """The report of a config that is not the paper preset: set-up, metrics per task, figures.

    With a ``loop`` (the runs went through it) and/or another ``plant`` the set-up says so.
    """
    from .pid import PAPER_GAINS

    arm = config.arm
    names = generic_figure_names(config)
    raw = [name for name, task in config.tasks.items() if task.kind == "raw"]
    lines = [
        f"# Closed-loop report: U-K against PID on the full flexible-joint arm ({arm.n} "
        f"link{'s' if arm.n > 1 else ''})" + ("" if loop is None else f", through the loop `{loop.name}`"),
        "",
        f"Regenerate with `{command}`. Every number and figure below comes from that run. This config is not "
        "the paper's preset, so the report shows its own tasks and checks none of the paper's claims.",
        "",
        "## Set-up",
        "",
        f"- Arm: masses {list(arm.mass)} kg, lengths {list(arm.length)} m, centres of mass {list(arm.com)} m, "
        f"inertias {list(arm.inertia)} kg m^2, J = {list(arm.motor_inertia)} kg m^2, "
        f"K = {list(arm.stiffness)} N m/rad, gravity {arm.gravity:g} m/s^2, torque limit {_limit_text(arm.torque_limit)} N m.",
        "- Plant: the full 4n-state flexible-joint model, eqs (3)-(4); never the reduced slow/fast models.",
    ]
    lines += _through_lines(loop, plant, generic=True)
    lines += [f"- Initial state zero (arm hanging, at rest); {horizon:g} s per run."]
    if loop is None:
        lines += ["- Continuous mode (controller inside the right-hand side, SciPy LSODA, rtol 1e-8, atol 1e-10); "
                  "output every 0.1 ms.",
                  "- U-K: the generated C controller of each task, with the task's gains and fast law."]
    lines += [
        f"- PID (section 4.1 of the paper): Kp = diag{PAPER_GAINS.kp}, Ki = diag{PAPER_GAINS.ki}, "
        f"Kd = diag{PAPER_GAINS.kd}, one entry per task output (the last repeated for more outputs, the first "
        "ones taken for fewer), the same torque limit. **PID (motor)** feeds back the motor angles and rates, "
        "**PID (link)** the link angles and rates."
        + (f" Raw tasks ({', '.join(raw)}) have no PID baseline." if raw else ""),
        f"- **{CORRECTED}**: the U-K law with the corrected fast law, in the tables only, for the tasks "
        "configured with the paper's fast law (see [corrected_fast_law.md](../corrected_fast_law.md)).",
        "",
        metric_definitions("over the last 5 s (defined for runs longer than 5 s)"),
        "",
        "## Tasks",
        "",
        "| task | kind | definition | slow k, C1 | fast k, C1 | fast law |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, task in config.tasks.items():
        lines.append(f"| {name} | {task.kind} | {_task_definition(task)} | {task.slow.k:g}, {task.slow.C1:g} | "
                     f"{task.fast.k:g}, {task.fast.C1:g} | {task.fast_law} |")
    lines += ["", "## Metrics", ""]
    for name, task in config.tasks.items():
        unit = unit_of(task.kind)
        title = f"Task {name} ({task.kind}), error {ERROR_OF[task.kind]}" + (f" in {unit}" if unit else "")
        lines += [f"### {title}", ""] + _metrics_table(table, name, unit, _labels(loop, GENERIC_LABELS)) + [""]
    rate = "`continuous`" if loop is None else f"`{loop.rate:g}`, the loop's rate"
    lines += ["`metrics.csv` holds the same numbers, one row per run: `task`, `controller`, `rate_hz` "
              f"({rate}), then " + ", ".join(f"`{f}`" for f in Metrics.__dataclass_fields__)
              + " (empty where a table says n/a).", "",
              "## Figures", "",
              "U-K and PID on the same axes. The link-side PID is drawn up to where it diverges."
              + ("" if loop is None else f" Every run through the loop `{loop.name}`."), ""]
    for name, rows in names.items():
        lines += [f"### {name}", ""]
        for file_name, caption in rows:
            lines += [f"![{caption}]({file_name})", ""]
    return "\n".join(lines)
