"""examples/panda/: the config's format, the URDF fetch script, and the URDF's chain as Pinocchio reads it."""
import importlib.metadata
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from fjm_codegen.config.expressions import parse

ROOT = Path(__file__).resolve().parent.parent
PANDA = ROOT / "examples" / "panda"
SCRIPT = PANDA / "fetch_urdf.py"
JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
Q_REST = np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4])


def _installed(name: str) -> bool:
    try:
        importlib.metadata.distribution(name)
    except importlib.metadata.PackageNotFoundError:
        return False
    return True


needs_data = pytest.mark.skipif(not _installed("example-robot-data"),
                                reason="needs the panda extra (pip install '.[panda]')")


@pytest.fixture(scope="module")
def cfg():
    return tomllib.loads((PANDA / "panda.toml").read_text(encoding="utf-8"))


def _value(expr, **values) -> float:
    """``expr`` at the named values (matched by name: the parser makes its own symbols)."""
    return float(expr.subs({sym: values[sym.name] for sym in expr.free_symbols}))


def test_config_is_the_documented_urdf_arm(cfg):
    arm = cfg["arm"]
    assert set(arm) == {"urdf", "tip", "motor_inertia", "stiffness", "torque_limit", "gravity"}
    assert arm["urdf"] == "panda.urdf" and arm["tip"] == "panda_hand"
    assert arm["motor_inertia"] == [0.4, 0.4, 0.3, 0.3, 0.1, 0.1, 0.1]
    assert arm["stiffness"] == [1.5e4, 1.5e4, 1e4, 1e4, 5e3, 5e3, 5e3]
    assert arm["torque_limit"] == [87.0] * 4 + [12.0] * 3
    assert arm["gravity"] == [0.0, 0.0, -9.81]
    assert not {"mass", "length", "com", "inertia"} & set(arm)  # they come from the URDF


def test_tasks_and_their_expressions(cfg):
    """The joint task and the 3-D circle with the tool axis down; every expression parses with 7 joints."""
    names = {"t", *(f"q{i}" for i in range(1, 8)), *(f"dq{i}" for i in range(1, 8))}
    joints, circle = cfg["task"]["joints"], cfg["task"]["circle"]
    assert joints["kind"] == "joint_angle" and len(joints["q_d"]) == 7
    for text in joints["q_d"]:
        parse(text, {"t"})
    assert circle["kind"] == "end_effector"
    x, y, z = (parse(circle[k], {"t"}).sym for k in ("x_d", "y_d", "z_d"))
    for tv in (0.0, 1.0, 2.5):
        assert _value(x, t=tv) == pytest.approx(0.45 + 0.1 * math.cos(tv), abs=1e-15)
        assert _value(y, t=tv) == pytest.approx(0.1 * math.sin(tv), abs=1e-15)
        assert _value(z, t=tv) == 0.5
    assert circle["tool_axis"] == [0.0, 0.0, 1.0]
    assert [float(parse(a, {"t"}).sym) for a in circle["axis_d"]] == [0.0, 0.0, -1.0]
    # S = -10 (q - q_rest) - 5 q' at a few states, against the formula
    S = [parse(text, names).sym for text in circle["S"]]
    assert len(S) == 7
    rng = np.random.default_rng(1)
    for _ in range(3):
        q, dq = rng.uniform(-2, 2, 7), rng.uniform(-1, 1, 7)
        values = {**{f"q{i + 1}": q[i] for i in range(7)}, **{f"dq{i + 1}": dq[i] for i in range(7)}}
        got = np.array([_value(s, **values) for s in S])
        np.testing.assert_allclose(got, -10 * (q - Q_REST) - 5 * dq, rtol=0, atol=1e-12)


def test_urdf_is_not_committed():
    ignored = subprocess.run(["git", "check-ignore", "-q", str(PANDA / "panda.urdf")], cwd=ROOT)
    assert ignored.returncode == 0
    tracked = subprocess.run(["git", "ls-files", "examples/panda"], cwd=ROOT, capture_output=True, text=True).stdout
    assert "panda.urdf" not in tracked.split()


@needs_data
def test_fetch_script_copies_the_package_urdf(tmp_path):
    out = tmp_path / "panda.urdf"
    run = subprocess.run([sys.executable, str(SCRIPT), "--out", str(out)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert run.stdout.splitlines()[0].startswith("copied: ")
    source = next(f.locate() for f in importlib.metadata.distribution("example-robot-data").files
                  if str(f).endswith("robots/panda_description/urdf/panda.urdf"))
    assert out.read_bytes() == Path(source).read_bytes()
    assert f"7 revolute joints ({', '.join(JOINTS)})" in run.stdout
    assert "panda_finger_joint1 (prismatic)" in run.stdout
    again = subprocess.run([sys.executable, str(SCRIPT), "--out", str(out)], capture_output=True, text=True)
    assert again.returncode == 0 and again.stdout.startswith("up to date: ")


@needs_data
def test_fetch_script_bad_input_is_one_line(tmp_path):
    cases = [(["--out", str(tmp_path / "none" / "p.urdf")], "--out: directory"),
             (["--out", str(tmp_path)], "is a directory"),
             (["--urdf", str(tmp_path / "missing.urdf")], "missing.urdf"),
             (["--out", str(tmp_path / "p.urdf"), "--tip", "panda_gripper"], "no link 'panda_gripper'")]
    (tmp_path / "bad.urdf").write_text("<robot><link")
    cases.append((["--urdf", str(tmp_path / "bad.urdf")], "not XML"))
    for argv, fragment in cases:
        run = subprocess.run([sys.executable, str(SCRIPT), *argv], capture_output=True, text=True)
        lines = run.stderr.strip().splitlines()
        assert run.returncode == 2 and len(lines) == 1 and fragment in lines[0], (argv, run.stderr)


@needs_data
def test_chain_as_pinocchio_reads_it(tmp_path, cfg):
    """Pinocchio (an independent URDF parser) finds 7 revolute joints to panda_hand, limits as the config."""
    pin = pytest.importorskip("pinocchio")
    out = tmp_path / "panda.urdf"
    assert subprocess.run([sys.executable, str(SCRIPT), "--out", str(out)], capture_output=True).returncode == 0
    model = pin.buildModelFromUrdf(str(out))  # kinematics and inertias only: no meshes are opened
    assert model.existFrame("panda_hand")
    frame = model.frames[model.getFrameId("panda_hand")]
    chain, j = [], frame.parentJoint
    while j > 0:
        chain.append(j)
        j = model.parents[j]
    chain.reverse()
    assert [model.names[j] for j in chain] == JOINTS
    assert all(model.joints[j].shortname().startswith("JointModelR") for j in chain)  # revolute
    off = [model.names[j] for j in range(1, model.njoints) if j not in chain]
    assert sorted(off) == ["panda_finger_joint1", "panda_finger_joint2"]
    assert all(model.joints[model.getJointId(n)].shortname().startswith("JointModelP") for n in off)  # prismatic
    # the fingers held at zero: the reduced model has the 7 arm joints, in order, and the hand frame
    reduced = pin.buildReducedModel(model, [model.getJointId(n) for n in off], pin.neutral(model))
    assert reduced.nq == reduced.nv == 7 and list(reduced.names)[1:] == JOINTS
    assert reduced.existFrame("panda_hand")
    np.testing.assert_array_equal(reduced.effortLimit, cfg["arm"]["torque_limit"])
    # the circle lies in reach, hand down: at the rest posture the hand is near z = 0.5 and points down
    data = reduced.createData()
    pin.framesForwardKinematics(reduced, data, Q_REST)
    hand = data.oMf[reduced.getFrameId("panda_hand")]
    assert hand.rotation[:, 2] @ np.array([0.0, 0.0, -1.0]) > 0.999
    assert 0.3 < hand.translation[0] < 0.6 and abs(hand.translation[1]) < 1e-9 and 0.4 < hand.translation[2] < 0.6
