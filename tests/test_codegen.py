"""Generated C: golden tree, strict compilation, agreement with the reference, API guarantees."""
import math
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from fjm_codegen.codegen import emit
from fjm_codegen.codegen.harness import STRICT_CFLAGS, CompiledController, compile_emitted, compiler
from fjm_codegen.check.verify import verify_controller

ROOT = Path(__file__).resolve().parent.parent
GENERATED = ROOT / "generated"
TASKS = ["angle", "velocity", "ellipse"]


@pytest.fixture(scope="module")
def paper_tree(paper):
    return emit.render_tree(emit.emit_all(paper))


@pytest.fixture(scope="module")
def compiled():
    return {name: CompiledController(GENERATED / name) for name in TASKS}


def test_golden_tree_is_up_to_date(paper_tree):
    """generated/ holds exactly what the generator emits now (run 'fjm-codegen generate' to update)."""
    on_disk = {str(p.relative_to(GENERATED)) for p in GENERATED.rglob("fjm_*.[ch]")}
    assert on_disk == set(paper_tree)
    assert emit.stale_diff(paper_tree, GENERATED) == ""


def test_emission_is_deterministic(paper, paper_tree):
    again = emit.render_tree(emit.emit_all(paper))
    assert again == paper_tree
    text = "".join(paper_tree.values())
    assert "0.1.0" not in text and "20" + "26" not in text  # no version, no date


@pytest.mark.parametrize("name", TASKS)
def test_compiles_clean_with_strict_flags(name, tmp_path):
    src = GENERATED / name / f"fjm_{name}.c"
    cmd = [*compiler(), *STRICT_CFLAGS, "-O2", "-c", str(src), "-o", str(tmp_path / "x.o")]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr


@pytest.mark.parametrize("name", TASKS)
def test_generated_matches_reference(paper, compiled, name):
    result = verify_controller(paper, name, compiled[name], samples=10_000, seed=7)
    assert result.bad_status == 0
    assert result.singular > 1000 and result.unsaturated > 100
    assert result.max_error <= 1e-9, result.summary()


@pytest.mark.parametrize("name", TASKS)
def test_non_finite_input_gives_error_and_zero_torque(compiled, name):
    c = compiled[name]
    x = np.full(c.nx, 0.1)
    for bad in (math.nan, math.inf, -math.inf):
        for i in range(c.nx + 1):
            xi, ti = x.copy(), 0.5
            if i < c.nx:
                xi[i] = bad
            else:
                ti = bad
            status, u = c(ti, xi)
            assert status == 1 and np.all(u == 0.0)
    status, u = c(0.5, x)
    assert status == 0 and np.all(np.isfinite(u))


@pytest.mark.parametrize("name", TASKS)
def test_torque_never_exceeds_limit(paper, compiled, name, rng):
    x = rng.normal(0, 2, (2000, compiled[name].nx))
    status, u = compiled[name].batch(rng.uniform(0, 10, 2000), x)
    assert np.all(status == 0)
    assert np.all(np.abs(u) <= np.asarray(paper.arm.torque_limit))


def test_ellipse_start_is_singular_and_finite(paper, compiled):
    """At q = 0 the arm is stretched: A has rank 1 and the law relies on the pseudo-inverse."""
    from fjm_codegen.check.reference import ReferenceController

    ref = ReferenceController(paper.arm, paper.task("ellipse"), paper.pinv)
    x = np.zeros(8)
    assert np.linalg.matrix_rank(ref.parts(0.0, x)["A"]) == 1
    status, u = compiled["ellipse"](0.0, x)
    assert status == 0
    np.testing.assert_allclose(u, ref(0.0, x), rtol=1e-12, atol=1e-9)


def test_three_link_arm_generates_compiles_and_verifies(three_link):
    for name in three_link.tasks:
        [controller] = emit.emit_all(three_link, tasks=[name])
        result = verify_controller(three_link, name, compile_emitted(controller), samples=2000, seed=3)
        assert result.passed, result.summary()


def test_damped_pinv_option_verifies(paper):
    from dataclasses import replace

    cfg = replace(paper, pinv=replace(paper.pinv, method="damped", damping=0.05))
    [controller] = emit.emit_all(cfg, tasks=["ellipse"])
    assert "damped least squares, lambda = 0.05" in controller.files["ellipse/fjm_ellipse.h"]
    result = verify_controller(cfg, "ellipse", compile_emitted(controller), samples=2000, seed=4)
    assert result.passed, result.summary()


def test_harness_builds_are_isolated(paper):
    """Two builds of different code in one process must not share a dlopen handle."""
    from dataclasses import replace

    a = compile_emitted(emit.emit_all(paper, tasks=["angle"])[0])
    other = paper.with_gains("angle", slow=replace(paper.task("angle").slow, C1=-5.0))
    b = compile_emitted(emit.emit_all(other, tasks=["angle"])[0])
    x = np.array([0.19, 0.29, 0.0, 0.0, 0.19, 0.29, 0.0, 0.0])
    x[4:6] += np.array([35.7, 15.3]) / 1e4  # about the deflection the slow law asks for
    assert a.library != b.library
    assert not np.allclose(a(0.0, x)[1], b(0.0, x)[1])


def test_cc_environment_variable_is_honoured(monkeypatch, paper):
    monkeypatch.setenv("CC", "definitely-not-a-compiler")
    with pytest.raises((FileNotFoundError, OSError)):
        compile_emitted(emit.emit_all(paper, tasks=["angle"])[0])


def test_a_checkout_renders_its_own_templates(tmp_path):
    """A second checkout run from its own directory (the package on ``PYTHONPATH``, an editable install of
    another checkout also present) renders the templates beside its package, not the installed ones."""
    import shutil
    import sys

    other = tmp_path / "checkout"
    shutil.copytree(ROOT / "fjm_codegen", other / "fjm_codegen", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(ROOT / "templates", other / "templates", ignore=shutil.ignore_patterns("__pycache__"))
    code = ("import fjm_codegen.codegen.emit as e; env = e.template_environment(); "
            "print(env.get_template('controller.c.j2').filename)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=tmp_path,
                         env={**os.environ, "PYTHONPATH": str(other)})
    assert Path(out.stdout.strip()) == other / "templates" / "controller.c.j2", out.stdout
    # and this checkout's own
    assert Path(emit.template_environment().get_template("controller.c.j2").filename) == \
        ROOT / "templates" / "controller.c.j2"
