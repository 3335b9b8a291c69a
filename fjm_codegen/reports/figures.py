"""The report's figures: the paper's Figs 3-10 and the sampled-data rates, or any config's per-task figures (PNG)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fjm_codegen.config.schema import Config, LoopModel
from fjm_codegen.reports.runs import CONTROLLERS, ERROR_OF, RATES, _task_runs, unit_of
from fjm_codegen.sim.simulate import SimulationResult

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
        from fjm_codegen.check.reference import end_effector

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


def _generic_legend(label: str, result: SimulationResult, task) -> str:
    names = {"U-K": f"U-K ({task.fast_law} fast law)", "PID (motor)": "PID, motor-side feedback",
             "PID (link)": "PID, link-side feedback"}
    text = names[label]
    if result.diverged:
        text += f" (diverges, t = {result.diverged_at:.2f} s)"
    return text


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

    from fjm_codegen.check.reference import end_effector

    fig, ax = plt.subplots(figsize=(6.4, 6.8), layout="constrained")
    shown = []
    for label, r in task_runs:
        p = np.array([end_effector(arm, q)[:2] for q in r.q_link[::10]])  # a URDF arm's tip: seen from above
        ax.plot(p[:, 0], p[:, 1], label=_generic_legend(label, r, task), **_style(label))
        if not r.diverged:
            shown.append(p)
    uk = dict(task_runs)["U-K"]
    stride = slice(None, None, 10)
    p_uk = np.array([end_effector(arm, q)[:2] for q in uk.q_link[stride]])
    desired = p_uk - uk.task_error[stride, :2]  # p_d(t) = p - e, exactly
    ax.plot(desired[:, 0], desired[:, 1], label="desired path", **_style("reference"))
    start = end_effector(arm, uk.q_link[0])[:2]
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
