"""The robust ``mcu`` controller on a small perturbed ensemble, through the compiled stateful C.

The controller ``tune --task ellipse --loop mcu --monte-carlo 20 --uncertainty 0.1`` keeps (docs/robustness.md),
its gains and estimator written here: random walks at a low bandwidth, the motors' Coulomb friction and the
links' inertial parameters fitted online, a 0.3-step dead zone on the residuals. Eight plants of the paper
preset's ``[uncertainty]`` (every m, c, I, J, K within +/-10 %, unknown motor friction, 1e-5 rad of encoder
noise), the plant samples 1000..1007 of the robustness page, which the tuner never saw. Each runs 10 s from
rest with the generated controller (gains compiled in) on the loop engine, the plant perturbed by the engine.

Bounds stated here are the ``mcu`` row's goals: on every plant the verdict is ``ok`` and no controller call
returns an error status; the steady error (max over 5-10 s) at most :data:`WORST`, its p95 at most :data:`P95`;
the peak torque at most :data:`PEAK`; the nominal plant within :data:`NOMINAL`; the true delay 0, 2 and jittering
1-2 ``ok``, within :data:`DELAY_ERROR` and without error status. The same gains without the inertial fit
break the p95 goal, and with the link-ramp disturbance model they break the nominal-plant one.
"""

from __future__ import annotations

import numpy as np
import pytest

from fjm_codegen.model.plant import sample_plants
from fjm_codegen.sim.loop import COASTING
from fjm_codegen.sim.simulate import simulate
from mcu_presets import mcu_config

PLANTS, FIRST, HORIZON = 8, 1000, 10.0
P95, WORST, PEAK, NOMINAL, DELAY_ERROR = 5e-5, 1e-4, 150.0, 3e-6, 1e-4

#: The robust mcu controller: gains (slow k, C1; fast k, C1), the corrected fast law, and its [loop.mcu] keys.
GAINS = (134.1428527, -534.1519611, 11.12086502, -7.299484107)
LOOP = """disturbance_bandwidth = 2.5
process_noise = 4.481
motor_disturbance_scale = 30.0
disturbance_model = "constant"
friction = "adapted"
estimator_pose = [0.2587, 2.637]
measurement_deadzone = 0.3"""
FIT = '\ninertial = "adapted"'


def _bad(run) -> int:
    return int(np.sum((run.status != 0) & (run.status != COASTING)))


def _ensemble(cfg) -> dict:
    plants = sample_plants(cfg.uncertainty, PLANTS, FIRST)
    out = {"error": [], "peak": [], "verdict": [], "bad": []}
    for theta, seed in zip(plants.theta, plants.seeds):
        run = simulate(cfg, "ellipse", loop="mcu", horizon=HORIZON, theta=tuple(theta.tolist()),
                       encoder_noise=plants.encoder_noise, noise_seed=int(seed))
        out["error"].append(run.metrics["error_steady"])
        out["peak"].append(float(np.max(np.abs(run.u))))
        out["verdict"].append(run.verdict)
        out["bad"].append(_bad(run))
    out["error"] = np.array(out["error"])
    return out


@pytest.fixture(scope="module")
def configs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mcu")
    return {"robust": mcu_config(tmp, "robust", GAINS, LOOP + FIT, "corrected"),
            "no fit": mcu_config(tmp, "nofit", GAINS, LOOP, "corrected"),
            "ramps": mcu_config(tmp, "ramps", GAINS, LOOP.replace('"constant"', '"link_ramp"') + FIT, "corrected")}


@pytest.fixture(scope="module")
def robust(configs):
    return _ensemble(configs["robust"])


def test_the_robust_mcu_controller_meets_the_row_on_every_plant(robust):
    err = robust["error"]
    assert all(v == "ok" for v in robust["verdict"]) and not any(robust["bad"]), robust
    assert np.all(np.isfinite(err)) and np.max(err) <= WORST, err
    assert np.percentile(err, 95) <= P95, err
    assert max(robust["peak"]) <= PEAK, robust["peak"]
    assert np.min(err) > 1e-6  # the errors are of the size the goals speak of: the bounds are not vacuous


def test_on_the_nominal_plant_and_at_every_delay(configs):
    cfg = configs["robust"]
    nominal = simulate(cfg, "ellipse", loop="mcu", horizon=HORIZON)
    assert nominal.verdict == "ok" and _bad(nominal) == 0
    assert nominal.metrics["error_steady"] <= NOMINAL, nominal.metrics["error_steady"]
    for name, changes in (("0", dict(plant_delay=0)), ("2", dict(plant_delay=2)),
                          ("jitter 1-2", dict(plant_delay=1, delay_jitter=True))):
        run = simulate(cfg, "ellipse", loop="mcu", horizon=HORIZON, **changes)
        assert run.verdict == "ok" and _bad(run) == 0 and run.metrics["error_steady"] <= DELAY_ERROR, \
            (name, run.verdict, run.metrics["error_steady"])


def test_without_the_inertial_fit_the_ensemble_is_worse(configs, robust):
    """The same gains and estimator without ``inertial = "adapted"``: the links' wrong masses and inertias go
    to the random walk, which follows them with a lag at this bandwidth."""
    plain = _ensemble(configs["no fit"])
    assert np.percentile(plain["error"], 95) > 1.5 * np.percentile(robust["error"], 95), \
        (plain["error"], robust["error"])


def test_with_link_ramps_the_nominal_plant_breaks_its_goal(configs):
    """The same controller with ``disturbance_model = "link_ramp"``: the ramp's rate state passes more of the
    17-bit link encoder's steps to the torque, and the nominal plant leaves its goal (why the tuner's last stage
    tries each disturbance model)."""
    run = simulate(configs["ramps"], "ellipse", loop="mcu", horizon=HORIZON)
    assert run.metrics["error_steady"] > 1.5 * NOMINAL, run.metrics["error_steady"]
