"""The section 4 report: metric definitions, the paper's claims, the command."""

import numpy as np
import pytest

from fjm_codegen.reports import figures, markdown, report, runs
from fjm_codegen.sim.simulate import SimulationResult


def synthetic(t, components, u=None, limit=1000.0, horizon=None):
    components = np.asarray(components, dtype=float).reshape(len(t), -1)
    u = np.zeros((len(t), 2)) if u is None else np.asarray(u, dtype=float)
    return SimulationResult(
        t=t, x=np.zeros((len(t), 8)), u=u, error=np.linalg.norm(components, axis=1), task_error=components,
        status=np.zeros(len(t), dtype=int), task="x", task_kind="joint_angle", controller="test", backend="c",
        rate=None, horizon=horizon or float(t[-1]), torque_limit=limit)


# ---------------------------------------------------------------- metric definitions


def test_settling_time_of_an_exponential():
    tau = 0.5
    t = np.linspace(0, 10, 100_001)
    m = runs.metrics(synthetic(t, 0.3 * np.exp(-t / tau)))
    assert m.settling_time == pytest.approx(tau * np.log(1 / 0.02), abs=2e-4)  # 2 % band
    assert m.overshoot_percent == 0
    assert m.error_at_2s == pytest.approx(0.3 * np.exp(-2 / tau), rel=1e-6)
    assert m.steady_max == pytest.approx(0.3 * np.exp(-5 / tau), rel=1e-6)


def test_overshoot_of_a_damped_oscillation():
    zeta, wn = 0.3, 4.0
    wd = wn * np.sqrt(1 - zeta**2)
    t = np.linspace(0, 10, 200_001)
    # error of a second-order step response: starts at 1, first swing past zero is the classic overshoot
    e = np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / np.sqrt(1 - zeta**2) * np.sin(wd * t))
    m = runs.metrics(synthetic(t, e))
    assert m.overshoot_percent == pytest.approx(100 * np.exp(-zeta * np.pi / np.sqrt(1 - zeta**2)), rel=1e-4)


def test_saturation_and_torque_settling():
    t = np.linspace(0, 10, 10_001)  # 1 ms rows
    u = np.zeros((len(t), 2))
    u[t < 0.25, 0] = 1000.0  # at the limit for 0.25 s
    u[:, 1] = np.where(t < 1.0, 50 * np.sin(60 * t), 0.0)  # oscillates at 3000 N m/s until 1 s
    m = runs.metrics(synthetic(t, np.exp(-t), u))
    assert m.time_saturated == pytest.approx(0.25, abs=1.5e-3)
    assert m.peak_torque == 1000.0
    assert 0.9 < m.torque_settling_time <= 1.002


# ---------------------------------------------------------------- the paper's claims, measured


@pytest.fixture(scope="module")
def built(paper, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    return out, report.build_report(paper, out, rates=(5_000, 10_000), progress=False)


def test_report_files(built):
    out, _ = built
    text = (out / "report.md").read_text()
    assert runs.STATELESS not in text and "loop" not in text.split("## Set-up")[1].split("## Metrics")[0]
    for name, _caption in markdown.FIGURES:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"({name})" in text
    assert "rate_effect.png" in text
    header = (out / "metrics.csv").read_text().splitlines()[0]
    assert header.startswith("task,controller,rate_hz,settling_time,overshoot_percent,error_at_2s")


def test_uk_beats_motor_side_pid_where_the_paper_says(built):
    _, res = built
    m = res["metrics"]
    for task in ("angle", "velocity", "ellipse"):
        uk, pid = m[(task, "U-K")], m[(task, "PID (motor)")]
        assert uk.diverged_at is None and pid.diverged_at is None
        assert uk.steady_max < pid.steady_max / 5, task          # better error
        assert uk.settling_time < pid.settling_time, task         # faster convergence
        assert uk.overshoot_percent < pid.overshoot_percent, task  # less overshoot
        assert uk.error_at_2s < pid.error_at_2s, task
        assert uk.torque_settling_time < pid.torque_settling_time, task


def test_link_side_pid_is_reported_as_diverging(built):
    out, res = built
    for task in ("angle", "velocity", "ellipse"):
        assert res["metrics"][(task, "PID (link)")].diverged_at < 0.5
    assert "PID (link): diverges at t = " in (out / "report.md").read_text()


def test_velocity_error_claim_is_not_met_and_the_report_says_so(built):
    # The paper: U-K velocity error "only 1e-4 rad/s". Measured on the full plant with the
    # paper's fast law it is about ten times larger; the report must say so, not hide it.
    out, res = built
    v = res["metrics"][("velocity", "U-K")]
    assert v.steady_max > 2e-4
    claim = next(c for c in res["claims"] if "1e-4" in c.paper)
    assert not claim.holds
    text = (out / "report.md").read_text()
    assert "Where the measurement differs from the paper" in text
    assert "| **no** |" in text


def test_claims_that_hold_are_marked_as_holding(built):
    _, res = built
    held = {c.paper: c.holds for c in res["claims"]}
    assert held["better error accuracy than PID"]
    assert held["faster convergence than PID"]
    assert held["less overshoot than PID"]
    assert held["smaller end-effector tracking error than PID"]
    assert held["better in both x and y"]


def test_sampled_rates_in_report(built):
    _, res = built
    m = res["metrics"]
    # below ~10 kHz the sampled fast loop chatters; at 10 kHz it matches the continuous run
    assert m[("rate", "ellipse", 5_000)].time_saturated > 1.0
    assert m[("rate", "ellipse", 10_000)].steady_max == pytest.approx(m[("ellipse", "U-K")].steady_max, rel=0.05)


# ---------------------------------------------------------------- any other config: a generic report


def _edit_paper(old: str, new: str) -> str:
    from fjm_codegen.config.schema import preset_path

    text = preset_path("paper").read_text()
    assert old in text
    return text.replace(old, new, 1)


def test_paper_preset_is_recognised_by_content_not_by_name(paper, three_link, tmp_path):
    from dataclasses import replace

    from fjm_codegen.config import schema as config

    def load(text):
        path = tmp_path / "my_arm.toml"
        path.write_text(text)
        return config.load(path)

    assert runs.is_paper_preset(paper)
    assert runs.is_paper_preset(load(_edit_paper("", "# a copy under another name\n")))
    assert runs.is_paper_preset(load(_edit_paper('"0.2"', '"0.20"')))  # the same expression, written differently
    assert runs.is_paper_preset(replace(paper, tasks={k: replace(t, fast_law="corrected")
                                                        for k, t in paper.tasks.items()}))  # a run option
    assert not runs.is_paper_preset(three_link)
    assert not runs.is_paper_preset(load(_edit_paper("mass          = [8.0, 8.0]", "mass = [8.0, 8.5]")))
    assert not runs.is_paper_preset(load(_edit_paper('"0.2"', '"0.25"')))
    assert not runs.is_paper_preset(load(_edit_paper("[task.angle]", "[task.angle2]")))
    assert not runs.is_paper_preset(replace(paper, tasks={"angle": paper.task("angle")}))


def fake_simulate(sc):
    """A stand-in for simulate(scenario) with the right shapes: a decaying error; the link-side PID diverges at 0.3 s."""
    from fjm_codegen.sim.simulate import SimulationResult

    config, task, controller, horizon = sc.config, sc.task, sc.controller.kind, sc.horizon
    rate, pid_feedback = sc.loop.rate, sc.controller.pid_feedback

    task_obj, n = config.task(task), config.arm.n
    diverged = controller == "pid" and pid_feedback == "link"
    t = np.linspace(0, 0.3 if diverged else horizon, 301)
    comps = np.outer(np.exp(-3 * t), np.linspace(0.2, 0.4, task_obj.m))
    x = np.zeros((len(t), 4 * n))
    x[:, :n] = 0.1 * np.sin(t)[:, None]
    if diverged:
        comps[-1] = 1e6
    u = np.outer(np.cos(t), np.ones(n)) * np.asarray(config.arm.torque_limit) / 2
    return SimulationResult(t=t, x=x, u=u, error=np.linalg.norm(comps, axis=1), task_error=comps,
                            status=np.zeros(len(t), dtype=int), task=task, task_kind=task_obj.kind,
                            controller=str(controller), backend="c", rate=rate, horizon=horizon,
                            torque_limit=config.arm.torque_limit, diverged=diverged,
                            diverged_at=0.3 if diverged else None)


def _arm_config(n: int):
    from fjm_codegen.config import schema as config

    arm = {"mass": [1.0] * n, "length": [0.5] * n, "com": [0.25] * n, "inertia": [0.02] * n,
           "motor_inertia": [0.01] * n, "stiffness": [500.0] * n, "torque_limit": 20.0}
    gains = {"slow": {"k": 5.0, "C1": -20.0}, "fast": {"k": 10.0, "C1": -100.0}}
    qs = [f"q{i + 1}" for i in range(n)]
    tasks = {
        "hold": {"kind": "joint_angle", "q_d": [f"0.{i + 1}*sin(t)" for i in range(n)], **gains},
        "spin": {"kind": "joint_velocity", "dq_d": ["cos(t)"] * n, **gains},
        "reach": {"kind": "end_effector", "x_d": "0.1*sin(t)", "y_d": f"-{0.5 * n - 0.1}", **gains},
        "first": {"kind": "raw", "A": [["1"] + ["0"] * (n - 1)], "c": [f"cos(t) - 4*({qs[0]} - sin(t))"], **gains},
    }
    return config.from_dict({"arm": arm, "task": tasks}, source="generic.toml")


@pytest.mark.parametrize("n", [1, 2, 4])
def test_generic_report_of_every_task_kind(n, tmp_path, monkeypatch):
    monkeypatch.setattr(runs, "simulate", fake_simulate)
    cfg = _arm_config(n)
    res = report.build_report(cfg, tmp_path, horizon=6.0, progress=False, command="fjm-codegen report ...")
    assert not res["paper"] and res["claims"] == []
    text = (tmp_path / "report.md").read_text()
    names = figures.generic_figure_names(cfg)
    assert list(names) == ["hold", "spin", "reach", "first"]
    assert [f for f, _ in names["reach"]][-1] == "reach_path.png"
    assert "spin_rates.png" in dict(names["spin"]) and "hold_angles.png" in dict(names["hold"])
    assert not any(f.endswith("_path.png") for task in ("hold", "spin", "first") for f, _ in names[task])
    assert sorted(p.name for p in res["figures"]) == sorted(f for rows in names.values() for f, _ in rows)
    for rows in names.values():
        for file_name, caption in rows:
            assert (tmp_path / file_name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
            assert f"![{caption}]({file_name})" in text
    assert "Fig. 3" not in text and "The paper's claims" not in text and "Sampled data" not in text
    # one metrics table per task; the raw task has no PID rows, the link-side PID shows its divergence
    for task, unit in (("hold", "rad"), ("spin", "rad/s"), ("reach", "m")):
        assert f"### Task {task} (" in text and f"error at 2 s ({unit})" in text
    assert "### Task first (raw), error ||A q' - c||, the constraint violation" in text
    assert "PID (link): diverges at t = 0.300 s" in text
    rows = (tmp_path / "metrics.csv").read_text().splitlines()
    keys = [tuple(r.split(",")[:2]) for r in rows[1:]]
    assert keys == [(t, f'"{c}"') for t in ("hold", "spin", "reach") for c in runs.GENERIC_LABELS] + [
        ("first", '"U-K"'), ("first", '"U-K (corrected fast law)"')]


def test_metrics_table_columns_are_defined_once():
    """Both reports take their columns from one list: a new entry (say, a verdict) appears in every table."""
    m = runs.Metrics(0.5, 1.0, 1e-3, 1e-4, 5e-5, 20.0, 0.0, 0.1, None, "saturated")
    lines = markdown._metrics_table({("a", "U-K"): m}, "a", "rad", ["U-K"])
    assert lines[0].count("|") == len(markdown._metric_columns("rad")) + 2
    assert lines[0].startswith("| controller | verdict |")
    assert lines[1] == "| --- |" + " ---: |" * len(markdown._metric_columns("rad"))
    assert lines[2] == "| U-K | saturated | 0.5 | 1 | 1.00e-03 | 1.00e-04 | 5.00e-05 | 20 | 0 | 0.1 |"


@pytest.fixture(scope="module")
def three_link_report(tmp_path_factory):
    """The command itself, in-process, on the three-link preset (an end-effector and a raw task)."""
    from fjm_codegen.cli import main as cli
    from fjm_codegen.config.schema import preset_path

    out = tmp_path_factory.mktemp("three_link_report")
    code = cli.main(["report", "--config", str(preset_path("three_link")), "--out", str(out)])
    return code, out


def test_report_command_on_the_three_link_preset(three_link_report, three_link):
    code, out = three_link_report
    assert code == 0
    text = (out / "report.md").read_text()
    assert "(3 links)" in text and "checks none of the paper's claims" in text
    for rows in figures.generic_figure_names(three_link).values():
        for file_name, _ in rows:
            assert (out / file_name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
            assert f"({file_name})" in text
    assert (out / "circle_path.png").exists() and not (out / "level_tool_path.png").exists()
    import csv

    with open(out / "metrics.csv", newline="") as f:
        rows = {(r["task"], r["controller"]): r for r in csv.DictReader(f)}
    assert set(rows) == {("circle", c) for c in runs.GENERIC_LABELS} | {
        ("level_tool", "U-K"), ("level_tool", "U-K (corrected fast law)")}
    uk, pid = rows[("circle", "U-K")], rows[("circle", "PID (motor)")]
    assert float(uk["error_at_2s"]) < float(pid["error_at_2s"]) / 10  # the runs are real
    # U-K settles; the motor-side PID enters the 2 % band only at 9.2 s, too late to count (less than the
    # 10 % of the run it must then hold): not settled
    assert uk["settling_time"] != "" and (pid["settling_time"] == ""
                                          or float(uk["settling_time"]) < float(pid["settling_time"]))
    assert rows[("circle", "PID (link)")]["diverged_at"] != ""



def test_compare_fast_laws_on_the_three_link_preset(tmp_path, capsys):
    from fjm_codegen.cli import main as cli
    from fjm_codegen.config.schema import preset_path

    code = cli.main(["compare-fast-laws", "--config", str(preset_path("three_link")), "--out", str(tmp_path),
                     "--monte-carlo", "1", "--uncertainty", "0.01"])
    assert code == 0, capsys.readouterr().err
    text = (tmp_path / "fast_law_comparison.md").read_text()
    assert "the config's gains (not the paper's preset)" in text
    for task, unit in (("circle", "m"), ("level_tool", "-")):
        for mode in ("continuous", "10000 Hz"):
            assert f"| {task} | {unit} | {mode} |" in text
        for law in ("paper", "corrected"):
            assert f"| {task} | 0.01 | {law} |" in text
    assert "| angle |" not in text and "stated future work" not in text

ONE_LINK = """
[arm]
mass          = [1.0]
length        = [0.5]
com           = [0.25]
inertia       = [0.02]
motor_inertia = [0.01]
stiffness     = [500.0]
gravity       = 9.81
torque_limit  = 20.0

[task.swing]
kind = "joint_angle"
q_d  = ["0.5*sin(t)"]
slow = { k = 5.0, C1 = -20.0 }
fast = { k = 10.0, C1 = -100.0 }
"""


def test_report_of_a_one_link_arm(tmp_path):
    from fjm_codegen.config import schema as config

    path = tmp_path / "one_link.toml"
    path.write_text(ONE_LINK)
    cfg = config.load(path)
    res = report.build_report(cfg, tmp_path / "r", horizon=6.0, progress=False)
    assert not res["paper"]
    assert sorted(p.name for p in res["figures"]) == ["swing_angles.png", "swing_error.png", "swing_torques.png"]
    m = res["metrics"]
    assert set(m) == {("swing", c) for c in runs.GENERIC_LABELS}
    uk, pid = m[("swing", "U-K")], m[("swing", "PID (motor)")]
    assert uk.diverged_at is None and pid.diverged_at is None
    assert uk.steady_max < 2e-3 and uk.steady_max < pid.steady_max  # the reference starts at q = 0: no settling time
    text = (tmp_path / "r" / "report.md").read_text()
    assert "(1 link)" in text and "![task swing: link angles](swing_angles.png)" in text


# ---------------------------------------------------------------- through a loop model


@pytest.fixture(scope="module")
def fci_report(tmp_path_factory):
    """``report --loop fci`` on the paper preset, the command itself, in-process."""
    from fjm_codegen.cli import main as cli

    out = tmp_path_factory.mktemp("fci_report")
    code = cli.main(["report", "--loop", "fci", "--out", str(out)])
    return code, out


def _csv_rows(path):
    import csv

    with open(path, newline="") as f:
        return {(r["task"], r["controller"]): r for r in csv.DictReader(f)}


def test_report_through_the_fci_loop(fci_report, paper, capsys):
    code, out = fci_report
    assert code == 0
    text = (out / "report.md").read_text()
    assert text.startswith("# Section 4 of the paper through the loop `fci`")
    assert "--loop fci`" in text.splitlines()[2]  # the regenerate command
    assert paper.loop("fci").describe() in text
    for name, _caption in markdown.FIGURES:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"({name})" in text
    # the loop sets the rate: no rate section; the claims are about the ideal loop: none checked
    assert not (out / "rate_effect.png").exists() and "## Sampled data" not in text
    assert "| where | the paper says |" not in text and "about the ideal loop" in text
    assert text.count("| controller | verdict |") == 3
    rows = _csv_rows(out / "metrics.csv")
    assert set(rows) == {(task, label) for task in runs.PAPER_TASKS
                         for label in list(runs.CONTROLLERS) + [runs.CORRECTED, runs.STATELESS]}
    assert {r["rate_hz"] for r in rows.values()} == {"1000"}
    for task in runs.PAPER_TASKS:
        # the paper's fast poles (-1e3, -1e4 rad/s) need about 10 kHz: at 1 kHz the U-K run is not ok,
        # and the stateless controller (rates by differences, no delay compensation) does worse still
        assert rows[(task, "U-K")]["verdict"] != "ok", task
        assert rows[(task, runs.STATELESS)]["verdict"] == "diverged", task
        assert f"| {runs.STATELESS}: diverges at t = " in text


def test_report_through_the_ideal_loop(paper, tmp_path):
    """The same report through the ideal loop (exact state, 10 kHz): every U-K row is ok."""
    res = report.build_report(paper, tmp_path, horizon=3.0, progress=False, loop="ideal",
                              command="fjm-codegen report --out r --loop ideal")
    assert res["claims"] == [] and res["loop"].name == "ideal"
    m = res["metrics"]
    for task in runs.PAPER_TASKS:
        assert m[(task, "U-K")].verdict == "ok", task
        assert m[(task, runs.STATELESS)].verdict == "ok", task  # nothing to estimate in the ideal loop
        assert res["runs"][(task, "U-K")].loop.name == "ideal"
        assert res["runs"][(task, "PID (motor)")].rate == 10_000
    text = (tmp_path / "report.md").read_text()
    assert "Loop `ideal`" in text and f"| {runs.STATELESS} | ok |" in text


def test_generic_report_through_a_loop_runs_everything_through_it(tmp_path, monkeypatch):
    """Any config: every run gets the loop, the stateless row runs the stateless controller."""
    from fjm_codegen.config import schema as config

    calls = []

    def recording(sc):
        calls.append((sc.task, sc.controller.kind, sc.loop.model, sc.controller.stateless))
        return fake_simulate(sc)

    monkeypatch.setattr(runs, "simulate", recording)
    base = _arm_config(2)
    loop = config.LoopModel(name="slow", rate=500.0, delay=1, velocity="estimated")
    cfg = config.Config(arm=base.arm, tasks=base.tasks, loops={"slow": loop})
    res = report.build_report(cfg, tmp_path, horizon=6.0, progress=False, loop="slow", command="c")
    assert not res["paper"] and calls and all(c[2] is loop for c in calls)
    assert sum(c[3] for c in calls) == len(cfg.tasks)  # one stateless run per task
    text = (tmp_path / "report.md").read_text()
    assert ", through the loop `slow`" in text.splitlines()[0] and loop.describe() in text
    assert "generate --loop slow" in text and "Continuous mode" not in text
    assert f"| {runs.STATELESS} |" in text
    assert {r["rate_hz"] for r in _csv_rows(tmp_path / "metrics.csv").values()} == {"500"}


def test_compare_fast_laws_through_the_mcu_loop(tmp_path, capsys, monkeypatch):
    """``compare-fast-laws --loop mcu``: the tracking rows and the Monte-Carlo runs go through the loop."""
    from fjm_codegen.cli import main as cli
    from fjm_codegen.reports import fast_laws as fast_law_report
    from fjm_codegen.sim.simulate import simulate

    monkeypatch.setattr(fast_law_report, "run_target_cost", lambda *a, **k: {})  # QEMU cost: not the point here
    code = cli.main(["compare-fast-laws", "--loop", "mcu", "--out", str(tmp_path), "--monte-carlo", "1",
                     "--uncertainty", "0.01"])
    assert code == 0, capsys.readouterr().err
    text = (tmp_path / "fast_law_comparison.md").read_text()
    assert text.startswith("# Paper's fast law against the corrected fast law, through the loop `mcu`")
    assert "--loop mcu`" in text and "10000 Hz, delay 1, link 17-bit" in text
    assert "continuous" not in text.split("## Tracking")[1].split("## Per-step")[0]
    assert "stated future work" not in text  # the conclusion was drawn without a loop
    # 17-bit encoders and estimated rates: the exact angle task is no longer exact (1e-11 rad without a loop)
    angle = next(line for line in text.splitlines() if line.startswith("| angle | rad | loop mcu |"))
    assert float(angle.split("|")[4]) > 1e-7
    # the Monte-Carlo nominal plant is the run through the loop, not the continuous one
    # (corrected law: about 1e-7 rad/s at 10 s without a loop, 3.5e-5 through mcu)
    nominal = next(line for line in text.splitlines() if line.startswith("| velocity | 0.01 | corrected |"))
    from fjm_codegen.config import load as load_config

    through = simulate(fast_law_report.with_fast_law(load_config(), "corrected"), "velocity", "uk",
                       loop="mcu", horizon=10.0).error[-1]
    assert float(nominal.split("|")[4]) == pytest.approx(through, rel=1e-2)
