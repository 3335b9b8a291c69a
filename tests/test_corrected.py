"""The corrected fast law: AD-derived slow-torque rate, checked against finite differences."""
import dataclasses

import numpy as np
import pytest

from fjm_codegen.codegen import emit
from fjm_codegen.codegen.harness import compile_emitted
from fjm_codegen.check.reference import ReferenceController, bias, mass_matrix
from fjm_codegen.check.verify import TOLERANCE_CORRECTED, verify_controller


def corrected(cfg, name):
    task = dataclasses.replace(cfg.task(name), fast_law="corrected")
    return dataclasses.replace(cfg, tasks={name: task})


@pytest.mark.parametrize("name", ["angle", "velocity", "ellipse"])
def test_generated_corrected_law_matches_reference(paper, name):
    cfg = corrected(paper, name)
    [controller] = emit.emit_all(cfg)
    assert "fast law: corrected" in controller.files[f"{name}/fjm_{name}.h"]
    result = verify_controller(cfg, name, compile_emitted(controller), samples=2000, seed=11)
    assert result.tolerance == TOLERANCE_CORRECTED
    assert result.unsaturated > 20
    assert result.passed, result.summary()


def test_correction_changes_the_torque_by_the_slow_torque_rate(paper, rng):
    """u_corrected - u_paper = -sqrt(mu) * P_f (C1 - k) * (-e_s') for the fast gains, J, K_mu = I."""
    name = "ellipse"
    cfg = corrected(paper, name)
    ref_paper = ReferenceController(paper.arm, paper.task(name), paper.pinv)
    ref_corr = ReferenceController(cfg.arm, cfg.task(name), cfg.pinv)
    fast = paper.task(name).fast
    J = np.diag(paper.arm.motor_inertia)
    for _ in range(20):
        q = rng.uniform(-1, 1, 2)
        q[1] = 0.5 + abs(q[1])
        dq = rng.normal(size=2)
        x = np.r_[q, dq, q + 1e-3 * rng.normal(size=2), dq]
        t = rng.uniform(0, 5)
        a, b = ref_paper.parts(t, x), ref_corr.parts(t, x)
        spring = np.asarray(paper.arm.stiffness) * (x[4:6] - q)
        ddq = np.linalg.solve(mass_matrix(paper.arm, q), spring - bias(paper.arm, q, dq))
        de_s = ref_corr.slow_torque_rate(t, q, dq, ddq)
        expected = J @ ((fast.C1 - fast.k) * (-0.01 * de_s))  # sqrt(mu) = 0.01
        np.testing.assert_allclose(b["u_raw"] - a["u_raw"], expected, rtol=1e-6, atol=1e-9)
        assert np.abs(expected).max() > 1e-3


@pytest.mark.parametrize("name, goal", [("velocity", 1e-6), ("ellipse", 1e-7)])
def test_corrected_law_meets_the_steady_error_goal(paper, name, goal):
    """Continuous time, paper's gains, full plant: steady error (last 5 s of 10 s) within the goal,
    and at least 100 times below the paper's law."""
    from fjm_codegen.reports.runs import metrics
    from fjm_codegen.sim.simulate import simulate

    steady = {}
    for law in ("paper", "corrected"):
        cfg = dataclasses.replace(paper, tasks={name: dataclasses.replace(paper.task(name), fast_law=law)})
        steady[law] = metrics(simulate(cfg, name, "uk", horizon=10.0)).steady_max
    assert steady["corrected"] <= goal, steady
    assert steady["paper"] >= 100 * steady["corrected"], steady


def test_simulate_cli_takes_the_fast_law(tmp_path):
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "fjm_codegen", "simulate", "--task", "velocity", "--fast-law",
                           "corrected", "--horizon", "3", "--out", str(tmp_path / "run.csv")],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    final = float(proc.stdout.split("final error ")[1].split()[0])
    assert final < 1e-5
    bad = subprocess.run([sys.executable, "-m", "fjm_codegen", "simulate", "--task", "velocity", "--fast-law",
                          "fancy"], capture_output=True, text=True)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


def test_slow_torque_rate_next_to_the_cutoff(paper):
    """Near the stretched arm a singular value of Phi crosses ``rcond sigma_max`` (the float build's 1e-4), where
    the law jumps. At a state 1 % of the ratio below the cutoff, moving towards it, the reference's stencil must
    give the rate on the state's own side: the generated law's (AD, by CasADi) within 1e-7, both joints; a
    stencil across the jump was off by 250 N m/s on joint 1 of a 1 kHz step (-10.2 expected)."""
    import casadi as ca

    from fjm_codegen.law.uk import build_law
    from fjm_codegen.model.planar import derive

    name = "ellipse"
    pinv = dataclasses.replace(paper.pinv, rcond=1e-4)
    cfg = dataclasses.replace(corrected(paper, name), pinv=pinv)
    ref = ReferenceController(cfg.arm, cfg.task(name), pinv)
    t, dq, q1 = 0.7, np.array([0.3, 1.0]), 0.1

    def ratio(q2):
        sv = np.linalg.svd(ref.slow(t, np.array([q1, q2]), dq)["Phi"], compute_uv=False)
        return sv[-1] / sv[0]

    lo, hi = 0.0, 0.1  # ratio(0) = 0 < 0.99e-4 < ratio(0.1)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ratio(mid) < 0.99e-4 else (lo, mid)
    q = np.array([q1, lo])
    ddq = np.array([-3.0, 11.0])
    rate = ref.slow_torque_rate(t, q, dq, ddq)
    assert ratio(lo + 2e-4 * dq[1]) > 1e-4  # the plain stencil (+-2e-4 s) would cross the cutoff

    law = build_law(derive(cfg.arm), cfg.task(name), pinv)
    e_s = ca.substitute(law.parts["e_s"], law.p, ca.DM(law.gains()))
    q_s, dq_s = law.x[:2], law.x[2:4]
    rate_ad = ca.jtimes(e_s, ca.vertcat(law.t, q_s, dq_s), ca.vertcat(1, dq_s, ca.DM(ddq)))
    f = ca.Function("rate", [law.t, law.x], [rate_ad])
    expected = np.array(f(t, np.r_[q, dq, q, dq])).ravel()
    np.testing.assert_allclose(rate, expected, rtol=1e-7, atol=1e-7 * np.abs(expected).max())


def test_slow_torque_rate_through_coulomb_friction():
    """A redundant task (the three-link preset's circle) with motor friction at the default smoothing of 1e-3 rad/s:
    the friction does not cancel out of e_s there, and its Coulomb part bends within 1e-3 rad/s of q' = 0. The
    reference's rate (F' written out, the rest by stencils) against the generated law's (AD, by CasADi) within
    1e-7 relative at rates near zero and away from it; and the compiled C verifies at 300 states (the reference
    disagreed by 4.3 relative with a stencil through the friction)."""
    import casadi as ca

    from fjm_codegen.config import schema as config
    from fjm_codegen.law.uk import build_law
    from fjm_codegen.model.planar import derive

    three = config.load(config.preset_path("three_link"))
    arm = dataclasses.replace(three.arm, motor_coulomb=(1.0,) * 3, motor_viscous=(0.5,) * 3)
    task = dataclasses.replace(three.task("circle"), fast_law="corrected")
    ref = ReferenceController(arm, task, three.pinv)
    law = build_law(derive(arm), task, three.pinv)
    e_s = ca.substitute(law.parts["e_s"], law.p, ca.DM(law.gains()))
    q_s, dq_s, ddq_s = law.x[:3], law.x[3:6], ca.SX.sym("ddq", 3)
    rate = ca.Function("rate", [law.t, law.x, ddq_s],
                       [ca.jtimes(e_s, ca.vertcat(law.t, q_s, dq_s), ca.vertcat(1, dq_s, ddq_s))])
    q, ddq, t = np.array([0.2, 1.0, 0.5]), np.array([-3.0, 11.0, 2.0]), 0.7
    for dq in ([0.3, 1.0, -0.4], [5e-4, 2.0, 0.1], [-2e-4, 3e-4, 1e-3]):
        dq = np.array(dq)
        expected = np.array(rate(t, np.r_[q, dq, q, dq], ddq)).ravel()
        np.testing.assert_allclose(ref.slow_torque_rate(t, q, dq, ddq), expected, rtol=1e-7,
                                   atol=1e-7 * np.abs(expected).max())
    cfg = dataclasses.replace(three, arm=arm, tasks={"circle": task})
    [controller] = emit.emit_all(cfg)
    result = verify_controller(cfg, "circle", compile_emitted(controller), samples=300, seed=3)
    assert result.passed, result.summary()
