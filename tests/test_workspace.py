"""Reachability of end-effector references (fjm_codegen/model/workspace.py) and the generate warning.

Every expected exit time, radius and distance below is worked out by hand in
closed form (in the comments) and compared with a stated tolerance; the
workspace radii are compared with a brute-force sampling of joint angles.
"""
import math
import subprocess
import sys

import numpy as np
import pytest

from fjm_codegen.config import schema as config
from fjm_codegen.model.workspace import WINDOW, check_config, check_reachability, workspace_radii

GAINS = 'slow = { k = 5.0, C1 = -20.0 }\nfast = { k = 10.0, C1 = -100.0 }\n'
T_TOL = 1e-6  # s, on exit times (the search bisects to about 1e-12 s)
R_TOL = 1e-6  # m, on radii and distances outside


def arm_toml(lengths) -> str:
    n = len(lengths)
    row = lambda v: "[" + ", ".join(repr(float(x)) for x in v) + "]"  # noqa: E731
    return (f"[arm]\nmass = {row([4.0] * n)}\nlength = {row(lengths)}\ncom = {row([l / 2 for l in lengths])}\n"
            f"inertia = {row([0.1] * n)}\nmotor_inertia = {row([0.1] * n)}\nstiffness = {row([1e4] * n)}\n")


def ee_config(lengths, x_d, y_d, name="path") -> config.Config:
    text = arm_toml(lengths) + f'[task.{name}]\nkind = "end_effector"\nx_d = "{x_d}"\ny_d = "{y_d}"\n' + GAINS
    return config.from_dict(__import__("tomllib").loads(text))


def reach(lengths, x_d, y_d, **kw):
    cfg = ee_config(lengths, x_d, y_d)
    return check_reachability(cfg.arm, cfg.task("path"), **kw)


# ---------------------------------------------------------------- the workspace rule


@pytest.mark.parametrize("lengths, expected", [
    ((0.4, 0.3), (0.1, 0.7)),
    ((0.6, 0.6), (0.0, 1.2)),
    ((0.6, 0.2), (0.4, 0.8)),
    ((0.5, 0.4, 0.3), (0.0, 1.2)),
    ((1.0, 0.3, 0.2), (0.5, 1.5)),
    ((0.2, 1.0, 0.3), (0.5, 1.5)),  # the longest link need not be the first
])
def test_radii_follow_the_rule_and_a_brute_force_sampling(lengths, expected, rng):
    r_min, r_max = workspace_radii(ee_config(lengths, "0", "-0.1").arm)
    assert (r_min, r_max) == pytest.approx(expected, abs=1e-12)
    # independently: every configuration lies in the annulus, and both radii are approached
    q = rng.uniform(-math.pi, math.pi, size=(400_000, len(lengths)))
    theta = np.cumsum(q, axis=1)
    r = np.hypot((np.sin(theta) * lengths).sum(1), (np.cos(theta) * lengths).sum(1))
    assert r.min() >= r_min - 1e-12 and r.max() <= r_max + 1e-12
    assert r.min() == pytest.approx(r_min, abs=0.02) and r.max() == pytest.approx(r_max, abs=0.02)


# ---------------------------------------------------------------- two links, 0.4 + 0.3 m


def test_circle_below_a_short_arm_leaves_at_the_closed_form_time():
    """A circle of radius 0.3 m centred 0.9 m below the shoulder of a 0.7 m arm.

    |p_d|^2 = 0.09 sin^2 t + (0.3 cos t - 0.9)^2 = 0.9 - 0.54 cos t, so |p_d| > 0.7
    first when cos t = 0.41 / 0.54, at t = acos(0.41/0.54) = 0.70925 s; the
    farthest point, t = pi, is 1.2 m out: 0.5 m beyond the reach.
    """
    r = reach((0.4, 0.3), "0.3*sin(t)", "-0.9 + 0.3*cos(t)")
    assert not r.reachable and r.checked
    assert r.first_exit == pytest.approx(math.acos(0.41 / 0.54), abs=T_TOL)
    assert r.excess == pytest.approx(0.5, abs=R_TOL)
    assert r.exit_radius == pytest.approx(0.7, abs=R_TOL)
    assert r.window == WINDOW == (0.0, 20.0)
    assert (r.r_min, r.r_max) == pytest.approx((0.1, 0.7))
    assert r.radius_range == pytest.approx((0.6, 1.2), abs=R_TOL)
    assert r.margin == pytest.approx(-0.5, abs=R_TOL)
    [line] = r.warnings()
    assert line.startswith("warning: task path: x_d, y_d leave the workspace at t = 0.709 s (|p_d| = 0.7 m > reach")
    assert "checked t in [0, 20] s" in line


def test_a_path_that_starts_outside_exits_at_the_start_of_the_window():
    # x = 0.3 cos t, y = -0.9 + 0.3 sin t: |p_d(0)| = sqrt(0.09 + 0.81) = 0.9487 m
    r = reach((0.4, 0.3), "0.3*cos(t)", "-0.9 + 0.3*sin(t)")
    assert r.first_exit == 0.0 and r.exit_radius == pytest.approx(math.sqrt(0.9), abs=1e-12)
    assert r.excess == pytest.approx(0.5, abs=R_TOL)  # |p_d| = 1.2 at t = 3 pi / 2
    # a window that starts later starts there
    late = reach((0.4, 0.3), "0.3*cos(t)", "-0.9 + 0.3*sin(t)", window=(3.0, 4.0))
    assert late.first_exit == 3.0 and late.window == (3.0, 4.0)  # |p_d(3)| = 0.908 m


def test_a_brief_excursion_in_the_middle_of_the_window():
    """|p_d| = 0.5 + 0.3 exp(-((t - 10)/w)^2) on the 0.7 m arm: out while exp(...) > 2/3,
    from t = 10 - w sqrt(ln 1.5); at most 0.1 m out. With w = 0.05 s it is out for 64 ms."""
    w = 0.05
    r = reach((0.4, 0.3), "0", f"-(0.5 + 0.3*exp(-((t - 10)/{w})**2))")
    assert not r.reachable
    assert r.first_exit == pytest.approx(10 - w * math.sqrt(math.log(1.5)), abs=T_TOL)
    assert r.excess == pytest.approx(0.1, abs=R_TOL)
    # the same path checked only before the excursion is reachable
    assert reach((0.4, 0.3), "0", f"-(0.5 + 0.3*exp(-((t - 10)/{w})**2))", window=(0.0, 9.9)).reachable


def test_an_excursion_shorter_than_the_sample_spacing_is_found():
    """The same bump with w = 0.5 ms, centred between two 1 ms samples: out for 0.64 ms,
    while both neighbouring samples are 0.61 m from the shoulder, inside."""
    w, centre = 0.0005, 10.0005
    r = reach((0.4, 0.3), "0", f"-(0.5 + 0.3*exp(-((t - {centre})/{w})**2))")
    assert not r.reachable
    assert r.first_exit == pytest.approx(centre - w * math.sqrt(math.log(1.5)), abs=T_TOL)
    assert r.excess == pytest.approx(0.1, abs=R_TOL)


def test_a_path_on_the_outer_boundary_is_reachable_and_touches_it():
    # the circle |p_d| = 0.7 m: the arm stretched all the way round
    r = reach((0.4, 0.3), "0.7*sin(t)", "-0.7*cos(t)")
    assert r.reachable and r.first_exit is None and r.excess == 0.0
    assert r.touches == ("stretched",) and r.first_touch == 0.0
    assert r.warnings() == []


def test_a_path_tangent_to_the_boundary_between_samples_touches_it():
    # |p_d| = 0.7 - (t - 5.0003)^2 peaks at 0.7 between the samples at 5.000 and 5.001 s
    # (and stays above 0.45 m, out of the 0.1 m hole, over the window)
    r = reach((0.4, 0.3), "0", "-(0.7 - (t - 5.0003)**2)", window=(4.5, 5.5))
    assert r.reachable and r.touches == ("stretched",)
    assert r.first_touch == pytest.approx(5.0003, abs=1e-5)
    assert r.radius_range[1] == pytest.approx(0.7, abs=1e-12)


# ---------------------------------------------------------------- the inner hole


def test_a_path_through_the_hole_of_a_long_short_arm_leaves():
    """l1 = 0.6, l2 = 0.2: r_min = 0.4. x = 0.5 cos t, y = 0 passes the shoulder:
    |p_d| < 0.4 first when cos t = 0.8, at t = acos(0.8) = 0.6435 s; 0.4 m inside the hole at t = pi/2."""
    r = reach((0.6, 0.2), "0.5*cos(t)", "0")
    assert not r.reachable
    assert (r.r_min, r.r_max) == pytest.approx((0.4, 0.8))
    assert r.first_exit == pytest.approx(math.acos(0.8), abs=T_TOL)
    assert r.excess == pytest.approx(0.4, abs=R_TOL)
    [line] = r.warnings()
    assert "at t = 0.644 s (|p_d| = 0.4 m < inner radius 0.4 m" in line
    # the same line with equal links (r_min = 0) is reachable, and folded at the shoulder
    equal = reach((0.4, 0.4), "0.5*cos(t)", "0")
    assert equal.reachable and equal.touches == ("folded",)
    assert equal.first_touch == pytest.approx(math.pi / 2, abs=T_TOL)


# ---------------------------------------------------------------- the presets


def test_paper_preset_is_reachable_and_generate_says_nothing(paper, tmp_path):
    """The paper's ellipse: |p_d|^2 = 0.09 sin^2 t + 0.36 cos^2 t, so 0.3 <= |p_d| <= 0.6 m,
    well inside the 1.2 m reach. (The arm *starts* stretched, q = 0 puts the tip at
    1.2 m, but the reference at t = 0 is 0.6 m from the shoulder: it does not touch.)"""
    by_name = {r.task: r for r in check_config(paper)}
    ellipse = by_name["ellipse"]
    assert ellipse.reachable and ellipse.checked and ellipse.first_exit is None and ellipse.excess == 0.0
    assert ellipse.radius_range == pytest.approx((0.3, 0.6), abs=R_TOL)
    assert ellipse.margin == pytest.approx(0.3, abs=R_TOL) and ellipse.touches == ()
    for name in ("angle", "velocity"):  # joint-space tasks: no workspace restriction without joint limits
        assert by_name[name].reachable and by_name[name].checked
    proc = subprocess.run([sys.executable, "-m", "fjm_codegen", "generate", "--out", str(tmp_path / "g"),
                           "--task", "ellipse"], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr


def test_three_link_preset(three_link):
    """The circle (0.4 + 0.15 cos t, -0.6 + 0.15 sin t) lies within [0, 1.2] m; the raw task is not checked."""
    by_name = {r.task: r for r in check_config(three_link)}
    circle = by_name["circle"]
    assert circle.reachable and (circle.r_min, circle.r_max) == pytest.approx((0.0, 1.2))
    centre = math.hypot(0.4, 0.6)  # |p_d| ranges over centre -+ 0.15
    assert circle.radius_range == pytest.approx((centre - 0.15, centre + 0.15), abs=R_TOL)
    raw = by_name["level_tool"]
    assert not raw.checked and raw.reachable and "not checked" in raw.note and raw.warnings() == []


def test_three_links_reach_through_the_shoulder_and_stop_at_1_2_m():
    """Links 0.5, 0.4, 0.3: no hole (0.5 < 0.7), so a path through the shoulder is reachable
    and not folded; |p_d| = 0.6 + 0.8 sin^2(t/4) exceeds 1.2 m first at t = 4 pi/3, by at most 0.2 m."""
    lengths = (0.5, 0.4, 0.3)
    through = reach(lengths, "0.5*cos(t)", "0")
    assert through.reachable and through.touches == () and through.radius_range[0] == pytest.approx(0, abs=1e-3)  # sampled at 1 ms
    out = reach(lengths, "0", "-(0.6 + 0.8*sin(t/4)**2)")
    assert not out.reachable
    assert out.first_exit == pytest.approx(4 * math.pi / 3, abs=T_TOL)
    assert out.excess == pytest.approx(0.2, abs=R_TOL)


# ---------------------------------------------------------------- the command line


def test_generate_warns_for_an_unreachable_path_and_still_generates(tmp_path):
    cfg = tmp_path / "short.toml"
    cfg.write_text(arm_toml((0.4, 0.3)) + '[task.circle]\nkind = "end_effector"\n'
                   'x_d = "0.3*sin(t)"\ny_d = "-0.9 + 0.3*cos(t)"\n' + GAINS)
    out = tmp_path / "gen"
    proc = subprocess.run([sys.executable, "-m", "fjm_codegen", "generate", "--config", str(cfg), "--out", str(out)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert (out / "circle" / "fjm_circle.c").exists()
    [line] = proc.stderr.splitlines()
    assert line.startswith("fjm-codegen: warning: task circle: x_d, y_d leave the workspace at t = 0.709 s "
                           "(|p_d| = 0.7 m > reach 0.7 m; up to 0.5 m outside); checked t in [0, 20] s"), line
    assert "generated" in proc.stdout


def test_a_reference_that_stops_being_finite_is_reported():
    # acos(t/5) is NaN once t > 5: reported, those samples are not judged
    r = reach((0.6, 0.6), "0.3*acos(t/5)", "-0.5")
    assert r.nonfinite_at == pytest.approx(5.0, abs=1e-3)
    assert r.reachable  # |p_d| <= hypot(0.3 pi, 0.5) = 1.07 m before that
    assert any("not finite at t = 5.000 s" in line for line in r.warnings())


def test_bad_windows_are_refused(paper):
    for window in ((1.0, 0.0), (0.0, math.inf), (math.nan, 1.0)):
        with pytest.raises(ValueError):
            check_reachability(paper.arm, paper.task("ellipse"), window=window)
    with pytest.raises(ValueError):
        check_reachability(paper.arm, paper.task("ellipse"), step=0.0)
