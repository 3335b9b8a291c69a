"""Firmware images for the stateless law: render, link, run under QEMU, read what they print."""

from __future__ import annotations

import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fjm_codegen.codegen.emit import EmittedController, template_environment
from fjm_codegen.target.cases import Cases
from fjm_codegen.target.toolchain import (
    ARM_CC,
    FLOAT_CFLAGS,
    QEMU_TIMEOUT,
    Cpu,
    _real_of,
    _run,
    compile_object,
    cpu_named,
    run_qemu,
    write_sources,
)


def write_image_files(directory: Path, cpu: str | Cpu | None = None) -> tuple[Path, Path]:
    """Write the start-up code and the linker script of a test firmware for ``cpu``; returns both paths."""
    cpu = cpu_named(cpu)
    env = template_environment()
    fields = dict(machine=cpu.machine, label=cpu.label, flash_origin=f"0x{cpu.flash[0]:08X}",
                  flash_length=f"{cpu.flash[1] >> 20}M", ram_origin=f"0x{cpu.ram[0]:08X}",
                  ram_length=f"{cpu.ram[1] >> 20}M",
                  fpu="single and double precision" if cpu.double_fpu else "single precision")
    startup = Path(directory) / "firmware_startup.c"
    startup.write_text(env.get_template("firmware_startup.c.j2").render(**fields))
    script = Path(directory) / "firmware.ld"
    script.write_text(env.get_template("firmware.ld.j2").render(**fields))
    return startup, script


def _hex_literal(value: float, real: str) -> str:
    text = float(value).hex()
    return text + "f" if real == "float" else text


@dataclass
class TargetRun:
    """The parsed output of one firmware run.

    ``instructions[k]`` is the count of one call of the controller at state ``k``
    (the timing loop's own overhead, measured on an empty function, removed).
    """

    task: str
    real: str
    status: np.ndarray
    u: np.ndarray
    instructions: np.ndarray
    stack_measured: np.ndarray
    in_tolerance: np.ndarray
    passed: bool
    result_line: str
    instructions_per_tick: float
    output: str = field(repr=False, default="")
    cpu: str = "cortex-m4"  #: the :class:`~fjm_codegen.target.toolchain.Cpu` it ran on


def _runtime_sizes(emitted: EmittedController, cases: Cases) -> tuple[int, int]:
    """``(n_r, n_p)`` of the controller's header; the cases must have as many columns."""
    from fjm_codegen.codegen.harness import controller_info

    info = controller_info(emitted.header)
    if (info.n_r, info.n_p) != (cases.r.shape[1], cases.p.shape[1]):
        raise ValueError(f"fjm_{emitted.stem}.h takes r[{info.n_r}] and p[{info.n_p}], but the task "
                         f"'{cases.task}' of the config has r[{cases.r.shape[1]}] and p[{cases.p.shape[1]}] "
                         "(generated from another config?)")
    return info.n_r, info.n_p


def build_firmware(emitted: EmittedController, cases: Cases, directory: Path, reps: int = 8,
                   cal_spins: int = 20000, objects: list[Path] | None = None,
                   cpu: str | Cpu | None = None) -> Path:
    """Cross-compile the controller and the test firmware for ``cases`` and ``cpu``; returns the ELF image.

    ``cpu`` is a :class:`~fjm_codegen.target.toolchain.Cpu` or its name (default: the Cortex-M4F).

    ``objects``, if given, replace the controller's own object: they must
    define ``fjm_<stem>_control`` with the API of ``emitted``'s header (used to
    measure other implementations of the same law).
    """
    directory = Path(directory)
    real = _real_of(emitted)
    if objects is None:
        objects = [compile_object(emitted, directory, cpu)[0]]
    else:
        write_sources(emitted, directory)
    env = template_environment()
    n, nx = cases.u_ref.shape[1], cases.x.shape[1]
    n_r, n_p = _runtime_sizes(emitted, cases)
    rows = [dict(t=_hex_literal(cases.t[k], real), x=[_hex_literal(v, real) for v in cases.x[k]],
                 r=[_c_value(v, real) for v in cases.r[k]], p=[_c_value(v, real) for v in cases.p[k]],
                 status=int(cases.status[k]),
                 u_ref=[_hex_literal(v, "double") for v in cases.u_ref[k]],
                 tol=[_hex_literal(v, "double") for v in cases.tol[k]]) for k in range(len(cases.t))]
    main = directory / "firmware_main.c"
    main.write_text(env.get_template("firmware_main.c.j2").render(
        name=emitted.stem, real=real, n=n, nx=nx, n_r=n_r, n_p=n_p, count=len(rows), reps=reps,
        cal_spins=cal_spins, cases=rows))
    startup, script = write_image_files(directory, cpu)
    image = directory / f"fjm_{emitted.stem}_{real}.elf"
    _run([ARM_CC, *cpu_named(cpu).cflags, *(FLOAT_CFLAGS if real == "float" else ()), f"-I{directory / emitted.task}",
          "--specs=rdimon.specs", "-T", script, startup, main, *objects, "-lm", "-o", image])
    return image


def _decode(word: str, real: str) -> float:
    raw = int(word, 16).to_bytes(4 if real == "float" else 8, "big")
    return float(np.frombuffer(raw, dtype=">f4" if real == "float" else ">f8")[0])


def parse_output(output: str, task: str, real: str, reps: int) -> TargetRun:
    """Turn the firmware's lines into arrays (see ``templates/firmware_main.c.j2``)."""
    cal = re.search(r"^FJM-CAL (\d+) (\d+) (\d+)$", output, re.M)
    spins, t1, t2 = map(int, cal.groups())
    per_tick = 2 * spins / (t2 - t1)  # the extra spins are 2 instructions each
    null_ticks = int(re.search(r"^FJM-NULL \d+ (\d+)$", output, re.M).group(1))
    status, u, insn, stack, ok = [], [], [], [], []
    for line in output.splitlines():
        if line.startswith("FJM-U "):
            parts = line.split()
            status.append(int(parts[2]))
            insn.append((int(parts[3]) - null_ticks) * per_tick / reps)
            stack.append(int(parts[4]))
            ok.append(parts[5] == "ok")
            u.append([_decode(w, real) for w in parts[6:]])
    result = re.search(r"^FJM-RESULT .*$", output, re.M).group(0)
    return TargetRun(task=task, real=real, status=np.array(status), u=np.array(u), instructions=np.array(insn),
                     stack_measured=np.array(stack), in_tolerance=np.array(ok),
                     passed=result.startswith("FJM-RESULT PASS"), result_line=result,
                     instructions_per_tick=per_tick, output=output)


def run_on_target(emitted: EmittedController, cases: Cases, reps: int = 8, directory: Path | None = None,
                  timeout: float = QEMU_TIMEOUT, objects: list[Path] | None = None,
                  cpu: str | Cpu | None = None) -> TargetRun:
    """Build the firmware for ``cases`` and ``cpu`` (default: the Cortex-M4F), run it under QEMU, parse its output."""
    with tempfile.TemporaryDirectory(prefix="fjm-fw-") as tmp:
        work = Path(directory or tmp)
        work.mkdir(parents=True, exist_ok=True)
        image = build_firmware(emitted, cases, work, reps=reps, objects=objects, cpu=cpu)
        run = parse_output(run_qemu(image, timeout, cpu), emitted.task, _real_of(emitted), reps)
        run.cpu = cpu_named(cpu).name
        return run


def _c_value(value: float, real: str) -> str:
    """An exact C literal of ``value``, non-finite values included."""
    if np.isnan(value):
        return "NAN"
    if np.isinf(value):
        return "INFINITY" if value > 0 else "-INFINITY"
    return _hex_literal(value, real)
