"""The online fit of the link inertial parameters in the stateful controller (``[loop.NAME] inertial = "adapted"``).

The link-side disturbance estimate carries the regressor of the nominal link dynamics in their base parameters,
``d_link = Y(q, q', q'') theta``, and ``theta`` is fitted online. Checked here: the regressor against the
independent NumPy rigid body (what a wrong mass or inertia puts on the links is ``Y theta``), the generated C step
against its Python mirror (:func:`fjm_codegen.target.steps.reference_steps`) on a perturbed plant, what the fit
does to the ``mcu`` ensemble and nominal plant, the header, and the fit asked of a spatial arm (the keys' other
bad values: ``tests/test_disturbance.py``, docs/bad_input.md).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from fjm_codegen.cli import main as cli
from fjm_codegen.config.schema import load
from fjm_codegen.model.plant import UNCERTAIN, nominal_theta, sample_plants
from mcu_presets import batch_errors, mcu_config
from step_mirror import mirror_steps

#: The robust ``mcu`` controller of the nominal-plant stage (docs/sweep.md): the paper's robust gains at a 2.887 Hz
#: disturbance bandwidth, process noise 4.481 N m, the motor side x10, the friction fitted, a 0.3-step dead zone.
TRADE_GAINS = (81.19, -485.1, 9.428, -8.917)
TRADE_LOOP = """process_noise = 4.481
motor_disturbance_scale = 10.0
friction = "adapted"
estimator_pose = [0.2587, 2.637]
disturbance_bandwidth = 2.887
measurement_deadzone = 0.3"""


def _config(tmp_path, name: str, inertial: str | None):
    """The paper preset with the trade-off mcu controller (and ``inertial`` when given), start-up shaped."""
    return mcu_config(tmp_path, name, TRADE_GAINS, TRADE_LOOP + (f'\ninertial = "{inertial}"' if inertial else ""))


def _scaled(arm, factors: dict):
    return dataclasses.replace(arm, **{k: tuple(v * f for v, f in zip(getattr(arm, k), fs))
                                       for k, fs in factors.items()})


def test_the_regressor_times_the_base_parameter_error_is_what_the_wrong_arm_puts_on_the_links():
    """At random estimates: the nominal link acceleration (the NumPy rigid body, independent of the CasADi build)
    and ``Y`` there; for an arm with other masses, centres of mass and inertias, ``Y (beta_nominal - beta_true)``
    equals ``(D_nom q'' + h_nom) - (D_true q'' + h_true)`` to 1e-9 relative."""
    from fjm_codegen.check.reference import joint_damping, rigid_body
    from fjm_codegen.model.base_parameters import base_parameters, standard_parameters
    from fjm_codegen.law.estimator import inertial_regressor

    arm = load().arm
    n = arm.n
    true = _scaled(arm, {"mass": (1.1, 0.93), "com": (1.05, 0.9), "inertia": (0.8, 1.2)})
    base = base_parameters(arm)
    theta = base.of(standard_parameters(arm)) - base.of(standard_parameters(true))
    reg = inertial_regressor(arm, 6 * n)
    rng = np.random.default_rng(3)
    for _ in range(5):
        q, dq = rng.uniform(-np.pi, np.pi, n), rng.normal(0, 1.5, n)
        qm, dqm = q + rng.normal(0, 2e-3, n), dq + rng.normal(0, 0.05, n)
        d_link = rng.normal(0, 5, n)
        body = rigid_body(arm, q, dq, kinematics=False)
        k = np.asarray(arm.stiffness)
        ddq = np.linalg.solve(body.M, k * (qm - q) + joint_damping(arm, dqm, dq) - body.h + d_link)
        y = np.array(reg(np.concatenate([q, dq, qm, dqm, d_link, np.zeros(n)]))).reshape(-1, n).T
        wrong = rigid_body(true, q, dq, kinematics=False)
        expected = (body.M @ ddq + body.h) - (wrong.M @ ddq + wrong.h)
        np.testing.assert_allclose(y @ theta, expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())


def test_the_c_step_matches_its_python_mirror_with_the_fit(tmp_path):
    """0.5 s of the ellipse through the 17-bit mcu loop on a plant with the masses +10 % and the centres of mass
    +5 %: the generated C step and its mirror, every status equal, the estimate and torque equal to rounding step
    by step from the build's own state and over the first 0.1 s of the sequence; the mirror without the fit, from the same
    states, misses the build's link-side disturbance estimates by far more (the fit is what the C does)."""
    from fjm_codegen.sim.simulate import simulate
    from fjm_codegen.target.steps import reference_steps

    cfg = _config(tmp_path, "fit", "adapted")
    n = cfg.arm.n
    theta = nominal_theta(n)
    theta[UNCERTAIN.index("mass") * n:(UNCERTAIN.index("mass") + 1) * n] = 1.1
    theta[UNCERTAIN.index("com") * n:(UNCERTAIN.index("com") + 1) * n] = 1.05
    run = simulate(cfg, "ellipse", loop="mcu", horizon=0.5, theta=theta)
    y, t = run.meas, run.t
    m = mirror_steps(cfg, "mcu", t, y)
    host, status, u_ref, x_ref, u_step, x_step, x0 = m.host, m.status, m.u_ref, m.x_ref, m.u_step, m.x_step, m.x0
    assert host.status.tolist() == status.tolist()
    np.testing.assert_allclose(host.x, x_step, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(host.u, u_step, rtol=1e-9, atol=1e-6)
    # the whole sequence over its first 0.1 s: later the dead zone's kink lets the rounding differences of two
    # free-running estimates grow (on this plant as much without the fit)
    early = slice(0, 1000)
    np.testing.assert_allclose(host.x[early], x_ref[early], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(host.u[early], u_ref[early], rtol=1e-5, atol=1e-3)
    plain = dataclasses.replace(cfg, loops={**cfg.loops, "mcu": dataclasses.replace(cfg.loop("mcu"),
                                                                                    inertial="none")})
    _, _, x_plain = reference_steps(plain, "ellipse", "double", "mcu", x0, t, y, observed=(host.u, host.x))
    assert np.max(np.abs(x_plain[:, 4 * n:5 * n] - host.x[:, 4 * n:5 * n])) > 1e-4


def _errors(cfg, theta, seeds=None, noise=0.0) -> np.ndarray:
    errors, bad = batch_errors(cfg, theta, seeds, noise)
    assert not np.any(bad > 0)
    return errors


def test_the_fit_halves_the_ensembles_error_and_keeps_the_nominal_plant(tmp_path):
    """The trade-off mcu controller, 10 s of the ellipse. The ensemble (8 plants of the page, samples 1000-1007):
    p95 of the steady error at most 0.7 of that without the fit (measured on 20 plants: 5.49e-5 -> 2.70e-5 m; the
    controller built for each plant's true link parameters: 2.84e-5 m). The nominal plant (the loop's own
    measurement and 4 draws of 1e-7 rad more): the median at most 1.2 times that without (measured: 2.76e-6 ->
    2.64e-6 m)."""
    from fjm_codegen.design.robust import NOMINAL_DITHER

    fit, plain = _config(tmp_path, "fit", "adapted"), _config(tmp_path, "plain", None)
    plants = sample_plants(fit.uncertainty, 8, 1000)
    ens = {c: _errors(cfg, plants.theta, plants.seeds, plants.encoder_noise)
           for c, cfg in (("fit", fit), ("plain", plain))}
    assert np.all(np.isfinite(ens["fit"]))
    assert np.percentile(ens["fit"], 95) <= 0.7 * np.percentile(ens["plain"], 95), ens
    th0 = nominal_theta(fit.arm.n)[None, :]
    nominal = {}
    for c, cfg in (("fit", fit), ("plain", plain)):
        draws = _errors(cfg, np.tile(th0, (4, 1)), np.arange(1000, 1004), NOMINAL_DITHER)
        nominal[c] = float(np.median(np.concatenate([_errors(cfg, th0), draws])))
    assert nominal["fit"] <= 1.2 * nominal["plain"], nominal


def test_the_header_states_the_fit(tmp_path):
    from fjm_codegen.codegen.emit import emit_all

    for inertial, flag in (("adapted", 1), (None, 0)):
        files = emit_all(_config(tmp_path, f"h{inertial}", inertial), tasks=["ellipse"], loop="mcu")[0].files
        header = next(text for path, text in files.items() if path.endswith(".h"))
        source = next(text for path, text in files.items() if path.endswith(".c"))
        assert f"#define FJM_ELLIPSE_INERTIAL_ADAPTED {flag}" in header
        assert ("Link inertial parameters adapted" in header) == bool(flag)
        assert ("fjm_ellipse_regressor(" in source) == bool(flag)
    assert "link inertial parameters adapted (1 s)" in \
        _config(tmp_path, "d", "adapted").loop("mcu").describe_disturbance()


def test_the_fit_on_a_spatial_arm_exits_2(tmp_path, capsys):
    import shutil
    from pathlib import Path

    example = Path(__file__).resolve().parent.parent / "examples" / "urdf_arm"
    shutil.copy(example / "arm3.urdf", tmp_path / "arm3.urdf")
    text = (example / "arm3.toml").read_text(encoding="utf-8")
    path = tmp_path / "arm3.toml"
    path.write_text(text + '\n[loop.enc]\nrate = 1000.0\ndelay = 1\nlink_encoder_bits = 20\nmotor_encoder_bits = 20\n'
                    'velocity = "estimated"\ninertial = "adapted"\n', encoding="utf-8")
    assert cli.main(["generate", "--config", str(path), "--loop", "enc", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "loop.enc.inertial" in err[0] and "planar" in err[0]
