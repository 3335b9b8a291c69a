"""Identification from noisy logs, through the command line.

The plant is the config's own arm (so the true parameters are the nominal
ones) and runs a fixed excitation (five harmonics of 0.2 Hz, a design of
``fjm-codegen excite`` rounded to four digits) through a 1 kHz loop with
20-bit encoders and white angle noise of a given standard deviation
(``[loop.log]``, ``noise``). The log's measured angles (``--measured``) are
identified. The noise the log really carries is
``sqrt(noise^2 + LSB^2 / 12)``, ``LSB = 2 pi / 2^20``.
"""
from __future__ import annotations

import math
import re

import pytest

from fjm_codegen.cli import main as cli
from fjm_codegen.config import schema as config
from fjm_codegen.ident import regressor

A = [[None, 0.0416, -0.0169, 0.0052, 0.0564], [None, 0.1346, -0.0004, 0.18, -0.0788]]
B = [[-0.0678, -0.2058, 0.0147, -0.0905, -0.0209], [0.3311, 0.2015, 0.1086, -0.0399, -0.0999]]
W = 2 * math.pi / 5.0
LSB = 2 * math.pi / 2 ** 20


def q_d(i):
    a = list(A[i])
    a[0] = -sum((l + 1) * a[l] for l in range(1, 5))  # q'(0) = 0
    terms = [f"{a[l]!r}*sin({(l + 1) * W!r}*t) + {B[i][l]!r}*(cos({(l + 1) * W!r}*t) - 1)" for l in range(5)]
    return " + ".join(terms)


def write_config(path, noise):
    text = config.preset_path("paper").read_text()
    text += (f'\n[task.excite]\nkind = "joint_angle"\nq_d = ["{q_d(0)}", "{q_d(1)}"]\n'
             'slow = { k = 5.0, C1 = -20.0 }\nfast = { k = 5.0, C1 = -5.0 }\n'
             f"\n[loop.log]\nrate = 1000.0\nlink_encoder_bits = 20\nmotor_encoder_bits = 20\nnoise = {noise!r}\n"
             # the recording controller of these logs, as they were made: at 1e-4 rad a 10 Hz disturbance
             # estimate puts that noise into the motor torque and the motors chatter through zero rate
             'disturbance = "none"\n')
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """``{(noise, horizon): (config, run.csv)}``, each simulated once through the CLI."""
    d = tmp_path_factory.mktemp("noisy")
    out = {}

    def get(noise, horizon=10.0):
        if (noise, horizon) not in out:
            cfg = write_config(d / f"arm_{noise:g}.toml", noise)
            run = d / f"run_{noise:g}_{horizon:g}.csv"
            assert cli.main(["simulate", "--config", str(cfg), "--task", "excite", "--loop", "log", "--horizon",
                             str(horizon), "--out", str(run)]) == 0
            out[(noise, horizon)] = (cfg, run)
        return out[(noise, horizon)]
    return get


def identify_cli(capsys, cfg, run, out, *extra):
    capsys.readouterr()
    code = cli.main(["identify", "--config", str(cfg), "--log", str(run), "--measured", "--out", str(out), *extra])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def table(text, names):
    """``{name: (identified, std. error, rel. %, status)}`` from the printed table."""
    rows = {}
    for line in text.splitlines():
        for name in names:
            if line.startswith(name + "  "):
                cells = line[len(name):].split()
                if "determined" == cells[-1]:
                    rows[name] = (float(cells[-4]), float(cells[-3]), float(cells[-2].rstrip("%")), "determined")
                else:
                    rows[name] = (None, None, None, "not determined")
    return rows


def true_log_noise(noise):
    return math.sqrt(noise ** 2 + LSB ** 2 / 12)


def test_noise_not_excitation_is_blamed(logs, capsys, tmp_path):
    """At 1e-3 rad the run excites enough; identify says the noise is at fault and estimates it within 10 %."""
    cfg, run = logs(1e-3)
    code, out, err = identify_cli(capsys, cfg, run, tmp_path / "id.toml")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert "the angle noise, not the excitation" in err, err
    level = float(re.search(r"carry about ([0-9.e+-]+) rad RMS of noise", err).group(1))
    assert abs(level / true_log_noise(1e-3) - 1) < 0.1, (level, err)
    assert not (tmp_path / "id.toml").exists()


def test_excitation_is_blamed_when_the_arm_barely_moves(logs, capsys, tmp_path):
    """The same loop with the excitation scaled down 1000 times: the run, not the noise, is at fault."""
    cfg, _ = logs(1e-5)
    small = tmp_path / "small.toml"
    text = cfg.read_text()
    for i in range(2):
        text = text.replace(q_d(i), f"0.001*({q_d(i)})")
    small.write_text(text)
    run = tmp_path / "run.csv"
    assert cli.main(["simulate", "--config", str(small), "--task", "excite", "--loop", "log", "--horizon", "10",
                     "--out", str(run)]) == 0
    code, out, err = identify_cli(capsys, small, run, tmp_path / "id.toml")
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "excites too little" in err and "is not the cause" in err, err


def test_determined_means_a_relative_standard_error_within_one_percent(logs, capsys, tmp_path):
    """At 1e-4 rad: every parameter printed as determined has a relative standard error of at most 1 %
    (else identify stops with the noise named), and lies within 4 standard errors of the truth."""
    cfg, run = logs(1e-4)
    code, out, err = identify_cli(capsys, cfg, run, tmp_path / "id.toml")
    arm = config.load(cfg).arm
    lay = regressor.layout(arm)
    names, truth = lay.names(), lay.of(arm)
    if code == 2:
        assert "the angle noise, not the excitation" in err, err
        return
    assert code == 0, err
    rows = table(out, names)
    assert len(rows) == len(names), out
    for j, name in enumerate(names):
        value, se, rel, status = rows[name]
        if status == "determined":
            assert rel <= 1.0, (name, rows[name])
            assert abs(value - truth[j]) <= 4 * se + 1e-9 * abs(truth[j]), (name, value, se, truth[j])


def test_realistic_encoders_meet_the_one_percent_goal(logs, capsys, tmp_path):
    """20-bit encoders with 1e-5 rad of loop noise: every core parameter determined within 1 %, and the
    printed noise estimate within 10 % of the noise the log carries."""
    cfg, run = logs(1e-5)
    code, out, err = identify_cli(capsys, cfg, run, tmp_path / "id.toml")
    assert code == 0, err
    arm = config.load(cfg).arm
    lay = regressor.layout(arm)
    names, truth = lay.names(), lay.of(arm)
    rows = table(out, names)
    core = list(range(lay.n_base)) + list(range(*lay.group("motor_inertia").indices(lay.size))) \
        + list(range(*lay.group("stiffness").indices(lay.size)))
    for j in core:
        value, se, rel, status = rows[names[j]]
        assert status == "determined" and abs(value / truth[j] - 1) < 0.01, (names[j], rows[names[j]], truth[j])
    noise = re.search(r"angle noise \(RMS[^:]*: link ([0-9.e+-]+), ([0-9.e+-]+) rad, motor ([0-9.e+-]+), "
                      r"([0-9.e+-]+) rad", out)
    assert noise, out
    for v in noise.groups():
        assert abs(float(v) / true_log_noise(1e-5) - 1) < 0.1, (v, out)


def test_averaging_the_periods_removes_the_noise_bias(logs, capsys, tmp_path):
    """30 s (six periods) at 3e-4 rad: averaging the settled periods (the default) at least halves the
    largest error of the link combinations and stiffnesses of the fit without it (--period 0), whose error
    the noise biases (it grows as the noise squared, not with the standard error)."""
    cfg, run = logs(3e-4, 30.0)
    arm = config.load(cfg).arm
    lay = regressor.layout(arm)
    names, truth = lay.names(), lay.of(arm)
    check = list(range(lay.n_base)) + list(range(*lay.group("stiffness").indices(lay.size)))
    worst = {}
    for label, extra in (("averaged", []), ("plain", ["--period", "0"])):
        code, out, err = identify_cli(capsys, cfg, run, tmp_path / f"{label}.toml", "--max-rel-error", "0.5", *extra)
        assert code == 0, err
        if label == "averaged":
            assert "averaged over the last" in out, out
        rows = table(out, names)
        worst[label] = max(abs(rows[names[j]][0] / truth[j] - 1) for j in check)
    assert worst["averaged"] < 0.5 * worst["plain"], worst


def test_docs_noise_table_is_the_benchmarks_output():
    """docs/identification.md's noise table sits between the markers of benchmarks/identification_noise.py:
    one row per noise level and log length of the benchmark, in its order, and its closing sentence."""
    import importlib.util
    import sys
    from pathlib import Path

    bench = Path(__file__).resolve().parents[1] / "benchmarks"
    sys.path.insert(0, str(bench))
    try:
        mods = {}
        for name in ("doc_markers", "identification_noise"):
            spec = importlib.util.spec_from_file_location(f"bench_{name}", bench / f"{name}.py")
            mods[name] = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(mods[name])
    finally:
        sys.path.remove(str(bench))
    block = mods["doc_markers"].read("docs/identification.md", "identification_noise")
    rows = [line for line in block.splitlines() if line.startswith("| ") and not line.startswith(("| angle", "| ---"))]
    b = mods["identification_noise"]
    expected = [(noise, horizon) for horizon in b.HORIZONS for noise in b.NOISES]
    got = [(float(r.split("|")[1]), float(r.split("|")[3])) for r in rows]
    assert got == expected, got
    assert "The largest noise up to which every parameter is determined" in block


def test_a_cutoff_that_leaves_too_few_motor_equations_says_so(logs, capsys, tmp_path):
    """At --cutoff 5 the windows around the motor rate reversals (two cutoff periods each side) cover almost
    the whole log: identify names the cutoff, not the excitation."""
    cfg, run = logs(1e-3)
    code, out, err = identify_cli(capsys, cfg, run, tmp_path / "id.toml", "--cutoff", "5")
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert re.search(r"only \d+ of \d+ motor equations of joint \d are left at --cutoff 5 Hz", err), err
    assert "raise --cutoff" in err


def test_written_config_keeps_the_source_and_changes_only_the_identified_values(logs, capsys, tmp_path):
    """identify writes the source config back with only the identified [arm] values changed: every comment,
    blank line and alignment of the source survives (compared line by line with difflib)."""
    import difflib

    cfg, run = logs(1e-5)
    src = cfg.read_text()
    code, out, err = identify_cli(capsys, cfg, run, tmp_path / "id.toml")
    assert code == 0, err
    written = (tmp_path / "id.toml").read_text()
    body = written[written.index(src.splitlines()[0]):]  # after the header comments
    assert written[:len(written) - len(body)].startswith("# Arm identified by fjm-codegen identify")
    changed = {"mass", "com", "inertia", "motor_inertia", "stiffness", "motor_viscous", "motor_coulomb",
               "joint_damping"}
    src_lines, out_lines = src.splitlines(), body.splitlines()

    def tables(lines):  # the TOML table each line is in ("arm", "uncertainty", ...)
        out, current = [], ""
        for line in lines:
            if line.strip().startswith("[") and "=" not in line:
                current = line.strip().strip("[]").strip()
            out.append(current)
        return out

    src_tables, out_tables = tables(src_lines), tables(out_lines)
    for tag, i1, i2, j1, j2 in difflib.SequenceMatcher(a=src_lines, b=out_lines, autojunk=False).get_opcodes():
        if tag == "equal":
            continue
        for line, table in zip(src_lines[i1:i2] + out_lines[j1:j2], src_tables[i1:i2] + out_tables[j1:j2]):
            assert table == "arm" and line.split("=")[0].strip() in changed, (tag, table, line)
        if tag == "replace":  # a replaced value keeps its key's alignment and trailing comment
            assert i2 - i1 == j2 - j1, (src_lines[i1:i2], out_lines[j1:j2])
            for old, new in zip(src_lines[i1:i2], out_lines[j1:j2]):
                comment = old[old.index("#"):] if "#" in old else ""
                assert new.split("=")[0] == old.split("=")[0] and new.endswith(comment), (old, new)
    assert config.load(tmp_path / "id.toml").arm.n == 2
