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
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

import casadi as ca
import jinja2
import numpy as np

from fjm_codegen.config.schema import Config, PinvOptions
from fjm_codegen.law.uk import LawBuild, build_law, rate_guidance
from fjm_codegen.model.planar import derive

REALS = ("double", "float")

#: Smallest pseudo-inverse ``rcond`` of a float build. In float the singular
#: values of ``Phi`` carry errors of several float epsilons times ``sigma_max``
#: (about 1e-6 of it); at ``rcond = 1e-4`` a kept singular value is still known
#: to about 1 %, so inverting it cannot blow rounding up. In angles this is a link
#: within about 1e-4 rad of a singular pose, below a typical encoder's resolution
#: (docs/target.md has the measurements).
FLOAT_MIN_RCOND = 1e-4


# ---------------------------------------------------------------- printer


def c_literal(value: float, real: str) -> str:
    """A C literal of ``real`` type that reads back exactly as ``value`` rounded to ``real``."""
    if not np.isfinite(value):
        raise ValueError(f"non-finite constant {value!r} in the law")
    if real == "float":
        with np.errstate(over="ignore"):  # overflow is reported below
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


def _trig_arguments(f: ca.Function) -> dict[tuple[int, int], dict[int, int]]:
    """The values whose sine or cosine ``f`` takes: ``(slot, writes so far) -> {OP_SIN/OP_COS: first instruction}``.

    CasADi reuses work slots, so a value is a slot plus the number of writes
    to it so far.
    """
    version: dict[int, int] = {}
    groups: dict[tuple[int, int], dict[int, int]] = {}
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        if op in (ca.OP_SIN, ca.OP_COS):
            slot = f.instruction_input(k)[0]
            groups.setdefault((slot, version.get(slot, 0)), {}).setdefault(op, k)
        if op != ca.OP_OUTPUT:
            out = f.instruction_output(k)[0]
            version[out] = version.get(out, 0) + 1
    return groups


def _trig_groups(f: ca.Function) -> dict[int, int | None]:
    """Sine and cosine of the same value: ``first instruction -> the other one (or None)``.

    Repeats of the same function of one value (which CSE has merged away in
    an emitted law) are left out and printed as plain calls.
    """
    pairs = {}
    for ops in _trig_arguments(f).values():
        ks = sorted(ops.values())
        pairs[ks[0]] = ks[1] if len(ks) == 2 else None
    return pairs


def expand_trig_sums(f: ca.Function) -> ca.Function:
    """``f`` with the sine and cosine of a sum ``a +/- b`` written through those of ``a`` and ``b``.

    Only where ``f`` takes a sine or cosine of ``a`` and of ``b`` anyway: then
    ``sin(a + b) = sin a cos b + cos a sin b`` (and its cosine) costs two
    products and a sum instead of a call, since one ``fjm_sincosf`` call gives
    both functions of an argument. The absolute angles of a planar arm are
    such sums (its gravity takes ``sin(q_0 + q_1)``, its inertia ``cos q_1``),
    so an arm of n joints calls n sine-cosine pairs per evaluation instead of
    up to 2n - 1. Applied recursively, ``q_0 + q_1 + q_2`` reuses the pair of
    ``q_0 + q_1``. The rounding differs from a direct call by a few float
    units, as the range reduction of the sum itself does. Every other
    instruction is replayed as it is, so the result is the same expression
    graph with fewer trigonometric calls.
    """
    wanted = set(_trig_arguments(f))  # (work slot, write count) of each value a sine or cosine reads
    if not wanted:
        return f
    inputs = [ca.SX.sym(f.name_in(j), f.sparsity_in(j)) for j in range(f.n_in())]
    outputs: list[list] = [[None] * f.nnz_out(j) for j in range(f.n_out())]
    # keyed by element hash (a node's address): every value replayed is held in ``alive``, so that no node
    # is freed and its address reused by another while the keys are in use
    has_trig: set[int] = set()  # the values whose sine or cosine f takes
    memo: dict[int, tuple[ca.SX, ca.SX]] = {}
    alive: list[ca.SX] = []

    def trig(e: ca.SX) -> tuple[ca.SX, ca.SX]:
        h = e.element_hash()
        if h not in memo:
            if (e.is_op(ca.OP_ADD) or e.is_op(ca.OP_SUB)) and e.dep(0).element_hash() in has_trig \
                    and e.dep(1).element_hash() in has_trig:
                sa, ca_ = trig(e.dep(0))
                sb, cb = trig(e.dep(1))
                if e.is_op(ca.OP_ADD):
                    memo[h] = (sa * cb + ca_ * sb, ca_ * cb - sa * sb)
                else:
                    memo[h] = (sa * cb - ca_ * sb, ca_ * cb + sa * sb)
            else:
                memo[h] = (ca.sin(e), ca.cos(e))
            alive.append(e)
        return memo[h]

    w: dict[int, ca.SX] = {}
    version: dict[int, int] = {}
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        i = f.instruction_input(k)
        o = f.instruction_output(k)
        if op == ca.OP_OUTPUT:
            outputs[o[0]][o[1]] = w[i[0]]
            continue
        if op == ca.OP_CONST:
            value = ca.SX(f.instruction_constant(k))
        elif op == ca.OP_INPUT:
            value = inputs[i[0]].nz[i[1]]
        elif op == ca.OP_ASSIGN:
            value = w[i[0]]
        elif op in (ca.OP_SIN, ca.OP_COS):
            value = trig(w[i[0]])[0 if op == ca.OP_SIN else 1]
        elif len(i) == 1:
            value = ca.SX.unary(op, w[i[0]])
        elif len(i) == 2:
            value = ca.SX.binary(op, w[i[0]], w[i[1]])
        else:
            raise NotImplementedError(f"SX operation {op} is not supported by the trigonometric rewrite")
        alive.append(value)
        version[o[0]] = version.get(o[0], 0) + 1
        if (o[0], version[o[0]]) in wanted:
            has_trig.add(value.element_hash())
        w[o[0]] = value
    results = [ca.SX(f.sparsity_out(j), ca.vertcat(*outputs[j])) if outputs[j] else ca.SX(f.sparsity_out(j))
               for j in range(f.n_out())]
    return ca.Function(f.name(), inputs, results,
                       [f.name_in(j) for j in range(f.n_in())], [f.name_out(j) for j in range(f.n_out())])


def c_array_names(f: ca.Function, names: list[str], scalars=("t",)) -> list[str]:
    """Input names for :func:`print_body` where every input but ``scalars`` is a C array.

    The printer writes a one-element input bare (right for a scalar such as
    ``t``); an array argument that happens to have one element (the torque of a
    1-link arm) must be read as ``name[0]``.
    """
    return [f"{name}[0]" if name not in scalars and f.nnz_in(i) == 1 and f.size1_in(i) == 1 else name
            for i, name in enumerate(names)]


def print_body(f: ca.Function, inputs: list[str], outputs: list[str], real: str,
               mcu: bool = False) -> tuple[list[str], int]:
    """C statements evaluating SX Function ``f``; returns ``(lines, work size)``.

    ``inputs[i]`` / ``outputs[i]`` name the C arrays of argument / result ``i``
    (a scalar argument is still indexed as ``name[0]`` unless it has no ``[``).

    ``mcu=True`` prints cheaper forms for a microcontroller's FPU, where libm
    calls dominate the cost: the sine and cosine of each distinct argument
    come from one call ``fjm_sincos_t fjm_sincosf(x)`` (members ``s``, ``c``)
    that the caller defines (``controller.c.j2`` does), the second of a pair
    being kept in a spare work slot; ``fmin``/``fmax`` become comparisons
    with the same NaN rule (a NaN operand yields the other one); and the
    sine and cosine of a sum come from those of its terms where ``f`` needs
    them anyway (:func:`expand_trig_sums`). Float only.
    """
    if mcu and real != "float":
        raise ValueError("the MCU forms are single precision: use real='float'")
    if mcu:
        f = expand_trig_sums(f)
    fn = (lambda name: name + "f") if real == "float" else (lambda name: name)
    lit = lambda v: c_literal(v, real)  # noqa: E731
    scalar_in = [f.nnz_in(i) == 1 and f.size1_in(i) == 1 for i in range(f.n_in())]
    lines = []
    work = f.sz_w()
    pending: dict[int, str] = {}  # later instruction of a sin/cos pair -> slot holding its result
    groups = _trig_groups(f) if mcu else {}
    member = {ca.OP_SIN: "s", ca.OP_COS: "c"}
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        i = f.instruction_input(k)
        o = f.instruction_output(k)
        w = lambda j: f"w[{j}]"  # noqa: E731
        if k in pending:
            lines.append(f"{w(o[0])} = {pending.pop(k)};")
            continue
        if k in groups:
            stores = [f"{w(o[0])} = sc.{member[op]};"]
            partner = groups[k]
            if partner is not None:
                pending[partner] = w(work)
                stores.append(f"{w(work)} = sc.{member[f.instruction_id(partner)]};")
                work += 1
            lines.append(f"{{ const fjm_sincos_t sc = fjm_sincosf({w(i[0])}); {' '.join(stores)} }}")
            continue
        if mcu and op in (ca.OP_FMIN, ca.OP_FMAX):
            a, b = w(i[0]), w(i[1])
            lines.append(f"{w(o[0])} = ({b} != {b} || {a} {'<' if op == ca.OP_FMIN else '>'} {b}) ? {a} : {b};")
            continue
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
    return lines, work


# ---------------------------------------------------------------- templates


def template_environment() -> jinja2.Environment:
    """Jinja2 environment over the packaged templates (checkout or installed wheel)."""
    # A checkout's own templates come first: an installed (or editable) copy of
    # the package elsewhere must not supply the templates of this source tree.
    checkout = Path(__file__).resolve().parents[2] / "templates"  # <checkout>/fjm_codegen/codegen/emit.py
    if (checkout / "controller.h.j2").is_file():
        loader = jinja2.FileSystemLoader(str(checkout))
    else:
        loader = jinja2.FileSystemLoader(str(resources.files("fjm_codegen.templates")))
    return jinja2.Environment(loader=loader, undefined=jinja2.StrictUndefined, keep_trailing_newline=True,
                              trim_blocks=True, lstrip_blocks=True)


def controller_stem(task: str, real: str) -> str:
    """The name of a build in its files and symbols: ``fjm_<stem>.h``, ``fjm_<stem>_control``, ``FJM_<STEM>_*``.

    Double builds use the task name; float builds add ``_f``, so that both
    builds of one task can be linked into one image and their headers included
    in one translation unit.
    """
    if real not in REALS:
        raise ValueError(f"real must be one of {REALS}")
    return task if real == "double" else f"{task}_f"


@dataclass(frozen=True)
class EmittedController:
    """The C sources of one controller.

    ``files`` maps paths relative to the output directory
    (``<task>/fjm_<stem>.h`` and ``.c``, see :func:`controller_stem`) to their text.
    """

    task: str
    files: dict[str, str]  # relative path -> text
    n_instructions: int
    work_size: int
    real: str = "double"
    #: What the header says about the control rate, one line each (``generate`` prints them), and the
    #: warnings it carries (a loop that runs slower than the stateful controller's gains support).
    rate_lines: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()

    @property
    def stem(self) -> str:
        """``<task>`` for a double build, ``<task>_f`` for a float build."""
        return controller_stem(self.task, self.real)

    @property
    def header(self) -> str:
        """The text of the header."""
        return self.files[f"{self.task}/fjm_{self.stem}.h"]


def _fmt(v: float) -> str:
    return f"{v:.12g}"


def pinv_for(pinv: PinvOptions, real: str) -> PinvOptions:
    """The pseudo-inverse options a build in ``real`` arithmetic uses.

    Float builds raise an SVD cutoff below :data:`FLOAT_MIN_RCOND` to it; double
    builds use ``pinv`` unchanged.
    """
    if real == "float" and pinv.method == "svd" and pinv.rcond < FLOAT_MIN_RCOND:
        return replace(pinv, rcond=FLOAT_MIN_RCOND)
    return pinv


def emit_controller(law: LawBuild, real: str = "double", source: str = "", estimator=None,
                    tunable: bool = False) -> EmittedController:
    """Render header and source of the controller of ``law``.

    A float build whose cutoff is too small for float is rebuilt with the
    options of :func:`pinv_for` (the header states the cutoff used).

    With an :class:`~fjm_codegen.law.estimator.Estimator` the controller also gets
    the stateful API for that loop (``fjm_<stem>_state``, ``_init``, ``_step``):
    estimator, delay predictor and law in straight-line code. ``tunable``
    prints the law with its gains as a run-time argument and adds
    ``fjm_<stem>_step_p(s, t, y, p, u)`` (the tuner's build; the default gains
    are those of the task).
    """
    if real not in REALS:
        raise ValueError(f"real must be one of {REALS}")
    configured_rcond = law.pinv.rcond
    if pinv_for(law.pinv, real) != law.pinv:
        law = build_law(law.model, law.task, pinv_for(law.pinv, real))
    if tunable and estimator is None:
        raise ValueError("a tunable build is a stateful one: give the loop's estimator")
    if tunable and law.task.runtime:
        raise ValueError(f"task {law.task.name} already takes its run-time parameters in p[]")
    mcu = real == "float"  # float builds target an MCU's single-precision FPU: cheap sin/cos pairs, no fmin/fmax
    # a stateful build that estimates disturbances prints the law with them as its last input d[]
    law_d = estimator is not None and estimator.disturbance
    if tunable:
        ins, outs = ([law.t, law.x, law.p, law.d], [law.u_d, law.u_raw_d]) if law_d else (
            [law.t, law.x, law.p], [law.u, law.u_raw])
        f = ca.Function("law_p", ins, list(ca.cse([ca.densify(v) for v in outs])))
        body, work = print_body(f, ["t", "x", "p", "d"][:len(ins)], ["u", "u_raw"], real, mcu=mcu)
    else:
        f = law.function(disturbance=law_d)
        body, work = print_body(f, [f.name_in(i) for i in range(f.n_in())], ["u", "u_raw"], real, mcu=mcu)
    task_name = law.task.name
    name = controller_stem(task_name, real)
    arm, task = law.model.arm, law.task
    limits = arm.torque_limit
    rate = rate_guidance(arm, task.fast)
    ctx = dict(
        name=name, NAME=name.upper(), task_name=task_name, real=real, n=arm.n, nx=4 * arm.n, body=body,
        work=work, n_instructions=f.n_instructions(), source=source, task=task, arm=arm, pinv=law.pinv,
        fmt=_fmt, fmt_list=lambda vs: ", ".join(_fmt(v) for v in vs), zero=c_literal(0.0, real),
        one=c_literal(1.0, real),
        m=law.constraint.m, limit_literal=c_literal(max(limits), real),
        limit_literals=[c_literal(v, real) for v in limits], uniform_limit=len(set(limits)) == 1,
        configured_rcond=configured_rcond, sincos_used=any("fjm_sincosf(" in line for line in body),
        rate=rate, min_rate_literal=c_literal(rate.min_rate, real), est=None, tunable=tunable,
        gain_literals=[c_literal(v, real) for v in law.gains()], law_d=law_d,
        inverse_path=law.inverse_path,
        **_runtime_context(law, name.upper(), real),
    )
    rate_lines, warnings = [rate.summary()], []
    if estimator is not None:
        rate_lines = [f"fjm_{name}_control: {rate.summary()}"]
        ctx["est"] = _estimator_context(estimator, law, real, mcu)
        ctx["sincos_used"] = ctx["sincos_used"] or any("fjm_sincosf(" in line for line in ctx["est"]["body"])
        step = ctx["est"]["step_rate"]
        loop_rate = estimator.loop.rate
        rate_lines.append(f"fjm_{name}_step: control rate >= {step.min_rate:.6g} Hz (|lambda_max| T <= "
                          f"{step.bound:g}, with the delay predictor); loop {estimator.loop.name} runs at "
                          f"{loop_rate:g} Hz: {'supported' if step.supports(loop_rate) else 'too slow'}")
        if not step.supports(loop_rate):
            warnings.append(f"warning: task {task_name}: loop {estimator.loop.name} runs at {loop_rate:g} Hz, "
                            f"below the {step.min_rate:.6g} Hz its fast gains need in fjm_{name}_step "
                            f"(|lambda_max| T = {step.fastest / loop_rate:.3g} > {step.bound:g}): expect it "
                            f"to saturate or lose the task; lower the fast gains or raise the rate")
    env = template_environment()
    files = {
        f"{task_name}/fjm_{name}.h": env.get_template("controller.h.j2").render(**ctx),
        f"{task_name}/fjm_{name}.c": env.get_template("controller.c.j2").render(**ctx),
    }
    return EmittedController(task=task_name, files=files, n_instructions=f.n_instructions(), work_size=work,
                             real=real, rate_lines=tuple(rate_lines), warnings=tuple(warnings))


#: ``p[]`` slots: (unit, valid range as C condition on ``v`` and as text, description).
_PARAMETER_RULES = {
    "k_slow": ("1/s", "v > 0", "> 0", "slow constraint gain k (eq. 23)"),
    "C1_slow": ("-", "v < 0", "< 0", "slow violation gain C1 (eq. 34)"),
    "k_fast": ("-", "v > 0", "> 0", "fast constraint gain k"),
    "C1_fast": ("-", "v < 0", "< 0", "fast violation gain C1"),
    "payload_mass": ("kg", "v >= 0", ">= 0", "payload mass"),
    "payload_com": ("m", "", "any finite value", "payload centre: distance from the last joint along the last link"),
    "payload_inertia": ("kg m^2", "v >= 0", ">= 0", "payload inertia about its centre"),
}


def _macro(name: str) -> str:
    return name.upper()


def _runtime_context(law: LawBuild, NAME: str, real: str) -> dict:
    """Template values of the run-time arguments ``r[]`` and ``p[]`` (empty for a task without them)."""
    task = law.task
    defaults = law.runtime_defaults()
    params = []
    for i, slot in enumerate(task.parameter_layout()):
        unit, cond, text, what = _PARAMETER_RULES[slot]
        if slot == "k_slow" and task.kind == "joint_velocity":  # k is not used by a velocity task
            cond, text = "v >= 0", ">= 0 (not used by a velocity task)"
        params.append(dict(index=i, slot=slot, macro=f"FJM_{NAME}_P_{_macro(slot)}", unit=unit,
                           check=cond.replace("v", f"p[{i}]") if cond else "", range=text, what=what,
                           default=c_literal(float(defaults[i]), real), default_text=_fmt(float(defaults[i]))))
    refs = []
    for i, slot in enumerate(task.reference_layout()):
        base = slot.removesuffix("_ddot").removesuffix("_dot")
        order = {"": 0, "_dot": 1, "_ddot": 2}[slot[len(base):]]
        what = [f"{base}", f"d{base}/dt", f"d^2 {base}/dt^2"][order]
        refs.append(dict(index=i, slot=slot, macro=f"FJM_{NAME}_R_{_macro(slot)}", what=what))
    args = (["r"] if task.inputs else []) + (["p"] if task.runtime else [])
    decl = "".join(f", const {real} {a}[]" for a in args)
    return dict(inputs=task.inputs, refs=refs, params=params, n_r=task.n_r, n_p=task.n_p,
                extra_decl=decl, extra_call="".join(f", {a}" for a in args),
                runtime_checks=[p["check"] for p in params if p["check"]])


def _estimator_context(est, law: LawBuild, real: str, mcu: bool) -> dict:
    """Template values of the stateful API: predictor body, gain table, limits of the measurement check."""
    from fjm_codegen.law.estimator import (FRICTION_MAX_SHARE, SINCE_MAX, STEP_RATE_BOUND, friction_fit_rates,
                                           predictor_smoothing)

    arm = law.model.arm
    payload = law.payload is not None
    phi = est.predictor(arm, payload=payload)
    body, work = print_body(phi, c_array_names(phi, ["x", "a", "pl"][:phi.n_in()]), ["x_next"], real, mcu=mcu)
    lit = lambda v: c_literal(float(v), real)  # noqa: E731
    loop = est.loop
    step_rate = rate_guidance(arm, law.task.fast, bound=STEP_RATE_BOUND)
    fit_gain, fit_pass = friction_fit_rates(loop, est.period)
    return dict(
        loop=loop, body=body, work=max(1, work), n_instructions=phi.n_instructions(), ny=est.ny,
        delay=loop.delay, period=lit(est.period), measured=list(est.measured),
        gain=[[lit(v) for v in row] for row in est.gain], max_jump=[lit(v) for v in est.max_jump],
        jump_floor=[lit(v) for v in est.jump_floor], max_coast=est.max_coast, since_max=SINCE_MAX,
        deadzone=[lit(v) for v in est.deadzone], deadzone_steps=f"{loop.measurement_deadzone:g}",
        max_rate=float(est.max_jump[0]) * loop.rate, floor_link=float(est.jump_floor[0]),
        floor_motor=float(est.jump_floor[est.n]),
        substeps=est.substeps,
        frozen_note=", rigid-body terms held over each" if loop.predictor == "frozen" else "",
        torque_noise=est.torque_noise, time_constant=est.time_constant(),
        pole_max=float(np.max(np.abs(est.poles))), lsb_link=loop.lsb("link"), lsb_motor=loop.lsb("motor"),
        lead=lit(loop.delay * est.period), rate=lit(loop.rate), payload=payload,
        payload_at=law.task.parameter_layout().index("payload_mass") if payload else None,
        step_rate=step_rate, step_min_rate_literal=c_literal(step_rate.min_rate, real),
        disturbance=est.disturbance, disturbance_noise=est.disturbance_noise, nxe=est.nxe,
        disturbance_rate=est.disturbance_rate, rate_sides=est.rate_sides, motor_noise=est.motor_noise,
        motor_scale=loop.motor_disturbance_scale,
        side_ms=[1000 * v for v in est.side_time_constants],
        bandwidth_literal=c_literal(loop.disturbance_bandwidth, real),
        friction=est.disturbance and loop.friction == "adapted",
        friction_speed=lit(1.0 / loop.friction_speed),
        friction_pass=lit(fit_pass), friction_gain=lit(fit_gain),
        friction_share=f"{FRICTION_MAX_SHARE:g}",
        friction_max=[lit(FRICTION_MAX_SHARE * v) for v in np.broadcast_to(np.asarray(arm.torque_limit, float),
                                                                           (arm.n,))],
        coulomb=any(arm.motor_coulomb), coulomb_smoothing=arm.coulomb_smoothing,
        predictor_smoothing=predictor_smoothing(arm, est.period / est.substeps),
        **_inertial_context(est, arm, real, mcu),
    )


def _inertial_context(est, arm, real: str, mcu: bool) -> dict:
    """Template values of the link inertial parameters' fit (``[loop.NAME] inertial = "adapted"``)."""
    from fjm_codegen.model.base_parameters import base_parameters, standard_parameters
    from fjm_codegen.law.estimator import INERTIAL_FLOOR, INERTIAL_MAX_SHARE, inertial_fit_rates, inertial_regressor

    if not (est.disturbance and est.loop.inertial == "adapted"):
        return dict(inertial=False)
    lit = lambda v: c_literal(float(v), real)  # noqa: E731
    reg = inertial_regressor(arm, est.nxe)
    body, work = print_body(reg, ["x"], ["Y"], real, mcu=mcu)
    base = base_parameters(arm)
    gain, fit_pass = inertial_fit_rates(est.loop, est.period)
    return dict(inertial=True, n_base=len(base.independent), regressor_body=body, regressor_work=max(1, work),
                regressor_instructions=reg.n_instructions(), inertial_gain=lit(gain), inertial_pass=lit(fit_pass),
                inertial_floor=lit(INERTIAL_FLOOR), inertial_share=f"{INERTIAL_MAX_SHARE:g}",
                theta_max=[lit(INERTIAL_MAX_SHARE * abs(v)) for v in base.of(standard_parameters(arm))],
                base_names="; ".join(base.names), base_units=", ".join(base.units))


def emit_all(config: Config, real: str = "double", tasks: list[str] | None = None,
             loop: str | None = None) -> list[EmittedController]:
    """Emit every task of ``config`` (or the named ones), deriving the arm once.

    ``loop`` names a ``[loop.NAME]`` of the config: the controllers then also
    get the stateful API for it (:func:`emit_controller`).
    """
    model = derive(config.arm)
    names = tasks or list(config.tasks)
    est = None
    if loop is not None:
        from fjm_codegen.law.estimator import design

        est = design(config.arm, config.loop(loop))
    return [emit_controller(build_law(model, config.task(t), config.pinv), real, config.source, estimator=est)
            for t in names]


# ---------------------------------------------------------------- writing and checking


def render_tree(controllers: list[EmittedController]) -> dict[str, str]:
    tree: dict[str, str] = {}
    for c in controllers:
        tree.update(c.files)
    return tree


def _read_existing(path: Path) -> str | None:
    """Text of ``path`` for comparison: ``None`` if it is missing or not a file."""
    try:
        return path.read_bytes().decode("utf-8", errors="replace")
    except (FileNotFoundError, NotADirectoryError, IsADirectoryError):
        return None


def stale_diff(tree: dict[str, str], out: Path) -> str:
    """A unified diff between ``tree`` and what is on disk under ``out`` ('' if equal)."""
    chunks = []
    for rel, text in sorted(tree.items()):
        path = Path(out) / rel
        old = _read_existing(path)
        if old != text:
            chunks.extend(difflib.unified_diff((old or "").splitlines(True), text.splitlines(True),
                                               f"a/{rel}", f"b/{rel}"))
            if old is None:
                chunks.append(f"(missing: {rel})\n")
    return "".join(chunks)


def _check_destinations(out: Path, rels: list[str]) -> None:
    """Raise the ``OSError`` that writing would meet, before anything is written."""
    import errno

    for rel in rels:
        path = out / rel
        for parent in [*reversed(path.relative_to(out).parents), None]:
            node = out / parent if parent is not None else None
            if node is not None and node.exists() and not node.is_dir():
                raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(node))
        if path.is_dir():
            raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), str(path))


class _DirectoryLock:
    """An exclusive advisory lock on a directory (POSIX ``flock``), so that two
    runs writing into the same tree put their files in place one after the other."""

    def __init__(self, directory: Path):
        self._fd = None
        try:
            import fcntl
        except ImportError:  # not POSIX: per-file atomic replacement still holds
            return
        self._fd = os.open(directory, os.O_RDONLY)
        fcntl.flock(self._fd, fcntl.LOCK_EX)

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing drops the flock
            self._fd = None


def write_tree(tree: dict[str, str], out: Path) -> list[Path]:
    """Write ``tree`` (relative path -> text) under ``out``, all or nothing.

    Every destination is checked first (a file where a directory is needed, a
    directory where a file goes), then every file is written in full, and
    flushed, to a temporary name beside its destination; only when all of them
    are staged are they moved into place with ``os.replace``, which is atomic.
    A failure before that point removes what was staged (and any directory it
    created), leaving ``out`` exactly as it was. Files whose content is already
    right are left untouched, so their modification times do not change. A
    lock on ``out`` serialises concurrent runs.

    Returns
    -------
    list of Path
        The files that were created or changed.
    """
    out = Path(out)
    rels = sorted(tree)
    _check_destinations(out, rels)
    changed = [rel for rel in rels if _read_existing(out / rel) != tree[rel]]
    if not changed:
        return []
    created: list[Path] = []  # directories made here, removed again on failure
    missing = set()
    for rel in changed:
        node = (out / rel).parent
        while not node.exists():
            missing.add(node)
            node = node.parent
    for node in sorted(missing, key=lambda p: len(p.parts)):
        try:
            node.mkdir()
            created.append(node)
        except FileExistsError:  # made by a concurrent run meanwhile
            if not node.is_dir():
                raise
    lock = _DirectoryLock(out)
    staged: list[tuple[str, Path]] = []
    try:
        # again under the lock: a concurrent run may have written some files meanwhile
        changed = [rel for rel in rels if _read_existing(out / rel) != tree[rel]]
        umask = os.umask(0)
        os.umask(umask)
        for rel in changed:
            dst = out / rel
            fd, tmp = tempfile.mkstemp(dir=dst.parent, prefix=f".{dst.name}.", suffix=".tmp")
            staged.append((tmp, dst))
            with os.fdopen(fd, "wb") as fh:
                fh.write(tree[rel].encode("utf-8"))
                fh.flush()
                os.fsync(fh.fileno())
            os.chmod(tmp, dst.stat().st_mode & 0o7777 if dst.exists() else 0o666 & ~umask)
    except BaseException:
        for tmp, _ in staged:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
        lock.release()
        for node in reversed(created):
            try:
                node.rmdir()
            except OSError:
                pass
        raise
    try:
        for tmp, dst in staged:
            os.replace(tmp, dst)
    finally:
        lock.release()
    return [dst for _, dst in staged]
