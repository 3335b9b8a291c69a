"""Disturbance estimation in the stateful controller, and the plant-side delay of the loop engine.

The controllers here are generated C (``generate --loop`` builds), compiled and
driven through the loop engine by :func:`fjm_codegen.sim.simulate.simulate`, on
the controller's own plant and on a plant that differs from it (both masses
+10 %, motor friction the controller does not know).
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from fjm_codegen.cli import main as cli
from fjm_codegen.codegen.emit import emit_controller
from fjm_codegen.config.schema import load, preset_path
from fjm_codegen.law.estimator import design, disturbance_time_constant
from fjm_codegen.law.uk import build_law
from fjm_codegen.model.planar import derive
from fjm_codegen.sim.simulate import simulate

PAPER = preset_path("paper").read_text()

#: The ellipse with the gains tuned for ``fci`` (docs/real_loop.md).
TUNED = PAPER.replace('''slow = { k = 5.0, C1 = -20.0 }
fast = { k = 10.0, C1 = -100.0 }

# Loop models''', '''fast_law = "corrected"
slow = { k = 31.7, C1 = -529.0 }
fast = { k = 12.4, C1 = -0.2 }

# Loop models''')
assert TUNED != PAPER


def _config(text: str, disturbance: str | None = None, bandwidth: float | None = None):
    lines = ""
    if disturbance is not None:
        lines += f'disturbance = "{disturbance}"\n'
    if bandwidth is not None:
        lines += f"disturbance_bandwidth = {bandwidth!r}\n"
    text = text.replace('[loop.fci]                  # a 1 kHz torque interface: 20-bit link and motor encoders, '
                        'no rate sensors\n', '[loop.fci]\n' + lines)
    assert "[loop.fci]\n" + lines in text
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "arm.toml"
        path.write_text(text, encoding="utf-8")
        return load(path)


def _perturbed_arm(config):
    """Both masses +10 %, motor friction 0.5 N m s/rad and 1 N m Coulomb: unknown to the controller."""
    from dataclasses import replace

    arm = config.arm
    return replace(arm, mass=tuple(1.1 * m for m in arm.mass), motor_viscous=(0.5,) * arm.n,
                   motor_coulomb=(1.0,) * arm.n)


def _steady(config, **changes):
    result = simulate(config, "ellipse", loop="fci", horizon=10.0, **changes)
    return result


@pytest.fixture(scope="module")
def configs():
    return {"estimated": _config(TUNED, "estimated", 20.0), "none": _config(TUNED, "none")}


def test_estimation_cuts_the_error_of_a_perturbed_plant(configs):
    """+10 % mass and unknown friction: steady error (max over 5-10 s) well below the build without it."""
    plant = _perturbed_arm(configs["none"])
    without = _steady(configs["none"], plant=plant)
    with_d = _steady(configs["estimated"], plant=plant)
    e_none, e_est = without.metrics["error_steady"], with_d.metrics["error_steady"]
    assert e_none > 1e-3, e_none  # what model error does without integral action (about 2.6e-3 m)
    assert e_est < 1e-4, e_est  # measured 4.0e-5 m at 20 Hz
    assert e_est < 0.05 * e_none
    assert with_d.metrics["bad_status"] == 0
    after = with_d.t >= 1.0
    assert np.max(np.abs(with_d.u[after])) < 150.0  # measured 80 N m
    # the nominal plant keeps its accuracy
    nominal = _steady(configs["estimated"])
    assert nominal.metrics["error_steady"] < 6e-6, nominal.metrics["error_steady"]  # measured 4.1e-6 m


def test_none_is_the_controller_without_disturbance_states(configs):
    """``disturbance = "none"``: 4n estimated states, the law without d[], the header says it is off."""
    for mode, config in configs.items():
        est = design(config.arm, config.loop("fci"))
        law = build_law(derive(config.arm), config.task("ellipse"), config.pinv)
        emitted = emit_controller(law, "double", config.source, estimator=est)
        header, source = emitted.header, emitted.files["ellipse/fjm_ellipse.c"]
        on = mode == "estimated"
        assert est.gain.shape == ((6 if on else 4) * config.arm.n, est.ny)
        assert f"#define FJM_ELLIPSE_DISTURBANCE {1 if on else 0}" in header
        assert ("FJM_ELLIPSE_DISTURBANCE_BANDWIDTH_HZ 20.0" in header) == on
        assert ("Disturbance estimation: on, bandwidth 20 Hz" in header) == on
        assert ("Disturbance estimation: off." in header) != on
        assert ("const double d[4]" in source) == on
        # the stateless API of both builds is the same law
        plain = emit_controller(law, "double", config.source)
        body = lambda text: re.search(r"static void fjm_ellipse_law\(.*?\n}\n", text, re.S).group(0)  # noqa: E731
        if not on:
            assert body(source) == body(plain.files["ellipse/fjm_ellipse.c"])


def test_law_compensation_matches_the_reference(configs):
    """The symbolic law with d against the NumPy reference with d (both fast laws are the corrected one here)."""
    from fjm_codegen.check.reference import ReferenceController

    config = configs["estimated"]
    law = build_law(derive(config.arm), config.task("ellipse"), config.pinv)
    f = law.function(disturbance=True)
    ref = ReferenceController(config.arm, config.task("ellipse"), config.pinv)
    rng = np.random.default_rng(3)
    for _ in range(5):
        x = rng.normal(scale=[0.3, 0.3, 0.5, 0.5, 0.3, 0.3, 0.5, 0.5])
        x[4:6] = x[0:2] + rng.normal(scale=1e-3, size=2)
        d = rng.normal(scale=20.0, size=4)
        t = float(rng.uniform(0, 5))
        u = np.array(f(t, x, d)[1]).ravel()
        expect = ref.parts(t, x, disturbance=d)["u_raw"]
        assert np.allclose(u, expect, rtol=1e-7, atol=1e-7 * np.max(np.abs(expect))), (u, expect)
        # and d does change the torque: by -(d_l + d_m) in u_s at least
        u0 = np.array(f(t, x, np.zeros(4))[1]).ravel()
        assert np.max(np.abs(u - u0)) > 1.0


@pytest.mark.parametrize("bandwidth", [5.0, 40.0])
def test_bandwidth_sets_the_time_constant_of_a_disturbance_step(bandwidth):
    """The designed gain follows a step of any one disturbance to 1/e in 1 / (2 pi f) s (within 3 %)."""
    config = _config(TUNED, "estimated", bandwidth)
    est = design(config.arm, config.loop("fci"))
    # the linearisation the gain was designed on, rebuilt here
    import casadi as ca

    from fjm_codegen.law.estimator import step_function

    phi = step_function(config.arm, est.period, est.substeps, disturbance=True)
    x, a = ca.SX.sym("x", est.nxe), ca.SX.sym("a", config.arm.n)
    A = np.array(ca.Function("j", [x, a], [ca.jacobian(phi(x, a), x)])(np.zeros(est.nxe), np.zeros(2)))
    C = np.zeros((est.ny, est.nxe))
    C[np.arange(est.ny), list(est.measured)] = 1.0
    tau = disturbance_time_constant(est.gain, A, C, config.arm.n, est.period, 1.0)
    assert tau == pytest.approx(1 / (2 * np.pi * bandwidth), rel=0.03, abs=2 * est.period)


def test_plant_delay_equal_to_the_loop_delay_is_the_loop(configs):
    """``plant_delay`` = the loop's delay is the run without it; a jitter run is seeded (repeatable)."""
    config = configs["estimated"]
    base = simulate(config, "ellipse", loop="fci", horizon=1.0)
    same = simulate(config, "ellipse", loop="fci", horizon=1.0, plant_delay=1)
    assert np.array_equal(base.x, same.x)
    j1 = simulate(config, "ellipse", loop="fci", horizon=1.0, delay_jitter=True)
    j2 = simulate(config, "ellipse", loop="fci", horizon=1.0, delay_jitter=True)
    assert np.array_equal(j1.x, j2.x)
    assert not np.array_equal(j1.x, base.x)
    late = simulate(config, "ellipse", loop="fci", horizon=0.05, plant_delay=2)
    # the first torque reaches the plant two samples after the one it was computed for, not one
    early = simulate(config, "ellipse", loop="fci", horizon=0.05, plant_delay=0)
    assert not np.array_equal(late.x, early.x)


def _run_main(argv, capsys):
    capsys.readouterr()
    code = cli.main([str(a) for a in argv])
    return code, capsys.readouterr().err


@pytest.mark.parametrize("argv, fragment", [
    (["simulate", "--task", "ellipse", "--delay", "2"], "--delay: needs --loop"),
    (["simulate", "--task", "ellipse", "--delay-jitter"], "--delay-jitter: needs --loop"),
    (["simulate", "--task", "ellipse", "--loop", "fci", "--delay", "4"],
     "--delay: must be a whole number of samples from 0 to 3, got 4"),
    (["simulate", "--task", "ellipse", "--loop", "fci", "--delay", "3", "--delay-jitter"],
     "--delay: must be a whole number of samples from 0 to 2 with --delay-jitter, got 3"),
    (["simulate", "--task", "ellipse", "--loop", "fci", "--delay=-1"],
     "--delay: must be a whole number of samples from 0 to 3, got -1"),
], ids=["delay_without_loop", "jitter_without_loop", "delay_four", "delay_three_with_jitter", "delay_negative"])
def test_bad_delay_options(argv, fragment, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    code, err = _run_main([*argv, "--horizon", "0.01", "--out", "run.csv"], capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, err
    assert fragment in lines[0], lines
    assert not (tmp_path / "run.csv").exists()


@pytest.mark.parametrize("body, fragment", [
    ('disturbance = "on"', 'loop.fci.disturbance: must be "estimated" or "none", got \'on\''),
    ("disturbance_bandwidth = 0.0", "loop.fci.disturbance_bandwidth: must be a positive bandwidth in Hz"),
    ("disturbance_bandwidth = -inf", "loop.fci.disturbance_bandwidth: must be finite"),
    ('friction = "coulomb"', 'loop.fci.friction: must be "adapted" or "none", got \'coulomb\''),
    ('disturbance = "none"\nfriction = "adapted"', 'loop.fci.friction: "adapted" needs disturbance = "estimated"'),
    ("friction_speed = 0.0", "loop.fci.friction_speed: must be a positive motor rate (rad/s)"),
    ("friction_window = 0.001", "loop.fci.friction_window: must be a time constant (s) from two periods"),
    ('inertial = "fitted"', 'loop.fci.inertial: must be "adapted" or "none", got \'fitted\''),
    ('disturbance = "none"\ninertial = "adapted"', 'loop.fci.inertial: "adapted" needs disturbance = "estimated"'),
    ("inertial_window = 0", "loop.fci.inertial_window: must be a time constant (s) from two periods"),
    ("inertial_window = 1e3", "loop.fci.inertial_window: must be a time constant (s) from two periods"),
], ids=["mode_unknown", "bandwidth_zero", "bandwidth_minus_inf", "friction_unknown", "friction_without_estimate",
        "friction_speed_zero", "friction_window_one_period", "inertial_unknown", "inertial_without_estimate",
        "inertial_window_zero", "inertial_window_long"])
def test_bad_disturbance_values_exit_2(body, fragment, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    cfg = tmp_path / "bad.toml"
    cfg.write_text(PAPER.replace("[loop.fci]                  # a 1 kHz torque interface: 20-bit link and motor "
                                 "encoders, no rate sensors\n", "[loop.fci]\n" + body + "\n"))
    code, err = _run_main(["generate", "--config", cfg, "--task", "ellipse", "--loop", "fci", "--out", "gen"],
                          capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, err
    assert fragment in lines[0], lines
    assert not (tmp_path / "gen").exists()


#: Gains with a slower fast loop (poles -200 and -100 rad/s) and a stiffer slow one, found by a grid with the
#: plant's true delay 0, 1, 2 and jittering as the cost (benchmarks/disturbance.py, docs/real_loop.md).
DELAY_TOLERANT = TUNED.replace('''slow = { k = 31.7, C1 = -529.0 }
fast = { k = 12.4, C1 = -0.2 }''', '''slow = { k = 80.0, C1 = -30.0 }
fast = { k = 2.0, C1 = -1.0 }''')


@pytest.mark.parametrize("changes", [dict(plant_delay=0), dict(plant_delay=2), dict(delay_jitter=True)],
                         ids=["delay_0", "delay_2", "jitter_1_2"])
def test_the_delay_1_controller_keeps_control_at_delay_0_2_and_jitter(changes):
    """Built for one sample of delay, run on a plant with none, two, or one-or-two drawn each sample."""
    config = _config(DELAY_TOLERANT)
    r = simulate(config, "ellipse", loop="fci", horizon=10.0, **changes)
    assert r.verdict == "ok", r.verdict
    assert r.metrics["bad_status"] == 0
    assert r.metrics["error_steady"] <= 1e-4, r.metrics["error_steady"]  # measured 1.1e-5 m
    assert set(np.unique(r.status).tolist()) <= {0}


@pytest.mark.parametrize("bandwidth", [0.5, 25.0, 250.0])
def test_every_bandwidth_up_to_a_quarter_of_the_rate_designs(bandwidth):
    """The bisection and the Riccati solve hold over the whole accepted range (25 Hz once failed to reorder)."""
    config = _config(TUNED, "estimated", bandwidth)
    est = design(config.arm, config.loop("fci"))
    assert np.all(np.isfinite(est.gain)) and 0 < est.disturbance_noise < np.inf
    assert np.max(np.abs(est.poles)) < 1.0  # a stable estimator


def test_the_doubling_fallback_gives_the_riccati_gain(monkeypatch):
    """Where SciPy's solver fails (an ill-conditioned pencil of an identified arm did), the structured
    doubling gives the same gain: here both are computed and compared."""
    from dataclasses import replace

    import scipy.linalg

    config = _config(TUNED)
    direct = design(config.arm, config.loop("fci"))

    def refuse(*args, **kwargs):
        raise ValueError("Reordering of (A, B) failed")

    monkeypatch.setattr(scipy.linalg, "solve_discrete_are", refuse)
    doubled = design(config.arm, replace(config.loop("fci"), seed=7))  # another key: designed afresh
    assert doubled.disturbance_noise == pytest.approx(direct.disturbance_noise, rel=1e-6)
    np.testing.assert_allclose(doubled.gain, direct.gain, rtol=0, atol=1e-6 * np.max(np.abs(direct.gain)))
