"""URDF arms as a user meets them: the config, bad input through the command line, generate + verify + simulate.

Bad URDF configs exit 2 with one line naming the field or file (each case is
listed in docs/bad_input.md); a small URDF arm (tests/urdf/spatial3.toml) is
generated, compiled and verified against the Pinocchio-based reference, and
simulated in closed loop, ideal and through a loop model.
"""
from __future__ import annotations

import csv
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fjm_codegen.cli import main as cli
from fjm_codegen.config import schema

pytest.importorskip("pinocchio")

ROOT = Path(__file__).resolve().parent.parent
URDF = Path(__file__).parent / "urdf"
SPATIAL3 = (URDF / "spatial3.toml").read_text()
PAPER = schema.preset_path("paper").read_text()


def edit(old: str, new: str, text: str = SPATIAL3) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


#: (case id, config text, extra files {name: text}, fragment of the one stderr line)
CASES = [
    ("urdf_missing", edit('urdf          = "spatial3.urdf"', 'urdf = "nope.urdf"'), {},
     "arm.urdf (nope.urdf): URDF file does not exist"),
    ("urdf_not_xml", edit('urdf          = "spatial3.urdf"', 'urdf = "bad.urdf"'), {"bad.urdf": "robot: no\n"},
     "arm.urdf (bad.urdf): not XML (syntax error: line 1, column 0)"),
    ("urdf_not_robot", edit('urdf          = "spatial3.urdf"', 'urdf = "sdf.urdf"'), {"sdf.urdf": "<sdf/>\n"},
     "arm.urdf (sdf.urdf): not a URDF (its root element is <sdf>, not <robot>)"),
    ("urdf_empty_robot", edit('urdf          = "spatial3.urdf"', 'urdf = "empty.urdf"'),
     {"empty.urdf": '<?xml version="1.0"?>\n<robot name="empty"/>\n'}, "arm.urdf (empty.urdf): not a readable URDF"),
    ("urdf_dangling_joint", edit('urdf          = "spatial3.urdf"', 'urdf = "dangling.urdf"'),
     {"dangling.urdf": '<robot name="d"><link name="a"/><joint name="j" type="revolute"><parent link="a"/>'
                       '<child link="b"/><axis xyz="0 0 1"/></joint></robot>\n'},
     "arm.urdf (dangling.urdf): joint 'j' names the link 'b', which the URDF does not define"),
    ("urdf_no_tip", edit('tip           = "tool_frame"', 'tip = "gripper"'), {},
     "arm.tip: 'gripper' is no link of spatial3.urdf"),
    ("urdf_tip_missing", edit('tip           = "tool_frame"\n', ''), {}, "arm.tip: missing"),
    ("urdf_prismatic_on_chain", edit('tip           = "tool_frame"', 'tip = "finger_link"'), {},
     "arm.urdf (spatial3.urdf): joint 'finger' on the chain to 'finger_link' is prismatic"),
    ("urdf_gravity_scalar", edit("gravity       = [0.0, 0.0, -9.81]", "gravity = 9.81"), {},
     "arm.gravity: must be 3 numbers"),
    ("urdf_gravity_two", edit("gravity       = [0.0, 0.0, -9.81]", "gravity = [0.0, -9.81]"), {},
     "arm.gravity: must be 3 numbers"),
    ("urdf_gravity_text", edit("gravity       = [0.0, 0.0, -9.81]", 'gravity = [0.0, 0.0, "down"]'), {},
     "arm.gravity[2]: must be a number"),
    ("urdf_motor_inertia_length", edit("motor_inertia = [0.05, 0.04, 0.02]", "motor_inertia = [0.05, 0.04]"), {},
     "arm.motor_inertia: has 2 values but the chain to 'tool_frame' has 3 joints"),
    ("urdf_stiffness_length", edit("stiffness     = [5000.0, 4000.0, 2000.0]", "stiffness = [5e3, 4e3, 2e3, 1e3]"),
     {}, "arm.stiffness: has 4 values but the chain to 'tool_frame' has 3 joints"),
    ("urdf_torque_limit_length", edit("torque_limit  = [60.0, 60.0, 20.0]", "torque_limit = [60.0, 60.0]"), {},
     "arm.torque_limit: has 2 values but the chain has 3"),
    ("urdf_friction_length", edit("torque_limit  = [60.0, 60.0, 20.0]",
                                  "torque_limit = [60.0, 60.0, 20.0]\nmotor_viscous = [0.1]"), {},
     "arm.motor_viscous: has 1 values but the chain has 3"),
    ("urdf_with_mass", edit("torque_limit  = [60.0, 60.0, 20.0]", "torque_limit = 60.0\nmass = [1.0, 1.0, 1.0]"),
     {}, "arm.mass: cannot be given with arm.urdf"),
    ("urdf_with_length", edit("torque_limit  = [60.0, 60.0, 20.0]", "torque_limit = 60.0\nlength = [1, 1, 1]"),
     {}, "arm.length: cannot be given with arm.urdf"),
    ("urdf_axis_d_two", edit('axis_d    = ["0", "sin(0.3)", "-cos(0.3)"]', 'axis_d = ["0", "-1"]'), {},
     "task.down.axis_d: must be 3 expressions in t"),
    ("urdf_axis_d_state", edit('axis_d    = ["0", "sin(0.3)", "-cos(0.3)"]', 'axis_d = ["0", "q1", "-1"]'), {},
     "task.down.axis_d[1]"),
    ("urdf_tool_axis_zero", edit("tool_axis = [0.0, 0.0, 1.0]", "tool_axis = [0.0, 0.0, 0.0]"), {},
     "task.down.tool_axis: has zero length"),
    ("urdf_tool_axis_two", edit("tool_axis = [0.0, 0.0, 1.0]", "tool_axis = [0.0, 1.0]"), {},
     "task.down.tool_axis: must be 3 numbers"),
    ("urdf_tool_axis_alone", edit('axis_d    = ["0", "sin(0.3)", "-cos(0.3)"]\n', ""), {},
     "task.down.axis_d: missing (tool_axis and axis_d are given together)"),
    ("urdf_runtime_payload", edit('z_d  = "0.6"', 'z_d  = "0.6"\nruntime = ["payload"]'), {},
     "task.point.runtime: a run-time payload needs a planar arm"),
    ("planar_z_d", PAPER.replace('y_d  = "-0.6*cos(t)"', 'y_d  = "-0.6*cos(t)"\nz_d = "0.2"', 1), {},
     "task.ellipse.z_d: needs a URDF arm"),
    ("planar_tool_axis", PAPER.replace('y_d  = "-0.6*cos(t)"', 'y_d  = "-0.6*cos(t)"\ntool_axis = [0, 0, 1]', 1), {},
     "task.ellipse.tool_axis: needs a URDF arm"),
    ("planar_gravity_vector", PAPER.replace("gravity       = 9.81", "gravity = [0.0, -9.81, 0.0]", 1), {},
     "arm.gravity: a planar arm takes one number"),
]


def write_case(tmp_path: Path, text: str, files: dict) -> Path:
    for name in ("spatial3.urdf", "paper_arm.urdf"):
        shutil.copy(URDF / name, tmp_path / name)
    for name, body in files.items():
        (tmp_path / name).write_text(body)
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    return cfg


@pytest.mark.parametrize("case, text, files, fragment", CASES, ids=[c[0] for c in CASES])
def test_bad_urdf_config(case, text, files, fragment, tmp_path, capsys):
    cfg = write_case(tmp_path, text, files)
    out = tmp_path / "out"
    for argv in (["generate", "--config", cfg, "--out", out], ["verify", "--config", cfg, "--dir", out]):
        capsys.readouterr()
        code = cli.main([str(a) for a in argv])
        err = capsys.readouterr().err
        lines = err.strip().splitlines()
        assert code == 2, err
        assert len(lines) == 1 and lines[0].startswith("fjm-codegen: error: "), err
        assert fragment in lines[0], (fragment, lines[0])
    assert not out.exists()


def test_bad_urdf_cases_are_edits_and_listed():
    """Every case edits a good config, the good ones load, and docs/bad_input.md lists every case id."""
    assert all(text not in (SPATIAL3, PAPER) for _, text, _, _ in CASES)
    schema.load(URDF / "spatial3.toml")
    listed = set(re.findall(r"^\| `([A-Za-z0-9_]+)` \|", (ROOT / "docs" / "bad_input.md").read_text(), flags=re.M))
    assert {c[0] for c in CASES} <= listed, sorted({c[0] for c in CASES} - listed)


def test_not_xml_is_one_line_in_a_real_process(tmp_path):
    """No traceback reaches the terminal: a URDF that is not XML, run as a subprocess."""
    cfg = write_case(tmp_path, CASES[1][1], CASES[1][2])
    proc = subprocess.run([sys.executable, "-m", "fjm_codegen", "generate", "--config", str(cfg), "--out",
                           str(tmp_path / "out")], capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "arm.urdf (bad.urdf)" in proc.stderr


def test_urdf_path_is_relative_to_the_config(tmp_path, monkeypatch):
    """The config finds its URDF beside it whatever the working directory; meshes are never needed."""
    monkeypatch.chdir(tmp_path)
    cfg = schema.load(URDF / "spatial3.toml")
    assert cfg.arm.urdf == "spatial3.urdf" and Path(cfg.arm.urdf_path) == (URDF / "spatial3.urdf").resolve()
    assert cfg.arm.gravity_vector == (0.0, 0.0, -9.81) and cfg.arm.gravity == pytest.approx(9.81)
    assert [j.name for j in cfg.arm.chain.joints] == ["j1", "j2", "j3"]
    assert cfg.task("point").m == 3 and cfg.task("down").m == 5 and cfg.task("angle").m == 3


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("spatial3") / "generated"
    assert cli.main(["generate", "--config", str(URDF / "spatial3.toml"), "--out", str(out)]) == 0
    return out


def test_generate_and_verify_a_urdf_arm(generated, capsys):
    """Every task of the 3-joint URDF arm, compiled, agrees with the Pinocchio-based reference to 1e-9."""
    capsys.readouterr()
    code = cli.main(["verify", "--config", str(URDF / "spatial3.toml"), "--dir", str(generated),
                     "--samples", "1500", "--seed", "3"])
    out = capsys.readouterr().out
    assert code == 0, out
    rows = [line for line in out.splitlines() if line.startswith(("PASS", "FAIL"))]
    assert len(rows) == 3 and all(r.startswith("PASS") for r in rows), out
    for row in rows:
        assert float(re.search(r"max_rel_err=(\S+)", row).group(1)) <= 1e-9


def test_verify_catches_a_wrong_urdf(generated, tmp_path, capsys):
    """The check can fail: one off-diagonal inertia of j2's link changed in the URDF (no summary in the header
    moves) is named by the header's chain digest, and changes the reference's torques far beyond the tolerance."""
    from fjm_codegen.check.reference import ReferenceController

    cfg = write_case(tmp_path, SPATIAL3, {})
    text = (tmp_path / "spatial3.urdf").read_text()
    assert text.count('ixy="0.0005"') == 1
    (tmp_path / "spatial3.urdf").write_text(text.replace('ixy="0.0005"', 'ixy="0.0006"'))
    capsys.readouterr()
    code = cli.main(["verify", "--config", str(cfg), "--dir", str(generated), "--task", "angle", "--samples", "100"])
    err = capsys.readouterr().err
    assert code == 1 and "URDF chain" in err, err
    good, bad = schema.load(URDF / "spatial3.toml"), schema.load(cfg)
    assert good.arm.mass == bad.arm.mass and good.arm.inertia == bad.arm.inertia  # the summaries agree
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-1, 1, (50, 3)), rng.uniform(-2, 2, (50, 3)), np.zeros((50, 6))], axis=1)
    x[:, 6:9] = x[:, :3]
    u_good = ReferenceController(good.arm, good.task("angle"), good.pinv).parts(0.5, x)["u_raw"]
    u_bad = ReferenceController(bad.arm, bad.task("angle"), bad.pinv).parts(0.5, x)["u_raw"]
    assert np.max(np.abs(u_good - u_bad) / np.maximum(1.0, np.abs(u_good))) > 1e-6


def test_header_records_the_3d_task(generated):
    header = (generated / "down" / "fjm_down.h").read_text()
    assert "tool axis [0, 0, 1] along [0, sin(0.3), -cos(0.3)]" in header
    assert "URDF arm spatial3.urdf: chain world to tool_frame, joints j1, j2, j3" in header
    assert "z_d(t) = 0.6" in (generated / "point" / "fjm_point.h").read_text()


def simulate_csv(argv, tmp_path: Path) -> list[dict]:
    path = tmp_path / "run.csv"
    assert cli.main([*argv, "--out", str(path)]) == 0
    with path.open() as f:
        return list(csv.DictReader(f))


def test_simulate_a_urdf_arm_tracks_the_3d_point(tmp_path):
    """The ideal closed loop (CasADi plant from the same chain) brings the tip onto the 3-D circle."""
    rows = simulate_csv(["simulate", "--config", str(URDF / "spatial3.toml"), "--task", "point", "--horizon", "3"],
                        tmp_path)
    last = rows[-1]
    t = float(last["t"])
    q = np.array([float(last[f"q_link_{i}"]) for i in (1, 2, 3)])
    cfg = schema.load(URDF / "spatial3.toml")
    from fjm_codegen.check.reference import end_effector

    tip = end_effector(cfg.arm, q)  # Pinocchio's tip placement at the simulated angles
    want = np.array([0.32 + 0.04 * np.cos(t), 0.2 + 0.04 * np.sin(t), 0.6])
    assert np.linalg.norm(tip - want) < 2e-4, (tip, want)
    # the CSV's error components are the same tip error, in 3-D
    e = np.array([float(last[k]) for k in ("ex", "ey", "ez")])
    assert np.allclose(e, tip - want, atol=1e-9)


def test_simulate_a_urdf_arm_through_a_loop_model(capsys):
    capsys.readouterr()
    code = cli.main(["simulate", "--config", str(URDF / "spatial3.toml"), "--task", "angle", "--horizon", "1",
                     "--loop", "ideal"])
    out = capsys.readouterr().out
    assert code == 0 and "angle uk-loop (loop ideal)" in out and ": ok;" in out, out


@pytest.mark.parametrize("argv, fragment", [
    (["identify", "--log", "run.csv", "--out", "identified.toml"], "--config: identification fits a planar arm's"),
    (["excite", "--out", "excite.toml"], "--config: an excitation is designed for identifying a planar arm's"),
], ids=["urdf_identify", "urdf_excite"])
def test_identification_refuses_a_urdf_arm(argv, fragment, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "run.csv").write_text("t,q_link_1\n0,0\n")
    capsys.readouterr()
    code = cli.main([argv[0], "--config", str(URDF / "spatial3.toml"), *argv[1:]])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and fragment in err, err
    assert not (tmp_path / argv[-1]).exists()


def test_a_derived_config_keeps_finding_its_urdf(tmp_path):
    """tune and excite write a config elsewhere: the relative URDF path is rewritten so that it still loads."""
    from fjm_codegen.config.write import relocate_urdf

    out_dir = tmp_path / "deep" / "er"
    out_dir.mkdir(parents=True)
    text = relocate_urdf(SPATIAL3, URDF, out_dir)
    (out_dir / "tuned.toml").write_text(text)
    cfg = schema.load(out_dir / "tuned.toml")
    assert Path(cfg.arm.urdf_path) == (URDF / "spatial3.urdf").resolve()
    assert relocate_urdf(SPATIAL3, URDF, URDF) == SPATIAL3
    assert relocate_urdf(PAPER, URDF, out_dir) == PAPER


def test_the_urdf_controller_refuses_non_finite_input(generated):
    """A non-finite time or state gives an error status and zero torque; a good state gives status 0."""
    from fjm_codegen.codegen.harness import CompiledController

    ctl = CompiledController(generated / "down", cflags=("-O2", "-Wall", "-Wextra", "-Werror"))
    x = np.concatenate([[0.2, 0.3, -0.2], np.zeros(9)])
    x[6:9] = x[:3]
    status, u = ctl(0.5, x)
    assert status == 0 and np.all(np.isfinite(u)) and np.any(u != 0)
    for t, bad in ((np.nan, x), (0.5, np.where(np.arange(12) == 4, np.inf, x)),
                   (0.5, np.where(np.arange(12) == 10, np.nan, x))):
        status, u = ctl(t, bad)
        assert status != 0 and np.all(u == 0.0), (status, u)


def test_a_payload_on_a_urdf_arm_goes_into_its_urdf(tmp_path, capsys):
    """--payload is refused on a URDF arm (exit 2, one line); a load added to the tip link's inertial data
    in another config's URDF runs as --plant, and changes the run."""
    capsys.readouterr()
    code = cli.main(["simulate", "--config", str(URDF / "spatial3.toml"), "--task", "angle", "--horizon", "0.5",
                     "--payload", "0.5,0.1,0.01"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--payload: a payload on the last link needs a planar arm" in err
    write_case(tmp_path, SPATIAL3, {})
    urdf = (tmp_path / "spatial3.urdf").read_text()
    (tmp_path / "spatial3.urdf").write_text(urdf.replace('<link name="tool_frame"/>', (
        '<link name="tool_frame"><inertial><origin xyz="0 0 0.03"/><mass value="0.2"/>'
        '<inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial></link>')))
    plant = tmp_path / "loaded.toml"
    plant.write_text(SPATIAL3)
    assert schema.load(plant).arm.mass[-1] == pytest.approx(1.2)
    base = simulate_csv(["simulate", "--config", str(URDF / "spatial3.toml"), "--task", "angle", "--horizon", "1"],
                        tmp_path)
    loaded = simulate_csv(["simulate", "--config", str(URDF / "spatial3.toml"), "--task", "angle", "--horizon", "1",
                           "--plant", str(plant)], tmp_path)
    q_base = np.array([float(base[-1][f"q_link_{i}"]) for i in (1, 2, 3)])
    q_loaded = np.array([float(loaded[-1][f"q_link_{i}"]) for i in (1, 2, 3)])
    assert 1e-6 < np.max(np.abs(q_base - q_loaded)) < 0.05
