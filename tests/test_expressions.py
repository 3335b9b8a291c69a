import casadi as ca
import pytest
import sympy as sp

from fjm_codegen.config.expressions import ExpressionError, parse, to_casadi


def test_parses_maths_and_converts_to_casadi():
    e = parse("0.3*sin(t) + t^2 - sqrt(abs(t)) + atan2(t, 2) + pi", {"t"})
    t = sp.Symbol("t", real=True)
    assert sp.simplify(e.sym - (sp.Rational(3, 10) * sp.sin(t) + t**2 - sp.sqrt(sp.Abs(t)) + sp.atan2(t, 2) + sp.pi)) == 0
    ts = ca.SX.sym("t")
    f = ca.Function("f", [ts], [to_casadi(e.sym, {"t": ts})])
    for value in (-1.3, 0.0, 2.5):
        expected = float(e.sym.subs(t, value).evalf())
        assert float(f(value)) == pytest.approx(expected, rel=1e-14, abs=1e-14)


@pytest.mark.parametrize("text, fragment", [
    ("sin(", "cannot parse"),
    ("q7 + t", "unknown symbol 'q7'"),
    ("__import__('os').system('true')", "is not allowed"),
    ("t.real", "is not an allowed expression"),
    ("open('x')", "function 'open' is not allowed"),
    ("[t, t]", "is not an allowed expression"),
    ("lambda: 1", "is not an allowed expression"),
    ("'abc'", "only numbers"),
    ("sin(t, t)", "takes 1 argument"),
    ("1/0", "not finite"),
    ("", "empty expression"),
])
def test_rejects_unsafe_or_wrong_text(text, fragment):
    with pytest.raises(ExpressionError, match=None) as info:
        parse(text, {"t"})
    assert fragment in str(info.value)


def test_never_evaluates_user_text(tmp_path, monkeypatch):
    marker = tmp_path / "pwned"
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ExpressionError):
        parse(f"__import__('pathlib').Path('{marker.name}').touch()", {"t"})
    assert not marker.exists()
