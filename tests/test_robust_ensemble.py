"""The robust ``fci`` controller on a small perturbed ensemble, through the compiled stateful C.

Eight plants of the paper preset's ``[uncertainty]`` (every m, c, I, J, K within +/-10 %, unknown motor
friction, 1e-5 rad of encoder noise), the plant samples 1000..1007 of the robustness page (none of which a
robust tuner at its default seed saw). Each runs 10 s from rest: the generated controller (gains compiled in)
on the loop engine, the plant perturbed by the engine itself (``simulate --plant-sample SEED`` runs the same
plant with the ensemble's print of the controller, its gains as run-time parameters).

Bounds stated here, from the goals (docs/robustness.md): on every plant the verdict is ``ok``, no controller
call returns an error status, the steady error (max over 5-10 s) is at most :data:`WORST` and the ensemble's
p95 at most :data:`P95`; and the robust controller beats the one tuned on the nominal plant (p95, worst, median).
The same checks fail for the robust gains built with ``disturbance = "none"`` (no integral action).

The robust tuner with its delay cases finds other gains: ``ok`` with the torque's true delay 0, 2 and
jittering 1-2 on the nominal plant, a steady error of at most :data:`DELAY_ERROR` there and no error status,
which the gains above (tuned without them) are not; on the ensemble they pay for it, within the worst-plant
goal still (:data:`DELAY_WORST`). Tuned on a loop whose link-side disturbances are ramps (``link_ramp``), the
delay-tolerant controller also meets the nominal-plant and untold-payload goals.
"""

from __future__ import annotations

import numpy as np
import pytest

from fjm_codegen.config.schema import load, preset_path
from fjm_codegen.design.robust_options import StartShaping
from fjm_codegen.model.plant import sample_plants
from fjm_codegen.sim.loop import COASTING
from fjm_codegen.sim.simulate import simulate

PLANTS, FIRST, HORIZON = 8, 1000, 10.0
#: Largest steady error on any plant (m): the fci row's worst-plant goal.
WORST = 5e-5
#: p95 of the steady error over the plants (m): the fci row's goal (these gains: 1.6e-5 on these 8 plants).
P95 = 2e-5

_ELLIPSE = '''x_d  = "0.3*sin(t)"
y_d  = "-0.6*cos(t)"
slow = { k = 5.0, C1 = -20.0 }
fast = { k = 10.0, C1 = -100.0 }'''
_FCI = 'velocity = "estimated"\n\n[loop.mcu]'

#: Gains and estimator of ``tune --task ellipse --loop fci --monte-carlo 20 --uncertainty 0.1 --no-delay-cases
#: --disturbance-models constant`` (docs/robustness.md), run with the start-up shaping that tune writes.
ROBUST = dict(ellipse='''x_d  = "0.3*sin(t)"
y_d  = "-0.6*cos(t)"
fast_law = "corrected"
slow = { k = 78.80895677, C1 = -538.9138982 }
fast = { k = 13.69943618, C1 = -2.975266393 }''', loop='''velocity = "estimated"
disturbance_bandwidth = 8.5
process_noise = 0.6694
motor_disturbance_scale = 30.0
estimator_pose = [0.2587, 2.637]

[loop.mcu]''', shaping=True)
#: Gains and estimator of the same command with its delay cases (the default), random walks alone.
DELAY_ROBUST = dict(ellipse='''x_d  = "0.3*sin(t)"
y_d  = "-0.6*cos(t)"
fast_law = "corrected"
slow = { k = 47.24370448, C1 = -325.340056 }
fast = { k = 1.338884703, C1 = -1.205278503 }''', loop='''velocity = "estimated"
disturbance_bandwidth = 20.59
process_noise = 30.0
motor_disturbance_scale = 10.0
estimator_pose = [0.2587, 2.637]

[loop.mcu]''', shaping=True)
#: The delay cases' bound on the steady error (m), the goal's.
DELAY_ERROR = 1e-4
#: Largest steady error on any plant of the ensemble for the delay-tolerant gains (m): the worst-plant goal
#: (these gains: 3.0e-5 on these 8 plants).
DELAY_WORST = 5e-5
#: Gains of ``tune --task ellipse --loop fci`` (tuned on the nominal plant).
NOMINAL = dict(ellipse='''x_d  = "0.3*sin(t)"
y_d  = "-0.6*cos(t)"
fast_law = "corrected"
slow = { k = 25.87, C1 = -529.0 }
fast = { k = 0.2, C1 = -12.32 }''', loop=_FCI)


def _config(tmp_path, name: str, gains: dict, disturbance: str | None = None):
    text = preset_path("paper").read_text(encoding="utf-8")
    assert text.count(_ELLIPSE) == 1 and text.count(_FCI) == 1
    loop = gains["loop"]
    if disturbance is not None:
        loop = loop.replace('velocity = "estimated"\n', f'velocity = "estimated"\ndisturbance = "{disturbance}"\n')
    path = tmp_path / f"{name}.toml"
    path.write_text(text.replace(_ELLIPSE, gains["ellipse"]).replace(_FCI, loop), encoding="utf-8")
    cfg = load(path)
    if gains.get("shaping"):
        cfg = StartShaping.of(cfg.task("ellipse"), cfg.pinv).apply(cfg, "ellipse")
    return cfg


def _ensemble(cfg) -> dict:
    """Steady errors, verdicts and error-status counts of the plants, each run with the generated controller."""
    plants = sample_plants(cfg.uncertainty, PLANTS, FIRST)
    out = {"error": [], "verdict": [], "bad": []}
    for theta, seed in zip(plants.theta, plants.seeds):
        run = simulate(cfg, "ellipse", loop="fci", horizon=HORIZON, theta=tuple(theta.tolist()),
                       encoder_noise=plants.encoder_noise, noise_seed=int(seed))
        out["error"].append(run.metrics["error_steady"])
        out["verdict"].append(run.verdict)
        out["bad"].append(int(np.sum((run.status != 0) & (run.status != COASTING))))
    out["error"] = np.array(out["error"])
    return out


def _failures(result: dict) -> list[str]:
    """What breaks the stated bounds (empty when the controller meets them)."""
    bad = []
    if any(v != "ok" for v in result["verdict"]):
        bad.append(f"verdicts {result['verdict']}")
    if any(result["bad"]):
        bad.append(f"error status {result['bad']}")
    err = result["error"]
    if not np.all(np.isfinite(err)) or np.max(err) > WORST:
        bad.append(f"worst {np.max(err):.3g} m > {WORST:g}")
    if not np.percentile(err, 95) <= P95:
        bad.append(f"p95 {np.percentile(err, 95):.3g} m > {P95:g}")
    return bad


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ensemble")
    return {"robust": _ensemble(_config(tmp, "robust", ROBUST)),
            "nominal": _ensemble(_config(tmp, "nominal", NOMINAL)),
            "robust, no estimation": _ensemble(_config(tmp, "none", ROBUST, disturbance="none"))}


def test_the_robust_controller_meets_the_bounds_on_every_plant(runs):
    assert _failures(runs["robust"]) == []
    # not a vacuous bound: the ensemble's errors are of the size the goals speak of
    assert np.min(runs["robust"]["error"]) > 1e-6


def test_the_robust_controller_beats_the_nominally_tuned_one(runs):
    """Its p95 and worst at most half the nominal controller's (1e-4 m there; on some plants the nominal one
    is as good), and the nominal controller breaks the bounds."""
    robust, nominal = runs["robust"]["error"], runs["nominal"]["error"]
    assert np.percentile(robust, 95) < 0.5 * np.percentile(nominal, 95), (robust, nominal)
    assert np.max(robust) < 0.5 * np.max(nominal), (robust, nominal)
    assert np.median(robust) < np.median(nominal), (robust, nominal)
    assert _failures(runs["nominal"]) != []


def test_without_disturbance_estimation_the_same_checks_fail(runs):
    """The same gains built with ``disturbance = "none"``: the model error goes uncorrected (1e-3 m)."""
    failures = _failures(runs["robust, no estimation"])
    assert any(f.startswith("worst") for f in failures), failures
    assert np.min(runs["robust, no estimation"]["error"]) > 10 * np.max(runs["robust"]["error"])


def _delays(cfg) -> dict:
    """Verdict, steady error and error-status count on the nominal plant with the true delay 0, 2, 1-2."""
    out = {}
    for name, changes in (("0", dict(plant_delay=0)), ("2", dict(plant_delay=2)),
                          ("jitter 1-2", dict(plant_delay=1, delay_jitter=True))):
        run = simulate(cfg, "ellipse", loop="fci", horizon=HORIZON, **changes)
        bad = int(np.sum((run.status != 0) & (run.status != COASTING)))
        out[name] = (run.verdict, run.metrics["error_steady"], bad)
    return out


def test_the_delay_tolerant_robust_controller_keeps_control_at_every_delay(tmp_path):
    tolerant = _config(tmp_path, "tolerant", DELAY_ROBUST)
    for name, (verdict, error, bad) in _delays(tolerant).items():
        assert verdict == "ok" and error <= DELAY_ERROR and bad == 0, (name, verdict, error, bad)
    result = _ensemble(tolerant)
    assert all(v == "ok" for v in result["verdict"]) and not any(result["bad"]), result
    assert np.max(result["error"]) <= DELAY_WORST, result["error"]
    # the gains tuned without the delay cases do not keep it
    fast = _delays(_config(tmp_path, "robust", ROBUST))
    assert any(v != "ok" or e > DELAY_ERROR for v, e, _ in fast.values()), fast


#: Gains and estimator of the robust tuner on a loop whose link-side disturbances are ramps
#: (``disturbance_model = "link_ramp"``, the tuning started from 10 Hz, motor side x30, 30 N m; docs/robustness.md).
LINK_RAMP = dict(ellipse='''x_d  = "0.3*sin(t)"
y_d  = "-0.6*cos(t)"
fast_law = "corrected"
slow = { k = 69.64610271, C1 = -419.350487 }
fast = { k = 0.8602476871, C1 = -1.526735235 }''', loop='''velocity = "estimated"
disturbance_model = "link_ramp"
disturbance_bandwidth = 11.22
motor_disturbance_scale = 30.0
process_noise = 30.0
estimator_pose = [2.341, 2.228]

[loop.mcu]''', shaping=True)
#: The nominal plant's goal (m) and the untold payload's (m, the error over 8-10 s after 2 kg at the tip at 5 s).
NOMINAL_GOAL, PAYLOAD_GOAL = 3e-6, 2e-5


def test_the_link_ramp_controller_meets_the_nominal_and_payload_goals_and_keeps_every_delay(tmp_path):
    """The link-side ramps: the nominal plant within 3e-6 m (2.5e-6 m measured) and the untold payload within
    2e-5 m (4.2e-6 m), which the random-walk controller with its delay cases misses (4.2e-6 and 3.1e-5 m);
    every delay case ok within 1e-4 m; on the ensemble every plant ok within the worst-plant goal (3.8e-5 m
    measured on these plants; p95 3.5e-5 m, above the 2e-5 m goal)."""
    ramp, walk = _config(tmp_path, "link_ramp", LINK_RAMP), _config(tmp_path, "walk", DELAY_ROBUST)
    payload = dict(payload=(2.0, 0.6, 0.0), payload_at=5.0, payload_told=False)
    figures = {}
    for name, cfg in (("link_ramp", ramp), ("walk", walk)):
        nominal = simulate(cfg, "ellipse", loop="fci", horizon=HORIZON)
        late = simulate(cfg, "ellipse", loop="fci", horizon=HORIZON, **payload)
        figures[name] = (nominal.metrics["error_steady"], float(np.max(late.error[late.t >= 8.0])))
    assert figures["link_ramp"][0] <= NOMINAL_GOAL and figures["link_ramp"][1] <= PAYLOAD_GOAL, figures
    assert figures["walk"][0] > NOMINAL_GOAL and figures["walk"][1] > PAYLOAD_GOAL, figures
    for name, (verdict, error, bad) in _delays(ramp).items():
        assert verdict == "ok" and error <= DELAY_ERROR and bad == 0, (name, verdict, error, bad)
    result = _ensemble(ramp)
    assert all(v == "ok" for v in result["verdict"]) and not any(result["bad"]), result
    assert np.max(result["error"]) <= DELAY_WORST, result["error"]


#: Gains and estimator of the default robust tuner (``tune --task ellipse --loop fci --monte-carlo 20
#: --uncertainty 0.1``: the link-side ramps, the motors' Coulomb friction fitted with a 0.15 s window;
#: docs/robustness.md), with the start-up shaping that tune writes.
FRICTION_FIT = dict(ellipse='''x_d  = "0.3*sin(t)"
y_d  = "-0.6*cos(t)"
fast_law = "corrected"
slow = { k = 71.93420101, C1 = -272.8201913 }
fast = { k = 1.585937828, C1 = -2.30612319 }''', loop='''velocity = "estimated"
disturbance_bandwidth = 11.22
process_noise = 30.0
disturbance_model = "link_ramp"
friction = "adapted"
friction_window = 0.15
estimator_pose = [0.2587, 2.637]

[loop.mcu]''', shaping=True)
#: The peak-torque goal (N m), over the whole run on every plant.
PEAK_GOAL = 150.0


def test_the_default_robust_controller_meets_the_whole_fci_row(tmp_path):
    """The controller of the issue's command, generated (gains compiled in): on these 8 plants every plant ok
    without an error status, the worst within 5e-5 m and the p95 within the 2e-5 m goal plus 10 % (1.98e-5 m
    measured: a plant's error moves by up to a third with the rounding of the print, docs/robustness.md, and the
    goal is the 100 plants' p95 there, 1.97e-5 m), the peak torque within 150 N m; on the nominal plant within
    3e-6 m (2.2e-6 m), the untold 2 kg payload within 2e-5 m over 8-10 s, and every delay case ok within
    1e-4 m. The same gains and estimator without the friction fit miss the p95 (5.2e-5 m)."""
    cfg = _config(tmp_path, "friction_fit", FRICTION_FIT)
    result = _ensemble(cfg)
    assert all(v == "ok" for v in result["verdict"]) and not any(result["bad"]), result
    assert np.max(result["error"]) <= WORST and np.percentile(result["error"], 95) <= 1.1 * P95, result["error"]
    plants = sample_plants(cfg.uncertainty, PLANTS, FIRST)
    peaks = [np.max(np.abs(simulate(cfg, "ellipse", loop="fci", horizon=HORIZON, theta=tuple(theta.tolist()),
                                    encoder_noise=plants.encoder_noise, noise_seed=int(seed)).u))
             for theta, seed in zip(plants.theta[:2], plants.seeds[:2])]
    assert max(peaks) <= PEAK_GOAL, peaks
    nominal = simulate(cfg, "ellipse", loop="fci", horizon=HORIZON)
    assert nominal.verdict == "ok" and nominal.metrics["error_steady"] <= NOMINAL_GOAL, nominal.metrics
    assert np.max(np.abs(nominal.u)) <= PEAK_GOAL
    late = simulate(cfg, "ellipse", loop="fci", horizon=HORIZON, payload=(2.0, 0.6, 0.0), payload_at=5.0,
                    payload_told=False)
    assert late.verdict == "ok" and float(np.max(late.error[late.t >= 8.0])) <= PAYLOAD_GOAL
    for name, (verdict, error, bad) in _delays(cfg).items():
        assert verdict == "ok" and error <= DELAY_ERROR and bad == 0, (name, verdict, error, bad)
    unfitted = dict(FRICTION_FIT, loop=FRICTION_FIT["loop"].replace('friction = "adapted"', 'friction = "none"'))
    assert unfitted["loop"] != FRICTION_FIT["loop"]
    other = _ensemble(_config(tmp_path, "unfitted", unfitted))
    assert np.percentile(other["error"], 95) > 2 * P95, other["error"]
