"""Safe parsing of user expressions into sympy, and sympy into CasADi.

User text is never passed to ``eval``: it is parsed by Python's ``ast`` in
expression mode and only an allow-list of node types, names and functions is
turned into sympy objects. Text that would make sympy or CasADi misbehave is
refused with an :class:`ExpressionError` as well: nesting deeper than
:data:`MAX_DEPTH` (it would exhaust the interpreter's recursion limit), integer
powers too large for a double (``9**9**9`` would take sympy hours), and
constants that are not finite real doubles (``exp(1000)``, ``asin(2)``,
``log(-1)``), which would otherwise surface only as a crash during emission.
"""

from __future__ import annotations

import ast
import math
from dataclasses import dataclass

import casadi as ca
import sympy as sp

#: Functions a user expression may call, with their sympy and CasADi forms.
FUNCTIONS = {
    "sin": (sp.sin, ca.sin),
    "cos": (sp.cos, ca.cos),
    "tan": (sp.tan, ca.tan),
    "asin": (sp.asin, ca.asin),
    "acos": (sp.acos, ca.acos),
    "atan": (sp.atan, ca.atan),
    "atan2": (sp.atan2, ca.atan2),
    "sinh": (sp.sinh, ca.sinh),
    "cosh": (sp.cosh, ca.cosh),
    "tanh": (sp.tanh, ca.tanh),
    "exp": (sp.exp, ca.exp),
    "log": (sp.log, ca.log),
    "sqrt": (sp.sqrt, ca.sqrt),
    "abs": (sp.Abs, ca.fabs),
}

CONSTANTS = {"pi": sp.pi, "e": sp.E}

_MAX_LENGTH = 2000

#: Deepest nesting of calls, parentheses, unary signs and powers accepted.
#: Chains of ``+ - * /`` are flattened and do not count towards it.
MAX_DEPTH = 100

#: A number whose magnitude exceeds 2**_MAX_LOG2 cannot be a double.
_MAX_LOG2 = 1100


class ExpressionError(ValueError):
    """An expression that cannot be accepted; the message says why."""


@dataclass(frozen=True)
class Expression:
    """A parsed user expression: the text as written and its sympy form."""

    text: str
    sym: sp.Expr

    @property
    def free_names(self) -> set[str]:
        return {s.name for s in self.sym.free_symbols}


_BINARY = {
    ast.Add: lambda a, b: a + b,
    ast.Sub: lambda a, b: a - b,
    ast.Mult: lambda a, b: a * b,
    ast.Div: lambda a, b: a / b,
    ast.Pow: lambda a, b: a**b,
}


def parse(text: str, allowed: set[str]) -> Expression:
    """Parse ``text`` into an :class:`Expression` using only ``allowed`` symbols.

    Parameters
    ----------
    text : str
        The expression, in Python/maths syntax (``**`` or ``^`` for powers).
    allowed : set of str
        Symbol names the expression may use (for example ``{"t"}``).

    Raises
    ------
    ExpressionError
        When the text does not parse, uses an unknown symbol or a function
        outside :data:`FUNCTIONS`.
    """
    if isinstance(text, (int, float)) and not isinstance(text, bool):  # TOML numbers as constants
        try:
            value = float(text)
        except OverflowError:
            value = math.inf
        if not math.isfinite(value):
            raise ExpressionError(f"the number {_short(str(text), 30)} is not a finite double")
        text = repr(value)
    if not isinstance(text, str):
        raise ExpressionError(f"expected a string expression, got {type(text).__name__}")
    if len(text) > _MAX_LENGTH:
        raise ExpressionError(f"expression longer than {_MAX_LENGTH} characters")
    if not text.strip():
        raise ExpressionError("empty expression")
    shown = _short(text)
    try:
        # '^' is power in maths notation; replace it before parsing so that it
        # also gets the precedence of '**' (Python's XOR binds looser than '+')
        tree = ast.parse(text.strip().replace("^", "**"), mode="eval")
    except SyntaxError as exc:
        raise ExpressionError(f"cannot parse {shown}: {exc.msg}") from None
    except (ValueError, RecursionError, MemoryError) as exc:  # null bytes, parser limits
        raise ExpressionError(f"cannot parse {shown}: {exc.__class__.__name__}") from None
    symbols = {name: sp.Symbol(name, real=True) for name in allowed}
    try:
        sym = _convert(tree.body, symbols, shown, 0)
    except ExpressionError:
        raise
    except RecursionError:  # sympy itself recursing on a pathological tree
        raise ExpressionError(f"{shown}: nested too deeply") from None
    except ZeroDivisionError:  # sympy's floats raise on 0.0 / 0.0
        raise ExpressionError(f"{shown} is not finite (it divides by zero)") from None
    except (ArithmeticError, ValueError, TypeError) as exc:  # raised inside sympy, e.g. "Invalid NaN comparison"
        raise ExpressionError(f"{shown} cannot be evaluated ({exc.__class__.__name__}): "
                              f"a constant is out of the range of a double") from None
    if not isinstance(sym, sp.Expr):
        raise ExpressionError(f"{shown} is not a scalar expression")
    if sym.has(sp.zoo, sp.nan, sp.oo, -sp.oo):
        raise ExpressionError(f"{shown} is not finite")
    _check_constants(sym, sorted(allowed), shown)
    return Expression(text=text, sym=sym)


def _short(text: str, limit: int = 60) -> str:
    """``repr`` of ``text``, shortened so that an error stays one readable line."""
    one_line = " ".join(text.split())
    return repr(one_line if len(one_line) <= limit else one_line[: limit - 3] + "...")


def _check_constants(sym: sp.Expr, names: list[str], shown: str) -> None:
    """Translate to CasADi once and refuse constants that are not finite real doubles.

    CasADi folds constant subexpressions as it builds them, so ``exp(1000)``
    becomes ``inf`` and ``asin(2)`` ``nan`` there; sympy keeps ``log(-1)`` as
    ``I*pi``, which has no CasADi form.
    """
    if sym.has(sp.I):
        raise ExpressionError(f"{shown} has a complex (non-real) value")
    mapping = {name: ca.SX.sym(name) for name in names}
    try:
        value = to_casadi(sym, mapping)
    except (ArithmeticError, ValueError, ExpressionError):  # OverflowError from float(huge), ...
        raise ExpressionError(f"{shown} has a constant that is not a finite double") from None
    except RecursionError:
        raise ExpressionError(f"{shown}: nested too deeply") from None
    f = ca.Function("check", list(mapping.values()), [value])
    for k in range(f.n_instructions()):
        if f.instruction_id(k) == ca.OP_CONST and not math.isfinite(f.instruction_constant(k)):
            raise ExpressionError(f"{shown} has a constant that is not a finite double "
                                  f"(it evaluates to {f.instruction_constant(k)})")


def _log2_magnitude(value: sp.Number) -> float:
    """``log2 |value|`` without converting a huge integer to float."""
    if value.is_zero:  # also 0.0, which sympy does not compare equal to 0
        return -math.inf
    if value.is_Integer:
        return float(abs(int(value)).bit_length() - 1)
    if value.is_Rational:
        p, q = abs(int(value.p)), int(value.q)
        return float(p.bit_length() - q.bit_length())
    return math.log2(abs(float(value)))


def _power(base: sp.Expr, exponent: sp.Expr, text: str) -> sp.Expr:
    if base.is_Number and exponent.is_Number:
        # sympy evaluates number ** number exactly: 9**9**9 has 370 million digits
        size = abs(float(exponent)) * abs(_log2_magnitude(base)) if not base.is_zero else 0.0
        if size > _MAX_LOG2:
            raise ExpressionError(f"{text}: the power {base}**{exponent} is out of the range of a double")
    return base**exponent


def _chain(node: ast.AST, ops: tuple[type, ...]) -> list[tuple[type | None, ast.AST]]:
    """Operands of a left-leaning chain such as ``a + b - c`` as ``(op, operand)``, iteratively."""
    items = []
    while isinstance(node, ast.BinOp) and isinstance(node.op, ops):
        items.append((type(node.op), node.right))
        node = node.left
    items.append((None, node))
    return items[::-1]


def _convert(node: ast.AST, symbols: dict[str, sp.Symbol], text: str, depth: int) -> sp.Expr:
    if depth > MAX_DEPTH:
        raise ExpressionError(f"{text}: nested more than {MAX_DEPTH} levels deep")
    if isinstance(node, ast.Constant):
        if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
            raise ExpressionError(f"{text}: only numbers are allowed as constants")
        if isinstance(node.value, int) and node.value.bit_length() > _MAX_LOG2:
            digits = int(node.value.bit_length() * math.log10(2))
            raise ExpressionError(f"{text}: a number of about {digits} digits is too large for a double")
        return sp.Float(node.value) if isinstance(node.value, float) else sp.Integer(node.value)
    if isinstance(node, ast.Name):
        if node.id in symbols:
            return symbols[node.id]
        if node.id in CONSTANTS:
            return CONSTANTS[node.id]
        known = ", ".join(sorted(symbols)) or "none"
        raise ExpressionError(f"{text}: unknown symbol '{node.id}' (allowed: {known})")
    for group in ((ast.Add, ast.Sub), (ast.Mult, ast.Div)):
        if isinstance(node, ast.BinOp) and isinstance(node.op, group):
            # a long sum or product is a deep left-leaning tree; walk it as a list
            out = None
            for op, operand in _chain(node, group):
                value = _convert(operand, symbols, text, depth + 1)
                if op is ast.Div and value.is_zero:
                    raise ExpressionError(f"{text} is not finite (it divides by zero)")
                out = value if op is None else _BINARY[op](out, value)
            return out
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Pow):
        left = _convert(node.left, symbols, text, depth + 1)
        right = _convert(node.right, symbols, text, depth + 1)
        return _power(left, right, text)
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        operand = _convert(node.operand, symbols, text, depth + 1)
        return -operand if isinstance(node.op, ast.USub) else operand
    if isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            name = node.func.id if isinstance(node.func, ast.Name) else ast.unparse(node.func)
            raise ExpressionError(
                f"{text}: function '{name}' is not allowed "
                f"(allowed: {', '.join(sorted(FUNCTIONS))})"
            )
        if node.keywords:
            raise ExpressionError(f"{text}: keyword arguments are not allowed")
        expected = 2 if node.func.id == "atan2" else 1
        if len(node.args) != expected:
            raise ExpressionError(f"{text}: {node.func.id} takes {expected} argument(s)")
        args = [_convert(a, symbols, text, depth + 1) for a in node.args]
        if not any(a.free_symbols for a in args):
            # a constant: CasADi folds it and _check_constants judges the value. sympy's own
            # evaluation can take a minute (atan2 of complex constants) or raise (atan2(0, nan))
            return FUNCTIONS[node.func.id][0](*args, evaluate=False)
        return FUNCTIONS[node.func.id][0](*args)
    raise ExpressionError(f"{text}: '{_short(ast.unparse(node), 40)[1:-1]}' is not an allowed expression")


def to_casadi(expr: sp.Expr, mapping: dict[str, ca.SX]) -> ca.SX:
    """Translate a sympy expression into CasADi, mapping symbol names to SX."""
    if expr.is_Symbol:
        return mapping[expr.name]
    if expr.is_Number or expr in (sp.pi, sp.E):
        return ca.SX(float(expr))
    args = [to_casadi(a, mapping) for a in expr.args]
    if expr.is_Add:
        out = args[0]
        for a in args[1:]:
            out = out + a
        return out
    if expr.is_Mul:
        out = args[0]
        for a in args[1:]:
            out = out * a
        return out
    if expr.is_Pow:
        base, exponent = args
        if expr.exp.is_Integer and abs(int(expr.exp)) <= 4:
            n = int(expr.exp)
            out = base
            for _ in range(abs(n) - 1):
                out = out * base
            return 1 / out if n < 0 else (ca.SX(1.0) if n == 0 else out)
        if expr.exp == sp.Rational(1, 2):
            return ca.sqrt(base)
        return base**exponent
    for name, (sym_fn, ca_fn) in FUNCTIONS.items():
        if expr.func == sym_fn:
            return ca_fn(*args)
    if expr.func == sp.exp:
        return ca.exp(args[0])
    raise ExpressionError(f"cannot translate '{expr}' to CasADi")
