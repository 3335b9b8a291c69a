"""The command line as a user runs it."""
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "fjm_codegen", *args], capture_output=True, text=True, cwd=cwd)


def test_generate_and_verify_a_copied_config(tmp_path):
    from fjm_codegen.config.schema import preset_path

    text = preset_path("paper").read_text().replace('x_d  = "0.3*sin(t)"', 'x_d  = "0.25*sin(2*t)"')
    cfg = tmp_path / "my_arm.toml"
    cfg.write_text(text)
    out = tmp_path / "my_gen"
    proc = run("generate", "--config", str(cfg), "--out", str(out), "--task", "ellipse")
    assert proc.returncode == 0, proc.stderr
    header = (out / "ellipse" / "fjm_ellipse.h").read_text()
    assert "x_d(t) = 0.25*sin(2*t)" in header
    assert sorted(p.name for p in out.rglob("*") if p.is_file()) == ["fjm_ellipse.c", "fjm_ellipse.h"]
    proc = run("verify", "--config", str(cfg), "--dir", str(out), "--task", "ellipse", "--samples", "500")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("PASS ellipse")


def test_check_reports_stale_tree(tmp_path):
    out = tmp_path / "gen"
    assert run("generate", "--out", str(out)).returncode == 0
    assert run("generate", "--check", "--out", str(out)).returncode == 0
    target = out / "angle" / "fjm_angle.c"
    target.write_text(target.read_text().replace("0.135", "0.136"))
    proc = run("generate", "--check", "--out", str(out))
    assert proc.returncode == 1
    assert "-    w[" in proc.stdout or "0.136" in proc.stdout
    assert "stale" in proc.stderr


def test_check_says_how_to_regenerate(tmp_path):
    """The stale message ends with the generate command that refreshes the tree; running it makes --check pass."""
    import shlex

    from fjm_codegen.config.schema import preset_path

    cfg = tmp_path / "my arm.toml"  # a space, so the command must be quoted to be pasted
    cfg.write_text(preset_path("paper").read_text().replace("0.3*sin(t)", "0.25*sin(t)"))
    out = tmp_path / "f32"
    check = ["generate", "--check", "--config", str(cfg), "--out", str(out), "--real", "float", "--task", "ellipse"]
    proc = run(*check)
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "is stale" in lines[0]
    command = lines[0].split("commit the result: ", 1)[1]
    expected = ["fjm-codegen", "generate", "--config", str(cfg), "--out", str(out), "--real", "float", "--task",
                "ellipse"]
    assert shlex.split(command) == expected
    assert run(*shlex.split(command)[1:]).returncode == 0
    assert run(*check).returncode == 0
    proc = run("generate", "--check", "--out", str(tmp_path / "none"))
    assert proc.stderr.strip().endswith(f"commit the result: fjm-codegen generate --out {tmp_path / 'none'}")


def test_verify_detects_a_wrong_controller(tmp_path):
    out = tmp_path / "gen"
    assert run("generate", "--out", str(out), "--task", "ellipse").returncode == 0
    target = out / "ellipse" / "fjm_ellipse.c"
    target.write_text(target.read_text().replace("= 0.135;", "= 0.1350001;", 1))
    proc = run("verify", "--dir", str(out), "--task", "ellipse", "--samples", "300")
    assert proc.returncode == 1
    assert proc.stdout.startswith("FAIL ellipse")


BAD_CONFIGS = [
    ("[arm]\nmass=[8,-8]\nlength=[1,1]\ncom=[0.5,0.5]\ninertia=[1,1]\nmotor_inertia=[1,1]\nstiffness=[1,1]\n", "arm.mass[1]"),
    ("[arm]\nmass=[8,8]\nlength=[1,1]\ncom=[0.5,1.5]\ninertia=[1,1]\nmotor_inertia=[1,1]\nstiffness=[1,1]\n", "arm.com[1]"),
    ("[arm]\nmass=[8,8,8]\nlength=[1,1]\ncom=[0.5,0.5]\ninertia=[1,1]\nmotor_inertia=[1,1]\nstiffness=[1,1]\n", "arm.length"),
    ("[arm]\nmas=[8,8]\n", "arm.mas"),
    ("this is not toml", "not valid TOML"),
]


@pytest.mark.parametrize("text, field", BAD_CONFIGS)
def test_bad_config_exits_2_with_one_line(tmp_path, text, field):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    out = tmp_path / "out"
    proc = run("generate", "--config", str(cfg), "--out", str(out))
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and field in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists()


def test_bad_task_gain_and_expression(tmp_path):
    from fjm_codegen.config.schema import preset_path

    base = preset_path("paper").read_text()
    cases = [
        (base.replace("C1 = -20.0 }\nfast = { k = 10.0, C1 = -100.0 }\n\n# Section 4.2", "C1 = 20.0 }\nfast = { k = 10.0, C1 = -100.0 }\n\n# Section 4.2"), "task.angle.slow.C1"),
        (base.replace('"0.3*sin(t)"', '"0.3*sin(t"'), "task.ellipse.x_d"),
        (base.replace('"0.3*sin(t)"', '"0.3*sin(q1)"'), "task.ellipse.x_d"),
        (base.replace('"0.3*sin(t)"', '"0.3*system(t)"'), "task.ellipse.x_d"),
        (base.replace('kind = "end_effector"', 'kind = "end_efector"'), "did you mean 'end_effector'"),
        (base.replace("torque_limit  = 1000.0", "torque_limt = 1000.0"), "did you mean 'torque_limit'"),
    ]
    for text, field in cases:
        cfg = tmp_path / "bad.toml"
        cfg.write_text(text)
        proc = run("generate", "--config", str(cfg), "--out", str(tmp_path / "o"))
        assert proc.returncode == 2, (field, proc.stderr)
        assert field in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    proc = run("generate", "--config", str(tmp_path / "missing.toml"))
    assert proc.returncode == 2 and "does not exist" in proc.stderr
    proc = run("generate", "--task", "nope", "--out", str(tmp_path / "o"))
    assert proc.returncode == 2 and "unknown task 'nope'" in proc.stderr
    assert not (tmp_path / "o").exists()


def test_verify_judges_a_float_build_by_the_float_budget(tmp_path):
    out = tmp_path / "f32"
    assert run("generate", "--real", "float", "--out", str(out), "--task", "ellipse").returncode == 0
    proc = run("verify", "--dir", str(out), "--task", "ellipse", "--samples", "100")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("PASS ellipse") and "float states=100" in proc.stdout
    target = out / "ellipse" / "fjm_ellipse_f.c"
    target.write_text(target.read_text().replace("0.135f", "0.145f", 1))
    proc = run("verify", "--dir", str(out), "--task", "ellipse", "--samples", "100")
    assert proc.returncode == 1 and proc.stdout.startswith("FAIL ellipse")
