"""Run-time references r[] and parameters p[] in the generated C.

Each check compares two independently generated controllers, compiled with
the system C compiler, on the same states: one that takes a quantity at run
time and one that has it baked in. Relative errors are
``max |u_a - u_b| / max(|u_b|, 1e-3 * torque_limit)`` over the states, so that
a torque near zero does not make the ratio meaningless; 1e-12 leaves room for
a different evaluation order of the same expressions (observed ~1e-15).
"""
import math
from pathlib import Path

import numpy as np
import pytest

from fjm_codegen.config import schema as config
from fjm_codegen.codegen import emit
from fjm_codegen.codegen.harness import CompiledController, compile_emitted
from fjm_codegen.model.planar import combined_last_link
from fjm_codegen.check.reference import ReferenceController
from fjm_codegen.check.verify import sample_states

ROOT = Path(__file__).resolve().parent.parent
RUNTIME = ROOT / "examples" / "runtime.toml"
TOL = 1e-12
#: a stateful step through r against the built-in reference, over a whole run (relative to the torque limit)
STEP_TOL = 1e-11
COUNT = 400


def _rel(u, v, limit):
    floor = 1e-3 * max(limit)
    return float(np.max(np.abs(u - v)) / max(float(np.max(np.abs(v))), floor))


def _ellipse_r(t):
    """r = [px, px', px'', py, py', py''] of x_d = 0.3 sin t, y_d = -0.6 cos t."""
    return np.array([0.3 * math.sin(t), 0.3 * math.cos(t), -0.3 * math.sin(t),
                     -0.6 * math.cos(t), 0.6 * math.sin(t), 0.6 * math.cos(t)])


@pytest.fixture(scope="module")
def runtime_cfg():
    return config.load(RUNTIME)


@pytest.fixture(scope="module")
def runtime_compiled(runtime_cfg):
    return {e.task: compile_emitted(e) for e in emit.emit_all(runtime_cfg)}


@pytest.fixture(scope="module")
def paper_compiled():
    return {name: CompiledController(ROOT / "generated" / name) for name in ("angle", "ellipse")}


@pytest.fixture(scope="module")
def ellipse_states(paper):
    ref = ReferenceController(paper.arm, paper.task("ellipse"), paper.pinv)
    t, x, _ = sample_states(ref, COUNT, np.random.default_rng(3))
    return t, x


def _defaults(cfg, task):
    """p of the config's own gains and a zero payload, from the task's declared layout."""
    tk = cfg.task(task)
    p = []
    if "gains" in tk.runtime:
        p += [tk.slow.k, tk.slow.C1, tk.fast.k, tk.fast.C1]
    if "payload" in tk.runtime:
        p += [0.0, 0.0, 0.0]
    return np.array(p)


def test_header_layout(runtime_cfg):
    """The header names the size and every slot of r and p, in the documented order."""
    (track,) = emit.emit_all(runtime_cfg, tasks=["track"])
    h = track.files["track/fjm_track.h"]
    assert "#define FJM_TRACK_N_R 6" in h and "#define FJM_TRACK_N_P 7" in h
    for i, slot in enumerate(["PX", "PX_DOT", "PX_DDOT", "PY", "PY_DOT", "PY_DDOT"]):
        assert f"#define FJM_TRACK_R_{slot} {i}" in h
    for i, slot in enumerate(["K_SLOW", "C1_SLOW", "K_FAST", "C1_FAST",
                              "PAYLOAD_MASS", "PAYLOAD_COM", "PAYLOAD_INERTIA"]):
        assert f"#define FJM_TRACK_P_{slot} {i}" in h
    assert "const double r[], const double p[], double u[]" in h
    (joints,) = emit.emit_all(runtime_cfg, tasks=["joints"])
    hj = joints.files["joints/fjm_joints.h"]
    assert "#define FJM_JOINTS_N_R 6" in hj and "FJM_JOINTS_N_P" not in hj
    assert "const double r[], double u[]" in hj


def test_without_inputs_the_code_is_todays(paper):
    """A config with no inputs and no runtime emits byte for byte the committed tree."""
    tree = emit.render_tree(emit.emit_all(paper))
    assert emit.stale_diff(tree, ROOT / "generated") == ""


def test_ellipse_through_r_equals_builtin(runtime_cfg, runtime_compiled, paper_compiled, ellipse_states):
    """x_d = px, y_d = py fed with the ellipse and its derivatives gives the ellipse's torques."""
    t, x = ellipse_states
    r = np.array([_ellipse_r(tk) for tk in t])
    limit = runtime_cfg.arm.torque_limit
    for task in ("track", "carry"):
        p = np.tile(_defaults(runtime_cfg, task), (len(t), 1))
        st, u = runtime_compiled[task].batch(t, x, r, p)
        st0, u0 = paper_compiled["ellipse"].batch(t, x)
        assert np.array_equal(st, st0)
        assert _rel(u, u0, limit) <= TOL, task


def test_a_different_reference_changes_the_torque(runtime_cfg, runtime_compiled, paper_compiled, ellipse_states):
    """The comparison above can fail: a reference shifted by 1 cm does not match the ellipse."""
    t, x = ellipse_states
    r = np.array([_ellipse_r(tk) + np.array([0.01, 0, 0, 0, 0, 0]) for tk in t])
    p = np.tile(_defaults(runtime_cfg, "track"), (len(t), 1))
    _, u = runtime_compiled["track"].batch(t, x, r, p)
    _, u0 = paper_compiled["ellipse"].batch(t, x)
    assert _rel(u, u0, runtime_cfg.arm.torque_limit) > 1e-4


def test_joint_inputs_equal_constant_angles(runtime_cfg, runtime_compiled, paper_compiled, paper, rng):
    """joints fed a1 = 0.2, a2 = 0.3 (rates zero) gives the paper's 'angle' torques."""
    ref = ReferenceController(paper.arm, paper.task("angle"), paper.pinv)
    t, x, _ = sample_states(ref, COUNT, rng)
    r = np.tile([0.2, 0.0, 0.0, 0.3, 0.0, 0.0], (len(t), 1))
    st, u = runtime_compiled["joints"].batch(t, x, r)
    st0, u0 = paper_compiled["angle"].batch(t, x)
    assert np.array_equal(st, st0)
    assert _rel(u, u0, runtime_cfg.arm.torque_limit) <= TOL


def test_runtime_gains_equal_baked_gains(runtime_cfg, runtime_compiled, ellipse_states):
    """track with p's gains set to other values equals a controller with those gains baked in."""
    t, x = ellipse_states
    r = np.array([_ellipse_r(tk) for tk in t])
    gains = dict(slow={"k": 3.0, "C1": -12.0}, fast={"k": 7.0, "C1": -60.0})
    data = {"arm": _arm_dict(runtime_cfg.arm),
            "task": {"baked": {"kind": "end_effector", "inputs": ["px", "py"], "x_d": "px", "y_d": "py",
                               "runtime": ["payload"], **gains}}}
    baked = compile_emitted(emit.emit_all(config.from_dict(data))[0])
    p = np.tile([3.0, -12.0, 7.0, -60.0, 0.0, 0.0, 0.0], (len(t), 1))
    _, u = runtime_compiled["track"].batch(t, x, r, p)
    _, u0 = baked.batch(t, x, r, p[:, 4:])
    assert _rel(u, u0, runtime_cfg.arm.torque_limit) <= TOL
    _, u_default = runtime_compiled["track"].batch(t, x, r, np.tile(_defaults(runtime_cfg, "track"), (len(t), 1)))
    assert _rel(u_default, u0, runtime_cfg.arm.torque_limit) > 1e-4  # the gains do act


def _arm_dict(arm):
    return {"mass": list(arm.mass), "length": list(arm.length), "com": list(arm.com),
            "inertia": list(arm.inertia), "motor_inertia": list(arm.motor_inertia),
            "stiffness": list(arm.stiffness), "gravity": arm.gravity, "torque_limit": list(arm.torque_limit)}


@pytest.mark.parametrize("payload", [(2.0, 0.6, 0.0), (5.0, 0.45, 0.03)])
def test_payload_equals_combined_link_arm(runtime_cfg, runtime_compiled, payload):
    """A payload in p gives the torques of the arm whose last link holds it (parallel-axis theorem).

    The two controllers evaluate differently arranged expressions of the same
    dynamics, so rounding differs. Away from the straight-arm singularity the
    goal, 1e-12, holds (observed 3.4e-13 over 4000 states); at singular states
    the pseudo-inverse amplifies rounding (u_raw reaches 4.5e5 N m there;
    observed 1.1e-9), hence 1e-8 for those.
    """
    merged = combined_last_link(runtime_cfg.arm, *payload)
    data = {"arm": _arm_dict(merged),
            "task": {"ellipse": {"kind": "end_effector", "x_d": "0.3*sin(t)", "y_d": "-0.6*cos(t)",
                                 "slow": {"k": 5.0, "C1": -20.0}, "fast": {"k": 10.0, "C1": -100.0}}}}
    cfg_m = config.from_dict(data)
    combined = compile_emitted(emit.emit_all(cfg_m)[0])
    ref = ReferenceController(cfg_m.arm, cfg_m.task("ellipse"), cfg_m.pinv)
    t, x, singular = sample_states(ref, 2 * COUNT, np.random.default_rng(11))
    r = np.array([_ellipse_r(tk) for tk in t])
    p = np.tile([*payload], (len(t), 1))
    _, u = runtime_compiled["carry"].batch(t, x, r, p)
    _, u0 = combined.batch(t, x)
    limit = runtime_cfg.arm.torque_limit
    assert singular.sum() > 50 and (~singular).sum() > 200
    assert _rel(u[~singular], u0[~singular], limit) <= TOL
    assert _rel(u[singular], u0[singular], limit) <= 1e-8
    _, u_none = runtime_compiled["carry"].batch(t, x, r, np.zeros_like(p))
    assert _rel(u_none, u0, runtime_cfg.arm.torque_limit) > 1e-4  # the payload does act


def test_zero_payload_is_exactly_the_arm(runtime_cfg, runtime_compiled, paper_compiled, ellipse_states):
    """Payload mass 0 gives the paper ellipse's torques (whatever its centre and inertia are not: 0)."""
    t, x = ellipse_states
    r = np.array([_ellipse_r(tk) for tk in t])
    _, u = runtime_compiled["carry"].batch(t, x, r, np.zeros((len(t), 3)))
    _, u0 = paper_compiled["ellipse"].batch(t, x)
    assert _rel(u, u0, runtime_cfg.arm.torque_limit) <= TOL


@pytest.mark.parametrize("slot,value", [(0, 0.0), (0, -1.0), (1, 0.0), (1, 5.0), (2, -0.1), (3, 1.0),
                                        (4, -0.5), (6, -1e-3)])
def test_invalid_parameter_gives_status_and_zero_torque(runtime_cfg, runtime_compiled, slot, value):
    """k <= 0, C1 >= 0, a negative mass or inertia: FJM_ERR_INVALID_PARAMETER (5), u = 0."""
    ctrl = runtime_compiled["track"]
    p = np.array([5.0, -20.0, 10.0, -100.0, 1.0, 0.5, 0.01])
    x = np.array([0.1, 0.2, 0.0, 0.0, 0.1, 0.2, 0.0, 0.0])
    st, u = ctrl(0.3, x, _ellipse_r(0.3), p)
    assert st == 0 and np.any(u != 0)
    p[slot] = value
    st, u = ctrl(0.3, x, _ellipse_r(0.3), p)
    assert st == 5 and np.all(u == 0)


@pytest.mark.parametrize("where", ["r", "p"])
def test_non_finite_runtime_value_gives_status_and_zero_torque(runtime_compiled, where):
    ctrl = runtime_compiled["track"]
    r, p = _ellipse_r(0.3), np.array([5.0, -20.0, 10.0, -100.0, 1.0, 0.5, 0.01])
    (r if where == "r" else p)[1] = math.nan
    st, u = ctrl(0.3, np.zeros(8), r, p)
    assert st == 1 and np.all(u == 0)


def test_header_documents_valid_ranges(runtime_cfg):
    (track,) = emit.emit_all(runtime_cfg, tasks=["track"])
    h = track.files["track/fjm_track.h"]
    assert "FJM_ERR_INVALID_PARAMETER 5" in h
    lines = {line.split(":")[0].strip(" *"): line for line in h.splitlines() if line.startswith(" *   p[")}
    for slot, valid in [("p[0] k_slow", "valid > 0"), ("p[1] C1_slow", "valid < 0"), ("p[2] k_fast", "valid > 0"),
                        ("p[3] C1_fast", "valid < 0"), ("p[4] payload_mass", "valid >= 0"),
                        ("p[6] payload_inertia", "valid >= 0")]:
        assert valid in lines[slot], slot


def test_closed_loop_commands_skip_input_tasks_with_a_warning(capsys):
    """report and compare-fast-laws keep the closed-form tasks of a mixed config and say which they skip."""
    import tomllib

    from fjm_codegen.cli import common

    data = tomllib.loads(RUNTIME.read_text())
    data["task"]["ellipse"] = {"kind": "end_effector", "x_d": "0.3*sin(t)", "y_d": "-0.6*cos(t)",
                               "slow": {"k": 5.0, "C1": -20.0}, "fast": {"k": 10.0, "C1": -100.0}}
    kept = common.closed_form_tasks(config.from_dict(data), "report")
    assert list(kept.tasks) == ["ellipse"]
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["fjm-codegen: warning: report skips task(s) track, carry, joints: their references come at run "
                   "time (replay one with 'fjm-codegen simulate --task NAME --reference FILE')"]
    paper = config.load()
    assert common.closed_form_tasks(paper, "report") is paper and capsys.readouterr().err == ""


# ---------------------------------------------------------------- the stateful API (generate --loop)

_RUNNER = """
#include "fjm_{name}.h"
int run(long n, const double *x0, const double *t, const double *y, const double *r, const double *p,
        double *u, int *status)
{{
    fjm_{name}_state s;
    long k;
    (void)r;
    (void)p;
    fjm_{name}_init(&s, x0);
    for (k = 0; k < n; ++k) {{
        status[k] = fjm_{name}_step(&s, t[k], y + k * FJM_{NAME}_N_MEASURED{r_arg}{p_arg}, u + k * FJM_{NAME}_N_LINKS);
    }}
    return 0;
}}
"""


def _stateful(emitted, tmp_path):
    """Compile a stateful controller and a loop over its step; returns run(t, y, r, p) -> (status, u)."""
    import ctypes
    import subprocess

    from fjm_codegen.codegen.harness import STRICT_CFLAGS, compiler

    d = tmp_path / emitted.task
    d.mkdir()
    for rel, text in emitted.files.items():
        (d / Path(rel).name).write_text(text)
    tk = emitted.task
    header = next(text for rel, text in emitted.files.items() if rel.endswith(".h"))
    source = next(Path(rel).name for rel in emitted.files if rel.endswith(".c"))
    n_r = 6 if f"FJM_{tk.upper()}_N_R " in header else 0
    n_p = int(header.split(f"#define FJM_{tk.upper()}_N_P ")[1].split()[0]) if f"FJM_{tk.upper()}_N_P " in header else 0
    (d / "runner.c").write_text(_RUNNER.format(
        name=tk, NAME=tk.upper(), r_arg=", r + k * 6" if n_r else "", p_arg=f", p + k * {n_p}" if n_p else ""))
    lib = d / "librun.so"
    subprocess.run([*compiler(), *STRICT_CFLAGS, "-O2", "-shared", "-fPIC", "-o", str(lib), str(d / "runner.c"),
                    str(d / source), "-lm"], check=True, capture_output=True, text=True)
    so = ctypes.CDLL(str(lib))
    dp = ctypes.POINTER(ctypes.c_double)

    def run(x0, t, y, r=None, p=None):
        n = len(t)
        u = np.zeros((n, 2))
        st = np.zeros(n, dtype=np.intc)
        arrays = [np.ascontiguousarray(a, dtype=float) for a in (x0, t, y, r if r is not None else np.zeros((n, 1)),
                                                                   p if p is not None else np.zeros((n, 1)))]
        so.run(ctypes.c_long(n), *[a.ctypes.data_as(dp) for a in arrays], u.ctypes.data_as(dp),
               st.ctypes.data_as(ctypes.POINTER(ctypes.c_int)))
        return st, u
    return run


def _measurements(count=2000, rate=10000.0):
    """The arm on the ellipse (inverse kinematics), sampled at the loop's rate.

    Returns ``(t, y = [q_link, q_motor] (rad), x0)``; the motor leads the link
    by 5 mrad. Open loop: the samples do not respond to the torques, but they
    are close to what the controller expects, so that its torques stay below
    the limit (a saturated law switches sign on rounding differences).
    """
    t = np.arange(count) / rate
    a, b = 0.6 * np.cos(t), 0.3 * np.sin(t)  # -y and x of the end effector
    q2 = np.arccos((a * a + b * b - 0.72) / 0.72)
    q1 = np.arctan2(b, a) - np.arctan2(0.6 * np.sin(q2), 0.6 + 0.6 * np.cos(q2))
    q = np.stack([q1, q2], axis=1)
    y = np.concatenate([q, q + 5e-3], axis=1)
    dq = (q[1] - q[0]) * rate
    return t, y, np.concatenate([q[0], dq, q[0] + 5e-3, dq])


def test_stateful_ellipse_through_r_equals_builtin(runtime_cfg, paper, tmp_path):
    """step(s, t, y, r, p, u) with r(t + delay T) of the ellipse gives the paper's stateful ellipse, sample by sample."""
    (track,) = emit.emit_all(runtime_cfg, tasks=["track"], loop="mcu")
    (ellipse,) = emit.emit_all(paper, tasks=["ellipse"], loop="mcu")  # the same loop in both configs
    run_track, run_ellipse = _stateful(track, tmp_path), _stateful(ellipse, tmp_path)
    t, y, x0 = _measurements()
    lead = runtime_cfg.loop("mcu").delay / runtime_cfg.loop("mcu").rate
    r = np.array([_ellipse_r(tk + lead) for tk in t])
    p = np.tile(_defaults(runtime_cfg, "track"), (len(t), 1))
    st, u = run_track(x0, t, y, r, p)
    st0, u0 = run_ellipse(x0, t, y)
    assert np.array_equal(st, st0) and np.all(st == 0)
    # the same law in another order of operations: its rounding enters the estimate, whose disturbance
    # states integrate it over the 2000 samples
    assert _rel(u, u0, runtime_cfg.arm.torque_limit) <= STEP_TOL
    _, u_late = run_track(x0, t, y, np.array([_ellipse_r(tk) for tk in t]), p)
    assert _rel(u_late, u0, runtime_cfg.arm.torque_limit) > 1e-6  # r at t, not t + delay T, is another reference


def test_stateful_predictor_carries_the_payload(runtime_cfg, tmp_path):
    """carry's step with a payload equals a controller built on the merged-link arm whose estimator gain is
    designed on the arm without payload (what carry's is): the delay predictor uses p's payload."""
    from fjm_codegen.law.estimator import design
    from fjm_codegen.law.uk import build_law
    from fjm_codegen.model.planar import derive

    payload = (2.0, 0.6, 0.0)
    (carry,) = emit.emit_all(runtime_cfg, tasks=["carry"], loop="mcu")
    merged = combined_last_link(runtime_cfg.arm, *payload)
    baked_task = config.from_dict({"arm": _arm_dict(merged), "task": {"e": {
        "kind": "end_effector", "x_d": "0.3*sin(t)", "y_d": "-0.6*cos(t)",
        "slow": {"k": 5.0, "C1": -20.0}, "fast": {"k": 10.0, "C1": -100.0}}}}).task("e")
    baked = emit.emit_controller(build_law(derive(merged), baked_task, runtime_cfg.pinv), "double",
                                 estimator=design(runtime_cfg.arm, runtime_cfg.loop("mcu")))
    run_carry, run_baked = _stateful(carry, tmp_path), _stateful(baked, tmp_path)
    t, y, x0 = _measurements()
    lead = 1.0 / runtime_cfg.loop("mcu").rate
    r = np.array([_ellipse_r(tk + lead) for tk in t])
    p = np.tile(payload, (len(t), 1))
    st, u = run_carry(x0, t, y, r, p)
    st0, u0 = run_baked(x0, t, y)
    assert np.array_equal(st, st0) and np.all(st == 0)
    # the two builds round differently (the payload as symbols or folded into the last link), and the
    # disturbance estimate integrates that over the 2,000 steps: measured 2.3e-12
    assert _rel(u, u0, runtime_cfg.arm.torque_limit) <= 100 * TOL
    # an invalid payload for 5 samples: status 5 and zero torque there; the estimate stays usable, so the
    # samples after them are FJM_OK again with finite torques
    bad = p.copy()
    bad[100:105, 0] = -1.0
    st_bad, u_bad = run_carry(x0, t, y, r, bad)
    assert np.all(st_bad[100:105] == 5) and np.all(u_bad[100:105] == 0)
    assert np.all(st_bad[105:] == 0) and np.all(np.isfinite(u_bad))
    # a non-finite payload centre at one sample: FJM_ERR_NONFINITE_INPUT (1) and zero torque there
    bad[100:105, 0] = payload[0]
    bad[200, 1] = math.nan
    st_nan, u_nan = run_carry(x0, t, y, r, bad)
    assert st_nan[200] == 1 and np.all(u_nan[200] == 0)
    assert np.all(st_nan[201:] == 0) and np.all(np.isfinite(u_nan))
