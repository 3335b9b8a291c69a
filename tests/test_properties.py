"""Property-based tests: random arms, tasks of every kind and states, singular ones included.

A seeded generator draws a small set of random arms (1 to 3 links, random
positive parameters) with tasks of every kind; each is generated, compiled
once and paired with the independent NumPy reference. Hypothesis then draws
the states: ordinary, exactly singular (the constraint matrix loses rank, or
is zero), near-singular (a link within 1e-14..1e-1 rad of the singular pose),
close to the slow manifold (so that the torque is not simply clipped), and,
for the robustness properties, any finite double at all or non-finite values.

Where the reference is well defined the generated C must agree with it. The
Moore-Penrose pseudo-inverse is discontinuous where a singular value crosses
the cutoff ``rcond * sigma_max``: there two correct implementations may keep
or drop it, so within a factor of 1000 of the cutoff only the robustness
properties are checked. Beyond a condition number of 1e6 any two SVDs differ
by about machine epsilon times the condition number, and the tolerance grows
with it.
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from fjm_codegen.config import schema as config
from fjm_codegen.codegen import emit
from fjm_codegen.codegen.harness import compile_emitted
from fjm_codegen.check.reference import ReferenceController
from fjm_codegen.check.verify import TOLERANCE, TOLERANCE_CORRECTED

#: Kept modest so that the file runs in well under a minute (about 10 s here).
EXAMPLES = 1000
SETTINGS = settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow])

# (links, task, pinv options): every task kind, tall / square / wide / rank-deficient Phi
SPECS = [
    (1, {"kind": "joint_angle", "q_d": ["0.3*sin(2*t) + 0.1"]}, {}),
    (1, {"kind": "end_effector", "x_d": "0.2*sin(t)", "y_d": "-0.3"}, {}),  # 2 rows on 1 link: Phi is tall
    (2, {"kind": "end_effector", "x_d": "0.3*sin(t)", "y_d": "-0.5*cos(t)"}, {}),  # rank 1 at q2 = 0, pi
    (2, {"kind": "joint_velocity", "dq_d": ["-sin(t)", "cos(2*t)"]}, {}),
    (2, {"kind": "joint_angle", "q_d": ["0.2", "0.5*sin(t)"], "fast_law": "corrected"}, {}),
    # A vanishes entirely at q2 = 0 (rank 0); S acts alone there
    (2, {"kind": "raw", "A": [["sin(q2)", "sin(q2)"]], "c": ["-3*sin(q2)*(q1 + q2 - 0.5)"],
         "S": ["0.5*sin(t)", "-dq2"]}, {}),
    (3, {"kind": "end_effector", "x_d": "0.4 + 0.1*cos(t)", "y_d": "-0.6 + 0.1*sin(t)",
         "S": ["0", "-2*dq2", "-2*dq3"]}, {}),  # redundant; rank 1 at q2 = q3 = 0
    # two parallel rows: rank 1 at every state
    (3, {"kind": "raw", "A": [["1", "1", "1"], ["2*cos(q3)", "2*cos(q3)", "2*cos(q3)"]],
         "c": ["-4*(q1 + q2 + q3 - 1)", "-8*cos(q3)*(q1 + q2 + q3 - 1)"]}, {}),
    (2, {"kind": "end_effector", "x_d": "0.3*sin(t)", "y_d": "-0.5*cos(t)"}, {"method": "damped", "damping": 0.05}),
]


def random_arm(rng: np.random.Generator, n: int) -> dict:
    length = rng.uniform(0.2, 1.0, n)
    com = length * rng.choice([0.0, 0.3, 0.5, 1.0], n)  # both ends of the link included
    return {"mass": rng.uniform(0.5, 10.0, n).tolist(), "length": length.tolist(), "com": com.tolist(),
            "inertia": rng.uniform(0.005, 1.0, n).tolist(), "motor_inertia": rng.uniform(0.02, 0.5, n).tolist(),
            "stiffness": rng.uniform(2e3, 3e4, n).tolist(), "gravity": float(rng.choice([0.0, 9.81])),
            "torque_limit": float(rng.uniform(50.0, 2000.0))}


def random_gains(rng: np.random.Generator) -> dict:
    return {"slow": {"k": float(rng.uniform(1, 10)), "C1": -float(rng.uniform(5, 50))},
            "fast": {"k": float(rng.uniform(5, 20)), "C1": -float(rng.uniform(50, 200))}}


class Case:
    """One random arm and task: config, compiled controller, reference."""

    def __init__(self, index: int, rng: np.random.Generator):
        n, task, pinv = SPECS[index]
        data = {"arm": random_arm(rng, n), "task": {"prop": {**task, **random_gains(rng)}}}
        if pinv:
            data["pinv"] = pinv
        self.index = index
        self.cfg = config.from_dict(data)  # the random configs also pass validation
        [emitted] = emit.emit_all(self.cfg)
        self.c = compile_emitted(emitted)
        self.ref = ReferenceController(self.cfg.arm, self.cfg.task("prop"), self.cfg.pinv)
        self.n = n
        self.limit = np.asarray(self.cfg.arm.torque_limit)  # per joint
        self.K = np.asarray(self.cfg.arm.stiffness)

    def __repr__(self):
        return f"Case({self.index}: {self.n} links, {self.cfg.task('prop').kind})"


@pytest.fixture(scope="module")
def cases() -> list[Case]:
    rng = np.random.default_rng(20231105)
    return [Case(i, rng) for i in range(len(SPECS))]


def check_invariants(case: Case, status: int, u: np.ndarray) -> None:
    assert status in (0, 1, 2)
    assert np.all(np.isfinite(u)), u
    assert np.all(np.abs(u) <= case.limit), u
    if status != 0:
        assert np.all(u == 0.0), (status, u)


# ---------------------------------------------------------------- states

finite_angle = st.floats(-np.pi, np.pi)
rate = st.floats(-3.0, 3.0)


@st.composite
def physical_states(draw):
    """``(case index, t, q, dq, torque offset, motor-rate offset, near manifold)``."""
    index = draw(st.integers(0, len(SPECS) - 1))
    n = SPECS[index][0]
    t = draw(st.floats(-20.0, 20.0))
    q = np.array(draw(st.lists(finite_angle, min_size=n, max_size=n)))
    dq = np.array(draw(st.lists(rate, min_size=n, max_size=n)))
    pose = draw(st.sampled_from(["any", "exact", "near", "pi"]))
    if n >= 2 and pose != "any":
        if pose == "exact":
            value = 0.0
        elif pose == "pi":
            value = np.pi
        else:
            value = draw(st.sampled_from([-1.0, 1.0])) * 10.0 ** draw(st.floats(-14.0, -1.0))
        q[1:] = value  # every link after the first folded onto (or next to) the singular pose
        event(f"pose {pose}")
    offset = np.array(draw(st.lists(st.floats(-5.0, 5.0), min_size=n, max_size=n)))
    motor_rate = np.array(draw(st.lists(st.floats(-1e-2, 1e-2), min_size=n, max_size=n)))
    near = draw(st.booleans())
    return index, t, q, dq, offset, motor_rate, near


def tolerance(case: Case, Phi: np.ndarray) -> float | None:
    """Tolerance of the comparison at this ``Phi``; ``None`` where the pseudo-inverse is ill-posed."""
    if case.cfg.task("prop").fast_law == "corrected":
        return TOLERANCE_CORRECTED
    pinv = case.cfg.pinv
    s = np.linalg.svd(Phi, compute_uv=False)
    if pinv.method == "damped" or s[0] == 0.0:
        event("damped" if pinv.method == "damped" else "Phi = 0")
        return TOLERANCE
    ratio = s / s[0]
    if np.any((ratio > pinv.rcond * 1e-3) & (ratio < pinv.rcond * 1e3)):
        event("singular value at the cutoff")
        return None
    kept = s[ratio > pinv.rcond]
    cond = s[0] / kept.min()
    event(f"rank {kept.size} of {s.size}, cond 1e{int(np.log10(cond))}")
    return TOLERANCE * max(1.0, cond / 1e6)


@SETTINGS
@given(state=physical_states())
def test_generated_c_agrees_with_reference(cases, state):
    index, t, q, dq, offset, motor_rate, near = state
    case = cases[index]
    if near:  # motor deflection close to what the slow law asks for: torques mostly below the limit
        q_m = q + (case.ref.slow(t, q, dq)["e_s"] + offset) / case.K
    else:
        q_m = q + offset * 1e-3
    x = np.concatenate([q, dq, q_m, dq + motor_rate])
    status, u = case.c(t, x)
    check_invariants(case, status, u)
    parts = case.ref.parts(t, x)
    if not np.all(np.abs(parts["u_raw"]) < 1e300):
        # the law's own torque leaves the double range (an angle of 1e-308 rad next to a singular pose puts
        # 1e308 in the pseudo-inverse): FJM_ERR_NONFINITE_OUTPUT with zero torque is the documented answer
        event("u_raw beyond the double range")
        assert status in (0, 2)
        return
    assert status == 0
    tol = tolerance(case, parts["Phi"])
    saturated = bool(np.any(np.abs(parts["u_raw"]) >= case.limit))
    event("saturated" if saturated else "unsaturated")
    if tol is None:
        return
    error = np.max(np.abs(u - parts["u"])) / max(np.max(np.abs(parts["u"])), 1e-3 * case.limit.max())
    assert error <= tol, (case, t, x.tolist(), u, parts["u"])


any_finite = st.floats(allow_nan=False, allow_infinity=False)


@SETTINGS
@given(data=st.data())
def test_any_finite_state_gives_bounded_torque_or_a_defined_error(cases, data):
    """The whole double range, 1e30 and 1.7e308 included: never NaN, never beyond the limit."""
    case = cases[data.draw(st.integers(0, len(cases) - 1))]
    scale = data.draw(st.sampled_from([1.0, 1e3, 1e30, 1e100, 1e300]))
    t = data.draw(any_finite)
    x = np.array(data.draw(st.lists(any_finite | st.floats(-scale, scale), min_size=4 * case.n, max_size=4 * case.n)))
    status, u = case.c(t, x)
    check_invariants(case, status, u)
    assert status in (0, 2)
    event(f"status {status}")


@settings(max_examples=EXAMPLES // 3, deadline=None, derandomize=True, database=None)
@given(data=st.data())
def test_non_finite_input_gives_status_1_and_zero_torque(cases, data):
    case = cases[data.draw(st.integers(0, len(cases) - 1))]
    values = data.draw(st.lists(st.floats(-10.0, 10.0), min_size=4 * case.n + 1, max_size=4 * case.n + 1))
    bad = data.draw(st.lists(st.integers(0, 4 * case.n), min_size=1, max_size=3, unique=True))
    for i in bad:
        values[i] = data.draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    status, u = case.c(values[0], np.array(values[1:]))
    assert status == 1 and np.all(u == 0.0)


def test_states_of_the_singular_families_are_singular(cases):
    """The strategy's singular poses really make A lose rank (so the test exercises the guards)."""
    q = np.zeros(2)
    A = cases[2].ref.constraint(0.3, q, np.zeros(2))[0]
    assert np.linalg.matrix_rank(A) == 1
    A = cases[5].ref.constraint(0.3, q, np.zeros(2))[0]
    assert not A.any()
    A = cases[7].ref.constraint(0.3, np.array([0.1, 0.2, 0.3]), np.zeros(3))[0]
    assert np.linalg.matrix_rank(A) == 1
    A = cases[6].ref.constraint(0.3, np.array([0.4, 0.0, 0.0]), np.zeros(3))[0]
    assert np.linalg.matrix_rank(A) == 1


# ---------------------------------------------------------------- scale of the constraint


@pytest.mark.parametrize("scale", ["1e-170", "1e-160", "1e-100", "1e100", "1e160", "1e170"])
def test_scaling_a_constraint_row_changes_nothing(paper, scale):
    """``s A q' = s c`` is the same constraint for any s != 0, and the U-K torque is the same.

    The Jacobi SVD squares the entries of Phi: without scaling them first,
    s = 1e160 overflowed and silently dropped the constraint (torques of
    +-1000 N m where the reference asks for tens), and s = 1e-160 underflowed.
    """
    def controller(s: str):
        task = {"kind": "raw", "A": [[s, "0"]], "c": [f"{s}*(-4*(q1 - sin(t)))"], "S": ["0", "-dq2"],
                "slow": {"k": 4.0, "C1": -20.0}, "fast": {"k": 10.0, "C1": -100.0}}
        arm = {k: list(v) if isinstance(v, tuple) else v for k, v in vars(paper.arm).items() if v is not None}
        cfg = config.from_dict({"arm": arm, "task": {"row": task}})
        [emitted] = emit.emit_all(cfg)
        return compile_emitted(emitted), ReferenceController(cfg.arm, cfg.task("row"), cfg.pinv)

    c, ref = controller(scale)
    rng = np.random.default_rng(8)
    for _ in range(200):
        q, dq = rng.uniform(-1, 1, 2), rng.normal(0, 1, 2)
        t = rng.uniform(0, 10)
        x = np.concatenate([q, dq, q + (ref.slow(t, q, dq)["e_s"] + rng.normal(0, 1, 2)) / 1e4, dq])
        status, u = c(t, x)
        expected = ref(t, x)
        assert status == 0
        assert np.abs(u - expected).max() <= 1e-9 * max(np.abs(expected).max(), 1.0), (scale, u, expected)


@SETTINGS
@given(data=st.data())
def test_pinv_is_scale_invariant(data):
    """pinv(s M) = pinv(M) / s over the whole double range, exactly singular M included."""
    import casadi as ca

    from fjm_codegen.config.schema import PinvOptions
    from fjm_codegen.law.pinv import pseudo_inverse

    shape = data.draw(st.sampled_from([(1, 2), (2, 2), (2, 3), (3, 2), (3, 3)]))
    key = (shape, "svd")
    if key not in _PINV:
        A = ca.SX.sym("A", *shape)
        _PINV[key] = ca.Function("pinv", [A], [pseudo_inverse(A, PinvOptions())])
    # entries 0 or of magnitude 1e-3..4, so that s * M is exact to rounding for every s drawn
    magnitude = st.floats(1e-3, 4.0) | st.floats(-4.0, -1e-3)
    entries = data.draw(st.lists(st.sampled_from([0.0, 1.0, -1.0, 0.5, 2.0]) | magnitude,
                                 min_size=shape[0] * shape[1], max_size=shape[0] * shape[1]))
    M = np.array(entries).reshape(shape)
    exponent = data.draw(st.integers(-300, 300))
    s = 10.0 ** exponent
    ref = np.linalg.pinv(M)
    sv = np.linalg.svd(M, compute_uv=False)
    if sv[0] > 0 and np.any((sv / sv[0] > 1e-13) & (sv / sv[0] < 1e-7)):
        return  # a singular value at the cutoff: either answer is right
    P = np.array(_PINV[key](M * s)) * s
    assert np.all(np.isfinite(P))
    assert np.abs(P - ref).max() <= 1e-9 * max(np.abs(ref).max(), 1e-300), (M, exponent)


_PINV: dict = {}


@pytest.mark.parametrize("method", ["svd", "damped"])
def test_pinv_guards_do_not_change_well_defined_results(method):
    """Matrices on which every guard fires: zero (scale guard), orthogonal columns of equal norm
    (the rotation's 0/0 guard), exact rank loss (the cutoff weight). The result is numpy's."""
    import casadi as ca

    from fjm_codegen.config.schema import PinvOptions
    from fjm_codegen.law.pinv import pseudo_inverse

    options = PinvOptions(method=method, damping=0.05)

    def reference(M):
        if method == "svd":
            return np.linalg.pinv(M, rcond=options.rcond)
        return M.T @ np.linalg.inv(M @ M.T + options.damping**2 * np.eye(M.shape[0]))

    matrices = [np.zeros((2, 2)), np.eye(2), np.eye(3), np.array([[0.0, 1.0], [1.0, 0.0]]),
                np.array([[1.0, 1.0], [1.0, -1.0]]), np.array([[3.0, 0.0, 0.0], [0.0, 0.0, 3.0]]),
                np.array([[1.0, 2.0], [2.0, 4.0]]), np.array([[1.0, 1.0, 1.0], [2.0, 2.0, 2.0]]),
                np.array([[0.0, 0.0], [0.0, 5.0]]), np.array([[2.0, 0.0], [0.0, 0.0], [0.0, 0.0]])]
    for M in matrices:
        A = ca.SX.sym("A", *M.shape)
        f = ca.Function("pinv", [A], [pseudo_inverse(A, options)])
        for scale in (1.0, 1e-200, 1e200) if method == "svd" else (1.0,):
            P = np.array(f(M * scale)) * scale
            R = reference(M)
            assert np.all(np.isfinite(P))
            assert np.abs(P - R).max() <= 1e-12 * max(np.abs(R).max(), 1.0), (M, scale, P, R)


# ---------------------------------------------------------------- adversarial config text

# mostly what the allow-list permits, so that deep accepted expressions are reached too;
# weights by repetition, because hypothesis merges equal branches of one_of
NAMES = st.sampled_from(["t", "q1", "dq1", "pi", "e"] * 6 + ["x", "__class__", "inf", "nan", "True"])
FUNCS = st.sampled_from(["sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh", "tanh", "exp",
                         "log", "sqrt", "abs", "eval", "open", "pow", "max", "getattr", "sign"])
numbers = st.sampled_from(["0", "1", "2", "9", "0.5", "10", "1000", "0.0"] * 4
                          + ["1e-300", "1e300", "1e308", "1e-50", "123456789012345678901234567890", "3.5e-324"])
leaves = st.one_of(numbers, NAMES)


def _compose(children):
    binary = st.tuples(children, st.sampled_from(["+", "-", "*", "/", "**", "^"] * 6
                                                 + ["%", "//", "==", "<", "and", "@", "|"]), children).map(
        lambda a: f"({a[0]} {a[1]} {a[2]})")
    unary = st.tuples(st.sampled_from(["-", "+"] * 6 + ["not ", "~"]), children).map(lambda a: f"{a[0]}{a[1]}")
    good_call = st.tuples(st.sampled_from(["sin", "cos", "tan", "asin", "acos", "atan", "sinh", "cosh", "tanh",
                                           "exp", "log", "sqrt", "abs"]), children).map(lambda a: f"{a[0]}({a[1]})")
    atan2 = st.tuples(children, children).map(lambda a: f"atan2({a[0]}, {a[1]})")
    any_call = st.tuples(FUNCS, st.lists(children, min_size=0, max_size=3)).map(
        lambda a: f"{a[0]}({', '.join(a[1])})")
    attribute = children.map(lambda a: f"{a}.real")
    kind = st.sampled_from(["binary"] * 8 + ["unary"] * 2 + ["call"] * 4 + ["atan2", "any_call", "attribute"])
    table = {"binary": binary, "unary": unary, "call": good_call, "atan2": atan2, "any_call": any_call,
             "attribute": attribute}
    return kind.flatmap(table.__getitem__)


_grammar = st.recursive(leaves, _compose, max_leaves=12)
expression_text = st.integers(0, 4).flatmap(lambda i: st.text(max_size=40) if i == 0 else _grammar)


@settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None)
@given(text=expression_text)
def test_expression_parser_accepts_or_refuses_but_never_crashes(text):
    """Hostile expression text: the result is an Expression whose every constant is a finite
    double, or an ExpressionError; no other exception, no hang, nothing evaluated."""
    import casadi as ca

    from fjm_codegen.config.expressions import ExpressionError, parse, to_casadi

    try:
        expr = parse(text, {"t", "q1", "dq1"})
    except ExpressionError as exc:
        event("refused")
        assert str(exc)
        return
    event("accepted")
    names = {"t": ca.SX.sym("t"), "q1": ca.SX.sym("q1"), "dq1": ca.SX.sym("dq1")}
    f = ca.Function("f", list(names.values()), [to_casadi(expr.sym, names)])
    constants = [f.instruction_constant(k) for k in range(f.n_instructions())
                 if f.instruction_id(k) == ca.OP_CONST]
    assert all(np.isfinite(constants))


def _preset_dict() -> dict:
    import tomllib

    return tomllib.loads(config.preset_path("paper").read_text())


def _paths(node, prefix=()):
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, (*prefix, i))


toml_values = st.one_of(
    st.floats(0.01, 100.0), st.floats(-100.0, -0.01), st.floats(0.0, 1e4),  # plausible, often valid
    st.integers(-10**30, 10**30), st.floats(allow_nan=True, allow_infinity=True), st.booleans(),
    st.text(max_size=10), st.lists(st.floats(-1e3, 1e3), max_size=4), st.just({}), st.just([]),
    st.dictionaries(st.sampled_from(["k", "C1", "x", "kind"]), st.floats(-100, 100), max_size=2),
    st.sampled_from(["sin(t)", "q1", "-1", "raw", "joint_angle", "end_effector", "damped"]))


@settings(max_examples=EXAMPLES // 2, deadline=None, derandomize=True, database=None)
@given(data=st.data())
def test_mutated_configs_are_accepted_or_refused_by_name(data):
    """The preset with 1-3 random edits (a value replaced by anything TOML can hold, a key
    removed or added): validation either accepts it, and the law then emits, or raises a
    ConfigError naming a field. Nothing else escapes."""
    import copy

    from fjm_codegen.cli.main import _emit
    from fjm_codegen.config.schema import ConfigError

    d = _preset_dict()
    for _ in range(data.draw(st.integers(1, 3))):
        paths = [p for p in _paths(d) if p]
        path = data.draw(st.sampled_from(paths))
        parent = d
        for key in path[:-1]:
            parent = parent[key]
        action = data.draw(st.sampled_from(["replace", "replace", "delete", "add"]))
        if action == "replace":
            parent[path[-1]] = copy.deepcopy(data.draw(toml_values))
        elif action == "delete":
            del parent[path[-1]]
        elif isinstance(parent, dict):
            parent[data.draw(st.sampled_from(["extra", "K", "mass_", "c1"]))] = 1.0
    try:
        cfg = config.from_dict(d)
    except ConfigError as exc:
        event("refused")
        assert exc.where and str(exc).startswith(exc.where)
        return
    event("accepted")
    try:
        [emitted] = _emit(cfg, "double", [next(iter(cfg.tasks))])
    except ConfigError as exc:
        event("refused at emission")
        assert exc.where.startswith("task.")
        return
    assert emitted.n_instructions > 0
