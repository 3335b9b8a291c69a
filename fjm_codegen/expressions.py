"""Safe parsing of user expressions into sympy, and sympy into CasADi.

User text is never passed to ``eval``: it is parsed by Python's ``ast`` in
expression mode and only an allow-list of node types, names and functions is
turned into sympy objects.
"""

from __future__ import annotations

import ast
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
    if isinstance(text, bool) or isinstance(text, (int, float)):
        text = repr(float(text))
    if not isinstance(text, str):
        raise ExpressionError(f"expected a string expression, got {type(text).__name__}")
    if len(text) > _MAX_LENGTH:
        raise ExpressionError(f"expression longer than {_MAX_LENGTH} characters")
    if not text.strip():
        raise ExpressionError("empty expression")
    try:
        # '^' is power in maths notation; replace it before parsing so that it
        # also gets the precedence of '**' (Python's XOR binds looser than '+')
        tree = ast.parse(text.strip().replace("^", "**"), mode="eval")
    except SyntaxError as exc:
        raise ExpressionError(f"cannot parse {text!r}: {exc.msg}") from None
    symbols = {name: sp.Symbol(name, real=True) for name in allowed}
    sym = _convert(tree.body, symbols, text)
    if not isinstance(sym, sp.Expr):
        raise ExpressionError(f"{text!r} is not a scalar expression")
    if sym.has(sp.zoo, sp.nan, sp.oo, -sp.oo):
        raise ExpressionError(f"{text!r} is not finite")
    return Expression(text=text, sym=sym)


def _convert(node: ast.AST, symbols: dict[str, sp.Symbol], text: str) -> sp.Expr:
    if isinstance(node, ast.Constant):
        if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
            raise ExpressionError(f"{text!r}: only numbers are allowed as constants")
        return sp.Float(node.value) if isinstance(node.value, float) else sp.Integer(node.value)
    if isinstance(node, ast.Name):
        if node.id in symbols:
            return symbols[node.id]
        if node.id in CONSTANTS:
            return CONSTANTS[node.id]
        known = ", ".join(sorted(symbols)) or "none"
        raise ExpressionError(f"{text!r}: unknown symbol '{node.id}' (allowed: {known})")
    if isinstance(node, ast.BinOp) and type(node.op) in _BINARY:
        left = _convert(node.left, symbols, text)
        right = _convert(node.right, symbols, text)
        return _BINARY[type(node.op)](left, right)
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        operand = _convert(node.operand, symbols, text)
        return -operand if isinstance(node.op, ast.USub) else operand
    if isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            name = node.func.id if isinstance(node.func, ast.Name) else ast.unparse(node.func)
            raise ExpressionError(
                f"{text!r}: function '{name}' is not allowed "
                f"(allowed: {', '.join(sorted(FUNCTIONS))})"
            )
        if node.keywords:
            raise ExpressionError(f"{text!r}: keyword arguments are not allowed")
        args = [_convert(a, symbols, text) for a in node.args]
        expected = 2 if node.func.id == "atan2" else 1
        if len(args) != expected:
            raise ExpressionError(f"{text!r}: {node.func.id} takes {expected} argument(s)")
        return FUNCTIONS[node.func.id][0](*args)
    raise ExpressionError(f"{text!r}: '{ast.unparse(node)}' is not an allowed expression")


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
