"""Bad input of every kind: exit code 2, one line on stderr naming the field, nothing written.

Each case edits the paper preset (or writes a config from scratch), runs the
command line in-process and checks three things: the exit code is 2, stderr
is exactly one line that names the offending field, expression or argument,
and the output directory is byte-for-byte what it was before (hashed). Cases
that tests/test_cli.py already covers are not repeated here. A few cases run
as real subprocesses to show that no traceback reaches the terminal.

docs/bad_input.md lists every case id with what it gets; a test below keeps
that table and this file in step.
"""
from __future__ import annotations

import hashlib
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fjm_codegen.cli import main as cli
from fjm_codegen.config.schema import preset_path

ROOT = Path(__file__).resolve().parent.parent
PAPER = preset_path("paper").read_text()
ARM_ONLY = PAPER.split("# Section 4.1")[0]


def edit(old: str, new: str, text: str = PAPER) -> str:
    """The preset with ``old`` replaced once by ``new`` (``old`` must occur)."""
    assert text.count(old) >= 1, old
    return text.replace(old, new, 1)


def with_task(body: str) -> str:
    """The preset's arm and pinv tables plus one task table ``[task.bad]``."""
    return ARM_ONLY + "[task.bad]\n" + body + "\n"


ANGLE = 'kind = "joint_angle"\nq_d = ["0.2", "0.3"]\nslow = { k = 5.0, C1 = -20.0 }\nfast = { k = 10.0, C1 = -100.0 }'
RAW = ('kind = "raw"\nA = [["1", "0"]]\nc = ["-4*(q1 - sin(t))"]\n'
       'slow = { k = 4.0, C1 = -20.0 }\nfast = { k = 10.0, C1 = -100.0 }')


def angle(old: str, new: str) -> str:
    return with_task(edit(old, new, ANGLE))


def raw(old: str, new: str) -> str:
    return with_task(edit(old, new, RAW))


TRACK = ('kind = "end_effector"\ninputs = ["px", "py"]\nruntime = ["gains"]\nx_d = "px"\ny_d = "py"\n'
         'slow = { k = 5.0, C1 = -20.0 }\nfast = { k = 10.0, C1 = -100.0 }')


def track(old: str, new: str) -> str:
    """An end-effector task following run-time inputs px, py, with ``old`` replaced by ``new``."""
    return with_task(edit(old, new, TRACK))


def x_d(expression: str) -> str:
    """The ellipse task with ``x_d`` replaced by ``expression`` (TOML basic-string escapes apply)."""
    return edit('x_d  = "0.3*sin(t)"', f'x_d  = "{expression}"')


# (id, config text, fragment that stderr must contain)
CONFIG_CASES = [
    # physically impossible values
    ("mass_zero", edit("mass          = [8.0, 8.0]", "mass = [0.0, 8.0]"), "arm.mass[0]: must be positive"),
    ("length_negative", edit("length        = [0.6, 0.6]", "length = [0.6, -0.6]"), "arm.length[1]: must be positive"),
    ("length_zero", edit("length        = [0.6, 0.6]", "length = [0, 0.6]"), "arm.length[0]"),
    ("inertia_zero", edit("inertia       = [0.72, 0.72]", "inertia = [0.72, 0]"), "arm.inertia[1]: must be positive"),
    ("inertia_negative", edit("inertia       = [0.72, 0.72]", "inertia = [-0.72, 0.72]"), "arm.inertia[0]"),
    ("motor_inertia_zero", edit("motor_inertia = [0.135, 0.15]", "motor_inertia = [0.135, 0.0]"),
     "arm.motor_inertia[1]: must be positive"),
    ("motor_inertia_negative", edit("motor_inertia = [0.135, 0.15]", "motor_inertia = [-1, 0.15]"),
     "arm.motor_inertia[0]"),
    ("stiffness_zero", edit("stiffness     = [10000.0, 10000.0]", "stiffness = [10000.0, 0]"),
     "arm.stiffness[1]: must be positive"),
    ("stiffness_negative", edit("stiffness     = [10000.0, 10000.0]", "stiffness = [-1e4, 1e4]"), "arm.stiffness[0]"),
    ("com_negative", edit("com           = [0.3, 0.3]", "com = [-0.01, 0.3]"), "arm.com[0]: centre of mass -0.01 m lies outside"),
    ("com_beyond_tip", edit("com           = [0.3, 0.3]", "com = [0.61, 0.3]"), "arm.com[0]"),
    ("torque_limit_negative", edit("torque_limit  = 1000.0", "torque_limit = -1000.0"), "arm.torque_limit: must be positive"),
    ("torque_limit_zero", edit("torque_limit  = 1000.0", "torque_limit = 0"), "arm.torque_limit"),
    ("torque_limit_list_too_short", edit("torque_limit  = 1000.0", "torque_limit = [1000.0]"),
     "arm.torque_limit: has 1 values but arm.mass has 2"),
    ("torque_limit_list_empty", edit("torque_limit  = 1000.0", "torque_limit = []"),
     "arm.torque_limit: has 0 values but arm.mass has 2"),
    ("torque_limit_list_zero", edit("torque_limit  = 1000.0", "torque_limit = [1000.0, 0]"),
     "arm.torque_limit[1]: must be positive, got 0"),
    ("torque_limit_list_negative", edit("torque_limit  = 1000.0", "torque_limit = [-5.0, 1000.0]"),
     "arm.torque_limit[0]: must be positive, got -5"),
    ("torque_limit_list_string", edit("torque_limit  = 1000.0", 'torque_limit = [1000.0, "500"]'),
     "arm.torque_limit[1]: must be a number, got '500'"),
    ("torque_limit_list_nan", edit("torque_limit  = 1000.0", "torque_limit = [nan, 1000.0]"),
     "arm.torque_limit[0]: must be finite"),
    ("torque_limit_string", edit("torque_limit  = 1000.0", 'torque_limit = "1000"'),
     "arm.torque_limit: must be a number or a list with one number per link"),
    ("gravity_negative", edit("gravity       = 9.81", "gravity = -9.81"), "arm.gravity: must be >= 0"),
    # friction and damping (optional, default 0)
    ("friction_negative", edit("gravity       = 9.81", "gravity = 9.81\nmotor_viscous = [1.0, -0.5]"),
     "arm.motor_viscous[1]: must be >= 0, got -0.5"),
    ("friction_wrong_length", edit("gravity       = 9.81", "gravity = 9.81\nmotor_coulomb = [1.0]"),
     "arm.motor_coulomb: has 1 values but arm.mass has 2"),
    ("friction_not_list", edit("gravity       = 9.81", "gravity = 9.81\njoint_damping = 0.5"),
     "arm.joint_damping: must be a list with one value per link"),
    ("excite_angle_limit_negative", PAPER + "\n[excite]\nangle_limit = -1.0\n",
     "excite.angle_limit: must be positive (rad), got -1"),
    ("excite_rate_limit_wrong_length", PAPER + "\n[excite]\nrate_limit = [1.0]\n",
     "excite.rate_limit: has 1 values but arm.mass has 2"),
    ("excite_key_unknown", PAPER + "\n[excite]\nangle_limits = 1.0\n",
     "excite.angle_limits: unknown key 'angle_limits' (did you mean 'angle_limit'?)"),
    ("coulomb_smoothing_zero", edit("gravity       = 9.81", "gravity = 9.81\ncoulomb_smoothing = 0"),
     "arm.coulomb_smoothing: must be positive (rad/s), got 0"),
    ("value_nan", edit("mass          = [8.0, 8.0]", "mass = [nan, 8.0]"), "arm.mass[0]: must be finite"),
    ("value_inf", edit("stiffness     = [10000.0, 10000.0]", "stiffness = [inf, 1e4]"), "arm.stiffness[0]: must be finite"),
    ("value_huge", edit("stiffness     = [10000.0, 10000.0]", "stiffness = [1e13, 1e4]"), "arm.stiffness[0]: magnitude"),
    ("value_int_beyond_double", edit("mass          = [8.0, 8.0]", "mass = [8, 1" + "0" * 400 + "]"), "arm.mass[1]: must be finite"),
    ("value_string", edit("mass          = [8.0, 8.0]", 'mass = ["8", 8.0]'), "arm.mass[0]: must be a number"),
    ("value_bool", edit("length        = [0.6, 0.6]", "length = [0.6, true]"), "arm.length[1]: must be a number"),
    ("value_nested_list", edit("mass          = [8.0, 8.0]", "mass = [[8.0], 8.0]"), "arm.mass[0]: must be a number"),
    ("list_scalar", edit("mass          = [8.0, 8.0]", "mass = 8.0"), "arm.mass: must be a non-empty list"),
    ("list_empty", edit("inertia       = [0.72, 0.72]", "inertia = []"), "arm.inertia: must be a non-empty list"),
    ("arm_key_missing", edit("stiffness     = [10000.0, 10000.0]", ""), "arm.stiffness: missing"),
    ("arm_missing", PAPER.replace("[arm]", "[arm_]"), "arm_: unknown key 'arm_' (did you mean 'arm'?)"),
    ("arm_not_table", "arm = 3\n[task.bad]\n" + ANGLE, "arm: must be a table"),
    # unknown keys, with a hint
    ("top_key_typo", PAPER.replace("[task.", "[tasks.", 1), "tasks: unknown key 'tasks' (did you mean 'task'?)"),
    ("pinv_key_typo", edit("rcond  = 1e-10", "rcnd = 1e-10"), "pinv.rcnd: unknown key 'rcnd' (did you mean 'rcond'?)"),
    ("task_key_typo", angle("q_d = ", "qd = "), "task.bad.qd: unknown key 'qd' (did you mean 'q_d'?)"),
    ("gain_key_typo", angle("slow = { k = 5.0, C1", "slow = { k = 5.0, c1"), "task.bad.slow.c1: unknown key 'c1' (did you mean 'C1'?)"),
    ("pinv_method_typo", edit('method = "svd"', 'method = "svdd"'), "pinv.method: unknown method 'svdd' (did you mean 'svd'?)"),
    ("fast_law_typo", angle('kind = "joint_angle"', 'kind = "joint_angle"\nfast_law = "corected"'),
     "task.bad.fast_law: unknown fast law 'corected' (did you mean 'corrected'?)"),
    ("key_of_other_kind", angle('kind = "joint_angle"', 'kind = "joint_angle"\nx_d = "t"'), "task.bad.x_d: unknown key 'x_d'"),
    # lists of unequal length across links
    ("com_too_short", edit("com           = [0.3, 0.3]", "com = [0.3]"), "arm.com: has 1 values but arm.mass has 2"),
    ("stiffness_too_long", edit("stiffness     = [10000.0, 10000.0]", "stiffness = [1e4, 1e4, 1e4]"),
     "arm.stiffness: has 3 values but arm.mass has 2"),
    # missing tasks and task fields
    ("no_tasks", ARM_ONLY, "task: missing"),
    ("empty_task_table", ARM_ONLY + "[task]\n", "task: at least one [task.NAME] table is required"),
    ("task_not_table", ARM_ONLY.replace("[arm]", "task = 3\n[arm]"), "task: must be a table"),
    ("task_entry_not_table", ARM_ONLY + "[task]\nbad = 3\n", "task.bad: must be a table"),
    ("task_name_upper", ARM_ONLY + "[task.Bad]\n" + ANGLE, "task.Bad: task names must be lower-case C identifiers"),
    ("task_name_digit", ARM_ONLY + '[task."1st"]\n' + ANGLE, "task.1st: task names must be lower-case"),
    ("kind_missing", angle('kind = "joint_angle"\n', ""), "task.bad.kind: missing"),
    ("q_d_missing", angle('q_d = ["0.2", "0.3"]\n', ""), "task.bad.q_d: missing (a joint_angle task needs q_d)"),
    ("y_d_missing", edit('y_d  = "-0.6*cos(t)"\n', ""), "task.ellipse.y_d: missing"),
    ("slow_missing", angle("slow = { k = 5.0, C1 = -20.0 }\n", ""), "task.bad.slow: missing"),
    ("gains_not_table", angle("slow = { k = 5.0, C1 = -20.0 }", "slow = -20.0"), "task.bad.slow: must be a table with k and C1"),
    ("C1_missing", angle("fast = { k = 10.0, C1 = -100.0 }", "fast = { k = 10.0 }"), "task.bad.fast.C1: missing"),
    ("k_missing", angle("fast = { k = 10.0, C1 = -100.0 }", "fast = { C1 = -100.0 }"), "task.bad.fast.k: missing"),
    # wrong gain signs (C1 < 0 is what makes the violation decay, eq. 34)
    ("C1_zero", angle("C1 = -20.0", "C1 = 0.0"), "task.bad.slow.C1: must be negative for the violation to decay (eq. 34)"),
    ("fast_C1_positive", angle("C1 = -100.0", "C1 = 100.0"), "task.bad.fast.C1: must be negative"),
    ("velocity_fast_C1_positive", edit("fast = { k = 10.0, C1 = -100.0 }\n\n# Section 4.3", "fast = { k = 10.0, C1 = 1.0 }\n\n# Section 4.3"),
     "task.velocity.fast.C1: must be negative"),
    ("k_zero", angle("k = 10.0", "k = 0"), "task.bad.fast.k: must be positive"),
    ("k_negative", angle("k = 5.0", "k = -5.0"), "task.bad.slow.k: must be positive"),
    ("velocity_k_negative", edit("slow = { C1 = -20.0 }", "slow = { k = -1.0, C1 = -20.0 }"), "task.velocity.slow.k: must be positive"),
    ("gain_not_number", angle("C1 = -20.0", 'C1 = "-20"'), "task.bad.slow.C1: must be a number"),
    ("gain_huge", angle("k = 10.0", "k = 1e15"), "task.bad.fast.k: magnitude"),
    # pseudo-inverse options
    ("rcond_zero", edit("rcond  = 1e-10", "rcond = 0.0"), "pinv.rcond: must lie in [1e-15, 1)"),
    ("rcond_one", edit("rcond  = 1e-10", "rcond = 1.0"), "pinv.rcond"),
    ("damping_zero", edit("damping = 1e-2", "damping = 0.0"), "pinv.damping: must be at least 1e-15"),
    ("sweeps_negative", edit("damping = 1e-2", "damping = 1e-2\nsweeps = -1"), "pinv.sweeps: must be an integer in 0..30"),
    ("sweeps_fraction", edit("damping = 1e-2", "damping = 1e-2\nsweeps = 2.5"), "pinv.sweeps"),
    ("pinv_not_table", ARM_ONLY.split("[pinv]")[0].replace("[arm]", "pinv = 1\n[arm]") + "[task.bad]\n" + ANGLE,
     "pinv: must be a table"),
    # expressions: unparseable, unknown symbols, functions outside the allow-list, never evaluated
    ("expr_unparseable", x_d("0.3*"), "task.ellipse.x_d: cannot parse '0.3*'"),
    ("expr_unbalanced", angle('"0.3"', '"(0.3"'), "task.bad.q_d[1]: cannot parse"),
    ("expr_empty", angle('"0.2"', '"  "'), "task.bad.q_d[0]: empty expression"),
    ("expr_not_string", angle('"0.2"', "true"), "task.bad.q_d[0]: expected a string expression, got bool"),
    ("expr_list_not_list", angle('q_d = ["0.2", "0.3"]', 'q_d = "0.2"'), "task.bad.q_d: must be a non-empty list"),
    ("expr_unknown_symbol", angle('"0.3"', '"0.3*x"'), "task.bad.q_d[1]: '0.3*x': unknown symbol 'x' (allowed: t)"),
    ("expr_state_in_reference", angle('"0.3"', '"dq1"'), "task.bad.q_d[1]: 'dq1': unknown symbol 'dq1'"),
    ("raw_symbol_beyond_links", raw('"-4*(q1 - sin(t))"', '"-4*(q3 - sin(t))"'), "task.bad.c[0]: '-4*(q3 - sin(t))': unknown symbol 'q3'"),
    ("expr_eval", x_d("eval('1')"), "task.ellipse.x_d: \"eval('1')\": function 'eval' is not allowed"),
    ("expr_import", x_d("__import__('os').getcwd()"), "task.ellipse.x_d"),
    ("expr_attribute", x_d("t.real"), "task.ellipse.x_d: 't.real': 't.real' is not an allowed expression"),
    ("expr_dunder_name", x_d("__builtins__"), "unknown symbol '__builtins__'"),
    ("expr_lambda", x_d("(lambda: 1)()"), "task.ellipse.x_d"),
    ("expr_comparison", x_d("t > 1"), "'t > 1' is not an allowed expression"),
    ("expr_conditional", x_d("1 if t else 0"), "is not an allowed expression"),
    ("expr_string_constant", x_d("'abc'"), "only numbers are allowed as constants"),
    ("expr_complex_literal", x_d("2j*t"), "only numbers are allowed as constants"),
    ("expr_keyword_argument", x_d("sin(x=t)"), "keyword arguments are not allowed"),
    ("expr_wrong_arity", x_d("atan2(t)"), "atan2 takes 2 argument(s)"),
    ("expr_division_by_zero", x_d("t/0"), "task.ellipse.x_d: 't/0' is not finite"),
    ("expr_power_tower", x_d("9**9**9*t"), "task.ellipse.x_d: '9**9**9*t': the power 9**387420489 is out of the range"),
    ("expr_overflowing_constant", x_d("exp(1000)*t"), "has a constant that is not a finite double (it evaluates to inf)"),
    ("expr_nan_constant", x_d("asin(2)*t"), "has a constant that is not a finite double (it evaluates to nan)"),
    ("expr_complex_value", x_d("log(-1) + t"), "has a constant that is not a finite double (it evaluates to nan)"),
    ("expr_complex_power", x_d("(-1)**0.5*t"), "has a complex (non-real) value"),
    ("expr_slow_for_sympy", x_d("asin(atan2(acos(pi), acos(pi)))*t"), "(it evaluates to nan)"),
    ("expr_zero_over_zero", x_d("0.0/0.0 + t"), "is not finite (it divides by zero)"),
    ("expr_power_of_huge_exp", x_d("2^exp(1e308)*t"), "has a constant that is not a finite double"),
    ("expr_nan_inside_sympy", x_d("atan2((t/pi)/0.0, cosh(t))"), "is not finite (it divides by zero)"),
    ("expr_float_zero_power", x_d("0.0**-1*t"), "is not finite"),
    ("expr_huge_integer", x_d("1" + "0" * 400), "too large for a double"),
    ("expr_deep_nesting", x_d("-" * 500 + "t"), "nested more than 100 levels deep"),
    ("expr_deep_parentheses", x_d("(" * 300 + "t" + ")" * 300), "task.ellipse.x_d: cannot parse"),
    ("expr_too_long", x_d("+".join(["t"] * 1100)), "expression longer than 2000 characters"),
    ("expr_null_byte", x_d("t\\u0000"), "task.ellipse.x_d: cannot parse"),
    ("expr_number_nan", angle('"0.2"', "nan"), "task.bad.q_d[0]: the number 'nan' is not a finite double"),
    # constraint dimension mismatches
    ("q_d_too_long", angle('q_d = ["0.2", "0.3"]', 'q_d = ["0.2", "0.3", "0.1"]'), "task.bad.q_d: has 3 entries, expected 2"),
    ("dq_d_too_short", edit('dq_d = ["-sin(t)", "cos(t)"]', 'dq_d = ["-sin(t)"]'), "task.velocity.dq_d: has 1 entries, expected 2"),
    ("raw_rows_vs_c", raw('c = ["-4*(q1 - sin(t))"]', 'c = ["0", "1"]'), "task.bad.A: has 1 rows but c has 2"),
    ("raw_row_length", raw('A = [["1", "0"]]', 'A = [["1", "0", "1"]]'), "task.bad.A[0]: has 3 entries, expected 2"),
    ("raw_A_not_rows", raw('A = [["1", "0"]]', 'A = ["1", "0"]'), "task.bad.A"),
    ("raw_A_scalar", raw('A = [["1", "0"]]', 'A = "1"'), "task.bad.A: has no rows but c has 1"),
    ("S_wrong_length", angle('kind = "joint_angle"', 'kind = "joint_angle"\nS = ["0"]'), "task.bad.S: has 1 entries, expected 2"),
    # run-time inputs and parameters (inputs = [...], runtime = [...])
    ("input_is_t", track('inputs = ["px", "py"]', 'inputs = ["px", "t"]'), "task.bad.inputs[1]: 't' is the time or a state"),
    ("input_is_state", track('inputs = ["px", "py"]', 'inputs = ["q1", "py"]'), "task.bad.inputs[0]: 'q1' is the time or a state"),
    ("input_is_state_beyond_links", track('inputs = ["px", "py"]', 'inputs = ["px", "dq7"]'), "task.bad.inputs[1]: 'dq7' is the time or a state"),
    ("input_is_function", track('inputs = ["px", "py"]', 'inputs = ["px", "sin"]'), "task.bad.inputs[1]: 'sin' is a function or constant"),
    ("input_is_constant", track('inputs = ["px", "py"]', 'inputs = ["pi", "py"]'), "task.bad.inputs[0]: 'pi' is a function or constant"),
    ("input_twice", track('inputs = ["px", "py"]', 'inputs = ["px", "px"]'), "task.bad.inputs[1]: 'px' is declared twice"),
    ("input_case_twin", track('inputs = ["px", "py"]', 'inputs = ["px", "PX"]'), "task.bad.inputs[1]: 'PX' and 'px' differ only in case"),
    ("input_derivative_slot", track('inputs = ["px", "py"]', 'inputs = ["px", "px_dot"]'), "task.bad.inputs[1]: 'px_dot' clashes with the derivative slot"),
    ("input_not_name", track('inputs = ["px", "py"]', 'inputs = ["px", "2y"]'), "task.bad.inputs[1]: '2y' is not a name"),
    ("inputs_not_list", track('inputs = ["px", "py"]', 'inputs = "px"'), "task.bad.inputs: must be a list of names"),
    ("input_undeclared", track('inputs = ["px", "py"]', 'inputs = ["px"]'), "task.bad.y_d: 'py': unknown symbol 'py' (allowed: px, t)"),
    ("input_without_inputs", x_d("px"), "task.ellipse.x_d: 'px': unknown symbol 'px' (allowed: t)"),
    ("runtime_unknown", track('runtime = ["gains"]', 'runtime = ["gain"]'), "task.bad.runtime[0]: unknown runtime entry 'gain' (did you mean 'gains'?)"),
    ("runtime_twice", track('runtime = ["gains"]', 'runtime = ["gains", "gains"]'), "task.bad.runtime[1]: 'gains' is declared twice"),
    ("runtime_not_list", track('runtime = ["gains"]', 'runtime = "gains"'), "task.bad.runtime: must be a list drawn from gains, payload"),
    # files that are not configs
    ("empty_file", "", "arm: missing"),
    ("not_toml", "[arm\nmass = 1", "not valid TOML"),
    ("duplicate_key", edit("gravity       = 9.81", "gravity = 9.81\ngravity = 9.0"), "not valid TOML"),
]


def tree_hash(root: Path) -> str:
    """Hash of every path, file mode and file content under ``root`` ('absent' if it does not exist)."""
    if not root.exists():
        return "absent"
    h = hashlib.sha256()
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root).as_posix()
        h.update(f"{rel}\0{path.stat().st_mode:o}\0".encode())
        if path.is_file():
            h.update(path.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def good_tree(tmp_path_factory) -> Path:
    """A generated tree of the paper preset, copied into each test's --out."""
    out = tmp_path_factory.mktemp("good") / "generated"
    assert cli.main(["generate", "--out", str(out)]) == 0
    return out


@pytest.fixture
def out_dir(tmp_path, good_tree) -> Path:
    out = tmp_path / "out"
    shutil.copytree(good_tree, out)
    return out


def run_main(argv, capsys) -> tuple[int, str]:
    capsys.readouterr()
    code = cli.main([str(a) for a in argv])
    return code, capsys.readouterr().err


def assert_one_line(code: int, err: str, fragment: str) -> None:
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1, err
    assert lines[0].startswith("fjm-codegen: error: "), err
    assert fragment in lines[0], (fragment, lines[0])


@pytest.mark.parametrize("case, text, fragment", CONFIG_CASES, ids=[c[0] for c in CONFIG_CASES])
def test_bad_config(case, text, fragment, tmp_path, out_dir, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text, encoding="utf-8")
    before = tree_hash(out_dir)
    code, err = run_main(["generate", "--config", cfg, "--out", out_dir], capsys)
    assert_one_line(code, err, fragment)
    assert tree_hash(out_dir) == before
    fresh = tmp_path / "fresh"
    code, err = run_main(["generate", "--config", cfg, "--out", fresh], capsys)
    assert code == 2 and not fresh.exists()
    code, err = run_main(["verify", "--config", cfg, "--dir", out_dir, "--samples", 10], capsys)
    assert_one_line(code, err, fragment)


def test_config_cases_are_real_edits():
    """Every case differs from the preset, and the unedited preset is accepted."""
    from fjm_codegen.config import schema as config

    config.from_dict(__import__("tomllib").loads(PAPER))
    assert all(text != PAPER for _, text, _ in CONFIG_CASES)
    assert len({c[0] for c in CONFIG_CASES}) == len(CONFIG_CASES)


# ---------------------------------------------------------------- files


def test_config_is_a_directory(tmp_path, out_dir, capsys):
    before = tree_hash(out_dir)
    code, err = run_main(["generate", "--config", tmp_path, "--out", out_dir], capsys)
    assert_one_line(code, err, "cannot read config file (IsADirectoryError)")
    assert tree_hash(out_dir) == before


def test_config_is_not_utf8(tmp_path, out_dir, capsys):
    cfg = tmp_path / "latin1.toml"
    cfg.write_bytes(PAPER.replace("# Copy", "# Caf\u00e9 copy").encode("latin-1"))
    code, err = run_main(["generate", "--config", cfg, "--out", out_dir], capsys)
    assert_one_line(code, err, "cannot read config file (UnicodeDecodeError)")


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root reads files whatever their mode")
def test_config_is_unreadable(tmp_path, out_dir, capsys):
    cfg = tmp_path / "secret.toml"
    cfg.write_text(PAPER)
    cfg.chmod(0)
    code, err = run_main(["generate", "--config", cfg, "--out", out_dir], capsys)
    assert_one_line(code, err, "cannot read config file (PermissionError)")


# ---------------------------------------------------------------- command-line arguments

ARG_CASES = [
    ("no_subcommand", [], "the following arguments are required: command"),
    ("unknown_subcommand", ["generat"], "invalid choice: 'generat'"),
    ("unknown_option", ["generate", "--outt", "x"], "unrecognized arguments: --outt"),
    ("real_unknown", ["generate", "--real", "half"], "argument --real: invalid choice: 'half'"),
    ("fast_law_unknown", ["generate", "--fast-law", "fast"], "argument --fast-law: invalid choice: 'fast'"),
    ("task_unknown_did_you_mean", ["generate", "--task", "elipse"], "unknown task 'elipse' (did you mean 'ellipse'?)"),
    ("samples_zero", ["verify", "--samples", "0"], "argument --samples: must be positive, got 0"),
    ("samples_negative", ["verify", "--samples", "-5"], "argument --samples"),
    ("samples_not_number", ["verify", "--samples", "many"], "argument --samples: expected a whole number, got 'many'"),
    ("seed_not_number", ["verify", "--seed", "x1"], "argument --seed: invalid int value: 'x1'"),
    ("option_missing_value", ["verify", "--dir"], "argument --dir: expected one argument"),
    ("seed_negative", ["verify", "--seed", "-1"], "--seed: must be >= 0, got -1"),
    ("generate_loop_unknown", ["generate", "--loop", "fcii"], "--loop: unknown loop 'fcii' (did you mean 'fci'?)"),
    ("samples_too_many", ["verify", "--samples", "1000000000"], "--samples: at most 10000000"),
]


@pytest.mark.parametrize("case, argv, fragment", ARG_CASES, ids=[c[0] for c in ARG_CASES])
def test_bad_arguments(case, argv, fragment, out_dir, capsys):
    before = tree_hash(out_dir)
    code, err = run_main(argv, capsys)
    assert_one_line(code, err, fragment)
    assert tree_hash(out_dir) == before


def test_out_is_a_file(tmp_path, capsys):
    target = tmp_path / "generated"
    target.write_text("not a directory")
    code, err = run_main(["generate", "--out", target], capsys)
    assert_one_line(code, err, f"--out: {target} exists and is not a directory")
    assert target.read_text() == "not a directory"
    code, err = run_main(["generate", "--out", target / "sub"], capsys)
    assert_one_line(code, err, "--out: cannot write")
    assert target.read_text() == "not a directory"


def test_out_with_a_file_where_a_task_directory_goes(out_dir, capsys):
    """All or nothing: the blocked task stops the run before any other task's files change."""
    shutil.rmtree(out_dir / "velocity")
    (out_dir / "velocity").write_text("in the way")
    for f in (out_dir / "angle").iterdir():
        f.write_text("old")  # stale, so a partial write would show
    before = tree_hash(out_dir)
    code, err = run_main(["generate", "--out", out_dir], capsys)
    assert_one_line(code, err, "--out: cannot write")
    assert "velocity" in err
    assert tree_hash(out_dir) == before


def test_out_with_a_directory_where_a_file_goes(out_dir, capsys):
    (out_dir / "ellipse" / "fjm_ellipse.h").unlink()
    (out_dir / "ellipse" / "fjm_ellipse.h").mkdir()
    (out_dir / "angle" / "fjm_angle.c").write_text("old")
    before = tree_hash(out_dir)
    code, err = run_main(["generate", "--out", out_dir], capsys)
    assert_one_line(code, err, "fjm_ellipse.h: Is a directory")
    assert tree_hash(out_dir) == before
    code, err = run_main(["generate", "--check", "--out", out_dir], capsys)
    assert code == 1  # stale, reported as a diff rather than a crash


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root writes whatever the mode")
def test_out_is_read_only(out_dir, capsys):
    (out_dir / "angle" / "fjm_angle.c").write_text("old")
    (out_dir / "angle").chmod(0o555)
    try:
        before = tree_hash(out_dir)
        code, err = run_main(["generate", "--out", out_dir], capsys)
        assert_one_line(code, err, "--out: cannot write")
        assert tree_hash(out_dir) == before
    finally:
        (out_dir / "angle").chmod(0o755)


def test_verify_dir_missing_or_a_file(tmp_path, capsys):
    code, err = run_main(["verify", "--dir", tmp_path / "none"], capsys)
    assert_one_line(code, err, "--dir: ")
    (tmp_path / "f").write_text("x")
    code, err = run_main(["verify", "--dir", tmp_path / "f"], capsys)
    assert_one_line(code, err, "is not a directory")


def test_verify_controller_that_does_not_compile(out_dir, capsys):
    src = out_dir / "angle" / "fjm_angle.c"
    src.write_text(src.read_text() + "\nthis is not C\n")
    code, err = run_main(["verify", "--dir", out_dir, "--task", "angle", "--samples", 10], capsys)
    assert_one_line(code, err, "angle: the controller does not compile: ")
    assert "error" in err


def test_verify_foreign_header(out_dir, capsys):
    (out_dir / "velocity" / "fjm_velocity.h").write_text("/* something else */\n")
    code, err = run_main(["verify", "--dir", out_dir, "--task", "velocity", "--samples", 10], capsys)
    assert_one_line(code, err, "velocity: not a fjm-codegen controller header")


def test_verify_controller_for_another_arm(tmp_path, out_dir, capsys):
    """A 3-link config with a task named like a 2-link controller on disk.

    Not bad input but a failed verification (exit 1): the controller on disk
    is stale for this config, as ``generate --check`` would say.
    """
    three = preset_path("three_link").read_text().replace("[task.circle]", "[task.angle]")
    cfg = tmp_path / "three.toml"
    cfg.write_text(three)
    before = tree_hash(out_dir)
    code, err = run_main(["verify", "--config", cfg, "--dir", out_dir, "--task", "angle", "--samples", 10], capsys)
    lines = err.strip().splitlines()
    assert code == 1 and len(lines) == 1, err
    assert lines[0].startswith(f"fjm-codegen: angle: {out_dir / 'angle'} was generated for a 2-link arm but the "
                               "config has 3 links"), lines[0]
    assert lines[0].endswith(f": regenerate with fjm-codegen generate --config {cfg} --out {out_dir}"), lines[0]
    assert tree_hash(out_dir) == before


def test_verify_without_a_compiler(out_dir, capsys, monkeypatch):
    monkeypatch.setenv("CC", "no-such-cc")
    code, err = run_main(["verify", "--dir", out_dir, "--task", "angle", "--samples", 10], capsys)
    assert_one_line(code, err, "$CC: the C compiler 'no-such-cc' cannot be run")


def test_float_constant_out_of_range_names_the_task(tmp_path, out_dir, capsys):
    """1e-50 is a double but flushes to zero in float: the printer refuses it, the CLI names the task."""
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(x_d("1e-50*t + 0.3*sin(t)"))
    before = tree_hash(out_dir)
    code, err = run_main(["generate", "--config", cfg, "--out", out_dir, "--real", "float"], capsys)
    assert_one_line(code, err, "task.ellipse: constant 1e-50 is not representable as float")
    assert tree_hash(out_dir) == before


def test_disk_full_while_staging_leaves_the_tree_as_it_was(out_dir, capsys, monkeypatch):
    """Fault injection: the third staged file cannot be written (ENOSPC)."""
    import errno
    import tempfile

    from fjm_codegen.codegen import emit

    for f in out_dir.rglob("fjm_*"):
        f.write_text("old")  # every file must be rewritten
    before = tree_hash(out_dir)
    real_mkstemp, calls = tempfile.mkstemp, []

    def failing_mkstemp(*args, **kwargs):
        calls.append(kwargs.get("dir"))
        if len(calls) == 3:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(kwargs.get("dir")))
        return real_mkstemp(*args, **kwargs)

    monkeypatch.setattr(emit.tempfile, "mkstemp", failing_mkstemp)
    code, err = run_main(["generate", "--out", out_dir], capsys)
    assert_one_line(code, err, "No space left on device")
    assert len(calls) == 3
    assert tree_hash(out_dir) == before  # no staged file left behind, nothing replaced


def test_generation_into_a_new_directory_cleans_up_after_a_fault(tmp_path, capsys, monkeypatch):
    import errno

    from fjm_codegen.codegen import emit

    def no_space(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(emit.tempfile, "mkstemp", no_space)
    out = tmp_path / "a" / "b"
    code, err = run_main(["generate", "--out", out], capsys)
    assert code == 2 and not (tmp_path / "a").exists()


def test_unchanged_files_are_not_rewritten(out_dir, capsys):
    stamps = {p: p.stat().st_mtime_ns for p in out_dir.rglob("fjm_*")}
    os.utime(out_dir / "angle" / "fjm_angle.c", ns=(1, 1))
    (out_dir / "ellipse" / "fjm_ellipse.h").write_text("old")
    assert run_main(["generate", "--out", out_dir], capsys)[0] == 0
    assert (out_dir / "angle" / "fjm_angle.c").stat().st_mtime_ns == 1
    assert (out_dir / "ellipse" / "fjm_ellipse.h").read_text() != "old"
    assert sorted(p.name for p in out_dir.rglob("*") if p.is_file()) == sorted(p.name for p in stamps)


# ---------------------------------------------------------------- determinism and concurrency


def _generate(out: Path, seed: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONHASHSEED": seed}
    return subprocess.Popen([sys.executable, "-m", "fjm_codegen", "generate", "--out", str(out)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_output_is_identical_under_different_hash_seeds(tmp_path):
    """Set and dict order must not leak into the C: three seeds, three identical trees, equal to generated/."""
    outs = [tmp_path / f"seed{seed}" for seed in ("0", "1", "4242")]
    procs = [_generate(out, out.name[4:]) for out in outs]
    for proc in procs:
        assert proc.wait(timeout=120) == 0, proc.stderr.read()
    hashes = {tree_hash(out) for out in outs}
    assert len(hashes) == 1
    files = sorted(p.relative_to(outs[0]) for p in outs[0].rglob("*") if p.is_file())
    committed = sorted(p.relative_to(ROOT / "generated") for p in (ROOT / "generated").rglob("fjm_*.[ch]"))
    assert files == committed
    for rel in files:
        assert (outs[0] / rel).read_bytes() == (ROOT / "generated" / rel).read_bytes(), rel


def test_two_generate_runs_at_once_do_not_corrupt_the_tree(tmp_path):
    out = tmp_path / "shared"
    for round_ in range(2):  # into a missing directory, then over a stale tree
        procs = [_generate(out, seed) for seed in ("1", "2")]
        for proc in procs:
            assert proc.wait(timeout=120) == 0, proc.stderr.read()
        check = subprocess.run([sys.executable, "-m", "fjm_codegen", "generate", "--check", "--out", str(out)],
                               capture_output=True, text=True)
        assert check.returncode == 0, check.stdout + check.stderr
        leftovers = [p for p in out.rglob("*") if p.name.startswith(".")]
        assert leftovers == []
        for f in out.rglob("fjm_*"):
            f.write_text("stale")


def test_two_runs_of_different_configs_at_once_leave_one_whole_tree(tmp_path):
    """Writers are serialised by a lock on --out: the result is all of one run, never a mix."""
    other = tmp_path / "other.toml"
    other.write_text(x_d("0.25*sin(2*t)").replace("q_d  = [\"0.2\", \"0.3\"]", "q_d  = [\"0.1\", \"0.4\"]"))
    out = tmp_path / "shared"
    for round_ in range(2):
        env = {**os.environ, "PYTHONHASHSEED": "0"}
        procs = [subprocess.Popen([sys.executable, "-m", "fjm_codegen", "generate", "--out", str(out), *extra],
                                  env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                 for extra in ([], ["--config", str(other)])]
        for proc in procs:
            assert proc.wait(timeout=120) == 0, proc.stderr.read()
        checks = [subprocess.run([sys.executable, "-m", "fjm_codegen", "generate", "--check", "--out", str(out),
                                  *extra], capture_output=True, text=True).returncode
                  for extra in ([], ["--config", str(other)])]
        assert sorted(checks) == [0, 1], checks  # exactly one of the two configs matches the whole tree


# ---------------------------------------------------------------- as a user sees it


@pytest.mark.parametrize("case", ["expr_power_tower", "expr_deep_nesting", "expr_complex_value", "value_huge"])
def test_subprocess_shows_no_traceback(case, tmp_path):
    text = dict((c[0], c[1]) for c in CONFIG_CASES)[case]
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    proc = subprocess.run([sys.executable, "-m", "fjm_codegen", "generate", "--config", str(cfg),
                           "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert proc.stdout == "" and not (tmp_path / "o").exists()


# ---------------------------------------------------------------- the other subcommands

SUBCOMMAND_CASES = [
    ("simulate_dropout_without_loop", ["simulate", "--task", "ellipse", "--dropout", "6,5"],
     "--dropout: needs --loop"),
    ("simulate_dropout_malformed", ["simulate", "--task", "ellipse", "--loop", "fci", "--dropout", "6"],
     "--dropout: expected T,N"),
    ("simulate_dropout_negative", ["simulate", "--task", "ellipse", "--loop", "fci", "--dropout=-1,5"],
     "--dropout: need T >= 0 and N >= 1"),
    ("simulate_stateless_without_loop", ["simulate", "--task", "ellipse", "--stateless"], "--stateless: needs --loop"),
    ("simulate_loop_and_rate", ["simulate", "--task", "ellipse", "--loop", "fci", "--rate", "1000"],
     "--rate: a loop model sets its own rate"),
    ("report_horizon_zero", ["report", "--out", "r", "--horizon", "0"], "--horizon: must be a positive number"),
    ("compare_horizon_zero", ["compare-fast-laws", "--out", "c", "--horizon", "0"],
     "--horizon: must be a positive number"),
    ("simulate_horizon_huge", ["simulate", "--task", "angle", "--horizon", "1e300"], "--horizon"),
    ("simulate_rate_huge", ["simulate", "--task", "angle", "--rate", "1e300", "--horizon", "0.01"], "--rate"),
    ("simulate_output_dt_tiny", ["simulate", "--task", "angle", "--horizon", "0.01", "--output-dt", "1e-300"],
     "--output-dt"),
    ("simulate_out_is_a_directory", ["simulate", "--task", "angle", "--horizon", "0.01", "--out", "."], "--out"),
    ("simulate_out_in_missing_directory", ["simulate", "--task", "angle", "--horizon", "0.01", "--out", "no/x.csv"],
     "--out"),
    ("simulate_plot_in_missing_directory", ["simulate", "--task", "angle", "--horizon", "0.01", "--plot", "no/x.png"],
     "--plot"),
    ("sweep_scheduler_bad_address", ["sweep", "--task", "angle", "--k", "1:2:2", "--c1", "-10:-5:2", "--horizon",
                                     "0.01", "--quiet", "--scheduler", "notanaddress"], "--scheduler"),
    ("sweep_out_is_a_directory", ["sweep", "--task", "angle", "--k", "1:2:2", "--c1", "-10:-5:2", "--horizon", "0.01",
                                  "--quiet", "--out", "."], "--out"),
    ("sweep_grid_count_huge", ["sweep", "--task", "angle", "--c1", "-5:-1:1000000000"], "--c1: count must be at most"),
    ("sweep_monte_carlo_huge", ["sweep", "--task", "angle", "--monte-carlo", "100000000"], "--monte-carlo"),
    ("tune_out_is_a_directory", ["tune", "--task", "angle", "--out", "."], "--out"),
    ("tune_grid_huge", ["tune", "--task", "angle", "--grid", "100000"], "--grid"),
    ("simulate_unknown_task", ["simulate", "--task", "angel"], "unknown task 'angel' (did you mean 'angle'?)"),
    ("simulate_no_task", ["simulate"], "--task: give exactly one task"),
    ("simulate_two_tasks", ["simulate", "--task", "angle", "--task", "ellipse"], "--task: give exactly one task"),
    ("simulate_horizon_negative", ["simulate", "--task", "angle", "--horizon", "-1"], "argument --horizon: must be a positive"),
    ("simulate_horizon_nan", ["simulate", "--task", "angle", "--horizon", "nan"], "argument --horizon"),
    ("simulate_rate_zero", ["simulate", "--task", "angle", "--rate", "0"], "argument --rate: must be a positive number of Hz"),
    ("simulate_substeps_zero", ["simulate", "--task", "angle", "--substeps", "0"], "argument --substeps: must be at least 1"),
    ("simulate_rtol_nan", ["simulate", "--task", "angle", "--rtol", "nan"], "argument --rtol"),
    ("simulate_controller_unknown", ["simulate", "--task", "angle", "--controller", "lqr"], "argument --controller: invalid choice"),
    ("simulate_dir_missing", ["simulate", "--task", "angle", "--dir", "no-such-dir"], "--dir: no generated controller for task 'angle'"),
    ("simulate_dir_with_pid", ["simulate", "--task", "angle", "--controller", "pid", "--dir", "x"], "--dir: runs a generated U-K controller"),
    ("sweep_grid_two_parts", ["sweep", "--task", "angle", "--k", "1:10"], "--k: expected start:stop:count"),
    ("sweep_grid_not_numbers", ["sweep", "--task", "angle", "--k", "a:b:c"], "--k: expected start:stop:count or a comma list"),
    ("sweep_grid_count_zero", ["sweep", "--task", "angle", "--k", "1:10:0"], "--k: count must be at least 1"),
    ("sweep_grid_nan", ["sweep", "--task", "angle", "--k", "nan:2:2"], "--k: values must be finite numbers"),
    ("sweep_C1_positive", ["sweep", "--task", "angle", "--c1", "1:5:3"], "--c1: C1 must be negative for the violation to decay (eq. 34)"),
    ("sweep_horizon_negative", ["sweep", "--task", "angle", "--horizon", "-1"], "--horizon: must be a positive number"),
    ("sweep_workers_zero", ["sweep", "--task", "angle", "--workers", "0"], "--workers: must be at least 1"),
    ("sweep_rate_negative", ["sweep", "--task", "angle", "--rate", "-5"], "--rate: must be a positive number of Hz"),
    ("sweep_step_zero", ["sweep", "--task", "angle", "--step", "0"], "--step: must be positive"),
    ("sweep_monte_carlo_negative", ["sweep", "--task", "angle", "--monte-carlo", "-1"], "--monte-carlo: must be >= 0"),
    ("sweep_uncertainty_negative", ["sweep", "--task", "angle", "--uncertainty", "-0.5"], "--uncertainty: must lie in [0, 1)"),
    ("sweep_fast_C1_positive", ["sweep", "--task", "angle", "--fast-c1", "5"], "need k > 0 and C1 < 0"),
    ("sweep_fast_k_negative", ["sweep", "--task", "angle", "--fast-k", "-1"], "need k > 0 and C1 < 0"),
    ("tune_bounds_one_value", ["tune", "--task", "angle", "--k-bounds", "5"], "--k-bounds: expected LO:HI"),
    ("tune_bounds_reversed", ["tune", "--task", "angle", "--k-bounds", "5:1"], "bounds: need 0 < k_lo < k_hi"),
    ("tune_C1_bounds_positive", ["tune", "--task", "angle", "--c1-bounds", "1:5"], "bounds: need 0 < k_lo < k_hi and C1_lo < C1_hi < 0"),
    ("tune_bounds_nan", ["tune", "--task", "angle", "--k-bounds", "nan:5"], "bounds: need"),
    ("tune_grid_zero", ["tune", "--task", "angle", "--grid", "0"], "grid >= 2"),
    ("tune_torque_weight_negative", ["tune", "--task", "angle", "--torque-weight", "-1"], "torque weight and max saturation must be >= 0"),
    ("tune_workers_zero", ["tune", "--task", "angle", "--workers", "0"], "--workers: must be at least 1"),
    ("tune_rate_too_slow_for_fast_gains", ["tune", "--task", "ellipse", "--rate", "1000", "--horizon", "0.2", "--grid",
                                           "2", "--max-evaluations", "0"], "--rate: no feasible gains at 1000 Hz"),
    ("sweep_input_task", ["sweep", "--config", "RUNTIME", "--task", "track"],
     "--task: 'track' takes its reference at run time (px, py); sweep and tune need a reference in closed form"),
    ("tune_input_task", ["tune", "--config", "RUNTIME", "--task", "joints"],
     "--task: 'joints' takes its reference at run time (a1, a2)"),
    ("report_only_input_tasks", ["report", "--config", "RUNTIME", "--out", "r"],
     "task.track.inputs: 'report' needs references in closed form"),
    ("compare_only_input_tasks", ["compare-fast-laws", "--config", "RUNTIME", "--out", "c"],
     "task.track.inputs: 'compare-fast-laws' needs references in closed form"),
    ("target_loop_input_task_without_reference", ["target", "--config", "RUNTIME", "--task", "track", "--loop", "mcu"],
     "--reference: run --loop mcu of task 'track' records a closed-loop run, and the task takes its reference"),
    ("target_reference_without_loop", ["target", "--config", "RUNTIME", "--task", "track", "--reference", "a_file"],
     "--reference: only 'run --loop NAME' of a task with run-time inputs uses it"),
    ("target_reference_file_bad", ["target", "--config", "RUNTIME", "--task", "track", "--loop", "mcu",
                                   "--reference", "a_file"], "--reference: a_file: column 't' is missing"),
    ("excite_period_not_dividing", ["excite", "--horizon", "10", "--period", "3"],
     "--period: 3 s does not divide the horizon 10 s into whole periods"),
    ("excite_harmonics_zero", ["excite", "--harmonics", "0"], "--harmonics: must be from 1 to 10, got 0"),
    ("excite_fast_c1_positive", ["excite", "--fast-c1", "5"], "--fast-k/--fast-c1: need k > 0 and C1 < 0"),
    ("excite_out_in_missing_directory", ["excite", "--out", "no/x.toml"], "--out: directory no does not exist"),
    ("report_out_missing", ["report"], "the following arguments are required: --out"),
    ("report_out_is_a_file", ["report", "--out", "a_file"], "--out: a_file exists and is not a directory"),
    ("report_config_missing", ["report", "--out", "r", "--config", "no-such.toml"], "no-such.toml: config file does not exist"),
    ("compare_out_missing", ["compare-fast-laws"], "the following arguments are required: --out"),
    ("compare_monte_carlo_zero", ["compare-fast-laws", "--out", "c", "--monte-carlo", "0"], "--monte-carlo: must be at least 1"),
    ("compare_uncertainty_above_one", ["compare-fast-laws", "--out", "c", "--uncertainty", "2"], "--uncertainty: must lie in (0, 1)"),
    ("compare_uncertainty_nan", ["compare-fast-laws", "--out", "c", "--uncertainty", "nan"], "--uncertainty: must lie in (0, 1)"),
    ("compare_out_is_a_file", ["compare-fast-laws", "--out", "a_file"], "--out: a_file exists and is not a directory"),
    ("compare_config_missing", ["compare-fast-laws", "--out", "c", "--config", "no-such.toml"], "no-such.toml: config file does not exist"),
    ("report_loop_unknown", ["report", "--out", "r", "--loop", "x"], "--loop: unknown loop 'x' (known: fci, ideal, mcu)"),
    ("report_loop_typo", ["report", "--out", "r", "--loop", "fcii"], "--loop: unknown loop 'fcii' (did you mean 'fci'?)"),
    ("report_plant_missing", ["report", "--out", "r", "--plant", "no-such.toml"], "--plant: no-such.toml: config file does not exist"),
    ("compare_loop_unknown", ["compare-fast-laws", "--out", "c", "--loop", "x"], "--loop: unknown loop 'x' (known: fci, ideal, mcu)"),
    ("compare_plant_missing", ["compare-fast-laws", "--out", "c", "--plant", "no-such.toml"], "--plant: no-such.toml: config file does not exist"),
    ("target_states_zero", ["target", "--states", "0"], "argument --states: must be positive"),
    ("target_reps_zero", ["target", "--reps", "0"], "argument --reps: must be positive"),
    ("target_action_unknown", ["target", "flash"], "argument action: invalid choice: 'flash'"),
    ("target_real_unknown", ["target", "size", "--real", "half"], "argument --real: invalid choice: 'half'"),
    ("target_cpu_unknown", ["target", "--cpu", "cortex-m9"], "argument --cpu: invalid choice: 'cortex-m9'"),
    ("target_dir_missing", ["target", "--dir", "no-such-dir"], "--dir: no-such-dir is not a directory"),
    ("target_dir_is_a_file", ["target", "--dir", "a_file"], "--dir: a_file is not a directory"),
    ("target_dir_without_controller", ["target", "--dir", "."], "--dir: no generated controller in . for the tasks"),
    ("target_dir_task_without_controller", ["target", "--dir", ".", "--task", "angle"],
     "--dir: no generated controller for task 'angle' in ."),
    ("target_dir_foreign_header", ["target", "--dir", "FOREIGN", "--task", "angle"],
     "FOREIGN/angle: fjm_angle.h: not a fjm-codegen controller header"),
    ("target_loop_unknown", ["target", "--loop", "x"], "--loop: unknown loop 'x' (known: fci, ideal, mcu)"),
    ("target_size_loop_typo", ["target", "size", "--loop", "fcii"], "--loop: unknown loop 'fcii' (did you mean 'fci'?)"),
]


def _subcommands() -> set[str]:
    parser = cli.build_parser()
    action = next(a for a in parser._actions if a.dest == "command")
    return set(action.choices)


@pytest.mark.parametrize("case, argv, fragment", SUBCOMMAND_CASES, ids=[c[0] for c in SUBCOMMAND_CASES])
def test_bad_subcommand_arguments(case, argv, fragment, tmp_path, monkeypatch, capsys):
    """Run in an empty working directory (holding one file, ``a_file``): nothing may appear or change."""
    if argv and argv[0] not in _subcommands():
        pytest.skip(f"no '{argv[0]}' subcommand")
    argv = [preset_path("three_link") if a == "THREE_LINK" else ROOT / "examples" / "runtime.toml" if a == "RUNTIME"
            else a for a in argv]
    monkeypatch.chdir(tmp_path)
    (tmp_path / "a_file").write_text("keep")
    if "FOREIGN" in argv:  # a directory holding a header that is not a generated controller's
        (tmp_path / "FOREIGN" / "angle").mkdir(parents=True)
        (tmp_path / "FOREIGN" / "angle" / "fjm_angle.h").write_text("/* something else */\n")
    before = tree_hash(tmp_path)
    code, err = run_main(argv, capsys)
    assert_one_line(code, err, fragment)
    assert tree_hash(tmp_path) == before


# ---------------------------------------------------------------- loop models


def with_loop(body: str) -> str:
    """The preset plus one loop model ``[loop.x]`` with ``body``."""
    return PAPER + "\n[loop.x]\n" + body + "\n"


# (id, config text or None for the preset, --loop NAME, fragment that stderr must contain)
LOOP_CASES = [
    ("loop_rate_zero", with_loop("rate = 0.0"), "x", "loop.x.rate: must be a positive rate in Hz up to 1e+06, got 0"),
    ("loop_max_rate_zero", with_loop("rate = 1000.0\nmax_rate = 0.0"), "x", "loop.x.max_rate: must be positive"),
    ("loop_max_coast_long", with_loop("rate = 1000.0\nmax_coast = 5.0"), "x", "loop.x.max_coast: must lie in (0, 1] s"),
    ("loop_rate_negative", with_loop("rate = -1000.0"), "x", "loop.x.rate: must be a positive rate"),
    ("loop_rate_missing", with_loop("delay = 1"), "x", "loop.x.rate: missing (control rate in Hz)"),
    ("loop_delay_three", with_loop("rate = 1000.0\ndelay = 3"), "x", "loop.x.delay: must be from 0 to 2, got 3"),
    ("loop_delay_negative", with_loop("rate = 1000.0\ndelay = -1"), "x", "loop.x.delay: must be from 0 to 2, got -1"),
    ("loop_delay_fraction", with_loop("rate = 1000.0\ndelay = 1.5"), "x",
     "loop.x.delay: must be a whole number from 0 to 2, got 1.5"),
    ("loop_delay_bool", with_loop("rate = 1000.0\ndelay = true"), "x", "loop.x.delay: must be a whole number"),
    ("loop_link_bits_low", with_loop("rate = 1000.0\nlink_encoder_bits = 7"), "x",
     "loop.x.link_encoder_bits: must be from 8 to 32, got 7"),
    ("loop_motor_bits_high", with_loop("rate = 1000.0\nmotor_encoder_bits = 33"), "x",
     "loop.x.motor_encoder_bits: must be from 8 to 32, got 33"),
    ("loop_bits_fraction", with_loop("rate = 1000.0\nlink_encoder_bits = 16.5"), "x",
     "loop.x.link_encoder_bits: must be a whole number from 8 to 32, got 16.5"),
    ("loop_noise_negative", with_loop("rate = 1000.0\nnoise = -1e-4"), "x", "loop.x.noise: must be >= 0"),
    ("loop_noise_nan", with_loop("rate = 1000.0\nnoise = nan"), "x", "loop.x.noise: must be finite"),
    ("loop_velocity_unknown", with_loop('rate = 1000.0\nvelocity = "estimate"'), "x",
     "loop.x.velocity: unknown velocity mode 'estimate' (did you mean 'estimated'?)"),
    ("loop_key_unknown", with_loop("rate = 1000.0\ndelays = 1"), "x",
     "loop.x.delays: unknown key 'delays' (did you mean 'delay'?)"),
    ("loop_disturbance_unknown", with_loop('rate = 1000.0\ndisturbance = "observer"'), "x",
     'loop.x.disturbance: must be "estimated" or "none", got \'observer\''),
    ("loop_disturbance_bool", with_loop("rate = 1000.0\ndisturbance = false"), "x",
     'loop.x.disturbance: must be "estimated" or "none", got False'),
    ("loop_disturbance_bandwidth_zero", with_loop("rate = 1000.0\ndisturbance_bandwidth = 0.0"), "x",
     "loop.x.disturbance_bandwidth: must be a positive bandwidth in Hz up to a quarter of the rate (250), got 0"),
    ("loop_disturbance_bandwidth_negative", with_loop("rate = 1000.0\ndisturbance_bandwidth = -5.0"), "x",
     "loop.x.disturbance_bandwidth: must be a positive bandwidth in Hz"),
    ("loop_disturbance_bandwidth_nan", with_loop("rate = 1000.0\ndisturbance_bandwidth = nan"), "x",
     "loop.x.disturbance_bandwidth: must be finite"),
    ("loop_disturbance_bandwidth_inf", with_loop("rate = 1000.0\ndisturbance_bandwidth = inf"), "x",
     "loop.x.disturbance_bandwidth: must be finite"),
    ("loop_disturbance_bandwidth_above_rate", with_loop("rate = 1000.0\ndisturbance_bandwidth = 400.0"), "x",
     "loop.x.disturbance_bandwidth: must be a positive bandwidth in Hz up to a quarter of the rate (250), got 400"),
    ("loop_disturbance_bandwidth_text", with_loop('rate = 1000.0\ndisturbance_bandwidth = "5 Hz"'), "x",
     "loop.x.disturbance_bandwidth: must be a number, got '5 Hz'"),
    ("loop_process_noise_zero", with_loop("rate = 1000.0\nprocess_noise = 0.0"), "x",
     "loop.x.process_noise: must be a positive torque (N m, standard deviation) up to 1e6, got 0"),
    ("loop_process_noise_negative", with_loop("rate = 1000.0\nprocess_noise = -3.0"), "x",
     "loop.x.process_noise: must be a positive torque (N m, standard deviation) up to 1e6, got -3"),
    ("loop_process_noise_inf", with_loop("rate = 1000.0\nprocess_noise = inf"), "x",
     "loop.x.process_noise: must be finite"),
    ("loop_process_noise_text", with_loop('rate = 1000.0\nprocess_noise = "10 N m"'), "x",
     "loop.x.process_noise: must be a number, got '10 N m'"),
    ("loop_motor_disturbance_scale_zero", with_loop("rate = 1000.0\nmotor_disturbance_scale = 0.0"), "x",
     "loop.x.motor_disturbance_scale: must lie in [1e-6, 1e6] (the motor side's intensity over the link side's), got 0"),
    ("loop_motor_disturbance_scale_huge", with_loop("rate = 1000.0\nmotor_disturbance_scale = 1e9"), "x",
     "loop.x.motor_disturbance_scale: must lie in [1e-6, 1e6] (the motor side's intensity over the link side's), got 1e+09"),
    ("loop_motor_disturbance_scale_nan", with_loop("rate = 1000.0\nmotor_disturbance_scale = nan"), "x",
     "loop.x.motor_disturbance_scale: must be finite"),
    ("loop_predictor_unknown", with_loop('rate = 1000.0\npredictor = "euler"'), "x",
     "loop.x.predictor: must be \"rk4\" or \"frozen\", got 'euler'"),
    ("loop_predictor_number", with_loop("rate = 1000.0\npredictor = 4"), "x",
     "loop.x.predictor: must be \"rk4\" or \"frozen\", got 4"),
    ("loop_name_unknown", None, "x", "--loop: unknown loop 'x' (known: fci, ideal, mcu)"),
    ("loop_name_typo", None, "fcii", "--loop: unknown loop 'fcii' (did you mean 'fci'?)"),
]


def loop_argv(text, name, tmp_path) -> list:
    argv = ["simulate", "--task", "ellipse", "--loop", name, "--horizon", "0.01", "--out", "run.csv"]
    if text is not None:
        cfg = tmp_path / "bad.toml"
        cfg.write_text(text, encoding="utf-8")
        argv += ["--config", str(cfg)]
    return argv


@pytest.mark.parametrize("case, text, name, fragment", LOOP_CASES, ids=[c[0] for c in LOOP_CASES])
def test_bad_loop(case, text, name, fragment, tmp_path, monkeypatch, capsys):
    """``simulate --loop NAME`` with a bad ``[loop.NAME]``: nothing runs, nothing is written."""
    monkeypatch.chdir(tmp_path)
    argv = loop_argv(text, name, tmp_path)
    before = tree_hash(tmp_path)
    code, err = run_main(argv, capsys)
    assert_one_line(code, err, fragment)
    assert tree_hash(tmp_path) == before


def test_loop_cases_are_real_edits(tmp_path, monkeypatch, capsys):
    """Every loop case differs from a good loop table, and the good one runs."""
    good = with_loop("rate = 1000.0\ndelay = 1\nlink_encoder_bits = 20\nvelocity = \"estimated\"\nnoise = 1e-5")
    assert all(text != good for _, text, _, _ in LOOP_CASES)
    assert len({c[0] for c in LOOP_CASES}) == len(LOOP_CASES)
    monkeypatch.chdir(tmp_path)
    code, err = run_main(loop_argv(good, "x", tmp_path), capsys)
    assert code == 0, err
    assert (tmp_path / "run.csv").read_text().startswith("t,")


@pytest.mark.parametrize("case", ["loop_delay_fraction", "loop_velocity_unknown", "loop_name_unknown"])
def test_loop_subprocess_shows_no_traceback(case, tmp_path):
    _, text, name, fragment = next(c for c in LOOP_CASES if c[0] == case)
    proc = subprocess.run([sys.executable, "-m", "fjm_codegen", *loop_argv(text, name, tmp_path)],
                          capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert fragment in proc.stderr and proc.stdout == "" and not (tmp_path / "run.csv").exists()


# ---------------------------------------------------------------- identify logs


def log_text(rows: int = 400, links: int = 2, drop: str | None = None, edit=None) -> str:
    """A log CSV: t at 1 kHz and smooth made-up angles and torques (``edit(data)`` may change the rows)."""
    cols = ["t"] + [f"{g}_{i + 1}" for g in ("q_link", "q_motor", "u") for i in range(links)]
    t = np.arange(rows) / 1000.0
    data = np.column_stack([t] + [np.sin((j + 1) * t) for j in range(len(cols) - 1)])
    if edit is not None:
        data = edit(data)
    if drop is not None:
        keep = [j for j, c in enumerate(cols) if c != drop]
        cols, data = [cols[j] for j in keep], data[:, keep]
    return ",".join(cols) + "\n" + "\n".join(",".join(repr(float(v)) for v in row) for row in data) + "\n"


def _set(r, c, v):
    def edit(data):
        data = data.copy()
        data[r, c] = v
        return data
    return edit


def _still(data):
    data = data.copy()
    data[:, 1:] = 0.0
    return data


def _gap(data):
    data = data.copy()
    data[200:, 0] += 0.0005
    return data


# (id, log text or None for a missing file, extra argv, fragment)
IDENTIFY_CASES = [
    ("identify_log_missing", None, [], "--log: run.csv does not exist"),
    ("identify_log_missing_column", log_text(drop="u_2"), [], "run.csv: missing column u_2"),
    ("identify_log_t_not_increasing", log_text(edit=_set(100, 0, 0.05)), [], "run.csv: t is not increasing at line 102"),
    ("identify_log_not_uniform", log_text(edit=_gap), [], "run.csv: t is not uniformly sampled"),
    ("identify_log_nonfinite", log_text(edit=_set(7, 3, np.nan)), [], "run.csv: line 9, column q_motor_1: non-finite"),
    ("identify_log_not_a_number", log_text().replace("0.001,", "0.001x,", 1), [],
     "run.csv: line 3, column t: not a number ('0.001x')"),
    ("identify_log_too_few_samples", log_text(rows=10), [], "log: 10 samples are fewer than the 14 parameters"),
    ("identify_log_too_short_for_filter", log_text(rows=60), [], "log: 60 samples are too few for the filter"),
    ("identify_rate_mismatch", log_text(), ["--rate", "500"], "--rate: 500 Hz does not match the log's t"),
    ("identify_links_mismatch", log_text(links=3), [], "run.csv: the log has columns for 3 links"),
    ("identify_log_excites_too_little", log_text(rows=2000, edit=_still), [],
     "log: excites too little to identify m1 c1 + 0.6 m2"),
    ("identify_cutoff_too_high", log_text(), ["--cutoff", "600"], "--cutoff: must lie in (0, 450) Hz"),
]


@pytest.mark.parametrize("case, text, extra, fragment", IDENTIFY_CASES, ids=[c[0] for c in IDENTIFY_CASES])
def test_bad_identify(case, text, extra, fragment, tmp_path, monkeypatch, capsys):
    """``identify`` on a bad log: exit 2, one line, nothing written (the log is the only file there)."""
    if "identify" not in _subcommands():
        pytest.skip("no 'identify' subcommand")
    monkeypatch.chdir(tmp_path)
    if text is not None:
        (tmp_path / "run.csv").write_text(text)
    before = tree_hash(tmp_path)
    code, err = run_main(["identify", "--log", "run.csv", "--out", "identified.toml", "--quiet", *extra], capsys)
    assert_one_line(code, err, fragment)
    assert tree_hash(tmp_path) == before


def test_identify_cases_are_real_edits():
    """The unedited log is read; every bad log differs from it."""
    from fjm_codegen.ident.identify import read_log

    good = log_text()
    assert all(text != good for _, text, extra, _ in IDENTIFY_CASES if not extra)
    assert len({c[0] for c in IDENTIFY_CASES}) == len(IDENTIFY_CASES)
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "run.csv"
        path.write_text(good)
        assert read_log(path, 2, rate=1000.0).q.shape == (400, 2)


# Gaps in the other subcommands, kept visible: each still ends in a traceback (exit 1).
# ---------------------------------------------------------------- the table in docs/


def test_docs_table_lists_every_case():
    doc = (ROOT / "docs" / "bad_input.md").read_text()
    listed = set(re.findall(r"^\| `([A-Za-z0-9_]+)` \|", doc, flags=re.M))
    ids = {c[0] for c in CONFIG_CASES} | {c[0] for c in ARG_CASES} | {c[0] for c in SUBCOMMAND_CASES}
    ids |= {c[0] for c in LOOP_CASES} | {c[0] for c in IDENTIFY_CASES}
    assert ids <= listed, sorted(ids - listed)
