"""The loop's edges: recovery after a dropout, the stateful controller's rate bound,
the summary of a diverged run, negative values on the command line, a dropout outside the run.

Every item is checked through the command line (``fjm_codegen.cli.main``, in process, so that the
compiled loop is built once), against figures computed here from the config and the run itself.
"""
from __future__ import annotations

import math
import re

import numpy as np
import pytest

from fjm_codegen.cli.common import UsageError
from fjm_codegen.cli.main import build_parser, main
from fjm_codegen.config import schema as config
from fjm_codegen.law.estimator import design

#: The gains ``tune --task ellipse --loop fci`` finds (docs/real_loop.md), so that no test has to tune.
TUNED = """
slow = { k = 31.7, C1 = -529.0 }
fast = { k = 12.4, C1 = -0.2 }
fast_law = "corrected"
"""


def tuned_text() -> str:
    text = config.preset_path("paper").read_text()
    old = 'y_d  = "-0.6*cos(t)"\nslow = { k = 5.0, C1 = -20.0 }\nfast = { k = 10.0, C1 = -100.0 }\n'
    assert old in text
    return text.replace(old, 'y_d  = "-0.6*cos(t)"' + TUNED)


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    path = tmp_path_factory.mktemp("tuned") / "tuned.toml"
    path.write_text(tuned_text())
    return path


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def error_samples(summary: str) -> int:
    found = re.search(r"\((\d+) sample\(s\) with a controller error", summary)
    return int(found.group(1)) if found else 0


def read_csv(path):
    data = np.genfromtxt(path, delimiter=",", names=True)
    return data["t"], data["error"]


# ---------------------------------------------------------------- 1. recovery after a dropout


@pytest.fixture(scope="module")
def no_dropout(tuned, tmp_path_factory):
    out = tmp_path_factory.mktemp("clean") / "run.csv"
    assert main(["simulate", "--config", str(tuned), "--task", "ellipse", "--loop", "fci", "--out", str(out)]) == 0
    return read_csv(out)


@pytest.mark.parametrize("start, count, window", [(3.0, 2000, (8.0, 10.0)), (6.0, 1000, (8.5, 10.0))])
def test_after_a_dropout_the_controller_is_back_at_the_first_good_sample(tuned, no_dropout, capsys, tmp_path,
                                                                         start, count, window):
    """N lost samples cost N - max_coast samples of zero torque (the coasting ones are not errors), and the
    tracking error returns to the level of the run without a dropout (within 2x)."""
    cfg = config.load(tuned)
    max_coast = design(cfg.arm, cfg.loop("fci")).max_coast
    assert max_coast == round(cfg.loop("fci").max_coast * cfg.loop("fci").rate) == 10
    out = tmp_path / "run.csv"
    code, stdout, _ = run(capsys, "simulate", "--config", tuned, "--task", "ellipse", "--loop", "fci",
                          "--dropout", f"{start:g},{count}", "--out", out)
    assert code == 0
    summary = stdout.splitlines()[0]
    assert summary.startswith("ellipse uk-loop (loop fci) backend=c: lost ("), summary
    errors = error_samples(summary)
    assert errors == count - max_coast, summary  # before the fix: 4608 for 2000 lost, 1353 for 1000
    t, e = read_csv(out)
    t0, e0 = no_dropout
    sel, sel0 = (t >= window[0]) & (t <= window[1]), (t0 >= window[0]) & (t0 <= window[1])
    assert np.max(e[sel]) <= 2.0 * np.max(e0[sel0]), (np.max(e[sel]), np.max(e0[sel0]))
    assert np.max(e0[sel0]) < 5e-6  # and that level is the loop-tuned one


def test_a_plant_that_differs_from_the_model_is_never_gated(tuned, tmp_path):
    """The gate bounds the move since the last sample used by max_rate times the time elapsed plus the
    noise floor, not by the model's prediction: a plant 10 % heavier than the model, tracked 2 mm off,
    has every sample used."""
    from fjm_codegen.sim.simulate import simulate

    cfg = config.load(tuned)
    heavy = tmp_path / "heavy.toml"
    heavy.write_text(tuned_text().replace("mass          = [8.0, 8.0]", "mass          = [8.8, 8.8]"))
    plant = config.load(heavy).arm
    assert plant.mass == (8.8, 8.8)
    r = simulate(cfg, "ellipse", loop="fci", horizon=4.0, plant=plant)
    assert set(r.status.tolist()) == {0}
    # model error shows in the tracking (less with the disturbance estimate's integral action), not the gate
    assert float(np.max(r.error[r.t >= 2.0])) < 1e-2


@pytest.fixture(scope="module")
def recorded(tuned):
    """A run with 700 samples lost from 0.5 s (the arm falls for 0.7 s, 3.9 rad), and what it measured."""
    from fjm_codegen.sim.simulate import simulate

    cfg = config.load(tuned)
    r = simulate(cfg, "ellipse", loop="fci", horizon=1.5, dropout=(0.5, 700))
    return cfg, r


def test_the_first_sample_after_a_long_dropout_restarts_the_estimate(recorded):
    """The generated C step and its Python mirror (fjm_codegen.target.steps.reference_steps) on the host, on the
    measurements of a recorded run: a sample one period late is used; after 0.7 s without measurements
    (the arm swung further than max_rate allows in max_coast + 1 periods), the first finite sample is used
    and the estimate's angles are that sample."""
    from fjm_codegen.codegen.emit import emit_controller
    from fjm_codegen.law.uk import build_law
    from fjm_codegen.model.planar import derive
    from fjm_codegen.target.steps import StepCases, reference_steps, run_steps_on_host

    cfg, r = recorded
    est = design(cfg.arm, cfg.loop("fci"))
    y = r.meas.copy()
    k_late = 300
    y[k_late] = y[k_late - 1]  # the sample of t_299 arrives again at t_300
    k_back = 500 + 700
    assert np.all(np.isnan(y[500:k_back])) and np.all(np.isfinite(y[k_back:]))
    moved = float(np.max(np.abs(y[k_back] - y[499])))
    old_bound = est.max_jump[0] * (est.max_coast + 2) + est.jump_floor[0]
    assert moved > old_bound, (moved, old_bound)  # what the old gate, capped at max_coast + 1, refused
    emitted = emit_controller(build_law(derive(cfg.arm), cfg.task("ellipse"), cfg.pinv), "double", cfg.source,
                              estimator=est)
    x0 = np.zeros(4 * cfg.arm.n)
    status, u_ref, x_ref = reference_steps(cfg, "ellipse", "double", "fci", x0, r.t, y)
    scale = np.maximum(np.abs(u_ref).max(axis=1), 1.0)
    host = run_steps_on_host(emitted, StepCases("ellipse", "double", "fci", x0, r.t, y, status, u_ref, x_ref,
                                                scale))
    assert host.status.tolist() == status.tolist()
    assert status[k_late] == 0  # used
    assert status[500:510].tolist() == [3] * 10 and set(status[510:k_back].tolist()) == {4}
    assert status[k_back] == 0 and set(status[k_back:].tolist()) == {0}
    meas = list(est.measured)
    np.testing.assert_array_equal(host.x[k_back, meas], y[k_back])  # the reset: the measured angles
    # step by step from the build's own state: the estimate to rounding, the torque to the law's (the
    # reference differentiates e_s by finite differences, the build by AD)
    _, u_step, x_step = reference_steps(cfg, "ellipse", "double", "fci", x0, r.t, y, observed=(host.u, host.x))
    np.testing.assert_allclose(host.x, x_step, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(host.u, u_step, rtol=1e-9, atol=1e-6)
    # the whole sequence on its own: the disturbance estimate integrates those torque differences (2e-10
    # of the torque per step) over 1,500 steps
    np.testing.assert_allclose(host.x, x_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(host.u, u_ref, rtol=1e-5, atol=1e-3)


# ---------------------------------------------------------------- 3. the rate bound of the stateful controller


def _macro(header: str, name: str) -> float:
    return float(re.search(rf"^#define {name} (\S+)$", header, re.M).group(1).rstrip("f"))


def test_generate_states_the_stateful_rate_bound_in_header_and_stdout(tuned, capsys, tmp_path):
    from fjm_codegen.law.estimator import STEP_RATE_BOUND

    cfg = config.load(tuned)
    code, out, err = run(capsys, "generate", "--config", tuned, "--loop", "fci", "--task", "ellipse",
                         "--out", tmp_path / "g")
    assert code == 0 and "warning" not in err
    header = (tmp_path / "g" / "ellipse" / "fjm_ellipse.h").read_text()
    fastest = max(cfg.task("ellipse").fast.k, -cfg.task("ellipse").fast.C1) * math.sqrt(min(cfg.arm.stiffness))
    assert _macro(header, "FJM_ELLIPSE_MIN_RATE_HZ") == pytest.approx(fastest, rel=1e-12)  # 1240: stateless
    step_rate = _macro(header, "FJM_ELLIPSE_STEP_MIN_RATE_HZ")
    assert step_rate == pytest.approx(fastest / STEP_RATE_BOUND, rel=1e-12)
    assert step_rate < _macro(header, "FJM_ELLIPSE_RATE_HZ") == 1000.0 < _macro(header, "FJM_ELLIPSE_MIN_RATE_HZ")
    assert "fjm_ellipse_step, which predicts over the delay" in header and ': supported' in header
    # stdout says what the header says
    assert f"fjm_ellipse_control: fast-loop poles -{fastest:.6g}" in out
    assert f"fjm_ellipse_step: control rate >= {step_rate:.6g} Hz (|lambda_max| T <= {STEP_RATE_BOUND:g}" in out
    assert "loop fci runs at 1000 Hz: supported" in out


def test_generate_warns_when_the_loop_is_too_slow_for_the_stateful_controller(capsys, tmp_path):
    code, out, err = run(capsys, "generate", "--loop", "fci", "--task", "ellipse", "--out", tmp_path / "g")
    assert code == 0
    assert "loop fci runs at 1000 Hz: too slow" in out
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fjm-codegen: warning: task ellipse: loop fci runs at 1000 Hz")
    assert "6666.67 Hz" in lines[0]  # 1e4 rad/s / 1.5


def test_the_stateful_bound_is_where_the_loop_still_tracks(tuned):
    """The measurement behind STEP_RATE_BOUND, on one case of benchmarks/stateful_rate.py: the tuned slow
    gains at 1 kHz track at |lambda_max| T = 1.5 as well as at 0.5, and not at 2."""
    from fjm_codegen.design.closed_loop import closed_loop
    from fjm_codegen.law.estimator import STEP_RATE_BOUND
    from fjm_codegen.sim.loop import METRICS
    from fjm_codegen.sim.scenario import Scenario
    from fjm_codegen.sim.verdict import classify, task_scale

    cfg = config.load(tuned)
    horizon = 4.0
    cl = closed_loop(Scenario.of(cfg, "ellipse", horizon=horizon, loop=cfg.loop("fci")))
    root = math.sqrt(1.0 / min(cfg.arm.stiffness))
    ratios = (0.5, STEP_RATE_BOUND, 2.0)
    gains = [[31.7, -529.0, ratio * 1000.0 * root, -0.0161 * ratio * 1000.0 * root] for ratio in ratios]
    metrics, _ = cl.evaluate(np.array(gains))
    rows = [dict(zip(METRICS, m)) for m in metrics]
    verdicts = [classify(m, horizon, task_scale(cfg.arm, cfg.task("ellipse"))) for m in rows]
    assert verdicts[:2] == ["ok", "ok"] and verdicts[2] != "ok", verdicts
    assert rows[1]["error_steady"] <= 2 * rows[0]["error_steady"]


# ---------------------------------------------------------------- 5. a diverged run's summary


def test_a_diverged_run_prints_n_a_not_zero(capsys):
    code, out, _ = run(capsys, "simulate", "--task", "ellipse", "--loop", "fci", "--stateless", "--horizon", "3")
    assert code == 0
    summary = out.splitlines()[0]
    assert ": diverged at t = " in summary
    assert "final error n/a;" in summary and "steady max n/a;" in summary and "at the limit n/a after" in summary
    assert "0.000e+00" not in summary
    assert re.search(r"max \|u\| [0-9.]+ N m", summary)  # a figure the run did reach stays


def test_a_diverged_run_has_no_steady_error_in_its_metrics(paper):
    from fjm_codegen.sim.simulate import simulate

    r = simulate(paper, "ellipse", loop="fci", stateless=True, horizon=3.0)
    assert r.verdict == "diverged"
    assert all(math.isnan(r.metrics[k]) for k in ("error_steady", "error_steady_early", "error_steady_late"))


# ---------------------------------------------------------------- 8. values that start with a minus sign


SUBCOMMANDS = ("simulate", "sweep", "tune", "report", "compare-fast-laws", "target", "excite", "identify")


def _value_options():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for name in SUBCOMMANDS:
        for action in sub.choices[name]._actions:
            if action.option_strings and action.nargs is None and action.option_strings[0].startswith("--"):
                yield name, action.option_strings[0]


@pytest.mark.parametrize("value", ["-1,0.6,0", "-1e3", "-.5", "-100:-5:21"])
def test_every_option_of_the_subcommands_takes_a_value_with_a_minus_sign(value):
    """argparse reads '-1,0.6,0' as an unknown option unless told; every value-taking option of every
    subcommand gets the value and its own check (or an invalid-value message naming it)."""
    options = list(_value_options())
    assert len(options) > 40 and ("simulate", "--payload") in options and ("sweep", "--c1") in options
    for name, option in options:
        try:
            build_parser().parse_args([name, option, value])
            err = ""
        except UsageError as exc:  # the parser's one-line error: an invalid value names the option
            err = str(exc)
        assert "expected one argument" not in err, (name, option, err)
        assert "unrecognized arguments" not in err, (name, option, err)


BAD = [
    ("simulate_payload_negative_separate", ["simulate", "--task", "ellipse", "--payload", "-1,0.6,0"],
     "--payload: payload mass must be >= 0 kg, got -1.0"),
    ("simulate_dropout_negative_separate", ["simulate", "--task", "ellipse", "--loop", "fci", "--dropout", "-1,5"],
     "--dropout: need T >= 0 and N >= 1, got '-1,5'"),
    ("simulate_payload_at_negative_exponent",
     ["simulate", "--task", "ellipse", "--payload", "1,0.6,0", "--payload-at", "-1e-3"],
     "--payload-at: must be a time >= 0 s, got -0.001"),
    ("excite_slow_k_negative_exponent", ["excite", "--slow-k", "-5e0", "--slow-c1", "-2e1"],
     "--slow-k/--slow-c1: need k > 0 and C1 < 0, got k = -5, C1 = -20"),
    ("sweep_fast_gains_negative_exponent", ["sweep", "--fast-k", "-1", "--fast-c1", "-1e3"],
     "--fast-k/--fast-c1: need k > 0 and C1 < 0, got k=-1, C1=-1000"),
    ("simulate_dropout_after_horizon", ["simulate", "--task", "ellipse", "--loop", "fci", "--dropout", "12,5"],
     "--dropout: starts at 12 s, after the last sample of the run (10 s; --horizon 10): nothing would be lost"),
    ("simulate_dropout_between_last_sample_and_horizon",
     ["simulate", "--task", "ellipse", "--loop", "fci", "--horizon", "1.0005", "--dropout", "1.0002,5"],
     "--dropout: starts at 1.0002 s, after the last sample of the run (1 s; --horizon 1.0005): nothing would be "
     "lost"),
]


@pytest.mark.parametrize("case, argv, message", BAD, ids=[c[0] for c in BAD])
def test_bad_values_reach_their_check(case, argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, out, err = run(capsys, *argv)
    assert code == 2
    assert err == f"fjm-codegen: error: {message}\n"
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- 12. a dropout past the horizon


def test_a_dropout_that_runs_past_the_horizon_says_how_much_is_lost(capsys):
    code, out, err = run(capsys, "simulate", "--task", "ellipse", "--loop", "fci", "--dropout", "9.5,2000")
    assert code == 0
    lost = 501  # samples at 9.5, 9.501, ..., 10.0
    assert err == (f"fjm-codegen: note: --dropout: the run ends at 10 s, within the dropout: {lost} of its 2000 "
                   f"samples are lost, the rest would fall after the horizon\n")
    assert error_samples(out.splitlines()[0]) == lost - 10  # the first 10 coast
