"""The Cortex-M4F target: cross-compilation, footprint, on-target runs under QEMU, costs.

Controllers are built with the GNU Arm toolchain for a Cortex-M4F
(:data:`CPU_FLAGS`: single-precision FPU, hard-float ABI) and run on QEMU's
``mps2-an386`` board inside a small firmware (``templates/firmware_*.j2``)
that evaluates them at states the host writes into a generated table and
prints the exact bits of every torque over semihosting.

Instruction counts come from QEMU's ``-icount shift=0``, under which virtual
time advances by one nanosecond per instruction: SysTick, clocked from the
core clock, then counts instructions in a fixed ratio that the firmware
calibrates against a loop of known length. The counts are exact and repeat
from run to run; they are instructions, not cycles.

Float builds are checked against an error budget (:func:`float_budget`)
derived from the rounding of the inputs and of the law's torque-sized
intermediates, both amplified by the stiff joint's fast loop; double builds
must match the reference to :data:`DOUBLE_TOLERANCE` and the host's double
build to :data:`DOUBLE_HOST_TOLERANCE`. Host costs (:func:`host_cost`) need
valgrind.
"""

from __future__ import annotations

import math
import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import Config
from .emit import EmittedController, emit_controller, pinv_for, template_environment
from .harness import STRICT_CFLAGS, compiler
from .law import build_law
from .model import derive
from .reference import ReferenceController
from .verify import TOLERANCE, sample_states, sample_states_runtime

ARM_CC = "arm-none-eabi-gcc"
QEMU = "qemu-system-arm"
TOOLS = (ARM_CC, "arm-none-eabi-size", "arm-none-eabi-objdump", "arm-none-eabi-nm", QEMU)

#: The Cortex-M4F: Thumb-2, single-precision FPU (no double-precision one), hard-float ABI.
CPU_FLAGS = ("-mcpu=cortex-m4", "-mthumb", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard")
#: Flags every controller must compile clean under for the target.
TARGET_CFLAGS = (*CPU_FLAGS, "-Os", "-Wall", "-Wextra", "-Werror")
#: Extra flags of float builds: any silent promotion to double is an error.
FLOAT_CFLAGS = ("-Wdouble-promotion", "-Wfloat-conversion")
#: QEMU command line (the image is appended).
QEMU_ARGS = ("-M", "mps2-an386", "-cpu", "cortex-m4", "-nographic", "-monitor", "none", "-serial", "none",
             "-semihosting-config", "enable=on,target=native", "-icount", "shift=0", "-kernel")
#: Every QEMU run is killed after this many seconds.
QEMU_TIMEOUT = 120.0

#: Unit roundoff of IEEE single precision.
FLOAT_UNIT_ROUNDOFF = 2.0 ** -24
#: Float error budget factor: see :func:`float_budget`.
FLOAT_BUDGET_FACTOR = 8.0
#: Double builds on the target against the NumPy reference (relative to the torque scale).
DOUBLE_TOLERANCE = TOLERANCE
#: Double builds on the target against the host's double build (relative to the torque scale).
DOUBLE_HOST_TOLERANCE = 1e-12
#: States whose singular-value ratio lies within this factor of the pseudo-inverse
#: cutoff are not used: Moore-Penrose is discontinuous there.
CUTOFF_MARGIN = 1.05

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


def controller_cflags(real: str) -> tuple[str, ...]:
    """All flags a generated controller is compiled with for the target."""
    return (*TARGET_CFLAGS, *STRICT_CFLAGS, *(FLOAT_CFLAGS if real == "float" else ()))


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
    from .harness import controller_info

    return controller_info(emitted.header).real


def load_emitted(directory: Path, task: str, real: str | None = None) -> EmittedController:
    """The controller generated for ``task`` under ``directory`` (as ``generate --out directory`` writes it).

    ``directory/<task>/`` holds ``fjm_<task>.[ch]`` (double) and/or
    ``fjm_<task>_f.[ch]`` (float); ``real`` picks one, and may be left out when
    there is only one. The files are used exactly as they are. Raises
    ``FileNotFoundError`` or ``ValueError`` with a message naming the problem.
    """
    from .emit import REALS, controller_stem
    from .harness import controller_info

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


def compile_object(emitted: EmittedController, directory: Path) -> tuple[Path, str]:
    """Cross-compile the controller to an object file with :func:`controller_cflags`.

    Returns ``(object, compiler stderr)``; also writes the ``.su`` stack-usage
    file beside the object.
    """
    src = write_sources(emitted, directory)
    obj = Path(directory) / f"fjm_{emitted.stem}.o"
    proc = _run([ARM_CC, *controller_cflags(_real_of(emitted)), "-ffunction-sections", "-fstack-usage",
                 "-c", src / f"fjm_{emitted.stem}.c", "-o", obj])
    return obj, proc.stderr


# ---------------------------------------------------------------- footprint


@dataclass(frozen=True)
class Footprint:
    """Memory of one controller on the target, in bytes.

    ``text``/``data``/``bss`` are the controller's own object; ``linked_*`` an
    image holding only the controller and what it pulls from libm/libc/libgcc.
    ``stack`` is the worst case over the call graph of that image: the
    controller's frames from ``-fstack-usage``, library frames from their
    prologues (``push``/``vpush``/``sub sp``).
    """

    task: str
    real: str
    text: int
    data: int
    bss: int
    linked_text: int
    linked_data: int
    linked_bss: int
    stack: int
    stack_own: int
    externals: tuple[str, ...]
    heap_symbols: tuple[str, ...]
    cycles: tuple[tuple[str, ...], ...]
    indirect_calls: tuple[str, ...]
    warnings: str = ""

    @property
    def heap_free(self) -> bool:
        return not self.heap_symbols

    @property
    def recursion_free(self) -> bool:
        return not self.cycles


def _size(path: Path) -> tuple[int, int, int]:
    out = _run(["arm-none-eabi-size", path]).stdout.splitlines()
    text, data, bss = out[1].split()[:3]
    return int(text), int(data), int(bss)


def _stack_usage(su: Path) -> dict[str, int]:
    """``function -> bytes`` from a GCC ``.su`` file (dynamic frames are an error)."""
    usage = {}
    for line in su.read_text().splitlines():
        where, size, kind = line.rsplit("\t", 2)
        if kind.strip() != "static":
            raise TargetError(f"{where}: stack frame is {kind.strip()}, not static")
        usage[where.rsplit(":", 1)[-1]] = int(size)
    return usage


_FUNC = re.compile(r"^([0-9a-f]+) <([^>]+)>:$")
_CALL = re.compile(r"\t(bl|blx|b|b\.w|b\.n|bx)(?:eq|ne|cs|cc|mi|pl|vs|vc|hi|ls|ge|lt|gt|le)?(?:\.w|\.n)?\t"
                   r"(?:([0-9a-f]+) <([^>+]+)(?:\+0x[0-9a-f]+)?>|(r\d+|lr|ip))")
_PUSH = re.compile(r"\t(push|stmdb)(?:\.w)?\t(?:sp!, )?\{([^}]*)\}")
_VPUSH = re.compile(r"\tvpush\t\{([^}]*)\}")
_SUBSP = re.compile(r"\tsub(?:\.w|w)?\tsp, (?:sp, )?#(\d+)")


def _reg_count(regs: str) -> int:
    count = 0
    for part in regs.split(","):
        part = part.strip()
        if "-" in part:
            lo, hi = part.split("-")
            count += int(hi[1:]) - int(lo[1:]) + 1
        elif part:
            count += 1
    return count


def call_graph(disassembly: str) -> tuple[dict[str, set[str]], dict[str, int], set[str]]:
    """Direct calls, prologue stack bytes and functions with indirect calls, from ``objdump -d``.

    A branch to another function (a tail call) counts as a call; register
    branches other than ``bx lr`` are indirect calls.
    """
    graph: dict[str, set[str]] = {}
    frame: dict[str, int] = {}
    indirect: set[str] = set()
    current = None
    for line in disassembly.splitlines():
        m = _FUNC.match(line)
        if m:
            current = m.group(2)
            graph[current], frame[current] = set(), 0
            continue
        if current is None:
            continue
        c = _CALL.search(line)
        if c:
            target, reg = c.group(3), c.group(4)
            if target and target != current:
                graph[current].add(target)
            elif reg and reg != "lr" and c.group(1) in ("blx", "bx"):
                indirect.add(current)
        p = _PUSH.search(line)
        if p:
            frame[current] += 4 * _reg_count(p.group(2))
        v = _VPUSH.search(line)
        if v:  # d registers are 8 bytes, s registers 4
            frame[current] += (8 if v.group(1).strip().startswith("d") else 4) * _reg_count(v.group(1))
        s = _SUBSP.search(line)
        if s:
            frame[current] += int(s.group(1))
    return graph, frame, indirect


def find_cycles(graph: dict[str, set[str]]) -> list[tuple[str, ...]]:
    """Every cycle found by depth-first search (one per back edge)."""
    cycles, state = [], {}

    def visit(node, path):
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                cycles.append(tuple(path[path.index(nxt):]))
            elif nxt not in state:
                visit(nxt, path)
        path.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [])
    return cycles


def worst_stack(graph: dict[str, set[str]], frame: dict[str, int], root: str) -> int:
    """Largest sum of frames along any call chain from ``root`` (the graph must be acyclic)."""
    memo: dict[str, int] = {}

    def depth(node):
        if node not in memo:
            memo[node] = frame.get(node, 0) + max((depth(c) for c in graph.get(node, ())), default=0)
        return memo[node]

    return depth(root)


def footprint(emitted: EmittedController, directory: Path | None = None, entry: str | None = None,
              keep: tuple[str, ...] = ()) -> Footprint:
    """Cross-compile ``emitted`` and measure its memory (see :class:`Footprint`).

    ``entry`` is the function the image and the stack bound start from
    (default ``fjm_<stem>_control``); ``keep`` are further functions the image
    keeps (for a stateful controller: ``entry`` its step, ``keep`` its init).
    """
    with tempfile.TemporaryDirectory(prefix="fjm-size-") as tmp:
        work = Path(directory or tmp)
        real = _real_of(emitted)
        obj, warnings = compile_object(emitted, work)
        text, data, bss = _size(obj)
        own = _stack_usage(obj.with_suffix(".su"))
        entry = entry or f"fjm_{emitted.stem}_control"
        image = work / f"fjm_{emitted.stem}_closure.elf"
        # only the controller and what it needs: the entry point is the control function
        _run([ARM_CC, *CPU_FLAGS, "-nostartfiles", "-Wl,--gc-sections", f"-Wl,-e,{entry}",
              *(f"-Wl,--undefined={name}" for name in keep), obj, "-lm", "-o", image])
        ltext, ldata, lbss = _size(image)
        symbols = _run(["arm-none-eabi-nm", image]).stdout.split()
        externals = sorted({s for s in _run(["arm-none-eabi-nm", "-u", obj]).stdout.split() if s != "U"})
        graph, frame, indirect = call_graph(_run(["arm-none-eabi-objdump", "-d", image]).stdout)
        frame.update(own)  # the compiler's figures where it has them
        cycles = find_cycles(graph)
        stack = worst_stack(graph, frame, entry) if not cycles else -1
        return Footprint(
            task=emitted.task, real=real, text=text, data=data, bss=bss, linked_text=ltext, linked_data=ldata,
            linked_bss=lbss, stack=stack, stack_own=worst_stack({k: v & set(own) for k, v in graph.items()},
                                                                own, entry),
            externals=tuple(externals), heap_symbols=tuple(s for s in HEAP_SYMBOLS if s in symbols),
            cycles=tuple(cycles), indirect_calls=tuple(sorted(indirect)), warnings=warnings)


# ---------------------------------------------------------------- states and budget


@dataclass
class Cases:
    """States for an on-target run, with the reference torques and tolerances.

    ``x`` and ``t`` are what the target receives (rounded to ``float`` for a float
    build); ``u_ref`` is the reference at the unrounded ``t_exact``, ``x_exact``.
    For a task with run-time inputs or parameters, ``r`` and ``p`` are the rows
    the target receives (rounded likewise; ``r_exact``, ``p_exact`` unrounded);
    they have zero columns otherwise. ``status`` is the status each case must
    return: ``FJM_OK`` for the sampled states, and for a task with ``r`` or
    ``p`` a few cases at the end (:data:`ERROR_CASES`) with a non-finite or an
    invalid entry, which must return the error code and zero torque
    (``u_ref`` and ``tol`` zero). ``limit`` is the torque limit of each joint:
    a case whose reference torques are all below it (:attr:`unclipped`)
    compares the law itself, one at the limit only the clip.
    """

    task: str
    real: str
    t: np.ndarray
    x: np.ndarray
    t_exact: np.ndarray
    x_exact: np.ndarray
    u_ref: np.ndarray
    tol: np.ndarray
    scale: np.ndarray
    singular: np.ndarray
    r: np.ndarray | None = None
    p: np.ndarray | None = None
    r_exact: np.ndarray | None = None
    p_exact: np.ndarray | None = None
    status: np.ndarray | None = None
    limit: np.ndarray | None = None

    def __post_init__(self):
        count = len(self.t)
        for name in ("r", "p", "r_exact", "p_exact"):
            if getattr(self, name) is None:
                setattr(self, name, np.zeros((count, 0)))
        if self.status is None:
            self.status = np.zeros(count, dtype=int)

    @property
    def valid(self) -> np.ndarray:
        """The cases that must return ``FJM_OK`` (the sampled states)."""
        return self.status == 0

    @property
    def unclipped(self) -> np.ndarray:
        """The sampled states whose reference torques are all below the limit (compared before any clip)."""
        if self.limit is None:
            return self.valid.copy()
        return self.valid & np.all(np.abs(self.u_ref) < np.asarray(self.limit, dtype=float), axis=1)


#: A check compares the law only where its torques are below the limit: a stateless check on the target
#: fails unless at least this fraction of its sampled states is compared unclipped (the verification
#: states are placed for it: about 9 in 10 are, see :func:`fjm_codegen.verify.sample_states`).
MIN_UNCLIPPED_FRACTION = 0.5
#: A stateful check warns when fewer than this fraction of the torques of its recorded sequence lie below
#: the limit (from rest the law starts at the limit, and at 1 kHz the paper's fast gains
#: keep it there); the law of the build is then judged at sampled states (:class:`StepCheck`).
MIN_STEP_UNCLIPPED_FRACTION = 0.25


def unclipped_needed(count: int, fraction: float) -> int:
    """How many of ``count`` compared cases must be unclipped: ``ceil(fraction * count)``, at least 1."""
    return max(1, math.ceil(fraction * count - 1e-9))


#: Status codes of the generated C (``FJM_ERR_NONFINITE_INPUT``, ``FJM_ERR_INVALID_PARAMETER``).
NONFINITE_INPUT = 1
INVALID_PARAMETER = 5
#: The error cases appended for a task with run-time inputs or parameters: (what, array, slot, value,
#: expected status); ``slot`` None is k_fast, or the payload mass without run-time gains (valid: > 0, >= 0).
ERROR_CASES = (("r[0] = NaN", "r", 0, np.nan, NONFINITE_INPUT), ("p[last] = +inf", "p", -1, np.inf, NONFINITE_INPUT),
               ("k_fast (or, without run-time gains, the payload mass) = -1", "p", None, -1.0, INVALID_PARAMETER))


def input_sensitivity(reference: ReferenceController, t: float, x: np.ndarray, r=None, p=None) -> np.ndarray:
    """``sum_j |du_i/dv_j| |v_j|`` over the inputs ``v = (t, x[, r, p])``, by central differences.

    Rounding input ``v_j`` to float moves it by at most ``u |v_j|`` (``u`` the unit
    roundoff), so ``u`` times this is the first-order torque error that the float
    representation of the inputs alone causes. ``r`` and ``p`` are the run-time
    inputs and parameters ``reference`` is bound to (see
    :meth:`~fjm_codegen.reference.ReferenceController.bind`); they are rounded too.
    """
    r = np.zeros(0) if r is None else np.asarray(r, dtype=float).reshape(-1)
    p = np.zeros(0) if p is None else np.asarray(p, dtype=float).reshape(-1)
    nx = len(x)
    v = np.concatenate([[t], x, r, p])
    has_r, has_p = bool(reference.task.inputs), bool(reference.task.runtime)

    def torque(w):
        if w is v or (not r.size and not p.size):
            return reference(w[0], w[1:1 + nx])
        rr, pp = w[1 + nx:1 + nx + r.size], w[1 + nx + r.size:]
        bound = reference.bind(rr if has_r else None, pp if has_p else None)
        return bound(w[0], w[1:1 + nx])

    total = np.zeros(reference.arm.n)
    for j in range(v.size):
        if v[j] == 0.0:
            continue
        h = 1e-6 * abs(v[j])
        hi, lo = v.copy(), v.copy()
        hi[j] += h
        lo[j] -= h
        du = (torque(hi) - torque(lo)) / (2 * h)
        total += np.abs(du) * abs(v[j])
    return total


def fast_gain(reference: ReferenceController, t: float, x: np.ndarray) -> float:
    """``max_ij |du_raw_i / dq_motor_j| / K_j``: how much the fast law amplifies a torque error.

    The fast law acts on ``e_f = K (q_motor - q_link) - e_s``, so an error in any
    torque-sized quantity (``e_s``, the slow torque) reaches ``u`` multiplied by
    this gain; for the paper's law it is ``1 + |C1_f| k_f J / (mu K)``, about 150.
    ``u_raw`` is linear in ``q_motor``, so a difference quotient is exact.
    """
    n = reference.arm.n
    K = np.asarray(reference.arm.stiffness)
    base = reference.parts(t, x)["u_raw"]
    gain = 0.0
    for j in range(n):
        h = 1e-6 * max(1.0, abs(x[2 * n + j]))
        xp = x.copy()
        xp[2 * n + j] += h
        gain = max(gain, float(np.max(np.abs(reference.parts(t, xp)["u_raw"] - base))) / h / K[j])
    return gain


def float_budget(reference: ReferenceController, t: float, x: np.ndarray, r=None, p=None) -> np.ndarray:
    """Absolute tolerance (N m, per torque) of a float32 controller at ``(t, x)``.

    For a task with run-time inputs or parameters, ``reference`` is bound to
    ``r`` and ``p`` (their rounding counts among the inputs).

    ``FLOAT_BUDGET_FACTOR * u * (input_sensitivity + G * scale)`` with the unit
    roundoff ``u = 2^-24``, ``G`` the :func:`fast_gain` and ``scale =
    max(max_i |u_raw,i|, 1e-3 * torque_limit)``.

    - The first term is the unavoidable error of feeding float inputs: through
      ``e = K (q_motor - q_link)`` the stiff joint multiplies the rounding of
      each angle by ``K`` and by ``G`` (for the paper's arm about 0.06 N m at
      ``|q| = pi``).
    - The second is the rounding of the law's torque-sized intermediates
      (unclipped), which the fast law passes on multiplied by ``G``.
    - The factor covers the number of such roundings that add up: at 6000
      sampled states of the paper's three tasks the error reached 2.1 times
      ``u * (...)``, so 8 leaves a margin of about 4.
    """
    u_raw = reference.parts(t, x)["u_raw"]  # the sums are formed at this size, before the clip
    scale = max(np.max(np.abs(u_raw)), 1e-3 * max(reference.arm.torque_limit))
    return FLOAT_BUDGET_FACTOR * FLOAT_UNIT_ROUNDOFF * (input_sensitivity(reference, t, x, r, p)
                                                        + fast_gain(reference, t, x) * scale)


def _near_cutoff(reference: ReferenceController, t: float, x: np.ndarray) -> bool:
    if reference.pinv.method != "svd":
        return False
    s = np.linalg.svd(reference.parts(t, x)["Phi"], compute_uv=False)
    if s[0] == 0:
        return False
    ratio = s[-1] / s[0] / reference.pinv.rcond
    return 1 / CUTOFF_MARGIN < ratio < CUTOFF_MARGIN


def make_cases(config: Config, task: str, real: str, count: int, seed: int = 0) -> Cases:
    """``count`` verification states of ``task`` (the families of :func:`fjm_codegen.verify.sample_states`).

    For a task with run-time inputs or parameters the states come with ``r``
    and ``p`` drawn by :func:`fjm_codegen.verify.sample_runtime` (the
    reference bound to each state's), and the :data:`ERROR_CASES` follow them.
    """
    spec = config.task(task)
    reference = ReferenceController(config.arm, spec, pinv_for(config.pinv, real))
    rng = np.random.default_rng([seed, count, *task.encode(), real == "float"])
    runtime = bool(spec.inputs or spec.runtime)
    if runtime:
        t, x, singular, r, p = sample_states_runtime(reference, 2 * count, rng)
        bound = [reference.bind(r[i] if spec.inputs else None, p[i] if spec.runtime else None)
                 for i in range(len(t))]
    else:
        t, x, singular = sample_states(reference, 2 * count, rng)
        r, p = np.zeros((len(t), 0)), np.zeros((len(t), 0))
        bound = [reference] * len(t)
    keep = np.array([not _near_cutoff(bound[i], t[i], x[i]) for i in range(len(t))])
    index = np.flatnonzero(keep)[:count]
    t, x, singular, r, p = t[index], x[index], singular[index], r[index], p[index]
    bound = [bound[i] for i in index]
    dtype = np.float32 if real == "float" else np.float64

    def rounded(a):
        return a.astype(dtype).astype(float)

    u_ref = np.array([bound[i](t[i], x[i]) for i in range(len(t))])
    scale = np.maximum(np.abs(u_ref).max(axis=1), 1e-3 * max(config.arm.torque_limit))
    if real == "float":
        tol = np.array([float_budget(bound[i], t[i], x[i], r[i], p[i]) for i in range(len(t))])
    else:
        tol = DOUBLE_TOLERANCE * np.repeat(scale[:, None], config.arm.n, axis=1)
    status = np.zeros(len(t), dtype=int)
    if runtime:  # the error cases: at the first state, one bad entry each
        extra = []
        layout = spec.parameter_layout()
        for _what, array, slot, value, code in ERROR_CASES:
            rows = {"r": r[0].copy(), "p": p[0].copy()}
            if not rows[array].size:
                continue
            if slot is None:
                slot = layout.index("k_fast" if "k_fast" in layout else "payload_mass")
            rows[array][slot] = value
            extra.append((rows["r"], rows["p"], code))
        n = config.arm.n
        t = np.concatenate([t, np.full(len(extra), t[0])])
        x = np.vstack([x, np.repeat(x[:1], len(extra), axis=0)])
        r = np.vstack([r, [e[0] for e in extra]]) if extra else r
        p = np.vstack([p, [e[1] for e in extra]]) if extra else p
        u_ref = np.vstack([u_ref, np.zeros((len(extra), n))])
        tol = np.vstack([tol, np.zeros((len(extra), n))])
        scale = np.concatenate([scale, np.full(len(extra), 1e-3 * max(config.arm.torque_limit))])
        singular = np.concatenate([singular, np.zeros(len(extra), dtype=bool)])
        status = np.concatenate([status, [e[2] for e in extra]]).astype(int)
    return Cases(task, real, rounded(t), rounded(x), t, x, u_ref, tol, scale, singular,
                 r=rounded(r), p=rounded(p), r_exact=r, p_exact=p, status=status,
                 limit=np.broadcast_to(np.asarray(config.arm.torque_limit, dtype=float), (config.arm.n,)).copy())


# ---------------------------------------------------------------- firmware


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


def _runtime_sizes(emitted: EmittedController, cases: Cases) -> tuple[int, int]:
    """``(n_r, n_p)`` of the controller's header; the cases must have as many columns."""
    from .harness import controller_info

    info = controller_info(emitted.header)
    if (info.n_r, info.n_p) != (cases.r.shape[1], cases.p.shape[1]):
        raise ValueError(f"fjm_{emitted.stem}.h takes r[{info.n_r}] and p[{info.n_p}], but the task "
                         f"'{cases.task}' of the config has r[{cases.r.shape[1]}] and p[{cases.p.shape[1]}] "
                         "(generated from another config?)")
    return info.n_r, info.n_p


def build_firmware(emitted: EmittedController, cases: Cases, directory: Path, reps: int = 8,
                   cal_spins: int = 20000, objects: list[Path] | None = None) -> Path:
    """Cross-compile the controller and the test firmware for ``cases``; returns the ELF image.

    ``objects``, if given, replace the controller's own object: they must
    define ``fjm_<stem>_control`` with the API of ``emitted``'s header (used to
    measure other implementations of the same law).
    """
    directory = Path(directory)
    real = _real_of(emitted)
    if objects is None:
        objects = [compile_object(emitted, directory)[0]]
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
    startup = directory / "firmware_startup.c"
    startup.write_text(env.get_template("firmware_startup.c.j2").render())
    script = directory / "firmware.ld"
    script.write_text(env.get_template("firmware.ld.j2").render())
    image = directory / f"fjm_{emitted.stem}_{real}.elf"
    _run([ARM_CC, *TARGET_CFLAGS, *(FLOAT_CFLAGS if real == "float" else ()), f"-I{directory / emitted.task}",
          "--specs=rdimon.specs", "-T", script, startup, main, *objects, "-lm", "-o", image])
    return image


def run_qemu(image: Path, timeout: float = QEMU_TIMEOUT) -> str:
    """Run ``image`` on the emulated Cortex-M4F; returns what it printed."""
    try:
        proc = subprocess.run([QEMU, *QEMU_ARGS, str(image)], capture_output=True, text=True, timeout=timeout,
                              stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired as exc:
        raise TargetError(f"QEMU did not finish within {timeout} s") from exc
    out = proc.stdout
    if "FJM-RESULT" not in out:
        raise TargetError(f"no result line from the firmware (QEMU exit {proc.returncode})\n{out}{proc.stderr}")
    return out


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
                  timeout: float = QEMU_TIMEOUT, objects: list[Path] | None = None) -> TargetRun:
    """Build the firmware for ``cases``, run it under QEMU and parse what it printed."""
    with tempfile.TemporaryDirectory(prefix="fjm-fw-") as tmp:
        work = Path(directory or tmp)
        work.mkdir(parents=True, exist_ok=True)
        image = build_firmware(emitted, cases, work, reps=reps, objects=objects)
        return parse_output(run_qemu(image, timeout), emitted.task, _real_of(emitted), reps)


@dataclass
class TargetCheck:
    """One controller run on the target and compared with the reference and the host build.

    ``max_error`` is ``max |u_target - u_ref| / scale`` (scale as in
    :mod:`fjm_codegen.verify`); ``budget_used`` the largest ratio of the error to
    the per-torque tolerance (float: :func:`float_budget`). ``host_error`` is the
    largest difference to the same controller compiled for the host, relative
    to the scale: float builds must agree bit for bit (same IEEE single
    operations, no contraction under ``-std=c99``, the same sine and cosine
    code), double builds to :data:`DOUBLE_HOST_TOLERANCE` (libm's ``sin``/``cos``
    differ in the last bit).
    """

    cases: Cases
    run: TargetRun
    max_error: float
    budget_used: float
    host_error: float
    host_identical: int

    @property
    def status_ok(self) -> bool:
        """Every case returned the status it must (``FJM_OK``, or the error code of an error case)."""
        return len(self.run.status) == len(self.cases.status) and np.array_equal(self.run.status, self.cases.status)

    @property
    def instructions(self) -> np.ndarray:
        """Instructions per call at the sampled states (the error cases, which return early, left out)."""
        return self.run.instructions[self.cases.valid]

    @property
    def unclipped(self) -> int:
        """Sampled states compared with every torque below the limit."""
        return int(np.sum(self.cases.unclipped))

    @property
    def enough_unclipped(self) -> bool:
        """At least :data:`MIN_UNCLIPPED_FRACTION` of the sampled states compared unclipped."""
        return self.unclipped >= unclipped_needed(int(np.sum(self.cases.valid)), MIN_UNCLIPPED_FRACTION)

    @property
    def passed(self) -> bool:
        host_ok = (self.host_identical == len(self.cases.t) if self.cases.real == "float"
                   else self.host_error <= DOUBLE_HOST_TOLERANCE)
        return (self.run.passed and self.status_ok and self.budget_used <= 1.0 and host_ok
                and self.enough_unclipped)

    def unclipped_text(self) -> str:
        valid = int(np.sum(self.cases.valid))
        text = f"unclipped={self.unclipped}/{valid}"
        if not self.enough_unclipped:
            text += (f" (TOO FEW: at least {unclipped_needed(valid, MIN_UNCLIPPED_FRACTION)} must be compared "
                     f"below the torque limit)")
        return text

    def summary(self) -> str:
        r, c = self.run, self.cases
        n_err = int(np.sum(~c.valid))
        errors = (f" error_cases={n_err} ({'statuses ok' if self.status_ok else 'WRONG STATUS'})"
                  if n_err else "")
        runtime = f" r[{c.r.shape[1]}] p[{c.p.shape[1]}]" if c.r.shape[1] or c.p.shape[1] else ""
        insn = self.instructions
        return (f"{'PASS' if self.passed else 'FAIL'} {r.task:<10} {r.real:<6} states={int(np.sum(c.valid))}"
                f"{runtime}{errors} {self.unclipped_text()} max_rel_err={self.max_error:.2e} "
                f"budget_used={self.budget_used:.2f} "
                f"host_diff={self.host_error:.1e} (identical {self.host_identical}/{len(r.u)}) "
                f"instructions mean={insn.mean():.0f} max={insn.max():.0f} "
                f"stack={r.stack_measured.max()} B")


def check_on_target(config: Config, task: str, real: str, count: int = 48, reps: int = 8, seed: int = 0,
                    directory: Path | None = None, timeout: float = QEMU_TIMEOUT,
                    emitted: EmittedController | None = None) -> TargetCheck:
    """Emit ``task`` in ``real``, run it under QEMU at ``count`` states and compare (see :class:`TargetCheck`).

    ``emitted``, if given, is checked instead of a fresh emission (for
    instance files read by :func:`load_emitted`); its arithmetic must be ``real``.
    """
    from .harness import compile_emitted

    if emitted is None:
        emitted = emit_task(config, task, real)
    elif emitted.real != real:
        raise ValueError(f"the controller is a {emitted.real} build, not {real}")
    cases = make_cases(config, task, real, count, seed)
    run = run_on_target(emitted, cases, reps=reps, directory=directory, timeout=timeout)
    if len(run.u) != len(cases.t):
        raise TargetError(f"expected {len(cases.t)} cases, the target printed {len(run.u)}")
    _, u_host = compile_emitted(emitted).batch(cases.t, cases.x, r=cases.r, p=cases.p)
    return TargetCheck(cases=cases, run=run, **_errors(cases, run.u, u_host))


def _errors(cases: Cases, u: np.ndarray, u_host: np.ndarray) -> dict:
    """``max_error``, ``budget_used``, ``host_error`` and ``host_identical`` of torques ``u``.

    The error cases must give exactly zero torque: any other value uses an
    infinite budget.
    """
    err = np.abs(u - cases.u_ref)
    ok = cases.valid
    used = (err[ok] / cases.tol[ok]).max() if ok.any() else 0.0
    if np.any(err[~ok] != 0):
        used = np.inf
    return dict(max_error=float((err.max(axis=1) / cases.scale).max()), budget_used=float(used),
                host_error=float((np.abs(u - u_host).max(axis=1) / cases.scale).max()),
                host_identical=int(np.sum(np.all(u == u_host, axis=1))))


#: Goal for a float controller that takes r and p: instructions per step at most this many times the
#: baked ellipse's (the paper preset, float).
RUNTIME_COST_GOAL = 1.15


def baked_baseline(count: int = 48, reps: int = 8, seed: int = 0, timeout: float = QEMU_TIMEOUT) -> TargetCheck:
    """The paper preset's ``ellipse`` task (its reference and gains baked in), float, checked on the target.

    The baseline against which :data:`RUNTIME_COST_GOAL` is measured.
    """
    from .config import load

    return check_on_target(load(), "ellipse", "float", count=count, reps=reps, seed=seed, timeout=timeout)


def check_float_on_host(config: Config, task: str, controller, count: int = 200,
                        seed: int = 0) -> tuple[float, float, Cases]:
    """Compare a float controller compiled for the host with the reference under :func:`float_budget`.

    ``controller`` is a :class:`fjm_codegen.harness.CompiledController` of a
    float build. The host build computes what the target computes bit for bit
    (see :class:`TargetCheck`), so this checks more states quickly. Returns
    ``(max relative error, budget used, cases)``; the budget holds when the
    second value is at most 1 and every status is ``FJM_OK``.
    """
    cases = make_cases(config, task, "float", count, seed)
    status, u = controller.batch(cases.t, cases.x, r=cases.r, p=cases.p)
    e = _errors(cases, u, u)
    used = e["budget_used"] if np.array_equal(status, cases.status) else np.inf
    return e["max_error"], used, cases


# ---------------------------------------------------------------- host cost


@dataclass(frozen=True)
class HostCost:
    """Per-call cost of a controller on the build machine."""

    instructions: float  # callgrind, mean over the states
    ns: float  # wall clock, median of repeated passes


def host_cost(emitted: EmittedController, cases: Cases, passes: int = 200,
              directory: Path | None = None) -> HostCost:
    """Instructions per call (valgrind callgrind) and ns per call (clock_gettime) on the host."""
    with tempfile.TemporaryDirectory(prefix="fjm-host-") as tmp:
        work = Path(directory or tmp)
        src = write_sources(emitted, work)
        real = _real_of(emitted)
        n_r, n_p = _runtime_sizes(emitted, cases)
        rows = [dict(t=_hex_literal(cases.t[k], real), x=[_hex_literal(v, real) for v in cases.x[k]],
                     r=[_hex_literal(v, real) for v in cases.r[k]], p=[_hex_literal(v, real) for v in cases.p[k]])
                for k in np.flatnonzero(cases.valid)]
        main = work / "host_cost.c"
        main.write_text(template_environment().get_template("firmware_host_cost.c.j2").render(
            name=emitted.stem, real=real, nx=cases.x.shape[1], n=cases.u_ref.shape[1], n_r=n_r, n_p=n_p,
            count=len(rows), cases=rows))
        exe = work / "host_cost"
        # -z now: resolve libm at load time, not inside the first counted call
        _run([*compiler(), *STRICT_CFLAGS, "-O2", f"-I{src}", src / f"fjm_{emitted.stem}.c", main, "-lm",
              "-Wl,-z,now", "-o", exe])
        out = _run([exe, str(passes)]).stdout
        ns = float(re.search(r"ns_per_call (\S+)", out).group(1))
        prof = work / "callgrind.out"
        _run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={prof}",
              f"--toggle-collect=fjm_{emitted.stem}_control", exe, "1"])
        totals = re.search(r"^(?:totals|summary): (\d+)", prof.read_text(), re.M)
        return HostCost(instructions=int(totals.group(1)) / len(rows), ns=ns)



# ---------------------------------------------------------------- the stateful controller of a loop


#: Double builds of a stateful controller on the target against the independent Python evaluation of
#: the step (CasADi's ``Phi``, NumPy's law): the tolerance of ``verify``, relative to the torque scale
#: (and to ``max(1, |x|)`` for the estimate). Measured on the paper's ellipse: below 6e-12.
STEP_DOUBLE_TOLERANCE = TOLERANCE
#: Float builds against the same double evaluation of each step from the build's own state, relative
#: as above. Empirical, not derived: over 300 samples of the paper's three tasks at 1 and 10 kHz the
#: torques reached 9.2e-4 of the torque scale and the estimate 2.2e-6, and a stateless float step
#: reaches 6e-3 (:func:`float_budget`). It catches a wrong model or law, not a last-bit difference
#: (the bit-for-bit host comparison does that).
STEP_FLOAT_TOLERANCE = 1e-2
#: Samples of the recorded sequence that carry no measurement (a dropout, as ``simulate --dropout``).
STEP_DROPOUT = 3


def emit_loop_task(config: Config, task: str, real: str, loop: str) -> EmittedController:
    """Emit ``task`` with the stateful API for the config's ``[loop.<loop>]`` (as ``generate --loop``)."""
    from .estimator import design

    est = design(config.arm, config.loop(loop))
    return emit_controller(build_law(derive(config.arm), config.task(task), config.pinv), real, config.source,
                           estimator=est)


@dataclass
class StepCases:
    """A sequence of measurements for a stateful controller, with the Python evaluation of its steps.

    ``t[k]``, ``y[k]`` are what sample ``k`` receives (rounded to ``float`` for a
    float build; some ``y`` are not finite), ``x0`` what ``init`` receives.
    ``status_ref``, ``u_ref`` and ``x_ref`` (the estimate after the step) are
    :func:`reference_steps` of exactly these inputs, in double, run on its own
    (the whole sequence, from ``x0``). ``scale`` is the torque scale of each
    sample, ``max(|u_ref|, 1e-3 * torque_limit)``.
    """

    task: str
    real: str
    loop: str
    x0: np.ndarray
    t: np.ndarray
    y: np.ndarray
    status_ref: np.ndarray
    u_ref: np.ndarray
    x_ref: np.ndarray
    scale: np.ndarray
    r: np.ndarray | None = None
    p: np.ndarray | None = None


def step_payload(config: Config, task: str) -> tuple[float, float, float] | None:
    """The payload of a recorded run of a task with a runtime payload: half the last link's mass at its tip.

    ``None`` for a task without a runtime payload.
    """
    if "payload" not in config.task(task).runtime:
        return None
    return 0.5 * config.arm.mass[-1], float(config.arm.length[-1]), 0.1 * config.arm.inertia[-1]


def reference_steps(config: Config, task: str, real: str, loop: str, x0, t, y, observed=None, r=None, p=None):
    """``(status, u, x)`` of every step, computed in Python from the same design as the generated code.

    ``r[k]`` and ``p[k]`` (finite and valid) are what step ``k`` receives for a
    task with run-time inputs or parameters: the law is bound to them and the
    predictions carry ``p[k]``'s payload.

    With ``observed = (u, x)``, the torques and estimates a build printed after
    each step, every step ``k`` starts from that build's state after step
    ``k - 1`` (its estimate and committed torques; which measurements were
    used does not depend on them), so each step is checked on its own and
    rounding differences are not carried from step to step.

    An independent evaluation of what ``fjm_<stem>_step`` does (see
    :mod:`fjm_codegen.estimator`): ``Phi`` evaluated by CasADi, the correction
    with the designed gain in NumPy, the law by
    :class:`~fjm_codegen.reference.ReferenceController` (with the cutoff of a
    ``real`` build), the measurement check and coasting as documented in the
    generated header.
    """
    from .estimator import design, step_function
    from .loop import COASTING

    est = design(config.arm, config.loop(loop))
    spec = config.task(task)
    with_payload = "payload" in spec.runtime
    phi = step_function(config.arm, est.period, est.substeps, payload=with_payload)
    base = ReferenceController(config.arm, spec, pinv_for(config.pinv, real))
    law = base
    at = spec.parameter_layout().index("payload_mass") if with_payload else 0
    n, delay, meas = config.arm.n, est.loop.delay, list(est.measured)
    x = np.array(x0, dtype=float)
    a = np.zeros((delay + 1, n))
    y_last, since, started = x[meas].copy(), 0, False
    status, us, xs = [], [], []
    for k in range(len(t)):
        if observed is not None and k > 0:
            u_obs, x_obs = observed
            x = np.array(x_obs[k - 1], dtype=float)
            a = np.array([u_obs[k - 1 - delay + j] if k - 1 - delay + j >= 0 else np.zeros(n)
                          for j in range(delay + 1)], dtype=float)
        if spec.inputs or spec.runtime:
            law = base.bind(r[k] if spec.inputs else None, p[k] if spec.runtime else None)
        predict = ((lambda v, w, load=np.asarray(p[k][at:at + 3], dtype=float): phi(v, w, load)) if with_payload
                   else phi)
        xp = np.array(predict(x, a[0])).ravel() if started else x.copy()
        yk = np.asarray(y[k], dtype=float)
        use = bool(np.all(np.isfinite(yk)) and np.all(np.abs(yk - y_last) <= est.max_jump * (since + 1)
                                                           + est.jump_floor))
        if use:
            x = xp + est.gain @ (yk - xp[meas])
            y_last, since = yk.copy(), 0
        else:
            x = xp
            since = min(since + 1, est.max_coast + 1)
        started = True
        z = x.copy()
        for j in range(1, delay + 1):
            z = np.array(predict(z, a[j])).ravel()
        code, u = 0, np.zeros(n)
        if not np.isfinite(t[k]):
            code = 1
        if not np.all(np.isfinite(z)):
            code = 2
        if since > est.max_coast:
            code = 4
        if code == 0:
            parts = law.parts(t[k] + delay * est.period, z)
            u = parts["u"] if np.all(np.isfinite(parts["u_raw"])) else np.zeros(n)
            code = 0 if np.all(np.isfinite(parts["u_raw"])) else 2
        if code == 0 and since > 0:
            code = COASTING
        a[:-1] = a[1:]
        a[-1] = u
        status.append(code)
        us.append(u.copy())
        xs.append(x.copy())
    return np.array(status), np.array(us), np.array(xs)


def make_step_cases(config: Config, task: str, real: str, loop: str, count: int, reference=None) -> StepCases:
    """``count`` samples measured in a closed-loop run of ``task`` through ``[loop.<loop>]``.

    The run is :func:`fjm_codegen.simulate.simulate` from rest with the double
    stateful controller, a dropout of :data:`STEP_DROPOUT` samples (not
    finite) from sample ``count // 2``, and afterwards one angle of one more
    sample replaced by infinity; ``y`` holds the quantised angles the
    controller measured (and with measured rates the exact rates, as the loop
    engine gives them). Deterministic.

    A task with run-time inputs needs ``reference`` (a
    :class:`~fjm_codegen.signals.ReferenceSignal`); step ``k`` gets ``r`` at
    ``t[k] + delay / rate``, when its torque acts. A task with run-time
    parameters gets the configured gains and, with a runtime payload, the
    payload of :func:`step_payload`, which the recorded run's plant carries
    too.
    """
    from .simulate import simulate

    lm = config.loop(loop)
    n = config.arm.n
    spec = config.task(task)
    if spec.inputs and reference is None:
        raise ValueError(f"task '{task}' takes its reference at run time ({', '.join(spec.inputs)}): "
                         f"give reference=")
    load = step_payload(config, task)
    k_drop = count // 2
    run = simulate(config, task, loop=loop, horizon=count / lm.rate, dropout=(k_drop / lm.rate, STEP_DROPOUT),
                   reference=reference if spec.inputs else None, payload=load)
    t, meas, xs = run.t[:count], run.meas[:count].copy(), run.x[:count]
    if len(t) < count:
        raise TargetError(f"the recorded run has {len(t)} samples, not {count}")
    k_inf = min(k_drop + STEP_DROPOUT + 4, count - 1)
    meas[k_inf, n - 1] = np.inf  # one channel of one sample: the whole sample is not used
    y = meas
    from .estimator import design

    ny = design(config.arm, lm).ny
    if ny > 2 * n:  # measured rates: exact, [dq_link, dq_motor]
        y = np.hstack([meas, xs[:, n:2 * n], xs[:, 3 * n:4 * n]])
    dtype = np.float32 if real == "float" else np.float64
    t_in = t.astype(dtype).astype(float)
    y_in = y.astype(dtype).astype(float)
    x0 = np.zeros(4 * n)
    r_in = (np.asarray(reference(t + lm.delay / lm.rate)).reshape(len(t), spec.n_r).astype(dtype).astype(float)
            if spec.inputs else np.zeros((len(t), 0)))
    p_in = np.tile(np.array(spec.parameter_values(load), dtype=float), (len(t), 1)).astype(dtype).astype(float)
    status, u_ref, x_ref = reference_steps(config, task, real, loop, x0, t_in, y_in, r=r_in, p=p_in)
    scale = np.maximum(np.abs(u_ref).max(axis=1), 1e-3 * max(config.arm.torque_limit))
    return StepCases(task, real, loop, x0, t_in, y_in, status, u_ref, x_ref, scale, r=r_in, p=p_in)


def _c_value(value: float, real: str) -> str:
    """An exact C literal of ``value``, non-finite values included."""
    if np.isnan(value):
        return "NAN"
    if np.isinf(value):
        return "INFINITY" if value > 0 else "-INFINITY"
    return _hex_literal(value, real)


@dataclass
class StepRun:
    """The parsed output of one run of the stateful driver (target or host).

    ``u[k]`` and ``x[k]`` are the torques and the state estimate after the step
    of sample ``k``; on the target ``instructions[k]`` is the count of one step
    (the copy of the state and the timing loop's own overhead removed) and
    ``stack_measured[k]`` the stack it used.
    """

    status: np.ndarray
    u: np.ndarray
    x: np.ndarray
    instructions: np.ndarray
    stack_measured: np.ndarray
    in_tolerance: np.ndarray
    passed: bool
    result_line: str
    output: str = field(repr=False, default="")


def _render_step_main(emitted: EmittedController, cases: StepCases, host: bool, reps: int = 8,
                      cal_spins: int = 20000, expected=None) -> str:
    from .harness import controller_info

    info = controller_info(emitted.header)
    real = info.real
    ny = cases.y.shape[1]
    rows = []
    for k in range(len(cases.t)):
        row = dict(t=_c_value(cases.t[k], real), y=[_c_value(v, real) for v in cases.y[k]],
                   r=[_c_value(v, real) for v in cases.r[k]] if cases.r is not None else [],
                   p=[_c_value(v, real) for v in cases.p[k]] if cases.p is not None else [])
        if expected is not None:
            status, u, tol = expected
            row.update(status=int(status[k]), u_ref=[_hex_literal(v, "double") for v in u[k]],
                       tol=[_hex_literal(v, "double") for v in tol[k]])
        rows.append(row)
    return template_environment().get_template("firmware_step_main.c.j2").render(
        name=emitted.stem, real=real, n=info.n_links, nx=info.n_state, ny=ny, count=len(rows), reps=reps,
        n_r=info.n_r, n_p=info.n_p,
        cal_spins=cal_spins, host=host, x0=[_c_value(v, real) for v in cases.x0], cases=rows)


def parse_step_output(output: str, real: str, reps: int, target: bool = True) -> StepRun:
    """Turn the FJM-S lines of the stateful driver into arrays (see ``templates/firmware_step_main.c.j2``)."""
    per_tick, null_ticks = 1.0, 0
    if target:
        spins, t1, t2 = map(int, re.search(r"^FJM-CAL (\d+) (\d+) (\d+)$", output, re.M).groups())
        per_tick = 2 * spins / (t2 - t1)
        null_ticks = int(re.search(r"^FJM-NULL \d+ (\d+)$", output, re.M).group(1))
    status, u, x, insn, stack, ok = [], [], [], [], [], []
    for line in output.splitlines():
        if line.startswith("FJM-S "):
            head, tail = line.split(" :")
            parts = head.split()
            status.append(int(parts[2]))
            insn.append((int(parts[3]) - null_ticks) * per_tick / reps if target else 0.0)
            stack.append(int(parts[4]))
            ok.append(parts[5] == "ok")
            u.append([_decode(w, real) for w in parts[6:]])
            x.append([_decode(w, real) for w in tail.split()])
    result = re.search(r"^FJM-RESULT .*$", output, re.M).group(0)
    return StepRun(status=np.array(status), u=np.array(u), x=np.array(x), instructions=np.array(insn),
                   stack_measured=np.array(stack), in_tolerance=np.array(ok),
                   passed=result.startswith("FJM-RESULT PASS"), result_line=result, output=output)


def run_steps_on_host(emitted: EmittedController, cases: StepCases, directory: Path | None = None) -> StepRun:
    """The same sequence through the same controller source compiled for the host (``cc -O2``, strict flags)."""
    with tempfile.TemporaryDirectory(prefix="fjm-hoststep-") as tmp:
        work = Path(directory or tmp)
        work.mkdir(parents=True, exist_ok=True)
        src = write_sources(emitted, work)
        real = _real_of(emitted)
        main = work / "host_step_main.c"
        main.write_text(_render_step_main(emitted, cases, host=True))
        exe = work / f"host_step_{emitted.stem}"
        _run([*compiler(), *STRICT_CFLAGS, *(FLOAT_CFLAGS if real == "float" else ()), "-O2", f"-I{src}",
              src / f"fjm_{emitted.stem}.c", main, "-lm", "-o", exe])
        return parse_step_output(_run([exe]).stdout, real, 1, target=False)


def build_step_firmware(emitted: EmittedController, cases: StepCases, expected, directory: Path,
                        reps: int = 8) -> Path:
    """Cross-compile the stateful controller and its test firmware; returns the ELF image.

    ``expected`` is ``(status, u, tol)`` per sample, against which the firmware
    gives its own verdict.
    """
    directory = Path(directory)
    real = _real_of(emitted)
    obj = compile_object(emitted, directory)[0]
    env = template_environment()
    main = directory / "firmware_step_main.c"
    main.write_text(_render_step_main(emitted, cases, host=False, reps=reps, expected=expected))
    startup = directory / "firmware_startup.c"
    startup.write_text(env.get_template("firmware_startup.c.j2").render())
    script = directory / "firmware.ld"
    script.write_text(env.get_template("firmware.ld.j2").render())
    image = directory / f"fjm_{emitted.stem}_{real}_step.elf"
    _run([ARM_CC, *TARGET_CFLAGS, *(FLOAT_CFLAGS if real == "float" else ()), f"-I{directory / emitted.task}",
          "--specs=rdimon.specs", "-T", script, startup, main, obj, "-lm", "-o", image])
    return image


@dataclass
class StepCheck:
    """A stateful controller run on the target over a measured sequence, against the host and Python.

    - ``host_error``: largest ``|u_target - u_host| / scale``; float builds must
      be bit-identical to the host's build in every torque and every component
      of the estimate (``host_identical`` counts the samples that are), double
      builds within :data:`DOUBLE_HOST_TOLERANCE` (libm's ``sin``/``cos`` differ in
      the last bit between newlib and the host's C library).
    - ``host_state_error``, ``ref_state_error``: the same for the state
      estimate after each step, relative to ``max(1, |x|_inf)`` of that step
      (at 1 kHz the law saturates at most samples, so the torques alone say
      little; the estimate carries everything the step computed), under the
      same tolerances.
    - ``ref_error``: largest ``|u_target - u_ref| / scale`` against
      :func:`reference_steps` of each step from the target's own state before
      it (``observed``); double builds must stay within
      :data:`STEP_DOUBLE_TOLERANCE`, float builds within the empirical
      :data:`STEP_FLOAT_TOLERANCE`. Step by step, because the sequence as a
      whole amplifies rounding where the loop's rate is below what the fast
      gains need (1 kHz for the paper's 10 kHz law): from ``x0`` on, double
      runs on two machines drift apart by a factor of about 10 every 10 to 20
      samples there.
    - ``drift``: largest difference of the estimate to the reference run on
      its own over the whole sequence (``x_ref``), relative to ``max(1, |x|)``;
      reported, not checked (see above).
    - every status must equal the host's and the step-by-step reference's.
    - ``unclipped``: torques of the steps whose torques were computed
      (status ``FJM_OK`` or ``FJM_COASTING``; ``computed`` counts these
      torques, steps times joints) that lie below the limit in the reference,
      i.e. where the comparison sees the law and not only the clip. From rest
      the law starts at the limit, and at 1 kHz the paper's fast gains keep it
      there (in ``fci``, of 96 torques: 6 for the paper's angle task, 5 for
      velocity, 3 for the ellipse, 0 for ``examples/runtime.toml``'s track),
      so the summary warns below :data:`MIN_STEP_UNCLIPPED_FRACTION`.
    - ``law``: the same build's ``fjm_<stem>_control`` (the law ``step``
      calls, the same static function) checked at sampled verification
      states like ``target run`` without ``--loop`` (:class:`TargetCheck`,
      with its own :data:`MIN_UNCLIPPED_FRACTION`); it must pass too, so a
      PASS never rests on clipped torques alone.
    """

    cases: StepCases
    run: StepRun
    host: StepRun
    host_error: float
    host_identical: int
    ref_error: float
    host_state_error: float
    ref_state_error: float
    status_ref: np.ndarray
    drift: float
    footprint: Footprint | None = None
    unclipped: int = 0
    computed: int = 0  # torques computed (steps with FJM_OK or FJM_COASTING in the reference, times joints)
    law: TargetCheck | None = None

    @property
    def status_ok(self) -> bool:
        return (np.array_equal(self.run.status, self.host.status)
                and np.array_equal(self.run.status, self.status_ref))

    @property
    def passed(self) -> bool:
        if self.cases.real == "float":
            host_ok = self.host_identical == len(self.cases.t)
            ref_ok = max(self.ref_error, self.ref_state_error) <= STEP_FLOAT_TOLERANCE
        else:
            host_ok = max(self.host_error, self.host_state_error) <= DOUBLE_HOST_TOLERANCE
            ref_ok = max(self.ref_error, self.ref_state_error) <= STEP_DOUBLE_TOLERANCE
        law_ok = self.law is None or self.law.passed
        return self.run.passed and self.status_ok and host_ok and ref_ok and law_ok

    @property
    def few_unclipped(self) -> bool:
        return self.unclipped < unclipped_needed(self.computed, MIN_STEP_UNCLIPPED_FRACTION)

    def summary(self) -> str:
        r, c = self.run, self.cases
        codes = ", ".join(f"{code}:{int(np.sum(r.status == code))}" for code in sorted(set(r.status.tolist())))
        line = (f"{'PASS' if self.passed else 'FAIL'} {c.task:<10} {c.real:<6} loop={c.loop} steps={len(r.u)} "
                f"(status {codes}) host_diff={self.host_error:.1e} (estimate {self.host_state_error:.1e}; "
                f"identical {self.host_identical}/{len(r.u)}) ref_err={self.ref_error:.1e} "
                f"(estimate {self.ref_state_error:.1e}; drift {self.drift:.1e}) "
                f"unclipped torques={self.unclipped}/{self.computed} "
                f"instructions/step mean={r.instructions.mean():.0f} max={r.instructions.max():.0f} stack={r.stack_measured.max()} B")
        if self.footprint is not None:
            fp = self.footprint
            line += f" text={fp.text} data={fp.data} bss={fp.bss} stack_static={fp.stack} B"
        if self.law is not None:
            law = self.law
            line += (f"; law at sampled states: {'pass' if law.passed else 'FAIL'} states={int(np.sum(law.cases.valid))} "
                     f"{law.unclipped_text()} max_rel_err={law.max_error:.2e} budget_used={law.budget_used:.2f}")
        if self.few_unclipped:
            needed = unclipped_needed(self.computed, MIN_STEP_UNCLIPPED_FRACTION)
            line += (f"\n  warning: only {self.unclipped} of the {self.computed} torques of the steps are below the limit "
                     f"(fewer than {needed}, {100 * MIN_STEP_UNCLIPPED_FRACTION:g} %): the sequence compares "
                     f"mostly clipped torques; "
                     + ("the law is judged at the sampled states above" if self.law is not None
                        else "the law itself is not compared"))
        return line


def check_steps_on_target(config: Config, task: str, real: str, loop: str, count: int = 48, reps: int = 8,
                          directory: Path | None = None, timeout: float = QEMU_TIMEOUT,
                          emitted: EmittedController | None = None, with_footprint: bool = True,
                          reference=None, check_law: bool = True, seed: int = 0) -> StepCheck:
    """Emit the stateful ``task`` for ``loop`` in ``real``, run it under QEMU over a measured sequence, compare.

    See :func:`make_step_cases` for the sequence (and ``reference``, the
    run-time inputs of a task that declares them) and :class:`StepCheck` for
    the verdict; ``emitted``, if given, is checked instead of a fresh emission.
    With ``check_law`` the same build's law is also checked at ``count``
    sampled states (seeded by ``seed``), see :class:`StepCheck`.
    """
    if emitted is None:
        emitted = emit_loop_task(config, task, real, loop)
    elif emitted.real != real:
        raise ValueError(f"the controller is a {emitted.real} build, not {real}")
    if f"int fjm_{emitted.stem}_step(" not in emitted.header:
        raise ValueError(f"fjm_{emitted.stem}.h has no stateful API (generate it with --loop)")
    cases = make_step_cases(config, task, real, loop, count, reference=reference)
    with tempfile.TemporaryDirectory(prefix="fjm-step-") as tmp:
        work = Path(directory or tmp)
        work.mkdir(parents=True, exist_ok=True)
        host = run_steps_on_host(emitted, cases, work / "host")
        scale = np.maximum(np.abs(host.u).max(axis=1), 1e-3 * max(config.arm.torque_limit))
        tol = (np.zeros_like(host.u) if real == "float"
               else DOUBLE_HOST_TOLERANCE * np.repeat(scale[:, None], host.u.shape[1], axis=1))
        image = build_step_firmware(emitted, cases, (host.status, host.u, tol), work / "target", reps=reps)
        run = parse_step_output(run_qemu(image, timeout), real, reps)
        fp = footprint(emitted, work / "size", entry=f"fjm_{emitted.stem}_step",
                       keep=(f"fjm_{emitted.stem}_init",)) if with_footprint else None
    if len(run.u) != len(cases.t) or len(host.u) != len(cases.t):
        raise TargetError(f"expected {len(cases.t)} steps, the target printed {len(run.u)}, the host {len(host.u)}")
    same = np.all(run.u == host.u, axis=1) & np.all(run.x == host.x, axis=1)

    def state_error(a, b):
        return float((np.abs(a - b).max(axis=1) / np.maximum(1.0, np.abs(b).max(axis=1))).max())

    status, u_ref, x_ref = reference_steps(config, task, real, loop, cases.x0, cases.t, cases.y,
                                           observed=(run.u, run.x), r=cases.r, p=cases.p)
    scale = np.maximum(np.abs(u_ref).max(axis=1), 1e-3 * max(config.arm.torque_limit))
    limit = np.broadcast_to(np.asarray(config.arm.torque_limit, dtype=float), (config.arm.n,))
    from .loop import COASTING

    computed = np.repeat(np.isin(status, (0, COASTING))[:, None], config.arm.n, axis=1)
    unclipped = computed & (np.abs(u_ref) < limit)
    law = None
    if check_law:
        law = check_on_target(config, task, real, count=count, reps=reps, seed=seed, timeout=timeout,
                              directory=None if directory is None else Path(directory) / "law", emitted=emitted)
    return StepCheck(cases=cases, run=run, host=host,
                     host_error=float((np.abs(run.u - host.u).max(axis=1) / cases.scale).max()),
                     host_identical=int(np.sum(same)),
                     ref_error=float((np.abs(run.u - u_ref).max(axis=1) / scale).max()),
                     host_state_error=state_error(run.x, host.x), ref_state_error=state_error(run.x, x_ref),
                     status_ref=status, drift=state_error(run.x, cases.x_ref), footprint=fp,
                     unclipped=int(np.sum(unclipped)), computed=int(np.sum(computed)), law=law)
