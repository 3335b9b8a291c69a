"""Excitation design: the written task is the designed series, within its limits, better conditioned.

The trajectory is read back from the written config (sympy, not the design's
own series), its torques are taken by Newton-Euler (:mod:`fjm_codegen.check.reference`)
and the condition number is recomputed from the regressor with NumPy.
"""
from __future__ import annotations

import dataclasses
import tomllib

import numpy as np
import pytest
import sympy as sp

from fjm_codegen.cli import main as cli
from fjm_codegen.config import schema as config
from fjm_codegen.ident import excite
from fjm_codegen.check import reference
from fjm_codegen.ident import regressor


@pytest.fixture(scope="module")
def designed(tmp_path_factory):
    out = tmp_path_factory.mktemp("excite") / "excite.toml"
    code = cli.main(["excite", "--horizon", "6", "--period", "3", "--harmonics", "3", "--points", "30",
                     "--starts", "1", "--fast-k", "5", "--fast-c1", "-5", "--quiet", "--out", str(out)])
    assert code == 0
    return config.load(out)


def series(cfg):
    """``q_d(t)`` and its derivatives from the written expressions, by sympy."""
    t = sp.Symbol("t", real=True)
    exprs = [e.sym for e in cfg.task("excite").q_d]
    return [sp.lambdify(t, sp.Matrix([sp.diff(e, t, k) for e in exprs]), "numpy") for k in range(3)]


def test_task_is_written_and_keeps_the_config(designed, paper):
    task = designed.task("excite")
    assert task.kind == "joint_angle" and task.fast.k == 5 and task.fast.C1 == -5
    assert set(paper.tasks) < set(designed.tasks) and designed.arm == paper.arm
    assert set(designed.loops) == set(paper.loops)


def test_limits_start_and_period(designed):
    f, df, ddf = series(designed)
    lim = designed.excite_limits()
    assert lim.angle_limit == (1.5, 1.5) and lim.rate_limit == (3.0, 3.0) and lim.torque_limit == (500.0, 500.0)
    np.testing.assert_allclose(np.ravel(f(0.0)), 0, atol=1e-14)
    np.testing.assert_allclose(np.ravel(df(0.0)), 0, atol=1e-9)
    np.testing.assert_allclose(np.ravel(f(3.0)), 0, atol=1e-9)  # one period later: back at rest pose
    arm = designed.arm
    peak = np.zeros((3, 2))
    for tk in np.linspace(0, 3, 1201):
        q, dq, ddq = (np.ravel(g(tk)).astype(float) for g in (f, df, ddf))
        u = (reference.mass_matrix(arm, q) @ ddq + reference.bias(arm, q, dq) + np.asarray(arm.motor_inertia) * ddq
             + reference.motor_friction(arm, dq))
        peak = np.maximum(peak, np.abs([q, dq, u]))
    assert np.all(peak[0] <= 1.5 * (1 + 2e-3)) and np.all(peak[1] <= 3.0 * (1 + 2e-3))
    assert np.all(peak[2] <= 500.0)
    assert peak[0].max() > 0.1  # it moves


def test_condition_number_is_the_regressors_and_improves(paper):
    result = excite.design(paper, horizon=6, period=3, harmonics=3, points=30, starts=1)
    assert result.cond < 0.9 * result.cond_start
    # recompute the objective: stacked regressor at the 30 instants, rigid prediction, unit columns
    arm = dataclasses.replace(paper.arm, coulomb_smoothing=excite.DESIGN_SMOOTHING)
    t = 3.0 * np.arange(30) / 30
    q, dq, ddq = result.trajectory(t)
    tau = np.array([reference.mass_matrix(arm, a) @ c + reference.bias(arm, a, b) for a, b, c in zip(q, dq, ddq)])
    u = tau + np.asarray(arm.motor_inertia) * ddq
    Y, _ = regressor.stacked(arm, np.hstack([q, dq, ddq, q + tau / np.asarray(arm.stiffness), dq, ddq, u]))
    lay = regressor.layout(arm)
    damping = lay.group("joint_damping")
    Y = np.delete(Y, np.arange(damping.start, damping.stop), axis=1)
    Y = Y / np.linalg.norm(Y, axis=0)
    np.testing.assert_allclose(np.linalg.cond(Y), result.cond, rtol=1e-6)


def test_excite_limits_from_config(paper):
    text = config.preset_path("paper").read_text() + "\n[excite]\nangle_limit = [0.5, 0.4]\nrate_limit = 1.0\n"
    cfg = config.from_dict(tomllib.loads(text))
    assert cfg.excite_limits().angle_limit == (0.5, 0.4) and cfg.excite_limits().rate_limit == (1.0, 1.0)
    result = excite.design(cfg, horizon=6, period=3, harmonics=2, points=20, starts=1)
    assert np.all(result.peak_angle <= np.array([0.5, 0.4]) * (1 + 2e-3))
    assert np.all(result.peak_rate <= 1.0 * (1 + 2e-3))


def test_the_printed_next_steps_run_as_printed(tmp_path, monkeypatch, capsys):
    """``excite`` ends with the commands that log its task and identify the arm; run as printed, they write
    ``run.csv`` and ``identified.toml`` (the config has a ``[loop.log]``, 20-bit encoders at 1 kHz)."""
    import shlex

    monkeypatch.chdir(tmp_path)
    arm = tmp_path / "arm.toml"
    arm.write_text(config.preset_path("paper").read_text()
                   + "\n[loop.log]\nrate = 1000.0\nlink_encoder_bits = 20\nmotor_encoder_bits = 20\n")
    assert cli.main(["excite", "--config", str(arm), "--horizon", "10", "--harmonics", "3", "--points", "30",
                     "--starts", "1", "--fast-k", "5", "--fast-c1", "-5", "--quiet", "--out", "excite.toml"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert "run: " in line, line
    steps = line.split("run: ", 1)[1].split(" && ")
    assert [s.split()[:2] for s in steps] == [["fjm-codegen", "simulate"], ["fjm-codegen", "identify"]], steps
    for step in steps:
        assert cli.main(shlex.split(step)[1:]) == 0, step
    assert (tmp_path / "run.csv").exists() and config.load(tmp_path / "identified.toml").arm.n == 2


def test_next_steps_say_to_add_a_loop_when_there_is_none(tmp_path, capsys):
    from fjm_codegen.cli.excite import next_steps

    assert "add a loop model to excite.toml" in next_steps("excite.toml", 10.0, False)
    assert "add a loop" not in next_steps("excite.toml", 10.0, True)


def _benchmark(name):
    import importlib.util
    import sys
    from pathlib import Path

    bench = Path(__file__).resolve().parents[1] / "benchmarks"
    sys.path.insert(0, str(bench))
    try:
        spec = importlib.util.spec_from_file_location(f"bench_{name}", bench / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(bench))
    return module


def test_docs_excite_figures_are_the_benchmarks_output():
    """docs/identification.md's excite figures sit between the markers benchmarks/identification.py writes,
    in the form that benchmark gives the summary ``excite`` prints (numbers aside)."""
    import re

    bench = _benchmark("identification")
    doc = _benchmark("doc_markers").read("docs/identification.md", "excite_figures")
    lim = config.ExciteLimits(angle_limit=(1.5, 1.5), rate_limit=(3.0, 3.0), torque_limit=(500.0, 500.0))
    made = excite.ExciteResult(a=np.zeros((2, 5)), b=np.zeros((2, 5)), period=5.0, horizon=10.0, cond=2.5,
                               cond_start=4.25, limits=lim, peak_angle=np.array([0.95, 1.5]),
                               peak_rate=np.array([1.5, 2.9]), peak_torque=np.array([85.1, 31.2]),
                               wall_time=1.0, status="Solve_Succeeded")
    sentence = bench.excite_figures(made.summary(), 12.0)
    assert "0.95 and 1.5 rad" in sentence and "85.1 and 31.2 N m" in sentence
    shape = lambda text: re.sub(r"`\w+`\.$", "`S`.", re.sub(r"\d+(\.\d+)?", "N", text.strip()))  # noqa: E731
    assert shape(doc) == shape(sentence), doc


def test_written_config_keeps_the_source_lines(tmp_path):
    """excite writes its source config back with comments and layout: every line of the source is in the
    written file, in order, and the only new lines are the header and the task excite."""

    src = tmp_path / "arm.toml"
    src.write_text(config.preset_path("paper").read_text().replace("[pinv]", "# my own note\n[pinv]   # keep me"))
    out = tmp_path / "excite.toml"
    assert cli.main(["excite", "--config", str(src), "--horizon", "6", "--period", "3", "--harmonics", "2",
                     "--points", "20", "--starts", "1", "--quiet", "--out", str(out)]) == 0
    a, b = src.read_text().splitlines(), out.read_text().splitlines()
    added, i = [], 0
    for line in b:  # the source's lines, in order, as a subsequence of the written file
        if i < len(a) and line == a[i]:
            i += 1
        else:
            added.append(line)
    assert i == len(a), f"source line {i + 1} not kept: {a[i]!r}"
    assert added[0].startswith("# Excitation designed by fjm-codegen excite")
    assert "[task.excite]" in added and all(
        line == "" or line.startswith(("#", "[task.excite]", "kind", "q_d", "slow", "fast")) for line in added), added
    assert "# my own note" in b and "[pinv]   # keep me" in b
    assert config.load(out).task("excite").kind == "joint_angle"
