"""Cortex-M4F target: clean cross-compilation, footprint, QEMU runs checked against the reference."""
import os
import re
from pathlib import Path

import numpy as np
import pytest

from fjm_codegen import target

ROOT = Path(__file__).resolve().parent.parent

REASON = (f"needs {', '.join(target.missing_tools())} "
          "(Debian: gcc-arm-none-eabi, libnewlib-arm-none-eabi, qemu-system-arm)")
if target.missing_tools() and os.environ.get("CI"):  # in CI a missing tool is a failure, not a skip
    raise RuntimeError(REASON)
pytestmark = pytest.mark.skipif(bool(target.missing_tools()), reason=REASON)

TASKS = ["angle", "velocity", "ellipse"]
REALS = ["float", "double"]
#: what a float controller may call: single-precision libm only (no soft double)
FLOAT_EXTERNALS = {"sinf", "cosf", "sqrtf", "tanf", "asinf", "acosf", "atanf", "atan2f", "expf", "logf",
                   "fabsf", "sinhf", "coshf", "tanhf", "powf", "hypotf"}


@pytest.fixture(scope="module")
def emitted(paper):
    return {(task, real): target.emit_task(paper, task, real) for task in TASKS for real in REALS}


@pytest.fixture(scope="module")
def checks(paper):
    return {(task, real): target.check_on_target(paper, task, real, count=32, reps=8)
            for task in TASKS for real in REALS}


@pytest.mark.parametrize("real", REALS)
@pytest.mark.parametrize("task", TASKS)
def test_footprint(emitted, task, real, tmp_path):
    """Compiles clean for the M4F; no heap, no recursion, no indirect calls; only the expected libm."""
    fp = target.footprint(emitted[task, real], tmp_path)
    assert fp.warnings == ""
    assert 0 < fp.text < 16_384 and fp.data == 0 and fp.bss == 0
    assert fp.heap_free, fp.heap_symbols
    assert fp.recursion_free, fp.cycles
    assert fp.indirect_calls == ()
    assert 0 < fp.stack_own <= fp.stack < 4096
    if real == "float":
        assert set(fp.externals) <= FLOAT_EXTERNALS, fp.externals  # no __aeabi_d*, no double libm
    else:
        assert any(s.startswith("__aeabi_d") for s in fp.externals)  # the M4F has no double FPU


@pytest.mark.parametrize("task", TASKS)
def test_generated_tree_cross_compiles(task, tmp_path):
    """The committed generated/ controllers build clean for the M4F with the strict flags."""
    import subprocess
    from pathlib import Path

    src = Path(__file__).resolve().parent.parent / "generated" / task / f"fjm_{task}.c"
    proc = subprocess.run([target.ARM_CC, *target.controller_cflags("double"), "-c", str(src),
                           "-o", str(tmp_path / "x.o")], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr


def test_three_link_float_on_target(three_link, tmp_path):
    """A 3-link arm with a circle and a raw task: clean build, no heap/recursion, passes on QEMU."""
    for name in three_link.tasks:
        fp = target.footprint(target.emit_task(three_link, name, "float"), tmp_path / name)
        assert fp.warnings == "" and fp.heap_free and fp.recursion_free
        assert set(fp.externals) <= FLOAT_EXTERNALS, fp.externals
        check = target.check_on_target(three_link, name, "float", count=16, reps=2)
        assert check.passed, check.summary()


@pytest.mark.parametrize("real", REALS)
@pytest.mark.parametrize("task", TASKS)
def test_on_target_matches_reference(checks, task, real):
    check = checks[task, real]
    assert check.run.result_line.startswith("FJM-RESULT PASS"), check.run.result_line
    assert np.all(check.run.status == 0)
    assert len(check.run.u) == 32 and np.all(np.isfinite(check.run.u))
    assert check.budget_used <= 1.0, check.summary()
    if real == "float":
        # the same IEEE single operations on both machines: bit for bit
        assert check.host_identical == 32, check.summary()
    else:
        assert check.max_error <= target.DOUBLE_TOLERANCE, check.summary()
        assert check.host_error <= target.DOUBLE_HOST_TOLERANCE, check.summary()
    assert check.passed
    # the singular family is present (the ellipse is rank-deficient at q2 = 0)
    assert check.cases.singular.sum() >= 3


def test_ellipse_float_instruction_goal(checks):
    """At most 1000 instructions per control step in float32 (QEMU icount, exact)."""
    run = checks["ellipse", "float"].run
    assert run.instructions_per_tick > 0
    assert run.instructions.max() <= 1000, run.instructions.max()
    # float is far cheaper than software double on a single-precision FPU
    assert run.instructions.mean() * 10 < checks["ellipse", "double"].run.instructions.mean()


def test_instruction_counts_repeat(paper, emitted):
    cases = target.make_cases(paper, "angle", "float", 4)
    a = target.run_on_target(emitted["angle", "float"], cases, reps=4)
    b = target.run_on_target(emitted["angle", "float"], cases, reps=4)
    assert np.array_equal(a.instructions, b.instructions) and np.array_equal(a.u, b.u)


def test_firmware_reports_fail_on_wrong_reference(paper, emitted):
    """The on-target comparison can fail: shift the reference by ten tolerances at one state."""
    cases = target.make_cases(paper, "velocity", "float", 4)
    cases.u_ref[2, 1] += 10 * cases.tol[2, 1]
    run = target.run_on_target(emitted["velocity", "float"], cases, reps=1)
    assert not run.passed and run.result_line.startswith("FJM-RESULT FAIL")
    assert list(run.in_tolerance) == [True, True, False, True]


def test_qemu_timeout_is_an_error(paper, emitted, tmp_path):
    cases = target.make_cases(paper, "angle", "double", 2)
    # about 3e11 instructions: far beyond the timeout
    image = target.build_firmware(emitted["angle", "double"], cases, tmp_path, reps=10_000_000)
    with pytest.raises(target.TargetError, match="did not finish"):
        target.run_qemu(image, timeout=1.0)


def test_float_header_states_the_raised_cutoff(emitted):
    header = next(t for r, t in emitted["ellipse", "float"].files.items() if r.endswith(".h"))
    assert re.search(r"rcond = 0\.0001 \(configured 1e-10, raised for float\)", header)
    header = next(t for r, t in emitted["ellipse", "double"].files.items() if r.endswith(".h"))
    assert "rcond = 1e-10\n" in header


# ---------------------------------------------------------------- call-graph tools


def test_find_cycles_and_worst_stack():
    graph = {"a": {"b", "c"}, "b": {"d"}, "c": {"d"}, "d": set()}
    frames = {"a": 8, "b": 100, "c": 16, "d": 4}
    assert target.find_cycles(graph) == []
    assert target.worst_stack(graph, frames, "a") == 112
    graph["d"] = {"a"}
    assert target.find_cycles(graph) == [("a", "b", "d")]


def test_call_graph_from_disassembly():
    text = """
00000010 <f>:
  10:\tb5f0      \tpush\t{r4, r5, r6, r7, lr}
  12:\ted2d 8b04 \tvpush\t{d8-d9}
  16:\tb082      \tsub\tsp, #8
  18:\tf000 f804 \tbl\t24 <g>
  1c:\t4798      \tblx\tr3
  1e:\tf000 b801 \tb.w\t24 <g>
00000024 <g>:
  24:\t4770      \tbx\tlr
"""
    graph, frame, indirect = target.call_graph(text)
    assert graph == {"f": {"g"}, "g": set()}
    assert frame == {"f": 5 * 4 + 4 * 4 + 8, "g": 0}
    assert indirect == {"f"}


# ---------------------------------------------------------------- command line


def test_target_command(capsys):
    from fjm_codegen.cli.main import main

    assert main(["target", "--task", "angle", "--real", "float", "--states", "4", "--reps", "1"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("PASS angle") and "instructions mean=" in out
    assert main(["target", "size", "--task", "ellipse", "--real", "double"]) == 0
    assert re.search(r"^ellipse\s+double\s+\d+\s+0\s+0\s+\d+", capsys.readouterr().out, re.M)


def test_target_dir_checks_the_files_on_disk(tmp_path, capsys):
    """--dir runs the files as written by 'generate --real float', not a fresh emission: a float
    build passes; the same build with one constant altered on disk fails, while a fresh
    emission (no --dir) still passes."""
    from fjm_codegen.cli.main import main

    out = tmp_path / "gen32"
    assert main(["generate", "--real", "float", "--task", "angle", "--out", str(out)]) == 0
    args = ["target", "--dir", str(out), "--task", "angle", "--states", "4", "--reps", "1"]
    capsys.readouterr()
    assert main(args) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 1 and re.match(r"PASS angle\s+float ", lines[0]), lines
    src = out / "angle" / "fjm_angle_f.c"
    text = src.read_text()
    line = "        u[i] = (status == FJM_OK) ? u_sat[i] : 0.0f;\n"
    assert text.count(line) == 1  # one clip, shared by _control and _control_raw
    src.write_text(text.replace(line, line.replace("u_sat[i]", "1.1f * u_sat[i]"), 1))  # 10 % more torque
    assert main(args) == 1
    assert capsys.readouterr().out.startswith("FAIL angle")
    assert main(["target", "--task", "angle", "--real", "float", "--states", "4", "--reps", "1"]) == 0
    # size reads the same files
    assert main(["target", "size", "--dir", str(out), "--task", "angle"]) == 0
    assert re.search(r"^angle\s+float\s+\d+\s+0\s+0\s+", capsys.readouterr().out, re.M)


def test_target_dir_with_a_double_build_and_real_float(tmp_path, capsys):
    from fjm_codegen.cli.main import main

    out = tmp_path / "gen"
    assert main(["generate", "--task", "velocity", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["target", "--dir", str(out), "--task", "velocity", "--real", "float"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--dir: no generated float controller for task 'velocity'" in err[0]


@pytest.mark.parametrize("argv, field", [(["target", "--states", "0"], "--states"),
                                         (["target", "--real", "half"], "--real"),
                                         (["target", "--task", "nope"], "task")])
def test_target_command_bad_input(capsys, argv, field):
    from fjm_codegen.cli.main import main

    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and field in err[0]


# ---------------------------------------------------------------- the stateful controller of a loop


@pytest.fixture(scope="module")
def fci_float(paper):
    return target.check_steps_on_target(paper, "ellipse", "float", "fci", count=48, reps=8)


def test_stateful_float_ellipse_on_target(fci_float):
    """The stateful float ellipse controller for 'fci' on QEMU: bit for bit the host's build over a
    measured sequence with a dropout, the reference's statuses, at most 4,000 instructions per step."""
    check = fci_float
    assert check.run.result_line.startswith("FJM-RESULT PASS"), check.run.result_line
    assert len(check.run.u) == 48
    # the sequence exercises the coasting path: 3 dropped samples and one with an infinite angle
    assert np.sum(check.run.status == 3) == target.STEP_DROPOUT + 1, check.run.status
    assert np.sum(check.run.status == 0) == 48 - target.STEP_DROPOUT - 1
    assert np.array_equal(check.run.status, check.status_ref)
    assert np.array_equal(check.run.status, check.cases.status_ref)
    assert check.host_identical == 48, check.summary()
    assert check.ref_error <= target.STEP_FLOAT_TOLERANCE and check.ref_state_error <= target.STEP_FLOAT_TOLERANCE
    assert check.passed, check.summary()
    assert check.run.instructions.mean() <= 4000, check.summary()
    assert check.run.instructions.max() < 5000, check.summary()
    fp = check.footprint
    assert fp.data == 0 and fp.bss == 0 and 0 < fp.text < 16_384
    assert fp.heap_free and fp.recursion_free and fp.indirect_calls == ()
    assert set(fp.externals) <= FLOAT_EXTERNALS, fp.externals
    assert 0 < check.run.stack_measured.max() <= fp.stack < 4096


def test_stateful_double_ellipse_on_target(paper):
    check = target.check_steps_on_target(paper, "ellipse", "double", "fci", count=24, reps=1,
                                         with_footprint=False)
    assert check.host_error <= target.DOUBLE_HOST_TOLERANCE, check.summary()
    assert check.ref_error <= target.STEP_DOUBLE_TOLERANCE, check.summary()
    assert check.ref_state_error <= target.STEP_DOUBLE_TOLERANCE, check.summary()
    assert check.passed, check.summary()


def _ellipse_signal():
    from fjm_codegen.sim import signals

    return signals.from_function(("px", "py"), lambda t: [0.3 * np.sin(t), 0.3 * np.cos(t), -0.3 * np.sin(t),
                                                          -0.6 * np.cos(t), 0.6 * np.sin(t), 0.6 * np.cos(t)])


@pytest.mark.parametrize("real", ["float", "double"])
def test_stateful_step_with_r_and_p_on_target(real):
    """track (r, gains, payload) through the 'mcu' loop on QEMU: the step gets r at the time its torque acts
    and p with a payload the recorded run's plant carries; bit for bit the host's build (float), the
    independent Python evaluation of every step within the stateful tolerances, the same statuses."""
    from fjm_codegen.config import schema as config

    cfg = config.load(ROOT / "examples" / "runtime.toml")
    check = target.check_steps_on_target(cfg, "track", real, "mcu", count=32, reps=2, with_footprint=False,
                                         reference=_ellipse_signal())
    assert check.cases.r.shape == (32, 6) and check.cases.p.shape == (32, 7)
    assert check.cases.p[0, 4] == 4.0  # half the last link's mass, told through p
    assert np.array_equal(check.run.status, check.status_ref)
    assert check.passed, check.summary()
    tol = target.STEP_FLOAT_TOLERANCE if real == "float" else target.STEP_DOUBLE_TOLERANCE
    assert check.ref_state_error <= tol
    # the comparison sees the payload: the same steps evaluated without it differ well beyond the tolerance
    p0 = check.cases.p.copy()
    p0[:, 4:] = 0.0
    _, _, x_none = target.reference_steps(cfg, "track", real, "mcu", check.cases.x0, check.cases.t, check.cases.y,
                                          observed=(check.run.u, check.run.x), r=check.cases.r, p=p0)
    assert np.max(np.abs(x_none - check.run.x)) > 100 * target.STEP_DOUBLE_TOLERANCE


def test_stateful_check_fails_on_a_wrong_predictor(paper):
    """The Python evaluation is independent of the printed C: the predictor's joint stiffness 1 % off
    fails (the host's build of the same wrong source still agrees with the target)."""
    emitted = target.emit_loop_task(paper, "ellipse", "double", "fci")
    rel = next(r for r in emitted.files if r.endswith(".c"))
    text = emitted.files[rel]
    start = text.index("_predict(const double x[12]")  # the estimate: 8 states and 4 disturbances
    line = "    w[4] = 10000.0;\n"  # K of the paper's arm, the first time the predictor uses it
    at = text.index(line, start)
    emitted.files[rel] = text[:at] + line.replace("10000.0", "10100.0") + text[at + len(line):]
    check = target.check_steps_on_target(paper, "ellipse", "double", "fci", count=24, reps=1, emitted=emitted,
                                         with_footprint=False)
    assert check.run.passed  # target and host agree on the wrong source
    assert not check.passed and check.ref_state_error > 10 * target.STEP_DOUBLE_TOLERANCE, check.summary()


def test_stateful_firmware_reports_fail_on_wrong_expectation(paper, tmp_path):
    emitted = target.emit_loop_task(paper, "ellipse", "float", "fci")
    cases = target.make_step_cases(paper, "ellipse", "float", "fci", 6)
    host = target.run_steps_on_host(emitted, cases)
    u = host.u.copy()
    u[3, 0] = np.nextafter(np.float32(u[3, 0]), np.float32(np.inf))  # one ulp: float builds must be identical
    image = target.build_step_firmware(emitted, cases, (host.status, u, np.zeros_like(u)), tmp_path, reps=1)
    run = target.parse_step_output(target.run_qemu(image), "float", 1)
    assert not run.passed and list(run.in_tolerance) == [True, True, True, False, True, True]


def test_target_loop_command(capsys):
    from fjm_codegen.cli.main import main

    assert main(["target", "--loop", "fci", "--task", "angle", "--real", "float", "--states", "12",
                 "--reps", "1"]) == 0
    out = capsys.readouterr().out
    assert re.match(r"PASS angle\s+float\s+loop=fci steps=12 ", out) and "instructions/step mean=" in out
    assert main(["target", "size", "--loop", "fci", "--task", "ellipse", "--real", "float"]) == 0
    assert re.search(r"^ellipse\s+float\s+\d+\s+0\s+0\s+\d+", capsys.readouterr().out, re.M)


def test_target_loop_dir(tmp_path, capsys):
    """--loop with --dir runs the stateful files as written; a stateless build there is bad input."""
    from fjm_codegen.cli.main import main

    out = tmp_path / "gen"
    assert main(["generate", "--loop", "fci", "--real", "float", "--task", "velocity", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["target", "--dir", str(out), "--loop", "fci", "--task", "velocity", "--states", "8",
                 "--reps", "1"]) == 0
    assert capsys.readouterr().out.startswith("PASS velocity")
    assert main(["target", "--dir", str(out), "--loop", "mcu", "--task", "velocity"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not built for the loop 'mcu'" in err[0]


# ---------------------------------------------------------------- run-time references, gains and payload

RUNTIME_TASKS = ["track", "carry", "joints"]
RUNTIME_CONFIG = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples", "runtime.toml")


@pytest.fixture(scope="module")
def runtime_cfg():
    from fjm_codegen.config import schema as config

    return config.load(RUNTIME_CONFIG)


@pytest.fixture(scope="module")
def runtime_checks(runtime_cfg):
    return {task: target.check_on_target(runtime_cfg, task, "float", count=24, reps=8) for task in RUNTIME_TASKS}


@pytest.mark.parametrize("task", RUNTIME_TASKS)
def test_runtime_float_on_target(runtime_cfg, runtime_checks, task):
    """r and p sampled per state (verify.sample_runtime), rounded to float like x; the error cases last."""
    check, spec = runtime_checks[task], runtime_cfg.task(task)
    c = check.cases
    assert c.r.shape == (len(c.t), spec.n_r) and c.p.shape == (len(c.t), spec.n_p)
    ok = c.valid
    assert ok.sum() == 24
    assert np.all(c.r[ok] == c.r_exact[ok].astype(np.float32))  # what the target receives
    assert len(np.unique(c.r[ok][:, 0])) == 24  # a different reference at every state
    if spec.runtime:  # gains and payloads away from the defaults at most states
        defaults = np.array([*(() if "gains" not in spec.runtime else
                               (spec.slow.k, spec.slow.C1, spec.fast.k, spec.fast.C1)),
                             *((0.0, 0.0, 0.0) if "payload" in spec.runtime else ())])
        assert np.sum(np.any(c.p[ok] != defaults.astype(np.float32), axis=1)) >= 18
    # error cases: r NaN (status 1); with p also p = inf (1) and an invalid p (5); all with zero torque
    expected = [1] + ([1, 5] if spec.n_p else [])
    assert list(c.status[~ok]) == expected
    assert np.array_equal(check.run.status, c.status) and np.all(check.run.u[~ok] == 0)
    assert check.host_identical == len(c.t), check.summary()  # bit for bit with the host build
    assert check.budget_used <= 1.0 and check.passed, check.summary()


def test_runtime_budget_counts_the_rounding_of_r_and_p(runtime_cfg):
    """The float budget's input term includes r and p: at a state with a payload it is larger than (t, x) alone."""
    from fjm_codegen.codegen.emit import pinv_for
    from fjm_codegen.check.reference import ReferenceController

    cases = target.make_cases(runtime_cfg, "track", "float", 4)
    ref = ReferenceController(runtime_cfg.arm, runtime_cfg.task("track"), pinv_for(runtime_cfg.pinv, "float"))
    i = int(np.flatnonzero(cases.p_exact[:, 4] > 0)[0])
    bound = ref.bind(cases.r_exact[i], cases.p_exact[i])
    with_rp = target.input_sensitivity(bound, cases.t_exact[i], cases.x_exact[i], cases.r_exact[i],
                                       cases.p_exact[i])
    alone = target.input_sensitivity(bound, cases.t_exact[i], cases.x_exact[i])
    assert np.all(with_rp > alone)


def test_runtime_firmware_fails_on_a_wrong_status(runtime_cfg):
    """The firmware checks the status of each case: expecting FJM_OK at the invalid-p case fails there."""
    emitted = target.emit_task(runtime_cfg, "carry", "float")
    cases = target.make_cases(runtime_cfg, "carry", "float", 2)
    assert cases.status[-1] == target.INVALID_PARAMETER
    cases.status[-1] = 0
    run = target.run_on_target(emitted, cases, reps=1)
    assert not run.passed and list(run.in_tolerance) == [True] * (len(cases.t) - 1) + [False]


def test_runtime_cost_against_the_baked_ellipse(runtime_checks):
    """Exact instruction counts (QEMU icount): r and p cost at most 15 % over the paper's baked ellipse.

    With 8 timed calls per state a count is resolved to 40/8 = 5 instructions. ``fjm-codegen
    target`` (48 states) measured track 924, carry 857, joints 744 against 826 for the ellipse.
    """
    base = target.baked_baseline(count=24, reps=8).instructions.mean()
    for task in RUNTIME_TASKS:
        assert runtime_checks[task].instructions.mean() <= target.RUNTIME_COST_GOAL * base, (task, base)


def test_target_command_prints_the_cost_ratio(capsys):
    from fjm_codegen.cli.main import main

    assert main(["target", "--config", RUNTIME_CONFIG, "--task", "carry", "--real", "float", "--states", "4",
                 "--reps", "2"]) == 0
    out = capsys.readouterr().out
    assert re.match(r"PASS carry\s+float\s+states=4 r\[6\] p\[3\] error_cases=3 \(statuses ok\)", out)
    mean = float(re.search(r"instructions mean=(\d+)", out).group(1))
    base = float(re.search(r"^baseline: .* mean=(\d+) \(PASS", out, re.M).group(1))
    ratio = float(re.search(r"^cost: carry float r\[6\] p\[3\] \d+ instructions/step = ([\d.]+) x", out, re.M).group(1))
    assert ratio == pytest.approx(mean / base, abs=2e-3)  # printed from unrounded means
    assert main(["target", "--config", RUNTIME_CONFIG, "--task", "joints", "--real", "float", "--states", "4",
                 "--reps", "1", "--no-cost-baseline"]) == 0
    assert "cost:" not in capsys.readouterr().out


def test_target_runtime_bad_input(tmp_path, capsys):
    """A build whose r/p sizes differ from the config's task, and --loop run of a task with inputs but no
    --reference: exit 2, one line."""
    from fjm_codegen.cli.main import main

    out = tmp_path / "gen"
    assert main(["generate", "--config", RUNTIME_CONFIG, "--task", "track", "--real", "float", "--out", str(out)]) == 0
    other = tmp_path / "other.toml"
    text = open(RUNTIME_CONFIG).read()
    assert text.count('runtime = ["gains", "payload"]') == 1
    other.write_text(text.replace('runtime = ["gains", "payload"]', 'runtime = ["payload"]'))
    capsys.readouterr()
    assert main(["target", "--config", str(other), "--dir", str(out), "--task", "track"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "takes r[6] and p[7] but the config's task 'track' has r[6] and p[3]" in err[0]
    assert main(["target", "--config", RUNTIME_CONFIG, "--task", "track", "--loop", "fci"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--reference: run --loop fci of task 'track' records a closed-loop run" in err[0]
    # the size of the stateful build is measured (the step compiles with r and p)
    assert main(["target", "size", "--config", RUNTIME_CONFIG, "--task", "track", "--loop", "fci",
                 "--real", "float"]) == 0
    assert re.search(r"^track\s+float\s+\d+\s+0\s+0\s+\d+", capsys.readouterr().out, re.M)
