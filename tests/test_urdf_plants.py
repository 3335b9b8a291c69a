"""Perturbed plants of URDF arms: what ``sample_plants`` draws is what the loop engine's plant simulates.

For a URDF arm each sampled row of ``theta`` scales, per joint, the mass its
body carries, its centre-of-mass offset (in the joint frame) and its inertia
tensor about that centre, and the joint's motor inertia J and stiffness K; the
unknown motor friction is added. The check is independent of the project's
spatial model: Pinocchio's forward dynamics (ABA) of the same URDF with each
body's inertia replaced by ``Inertia(f_m m, f_c c, f_I I_c)``, and the motor
equation written out by hand.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fjm_codegen.check import reference as ref
from fjm_codegen.config import schema
from fjm_codegen.config.uncertainty import Uncertainty
from fjm_codegen.model.plant import UNCERTAIN, UNKNOWN, plant_function, sample_plants, theta_size

pin = pytest.importorskip("pinocchio")

ROOT = Path(__file__).resolve().parent.parent
URDF = ROOT / "tests" / "urdf"
TOL = 1e-10  # relative to max(1, |reference|), as the unperturbed plant-vs-ABA check


def rel(a, b) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


def _uncertainty(n: int) -> Uncertainty:
    """Wide bounds, different per parameter, with unknown friction: every entry of theta matters."""
    return Uncertainty(n, mass=(0.3,) * n, com=(0.2,) * n, inertia=(0.4,) * n, motor_inertia=(0.25,) * n,
                       stiffness=(0.15,) * n, motor_viscous=((0.0, 0.5),) * n, motor_coulomb=((0.0, 1.0),) * n)


def _pinocchio_derivative(arm, model, layout, base_inertias, scale, x, u, friction):
    """The flexible plant's x' with Pinocchio's ABA for the links, the motors by hand."""
    n = arm.n
    data = model.createData()
    for i, (_, iv, _) in enumerate(layout):
        joint = model.joints[[k for k in range(1, model.njoints) if model.joints[k].idx_v == iv][0]].id
        inertia = base_inertias[joint]
        model.inertias[joint] = pin.Inertia(inertia.mass * scale["mass"][i], inertia.lever * scale["com"][i],
                                            inertia.inertia * scale["inertia"][i])
    q, dq, q_m, dq_m = x[:n], x[n:2 * n], x[2 * n:3 * n], x[3 * n:]
    cfg, v = pin.neutral(model), np.zeros(model.nv)
    for i, (iq, iv, circle) in enumerate(layout):
        if circle:
            cfg[iq], cfg[iq + 1] = np.cos(q[i]), np.sin(q[i])
        else:
            cfg[iq] = q[i]
        v[iv] = dq[i]
    K = np.asarray(arm.stiffness) * scale["stiffness"]
    J = np.asarray(arm.motor_inertia) * scale["motor_inertia"]
    spring = K * (q_m - q)
    tau = np.zeros(model.nv)
    index = [iv for _, iv, _ in layout]
    tau[index] = spring
    ddq = pin.aba(model, data, cfg, v, tau)[index]
    viscous, coulomb = friction
    ddq_m = (u - spring - viscous * dq_m - coulomb * np.tanh(dq_m / arm.coulomb_smoothing)) / J
    return np.concatenate([dq, ddq, dq_m, ddq_m])


def check_sampled_plants(cfg, count: int, states: int, seed: int) -> float:
    arm, n = cfg.arm, cfg.arm.n
    uncertainty = _uncertainty(n)
    plants = sample_plants(uncertainty, count, seed)
    assert plants.theta.shape == (count, theta_size(n))
    scales = plants.theta[:, :len(UNCERTAIN) * n].reshape(count, len(UNCERTAIN), n)
    for j, key in enumerate(UNCERTAIN):  # drawn within the bounds, and not the nominal arm
        bound = np.asarray(getattr(uncertainty, key))
        assert np.all(np.abs(scales[:, j, :] - 1.0) <= bound + 1e-15)
        assert np.all(np.abs(scales[:, j, :] - 1.0) > 1e-6)
    plant = plant_function(arm, unknown_friction=True)
    model, _, layout = ref._pinocchio_model(arm.urdf_path, arm.chain.tip, tuple(j.name for j in arm.chain.joints),
                                            tuple(arm.gravity_vector))
    base = [pin.Inertia(I.mass, I.lever.copy(), I.inertia.copy()) for I in model.inertias]
    rng = np.random.default_rng(seed)
    worst = 0.0
    for row, theta in enumerate(plants.theta):
        scale = {key: scales[row, j] for j, key in enumerate(UNCERTAIN)}
        extra = theta[len(UNCERTAIN) * n:].reshape(len(UNKNOWN), n)
        for _ in range(states):
            q = rng.uniform(-np.pi, np.pi, n)
            x = np.concatenate([q, rng.uniform(-3, 3, n), q + rng.normal(0, 0.01, n), rng.uniform(-3, 3, n)])
            u = rng.uniform(-20, 20, n)
            got = np.array(plant(x, u, theta)).ravel()
            want = _pinocchio_derivative(arm, model, layout, base, scale, x, u, extra)
            worst = max(worst, rel(got, want))
    assert worst <= TOL, worst
    return worst


def test_sampled_plants_of_a_spatial_urdf_arm_match_pinocchio():
    check_sampled_plants(schema.load(URDF / "spatial3.toml"), count=5, states=20, seed=3)


def test_sampled_plants_of_the_panda_match_pinocchio(tmp_path):
    from test_spatial import panda_config_or_skip

    config = panda_config_or_skip(tmp_path)
    check_sampled_plants(schema.load(config), count=3, states=5, seed=11)


def test_monte_carlo_sweep_of_a_urdf_arm(tmp_path):
    """``sweep --monte-carlo`` draws the perturbed plants of a URDF arm and runs them through the loop."""
    out = tmp_path / "mc.csv"
    run = subprocess.run([sys.executable, "-m", "fjm_codegen", "sweep", "--config", str(URDF / "spatial3.toml"),
                          "--task", "angle", "--k", "5", "--c1", "-20", "--horizon", "0.5", "--rate", "10000",
                          "--monte-carlo", "4", "--uncertainty", "0.2", "--out", str(out), "--quiet"],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    import csv

    (row,) = list(csv.DictReader(out.open()))
    nominal, p95, worst = float(row["error"]), float(row["error_p95"]), float(row["error_max"])
    assert float(row["diverged_fraction"]) == 0.0
    # the perturbed plants differ from the nominal one, and the p95 lies within the ensemble
    assert worst != pytest.approx(nominal, rel=1e-6)
    assert p95 <= worst
