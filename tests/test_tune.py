"""The tuner: its cost against an independent simulation, its constraints, and the config round trip."""
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from fjm_codegen import config, simulate
from fjm_codegen.tune import TuneError, dump_toml, tune

SMALL = dict(horizon=1.0, grid=5, max_evaluations=30)


def cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "fjm_codegen", *args], capture_output=True, text=True, cwd=cwd)


@pytest.fixture(scope="module")
def tuned(paper):
    return tune(paper, "ellipse", **SMALL)


def _cost_from_trajectory(paper, k, c1, horizon, rho):
    """The documented cost, by the trapezoidal rule on an LSODA trajectory of the generated C law."""
    res = simulate.simulate(paper, "ellipse", horizon=horizon, backend="c", gains=[k, c1, 10.0, -100.0],
                            output_dt=2e-4)
    limit = paper.arm.torque_limit
    tracking = np.trapezoid(res.error**2, res.t) / horizon
    torque = np.trapezoid(np.sum((res.u / limit) ** 2, axis=1), res.t) / horizon
    return tracking, torque


def test_tuned_cost_is_the_documented_cost(paper, tuned):
    b = tuned.best
    tracking, torque = _cost_from_trajectory(paper, b.k, b.C1, 1.0, 1.0)
    # left Riemann sums at 2e-4 s against the trapezoidal rule; the torque switches at the limit
    assert b.tracking == pytest.approx(tracking, rel=0.01)
    assert b.torque == pytest.approx(torque, rel=0.02)
    assert b.cost == pytest.approx(b.tracking + b.torque, rel=1e-12)


def test_tuned_gains_beat_the_lattice_and_the_paper(paper, tuned):
    b, c = tuned.best, tuned.configured
    assert b.feasible and b.saturation_time <= 0.1 and b.stability < 0
    assert b.cost < c.cost  # the paper's k = 5, C1 = -20
    assert (c.k, c.C1) == (5.0, -20.0)
    # no lattice point of the global stage is better (they are recomputed here)
    lattice = tune(paper, "ellipse", horizon=1.0, grid=5, max_evaluations=0)
    assert b.cost <= lattice.best.cost
    assert 0.5 <= b.k <= 50 and -1000 <= b.C1 <= -1


def test_torque_limit_constraint_bites(paper):
    strict = tune(paper, "ellipse", horizon=1.0, grid=5, max_evaluations=20, max_saturation=0.03)
    assert strict.best.saturation_time <= 0.03


def test_sample_rate_too_slow_has_no_stable_gains(paper):
    with pytest.raises(TuneError, match="no feasible gains"):
        tune(paper, "ellipse", horizon=0.2, rate=2000.0, grid=3, max_evaluations=0)


def test_dump_toml_round_trips_the_presets():
    for name in ("paper", "three_link"):
        data = tomllib.loads(config.preset_path(name).read_text())
        assert tomllib.loads(dump_toml(data)) == data


def test_cli_tune_config_regenerates_and_verifies(tmp_path):
    out = tmp_path / "tuned.toml"
    proc = cli("tune", "--task", "ellipse", "--horizon", "1", "--grid", "4", "--max-evaluations", "15",
               "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    line = next(l for l in proc.stdout.splitlines() if l.strip().startswith("tuned:"))
    k = float(line.split("k=")[1].split()[0])
    cfg = config.load(out)
    assert cfg.task("ellipse").slow.k == pytest.approx(k, rel=1e-3)
    assert cfg.task("angle") == config.load().task("angle")  # other tasks untouched
    gen = tmp_path / "gen"
    proc = cli("generate", "--config", str(out), "--task", "ellipse", "--out", str(gen))
    assert proc.returncode == 0, proc.stderr
    header = (gen / "ellipse" / "fjm_ellipse.h").read_text()
    assert f"{cfg.task('ellipse').slow.C1:g}" in header
    proc = cli("verify", "--config", str(out), "--task", "ellipse", "--dir", str(gen), "--samples", "500")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.startswith("PASS ellipse")


@pytest.mark.parametrize("args, word", [
    (["--k-bounds", "5"], "--k-bounds"),
    (["--c1-bounds", "-1:-100"], "bounds"),
    (["--task", "velocity"], "velocity"),
    (["--rate", "1", "--horizon", "0.5"], "--rate"),
])
def test_cli_tune_bad_arguments_exit_2(tmp_path, args, word):
    proc = cli("tune", "--out", str(tmp_path / "t.toml"), *args)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and word in proc.stderr
    assert not (tmp_path / "t.toml").exists()
