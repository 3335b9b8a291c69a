"""Cortex-M7 target (double-precision FPU, QEMU mps2-an500): builds, runs, bit-for-bit checks, memory map."""
import os
import re
import subprocess

import numpy as np
import pytest

from fjm_codegen import target
from fjm_codegen.cli.main import main as cli_main

REASON = (f"needs {', '.join(target.missing_tools())} "
          "(Debian: gcc-arm-none-eabi, libnewlib-arm-none-eabi, qemu-system-arm)")
if target.missing_tools() and os.environ.get("CI"):  # in CI a missing tool is a failure, not a skip
    raise RuntimeError(REASON)
pytestmark = pytest.mark.skipif(bool(target.missing_tools()), reason=REASON)

M7 = target.CORTEX_M7


@pytest.fixture(scope="module")
def ellipse_double(paper):
    return target.emit_task(paper, "ellipse", "double")


@pytest.fixture(scope="module")
def m7_check(paper, ellipse_double):
    return target.check_on_target(paper, "ellipse", "double", count=24, reps=8, emitted=ellipse_double, cpu=M7)


def test_cpus_and_cli_names_agree():
    """The command line's --cpu choices are the package's cores, the M4F first (the default)."""
    from fjm_codegen.cli.target import CPU_NAMES

    assert CPU_NAMES == tuple(target.CPUS) and CPU_NAMES[0] == target.CORTEX_M4F.name
    assert target.cpu_named(None) is target.CORTEX_M4F
    assert target.cpu_named("cortex-m7") is M7
    assert "-mfpu=fpv5-d16" in M7.flags and "-mfloat-abi=hard" in M7.flags
    assert M7.qemu_args[:4] == ("-M", "mps2-an500", "-cpu", "cortex-m7")
    assert target.CORTEX_M4F.qemu_args == target.QEMU_ARGS
    with pytest.raises(ValueError, match="unknown cpu 'cortex-m0'"):
        target.cpu_named("cortex-m0")


def test_double_uses_the_double_fpu(ellipse_double, tmp_path):
    """The M7 double object has no software double and uses f64 instructions; no heap, no recursion."""
    fp = target.footprint(ellipse_double, tmp_path, cpu=M7)
    assert fp.warnings == ""
    assert fp.heap_free and fp.recursion_free and fp.indirect_calls == ()
    assert not any(s.startswith("__aeabi_d") for s in fp.externals), fp.externals
    dis = subprocess.run(["arm-none-eabi-objdump", "-d", str(tmp_path / f"fjm_{ellipse_double.stem}.o")],
                         capture_output=True, text=True, check=True).stdout
    for insn in ("vmul.f64", "vadd.f64", "vdiv.f64"):
        assert insn in dis, insn
    m4 = target.footprint(ellipse_double, tmp_path / "m4")
    assert any(s.startswith("__aeabi_d") for s in m4.externals)  # the M4F does double in software


def test_float_build_stays_single_precision(paper, tmp_path):
    """The float build on the M7 compiles clean with the promotion warnings and uses no double at all."""
    fp = target.footprint(target.emit_task(paper, "ellipse", "float"), tmp_path, cpu=M7)
    assert fp.warnings == "" and fp.heap_free and fp.recursion_free
    assert not any(s.startswith("__aeabi_d") for s in fp.externals), fp.externals
    assert not {"sin", "cos", "sqrt", "fmin", "fmax"} & set(fp.externals), fp.externals
    dis = subprocess.run(["arm-none-eabi-objdump", "-d", str(tmp_path / "fjm_ellipse_f.o")],
                         capture_output=True, text=True, check=True).stdout
    assert "vmul.f32" in dis and ".f64" not in dis


def test_check_passes_bit_for_bit(m7_check):
    """Against the reference within 1e-9; bit for bit with the host when both use the same sin/cos."""
    c = m7_check
    assert c.run.cpu == "cortex-m7" and c.exact is not None
    assert c.passed, c.summary()
    assert c.max_error <= target.DOUBLE_TOLERANCE
    assert c.exact_identical == len(c.cases.t) == 24
    assert c.exact.passed  # the shared sine and cosine also meet the reference's tolerance
    assert np.max(np.abs(c.exact.u - c.cases.u_ref).max(axis=1) / c.cases.scale) <= target.DOUBLE_TOLERANCE
    assert "cpu=cortex-m7" in c.summary() and "bit_for_bit(shared sin/cos)=24/24" in c.summary()


def test_bit_for_bit_comparison_can_fail(paper, ellipse_double, m7_check):
    """The shared sin/cos is what makes the torques equal: without it on the host, some states differ."""
    from fjm_codegen.codegen.harness import compile_emitted

    cases = m7_check.cases
    _, u_glibc = compile_emitted(ellipse_double).batch(cases.t, cases.x)
    same = np.all(m7_check.exact.u == u_glibc, axis=1)
    assert 0 < np.sum(~same), "expected glibc's sin/cos to differ from the shared ones at some state"
    # and the newlib build on the target differs from the shared-libm build at some state too
    assert np.any(np.any(m7_check.run.u != m7_check.exact.u, axis=1))


def test_instructions_exact_and_far_below_soft_double(paper, ellipse_double, m7_check):
    """Counts repeat exactly from run to run; hardware double costs a fraction of the M4F's software double."""
    cases = target.make_cases(paper, "ellipse", "double", 4)
    a = target.run_on_target(ellipse_double, cases, reps=4, cpu=M7)
    b = target.run_on_target(ellipse_double, cases, reps=4, cpu=M7)
    assert np.array_equal(a.instructions, b.instructions) and np.array_equal(a.u, b.u)
    assert a.instructions_per_tick > 0
    m4 = target.run_on_target(ellipse_double, cases, reps=4)
    assert a.instructions.mean() * 10 < m4.instructions.mean(), (a.instructions.mean(), m4.instructions.mean())
    assert m7_check.instructions.max() < 5000


def test_memory_map_of_the_image(paper, ellipse_double, tmp_path):
    """Code at the an500's flash origin (vector table first); data, bss and the stack in its RAM."""
    cases = target.make_cases(paper, "ellipse", "double", 2)
    image = target.build_firmware(ellipse_double, cases, tmp_path, reps=1, cpu=M7)
    script = (tmp_path / "firmware.ld").read_text()
    assert "mps2-an500 (Cortex-M7)" in script
    assert "ORIGIN = 0x00000000, LENGTH = 4M" in script and "ORIGIN = 0x20000000, LENGTH = 4M" in script
    symbols = {}
    for line in subprocess.run(["arm-none-eabi-nm", str(image)], capture_output=True, text=True,
                               check=True).stdout.splitlines():
        parts = line.split()
        if len(parts) == 3:
            symbols[parts[2]] = int(parts[0], 16)
    ram_lo, ram_hi = M7.ram[0], M7.ram[0] + M7.ram[1]
    assert symbols["__stack"] == ram_hi
    assert ram_lo <= symbols["__bss_start__"] <= symbols["__bss_end__"] < ram_hi
    assert symbols["fjm_vectors"] == M7.flash[0]
    assert M7.flash[0] < symbols["fjm_reset"] < M7.flash[0] + M7.flash[1]


def _relink_without_fpu_enable(image_dir, emitted):
    startup = image_dir / "firmware_startup.c"
    text = startup.read_text()
    assert "CPACR |= 0xFu << 20;" in text
    startup.write_text(text.replace("CPACR |= 0xFu << 20;", ""))
    image = image_dir / "no_fpu.elf"
    subprocess.run([target.ARM_CC, *M7.cflags, f"-I{image_dir / emitted.task}", "--specs=rdimon.specs", "-T",
                    str(image_dir / "firmware.ld"), str(startup), str(image_dir / "firmware_main.c"),
                    str(image_dir / f"fjm_{emitted.stem}.o"), "-lm", "-o", str(image)], check=True)
    return image


def test_fpu_enable_and_board_matter(paper, ellipse_double, tmp_path):
    """The image runs on the an500; without the CPACR write, or on the M4F's board, it faults."""
    cases = target.make_cases(paper, "ellipse", "double", 2)
    image = target.build_firmware(ellipse_double, cases, tmp_path, reps=1, cpu=M7)
    out = target.run_qemu(image, cpu=M7)
    assert "FJM-RESULT PASS" in out
    with pytest.raises(target.TargetError, match="no result line"):
        target.run_qemu(image, timeout=30.0)  # Cortex-M4 on mps2-an386: no double-precision FPU
    with pytest.raises(target.TargetError, match="no result line"):
        target.run_qemu(_relink_without_fpu_enable(tmp_path, ellipse_double), timeout=30.0, cpu=M7)


def test_stateful_step_on_the_m7(paper):
    """The stateful double step for [loop.fci] on the M7: within DOUBLE_HOST_TOLERANCE of the host, statuses as the reference."""
    check = target.check_steps_on_target(paper, "ellipse", "double", "fci", count=16, reps=2, cpu=M7,
                                         with_footprint=False, check_law=False)
    assert check.passed, check.summary()
    assert check.run.cpu == "cortex-m7" and "cpu=cortex-m7" in check.summary()
    assert check.ref_error <= target.STEP_DOUBLE_TOLERANCE
    assert check.run.instructions.mean() * 10 < 79_000  # the M4F's software double step: about 88,000


def test_cli_m7_run_and_size(capsys):
    """As a user runs it: one PASS line per controller naming the core; exit 0; size of the M7 build."""
    assert cli_main(["target", "--cpu", "cortex-m7", "--task", "angle", "--states", "8", "--reps", "2"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 2 and all(line.startswith("PASS angle") and "cpu=cortex-m7" in line for line in out)
    double = next(line for line in out if " double " in line)
    assert re.search(r"bit_for_bit\(shared sin/cos\)=8/8", double)
    assert cli_main(["target", "size", "--cpu", "cortex-m7", "--task", "angle", "--real", "double"]) == 0
    size = capsys.readouterr().out.splitlines()
    assert size[1].split()[:2] == ["angle", "double"] and size[1].split()[-2:] == ["no", "no"]


def test_cli_default_stays_the_m4f(capsys):
    """Without --cpu the line is the M4F's, as before (no cpu= field, no bit-for-bit field)."""
    assert cli_main(["target", "--task", "angle", "--real", "double", "--states", "4", "--reps", "1"]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("PASS angle      double states=4 ") and "cpu=" not in line and "bit_for_bit" not in line


def test_cli_bad_cpu_is_one_line(capsys):
    assert cli_main(["target", "--cpu", "cortex-m9"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["fjm-codegen: error: argument --cpu: invalid choice: 'cortex-m9' "
                   "(choose from 'cortex-m4', 'cortex-m7')"]
