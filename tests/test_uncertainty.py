"""The ``[uncertainty]`` table, its bad input, and the one sampler of perturbed plants.

Parsing is checked value by value; every bad value goes through the command
line (exit 2, one line naming the field; docs/bad_input.md lists the cases).
The sampler is checked against its documented rule (each plant sample from its
own generator, factors within their bounds, friction within its ranges), and a
sweep's ensemble member is re-run alone by ``simulate --plant-sample``.
"""
from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from fjm_codegen.cli import main as cli
from fjm_codegen.config import load
from fjm_codegen.config.schema import ConfigError, from_dict, preset_path
from fjm_codegen.model import plant

ROOT = Path(__file__).resolve().parent.parent
PAPER = preset_path("paper").read_text()
BASE = PAPER.split("\n[uncertainty]")[0]


def with_uncertainty(body: str) -> str:
    """The preset with its ``[uncertainty]`` table replaced by ``body``."""
    return BASE + "\n[uncertainty]\n" + body + "\n"


def parse(body: str):
    import tomllib

    return from_dict(tomllib.loads(with_uncertainty(body))).uncertainty


def test_preset_describes_the_ensemble_of_the_goals():
    u = load().uncertainty
    assert u.mass == u.com == u.inertia == u.motor_inertia == u.stiffness == (0.1, 0.1)
    assert u.motor_viscous == ((0.0, 1.0), (0.0, 1.0)) and u.motor_coulomb == ((0.0, 2.0), (0.0, 2.0))
    assert u.encoder_noise == 1e-5 and u.payload == (0.0, 0.0)


def test_parse_numbers_lists_and_ranges():
    u = parse("mass = [0.05, 0.2]\nstiffness = 0.1\nmotor_viscous = [[0.0, 1.0], [0.5, 0.5]]\n"
              "motor_coulomb = [1.0, 2.0]\npayload = [0.0, 2.0]\nencoder_noise = 2e-5")
    assert u.mass == (0.05, 0.2) and u.stiffness == (0.1, 0.1)
    assert u.com == u.inertia == u.motor_inertia == (0.0, 0.0)  # absent: known exactly
    assert u.motor_viscous == ((0.0, 1.0), (0.5, 0.5)) and u.motor_coulomb == ((1.0, 2.0), (1.0, 2.0))
    assert u.payload == (0.0, 2.0) and u.encoder_noise == 2e-5
    # --uncertainty U: every relative bound U, the rest kept
    v = u.with_relative(0.03)
    assert all(getattr(v, k) == (0.03, 0.03) for k in plant.UNCERTAIN)
    assert v.motor_viscous == u.motor_viscous and v.encoder_noise == u.encoder_noise


BAD = [
    ("uncertainty_bound_negative", "mass = -0.1", "uncertainty.mass: must be >= 0 (a relative bound), got -0.1"),
    ("uncertainty_bound_one", "stiffness = 1.0", "uncertainty.stiffness: must be below 1 (100 %), got 1"),
    ("uncertainty_bound_above_one", "com = [0.1, 1.5]", "uncertainty.com[1]: must be below 1 (100 %), got 1.5"),
    ("uncertainty_bound_nan", "inertia = nan", "uncertainty.inertia: must be finite"),
    ("uncertainty_bound_string", 'mass = "10 %"', "uncertainty.mass: must be a number, got '10 %'"),
    ("uncertainty_bound_wrong_length", "mass = [0.1]",
     "uncertainty.mass: has 1 values but the arm has 2 links (give one number for every link, or one per link)"),
    ("uncertainty_friction_low_above_high", "motor_viscous = [1.0, 0.5]",
     "uncertainty.motor_viscous: low end 1 is above high end 0.5"),
    ("uncertainty_friction_negative", "motor_coulomb = [-1.0, 2.0]",
     "uncertainty.motor_coulomb: must be >= 0 (N m), got low end -1"),
    ("uncertainty_friction_not_range", "motor_coulomb = 2.0",
     "uncertainty.motor_coulomb: must be a range [lo, hi] (N m), got 2.0"),
    ("uncertainty_friction_per_joint_low_above_high", "motor_viscous = [[0.0, 1.0], [2.0, 1.0]]",
     "uncertainty.motor_viscous[1]: low end 2 is above high end 1"),
    ("uncertainty_friction_inf", "motor_viscous = [0.0, inf]", "uncertainty.motor_viscous[1]: must be finite"),
    ("uncertainty_payload_low_above_high", "payload = [2.0, 1.0]",
     "uncertainty.payload: low end 2 is above high end 1"),
    ("uncertainty_noise_negative", "encoder_noise = -1e-5",
     "uncertainty.encoder_noise: must be >= 0 (standard deviation, rad), got -1e-05"),
    ("uncertainty_unknown_parameter", "masses = 0.1",
     "uncertainty.masses: unknown parameter 'masses' (did you mean 'mass'?)"),
    ("uncertainty_not_table", None, "uncertainty: must be a table"),
]


def run_main(argv, capsys) -> tuple[int, str]:
    capsys.readouterr()
    code = cli.main([str(a) for a in argv])
    return code, capsys.readouterr().err


def assert_one_line(code, err, text):
    lines = err.strip().splitlines()
    assert code == 2, err
    assert lines == [f"fjm-codegen: error: {text}"], err


@pytest.mark.parametrize("case, body, text", BAD, ids=[c[0] for c in BAD])
def test_bad_uncertainty(case, body, text, tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(with_uncertainty(body) if body is not None else "uncertainty = 0.1\n" + BASE)
    code, err = run_main(["sweep", "--config", cfg, "--task", "angle", "--k", "5", "--c1", "-20",
                          "--horizon", "0.01", "--out", tmp_path / "s.csv"], capsys)
    assert_one_line(code, err, text)
    assert not (tmp_path / "s.csv").exists()
    with pytest.raises(ConfigError):
        load(cfg)


BAD_OPTIONS = [
    ("tune_uncertainty_without_monte_carlo", ["tune", "--uncertainty", "0.1"],
     "--uncertainty: only with --monte-carlo N (robust tuning)"),
    ("tune_monte_carlo_without_loop", ["tune", "--monte-carlo", "5"],
     "--monte-carlo: robust tuning runs in a loop model: give --loop NAME"),
    ("tune_monte_carlo_zero", ["tune", "--loop", "fci", "--monte-carlo", "0"], "--monte-carlo: must be at least 1, got 0"),
    ("tune_uncertainty_one", ["tune", "--loop", "fci", "--monte-carlo", "2", "--uncertainty", "1"],
     "--uncertainty: must lie in [0, 1), got 1"),
    ("tune_percentile_zero", ["tune", "--loop", "fci", "--monte-carlo", "2", "--percentile", "0"],
     "--percentile: must lie in (0, 100], got 0"),
    ("tune_delay_plants_negative", ["tune", "--loop", "fci", "--monte-carlo", "2", "--delay-plants", "-1"],
     "--delay-plants: must be >= 0, got -1"),
    ("tune_delay_error_zero", ["tune", "--loop", "fci", "--monte-carlo", "2", "--delay-error", "0"],
     "--delay-error: must be > 0, got 0"),
    ("tune_delay_plants_without_monte_carlo", ["tune", "--loop", "fci", "--delay-plants", "3"],
     "--delay-plants/--delay-error/--no-delay-cases: only with --monte-carlo N (robust tuning)"),
    ("simulate_plant_sample_negative", ["simulate", "--task", "ellipse", "--loop", "fci", "--plant-sample", "-1"],
     "--plant-sample: plant sample numbers are >= 0, got -1"),
    ("simulate_uncertainty_without_sample", ["simulate", "--task", "ellipse", "--uncertainty", "0.1"],
     "--uncertainty: only with --plant-sample SEED"),
]


@pytest.mark.parametrize("case, argv, text", BAD_OPTIONS, ids=[c[0] for c in BAD_OPTIONS])
def test_bad_options(case, argv, text, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, err = run_main(argv, capsys)
    assert_one_line(code, err, text)
    assert list(tmp_path.iterdir()) == []


def test_docs_list_every_case():
    doc = (ROOT / "docs" / "bad_input.md").read_text()
    listed = set(re.findall(r"^\| `([A-Za-z0-9_]+)` \|", doc, flags=re.M))
    ids = {c[0] for c in BAD} | {c[0] for c in BAD_OPTIONS}
    assert ids <= listed, sorted(ids - listed)
    for case, _, text in BAD + BAD_OPTIONS:  # and say what each gets
        row = next(line for line in doc.splitlines() if line.startswith(f"| `{case}` |"))
        assert text in row, (case, row)


# ---------------------------------------------------------------- the sampler


def test_sampler_respects_bounds_and_ranges():
    u = parse("mass = [0.05, 0.2]\ncom = 0.1\ninertia = 0.1\nmotor_inertia = 0.1\nstiffness = 0.3\n"
              "motor_viscous = [[0.0, 1.0], [0.2, 0.4]]\nmotor_coulomb = [0.0, 2.0]\nencoder_noise = 1e-5")
    s = plant.sample_plants(u, 400, seed=11)
    n = 2
    assert s.theta.shape == (400, plant.theta_size(n)) and list(s.seeds) == list(range(11, 411))
    bounds = np.array([getattr(u, k) for k in plant.UNCERTAIN]).ravel()
    scale = s.theta[:, :5 * n]
    assert np.all(np.abs(scale - 1.0) <= bounds)
    # uniform: the widest factor of each parameter comes near its bound, the mean near 1
    assert np.all(np.max(np.abs(scale - 1.0), axis=0) > 0.95 * bounds)
    assert np.all(np.abs(scale.mean(axis=0) - 1.0) < 4 * bounds / np.sqrt(3 * 400))
    visc, coul = s.theta[:, 5 * n:6 * n], s.theta[:, 6 * n:]
    assert np.all((visc[:, 0] >= 0) & (visc[:, 0] <= 1)) and np.all((visc[:, 1] >= 0.2) & (visc[:, 1] <= 0.4))
    assert np.all((coul >= 0) & (coul <= 2))
    assert abs(coul.mean() - 1.0) < 0.1 and visc[:, 0].std() == pytest.approx(1 / math.sqrt(12), rel=0.15)
    assert s.encoder_noise == 1e-5 and np.all(s.payload == 0)


def test_sampler_seeds_are_reproducible_and_independent_of_the_count():
    u = load().uncertainty
    a, b = plant.sample_plants(u, 10, seed=0), plant.sample_plants(u, 4, seed=6)
    np.testing.assert_array_equal(a.theta[6:10], b.theta)  # sample k is sample k in every ensemble
    one, _ = plant.sample_plant(u, 8)
    np.testing.assert_array_equal(one, a.theta[8])
    # the documented rule, restated: factors first (parameter by parameter, link by link), then friction
    rng = np.random.default_rng(8)
    factors = 1 + 0.1 * rng.uniform(-1, 1, size=(5, 2)).ravel()
    viscous = 1.0 * rng.uniform(0, 1, size=2)
    coulomb = 2.0 * rng.uniform(0, 1, size=2)
    np.testing.assert_array_equal(one, np.concatenate([factors, viscous, coulomb]))
    assert not np.array_equal(a.theta[0], a.theta[1])


def test_unknown_friction_enters_the_motor_equation():
    """The plant's extra theta entries are a viscous and a Coulomb torque on the motors, nothing else."""
    arm = load().arm
    f = plant.plant_function(arm, unknown_friction=True)
    rng = np.random.default_rng(2)
    x = rng.normal(size=8)
    u = rng.normal(size=2)
    b, c = np.array([0.3, 0.7]), np.array([1.5, 0.4])
    base = np.array(f(x, u, plant.nominal_theta(2))).ravel()
    got = np.array(f(x, u, np.concatenate([np.ones(10), b, c]))).ravel()
    dq_m = x[6:]
    friction = b * dq_m + c * np.tanh(dq_m / arm.coulomb_smoothing)
    np.testing.assert_allclose(got[:6], base[:6], rtol=0, atol=0)
    np.testing.assert_allclose(got[6:], base[6:] - friction / np.array(arm.motor_inertia), rtol=1e-12)


def test_plant_sample_reproduces_the_ensemble_member(tmp_path, capsys):
    """simulate --plant-sample k runs member k of a Monte-Carlo ensemble: the same steady error."""
    from fjm_codegen.config import Gains
    from fjm_codegen.design.closed_loop import METRICS
    from fjm_codegen.design.sweep import evaluate_points
    from fjm_codegen.sim.scenario import Scenario

    cfg = load()
    gains = [30.0, -15.0, 5.0, -5.0]
    samples = plant.sample_plants(cfg.uncertainty, 3, seed=4)
    m, div = evaluate_points(Scenario.of(cfg, "ellipse", loop="fci", horizon=1.0), np.tile(gains, (3, 1)),
                             samples.theta, seeds=samples.seeds, encoder_noise=samples.encoder_noise,
                             progress=False)
    assert not div.any()
    steady = m[:, METRICS.index("error_steady")]
    assert np.ptp(steady) > 1e-3 * steady.max()  # the members differ
    cfg_path = tmp_path / "g.toml"
    from fjm_codegen.config.write import update_text

    cfg_path.write_text(update_text(PAPER, {"task.ellipse": {"slow": {"k": 30.0, "C1": -15.0},
                                                              "fast": {"k": 5.0, "C1": -5.0}}}))
    for k in (5, 6):
        capsys.readouterr()
        assert cli.main(["simulate", "--config", str(cfg_path), "--task", "ellipse", "--loop", "fci",
                         "--horizon", "1", "--plant-sample", str(k)]) == 0
        out = capsys.readouterr().out
        got = float(re.search(r"steady max ([0-9.e+-]+) m", out).group(1))
        assert got == pytest.approx(steady[k - 4], rel=1e-3)  # the printed 4 digits
    from fjm_codegen.sim.simulate import simulate

    tuned = cfg.with_gains("ellipse", Gains(30.0, -15.0), Gains(5.0, -5.0))
    member = dict(loop=cfg.loop("fci"), horizon=1.0, theta=tuple(samples.theta[2]),
                  encoder_noise=samples.encoder_noise, noise_seed=int(samples.seeds[2]))
    # --plant-sample's run: the controller printed with its gains as run-time parameters, as the ensemble runs
    # it: the same run
    exact = simulate(tuned, "ellipse", runtime_gains=True, **member)
    assert exact.metrics["error_steady"] == pytest.approx(steady[2], rel=1e-12)
    # the generated controller (gains compiled in) rounds differently: close on these 20-bit encoders
    r = simulate(tuned, "ellipse", **member)
    assert r.metrics["error_steady"] == pytest.approx(steady[2], rel=1e-6)
    other = simulate(tuned, "ellipse", loop=cfg.loop("fci"), horizon=1.0, theta=tuple(samples.theta[2]))
    assert other.metrics["error_steady"] != pytest.approx(steady[2], rel=1e-6)  # the noise is part of it


def test_plant_sample_repeats_the_ensemble_member_on_coarse_encoders(tmp_path, capsys):
    """On the 17-bit mcu loop the print of the gains changes which encoder steps a run sees: simulate
    --plant-sample runs the controller as the ensemble does (gains as run-time parameters), and gives the
    ensemble member's steady error to the printed digits; the API's ``runtime_gains`` to 1e-12."""
    from fjm_codegen.config.write import update_text
    from fjm_codegen.design.closed_loop import METRICS
    from fjm_codegen.design.sweep import evaluate_points
    from fjm_codegen.sim.scenario import Scenario
    from fjm_codegen.sim.simulate import simulate

    cfg_path = tmp_path / "mcu.toml"  # the robust mcu gains and estimator of docs/robustness.md
    cfg_path.write_text(update_text(PAPER, {
        "task.ellipse": {"slow": {"k": 119.9026884, "C1": -562.0928953},
                         "fast": {"k": 13.17592199, "C1": -6.558066096}, "fast_law": "corrected"},
        "loop.mcu": {"disturbance_bandwidth": 10.0, "motor_disturbance_scale": 30.0,
                     "estimator_pose": [0.2587, 2.637]}}))
    cfg = load(cfg_path)
    samples = plant.sample_plants(cfg.uncertainty, 1, seed=1000)
    task = cfg.task("ellipse")
    gains = [task.slow.k, task.slow.C1, task.fast.k, task.fast.C1]
    m, div = evaluate_points(Scenario.of(cfg, "ellipse", loop="mcu", horizon=3.0), np.array([gains]),
                             samples.theta, seeds=samples.seeds, encoder_noise=samples.encoder_noise,
                             progress=False)
    assert not div.any()
    steady = float(m[0, METRICS.index("error_steady")])
    capsys.readouterr()
    assert cli.main(["simulate", "--config", str(cfg_path), "--task", "ellipse", "--loop", "mcu",
                     "--horizon", "3", "--plant-sample", "1000"]) == 0
    got = float(re.search(r"steady max ([0-9.e+-]+) m", capsys.readouterr().out).group(1))
    assert got == pytest.approx(steady, rel=1e-3)
    run = simulate(cfg, "ellipse", loop="mcu", horizon=3.0, theta=tuple(samples.theta[0]),
                   encoder_noise=samples.encoder_noise, noise_seed=1000, runtime_gains=True)
    assert run.metrics["error_steady"] == pytest.approx(steady, rel=1e-12)
    with pytest.raises(ValueError, match="runtime_gains: the stateful U-K controller"):
        simulate(cfg, "ellipse", loop="mcu", horizon=0.01, stateless=True, runtime_gains=True)
