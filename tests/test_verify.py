"""Verification itself: its states test the law unclipped, and controllers generated from another config are named."""
import dataclasses
import tomllib

import numpy as np
import pytest

from fjm_codegen.cli import main as cli
from fjm_codegen.config import schema as config
from fjm_codegen.codegen import emit
from fjm_codegen.codegen.harness import compile_emitted
from fjm_codegen.check.reference import ReferenceController
from fjm_codegen.check.verify import (FAR_SHARE, SINGULAR_SHARE, TOLERANCE, header_mismatches, sample_states,
                                verify_controller)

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

