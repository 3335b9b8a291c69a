"""The controller for a real loop: the generated stateful C, driven through the loop engine.

The loop engine quantises the angles itself, differences nothing (the stateful
controller gets angles only), applies the delay itself and integrates the full
plant; the controller is the C that ``generate --loop NAME`` writes, compiled.
The goals are those of the real-loop issue, measured on the ellipse from rest
over 10 s: steady error = max over 5-10 s, peak torque = max over 1-10 s.
"""
import subprocess
import sys

import numpy as np
import pytest

from fjm_codegen.config import schema as config
from fjm_codegen.codegen.harness import STRICT_CFLAGS, compiler
from fjm_codegen.sim.simulate import simulate

GOALS = {"fci": (2e-5, 100.0), "mcu": (1e-4, 100.0)}  # steady error (m), peak torque (N m)


def cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "fjm_codegen", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd)


def steady_and_peak(r):
    return float(np.max(r.error[r.t >= 5.0 - 1e-9])), float(np.max(np.abs(r.u[r.t >= 1.0 - 1e-9])))


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    """``tune --task ellipse --loop NAME --out tuned.toml``, once per loop, exactly as a user runs it."""
    made = {}

    def get(name):
        if name not in made:
            out = tmp_path_factory.mktemp(f"tuned_{name}") / "tuned.toml"
            proc = cli("tune", "--task", "ellipse", "--loop", name, "--out", out, "--quiet")
            assert proc.returncode == 0, proc.stderr
            made[name] = config.load(out), proc.stdout, out
        return made[name]
    return get


@pytest.mark.parametrize("name", ["fci", "mcu"])
def test_loop_tuned_controller_meets_the_goal(name, tuned, tmp_path):
    cfg, stdout, path = tuned(name)
    assert "tuned: ok;" in stdout
    r = simulate(cfg, "ellipse", loop=name, horizon=10.0)
    steady, peak = steady_and_peak(r)
    goal_error, goal_torque = GOALS[name]
    assert r.verdict == "ok" and r.controller == "uk-loop"
    assert steady <= goal_error, steady
    assert peak <= goal_torque, peak
    # the user's second command, on the config the tuner wrote
    proc = cli("simulate", "--config", path, "--task", "ellipse", "--loop", name)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(f"ellipse uk-loop (loop {name}) backend=c: ok;"), proc.stdout


def test_paper_gains_in_each_loop(paper):
    """What the loop does to the paper's law with the paper's gains: the table of docs/real_loop.md."""
    ideal = simulate(paper, "ellipse", loop="ideal", horizon=10.0)
    assert ideal.verdict == "ok" and steady_and_peak(ideal)[0] < 3e-4
    # today's stateless controller through the 1 kHz loop with one sample of delay diverges
    assert simulate(paper, "ellipse", loop="fci", horizon=10.0, stateless=True).verdict == "diverged"
    # the stateful one built for it survives but the paper's fast poles (1e4 rad/s) ride the limit at 1 kHz
    assert simulate(paper, "ellipse", loop="fci", horizon=10.0).verdict == "saturated"
    # at 10 kHz the stateful controller restores the ideal loop's tracking despite delay and 17-bit encoders
    mcu = simulate(paper, "ellipse", loop="mcu", horizon=10.0)
    stateless = simulate(paper, "ellipse", loop="mcu", horizon=10.0, stateless=True)
    assert mcu.verdict == "ok" and stateless.verdict != "ok"
    assert steady_and_peak(mcu)[0] == pytest.approx(steady_and_peak(ideal)[0], rel=0.05)


def test_dropout_is_ridden_through_and_recovered_from(tuned):
    cfg, _, _ = tuned("fci")
    r = simulate(cfg, "ellipse", loop="fci", horizon=10.0, dropout=(6.0, 5))
    k = int(np.argmin(np.abs(r.t - 6.0)))
    assert np.all(np.isnan(r.meas[k:k + 5])) and np.all(np.isfinite(r.meas[k + 5:]))
    assert r.status[k:k + 5].tolist() == [3] * 5  # FJM_COASTING: torque from the prediction
    assert set(r.status[:k].tolist()) == {0} and set(r.status[k + 5:].tolist()) == {0}
    assert r.verdict == "ok"
    assert float(np.max(r.error[r.t >= 8.0])) <= GOALS["fci"][0]
    # too long without a measurement: coast for 10 ms, then zero torque, then recover without a re-init
    long = simulate(cfg, "ellipse", loop="fci", horizon=10.0, dropout=(6.0, 30))
    assert long.status[k:k + 10].tolist() == [3] * 10 and long.status[k + 10:k + 30].tolist() == [4] * 20
    assert np.all(long.u[k + 10:k + 30] == 0.0)
    assert set(long.status[k + 30:].tolist()) == {0}
    assert long.verdict == "lost"  # it gave up for 20 ms
    assert float(np.max(long.error[long.t >= 9.0])) <= GOALS["fci"][0]


def test_a_controller_runs_only_in_the_loop_it_was_built_for(paper, tmp_path):
    from fjm_codegen.codegen.emit import emit_all
    from fjm_codegen.sim.loop import Engine, task_error_function
    from fjm_codegen.model.planar import derive

    emitted = emit_all(paper, tasks=["ellipse"], loop="fci")[0]
    eng = Engine(paper.arm, task_error_function(derive(paper.arm), paper.task("ellipse")), source=emitted)
    with pytest.raises(ValueError, match="built for 1000 Hz with delay 1"):
        eng.run(np.zeros(8), horizon=0.01, loop=paper.loop("mcu"))
    with pytest.raises(ValueError, match="loop model"):
        eng.run(np.zeros(8), horizon=0.01, rate=1000.0)


@pytest.mark.parametrize("real, flags", [("double", []), ("float", ["-Wdouble-promotion", "-Wfloat-conversion"])])
def test_generated_stateful_code_is_strict_c99_and_states_its_loop(tmp_path, real, flags):
    out = tmp_path / "gen"
    proc = cli("generate", "--loop", "fci", "--real", real, "--task", "ellipse", "--out", out)
    assert proc.returncode == 0, proc.stderr
    stem = "ellipse" if real == "double" else "ellipse_f"
    header = (out / "ellipse" / f"fjm_{stem}.h").read_text()
    for text in ("Loop \"fci\": 1000 Hz, delay 1, link 20-bit, motor 20-bit, velocity estimated",
                 f"int fjm_{stem}_step(fjm_{stem}_state *s", f"#define FJM_{stem.upper()}_DELAY 1",
                 f"#define FJM_{stem.upper()}_N_MEASURED 4", "FJM_COASTING 3", "FJM_ERR_NO_MEASUREMENT 4",
                 "Kalman gain", f"int fjm_{stem}_control("):
        assert text in header, text
    main = tmp_path / "main.c"
    main.write_text(f'#include "fjm_{stem}.h"\n'
                    f"int main(void) {{ fjm_{stem}_state s; {real} x0[8] = {{0}}, y[4] = {{0}}, u[2];\n"
                    f"  fjm_{stem}_init(&s, x0); return fjm_{stem}_step(&s, 0, y, u) == FJM_OK ? 0 : 1; }}\n")
    exe = tmp_path / "a.out"
    build = subprocess.run([*compiler(), *STRICT_CFLAGS, *flags, "-O2", f"-I{out / 'ellipse'}", str(main),
                            str(out / "ellipse" / f"fjm_{stem}.c"), "-o", str(exe), "-lm"],
                           capture_output=True, text=True)
    assert build.returncode == 0, build.stderr
    assert subprocess.run([str(exe)]).returncode == 0


def test_default_generation_is_unchanged_by_the_loop_feature(tmp_path):
    """Without --loop the tree is today's (the committed generated/ is checked by generate --check too).

    A loop build without disturbance estimation adds the stateful API after today's text; one with it
    (the default) prints the law with the disturbances d[] as an input, which the stateless API sets to zero.
    """
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    (tmp_path / "none").mkdir()
    none = tmp_path / "none" / "paper.toml"  # the header names the config file
    none.write_text(config.preset_path("paper").read_text().replace(
        '[loop.fci]                  # a 1 kHz torque interface: 20-bit link and motor encoders, no rate sensors\n',
        '[loop.fci]\ndisturbance = "none"\n'))
    assert cli("generate", "--out", a).returncode == 0
    assert cli("generate", "--config", none, "--loop", "fci", "--out", b).returncode == 0
    assert cli("generate", "--loop", "fci", "--out", c).returncode == 0
    text_a = (a / "ellipse" / "fjm_ellipse.c").read_text()
    text_b = (b / "ellipse" / "fjm_ellipse.c").read_text()
    text_c = (c / "ellipse" / "fjm_ellipse.c").read_text()
    assert text_b.startswith(text_a.rstrip("\n"))
    assert "fjm_ellipse_step(" not in text_a
    assert "fjm_ellipse_no_disturbance, u_sat, u_unclipped);" in text_c and "z + 8, u_sat, u_raw);" in text_c
