"""The report's text: the paper's claims checked, the metrics tables, report.md and metrics.csv."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fjm_codegen.config.schema import Arm, Config, LoopModel
from fjm_codegen.reports.figures import _limit_text, generic_figure_names
from fjm_codegen.reports.runs import (
    CONTROLLERS,
    CORRECTED,
    ERROR_OF,
    GENERIC_LABELS,
    RATES,
    STATELESS,
    UNITS,
    Metrics,
    metric_definitions,
    unit_of,
)
from fjm_codegen.sim.simulate import SimulationResult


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


def _urdf_arm_line(arm: Arm) -> str:
    """The set-up line of a URDF arm: its file, chain and joints, and the drive parameters."""
    chain = arm.chain
    locked = f"; held at zero: {', '.join(chain.locked)}" if chain.locked else ""
    return (f"- Arm: the URDF `{arm.urdf}`, chain {chain.root} to {chain.tip}, joints "
            f"{', '.join(j.name for j in chain.joints)}{locked}; masses they carry "
            f"{[round(m, 6) for m in arm.mass]} kg, J = {list(arm.motor_inertia)} kg m^2, "
            f"K = {list(arm.stiffness)} N m/rad, gravity {list(arm.gravity_vector)} m/s^2 (root frame), "
            f"torque limit {_limit_text(arm.torque_limit)} N m.")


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
    from fjm_codegen.sim.pid import PAPER_GAINS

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


def _task_definition(task) -> str:
    if task.kind == "joint_angle":
        text = "q_d = [" + ", ".join(e.text for e in task.q_d) + "]"
    elif task.kind == "joint_velocity":
        text = "q_d' = [" + ", ".join(e.text for e in task.dq_d) + "]"
    elif task.kind == "end_effector":
        text = ", ".join(f"{k} = {e.text}" for k, e in zip(("x_d", "y_d", "z_d"), task.position_d))
        if task.tool_axis is not None:
            text += (f", tool axis {list(task.tool_axis)} along "
                     f"[{', '.join(e.text for e in task.axis_d)}]")
    else:
        rows = "; ".join(", ".join(e.text for e in row) for row in task.A)
        text = f"A = [{rows}], c = [" + ", ".join(e.text for e in task.c) + "]"
    return f"`{text}`".replace("|", "\\|")


def generic_markdown(table: dict, config: Config, command: str, horizon: float = 10.0,
                     loop: LoopModel | None = None, plant: Arm | None = None) -> str:
    """The report of a config that is not the paper preset: set-up, metrics per task, figures.

    With a ``loop`` (the runs went through it) and/or another ``plant`` the set-up says so.
    """
    from fjm_codegen.sim.pid import PAPER_GAINS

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
        _urdf_arm_line(arm) if arm.spatial else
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
