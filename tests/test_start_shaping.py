"""A start far off the path: ``approach_speed``, ``approach_acceleration``, ``[pinv] singular_damping``.

The constraint's ``c`` and ``b`` (CasADi, by AD) are compared with the NumPy reference's hand-derived
ones and with the documented formula; the damped pseudo-inverse with NumPy's SVD; the compiled stateful
controller is run from the paper's hanging start through the ``fci`` loop on the nominal plant and on
perturbed plants (peak torque and steady error); the robust tuner's ``--torque-bound`` and the shaping it
writes are driven through the command line; every bad value exits 2 with one line (docs/bad_input.md).
"""
from __future__ import annotations

import csv
import tomllib
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from fjm_codegen.check import reference
from fjm_codegen.cli import main as cli
from fjm_codegen.config.schema import ConfigError, PinvOptions, from_dict, preset_path
from fjm_codegen.law.pinv import constant_pseudo_inverse, pinv_apply
from fjm_codegen.model.constraints import servo_constraint
from fjm_codegen.model.planar import derive

ROOT = Path(__file__).resolve().parent.parent
PAPER = preset_path("paper").read_text()
ELLIPSE = 'y_d  = "-0.6*cos(t)"\n'
ANGLE = 'q_d  = ["0.2", "0.3"]\n'

#: The robust fci controller of docs/robustness.md (its gains), with the shaping the robust tuner writes.
ROBUST_GAINS = ("slow = { k = 5.0, C1 = -20.0 }\nfast = { k = 10.0, C1 = -100.0 }\n",
                "slow = { k = 48.7053, C1 = -89.9834 }\nfast = { k = 1.64844, C1 = -4.17404 }\n")
SHAPING = "approach_speed = 1.0\napproach_acceleration = 10.0\n"
DAMPING = "singular_damping = 0.1\nsingular_band = 0.15\n"


def edit(task: str = "", pinv: str = "", angle: str = "", text: str = PAPER) -> str:
    """The preset with ``task`` lines added to the ellipse, ``angle`` to the angle task, ``pinv`` to [pinv]."""
    assert ELLIPSE in text and ANGLE in text and "[pinv]\n" in text
    return (text.replace(ELLIPSE, ELLIPSE + task, 1).replace(ANGLE, ANGLE + angle, 1)
            .replace("[pinv]\n", "[pinv]\n" + pinv, 1))


def robust_text(task: str = SHAPING, pinv: str = DAMPING) -> str:
    i = PAPER.index("[task.ellipse]")
    head, tail = PAPER[:i], PAPER[i:]
    return edit(task, pinv, text=head + tail.replace(*ROBUST_GAINS, 1))


# ---------------------------------------------------------------- the constraint


def _constraint_numbers(text: str, task: str, states: int = 200, seed: int = 1):
    cfg = from_dict(tomllib.loads(text))
    t_obj = cfg.task(task)
    model = derive(cfg.arm)
    t = ca.SX.sym("t")
    con = servo_constraint(t_obj, model, t, t_obj.slow.k)
    f = ca.Function("f", [t, model.q, model.dq], [con.c, con.b, con.phi])
    ref = reference.ReferenceTask(cfg.arm, t_obj)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(states):
        tk, q, dq = rng.uniform(0, 10), rng.uniform(-3, 3, 2), rng.uniform(-3, 3, 2)
        c, b, phi = (np.array(v, dtype=float).ravel() for v in f(tk, q, dq))
        A, b_ref, z_ref, _ = ref.evaluate(tk, q, dq, t_obj.slow.k)
        out.append((tk, q, dq, c, b, phi, b_ref, z_ref))
    return cfg, t_obj, out


@pytest.mark.parametrize("task, speed", [("ellipse", 0.7), ("angle", 0.4)])
def test_bounded_feedback_against_the_hand_derived_reference(task, speed):
    """c, b by AD against the reference's hand-derived g(e), (dg/de) e': 1e-11 relative; |g| <= V."""
    line = f"approach_speed = {speed}\n"
    text = edit(task=line) if task == "ellipse" else edit(angle=line)
    cfg, t_obj, rows = _constraint_numbers(text, task)
    ref = reference.ReferenceTask(cfg.arm, t_obj)
    k = t_obj.slow.k
    worst_b = worst_z = 0.0
    for tk, q, dq, c, b, phi, b_ref, z_ref in rows:
        worst_b = max(worst_b, np.max(np.abs(b - b_ref)) / max(1.0, np.max(np.abs(b_ref))))
        worst_z = max(worst_z, np.max(np.abs(phi - z_ref)) / max(1.0, np.max(np.abs(z_ref))))
        p_d, dp_d, _ = ref.desired(tk)
        actual = reference.end_effector(cfg.arm, q)[:2] if task == "ellipse" else q
        g = c - dp_d  # the feedback
        e = p_d - actual
        assert np.linalg.norm(g) <= min(speed, k * np.linalg.norm(e)) * (1 + 1e-12)
        assert abs(np.dot(g, e) - np.linalg.norm(g) * np.linalg.norm(e)) <= 1e-9 * np.linalg.norm(e)  # along e
    assert worst_b < 1e-11 and worst_z < 1e-12, (worst_b, worst_z)


def test_bounded_feedback_is_eq58_to_first_order():
    """At |e| = 1e-5 m the feedback differs from k e by (k |e| / V)^2 / 2 relative (1.25e-7 with k = 50, V = 1)."""
    from fjm_codegen.model.constraints import bounded_feedback

    e = ca.SX.sym("e", 2)
    g = ca.Function("g", [e], [bounded_feedback(50.0, e, 1.0)])
    for direction in ([1.0, 0.0], [0.6, -0.8]):
        ev = 1e-5 * np.array(direction)
        rel = np.linalg.norm(np.array(g(ev)).ravel() - 50.0 * ev) / np.linalg.norm(50.0 * ev)
        assert rel == pytest.approx(1.25e-7, rel=1e-6)
    far = np.array(g(np.array([0.0, 0.6]))).ravel()
    assert np.linalg.norm(far) == pytest.approx(1.0 / np.sqrt(1 + 30.0 ** -2), rel=1e-12)  # 30 m/s asked: ~1


def test_absent_keys_build_the_published_constraint():
    """Without the keys the constraint is eq. (58) (the generated tree itself is checked by generate --check)."""
    _, _, rows = _constraint_numbers(PAPER, "ellipse", states=20)
    for *_, b, phi, b_ref, z_ref in rows:
        np.testing.assert_allclose(phi, z_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(b, b_ref, rtol=1e-11, atol=1e-11)


# ---------------------------------------------------------------- the pseudo-inverse


def test_singular_damping_against_numpy_svd():
    """pinv_apply (SX, 2 rows) and constant_pseudo_inverse against sigma / (sigma^2 + lambda^2) by NumPy's SVD;
    above the band, Moore-Penrose exactly."""
    opts = PinvOptions(singular_damping=0.1, singular_band=0.15)
    X = ca.SX.sym("X", 2, 4)
    y = ca.SX.sym("y", 2)
    f = ca.Function("f", [X, y], [pinv_apply(X, y, opts)])
    rng = np.random.default_rng(3)
    for ratio in (0.0, 1e-6, 0.01, 0.08, 0.149, 0.151, 0.5, 1.0):
        U, _ = np.linalg.qr(rng.normal(size=(2, 2)))
        V, _ = np.linalg.qr(rng.normal(size=(4, 2)))
        s = np.array([2.0, 2.0 * ratio])
        Phi = U @ np.diag(s) @ V.T
        lam = 0.1 * s[0] * max(0.0, 1 - (s[1] / (0.15 * s[0])) ** 2)
        inv = [1 / s[0], s[1] / (s[1] ** 2 + lam ** 2) if s[1] > 1e-10 * s[0] else 0.0]
        expected = V @ np.diag(inv) @ U.T
        vec = rng.normal(size=2)
        np.testing.assert_allclose(np.array(f(Phi, vec)).ravel(), expected @ vec, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(constant_pseudo_inverse(Phi, opts), expected, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(reference._pinv(Phi, opts), expected, rtol=1e-9, atol=1e-12)
        if ratio > 0.15:
            np.testing.assert_allclose(expected, np.linalg.pinv(Phi), rtol=1e-12)
    # the gain of the damped direction is at most 1 / (2 lambda0 sigma_max)
    Phi = np.diag([2.0, 1e-4]) @ np.eye(2, 4)
    assert np.linalg.norm(constant_pseudo_inverse(Phi, opts), 2) <= max(0.5, 1 / (2 * 0.1 * 2.0 * 0.99))


def test_verify_passes_with_the_shaping(tmp_path, capsys):
    """generate + verify of the shaped ellipse: the compiled C against the independent reference."""
    cfg = tmp_path / "c.toml"
    cfg.write_text(robust_text())
    out = tmp_path / "gen"
    assert cli.main(["generate", "--config", str(cfg), "--task", "ellipse", "--out", str(out)]) == 0
    assert cli.main(["verify", "--config", str(cfg), "--task", "ellipse", "--dir", str(out),
                     "--samples", "2000"]) == 0
    assert "PASS ellipse" in capsys.readouterr().out


PAPER_GAINS = "slow = { k = 5.0, C1 = -20.0 }\nfast = { k = 10.0, C1 = -100.0 }\n"
#: The random-walk robust controllers of docs/robustness.md (``--disturbance-models constant``, corrected fast
#: law): with these gains ``C1 z`` bends within
#: 1e-3 rad of q, and their verification disagreed by 7 (fci) and 1.4e-4 (mcu) relative when the reference
#: took the slow-torque rate by a stencil through the shaping.
TUNED = {
    "fci": "slow = { k = 47.24370448, C1 = -325.340056 }\nfast = { k = 1.338884703, C1 = -1.205278503 }\n",
    "mcu": "slow = { k = 119.9026884, C1 = -562.0928953 }\nfast = { k = 13.17592199, C1 = -6.558066096 }\n",
}


@pytest.mark.parametrize("loop", sorted(TUNED))
def test_verify_passes_with_the_shaping_and_the_corrected_law(loop, tmp_path, capsys):
    """The corrected law differentiates e_s through the shaping: the compiled C's rate (AD) against the
    reference's (stencils with the feedback held, the shaping's derivative written out, z' = A q'' - b),
    1e-8 relative."""
    i = PAPER.index("[task.ellipse]")
    tuned = TUNED[loop] + 'fast_law = "corrected"\n'
    text = edit(SHAPING, DAMPING, text=PAPER[:i] + PAPER[i:].replace(PAPER_GAINS, tuned, 1))
    assert tuned in text
    cfg = tmp_path / "c.toml"
    cfg.write_text(text)
    out = tmp_path / "gen"
    assert cli.main(["generate", "--config", str(cfg), "--task", "ellipse", "--out", str(out)]) == 0
    assert cli.main(["verify", "--config", str(cfg), "--task", "ellipse", "--dir", str(out),
                     "--samples", "2000"]) == 0
    assert "PASS ellipse" in capsys.readouterr().out
    # verify allows the reference's own error estimate on top of its tolerance: not a wide door here
    from fjm_codegen.check.verify import sample_states

    config = from_dict(tomllib.loads(text))
    ref = reference.ReferenceController(config.arm, config.task("ellipse"), config.pinv)
    t, x, _ = sample_states(ref, 2000, np.random.default_rng(5), progress=False)
    parts = ref.parts(t, x)
    scale = np.maximum(np.max(np.abs(parts["u_raw"]), axis=-1), 1.0)
    assert np.max(np.max(parts["u_uncertainty"], axis=-1) / scale) < 1e-8


@pytest.mark.parametrize("pinv, inverse", [("", True), (DAMPING, False)])
def test_verify_passes_on_a_joint_task(pinv, inverse, tmp_path, capsys):
    """The joint-angle task with both approach keys: on the inverse-dynamics path (A = I, no damping) and, with
    the damping near a singularity, on the general path; the compiled C against the reference."""
    cfg = tmp_path / "c.toml"
    cfg.write_text(edit(angle="approach_speed = 0.5\napproach_acceleration = 3.0\n", pinv=pinv))
    out = tmp_path / "gen"
    assert cli.main(["generate", "--config", str(cfg), "--task", "angle", "--out", str(out)]) == 0
    header = next((out / "angle").glob("*.h")).read_text()
    assert ("the slow law is inverse dynamics" in header) == inverse
    assert "approach speed 0.5 rad/s" in header and "approach acceleration 3 rad/s^2" in header
    assert cli.main(["verify", "--config", str(cfg), "--task", "angle", "--dir", str(out), "--samples", "2000"]) == 0
    assert "PASS angle" in capsys.readouterr().out


# ---------------------------------------------------------------- the compiled controller from the hanging start


def _run(cfg: Path, tmp_path: Path, extra=()) -> dict:
    out = tmp_path / f"run{len(list(tmp_path.iterdir()))}.csv"
    code = cli.main(["simulate", "--config", str(cfg), "--task", "ellipse", "--loop", "fci", "--horizon", "10",
                     "--out", str(out), *extra])
    assert code == 0
    with out.open() as fh:
        rows = list(csv.DictReader(fh))
    t = np.array([float(r["t"]) for r in rows])
    u = np.array([[abs(float(r["u_1"])), abs(float(r["u_2"]))] for r in rows]).max(axis=1)
    err = np.array([float(r["error"]) for r in rows])
    return {"peak": float(u.max()), "steady": float(err[t >= 5].max()), "q": float(rows[0]["q_link_2"])}


def test_hanging_start_under_150_nm(tmp_path):
    """The robust fci gains from q = 0 through the fci loop: 1000 N m as published; with the shaping <= 150 N m
    on the nominal plant and two perturbed plants, the steady error as published within 10 %."""
    plain, shaped = tmp_path / "plain.toml", tmp_path / "shaped.toml"
    plain.write_text(robust_text("", ""))
    shaped.write_text(robust_text())
    before = _run(plain, tmp_path)
    after = _run(shaped, tmp_path)
    assert before["q"] == 0.0 and after["q"] == 0.0  # from rest hanging straight down
    assert before["peak"] >= 999.0
    assert after["peak"] <= 150.0, after
    assert after["steady"] <= 1.1 * before["steady"] and after["steady"] <= 5e-5, (before, after)
    for seed in (1000, 1001):
        run = _run(shaped, tmp_path, ["--plant-sample", str(seed)])
        assert run["peak"] <= 150.0 and run["steady"] <= 2e-4, (seed, run)


# ---------------------------------------------------------------- the robust tuner


def test_robust_tune_writes_the_shaping_and_keeps_the_torque_bound(tmp_path, capsys):
    """A small robust tune with --torque-bound 150: every feasible candidate stays under it, one above it is
    infeasible for that reason, and the config written carries the shaping and builds a controller whose run
    stays under the bound."""
    src = tmp_path / "src.toml"
    src.write_text(robust_text("", ""))
    out, log = tmp_path / "robust.toml", tmp_path / "log.csv"
    code = cli.main(["tune", "--config", str(src), "--task", "ellipse", "--loop", "fci", "--monte-carlo", "2",
                     "--grid", "2", "--max-evaluations", "0", "--no-delay-cases", "--fast-law", "paper",
                     "--torque-bound", "150", "--nominal-error", "inf", "--out", str(out), "--log", str(log),
                     "--quiet"])
    assert code == 0
    text = capsys.readouterr().out
    assert "every run's peak torque at most 150 N m" in text
    with log.open() as fh:
        rows = list(csv.DictReader(fh))
    feasible = [r for r in rows if r["feasible"] == "1"]
    assert feasible and all(float(r["peak_torque"]) <= 150.0 for r in feasible)
    above = [r for r in rows if r["reason"].startswith("peak torque")]
    assert all(float(r["peak_torque"]) > 150.0 and r["feasible"] == "0" for r in above)
    cfg = tomllib.loads(out.read_text())
    assert cfg["task"]["ellipse"]["approach_speed"] == 1.0
    assert cfg["task"]["ellipse"]["approach_acceleration"] == 10.0
    assert cfg["pinv"]["singular_damping"] == 0.1 and cfg["pinv"]["singular_band"] == 0.15
    run = _run(out, tmp_path)
    assert run["peak"] <= 150.0


# ---------------------------------------------------------------- bad input

BAD_CONFIG = [
    ("approach_speed_zero", edit(task="approach_speed = 0.0\n"),
     "task.ellipse.approach_speed: must be a positive speed in m/s, got 0"),
    ("approach_speed_negative", edit(angle="approach_speed = -1\n"),
     "task.angle.approach_speed: must be a positive speed in rad/s, got -1"),
    ("approach_speed_string", edit(task='approach_speed = "1 m/s"\n'),
     "task.ellipse.approach_speed: must be a number, got '1 m/s'"),
    ("approach_speed_nan", edit(task="approach_speed = nan\n"), "task.ellipse.approach_speed: must be finite"),
    ("approach_speed_joint_velocity", PAPER.replace('dq_d = ["-sin(t)", "cos(t)"]\n',
                                                    'dq_d = ["-sin(t)", "cos(t)"]\napproach_speed = 1.0\n'),
     "task.velocity.approach_speed: a joint_velocity task has no feedback k e to bound (only end_effector and "
     "joint_angle tasks take it)"),
    ("approach_acceleration_zero", edit(task="approach_acceleration = 0\n"),
     "task.ellipse.approach_acceleration: must be a positive acceleration in m/s^2, got 0"),
    ("approach_acceleration_bool", edit(task="approach_acceleration = true\n"),
     "task.ellipse.approach_acceleration: must be a number, got True"),
    ("singular_damping_zero", edit(pinv="singular_damping = 0.0\n"),
     "pinv.singular_damping: must lie in (0, 1] (a fraction of sigma_max), got 0"),
    ("singular_damping_above_one", edit(pinv="singular_damping = 2.0\n"),
     "pinv.singular_damping: must lie in (0, 1] (a fraction of sigma_max), got 2"),
    ("singular_band_one", edit(pinv="singular_band = 1.0\n"),
     "pinv.singular_band: must lie in (rcond, 1) (a fraction of sigma_max), got 1"),
    ("singular_band_string", edit(pinv='singular_band = "0.15"\n'),
     "pinv.singular_band: must be a number, got '0.15'"),
    ("singular_damping_with_damped", edit(pinv="singular_damping = 0.1\n").replace('method = "svd"',
                                                                                  'method = "damped"', 1),
     'pinv.singular_damping: damps the svd method near a singularity; "damped" already damps everywhere'),
]


def _assert_one_line(code, err, text):
    lines = err.strip().splitlines()
    assert code == 2, err
    assert lines == [f"fjm-codegen: error: {text}"], err


@pytest.mark.parametrize("case, text, message", BAD_CONFIG, ids=[c[0] for c in BAD_CONFIG])
def test_bad_config(case, text, message, tmp_path, capsys):
    assert text != PAPER
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    out = tmp_path / "gen"
    capsys.readouterr()
    code = cli.main(["generate", "--config", str(cfg), "--out", str(out)])
    _assert_one_line(code, capsys.readouterr().err, message)
    assert not out.exists()
    with pytest.raises(ConfigError):
        from_dict(tomllib.loads(text))


BAD_OPTIONS = [
    ("tune_torque_bound_zero", ["tune", "--loop", "fci", "--monte-carlo", "2", "--torque-bound", "0"],
     "--torque-bound: must be a positive number of N m, a share of each joint's limit such as 15%, or none, got 0"),
    ("tune_torque_bound_nan", ["tune", "--loop", "fci", "--monte-carlo", "2", "--torque-bound", "nan"],
     "--torque-bound: must be a positive number of N m, a share of each joint's limit such as 15%, or none, got nan"),
    ("tune_torque_bound_share_above_100", ["tune", "--loop", "fci", "--monte-carlo", "2", "--torque-bound", "150%"],
     "--torque-bound: must be a positive number of N m, a share of each joint's limit such as 15%, or none, got 150%"),
    ("tune_torque_bound_share_zero", ["tune", "--loop", "fci", "--monte-carlo", "2", "--torque-bound", "0%"],
     "--torque-bound: must be a positive number of N m, a share of each joint's limit such as 15%, or none, got 0%"),
    ("tune_torque_bound_text", ["tune", "--loop", "fci", "--monte-carlo", "2", "--torque-bound", "lots"],
     "--torque-bound: must be a positive number of N m, a share of each joint's limit such as 15%, or none, got 'lots'"),
    ("tune_torque_bound_without_monte_carlo", ["tune", "--loop", "fci", "--torque-bound", "150"],
     "--torque-bound/--no-start-shaping: only with --monte-carlo N (robust tuning)"),
    ("tune_no_start_shaping_without_monte_carlo", ["tune", "--loop", "fci", "--no-start-shaping"],
     "--torque-bound/--no-start-shaping: only with --monte-carlo N (robust tuning)"),
    ("tune_disturbance_models_unknown", ["tune", "--loop", "fci", "--monte-carlo", "2", "--disturbance-models",
                                         "constant,parabola"],
     "--disturbance-models: each must be one of constant, ramp, link_ramp, got 'parabola'"),
    ("tune_disturbance_models_without_monte_carlo", ["tune", "--loop", "fci", "--disturbance-models", "link_ramp"],
     "--disturbance-models: only with --monte-carlo N (robust tuning)"),
    ("tune_friction_windows_short", ["tune", "--loop", "fci", "--monte-carlo", "2", "--friction-windows",
                                     "0.1,0.001"],
     "--friction-windows: each must lie in [0.002, 10] s (two periods to 10 s), got 0.001"),
    ("tune_friction_windows_text", ["tune", "--loop", "fci", "--monte-carlo", "2", "--friction-windows", "0.1,x"],
     "--friction-windows: expected W1,W2 (s), got '0.1,x'"),
    ("tune_friction_windows_nan", ["tune", "--loop", "fci", "--monte-carlo", "2", "--friction-windows", "nan"],
     "--friction-windows: expected finite windows W1,W2 (s), got 'nan'"),
    ("tune_friction_windows_without_monte_carlo", ["tune", "--loop", "fci", "--friction-windows", "0.1"],
     "--friction-windows: only with --monte-carlo N (robust tuning)"),
]


@pytest.mark.parametrize("case, argv, message", BAD_OPTIONS, ids=[c[0] for c in BAD_OPTIONS])
def test_bad_options(case, argv, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    code = cli.main(argv)
    _assert_one_line(code, capsys.readouterr().err, message)
    assert list(tmp_path.iterdir()) == []


def test_every_case_is_listed_in_bad_input_md():
    doc = (ROOT / "docs" / "bad_input.md").read_text()
    section = doc[doc.index("## Start-up shaping"):]
    for case, _, message in BAD_CONFIG + BAD_OPTIONS:
        assert f"`{case}`" in section, case
        assert message.replace("|", "\\|") in section, case
    assert f"{len(BAD_CONFIG)} config cases and {len(BAD_OPTIONS)} option cases" in section
