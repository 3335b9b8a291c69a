"""The encoders' residual dead zone of the stateful controller (``[loop.NAME] measurement_deadzone``).

A rounding encoder's reading tells the angle to within half a step; with the dead zone a residual corrects
the estimate only by what lies beyond ``measurement_deadzone`` steps. Checked here: the estimator's table
and the header, the generated C step against its independent Python mirror
(:func:`fjm_codegen.target.steps.reference_steps`) with the zone on, what it does to the ``mcu`` loop's
nominal-plant error (17-bit encoders at 10 kHz, docs/real_loop.md), and the bad values of the key and of
the robust tuner's options that search it.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fjm_codegen.cli import main as cli
from fjm_codegen.config.schema import load, preset_path
from fjm_codegen.config.uncertainty import FRICTION, RELATIVE
from fjm_codegen.design.robust_options import StartShaping
from fjm_codegen.model.plant import sample_plants
from mcu_presets import MCU, batch_errors, mcu_config
from step_mirror import mirror_steps

#: The robust ``mcu`` controller of docs/robustness.md before the dead zone (tune --monte-carlo 20 --uncertainty
#: 0.1: random walks, the paper's fast law, the friction fitted), at a 5 Hz disturbance bandwidth.
ROBUST_GAINS = (81.19, -485.1, 9.428, -8.917)
ROBUST_LOOP = """disturbance_bandwidth = 5.0
process_noise = 0.1
motor_disturbance_scale = 30.0
friction = "adapted"
estimator_pose = [0.2587, 2.637]"""
LSB17 = 2 * math.pi / 2 ** 17


def _config(tmp_path, name: str, deadzone: float | None, extra: str = ""):
    zone = "" if deadzone is None else f"\nmeasurement_deadzone = {deadzone}"
    return mcu_config(tmp_path, name, ROBUST_GAINS, ROBUST_LOOP + zone + extra)


def test_the_estimator_carries_the_zone_per_encoder_and_the_header_states_it(tmp_path):
    from fjm_codegen.codegen.emit import emit_all
    from fjm_codegen.law.estimator import design

    cfg = _config(tmp_path, "zone", 0.3)
    est = design(cfg.arm, cfg.loop("mcu"))
    np.testing.assert_allclose(est.deadzone, [0.3 * LSB17] * 4, rtol=1e-15)
    assert design(cfg.arm, dataclasses.replace(cfg.loop("mcu"), measurement_deadzone=0.0)).deadzone == ()
    # measured rates are exact: no zone on them
    measured = design(cfg.arm, dataclasses.replace(cfg.loop("mcu"), velocity="measured"))
    np.testing.assert_allclose(measured.deadzone, [0.3 * LSB17] * 4 + [0.0] * 4, rtol=1e-15)
    for zone, line in ((0.3, "#define FJM_ELLIPSE_MEASUREMENT_DEADZONE 0.3"),
                       (None, "#define FJM_ELLIPSE_MEASUREMENT_DEADZONE 0")):
        files = emit_all(_config(tmp_path, f"h{zone}", zone), tasks=["ellipse"], loop="mcu")[0].files
        header = next(text for path, text in files.items() if path.endswith(".h"))
        source = next(text for path, text in files.items() if path.endswith(".c"))
        assert line in header
        assert ("fjm_ellipse_deadzone[" in source) == (zone is not None)
    assert "encoder dead zone 0.3 steps" in cfg.loop("mcu").describe_disturbance()


def test_the_c_step_matches_its_python_mirror_with_the_zone(tmp_path):
    """The generated C step and its Python mirror on the measurements of 0.3 s of the ellipse through the 17-bit
    loop (3000 samples): every status equal, the estimate and the torque equal to rounding, step by step from
    the build's own state and over the whole sequence. The mirror without the zone, from the same states, misses
    the build's next estimate by far more than that (the zone is what the C does)."""
    from fjm_codegen.sim.simulate import simulate
    from fjm_codegen.target.steps import reference_steps

    cfg = _config(tmp_path, "zone", 0.3)
    run = simulate(cfg, "ellipse", loop="mcu", horizon=0.3)
    y, t = run.meas, run.t
    m = mirror_steps(cfg, "mcu", t, y)
    host, status, u_ref, x_ref, u_step, x_step, x0 = m.host, m.status, m.u_ref, m.x_ref, m.u_step, m.x_step, m.x0
    assert host.status.tolist() == status.tolist()
    np.testing.assert_allclose(host.x, x_step, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(host.u, u_step, rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(host.x, x_ref, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(host.u, u_ref, rtol=1e-5, atol=1e-3)
    plain = dataclasses.replace(cfg, loops={**cfg.loops, "mcu": dataclasses.replace(cfg.loop("mcu"),
                                                                                    measurement_deadzone=0.0)})
    _, _, x_plain = reference_steps(plain, "ellipse", "double", "mcu", x0, t, y, observed=(host.u, host.x))
    n = cfg.arm.n
    # one step's correction without the zone: the link angles 100 times the match's tolerance off (measured
    # 2.6e-7 rad), the disturbance estimates by more than 5e-3 N m (1.1e-2)
    assert np.max(np.abs(x_plain[:, :n] - host.x[:, :n])) > 1e-7
    assert np.max(np.abs(x_plain[:, 4 * n:6 * n] - host.x[:, 4 * n:6 * n])) > 5e-3


def _ensemble(cfg, plants) -> np.ndarray:
    """Steady errors of the plants, the compiled stateful C on the batch loop engine (gains as run-time inputs)."""
    return batch_errors(cfg, plants.theta, plants.seeds, plants.encoder_noise)[0]


def test_the_zone_halves_the_mcu_nominal_error_and_keeps_the_ensemble(tmp_path):
    """The robust mcu gains at 5 Hz, 10 s of the ellipse. The nominal plant, run with 6 draws of 1e-7 rad of
    white noise on the angles (a hundredth of a 17-bit step: the same plant, the encoders' steps falling a little
    differently): the median steady error falls to at most 0.6 of that without the zone (measured: 1.14e-5 ->
    4.8e-6 m, 10 draws). The ensemble (8 plants of the page, samples 1000-1007): p95 at most 1.5 times that
    without the zone (measured on 20 plants: 1.69e-5 -> 2.12e-5 m), no plant diverged."""
    with_zone, without = _config(tmp_path, "zone", 0.3), _config(tmp_path, "plain", None)
    unc = dataclasses.replace(with_zone.uncertainty, encoder_noise=1e-7, **{key: (0.0,) * 2 for key in RELATIVE},
                              **{key: ((0.0, 0.0),) * 2 for key in FRICTION})
    nominal = sample_plants(unc, 6, 1000)
    assert np.allclose(nominal.theta[:, :10], 1.0) and np.allclose(nominal.theta[:, 10:], 0.0)
    zone, plain = np.median(_ensemble(with_zone, nominal)), np.median(_ensemble(without, nominal))
    assert zone <= 0.6 * plain, (zone, plain)
    plants = sample_plants(with_zone.uncertainty, 8, 1000)
    e_zone, e_plain = _ensemble(with_zone, plants), _ensemble(without, plants)
    assert np.all(np.isfinite(e_zone)), e_zone
    assert np.percentile(e_zone, 95) <= 1.5 * np.percentile(e_plain, 95), (e_zone, e_plain)


#: (case, the [loop.mcu] lines, the error line): each exits 2 from generate --loop mcu with that one line.
BAD_CONFIG = [
    ("deadzone_negative", "measurement_deadzone = -0.1",
     "loop.mcu.measurement_deadzone: must lie in [0, 0.5) encoder steps, got -0.1"),
    ("deadzone_half_step", "measurement_deadzone = 0.5",
     "loop.mcu.measurement_deadzone: must lie in [0, 0.5) encoder steps, got 0.5"),
    ("deadzone_text", 'measurement_deadzone = "wide"',
     "loop.mcu.measurement_deadzone: must be a number, got 'wide'"),
    ("deadzone_nan", "measurement_deadzone = nan", "loop.mcu.measurement_deadzone: must be finite"),
    ("deadzone_exact_encoders", '[loop.mcu]\nrate = 10000.0\ndelay = 1\nvelocity = "estimated"\nmeasurement_deadzone = 0.2',
     "loop.mcu.measurement_deadzone: needs a quantised encoder (link_encoder_bits or motor_encoder_bits): it is in "
     "encoder steps, got 0.2 with exact angles"),
]
#: (case, argv, the error line) of the robust tuner's options.
BAD_OPTIONS = [
    ("tune_deadzones_half_step", ["tune", "--loop", "mcu", "--monte-carlo", "2", "--deadzones", "0,0.5"],
     "--deadzones: each must lie in [0, 0.5) encoder steps, got 0.5"),
    ("tune_deadzones_text", ["tune", "--loop", "mcu", "--monte-carlo", "2", "--deadzones", "0.1,wide"],
     "--deadzones: expected D1,D2 (encoder steps), got '0.1,wide'"),
    ("tune_deadzones_nan", ["tune", "--loop", "mcu", "--monte-carlo", "2", "--deadzones", "nan"],
     "--deadzones: expected finite dead zones D1,D2 (encoder steps), got 'nan'"),
    ("tune_deadzones_without_monte_carlo", ["tune", "--loop", "mcu", "--deadzones", "0.2"],
     "--deadzones: only with --monte-carlo N (robust tuning)"),
    ("tune_nominal_error_zero", ["tune", "--loop", "mcu", "--monte-carlo", "2", "--nominal-error", "0"],
     "--nominal-error: must be > 0 (inf: not judged), got 0"),
    ("tune_nominal_error_nan", ["tune", "--loop", "mcu", "--monte-carlo", "2", "--nominal-error", "nan"],
     "--nominal-error: must be > 0 (inf: not judged), got nan"),
    ("tune_nominal_error_without_monte_carlo", ["tune", "--loop", "mcu", "--nominal-error", "1e-5"],
     "--nominal-error: only with --monte-carlo N (robust tuning)"),
]


def _one_line(code, err, message):
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, err
    assert lines[0] == f"fjm-codegen: error: {message}", lines


@pytest.mark.parametrize("case, body, message", BAD_CONFIG, ids=[c[0] for c in BAD_CONFIG])
def test_bad_values_exit_2_with_one_line(case, body, message, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    text = preset_path("paper").read_text(encoding="utf-8")
    # a body that is a whole table replaces the loop (a loop without quantisation: no steps to count the zone in)
    loop = body if body.startswith("[loop.mcu]") else MCU + "\n" + body
    (tmp_path / "bad.toml").write_text(text.replace(MCU, loop), encoding="utf-8")
    capsys.readouterr()
    code = cli.main(["generate", "--config", "bad.toml", "--task", "ellipse", "--loop", "mcu", "--out", "gen"])
    _one_line(code, capsys.readouterr().err, message)
    assert not (tmp_path / "gen").exists()


@pytest.mark.parametrize("case, argv, message", BAD_OPTIONS, ids=[c[0] for c in BAD_OPTIONS])
def test_bad_options(case, argv, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    code = cli.main(argv)
    _one_line(code, capsys.readouterr().err, message)
    assert list(tmp_path.iterdir()) == []


def test_every_case_is_listed_in_bad_input_md():
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "bad_input.md").read_text()
    section = doc[doc.index("## Encoder dead zone"):]
    for case, _, message in BAD_CONFIG + BAD_OPTIONS:
        assert f"`{case}`" in section, case
        assert message in section, case
    assert f"{len(BAD_CONFIG)} config cases and {len(BAD_OPTIONS)} option cases" in section


def test_the_robust_tuner_tries_the_zones_at_every_bandwidth(tmp_path):
    """A tiny robust search (one plant, 2 s runs, a 2-point lattice, two Nelder-Mead steps, one fast law and
    model, no pose search or delay cases) with ``deadzones=(0, 0.3)``: after the friction fit's windows, the
    tuned gains run with the 0.3-step zone at every bandwidth of the grid; without ``nominal_error`` no
    candidate runs the nominal plant and the best is the cheapest feasible one. The written config carries the
    best zone."""
    from fjm_codegen.design.robust import BANDWIDTH_FACTORS, RobustSearch, robust_config_text, robust_tune
    from fjm_codegen.sim.scenario import Scenario

    cfg = load()
    search = RobustSearch(monte_carlo=1, grid=2, max_evaluations=2, search_fast_law=False, choose_pose=False,
                          delay_cases=(), disturbance_models=("constant",), deadzones=(0.0, 0.3),
                          friction_windows=(0.1,), start=StartShaping.of(cfg.task("ellipse"), cfg.pinv))
    result = robust_tune(Scenario.of(cfg, "ellipse", loop="fci", horizon=2.0), cfg.uncertainty, search)
    history = result.history
    zoned = [e for e in history if e.setting.deadzone == 0.3]
    first = history.index(zoned[0])
    assert all(e.setting.deadzone == 0.0 for e in history[:first])
    # the grid of a 2-point lattice: the configured 10 Hz and the ends of BANDWIDTH_FACTORS (a quarter to 8 times)
    bw0 = cfg.loop("fci").disturbance_bandwidth
    assert {e.bandwidth for e in zoned} >= {bw0 * BANDWIDTH_FACTORS[0], bw0, bw0 * BANDWIDTH_FACTORS[1]}
    assert all(math.isnan(e.nominal_error) and e.nominal_excess == 0 for e in history)
    assert result.best == min((e for e in history if e.feasible), key=lambda e: e.cost)
    assert result.nominal_met is None and "nominal plant within" not in result.summary()
    written = tmp_path / "robust.toml"
    written.write_text(robust_config_text(preset_path("paper"), result), encoding="utf-8")
    assert load(written).loop("fci").measurement_deadzone == result.best.setting.deadzone
