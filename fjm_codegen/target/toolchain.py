"""The ARM toolchain and QEMU: which tools, flags and board; sources of a build; compile, run."""

from __future__ import annotations

import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

from fjm_codegen.codegen.emit import EmittedController, emit_controller
from fjm_codegen.codegen.harness import STRICT_CFLAGS
from fjm_codegen.config.schema import Config
from fjm_codegen.law.uk import build_law
from fjm_codegen.model.planar import derive

ARM_CC = "arm-none-eabi-gcc"


QEMU = "qemu-system-arm"


TOOLS = (ARM_CC, "arm-none-eabi-size", "arm-none-eabi-objdump", "arm-none-eabi-nm", QEMU)


#: The Cortex-M4F: Thumb-2, single-precision FPU (no double-precision one), hard-float ABI.
CPU_FLAGS = ("-mcpu=cortex-m4", "-mthumb", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard")


#: Flags every controller must compile clean under for the target.
TARGET_CFLAGS = (*CPU_FLAGS, "-Os", "-Wall", "-Wextra", "-Werror")


#: Extra flags of float builds: any silent promotion to double is an error.
FLOAT_CFLAGS = ("-Wdouble-promotion", "-Wfloat-conversion")


_QEMU_COMMON = ("-nographic", "-monitor", "none", "-serial", "none",
                "-semihosting-config", "enable=on,target=native", "-icount", "shift=0", "-kernel")


#: QEMU command line of the Cortex-M4F (the image is appended).
QEMU_ARGS = ("-M", "mps2-an386", "-cpu", "cortex-m4", *_QEMU_COMMON)


@dataclass(frozen=True)
class Cpu:
    """A target core: compiler flags, the QEMU board that emulates it, and that board's memory.

    ``flash`` and ``ram`` are ``(origin, length)`` of the two regions the test
    firmware is linked into (``templates/firmware.ld.j2``): code and constants
    at the flash origin with the vector table first, ``.data``, ``.bss`` and
    the stack in RAM. Both boards below are QEMU MPS2 images whose 4 MB ZBT
    SSRAM1 sits at 0 and whose 4 MB ZBT SSRAM 2&3 sits at 0x20000000.
    """

    name: str  #: the value of ``fjm-codegen target --cpu``
    label: str  #: how reports name it
    flags: tuple[str, ...]  #: -mcpu/-mthumb/-mfpu/-mfloat-abi
    machine: str  #: QEMU's ``-M``
    qemu_cpu: str  #: QEMU's ``-cpu``
    flash: tuple[int, int]
    ram: tuple[int, int]
    double_fpu: bool  #: the FPU does double precision (otherwise double is software, libgcc)

    @property
    def cflags(self) -> tuple[str, ...]:
        """Flags every controller must compile clean under for this core."""
        return (*self.flags, "-Os", "-Wall", "-Wextra", "-Werror")

    @property
    def qemu_args(self) -> tuple[str, ...]:
        """QEMU command line (the image is appended)."""
        return ("-M", self.machine, "-cpu", self.qemu_cpu, *_QEMU_COMMON)


_MPS2_FLASH = (0x00000000, 4 << 20)  # ZBT SSRAM1
_MPS2_RAM = (0x20000000, 4 << 20)  # ZBT SSRAM 2&3


#: The default core: a Cortex-M4F on QEMU's ``mps2-an386``.
CORTEX_M4F = Cpu(name="cortex-m4", label="Cortex-M4F", flags=CPU_FLAGS, machine="mps2-an386", qemu_cpu="cortex-m4",
                 flash=_MPS2_FLASH, ram=_MPS2_RAM, double_fpu=False)


#: A Cortex-M7 with the double-precision FPU (FPv5-D16) on QEMU's ``mps2-an500``.
CORTEX_M7 = Cpu(name="cortex-m7", label="Cortex-M7",
                flags=("-mcpu=cortex-m7", "-mthumb", "-mfpu=fpv5-d16", "-mfloat-abi=hard"),
                machine="mps2-an500", qemu_cpu="cortex-m7", flash=_MPS2_FLASH, ram=_MPS2_RAM, double_fpu=True)


#: The cores ``fjm-codegen target --cpu`` takes, by name.
CPUS = {cpu.name: cpu for cpu in (CORTEX_M4F, CORTEX_M7)}


def cpu_named(name: str | Cpu | None) -> Cpu:
    """The :class:`Cpu` called ``name`` (``None``: the Cortex-M4F); raises ``ValueError`` for an unknown one."""
    if name is None:
        return CORTEX_M4F
    if isinstance(name, Cpu):
        return name
    if name not in CPUS:
        raise ValueError(f"unknown cpu '{name}' (known: {', '.join(CPUS)})")
    return CPUS[name]


#: Every QEMU run is killed after this many seconds.
QEMU_TIMEOUT = 120.0


#: Symbols that mean dynamic memory.
HEAP_SYMBOLS = ("malloc", "_malloc_r", "free", "_free_r", "calloc", "realloc", "_sbrk", "_sbrk_r")


class TargetError(RuntimeError):
    """The toolchain or QEMU failed; the message has their output."""


def missing_tools() -> list[str]:
    """The tools of :data:`TOOLS` that are not on ``PATH``."""
    return [tool for tool in TOOLS if shutil.which(tool) is None]


def _run(cmd: list[str], timeout: float | None = None, cwd: Path | None = None) -> subprocess.CompletedProcess:
    try:
        proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=timeout,
                              stdin=subprocess.DEVNULL, cwd=cwd)
    except subprocess.TimeoutExpired as exc:
        raise TargetError(f"timed out after {timeout} s: {' '.join(map(str, cmd))}") from exc
    if proc.returncode != 0:
        raise TargetError(f"{' '.join(map(str, cmd))} (exit {proc.returncode})\n{proc.stdout}{proc.stderr}")
    return proc


def controller_cflags(real: str, cpu: str | Cpu | None = None) -> tuple[str, ...]:
    """All flags a generated controller is compiled with for the target (default: the Cortex-M4F)."""
    return (*cpu_named(cpu).cflags, *STRICT_CFLAGS, *(FLOAT_CFLAGS if real == "float" else ()))


def emit_task(config: Config, task: str, real: str) -> EmittedController:
    """Emit the controller of ``task`` with arithmetic ``real``."""
    return emit_controller(build_law(derive(config.arm), config.task(task), config.pinv), real, config.source)


def write_sources(emitted: EmittedController, directory: Path) -> Path:
    """Write the controller's files under ``directory``; returns the folder of its ``.c``."""
    for rel, text in emitted.files.items():
        path = Path(directory) / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
    return Path(directory) / emitted.task


def _real_of(emitted: EmittedController) -> str:
    from fjm_codegen.codegen.harness import controller_info

    return controller_info(emitted.header).real


def load_emitted(directory: Path, task: str, real: str | None = None) -> EmittedController:
    """The controller generated for ``task`` under ``directory`` (as ``generate --out directory`` writes it).

    ``directory/<task>/`` holds ``fjm_<task>.[ch]`` (double) and/or
    ``fjm_<task>_f.[ch]`` (float); ``real`` picks one, and may be left out when
    there is only one. The files are used exactly as they are. Raises
    ``FileNotFoundError`` or ``ValueError`` with a message naming the problem.
    """
    from fjm_codegen.codegen.emit import REALS, controller_stem
    from fjm_codegen.codegen.harness import controller_info

    folder = Path(directory) / task
    reals = [real] if real is not None else list(REALS)
    found = [r for r in reals if (folder / f"fjm_{controller_stem(task, r)}.h").is_file()]
    if not found:
        what = f"{real} controller" if real else "controller"
        raise FileNotFoundError(f"no generated {what} for task '{task}' in {directory}")
    if len(found) > 1:
        raise ValueError(f"{folder} holds a double and a float build: choose one with --real")
    header_path = folder / f"fjm_{controller_stem(task, found[0])}.h"
    try:
        info = controller_info(header_path.read_text(encoding="utf-8"))
    except ValueError as exc:
        raise ValueError(f"{header_path.name}: {exc}") from None
    if info.real != found[0] or info.stem != controller_stem(task, found[0]):
        raise ValueError(f"{header_path}: declares fjm_{info.stem}_control({info.real} ...), "
                         f"not the {found[0]} build of task '{task}'")
    source = folder / info.source_name
    if not source.is_file():
        raise FileNotFoundError(f"{folder}: {info.header_name} without {info.source_name}")
    files = {f"{task}/{info.header_name}": header_path.read_text(encoding="utf-8"),
             f"{task}/{info.source_name}": source.read_text(encoding="utf-8")}
    return EmittedController(task=task, files=files, n_instructions=0, work_size=0, real=info.real)


def compile_object(emitted: EmittedController, directory: Path, cpu: str | Cpu | None = None) -> tuple[Path, str]:
    """Cross-compile the controller for ``cpu`` (default: the Cortex-M4F) with :func:`controller_cflags`.

    Returns ``(object, compiler stderr)``; also writes the ``.su`` stack-usage
    file beside the object.
    """
    src = write_sources(emitted, directory)
    obj = Path(directory) / f"fjm_{emitted.stem}.o"
    proc = _run([ARM_CC, *controller_cflags(_real_of(emitted), cpu), "-ffunction-sections", "-fstack-usage",
                 "-c", src / f"fjm_{emitted.stem}.c", "-o", obj])
    return obj, proc.stderr


def run_qemu(image: Path, timeout: float = QEMU_TIMEOUT, cpu: str | Cpu | None = None) -> str:
    """Run ``image`` on the emulated ``cpu`` (default: the Cortex-M4F); returns what it printed."""
    try:
        proc = subprocess.run([QEMU, *cpu_named(cpu).qemu_args, str(image)], capture_output=True, text=True,
                              timeout=timeout, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired as exc:
        raise TargetError(f"QEMU did not finish within {timeout} s") from exc
    out = proc.stdout
    if "FJM-RESULT" not in out:
        raise TargetError(f"no result line from the firmware (QEMU exit {proc.returncode})\n{out}{proc.stderr}")
    return out
