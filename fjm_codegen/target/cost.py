"""What a build costs: footprint (code, data, stack, call graph, heap symbols) and host instructions per step."""

from __future__ import annotations

import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fjm_codegen.codegen.emit import EmittedController, template_environment
from fjm_codegen.codegen.harness import STRICT_CFLAGS, compiler
from fjm_codegen.target.cases import Cases
from fjm_codegen.target.firmware import _hex_literal, _runtime_sizes
from fjm_codegen.target.toolchain import (
    ARM_CC,
    HEAP_SYMBOLS,
    Cpu,
    TargetError,
    _real_of,
    _run,
    compile_object,
    cpu_named,
    write_sources,
)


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
              keep: tuple[str, ...] = (), cpu: str | Cpu | None = None) -> Footprint:
    """Cross-compile ``emitted`` for ``cpu`` (default: the Cortex-M4F) and measure its memory (see :class:`Footprint`).

    ``entry`` is the function the image and the stack bound start from
    (default ``fjm_<stem>_control``); ``keep`` are further functions the image
    keeps (for a stateful controller: ``entry`` its step, ``keep`` its init).
    """
    with tempfile.TemporaryDirectory(prefix="fjm-size-") as tmp:
        work = Path(directory or tmp)
        real = _real_of(emitted)
        obj, warnings = compile_object(emitted, work, cpu)
        text, data, bss = _size(obj)
        own = _stack_usage(obj.with_suffix(".su"))
        entry = entry or f"fjm_{emitted.stem}_control"
        image = work / f"fjm_{emitted.stem}_closure.elf"
        # only the controller and what it needs: the entry point is the control function
        _run([ARM_CC, *cpu_named(cpu).flags, "-nostartfiles", "-Wl,--gc-sections", f"-Wl,-e,{entry}",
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
