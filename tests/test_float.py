"""Float32 controllers: genuinely single precision, accurate sine/cosine, error budget, float in the loop."""
import ctypes
import re
import subprocess

import numpy as np
import pytest

from fjm_codegen.codegen import emit
from fjm_codegen import target
from fjm_codegen.config.schema import PinvOptions
from fjm_codegen.codegen.harness import STRICT_CFLAGS, compile_emitted, compiler

TASKS = ["angle", "velocity", "ellipse"]
DOUBLE_MATH = ("sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sqrt", "fabs", "fmin", "fmax", "exp",
               "log", "pow", "sinh", "cosh", "tanh", "hypot", "floor", "ceil", "fmod")


@pytest.fixture(scope="module")
def float_controllers(paper):
    return {c.task: c for c in emit.emit_all(paper, real="float")}


def _code(text: str) -> str:
    """C text without comments."""
    return re.sub(r"/\*.*?\*/", "", text, flags=re.S)


@pytest.mark.parametrize("task", TASKS)
def test_float_source_is_single_precision(float_controllers, task):
    source = _code("".join(float_controllers[task].files.values()))
    assert not re.search(r"\bdouble\b", source)
    literals = re.findall(r"(?<![\w.])(?:\d+\.\d*|\.\d+|\d+(?=[eE]))(?:[eE][-+]?\d+)?f?", source)
    assert literals and all(lit.endswith("f") for lit in literals), [lit for lit in literals if lit[-1] != "f"]
    for name in DOUBLE_MATH:
        assert not re.search(rf"\b{name}\s*\(", source), name


@pytest.mark.parametrize("task", TASKS)
def test_float_source_has_no_promotion_warning(float_controllers, task, tmp_path):
    src = target.write_sources(float_controllers[task], tmp_path) / f"fjm_{task}_f.c"  # float builds are fjm_<task>_f
    cmd = [*compiler(), *STRICT_CFLAGS, *target.FLOAT_CFLAGS, "-O2", "-c", str(src), "-o", str(tmp_path / "x.o")]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr


def test_float_constants_must_be_representable():
    assert emit.c_literal(0.1, "float") == "0.1f"
    assert emit.c_literal(1e-20, "float").endswith("f")
    with pytest.raises(ValueError, match="not representable"):
        emit.c_literal(1e-300, "float")
    with pytest.raises(ValueError, match="not representable"):
        emit.c_literal(1e39, "float")


def test_float_pinv_cutoff():
    options = PinvOptions(rcond=1e-10)
    assert emit.pinv_for(options, "double") == options
    assert emit.pinv_for(options, "float").rcond == emit.FLOAT_MIN_RCOND
    assert emit.pinv_for(PinvOptions(rcond=1e-2), "float").rcond == 1e-2
    damped = PinvOptions(method="damped")
    assert emit.pinv_for(damped, "float") == damped
    # the squared cutoff the law compares with is a normal float
    assert np.finfo(np.float32).tiny < emit.FLOAT_MIN_RCOND ** 2


def test_double_build_has_no_mcu_forms(paper):
    """The double build keeps plain libm calls (its output is unchanged by the float path)."""
    source = "".join(emit.emit_all(paper, tasks=["ellipse"])[0].files.values())
    assert "fjm_sincosf" not in source and "fmax(" in source


# ---------------------------------------------------------------- sine and cosine


@pytest.fixture(scope="module")
def sincosf(float_controllers, tmp_path_factory):
    """The generated fjm_sincosf, compiled for the host (bit-identical to the target: see test_target)."""
    tmp = tmp_path_factory.mktemp("sincos")
    src = target.write_sources(float_controllers["ellipse"], tmp)
    probe = tmp / "probe.c"
    probe.write_text('#include "fjm_ellipse_f.c"\n'
                     "void probe(long n, const float *x, float *s, float *c);\n"
                     "void probe(long n, const float *x, float *s, float *c)\n{\n    long i;\n"
                     "    for (i = 0; i < n; ++i) {\n        fjm_sincos_t r = fjm_sincosf(x[i]);\n"
                     "        s[i] = r.s;\n        c[i] = r.c;\n    }\n}\n")
    lib = tmp / "libprobe.so"
    subprocess.run([*compiler(), *STRICT_CFLAGS, *target.FLOAT_CFLAGS, "-O2", "-fPIC", "-shared", f"-I{src}",
                    str(probe), "-o", str(lib), "-lm"], check=True)
    dll = ctypes.CDLL(str(lib))
    ptr = ctypes.POINTER(ctypes.c_float)

    def call(x):
        x = np.ascontiguousarray(x, dtype=np.float32)
        s, c = np.zeros_like(x), np.zeros_like(x)
        dll.probe(x.size, x.ctypes.data_as(ptr), s.ctypes.data_as(ptr), c.ctypes.data_as(ptr))
        return s.astype(float), c.astype(float)

    return call


def test_sincosf_accuracy(sincosf, rng):
    """Within 2 units of 2^-24 of the exact sine and cosine of the float argument for |x| <= 8192."""
    quadrant_edges = np.arange(-5216, 5217) * (np.pi / 4)
    x = np.concatenate([rng.uniform(-1, 1, 200_000), rng.uniform(-10, 10, 200_000),
                        rng.uniform(-8192, 8192, 400_000), quadrant_edges, np.nextafter(quadrant_edges, 0),
                        [0.0, 8192.0, -8192.0, 1e-30]]).astype(np.float32)
    x = x[np.abs(x) <= 8192]
    s, c = sincosf(x)
    exact = x.astype(float)
    assert np.max(np.abs(s - np.sin(exact))) <= 2 * 2.0 ** -24
    assert np.max(np.abs(c - np.cos(exact))) <= 2 * 2.0 ** -24


def test_sincosf_outside_range_and_non_finite(sincosf):
    x = np.array([8192.5, -1e4, 3e5, 1e30, np.inf, -np.inf, np.nan], dtype=np.float32)
    s, c = sincosf(x)
    exact = x[:4].astype(float)
    assert np.max(np.abs(s[:4] - np.sin(exact))) < 1e-6 and np.max(np.abs(c[:4] - np.cos(exact))) < 1e-6
    assert np.all(np.isnan(s[4:])) and np.all(np.isnan(c[4:]))


# ---------------------------------------------------------------- error budget


@pytest.mark.parametrize("task", TASKS)
def test_float_error_budget_on_host(paper, float_controllers, task):
    """At 200 states (singular ones included) the float law stays within its budget.

    The host build is what runs on the target bit for bit (test_target), so
    this extends the on-target check to more states.
    """
    max_error, used, cases = target.check_float_on_host(paper, task, compile_emitted(float_controllers[task]),
                                                        count=200, seed=3)
    assert cases.singular.sum() > 20
    assert used <= 1.0, (used, max_error)
    # the budget is a bound, not a formality: it is within a factor 100 of the actual error
    assert used > 0.01
    assert 1e-5 < max_error < 1e-2


# ---------------------------------------------------------------- float in the loop


@pytest.fixture(scope="module")
def closed_loops(paper):
    from fjm_codegen.sim.simulate import simulate

    return {(task, real): simulate(paper, task, controller=target.emit_task(paper, task, real), rate=10_000.0,
                                   horizon=10.0)
            for task in TASKS for real in ("double", "float")}


@pytest.mark.parametrize("task", TASKS)
def test_float_in_the_loop(closed_loops, task):
    """The float32 controller, sampled at 10 kHz on the full plant, tracks within 2x of the double one."""
    d, f = closed_loops[task, "double"], closed_loops[task, "float"]
    assert not d.diverged and not f.diverged
    assert np.all(f.status == 0) and np.array_equal(f.t, d.t)
    rms = lambda e: float(np.sqrt(np.mean(e ** 2)))  # noqa: E731
    assert rms(f.error) <= 2 * rms(d.error), (rms(f.error), rms(d.error))
    assert f.error.max() <= 2 * d.error.max()
    # over the last second (converged): float stops at its resolution, far below the task's scale
    tail = f.t >= 9.0
    assert f.error[tail].max() <= 2 * d.error[tail].max() + 1e-5, (f.error[tail].max(), d.error[tail].max())
    # the float controller really is a different computation
    assert not np.array_equal(f.u, d.u)


# ---------------------------------------------------------------- the printer's MCU forms


def test_mcu_forms_match_plain_math(float_controllers, tmp_path, rng):
    """Lone sines and cosines, shared arguments, reused work slots and fmin/fmax with NaN."""
    import casadi as ca

    a = ca.SX.sym("a", 4)
    y = ca.vertcat(ca.sin(a[0]), ca.cos(a[1]), ca.sin(a[2]) * ca.cos(a[2]) + ca.cos(a[2]),
                   ca.sin(a[0] + a[1]) - ca.cos(a[0] + a[1]), ca.fmax(a[3], a[0]), ca.fmin(a[0], a[3]),
                   ca.fmax(ca.sin(a[3]), 0.25))
    # merged as in an emitted law: five distinct arguments, one call each but for a0 + a1, whose pair comes
    # from those of a0 and a1
    merged = ca.Function("f", [a], [ca.cse(y)])
    text = "\n".join(emit.print_body(merged, ["a"], ["y"], "float", mcu=True)[0])
    assert text.count("fjm_sincosf(") == 4 and "fmaxf" not in text and "fminf" not in text
    # unmerged: a repeated cos and a recomputed sum are printed correctly too
    f = ca.Function("f", [a], [y])
    lines, work = emit.print_body(f, ["a"], ["y"], "float", mcu=True)
    assert "cosf(" in "\n".join(lines)
    source = float_controllers["ellipse"].files["ellipse/fjm_ellipse_f.c"]
    start = source.index("#ifndef FJM_SINCOSF_DEFINED")
    # the guard's own #endif is the first after fjm_sincosf (the fallback's attribute has one of its own)
    end = source.index("#endif", source.index("static fjm_sincos_t fjm_sincosf(float x)", start))
    helper = source[start:end + len("#endif")]
    body = "\n    ".join(lines)
    src = tmp_path / "mcu.c"
    src.write_text(f"#include <math.h>\n{helper}\n"
                   "void probe(const float a[4], float y[7]);\n"
                   f"void probe(const float a[4], float y[7])\n{{\n    float w[{work}];\n    {body}\n}}\n")
    lib = tmp_path / "libmcu.so"
    subprocess.run([*compiler(), *STRICT_CFLAGS, *target.FLOAT_CFLAGS, "-O2", "-fPIC", "-shared", str(src),
                    "-o", str(lib), "-lm"], check=True)
    probe = ctypes.CDLL(str(lib)).probe
    ptr = ctypes.POINTER(ctypes.c_float)
    for args in [*rng.uniform(-20, 20, (50, 4)), [1.0, 2.0, 3.0, np.nan], [np.nan, 0.5, 0.5, 0.5]]:
        x = np.asarray(args, dtype=np.float32)
        out = np.zeros(7, dtype=np.float32)
        probe(x.ctypes.data_as(ptr), out.ctypes.data_as(ptr))
        exact = np.array(f(x.astype(float))).ravel()
        # NaN rules of fmin/fmax: a NaN operand yields the other one
        assert np.array_equal(np.isnan(out), np.isnan(exact)), (x, out, exact)
        ok = ~np.isnan(exact)
        # float rounding of the arguments (a0 + a1 is formed in float) and of the results
        tol = 8 * 2.0 ** -24 * (1 + np.nansum(np.abs(x)))
        assert np.allclose(out[ok], exact[ok], rtol=0, atol=tol), (x, out, exact)


def _sincos_calls(f, mcu: bool) -> int:
    """``fjm_sincosf`` calls plus plain ``sinf``/``cosf`` calls in the float C of ``f``."""
    text = "\n".join(emit.print_body(f, ["a"], ["y"], "float", mcu=mcu)[0])
    return text.count("fjm_sincosf(") + len(re.findall(r"\b(sinf|cosf)\(", text))


def test_trig_sums_come_from_their_terms(rng):
    """The sine and cosine of a sum are products of its terms' where those are taken anyway, and only there."""
    import casadi as ca

    a = ca.SX.sym("a", 4)
    y = ca.vertcat(ca.sin(a[0]), ca.cos(a[1]), ca.sin(a[2]),
                   ca.sin(a[0] + a[1]), ca.cos(a[0] + a[1] + a[2]),  # a sum, and a sum of that sum
                   ca.cos(a[0] - a[2]),  # a difference
                   ca.sin(a[0] + a[3]))  # a3 has no sine of its own: a call stays cheaper
    f = ca.Function("f", [a], [ca.cse(y)])
    g = emit.expand_trig_sums(f)
    # seven arguments, seven plain calls; pairs of a0, a1, a2 and a0 + a3 only once the sums are rewritten
    assert _sincos_calls(f, mcu=False) == 7 and _sincos_calls(f, mcu=True) == 4
    for x in rng.uniform(-7, 7, (50, 4)):
        assert np.allclose(np.array(g(x)).ravel(), np.array(f(x)).ravel(), rtol=0, atol=1e-14)
    # nothing to rewrite: the same function back
    h = ca.Function("h", [a], [a[0] * a[1]])
    assert emit.expand_trig_sums(h) is h


def test_planar_model_takes_one_pair_per_joint(three_link):
    """A 3-link arm's gravity and inertia (absolute angles up to q0 + q1 + q2) print one sincos call per joint."""
    import casadi as ca
    from fjm_codegen.model.planar import derive

    model = derive(three_link.arm)
    f = ca.Function("m", [model.q], [ca.cse(ca.vertcat(ca.vec(model.D), model.G))])
    text = "\n".join(emit.print_body(f, ["q"], ["y"], "float", mcu=True)[0])
    assert text.count("fjm_sincosf(") == 3, text.count("fjm_sincosf(")
    # directly, the sums q0 + q1, q1 + q2 and q0 + q1 + q2 would take their own calls
    assert len({f.instruction_input(k)[0] for k in range(f.n_instructions())
                if f.instruction_id(k) in (ca.OP_SIN, ca.OP_COS)}) > 3
