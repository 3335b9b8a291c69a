"""The law's cheaper assembly: pseudo-inverse products, LDL^T, interval bounds, the square path.

Each piece is compared with an independent NumPy computation: ``pinv_apply``
with ``numpy.linalg.pinv(Phi) @ Y`` (ordinary and rank-deficient ``Phi``, both
methods), ``abs_bound`` with sampled values, and the square-task path of the
law (``pinv(A M^-1 B) = B^-1 M A^-1``) with the reference controller and with
the general path of the same law.
"""
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from fjm_codegen.check.reference import ReferenceController
from fjm_codegen.config import schema
from fjm_codegen.config.schema import PinvOptions
from fjm_codegen.law.pinv import constant_pseudo_inverse, pinv_apply
from fjm_codegen.law.uk import build_law, invertible_task_matrix
from fjm_codegen.model.linalg import abs_bound, ldl_factor
from fjm_codegen.model.planar import derive

SHAPES = [(1, 3), (2, 2), (2, 5), (3, 3), (3, 2)]


def _apply_function(shape, k, options):
    Phi, Y = ca.SX.sym("Phi", *shape), ca.SX.sym("Y", shape[0], k)
    return ca.Function("apply", [Phi, Y], [pinv_apply(Phi, Y, options)])


def _reference(Phi, Y, options):
    if options.method == "svd":
        return np.linalg.pinv(Phi, rcond=options.rcond) @ Y
    m = Phi.shape[0]
    return Phi.T @ np.linalg.solve(Phi @ Phi.T + options.damping**2 * np.eye(m), Y)


@pytest.mark.parametrize("method", ["svd", "damped"])
@pytest.mark.parametrize("shape", SHAPES)
def test_pinv_apply_matches_numpy(shape, method, rng):
    options = PinvOptions(method=method, rcond=1e-10, damping=0.05)
    f = _apply_function(shape, 2, options)
    for trial in range(200):
        Phi = rng.normal(size=shape) * 10 ** rng.uniform(-2, 2)
        if trial % 4 == 1:  # rank one
            Phi = np.outer(rng.normal(size=shape[0]), rng.normal(size=shape[1]))
        elif trial % 4 == 2:  # a zero row, as the stretched arm's Jacobian
            Phi[-1] = 0.0
        Y = rng.normal(size=(shape[0], 2))
        got, want = np.array(f(Phi, Y)), _reference(Phi, Y, options)
        assert np.all(np.isfinite(got))
        assert np.abs(got - want).max() <= 1e-9 * max(np.abs(want).max(), 1e-300) + 1e-300


#: Wide shapes with three or more rows: the Householder-preconditioned path with the Gram solve.
QR_SHAPES = [(3, 4), (4, 6), (5, 7), (6, 7)]


def _with_singular_values(rng, shape, s):
    m, n = shape
    U, _ = np.linalg.qr(rng.normal(size=(m, m)))
    V, _ = np.linalg.qr(rng.normal(size=(n, n)))
    S = np.zeros(shape)
    S[np.arange(m), np.arange(m)] = s
    return U @ S @ V.T


def _kept_condition(Phi, rcond):
    sv = np.linalg.svd(Phi, compute_uv=False)
    kept = sv[sv > rcond * sv[0]]
    return sv[0] / kept.min() if kept.size else 1.0


@pytest.mark.parametrize("shape", QR_SHAPES)
def test_preconditioned_pinv_apply_matches_numpy(shape, rng):
    """``pinv_apply`` on the QR-preconditioned path against ``numpy.linalg.pinv(Phi, rcond) @ Y``.

    Families: singular values spread to 1e-9, clustered within 1e-6, of ranks 0 to m (exact zeros), and two
    of them below 1e-6; half of them with rows scaled by up to 10^+-1.5 (as a task's position and axis rows)
    and the whole by 10^+-3. Any two SVDs differ by about eps * cond(Phi) (cond over the kept singular values),
    so the bound is ``max(1e-12, 200 eps cond)`` relative to the largest entry; at cond <= 1e6 that is within
    the 1e-9 of ``verify``.
    """
    options = PinvOptions(method="svd", rcond=1e-10)
    f = _apply_function(shape, 2, options)
    m = shape[0]
    eps = np.finfo(float).eps
    for trial in range(400):
        kind = trial % 4
        if kind == 0:
            s = 10 ** rng.uniform(-9, 0, m)
        elif kind == 1:
            s = 1 + 1e-6 * rng.normal(size=m)
        elif kind == 2:
            s = np.where(np.arange(m) < rng.integers(0, m + 1), 1.0, 0.0) * 10 ** rng.uniform(-1, 0, m)
            rng.shuffle(s)
        else:
            s = np.r_[10 ** rng.uniform(-1, 0, m - 2), 10 ** rng.uniform(-9, -6, 2)]
        Phi = _with_singular_values(rng, shape, s)
        if trial % 8 < 4:
            Phi = np.diag(10 ** rng.uniform(-1.5, 1.5, m)) @ Phi
        Phi *= 10 ** rng.uniform(-3, 3)
        Y = rng.normal(size=(m, 2))
        got, want = np.array(f(Phi, Y)), np.linalg.pinv(Phi, rcond=options.rcond) @ Y
        assert np.all(np.isfinite(got))
        bound = max(1e-12, 200 * eps * _kept_condition(Phi, options.rcond))
        assert np.abs(got - want).max() <= bound * max(np.abs(want).max(), 1e-300), (trial, kind)


def test_householder_qr_matches_numpy(rng):
    """``_householder``: ``Q [R; 0] = X`` with ``Q`` orthogonal and ``R`` upper triangular, ``|R|`` as
    ``numpy.linalg.qr``'s (signs may differ), within 1e-13 relative; a zero column gives an exact zero."""
    from fjm_codegen.law.pinv import _apply_q, _householder

    n, m = 7, 5
    X = ca.SX.sym("X", n, m)
    R, reflections = _householder(X)
    Z = ca.SX.sym("Z", m, m)
    QZ = ca.horzcat(*[ca.vertcat(*_apply_q(reflections, [Z[i, c] for i in range(m)], n)) for c in range(m)])
    f = ca.Function("qr", [X, Z], [ca.vertcat(*[ca.horzcat(*row) for row in R]), QZ])
    for trial in range(100):
        Xv = rng.normal(size=(n, m)) * 10 ** rng.uniform(-3, 3)
        if trial % 5 == 1:
            Xv[:, 2] = 0.0
        Rv = np.array(f(Xv, np.eye(m))[0])
        QR = np.array(f(Xv, Rv)[1])  # Q [R; 0]
        Q = np.array(f(Xv, np.eye(m))[1])  # the first m columns of Q
        scale = np.abs(Xv).max()
        assert np.abs(np.tril(Rv, -1)).max() == 0
        assert np.abs(QR - Xv).max() <= 1e-13 * scale
        assert np.abs(Q.T @ Q - np.eye(m)).max() <= 1e-13
        np.testing.assert_allclose(np.abs(np.diag(Rv)), np.abs(np.diag(np.linalg.qr(Xv, mode="r"))),
                                   rtol=1e-12, atol=1e-13 * scale)
        if trial % 5 == 1:
            assert Rv[2, 2] == 0.0


def test_pinv_apply_of_zero_matrix_is_zero():
    f = _apply_function((2, 3), 1, PinvOptions())
    assert np.abs(np.array(f(np.zeros((2, 3)), np.ones((2, 1))))).max() == 0


@pytest.mark.parametrize("method", ["svd", "damped"])
def test_constant_pseudo_inverse(method, rng):
    options = PinvOptions(method=method, damping=0.1)
    for shape in SHAPES:
        Phi = rng.normal(size=shape)
        np.testing.assert_allclose(constant_pseudo_inverse(Phi, options), _reference(Phi, np.eye(shape[0]), options),
                                   rtol=1e-12, atol=1e-14)


def test_ldl_factor_solves(rng):
    n = 6
    X = ca.SX.sym("X", n, n)
    R = ca.SX.sym("R", n, 3)
    f = ca.Function("solve", [X, R], [ldl_factor(X).solve(R)])
    for _ in range(50):
        G = rng.normal(size=(n, n))
        M = G @ G.T + 0.1 * np.eye(n)
        Rv = rng.normal(size=(n, 3))
        np.testing.assert_allclose(np.array(f(M, Rv)), np.linalg.solve(M, Rv), rtol=1e-9, atol=1e-12)


def test_abs_bound_encloses_samples(rng):
    q = ca.SX.sym("q", 3)
    expr = ca.vertcat(2 + ca.cos(q[1]) * ca.sin(q[0] + q[2]), 3 * ca.sin(q[0]) ** 2 - ca.cos(q[2]), q[0] * 0.5)
    bound = abs_bound(expr, q)
    assert bound[:2] == pytest.approx([3.0, 4.0])
    assert bound[2] == np.inf
    f = ca.Function("e", [q], [expr])
    for _ in range(200):
        v = np.abs(np.array(f(rng.uniform(-10, 10, 3))).ravel())
        assert np.all(v[:2] <= np.array(bound[:2]))


def _mass_matrix_bound_holds(cfg, rng):
    model = derive(cfg.arm)
    n = model.n
    M = ca.Function("M", [model.q], [ca.SX(model.J) + model.D])
    bound = np.array(abs_bound(ca.SX(model.J) + model.D, model.q)).reshape(n, n, order="F")
    for _ in range(100):
        Mv = np.array(M(rng.uniform(-np.pi, np.pi, n)))
        assert np.all(np.abs(Mv) <= bound + 1e-12)
        assert np.linalg.eigvalsh(Mv).max() <= bound.sum(axis=1).max()


def test_mass_matrix_bound(rng):
    _mass_matrix_bound_holds(schema.load(schema.preset_path("three_link")), rng)


def test_joint_task_takes_the_square_path_and_agrees(rng):
    cfg = schema.load(schema.preset_path("paper"))
    model = derive(cfg.arm)
    task = cfg.task("angle")
    law = build_law(model, task, cfg.pinv)
    assert invertible_task_matrix(law.constraint.A, model, cfg.pinv) is not None
    # an rcond the condition bound cannot clear sends the same task down the general path
    general_pinv = replace(cfg.pinv, rcond=0.5)
    assert invertible_task_matrix(law.constraint.A, model, general_pinv) is None
    assert invertible_task_matrix(law.constraint.A, model, replace(cfg.pinv, method="damped")) is None
    square = law.diagnostics()
    reference = ReferenceController(cfg.arm, task, cfg.pinv)
    for _ in range(100):
        t, x = rng.uniform(0, 10), rng.normal(size=4 * model.n)
        got = square(t, x, law.gains(), )
        names = list(law.parts)
        parts = dict(zip(names, (np.array(v).ravel() for v in got)))
        want = reference.parts(t, x)
        for key in ("u_s", "e_s", "u_f"):
            scale = max(np.abs(want[key]).max(), 1.0)
            assert np.abs(parts[key] - want[key]).max() <= 1e-10 * scale, key


def test_end_effector_task_takes_the_general_path():
    cfg = schema.load(schema.preset_path("paper"))
    model = derive(cfg.arm)
    law = build_law(model, cfg.task("ellipse"), cfg.pinv)
    assert invertible_task_matrix(law.constraint.A, model, cfg.pinv) is None
    assert not law.inverse_path


def test_header_says_which_path():
    from fjm_codegen.codegen.emit import emit_all

    cfg = schema.load(schema.preset_path("paper"))
    headers = {c.task: c.header for c in emit_all(cfg, tasks=["angle", "ellipse"])}
    assert "the slow law is inverse dynamics" in headers["angle"]
    assert "the slow law is inverse dynamics" not in headers["ellipse"]


@pytest.mark.parametrize("payload", [False, True])
def test_inverse_dynamics_matches_the_lagrangian(payload, rng):
    from fjm_codegen.model.planar import inverse_dynamics

    for cfg in (schema.load(schema.preset_path("paper")), schema.load(Path(__file__).resolve().parent / "configs" / "four_link.toml")):
        pl = ca.SX.sym("pl", 3) if payload else None
        model = derive(cfg.arm, pl)
        n = model.n
        ddq = ca.SX.sym("ddq", n)
        args = [model.q, model.dq, ddq] + ([pl] if payload else [])
        f = ca.Function("f", args, [inverse_dynamics(model, ddq),
                                    ca.mtimes(model.D, ddq) + ca.mtimes(model.C, model.dq) + model.G])
        for _ in range(100):
            values = [rng.normal(size=n) * 3 for _ in range(3)] + ([np.array([1.5, 0.1, 0.02])] if payload else [])
            got, want = (np.array(v).ravel() for v in f(*values))
            assert np.abs(got - want).max() <= 1e-12 * max(np.abs(want).max(), 1.0)


@pytest.mark.parametrize("payload", [False, True])
def test_mass_matrix_matches_the_lagrangian(payload, rng):
    from fjm_codegen.model.planar import mass_matrix

    for cfg in (schema.load(schema.preset_path("paper")), schema.load(Path(__file__).resolve().parent / "configs"
                                                                      / "four_link.toml")):
        pl = ca.SX.sym("pl", 3) if payload else None
        model = derive(cfg.arm, pl)
        args = [model.q] + ([pl] if payload else [])
        f = ca.Function("f", args, [mass_matrix(model), model.D])
        for _ in range(100):
            values = [rng.normal(size=model.n) * 3] + ([np.array([1.5, 0.1, 0.02])] if payload else [])
            got, want = (np.array(v) for v in f(*values))
            assert np.abs(got - want).max() <= 1e-12 * np.abs(want).max()


def test_panda_circle_agrees_with_the_pinocchio_reference(tmp_path):
    """examples/panda's 3-D circle (5 rows after the tool axis's reduction: the QR-preconditioned pseudo-inverse
    with its Gram solve, on a URDF with exact quarter turns), compiled, against the Pinocchio-based reference at
    1,000 verification states, a fifth of them stretched: within verify's 1e-9, before the clip within its
    budget."""
    import shutil
    import subprocess
    import sys

    from fjm_codegen.check.verify import verify_controller
    from fjm_codegen.codegen.emit import emit_controller
    from fjm_codegen.codegen.harness import compile_emitted

    import importlib.metadata

    pytest.importorskip("pinocchio")
    try:
        importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        pytest.skip("needs the panda extra (pip install '.[panda]')")
    example = Path(__file__).resolve().parent.parent / "examples" / "panda"
    shutil.copy(example / "panda.toml", tmp_path / "panda.toml")
    subprocess.run([sys.executable, str(example / "fetch_urdf.py"), "--out", str(tmp_path / "panda.urdf")],
                   check=True, capture_output=True)
    cfg = schema.load(tmp_path / "panda.toml")
    law = build_law(derive(cfg.arm), cfg.task("circle"), cfg.pinv)
    assert law.constraint.range_basis is not None and not law.inverse_path
    result = verify_controller(cfg, "circle", compile_emitted(emit_controller(law)), samples=1000, seed=3,
                               progress=False)
    assert result.passed and result.singular >= 150, result.summary()
