"""``[loop.NAME] friction = "adapted"``: the stateful controller fits the motors' Coulomb friction online.

A motor's Coulomb friction steps by ``2 f_c`` where the motor turns round. The motor-side disturbance
estimate is a random walk and follows that step only with a lag, in which the arm leaves the path: on the
robust ``fci`` controller, 2 N m of untold Coulomb friction per motor was the whole of its ensemble's p95
(docs/robustness.md, the sources table). With the adaptation the estimate steps by a fitted ``f_c`` times the
change of ``sigma(q_m')``, ``f_c`` fitted to the estimate's own steps at each turn (docs/real_loop.md).

Every figure here is the compiled stateful C on the loop engine's plant, the friction put in the plant by
the engine and not told to the controller. The gains are those of the robust tuner on a ``link_ramp`` loop
without the adaptation, so that the comparison is of the adaptation alone.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fjm_codegen.config.schema import load, preset_path
from fjm_codegen.design.robust_options import StartShaping
from fjm_codegen.model.plant import nominal_theta
from fjm_codegen.sim.simulate import simulate
from step_mirror import mirror_steps

_ELLIPSE = '''x_d  = "0.3*sin(t)"
y_d  = "-0.6*cos(t)"
slow = { k = 5.0, C1 = -20.0 }
fast = { k = 10.0, C1 = -100.0 }'''
_FCI = 'velocity = "estimated"\n\n[loop.mcu]'

#: The robust fci controller tuned on a link_ramp loop without the adaptation (docs/robustness.md).
GAINS = '''x_d  = "0.3*sin(t)"
y_d  = "-0.6*cos(t)"
fast_law = "corrected"
slow = { k = 64.95, C1 = -477.7 }
fast = { k = 0.9401, C1 = -1.538 }'''
LOOP = '''velocity = "estimated"
disturbance_model = "link_ramp"
disturbance_bandwidth = 11.22
motor_disturbance_scale = 10.0
process_noise = 30.0
estimator_pose = [0.2587, 2.637]
friction = "{friction}"

[loop.mcu]'''


def _config(tmp_path, friction: str):
    text = preset_path("paper").read_text(encoding="utf-8")
    assert text.count(_ELLIPSE) == 1 and text.count(_FCI) == 1
    path = tmp_path / f"{friction}.toml"
    path.write_text(text.replace(_ELLIPSE, GAINS).replace(_FCI, LOOP.format(friction=friction)), encoding="utf-8")
    cfg = load(path)
    return StartShaping.of(cfg.task("ellipse"), cfg.pinv).apply(cfg, "ellipse")


def _theta(viscous: float, coulomb: float, scale=None) -> tuple[float, ...]:
    """The loop engine's plant parameters: the arm's m, c, I, J, K times ``scale`` (10 factors; default 1) with
    untold motor friction on both motors."""
    theta = nominal_theta(2)
    if scale is not None:
        theta[:10] = scale
    theta[-4:-2], theta[-2:] = viscous, coulomb
    return tuple(theta.tolist())


#: A model error without friction: masses +10 %, centres -5 %, inertias +10 %, motor inertias -10 %,
#: stiffnesses -10 % (per link, per joint).
MODEL_ERROR = [1.1, 1.1, 0.95, 0.95, 1.1, 1.1, 0.9, 0.9, 0.9, 0.9]


@pytest.fixture(scope="module")
def errors(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("friction")
    out = {}
    for friction in ("adapted", "none"):
        cfg = _config(tmp, friction)
        for name, theta in (("nominal", None), ("coulomb", _theta(0.0, 2.0)), ("viscous", _theta(1.0, 0.0)),
                            ("both", _theta(1.0, 2.0)), ("model", _theta(0.0, 0.0, MODEL_ERROR))):
            run = simulate(cfg, "ellipse", loop="fci", horizon=10.0, theta=theta)
            assert run.verdict == "ok", (friction, name, run.verdict)
            out[friction, name] = run.metrics["error_steady"]
    return out


def test_the_adaptation_follows_untold_coulomb_friction(errors):
    """2 N m of Coulomb friction per motor: 3.4e-5 m without the adaptation, 9.5e-6 m with it (at most half)."""
    for name in ("coulomb", "both"):
        assert errors["adapted", name] <= 0.5 * errors["none", name], (name, errors)
    # not a vacuous halving: without it the friction is the error the goals speak of
    assert errors["none", "coulomb"] > 2e-5, errors


def test_the_adaptation_costs_nothing_where_there_is_no_coulomb_friction(errors):
    """The nominal plant, viscous friction alone (which the random walk follows) and a model error without
    friction: at most 25 % worse (2.82 against 2.78e-6 m, 3.21 against 3.59e-6 m, 2.51 against 2.63e-6 m). A fit
    of the estimate's levels (``w + f_c sigma + f_v q_m'``) took the part of a motor-side model error that
    correlates with the rate's sign for friction, and stepped the estimate where the disturbance is smooth
    (1.9e-5 m on MODEL_ERROR)."""
    for name in ("nominal", "viscous", "model"):
        assert errors["adapted", name] <= 1.25 * errors["none", name], (name, errors)


def test_the_header_states_the_adaptation(tmp_path):
    from fjm_codegen.codegen.emit import emit_all

    for friction, flag in (("adapted", 1), ("none", 0)):
        cfg = _config(tmp_path, friction)
        files = emit_all(cfg, tasks=["ellipse"], loop="fci")[0].files
        header = next(text for path, text in files.items() if path.endswith(".h"))
        assert f"#define FJM_ELLIPSE_FRICTION_ADAPTED {flag}" in header
        assert ("Coulomb friction adapted ([loop] friction = \"adapted\")" in header) == (friction == "adapted")


def test_the_loop_model_describes_it(tmp_path):
    cfg = _config(tmp_path, "adapted")
    assert "Coulomb friction adapted (0.01 rad/s, 0.05 s)" in cfg.loop("fci").describe_disturbance()
    assert dataclasses.replace(cfg.loop("fci"), friction="none").describe_disturbance().count("Coulomb") == 0


def test_the_c_step_matches_its_python_mirror_with_the_fit(tmp_path):
    """The generated C step and its independent Python mirror (fjm_codegen.target.steps.reference_steps, the
    check ``fjm-codegen target`` runs on the MCU) on the host, on the measurements of a 3 s run with 2 N m of
    Coulomb friction per motor, where the motors turn round: every status equal; the estimate (which carries
    the fit's steps) and the torque equal to rounding, step by step from the build's own state and over the
    whole sequence. The mirror without the fit (``friction = "none"``) misses the build's disturbance
    estimate by the fitted friction (0.1 N m or more)."""
    from fjm_codegen.target.steps import reference_steps

    cfg = _config(tmp_path, "adapted")
    run = simulate(cfg, "ellipse", loop="fci", horizon=3.0, theta=_theta(0.0, 2.0))
    y, t = run.meas, run.t
    m = mirror_steps(cfg, "fci", t, y)
    host, status, u_ref, x_ref, u_step, x_step, x0 = m.host, m.status, m.u_ref, m.x_ref, m.u_step, m.x_step, m.x0
    assert host.status.tolist() == status.tolist()
    np.testing.assert_allclose(host.x, x_step, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(host.u, u_step, rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(host.x, x_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(host.u, u_ref, rtol=1e-5, atol=1e-3)
    n = cfg.arm.n
    plain = dataclasses.replace(cfg, loops={**cfg.loops, "fci": dataclasses.replace(cfg.loop("fci"), friction="none")})
    _, _, x_plain = reference_steps(plain, "ellipse", "double", "fci", x0, t, y, observed=(host.u, host.x))
    assert np.max(np.abs(x_plain[:, 5 * n:6 * n] - host.x[:, 5 * n:6 * n])) > 0.1
