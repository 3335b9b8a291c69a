"""Verification itself: its states test the law unclipped, the batched reference is right, verify is fast,
and controllers generated from another config are named."""
import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from fjm_codegen.check.reference import ReferenceController, rigid_body
from fjm_codegen.check.verify import (
    FAR_SHARE,
    RAW_COND_FACTOR,
    SINGULAR_SHARE,
    TOLERANCE,
    TOLERANCE_CORRECTED,
    _kept_condition,
    _task_angles,
    header_mismatches,
    sample_runtime,
    sample_states,
    sample_states_runtime,
    verify_controller,
)
from fjm_codegen.cli import main as cli
from fjm_codegen.codegen import emit
from fjm_codegen.codegen.harness import compile_emitted
from fjm_codegen.config import schema as config

ROOT = Path(__file__).resolve().parent.parent

# A Spong-like single elastic joint: a 1 kg, 0.5 m rod, a light motor, a soft joint, a small motor.
ONE_LINK = """
[arm]
mass          = [1.0]
length        = [0.5]
com           = [0.25]
inertia       = [0.0208]
motor_inertia = [0.01]
stiffness     = [100.0]
torque_limit  = 5.0

[task.swing]
kind = "joint_angle"
q_d  = ["0.5*sin(t)"]
slow = { k = 5.0, C1 = -20.0 }
fast = { k = 10.0, C1 = -100.0 }
"""

# A light two-link arm (0.4 + 0.3 m) drawing a circle with its end effector.
TWO_LINK = """
[arm]
mass          = [1.0, 0.5]
length        = [0.4, 0.3]
com           = [0.2, 0.15]
inertia       = [0.0133, 0.00375]
motor_inertia = [0.02, 0.01]
stiffness     = [500.0, 300.0]
torque_limit  = 50.0

[task.reach]
kind = "end_effector"
x_d  = "0.3 + 0.1*cos(t)"
y_d  = "-0.3 + 0.1*sin(t)"
slow = { k = 5.0, C1 = -20.0 }
fast = { k = 10.0, C1 = -100.0 }
"""

CONFIGS = {
    "paper": lambda: config.load(),
    "one_link": lambda: config.from_dict(tomllib.loads(ONE_LINK), source="one_link.toml"),
    "two_link": lambda: config.from_dict(tomllib.loads(TWO_LINK), source="two_link.toml"),
    "three_link": lambda: config.load(config.preset_path("three_link")),
}
CASES = [("paper", "angle"), ("paper", "velocity"), ("paper", "ellipse"), ("one_link", "swing"),
         ("two_link", "reach"), ("three_link", "circle"), ("three_link", "level_tool")]
SAMPLES = 1000


# ---------------------------------------------------------------- the sampled states


@pytest.mark.parametrize("arm, name", CASES, ids=[f"{a}-{t}" for a, t in CASES])
def test_most_compared_torques_are_unsaturated(arm, name):
    """At least 80 % of the torques are compared before the clip, for any of these arms, and all agree."""
    cfg = CONFIGS[arm]()
    [controller] = emit.emit_all(cfg, tasks=[name])
    result = verify_controller(cfg, name, compile_emitted(controller), samples=SAMPLES, seed=5)
    assert result.unsaturated >= 0.8 * SAMPLES, result.summary()
    assert result.passed and result.max_error_unsaturated <= TOLERANCE, result.summary()
    if cfg.arm.n >= 2:  # the stretched poses are still there
        assert result.singular >= 0.15 * SAMPLES, result.summary()
    else:
        assert result.singular == 0


def _families(cfg, name, count=600, seed=2):
    ref = ReferenceController(cfg.arm, cfg.task(name), cfg.pinv)
    t, x, singular = sample_states(ref, count, np.random.default_rng(seed))
    parts = [ref.parts(t[i], x[i]) for i in range(count)]
    return ref, t, x, singular, parts


def test_families_of_states():
    """Shares of the families, the stretched poses (q = 0 among them) and the near-manifold deflection."""
    cfg = CONFIGS["paper"]()
    ref, t, x, singular, parts = _families(cfg, "ellipse")
    n, count = 2, len(t)
    K = np.asarray(cfg.arm.stiffness)
    q, q_m = x[:, :n], x[:, 2 * n:3 * n]
    assert abs(singular.mean() - SINGULAR_SHARE) < 0.05
    assert np.all(np.abs(q[singular, 1]) <= 1e-3)
    assert np.sum(singular & (q[:, 1] == 0)) > 0.3 * singular.sum()
    assert np.sum(np.all(q == 0, axis=1)) >= 5  # where the paper's ellipse starts and A has rank 1
    assert np.linalg.matrix_rank(parts[int(np.flatnonzero(np.all(q == 0, axis=1))[0])]["A"]) == 1
    # the deflection K (q_m - q) is within the limit of what the slow law asks for, except in the far-off family
    off = np.array([np.max(np.abs(K * (q_m[i] - q[i]) - parts[i]["e_s"])) for i in range(count)])
    near = off <= max(cfg.arm.torque_limit)
    assert 1 - near.mean() <= FAR_SHARE + 0.03
    assert np.median(off) > 1e-3  # but not all on it: the fast law has something to do


def test_per_joint_torque_limits_are_respected():
    """A limit per joint (a tuple) is used per joint when the states are placed."""
    cfg = CONFIGS["paper"]()
    limits = (1000.0, 200.0)
    cfg = dataclasses.replace(cfg, arm=dataclasses.replace(cfg.arm, torque_limit=limits))
    _, _, _, _, parts = _families(cfg, "angle", count=300)
    unsaturated = [np.all(np.abs(p["u_raw"]) < limits) for p in parts]
    assert np.mean(unsaturated) >= 0.8


# ---------------------------------------------------------------- the batched reference


def _two_link_closed_form(arm, q, dq, payload):
    """M, C q' + G, tip, tip Jacobian and J' q' of a two-link arm by the textbook formulas: no recursion and
    no loop over links (angles from the downward vertical, gravity along -y); the payload is merged into
    link 2 by the parallel-axis theorem."""
    (m1, m2), (l1, l2), (c1, c2), (i1, i2), g = arm.mass, arm.length, arm.com, arm.inertia, arm.gravity
    mp, cp, ip = payload
    mass = m2 + mp
    com = (m2 * c2 + mp * cp) / mass if mass > 0 else c2
    inertia = i2 + m2 * (c2 - com) ** 2 + ip + mp * (cp - com) ** 2
    m2, c2, i2 = mass, com, inertia
    q1, q2 = q
    w1, w2 = dq
    cos2, sin2 = math.cos(q2), math.sin(q2)
    d11 = m1 * c1 ** 2 + i1 + m2 * (l1 ** 2 + c2 ** 2 + 2 * l1 * c2 * cos2) + i2
    d12 = m2 * (c2 ** 2 + l1 * c2 * cos2) + i2
    d22 = m2 * c2 ** 2 + i2
    hc = m2 * l1 * c2 * sin2
    s1, s12, k1, k12 = math.sin(q1), math.sin(q1 + q2), math.cos(q1), math.cos(q1 + q2)
    h = [-hc * (2 * w1 * w2 + w2 ** 2) + (m1 * c1 + m2 * l1) * g * s1 + m2 * c2 * g * s12,
         hc * w1 ** 2 + m2 * c2 * g * s12]
    tip = [l1 * s1 + l2 * s12, -l1 * k1 - l2 * k12]
    jac = [[l1 * k1 + l2 * k12, l2 * k12], [l1 * s1 + l2 * s12, l2 * s12]]
    jdot = [-l1 * s1 * w1 ** 2 - l2 * s12 * (w1 + w2) ** 2, l1 * k1 * w1 ** 2 + l2 * k12 * (w1 + w2) ** 2]
    return {"M": [[d11, d12], [d12, d22]], "h": h, "tip": tip, "jac": jac, "jdot_dq": jdot}


def _row_error(got, expected):
    """Largest error of each row (state) relative to the row's largest entry (floor 1)."""
    got, expected = np.asarray(got), np.asarray(expected)
    axes = tuple(range(1, expected.ndim))
    return np.max(np.abs(got - expected), axis=axes) / np.maximum(np.max(np.abs(expected), axis=axes), 1.0)


def test_rigid_body_of_two_links_against_the_closed_form(paper):
    """Every term of :func:`rigid_body` at 300 states at once, stretched poses and payloads included."""
    rng = np.random.default_rng(11)
    arms = [paper.arm]
    for com_share in (0.0, 0.5, 1.0):  # centres of mass at either end of the links, too
        length = rng.uniform(0.2, 1.0, 2)
        arms.append(dataclasses.replace(paper.arm, mass=tuple(rng.uniform(0.5, 10, 2)), length=tuple(length),
                                        com=tuple(com_share * length), inertia=tuple(rng.uniform(0.005, 1, 2)),
                                        gravity=float(rng.choice([0.0, 9.81]))))
    count = 300
    for arm in arms:
        q, dq = rng.uniform(-np.pi, np.pi, (count, 2)), rng.normal(0.0, 2.0, (count, 2))
        q[:40, 1] = 0.0
        payload = rng.uniform(0.0, 1.0, (count, 3)) * [2 * arm.mass[1], arm.length[1], arm.inertia[1]]
        payload[:30] = 0.0
        body = rigid_body(arm, q, dq, payload.T)
        expected = [_two_link_closed_form(arm, q[i], dq[i], payload[i]) for i in range(count)]
        for key in ("M", "h", "tip", "jac", "jdot_dq"):
            error = _row_error(getattr(body, key), [e[key] for e in expected])
            assert error.max() <= 1e-12, (arm, key, error.max())
        # the arm alone: no payload is a payload of zero
        bare = rigid_body(arm, q, dq)
        assert _row_error(bare.M[:30], body.M[:30]).max() <= 1e-15


@pytest.mark.parametrize("which", ["one_link", "three_link", "four_link"])
def test_rigid_body_against_the_lagrangian(which):
    """Newton-Euler over a batch against CasADi's Lagrangian (and AD of its tip) for 1, 3 and 4 links."""
    import casadi as ca

    from fjm_codegen.model.planar import derive

    path = config.preset_path("three_link") if which == "three_link" else ROOT / "tests" / "configs" / f"{which}.toml"
    arm = config.load(path).arm
    model = derive(arm)
    n, count = arm.n, 200
    tip = model.end_effector()
    jac = ca.jacobian(tip, model.q)
    f = ca.Function("f", [model.q, model.dq], [model.D, ca.mtimes(model.C, model.dq) + model.G, tip, jac,
                                               ca.jtimes(ca.mtimes(jac, model.dq), model.q, model.dq)])
    rng = np.random.default_rng(12)
    q, dq = rng.uniform(-np.pi, np.pi, (count, n)), rng.normal(0.0, 2.0, (count, n))
    q[:30, 1:] = 0.0  # stretched
    body = rigid_body(arm, q, dq)
    expected = [[np.array(v) for v in f(q[i], dq[i])] for i in range(count)]
    for k, (key, tol) in enumerate([("M", 1e-12), ("h", 1e-11), ("tip", 1e-12), ("jac", 1e-12), ("jdot_dq", 1e-11)]):
        exp = np.array([e[k].reshape(getattr(body, key).shape[1:]) for e in expected])
        error = _row_error(getattr(body, key), exp)
        assert error.max() <= tol, (which, key, error.max())


def _paper_variant(**pinv):
    cfg = CONFIGS["paper"]()
    return dataclasses.replace(cfg, pinv=dataclasses.replace(cfg.pinv, **pinv))


def _corrected():
    cfg = CONFIGS["paper"]()
    tasks = {k: dataclasses.replace(v, fast_law="corrected") for k, v in cfg.tasks.items()}
    return dataclasses.replace(cfg, tasks=tasks)


LAW_CONFIGS = {
    **CONFIGS,
    "runtime": lambda: config.load(ROOT / "examples" / "runtime.toml"),
    "damped": lambda: _paper_variant(method="damped", damping=0.05),
    "corrected": _corrected,
}
#: every task kind: joint angle / velocity, end effector (singular at q2 = 0), raw rows with S, a 1-link arm,
#: run-time r with gains and payload, r alone, damped least squares, the corrected fast law
LAW_CASES = [("paper", "angle"), ("paper", "velocity"), ("paper", "ellipse"), ("three_link", "circle"),
             ("three_link", "level_tool"), ("one_link", "swing"), ("runtime", "track"), ("runtime", "joints"),
             ("damped", "ellipse"), ("corrected", "angle"), ("corrected", "ellipse")]


def _law_states(cfg, name, count, seed=4):
    """``count`` verification states (all families) with their r and p rows, and the law bound to them."""
    task = cfg.task(name)
    ref = ReferenceController(cfg.arm, task, cfg.pinv)
    rng = np.random.default_rng(seed)
    if task.inputs or task.runtime:
        t, x, singular, r, p = sample_states_runtime(ref, count, rng)
        r, p = (r if task.inputs else None), (p if task.runtime else None)
    else:
        (t, x, singular), r, p = sample_states(ref, count, rng), None, None
    return ref, t, x, singular, r, p


@pytest.mark.parametrize("arm, name", LAW_CASES, ids=[f"{a}-{t}" for a, t in LAW_CASES])
def test_batched_law_equals_the_law_state_by_state(arm, name):
    """The law over a batch, row by row, is the law at each state alone (the per-state API, a batch of one).

    A batch that mixed rows (a gain, an input or a payload of another state)
    or broadcast a constant the wrong way would differ by far more than 1e-12.
    """
    cfg = LAW_CONFIGS[arm]()
    ref, t, x, singular, r, p = _law_states(cfg, name, 200)
    if cfg.arm.n >= 2 and cfg.task(name).fast_law == "paper":
        assert singular.sum() >= 20
    batch = ref.bind(r, p).parts(t, x) if (r is not None or p is not None) else ref.parts(t, x)
    one = [(ref.bind(None if r is None else r[i], None if p is None else p[i]) if (r is not None or p is not None)
            else ref).parts(t[i], x[i]) for i in range(len(t))]
    for key in ("u", "u_raw", "u_s", "e_s", "z", "A", "Phi"):
        error = _row_error(batch[key], [o[key] for o in one])
        assert error.max() <= 1e-12, (key, error.max())


def _casadi_law(cfg, name, t, x, r, p):
    """``(u, u_raw)`` of the symbolic build (law.py) at every state, with the gains and payload of each row."""
    from fjm_codegen.law.uk import build_law
    from fjm_codegen.model.planar import derive

    task = cfg.task(name)
    build = build_law(derive(cfg.arm), task, cfg.pinv)
    count = len(t)
    gains = np.tile(build.gains(), (count, 1))
    payload = np.zeros((count, 3))
    if p is not None:
        values = dict(zip(task.parameter_layout(), p.T))
        if "gains" in task.runtime:
            gains = np.stack([values[k] for k in ("k_slow", "C1_slow", "k_fast", "C1_fast")], axis=1)
        if "payload" in task.runtime:
            payload = np.stack([values[k] for k in ("payload_mass", "payload_com", "payload_inertia")], axis=1)
    args = [t[None, :], x.T, gains.T]
    if task.inputs:
        args.append(r.T)
    if build.payload is not None:
        args.append(payload.T)
    u, u_raw = build.parametric().map(count)(*args)
    return np.array(u).T, np.array(u_raw).T


#: batched reference against the symbolic build: observed up to 4.3e-12 (damped ellipse), else 1.5e-12
LAW_TOLERANCE = 1e-11


@pytest.mark.parametrize("arm, name", LAW_CASES, ids=[f"{a}-{t}" for a, t in LAW_CASES])
def test_batched_law_against_the_symbolic_build(arm, name):
    """The batched reference agrees with the CasADi law (AD, its own pseudo-inverse) at 200 states of each kind.

    Tolerance: 1e-11 relative, plus RAW_COND_FACTOR eps cond(A M^-1 B) where the pseudo-inverse is
    ill-conditioned (the verify budget); the corrected law's finite differences are good to 1e-8.
    """
    cfg = LAW_CONFIGS[arm]()
    ref, t, x, singular, r, p = _law_states(cfg, name, 200)
    law = ref.bind(r, p) if (r is not None or p is not None) else ref
    parts = law.parts(t, x)
    u, u_raw = _casadi_law(cfg, name, t, x, r, p)
    corrected = cfg.task(name).fast_law == "corrected"
    cond = _kept_condition(parts["Phi"], cfg.pinv)
    allowed = (TOLERANCE_CORRECTED if corrected else LAW_TOLERANCE) + RAW_COND_FACTOR * np.finfo(float).eps * cond
    floor = 1e-3 * min(np.atleast_1d(cfg.arm.torque_limit))
    for got, exp in ((parts["u"], u), (parts["u_raw"], u_raw)):
        error = np.max(np.abs(got - exp), axis=1) / np.maximum(np.max(np.abs(exp), axis=1), floor)
        assert np.all(error <= allowed), (error.max(), np.max(error / allowed))


def test_inverse_kinematics_of_a_batch_reaches_the_path(paper):
    """The batched damped least squares puts every tip on p_d(t) (the ellipse, and run-time points)."""
    ref = ReferenceController(paper.arm, paper.task("ellipse"), paper.pinv)
    t = np.random.default_rng(1).uniform(0.0, 20.0, 2000)
    q = _task_angles(ref, t, np.random.default_rng(2))
    miss = np.linalg.norm(rigid_body(paper.arm, q, dynamics=False).tip - ref.desired(t)[0], axis=1)
    assert miss.max() <= 1e-6, miss.max()
    assert np.all(np.abs(q) <= np.pi)
    runtime = config.load(ROOT / "examples" / "runtime.toml")
    track = ReferenceController(runtime.arm, runtime.task("track"), runtime.pinv)
    rng = np.random.default_rng(3)
    r, p = sample_runtime(track, 2000, rng)
    bound = track.bind(r, p)
    q = _task_angles(bound, t, rng)
    miss = np.linalg.norm(rigid_body(runtime.arm, q, dynamics=False).tip - r[:, [0, 3]], axis=1)
    assert miss.max() <= 1e-6, miss.max()


def test_run_time_rows_are_placed_with_their_own_inputs():
    """Each state of a run-time task sits near the slow manifold of its own r and p, not of another row's:
    the deflection near its e_s, the tip near its p_d and the link rates on its constraint (z small)."""
    cfg = LAW_CONFIGS["runtime"]()
    ref, t, x, singular, r, p = _law_states(cfg, "track", 600)
    n, K, limit = 2, np.asarray(cfg.arm.stiffness), max(np.atleast_1d(cfg.arm.torque_limit))
    q, dq = x[:, :n], x[:, n:2 * n]
    slow = ref.bind(r, p).slow(t, q, dq)
    near = np.max(np.abs(K * (x[:, 2 * n:3 * n] - q) - slow["e_s"]), axis=1) <= limit
    assert near.mean() >= 1 - FAR_SHARE - 0.03
    z = np.linalg.norm(slow["z"], axis=1)
    other = np.linalg.norm(ref.bind(np.roll(r, 1, axis=0), p).slow(t, q, dq)["z"], axis=1)
    assert np.median(z) < 0.2 < 1.0 < np.median(other), (np.median(z), np.median(other))


def test_verify_on_the_command_line_places_and_compares_a_batch(tmp_path, capsys):
    """``verify --samples 3000`` through the CLI: one batch of states, nine in ten compared below the limit.

    (Its speed is measured by ``benchmarks/verify_speed.py``, not here.)
    """
    out = tmp_path / "gen"
    assert cli.main(["generate", "--out", str(out), "--task", "ellipse"]) == 0
    capsys.readouterr()
    code = cli.main(["verify", "--dir", str(out), "--task", "ellipse", "--samples", "3000"])
    stdout = capsys.readouterr().out
    assert code == 0, stdout
    [line] = stdout.strip().splitlines()
    assert line.startswith("PASS ellipse") and "states=3000" in line
    unsaturated = int(line.split("unsaturated=")[1].split()[0])
    assert unsaturated >= 0.9 * 3000, line


# ---------------------------------------------------------------- the header against the config


@pytest.fixture(scope="module")
def paper_headers():
    return {c.task: c.files[f"{c.task}/fjm_{c.task}.h"] for c in emit.emit_all(CONFIGS["paper"]())}


def test_header_of_the_same_config_matches(paper_headers):
    cfg = CONFIGS["paper"]()
    for name, header in paper_headers.items():
        assert header_mismatches(header, cfg, name) == []
    three = CONFIGS["three_link"]()
    for c in emit.emit_all(three, real="float"):  # raw rows, float build with a raised cutoff
        assert header_mismatches(c.header, three, c.task) == []


def _arm(**kw):
    return lambda cfg: dataclasses.replace(cfg, arm=dataclasses.replace(cfg.arm, **kw))


def _task(name, **kw):
    return lambda cfg: dataclasses.replace(cfg, tasks={**cfg.tasks, name: dataclasses.replace(cfg.task(name), **kw)})


def _angle_task(q_d):
    from fjm_codegen.config.expressions import parse

    return _task("angle", q_d=tuple(parse(e, {"t"}) for e in q_d))


def _ellipse_as_angle(cfg):
    return _task("ellipse", kind="joint_angle", q_d=cfg.task("angle").q_d)(cfg)


# (id, task whose header is read, edit of the paper config, fragment the first mismatch must have)
EDITS = [
    ("slow_gains", "ellipse", lambda cfg: cfg.with_gains("ellipse", slow=config.Gains(13.9, -13.9)),
     "was generated for slow gains k = 5, C1 = -20 but the config has k = 13.9, C1 = -13.9"),
    ("fast_gains", "angle", lambda cfg: cfg.with_gains("angle", fast=config.Gains(10.0, -99.0)),
     "fast gains k = 10, C1 = -100 but the config has k = 10, C1 = -99"),
    ("fast_law", "velocity", _task("velocity", fast_law="corrected"), "the paper fast law but the config has the corrected one"),
    ("kind", "ellipse", _ellipse_as_angle, "a end_effector task but the config has a joint_angle task"),
    ("q_d", "angle", _angle_task(["0.2", "0.35"]), "q_d(t) = [0.2, 0.3] but the config has q_d(t) = [0.2, 0.35]"),
    ("mass", "angle", _arm(mass=(8.0, 9.0)), "mass 8, 8 kg but the config has 8, 9 kg"),
    ("length", "angle", _arm(length=(0.6, 0.7)), "length 0.6, 0.6 m but the config has 0.6, 0.7 m"),
    ("com", "angle", _arm(com=(0.3, 0.31)), "centre of mass 0.3, 0.3 m but the config has 0.3, 0.31 m"),
    ("inertia", "angle", _arm(inertia=(0.72, 0.7)), "inertia 0.72, 0.72 kg m^2 but the config has 0.72, 0.7"),
    ("motor_inertia", "angle", _arm(motor_inertia=(0.1350001, 0.15)), "motor inertia 0.135, 0.15 kg m^2 but"),
    ("stiffness", "angle", _arm(stiffness=(10000.0, 9000.0)), "joint stiffness 10000, 10000 N m/rad but"),
    ("gravity", "angle", _arm(gravity=9.8), "gravity 9.81 m/s^2 but the config has 9.8 m/s^2"),
    ("torque_limit", "angle", _arm(torque_limit=500.0), "torque limit 1000 N m but the config has 500 N m"),
    ("torque_limit_per_joint", "angle", _arm(torque_limit=(1000.0, 500.0)), "torque limit 1000 N m but the config has 1000, 500 N m"),
    ("pinv", "ellipse", lambda cfg: dataclasses.replace(cfg, pinv=dataclasses.replace(cfg.pinv, rcond=1e-8)),
     "pinv svd, rcond = 1e-10 but the config has svd, rcond = 1e-08"),
    ("links", "angle", lambda cfg: _three_link_angle(), "a 2-link arm but the config has 3 links"),
]


def _three_link_angle():
    text = config.preset_path("three_link").read_text().replace("[task.circle]", "[task.angle]")
    return config.from_dict(tomllib.loads(text))


@pytest.mark.parametrize("case, name, edit, fragment", EDITS, ids=[e[0] for e in EDITS])
def test_header_mismatch_names_what_differs(case, name, edit, fragment, paper_headers):
    mismatches = header_mismatches(paper_headers[name], edit(CONFIGS["paper"]()), name)
    assert mismatches, case
    line = f"was generated for {mismatches[0].generated} but the config has {mismatches[0].configured}"
    assert fragment in line, line


def test_header_parsing_tolerates_added_lines_and_per_joint_limits(paper_headers):
    cfg = CONFIGS["paper"]()
    header = paper_headers["ellipse"].replace(
        " * Arm (per link):\n", " * Build: double, symbols without suffix.\n * Arm (per link):\n"
    ).replace("|u_i| <= 1000.", "|u_i| <= 1000, 1000 (per joint).")
    assert header != paper_headers["ellipse"]
    assert header_mismatches(header, cfg, "ellipse") == []
    per_joint = dataclasses.replace(cfg, arm=dataclasses.replace(cfg.arm, torque_limit=(1000.0, 1000.0)))
    assert header_mismatches(header, per_joint, "ellipse") == []
    other = dataclasses.replace(cfg, arm=dataclasses.replace(cfg.arm, torque_limit=(1000.0, 400.0)))
    assert [m.field for m in header_mismatches(header, other, "ellipse")] == ["torque limit"]
    assert header_mismatches("/* something else */\n", cfg, "ellipse") is None


# ---------------------------------------------------------------- on the command line


def run_main(argv, capsys):
    capsys.readouterr()
    code = cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_verify_of_a_folder_generated_from_another_config(tmp_path, capsys):
    out = tmp_path / "gen"
    assert cli.main(["generate", "--out", str(out), "--task", "ellipse", "--task", "angle"]) == 0
    text = config.preset_path("paper").read_text()
    i = text.index("[task.ellipse]")
    other = tmp_path / "tuned.toml"
    other.write_text(text[:i] + text[i:].replace("slow = { k = 5.0, C1 = -20.0 }", "slow = { k = 13.9, C1 = -13.9 }"))
    code, stdout, err = run_main(["verify", "--config", other, "--dir", out, "--task", "angle", "--task", "ellipse",
                                  "--samples", 20], capsys)
    assert code == 1 and stdout == ""
    [line] = err.strip().splitlines()
    assert line == (f"fjm-codegen: ellipse: {out / 'ellipse'} was generated for slow gains k = 5, C1 = -20 but the "
                    f"config has k = 13.9, C1 = -13.9: regenerate with fjm-codegen generate --config {other} --out {out}")
    # the same folder against the config it came from verifies
    code, stdout, err = run_main(["verify", "--dir", out, "--task", "ellipse", "--task", "angle", "--samples", 50], capsys)
    assert code == 0, err
    assert stdout.startswith("PASS ellipse") and "PASS angle" in stdout

