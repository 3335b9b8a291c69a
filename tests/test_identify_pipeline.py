"""The whole loop: excite -> simulate on a perturbed plant with friction -> identify -> generate -> closed loop.

The true plant differs from the paper's arm by up to 20 % in every mass,
centre of mass, inertia, motor inertia and stiffness, and has motor viscous
and Coulomb friction. The excitation is logged at 1 kHz with 20-bit link and
motor encoders (the ``meas_`` angles of ``simulate --loop``) for 10 s. The
goals of the identification (README, docs/identification.md):

- D(q), G(q), J, K and the friction coefficients within 1 % of the true ones
  (relative; D and G at random q, compared by Newton-Euler);
- on the true plant, the controller generated from the identified config
  reaches at most 1.5x the ellipse steady error of the one generated from the
  true parameters (ideal 10 kHz loop); the nominal controller is far worse.
"""
from __future__ import annotations

import tomllib

import numpy as np
import pytest
import tomlkit

from fjm_codegen.check import reference
from fjm_codegen.cli import main as cli
from fjm_codegen.config import schema as config
from fjm_codegen.sim.simulate import simulate

LOG_LOOP = "\n[loop.log]\nrate = 1000.0\nlink_encoder_bits = 20\nmotor_encoder_bits = 20\n"
SCALE = {  # true / nominal, per link
    "mass": (1.2, 0.85), "com": (1.15, 0.82), "inertia": (0.8, 1.18),
    "motor_inertia": (1.2, 0.83), "stiffness": (0.81, 1.19),
}
FRICTION = {"motor_viscous": [2.0, 1.5], "motor_coulomb": [3.0, 2.0]}


@pytest.fixture(scope="module")
def loop_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("pipeline")
    excite = d / "excite.toml"
    assert cli.main(["excite", "--horizon", "10", "--starts", "1", "--fast-k", "5", "--fast-c1", "-5",
                     "--quiet", "--out", str(excite)]) == 0
    excite.write_text(excite.read_text() + LOG_LOOP)
    data = tomllib.loads(excite.read_text())
    for key, factors in SCALE.items():
        data["arm"][key] = [v * f for v, f in zip(data["arm"][key], factors)]
    data["arm"].update(FRICTION)
    true = d / "true.toml"
    true.write_text(tomlkit.dumps(data))
    run = d / "run.csv"
    assert cli.main(["simulate", "--config", str(excite), "--task", "excite", "--loop", "log", "--horizon", "10",
                     "--plant", str(true), "--out", str(run)]) == 0
    table = np.genfromtxt(run, delimiter=",", names=True)
    cols = ["t", "meas_q_link_1", "meas_q_link_2", "meas_q_motor_1", "meas_q_motor_2", "u_1", "u_2"]
    log = d / "log.csv"
    np.savetxt(log, np.column_stack([table[c] for c in cols]), fmt="%.17g", delimiter=",", comments="",
               header="t,q_link_1,q_link_2,q_motor_1,q_motor_2,u_1,u_2")
    identified = d / "identified.toml"
    assert cli.main(["identify", "--config", str(excite), "--log", str(log), "--out", str(identified)]) == 0
    gen = d / "gen"
    assert cli.main(["generate", "--config", str(identified), "--task", "ellipse", "--out", str(gen)]) == 0
    return {"excite": config.load(excite), "true": config.load(true), "identified": config.load(identified),
            "gen": gen, "log": log}


def test_log_is_quantised_20_bit(loop_run):
    q = np.genfromtxt(loop_run["log"], delimiter=",", skip_header=1)[:, 1:5]
    lsb = 2 * np.pi / 2 ** 20
    np.testing.assert_allclose(q / lsb, np.round(q / lsb), atol=1e-6)
    assert len(q) == 10001


def test_identified_model_within_one_percent(loop_run, rng):
    true, ident, nominal = loop_run["true"].arm, loop_run["identified"].arm, loop_run["excite"].arm
    worst_D = worst_G = 0.0
    g_scale = max(np.linalg.norm(reference.bias(true, q, np.zeros(2)))
                  for q in rng.uniform(-np.pi, np.pi, (200, 2)))
    for q in rng.uniform(-np.pi, np.pi, (500, 2)):
        Dt, Di = reference.mass_matrix(true, q), reference.mass_matrix(ident, q)
        worst_D = max(worst_D, np.linalg.norm(Di - Dt, 2) / np.linalg.norm(Dt, 2))
        Gt, Gi = reference.bias(true, q, np.zeros(2)), reference.bias(ident, q, np.zeros(2))
        if np.linalg.norm(Gt) > 0.1 * g_scale:  # relative error where G is not near zero
            worst_G = max(worst_G, np.linalg.norm(Gi - Gt) / np.linalg.norm(Gt))
    assert worst_D < 0.01 and worst_G < 0.01, (worst_D, worst_G)
    # the nominal model is well outside that
    Dn, Dt = reference.mass_matrix(nominal, np.array([0.3, 0.5])), reference.mass_matrix(true, np.array([0.3, 0.5]))
    assert np.linalg.norm(Dn - Dt, 2) / np.linalg.norm(Dt, 2) > 0.05
    for key in ("motor_inertia", "stiffness", "motor_viscous", "motor_coulomb"):
        np.testing.assert_allclose(getattr(ident, key), getattr(true, key), rtol=0.01, err_msg=key)
    assert ident.joint_damping == (0.0, 0.0)  # not in the true plant: not determined, nominal 0 kept


def test_identified_controller_tracks_like_the_true_one(loop_run):
    true = loop_run["true"]
    ellipse = dict(task="ellipse", loop="ideal", horizon=10.0, plant=true.arm)
    ideal = simulate(true, **ellipse).metrics["error_steady"]
    ident = simulate(loop_run["identified"], controller=str(loop_run["gen"] / "ellipse"), **ellipse)
    nominal = simulate(loop_run["excite"], **ellipse).metrics["error_steady"]
    assert ident.verdict == "ok"
    assert ident.metrics["error_steady"] <= 1.5 * ideal, (ident.metrics["error_steady"], ideal)
    # the un-identified model is still clearly worse, though the stateful controller's disturbance estimate
    # takes out part of its error (measured 4.3x the true model's; 10x and more without it)
    assert nominal > 3 * ideal, (nominal, ideal)


def _worst_D(a, b, rng):
    return max(np.linalg.norm(reference.mass_matrix(a, q) - reference.mass_matrix(b, q), 2)
               / np.linalg.norm(reference.mass_matrix(b, q), 2) for q in rng.uniform(-np.pi, np.pi, (100, 2)))


def test_output_error_refinement_recovers_from_a_biased_fit(loop_run, rng):
    """At a 150 Hz cutoff the differentiated quantisation biases the least squares (D off by > 1 %);
    the output-error refinement over the full plant brings it back within 0.5 %."""
    from fjm_codegen.ident import identify
    from fjm_codegen.ident.refine import refine

    log = identify.read_log(loop_run["log"], 2)
    true = loop_run["true"].arm
    ls = identify.identify(loop_run["excite"], log, cutoff=150.0)
    refined = refine(loop_run["excite"], log, identify.identify(loop_run["excite"], log, cutoff=150.0))
    assert _worst_D(ls.arm, true, rng) > 0.01
    assert _worst_D(refined.arm, true, rng) < 0.005
    assert refined.refinement["rms_rad"] < 0.2 * refined.refinement["rms_rad_start"]
    for key in ("motor_inertia", "stiffness", "motor_viscous", "motor_coulomb"):
        np.testing.assert_allclose(getattr(refined.arm, key), getattr(true, key), rtol=0.01, err_msg=key)
