"""The generated C API: double and float builds in one image, torques before the clip,
per-joint torque limits and the control-rate guidance, each checked against the
NumPy reference (fjm_codegen.check.reference), which shares nothing with the C but the config."""
import ctypes
import re
import subprocess
import tomllib

import numpy as np
import pytest

from fjm_codegen.check.reference import ReferenceController
from fjm_codegen.check.verify import TOLERANCE, sample_states, verify_controller
from fjm_codegen.codegen import emit
from fjm_codegen.codegen.harness import (
    STRICT_CFLAGS,
    compile_emitted,
    compiler,
    controller_info,
    controller_meta,
)
from fjm_codegen.config import schema as config
from fjm_codegen.law import uk as law
from fjm_codegen import target

PAPER_TEXT = config.preset_path("paper").read_text()


def _hex(v: float, real: str) -> str:
    return float(v).hex() + ("f" if real == "float" else "")


def _rel_err(u, u_ref, limit) -> float:
    """The verify measure: max error relative to the torque, floor 1e-3 of the largest limit."""
    return float(np.max(np.abs(u - u_ref)) / max(np.max(np.abs(u_ref)), 1e-3 * max(limit)))


# ---------------------------------------------------------------- double and float in one image


def test_float_build_has_its_own_names(paper):
    [d] = emit.emit_all(paper, tasks=["ellipse"])
    [f] = emit.emit_all(paper, real="float", tasks=["ellipse"])
    assert sorted(d.files) == ["ellipse/fjm_ellipse.c", "ellipse/fjm_ellipse.h"]
    assert sorted(f.files) == ["ellipse/fjm_ellipse_f.c", "ellipse/fjm_ellipse_f.h"]
    info = controller_info(f.header)
    assert (info.task, info.stem, info.real, info.prefix) == ("ellipse", "ellipse_f", "float", "fjm_ellipse_f")
    assert "#ifndef FJM_ELLIPSE_F_H" in f.header and "#define FJM_ELLIPSE_F_N_STATE 8" in f.header
    # the old 4-tuple names what the files and symbols are built from
    assert controller_meta(f.header) == ("ellipse_f", 2, 8, "float")
    assert controller_meta(d.header) == ("ellipse", 2, 8, "double")


def test_double_and_float_builds_link_into_one_program(paper, tmp_path):
    """Both headers in one translation unit, both objects in one executable, both called."""
    builds = {real: emit.emit_all(paper, real=real, tasks=["ellipse"])[0] for real in ("double", "float")}
    for b in builds.values():
        target.write_sources(b, tmp_path)
    src = tmp_path / "ellipse"
    cases = target.make_cases(paper, "ellipse", "float", 12, seed=11)  # float-representable states
    rows = "\n".join("    { %s, { %s } }," % (_hex(cases.t[k], "double"), ", ".join(_hex(v, "double") for v in cases.x[k]))
                     for k in range(len(cases.t)))
    main = tmp_path / "both.c"
    main.write_text(f"""#include <stdio.h>
#include "fjm_ellipse.h"
#include "fjm_ellipse_f.h"

typedef struct {{ double t; double x[FJM_ELLIPSE_N_STATE]; }} case_t;
static const case_t cases[] = {{
{rows}
}};

int main(void)
{{
    size_t k;
    int i;
    for (k = 0; k < sizeof cases / sizeof cases[0]; ++k) {{
        double u[FJM_ELLIPSE_N_LINKS];
        float xf[FJM_ELLIPSE_F_N_STATE], uf[FJM_ELLIPSE_F_N_LINKS];
        int sd, sf;
        for (i = 0; i < FJM_ELLIPSE_F_N_STATE; ++i) {{
            xf[i] = (float)cases[k].x[i];
        }}
        sd = fjm_ellipse_control(cases[k].t, cases[k].x, u);
        sf = fjm_ellipse_f_control((float)cases[k].t, xf, uf);
        printf("%d %d", sd, sf);
        for (i = 0; i < FJM_ELLIPSE_N_LINKS; ++i) {{
            printf(" %a %a", u[i], (double)uf[i]);
        }}
        printf("\\n");
    }}
    return 0;
}}
""")
    objects = []
    for real, b in builds.items():
        obj = tmp_path / f"{b.stem}.o"
        flags = target.FLOAT_CFLAGS if real == "float" else ()
        proc = subprocess.run([*compiler(), *STRICT_CFLAGS, *flags, "-O2", "-c", str(src / f"fjm_{b.stem}.c"),
                               "-o", str(obj)], capture_output=True, text=True)
        assert proc.returncode == 0 and proc.stderr == "", proc.stderr
        objects.append(str(obj))
    exe = tmp_path / "both"
    proc = subprocess.run([*compiler(), *STRICT_CFLAGS, "-O2", f"-I{src}", str(main), *objects, "-o", str(exe),
                           "-lm"], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.splitlines()
    assert len(out) == len(cases.t)
    ref_d = ReferenceController(paper.arm, paper.task("ellipse"), paper.pinv)
    for k, line in enumerate(out):
        parts = line.split()
        assert parts[:2] == ["0", "0"], line
        vals = [float.fromhex(v) for v in parts[2:]]
        u_d, u_f = np.array(vals[0::2]), np.array(vals[1::2])
        # double: the verify tolerance against the reference with the configured cutoff
        assert _rel_err(u_d, ref_d(cases.t[k], cases.x[k]), paper.arm.torque_limit) <= TOLERANCE
        # float: within its error budget (docs/target.md) of the reference with the float cutoff
        assert np.all(np.abs(u_f - cases.u_ref[k]) <= cases.tol[k]), (k, u_f, cases.u_ref[k], cases.tol[k])


# ---------------------------------------------------------------- torques before the clip


@pytest.fixture(scope="module")
def ellipse(paper):
    return compile_emitted(emit.emit_all(paper, tasks=["ellipse"])[0])


def _well_conditioned(parts, pinv, bound=1e3) -> bool:
    sv = np.linalg.svd(parts["Phi"], compute_uv=False)
    kept = sv[sv > pinv.rcond * sv[0]]
    return sv[0] / kept.min() <= bound


def test_control_raw_matches_the_reference(paper, ellipse):
    """u_raw = u_s + u_f before the clip, against the reference at 3000 verification states."""
    ref = ReferenceController(paper.arm, paper.task("ellipse"), paper.pinv)
    t, x, _ = sample_states(ref, 3000, np.random.default_rng(21))
    status, u, u_raw = ellipse.batch_raw(t, x)
    status_plain, u_plain = ellipse.batch(t, x)
    assert np.all(status == 0) and np.array_equal(status, status_plain)
    assert np.array_equal(u, u_plain)  # _control_raw returns the same u as _control
    limit = np.asarray(paper.arm.torque_limit)
    assert np.array_equal(u, np.clip(u_raw, -limit, limit))  # u is exactly the clipped u_raw
    errors, saturated = [], 0
    for i in range(len(t)):
        parts = ref.parts(t[i], x[i])
        if not _well_conditioned(parts, paper.pinv):
            continue  # near a singular pose u_raw is as ill-conditioned as the pseudo-inverse
        scale = max(np.max(np.abs(parts["u_raw"])), 1e-3 * limit.max())
        errors.append(np.max(np.abs(u_raw[i] - parts["u_raw"])) / scale)
        saturated += bool(np.any(np.abs(parts["u_raw"]) > limit))
    assert len(errors) > 2000
    assert saturated > 100  # where u alone says only "at the limit", u_raw says by how much
    assert max(errors) <= TOLERANCE, max(errors)


def test_control_raw_zeroes_both_outputs_on_errors(ellipse):
    ptr = ctypes.POINTER(ctypes.c_double)
    cases = [(np.nan, np.full(8, 0.1)), (0.5, np.array([0.1, np.inf, 0, 0, 0, 0, 0, 0])),
             (0.5, np.where(np.arange(8) % 2, -1e200, 1e200))]  # the last overflows inside the law
    for (t, x), expected in zip(cases, (1, 1, 2)):
        x = np.ascontiguousarray(x, dtype=float)
        u, u_raw = np.full(2, 7.0), np.full(2, 7.0)
        status = ellipse._control_raw(t, x.ctypes.data_as(ptr), u.ctypes.data_as(ptr), u_raw.ctypes.data_as(ptr))
        assert status == expected
        assert np.all(u == 0.0) and np.all(u_raw == 0.0)


def test_verify_compares_u_raw(paper, ellipse):
    result = verify_controller(paper, "ellipse", ellipse, samples=1000, seed=5)
    assert result.passed and result.max_error_raw is not None and result.raw_budget_used <= 1.0
    assert "before the clip" in result.summary()


def test_float_control_raw_is_consistent(paper):
    c = compile_emitted(emit.emit_all(paper, real="float", tasks=["angle"])[0])
    assert c.has_raw
    cases = target.make_cases(paper, "angle", "float", 50, seed=2)
    status, u, u_raw = c.batch_raw(cases.t, cases.x)
    assert np.all(status == 0)
    limit = np.asarray(paper.arm.torque_limit, dtype=np.float32)
    assert np.array_equal(u, np.clip(u_raw, -limit, limit).astype(float))
    assert np.array_equal(u, c.batch(cases.t, cases.x)[1])


# ---------------------------------------------------------------- per-joint torque limits


def _with_limit(text: str) -> config.Config:
    return config.from_dict(tomllib.loads(PAPER_TEXT.replace("torque_limit  = 1000.0", f"torque_limit = {text}")))


def test_torque_limit_is_always_a_tuple_per_joint(paper):
    assert paper.arm.torque_limit == (1000.0, 1000.0)
    assert _with_limit("250").arm.torque_limit == (250.0, 250.0)
    assert _with_limit("[300.0, 150]").arm.torque_limit == (300.0, 150.0)
    arm = config.Arm(mass=(1.0,) * 3, length=(1.0,) * 3, com=(0.5,) * 3, inertia=(1.0,) * 3,
                     motor_inertia=(1.0,) * 3, stiffness=(1e3,) * 3, torque_limit=40)
    assert arm.torque_limit == (40.0, 40.0, 40.0) and arm.max_torque_limit == 40.0


@pytest.mark.parametrize("text, where, message", [
    ("[1000.0]", "arm.torque_limit", "has 1 values but arm.mass has 2"),
    ("[1000.0, 0.0]", "arm.torque_limit[1]", "must be positive, got 0"),
    ("[-1.0, 1000.0]", "arm.torque_limit[0]", "must be positive, got -1"),
    ('[1000.0, "500"]', "arm.torque_limit[1]", "must be a number"),
    ('"1000"', "arm.torque_limit", "must be a number or a list"),
])
def test_bad_torque_limit_lists(text, where, message):
    with pytest.raises(config.ConfigError) as err:
        _with_limit(text)
    assert err.value.where == where and message in str(err.value)


def test_per_joint_limits_in_law_header_and_c(tmp_path):
    """Joint 1 limited to 150 N m, joint 0 to 300: the C clips each joint to its own limit."""
    cfg = _with_limit("[300.0, 150.0]")
    [c] = emit.emit_all(cfg, tasks=["ellipse"])
    h = c.header
    assert "#define FJM_ELLIPSE_TORQUE_LIMIT 300.0\n" in h
    assert "#define FJM_ELLIPSE_TORQUE_LIMIT_0 300.0\n" in h and "#define FJM_ELLIPSE_TORQUE_LIMIT_1 150.0\n" in h
    assert "|u_i| <= 300, 150 (joint by joint)" in h
    assert controller_info(h).torque_limits == (300.0, 150.0)
    compiled = compile_emitted(c)
    ref = ReferenceController(cfg.arm, cfg.task("ellipse"), cfg.pinv)
    rng = np.random.default_rng(8)
    t, x, singular = sample_states(ref, 2000, rng)
    # plus broad states with motor deflections of up to +-500 N m: both joints across their limits
    # (about one in a thousand has joint 1 clipped and joint 0 between the limits, so draw 8000)
    q, dq = rng.uniform(-np.pi, np.pi, (8000, 2)), rng.uniform(-2.0, 2.0, (8000, 2))
    broad = np.hstack([q, dq, q + rng.uniform(-0.05, 0.05, (8000, 2)), dq + rng.uniform(-2.0, 2.0, (8000, 2))])
    t, x = np.concatenate([t, rng.uniform(0.0, 10.0, 8000)]), np.vstack([x, broad])
    status, u, u_raw = compiled.batch_raw(t, x)
    assert np.all(status == 0)
    assert np.abs(u[:, 0]).max() == 300.0 and np.abs(u[:, 1]).max() == 150.0
    # joint 1 is held at 150 while joint 0 is free between 150 and 300: a per-joint clip, not a common one
    assert np.any((np.abs(u[:, 1]) == 150.0) & (np.abs(u[:, 0]) > 150.0) & (np.abs(u[:, 0]) < 300.0))
    u_ref = ref(t, x)  # the reference takes the batch at once
    errors = [_rel_err(u[i], u_ref[i], cfg.arm.torque_limit) for i in range(len(t))]
    assert max(errors) <= TOLERANCE
    result = verify_controller(cfg, "ellipse", compiled, samples=500, seed=1)
    assert result.passed, result.summary()


def test_equal_per_joint_limits_emit_what_one_number_emits(paper):
    """A list of equal limits is the scalar broadcast: the same files, byte for byte."""
    from dataclasses import replace

    same = emit.render_tree(emit.emit_all(replace(_with_limit("[1000.0, 1000.0]"), source=paper.source)))
    assert same == emit.render_tree(emit.emit_all(paper))


# ---------------------------------------------------------------- control-rate guidance


def _fast_loop_eigenvalues(cfg: config.Config, task: str) -> np.ndarray:
    """Eigenvalues of the fast loop, from the reference law and the motor equation alone.

    With the links frozen (the singular-perturbation limit), J q_m'' = u - e and
    e = K (q_m - q), so e'' = K J^-1 (u(e, e') - e). u_raw is affine in q_m and
    q_m', so difference quotients give its derivatives exactly.
    """
    ref = ReferenceController(cfg.arm, cfg.task(task), cfg.pinv)
    n = cfg.arm.n
    K, J = np.diag(cfg.arm.stiffness), np.diag(cfg.arm.motor_inertia)
    x0 = np.array([0.3, -0.4, 0.2, 0.1, 0.3, -0.4, 0.2, 0.1])
    base = ref.parts(0.7, x0)["u_raw"]
    du_dqm, du_ddqm = np.zeros((n, n)), np.zeros((n, n))
    for j in range(n):
        for offset, out in ((2 * n, du_dqm), (3 * n, du_ddqm)):
            x = x0.copy()
            x[offset + j] += 1e-6
            out[:, j] = (ref.parts(0.7, x)["u_raw"] - base) / 1e-6
    du_de, du_dde = du_dqm @ np.linalg.inv(K), du_ddqm @ np.linalg.inv(K)
    KJ = K @ np.linalg.inv(J)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [KJ @ (du_de - np.eye(n)), KJ @ du_dde]])
    return np.sort(np.linalg.eigvals(A).real)


def test_rate_guidance_poles_are_the_fast_loops(paper):
    guide = law.rate_guidance(paper.arm, paper.task("ellipse").fast)
    assert guide.poles == pytest.approx((-1000.0, -10000.0), rel=1e-12)
    eig = _fast_loop_eigenvalues(paper, "ellipse")
    np.testing.assert_allclose(eig, [-10000, -10000, -1000, -1000], rtol=1e-4)
    assert guide.min_rate == pytest.approx(10000.0) and guide.bound == law.RATE_BOUND
    assert guide.supports(10000.0) and not guide.supports(5000.0)


def test_rate_guidance_with_other_gains_and_stiffness(paper):
    from dataclasses import replace

    arm = replace(paper.arm, stiffness=(2500.0, 4000.0))
    cfg = replace(paper.with_gains("angle", fast=config.Gains(k=20.0, C1=-60.0)), arm=arm)
    guide = law.rate_guidance(cfg.arm, cfg.task("angle").fast)
    eig = _fast_loop_eigenvalues(cfg, "angle")
    # the fast law places the same poles for every joint, with mu = 1/min K
    np.testing.assert_allclose(eig, sorted([*guide.poles] * 2), rtol=1e-4)
    assert guide.min_rate == pytest.approx(60.0 * 50.0 / law.RATE_BOUND)


def test_header_and_generate_state_the_rate(paper, tmp_path, capsys):
    from fjm_codegen.cli.main import main

    [c] = emit.emit_all(paper, tasks=["velocity"])
    assert re.search(r"fast-loop poles: -1000, -10000 rad/s .*mu = 1/min K = 0\.0001\)", c.header)
    assert "control rate: at least 10000 Hz, from |lambda_max| T <= 1 (T the control period)" in c.header
    assert "#define FJM_VELOCITY_MIN_RATE_HZ 10000.0\n" in c.header
    assert controller_info(c.header).min_rate == 10000.0
    assert main(["generate", "--task", "velocity", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "fast-loop poles -1000, -10000 rad/s" in out and "control rate >= 10000 Hz (|lambda_max| T <= 1)" in out
