"""The estimator's design pose (``[loop.NAME] estimator_pose``) and the ramp disturbance model.

The stateful controller's Kalman gain is fixed: designed on one linearisation. The ellipse runs with the
elbow bent by 2.1 to 2.6 rad, far from the hanging pose; a gain designed there estimates the state and the
disturbances faster along the path. Checked against an independent finite-difference linearisation, and
through the compiled stateful C in the loop on a few sampled plants. Bad values of both keys exit 2 with
one line naming the field (docs/bad_input.md lists them).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from fjm_codegen.cli import main as cli
from fjm_codegen.config.schema import load, preset_path
from fjm_codegen.design.closed_loop import METRICS
from fjm_codegen.design.sweep import evaluate_points
from fjm_codegen.law.estimator import design, error_radius, step_function
from fjm_codegen.model.plant import nominal_theta, sample_plants
from fjm_codegen.sim.scenario import Scenario
from fjm_codegen.sim.simulate import simulate

ROOT = Path(__file__).resolve().parent.parent
PAPER = preset_path("paper").read_text()

#: gains of the ellipse in fci tuned on an ensemble without the delay cases (corrected fast law)
GAINS = dict(k=61.2146, C1=-58.6905, k_fast=5.38694, C1_fast=-4.61604)
#: a pose of the ellipse's path (link angles, rad)
PATH_POSE = (0.259, 2.637)


def with_loop(body: str) -> str:
    return PAPER + f"\n[loop.x]\nrate = 1000.0\n{body}\n"


BAD = [
    ("loop_estimator_pose_short", with_loop("estimator_pose = [0.5]"),
     "loop.x.estimator_pose: must be a list of 2 finite link angles (rad), got [0.5]"),
    ("loop_estimator_pose_text", with_loop('estimator_pose = ["a", 1.0]'),
     "loop.x.estimator_pose: must be a list of 2 finite link angles (rad), got ['a', 1.0]"),
    ("loop_estimator_pose_nan", with_loop("estimator_pose = [nan, 2.0]"),
     "loop.x.estimator_pose: must be a list of 2 finite link angles (rad), got [nan, 2.0]"),
    ("loop_estimator_pose_number", with_loop("estimator_pose = 2.3"),
     "loop.x.estimator_pose: must be a list of 2 finite link angles (rad), got 2.3"),
    ("loop_estimator_pose_bool", with_loop("estimator_pose = [true, 2.0]"),
     "loop.x.estimator_pose: must be a list of 2 finite link angles (rad), got [True, 2.0]"),
    ("loop_disturbance_model_unknown", with_loop('disturbance_model = "parabola"'),
     "loop.x.disturbance_model: must be \"constant\", \"ramp\" or \"link_ramp\", got 'parabola'"),
    ("loop_disturbance_model_number", with_loop("disturbance_model = 2"),
     "loop.x.disturbance_model: must be \"constant\", \"ramp\" or \"link_ramp\", got 2"),
]


@pytest.mark.parametrize("case, text, fragment", BAD, ids=[c[0] for c in BAD])
def test_bad_values_exit_2_with_one_line(case, text, fragment, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text, encoding="utf-8")
    capsys.readouterr()
    code = cli.main(["simulate", "--config", str(cfg), "--task", "ellipse", "--loop", "x", "--horizon", "0.01",
                     "--out", "run.csv"])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1, lines
    assert lines[0] == f"fjm-codegen: error: {fragment}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


def test_docs_list_every_case():
    doc = (ROOT / "docs" / "bad_input.md").read_text()
    for case, _, text in BAD:
        row = next((line for line in doc.splitlines() if line.startswith(f"| `{case}` |")), None)
        assert row is not None, case
        assert text in row, (case, row)


def _paper_fci(**changes):
    cfg = load(None)
    return cfg, dataclasses.replace(cfg.loop("fci"), **changes)


def _fd_jacobian(phi, x0, n, h=1e-6):
    """Central differences of ``phi(x, 0)`` in ``x`` (the independent linearisation)."""
    cols = []
    for i in range(len(x0)):
        e = np.zeros(len(x0))
        e[i] = h
        cols.append((np.array(phi(x0 + e, np.zeros(n))).ravel() - np.array(phi(x0 - e, np.zeros(n))).ravel()) / (2 * h))
    return np.array(cols).T


def test_a_gain_designed_on_the_path_is_faster_along_it():
    """Spectral radius of (I - L C) A along the ellipse's path, A by finite differences: the design at a pose
    of the path beats the hanging one at every pose of the path, and is still stable hanging."""
    cfg, loop = _paper_fci(disturbance_bandwidth=30.0)
    n = cfg.arm.n
    rest = design(cfg.arm, loop)
    bent = design(cfg.arm, dataclasses.replace(loop, estimator_pose=PATH_POSE))
    path = [(0.0, 2.09), (1.0, 2.3), (2.5, 2.64), (-2.0, 2.2)]

    def radius(est, pose):
        phi = est.predictor(cfg.arm)
        x0 = np.zeros(est.nxe)
        x0[:n], x0[2 * n:3 * n] = pose, pose
        A = _fd_jacobian(phi, x0, n)
        C = np.zeros((est.ny, est.nxe))
        C[np.arange(est.ny), est.measured] = 1.0
        return float(np.max(np.abs(np.linalg.eigvals((np.eye(est.nxe) - est.gain @ C) @ A))))

    r_rest = np.array([radius(rest, p) for p in path])
    r_bent = np.array([radius(bent, p) for p in path])
    assert np.all(r_bent < r_rest - 0.05), (r_rest, r_bent)  # e.g. 0.97 -> 0.80
    assert radius(bent, (0.0, 0.0)) < 1.0
    # error_radius (CasADi's Jacobian) agrees with the finite differences
    np.testing.assert_allclose(error_radius(bent, cfg.arm, path), r_bent, atol=2e-4)  # h = 1e-6 differences


def test_ramp_model_carries_the_rates_of_the_disturbances():
    """With disturbance_model = "ramp" the estimate is 8n long and one period moves each disturbance by its
    rate times the period, exactly (the rate is constant over the period; RK4 integrates it exactly)."""
    cfg, loop = _paper_fci(disturbance_model="ramp")
    n = cfg.arm.n
    est = design(cfg.arm, loop)
    assert est.nxe == 8 * n and est.disturbance_rate
    phi = step_function(cfg.arm, 1e-3, 1, disturbance=True, disturbance_rate=True)
    x = np.zeros(8 * n)
    x[4 * n:6 * n] = [1.0, -2.0, 0.5, 3.0]
    x[6 * n:] = [10.0, 20.0, -30.0, 40.0]
    out = np.array(phi(x, np.zeros(n))).ravel()
    np.testing.assert_allclose(out[4 * n:6 * n], x[4 * n:6 * n] + 1e-3 * x[6 * n:], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(out[6 * n:], x[6 * n:])


def test_link_ramp_model_carries_the_link_sides_rates_only():
    """With disturbance_model = "link_ramp" the estimate is 7n long: one period moves each link-side disturbance
    by its rate times the period, exactly, and holds the motor-side ones; the Kalman gain drives the link side
    through its rates, the motor side directly, with the intensity the "constant" model gives it at the same
    bandwidth times motor_disturbance_scale (so the motor side follows a step as fast as on that model)."""
    cfg, loop = _paper_fci(disturbance_model="link_ramp", disturbance_bandwidth=10.0)
    n = cfg.arm.n
    est = design(cfg.arm, loop)
    assert est.nxe == 7 * n and est.disturbance_rate and est.rate_sides == 1
    phi = step_function(cfg.arm, 1e-3, 1, disturbance=True, disturbance_rate=True, rate_sides=1)
    x = np.zeros(7 * n)
    x[4 * n:6 * n] = [1.0, -2.0, 0.5, 3.0]
    x[6 * n:] = [10.0, 20.0]
    out = np.array(phi(x, np.zeros(n))).ravel()
    np.testing.assert_allclose(out[4 * n:5 * n], x[4 * n:5 * n] + 1e-3 * x[6 * n:], rtol=0, atol=1e-12)
    np.testing.assert_allclose(out[5 * n:6 * n], x[5 * n:6 * n], rtol=0, atol=1e-12)  # the motor side held
    np.testing.assert_array_equal(out[6 * n:], x[6 * n:])
    assert np.max(np.abs(est.poles)) < 1.0
    # both sides follow a step (finite time constants), the link side at the configured bandwidth
    link, motor = est.side_time_constants
    assert 0 < link <= 1.05 / (2 * np.pi * 10.0) and 0 < motor < np.inf, est.side_time_constants
    constant = design(cfg.arm, dataclasses.replace(loop, disturbance_model="constant"))
    assert motor == pytest.approx(constant.side_time_constants[1], abs=1.5e-3)  # within a sample or so
    # a larger motor-side scale follows the motor side faster and leaves the link side as it is
    faster = design(cfg.arm, dataclasses.replace(loop, motor_disturbance_scale=30.0))
    assert faster.side_time_constants[1] < motor and faster.side_time_constants[0] == pytest.approx(link, abs=1e-3)


def _ensemble(path: Path, plants: int):
    """Steady errors (m) of the compiled stateful controller in fci: nominal plant, then sampled plants."""
    cfg = load(path)
    sc = Scenario.of(cfg, "ellipse", loop="fci", horizon=10.0)
    g = np.array([GAINS["k"], GAINS["C1"], GAINS["k_fast"], GAINS["C1_fast"]])
    n = cfg.arm.n
    nominal, _ = evaluate_points(sc, g[None, :], nominal_theta(n)[None, :], workers=2, progress=False)
    P = sample_plants(cfg.uncertainty, plants, 1000)
    m, div = evaluate_points(sc, np.tile(g, (plants, 1)), P.theta, workers=2, progress=False, seeds=P.seeds,
                             encoder_noise=P.encoder_noise)
    assert not div.any()
    i = METRICS.index("error_steady")
    return float(nominal[0, i]), m[:, i]


def _config(tmp_path: Path, pose) -> Path:
    text = PAPER.replace('y_d  = "-0.6*cos(t)"\n', 'y_d  = "-0.6*cos(t)"\nfast_law = "corrected"\n', 1)
    extra = "disturbance_bandwidth = 31.75\n" + (f"estimator_pose = [{pose[0]}, {pose[1]}]\n" if pose else "")
    text = text.replace('velocity = "estimated"\n\n[loop.mcu]', f'velocity = "estimated"\n{extra}\n[loop.mcu]', 1)
    assert "fast_law" in text and "disturbance_bandwidth" in text
    path = tmp_path / ("bent.toml" if pose else "rest.toml")
    path.write_text(text, encoding="utf-8")
    return path


def test_compiled_controller_designed_on_the_path_tracks_the_ensemble_better(tmp_path):
    """The compiled stateful C through the fci loop on the nominal plant and 4 sampled plants (unknown
    friction, 1e-5 rad noise): designed on the path, the worst steady error falls below 3e-5 m (hanging: about
    4e-5) and the nominal one stays within 3e-6 m."""
    nominal_rest, rest = _ensemble(_config(tmp_path, None), 4)
    nominal_bent, bent = _ensemble(_config(tmp_path, PATH_POSE), 4)
    assert nominal_bent <= 3e-6, nominal_bent
    assert bent.max() < 3e-5, bent
    assert bent.max() < 0.8 * rest.max(), (rest, bent)


def test_ramp_model_compiled_through_the_loop(tmp_path, capsys):
    """generate --loop fci with disturbance_model = "ramp" states it in the header (8n estimate), and the
    compiled stateful C tracks the ellipse through the fci loop on a sampled plant; hanging, its fixed gain is
    unstable on the path and the run is lost."""
    text = PAPER.replace('velocity = "estimated"\n\n[loop.mcu]',
                         'velocity = "estimated"\ndisturbance_model = "ramp"\ndisturbance_bandwidth = 5.0\n'
                         'estimator_pose = [0.259, 2.637]\n\n[loop.mcu]', 1)
    assert 'disturbance_model = "ramp"' in text
    cfg = tmp_path / "ramp.toml"
    cfg.write_text(text, encoding="utf-8")
    assert cli.main(["generate", "--config", str(cfg), "--task", "ellipse", "--loop", "fci",
                     "--out", str(tmp_path / "gen")]) == 0
    header = (tmp_path / "gen" / "ellipse" / "fjm_ellipse.h").read_text()
    assert "#define FJM_ELLIPSE_DISTURBANCE_RATE 1" in header
    assert "x[16]" in header and "[0.259, 2.637] rad ([loop] estimator_pose)" in header
    cfg_obj = load(cfg)
    g = np.array([GAINS["k"], GAINS["C1"], GAINS["k_fast"], GAINS["C1_fast"]])
    i = METRICS.index("error_steady")
    P = sample_plants(cfg_obj.uncertainty, 1, 1000)
    import dataclasses as dc

    corrected = dc.replace(cfg_obj, tasks={**cfg_obj.tasks, "ellipse": dc.replace(cfg_obj.task("ellipse"),
                                                                                  fast_law="corrected")})
    sc = Scenario.of(corrected, "ellipse", loop="fci", horizon=10.0)
    m, div = evaluate_points(sc, g[None, :], P.theta, workers=1, progress=False, seeds=P.seeds,
                             encoder_noise=P.encoder_noise)
    assert not div[0] and m[0, i] < 5e-5, m[0, i]  # 2.7e-5 m p95 over 20 such plants
    hanging = dc.replace(corrected, loops={**corrected.loops, "fci": dc.replace(corrected.loop("fci"),
                                                                                 estimator_pose=None)})
    m, div = evaluate_points(Scenario.of(hanging, "ellipse", loop="fci", horizon=10.0), g[None, :], P.theta,
                             workers=1, progress=False, seeds=P.seeds, encoder_noise=P.encoder_noise)
    assert div[0] or m[0, i] > 0.1, m[0, i]


def test_the_robust_tuner_takes_its_pose_from_the_task_path_and_writes_it(tmp_path):
    """task_pose: a pose of the ellipse's path (elbow within the 2.09-2.64 rad it runs through, angles within a
    turn); the written config names it and loads with it."""
    from fjm_codegen.design.robust import (EstimatorSetting, RobustEvaluation, RobustResult, robust_config_text,
                                           task_pose)

    cfg = load(None)
    sc = Scenario.of(cfg, "ellipse", loop="fci", horizon=10.0)
    pose = task_pose(sc, sc.loop.model, [5.0, -20.0, 10.0, -100.0])
    assert pose is not None and 2.08 <= pose[1] <= 2.65 and all(abs(v) <= np.pi for v in pose), pose
    e = RobustEvaluation(61.2, -58.7, 5.39, -4.62, EstimatorSetting(31.75, 1.0), 1e-5, 1e-5, 1e-5, 1e-5, 100.0,
                         0.0, True, fast_law="corrected")
    result = RobustResult(task="ellipse", loop="fci", best=e, configured=e, nominal={"error_steady": 1e-6},
                          plants=1, percentile=95.0, horizon=10.0, uncertainty="u", seed=0, fast_law="corrected",
                          estimator_pose=pose, pose_chosen=True)
    out = tmp_path / "robust.toml"
    out.write_text(robust_config_text(preset_path("paper"), result), encoding="utf-8")
    loaded = load(out).loop("fci")
    assert loaded.estimator_pose == pytest.approx(pose) and loaded.disturbance_bandwidth == 31.75


def _robust_fci(**loop_changes):
    """The delay-tolerant random-walk robust fci controller of docs/robustness.md (``--disturbance-models
    constant``: gains, start-up shaping, estimator pose, process noise) with ``loop_changes`` made to its loop."""
    from fjm_codegen.config.schema import Gains
    from fjm_codegen.design.robust_options import StartShaping

    cfg = load(None)
    task = dataclasses.replace(cfg.task("ellipse"), fast_law="corrected", slow=Gains(47.24370448, -325.340056),
                               fast=Gains(1.338884703, -1.205278503))
    cfg = dataclasses.replace(cfg, tasks={**cfg.tasks, "ellipse": task})
    cfg = StartShaping.of(task, cfg.pinv).apply(cfg, "ellipse")
    loop = dataclasses.replace(cfg.loop("fci"), disturbance_bandwidth=20.59, process_noise=30.0,
                               motor_disturbance_scale=10.0, estimator_pose=(0.2587, 2.637))
    loop = dataclasses.replace(loop, **loop_changes)
    return dataclasses.replace(cfg, loops={**cfg.loops, "fci": loop})


def test_link_ramp_follows_an_untold_payload_within_the_goal(tmp_path):
    """An untold 2 kg point payload picked up at the tip at 5 s, the error over 8-10 s (the issue's goal: 2e-5 m in
    fci): the robust controller's random walks leave 3.1e-5 m; the link side as ramps (bandwidth 10 Hz, the motor
    side 100x) 7.2e-6 m, with every delay case still ok. The header states the model and the 7n estimate."""
    from fjm_codegen.codegen.emit import emit_all

    runs = {}
    for label, changes in (("constant", {}), ("link_ramp", dict(disturbance_model="link_ramp",
                                                                  disturbance_bandwidth=10.0,
                                                                  motor_disturbance_scale=100.0))):
        cfg = _robust_fci(**changes)
        pay = simulate(cfg, "ellipse", loop=cfg.loop("fci"), horizon=10.0, payload=(2.0, 0.6, 0.0), payload_at=5.0,
                       payload_told=False)
        late = pay.error[pay.t >= 8.0].max()
        delays = [simulate(cfg, "ellipse", loop=cfg.loop("fci"), horizon=10.0, plant_delay=d, delay_jitter=j)
                  for d, j in ((0, False), (2, False), (1, True))]
        runs[label] = (late, delays, cfg)
    assert runs["constant"][0] > 2e-5, runs["constant"][0]
    late, delays, cfg = runs["link_ramp"]
    assert late <= 2e-5, late
    for run in delays:
        assert run.verdict == "ok" and run.metrics["error_steady"] <= 1e-4 and np.all(run.status == 0)
    [controller] = emit_all(cfg, tasks=["ellipse"], loop="fci")
    header = controller.files["ellipse/fjm_ellipse.h"]
    assert 'model "link_ramp"' in header and "x[14]" in header
    assert "#define FJM_ELLIPSE_DISTURBANCE_RATES 2" in header
