"""C emission: a printer over the SX instruction list, wrapped by Jinja2 templates.

CasADi's own CodeGenerator prints double literals and calls double math even
when ``casadi_real`` is ``float``, leaves work arrays to the caller and does not
compile clean under ``-Wall -Wextra -Werror``. Walking the instruction list
keeps literals, math functions and the API in this project's hands.
"""

from __future__ import annotations

import difflib
import os
import tempfile
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import casadi as ca
import jinja2
import numpy as np

from .config import Config
from .law import LawBuild, build_law
from .model import derive

REALS = ("double", "float")


# ---------------------------------------------------------------- printer


def c_literal(value: float, real: str) -> str:
    """A C literal of ``real`` type that reads back exactly as ``value`` rounded to ``real``."""
    if not np.isfinite(value):
        raise ValueError(f"non-finite constant {value!r} in the law")
    if real == "float":
        f32 = np.float32(value)
        if not np.isfinite(f32) or (value != 0 and f32 == 0):
            raise ValueError(f"constant {value!r} is not representable as float")
        text = np.format_float_positional(f32, unique=True, trim="0") if 1e-4 <= abs(f32) < 1e7 or f32 == 0 \
            else np.format_float_scientific(f32, unique=True, trim="0")
        suffix = "f"
    else:
        text = repr(float(value))
        suffix = ""
    if "e" not in text and "." not in text:
        text += ".0"
    if text.endswith("."):
        text += "0"
    return text + suffix


_UNARY_FUNCS = {
    ca.OP_SQRT: "sqrt", ca.OP_SIN: "sin", ca.OP_COS: "cos", ca.OP_TAN: "tan",
    ca.OP_ASIN: "asin", ca.OP_ACOS: "acos", ca.OP_ATAN: "atan", ca.OP_EXP: "exp",
    ca.OP_LOG: "log", ca.OP_FABS: "fabs", ca.OP_SINH: "sinh", ca.OP_COSH: "cosh",
    ca.OP_TANH: "tanh", ca.OP_FLOOR: "floor", ca.OP_CEIL: "ceil", ca.OP_ERF: "erf",
    ca.OP_ASINH: "asinh", ca.OP_ACOSH: "acosh", ca.OP_ATANH: "atanh",
    ca.OP_LOG1P: "log1p", ca.OP_EXPM1: "expm1",
}
_BINARY_FUNCS = {
    ca.OP_POW: "pow", ca.OP_CONSTPOW: "pow", ca.OP_ATAN2: "atan2", ca.OP_FMIN: "fmin",
    ca.OP_FMAX: "fmax", ca.OP_FMOD: "fmod", ca.OP_COPYSIGN: "copysign", ca.OP_HYPOT: "hypot",
}
_BINARY_OPS = {ca.OP_ADD: "+", ca.OP_SUB: "-", ca.OP_MUL: "*", ca.OP_DIV: "/"}
_COMPARE_OPS = {ca.OP_LT: "<", ca.OP_LE: "<=", ca.OP_EQ: "==", ca.OP_NE: "!=",
                ca.OP_AND: "&&", ca.OP_OR: "||"}


def print_body(f: ca.Function, inputs: list[str], outputs: list[str], real: str) -> tuple[list[str], int]:
    """C statements evaluating SX Function ``f``; returns ``(lines, work size)``.

    ``inputs[i]`` / ``outputs[i]`` name the C arrays of argument / result ``i``
    (a scalar argument is still indexed as ``name[0]`` unless it has no ``[``).
    """
    fn = (lambda name: name + "f") if real == "float" else (lambda name: name)
    lit = lambda v: c_literal(v, real)  # noqa: E731
    scalar_in = [f.nnz_in(i) == 1 and f.size1_in(i) == 1 for i in range(f.n_in())]
    lines = []
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        i = f.instruction_input(k)
        o = f.instruction_output(k)
        w = lambda j: f"w[{j}]"  # noqa: E731
        if op == ca.OP_CONST:
            rhs = lit(f.instruction_constant(k))
        elif op == ca.OP_INPUT:
            rhs = inputs[i[0]] if scalar_in[i[0]] else f"{inputs[i[0]]}[{i[1]}]"
        elif op == ca.OP_OUTPUT:
            lines.append(f"{outputs[o[0]]}[{o[1]}] = {w(i[0])};")
            continue
        elif op == ca.OP_ASSIGN:
            rhs = w(i[0])
        elif op in _BINARY_OPS:
            rhs = f"{w(i[0])} {_BINARY_OPS[op]} {w(i[1])}"
        elif op == ca.OP_NEG:
            rhs = f"-{w(i[0])}"
        elif op == ca.OP_SQ:
            rhs = f"{w(i[0])} * {w(i[0])}"
        elif op == ca.OP_TWICE:
            rhs = f"{w(i[0])} + {w(i[0])}"
        elif op == ca.OP_INV:
            rhs = f"{lit(1.0)} / {w(i[0])}"
        elif op in _UNARY_FUNCS:
            rhs = f"{fn(_UNARY_FUNCS[op])}({w(i[0])})"
        elif op in _BINARY_FUNCS:
            rhs = f"{fn(_BINARY_FUNCS[op])}({w(i[0])}, {w(i[1])})"
        elif op in _COMPARE_OPS:
            rhs = f"({w(i[0])} {_COMPARE_OPS[op]} {w(i[1])}) ? {lit(1.0)} : {lit(0.0)}"
        elif op == ca.OP_NOT:
            rhs = f"({w(i[0])} == {lit(0.0)}) ? {lit(1.0)} : {lit(0.0)}"
        elif op == ca.OP_IF_ELSE_ZERO:
            rhs = f"({w(i[0])} != {lit(0.0)}) ? {w(i[1])} : {lit(0.0)}"
        elif op == ca.OP_SIGN:
            rhs = (f"({w(i[0])} > {lit(0.0)}) ? {lit(1.0)} : "
                   f"(({w(i[0])} < {lit(0.0)}) ? {lit(-1.0)} : {lit(0.0)})")
        else:
            raise NotImplementedError(f"SX operation {op} is not supported by the C printer")
        lines.append(f"{w(o[0])} = {rhs};")
    return lines, f.sz_w()


# ---------------------------------------------------------------- templates


def template_environment() -> jinja2.Environment:
    """Jinja2 environment over the packaged templates (checkout or installed wheel)."""
    try:
        root = resources.files("fjm_codegen.templates")
        loader = jinja2.FileSystemLoader(str(root))
    except ModuleNotFoundError:  # running from a checkout without installing
        loader = jinja2.FileSystemLoader(str(Path(__file__).resolve().parent.parent / "templates"))
    return jinja2.Environment(loader=loader, undefined=jinja2.StrictUndefined, keep_trailing_newline=True,
                              trim_blocks=True, lstrip_blocks=True)


@dataclass(frozen=True)
class EmittedController:
    """The C sources of one controller."""

    task: str
    files: dict[str, str]  # relative path -> text
    n_instructions: int
    work_size: int


def _fmt(v: float) -> str:
    return f"{v:.12g}"


def emit_controller(law: LawBuild, real: str = "double", source: str = "") -> EmittedController:
    """Render header and source of the controller of ``law``."""
    if real not in REALS:
        raise ValueError(f"real must be one of {REALS}")
    f = law.function()
    name = law.task.name
    body, work = print_body(f, ["t", "x"], ["u", "u_raw"], real)
    arm, task = law.model.arm, law.task
    ctx = dict(
        name=name, NAME=name.upper(), real=real, n=arm.n, nx=4 * arm.n, body=body, work=work,
        n_instructions=f.n_instructions(), source=source, task=task, arm=arm, pinv=law.pinv,
        fmt=_fmt, fmt_list=lambda vs: ", ".join(_fmt(v) for v in vs), zero=c_literal(0.0, real),
        m=law.constraint.m, limit_literal=c_literal(arm.torque_limit, real),
    )
    env = template_environment()
    files = {
        f"{name}/fjm_{name}.h": env.get_template("controller.h.j2").render(**ctx),
        f"{name}/fjm_{name}.c": env.get_template("controller.c.j2").render(**ctx),
    }
    return EmittedController(task=name, files=files, n_instructions=f.n_instructions(), work_size=work)


def emit_all(config: Config, real: str = "double", tasks: list[str] | None = None) -> list[EmittedController]:
    """Emit every task of ``config`` (or the named ones), deriving the arm once."""
    model = derive(config.arm)
    names = tasks or list(config.tasks)
    return [emit_controller(build_law(model, config.task(t), config.pinv), real, config.source) for t in names]


# ---------------------------------------------------------------- writing and checking


def render_tree(controllers: list[EmittedController]) -> dict[str, str]:
    tree: dict[str, str] = {}
    for c in controllers:
        tree.update(c.files)
    return tree


def stale_diff(tree: dict[str, str], out: Path) -> str:
    """A unified diff between ``tree`` and what is on disk under ``out`` ('' if equal)."""
    chunks = []
    for rel, text in sorted(tree.items()):
        path = out / rel
        old = path.read_text(encoding="utf-8") if path.exists() else ""
        if old != text:
            chunks.extend(difflib.unified_diff(old.splitlines(True), text.splitlines(True),
                                               f"a/{rel}", f"b/{rel}"))
            if not path.exists():
                chunks.append(f"(missing: {rel})\n")
    return "".join(chunks)


def write_tree(tree: dict[str, str], out: Path) -> list[Path]:
    """Write ``tree`` under ``out`` only once every file is rendered.

    The files are first written into a temporary directory beside ``out`` and
    then moved into place one by one with ``os.replace``, which is atomic, so a
    reader (or a concurrent run) never sees a half-written file.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    with tempfile.TemporaryDirectory(dir=out, prefix=".fjm-tmp-") as tmp:
        staged = []
        for rel, text in sorted(tree.items()):
            path = Path(tmp) / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text, encoding="utf-8")
            staged.append((path, out / rel))
        for src, dst in staged:
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, dst)
            written.append(dst)
    return written
