"""tune from the command line: the printed next step, what is tuned within which bounds, stability, edges."""
import csv
import shlex
import subprocess
import sys

import pytest

from fjm_codegen.config import schema as config

LOOP_RUN = ["--task", "ellipse", "--loop", "fci", "--grid", "3", "--max-evaluations", "0", "--horizon", "2",
            "--quiet"]


def cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "fjm_codegen", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd)


def _edge(value, lo, hi):
    """The documented edge rule, recomputed: within 1 % of a bound."""
    return any(abs(value - b) <= 0.01 * abs(b) for b in (lo, hi))


def test_loop_tune_prints_the_generate_command_of_what_was_tuned(tmp_path):
    (tmp_path / "sub").mkdir()
    proc = cli("tune", *LOOP_RUN, "--out", "sub/tuned.toml", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    last = proc.stdout.strip().splitlines()[-1]
    assert last.startswith("sub/tuned.toml: "), last
    command = shlex.split(last.split(" with: ", 1)[1])
    assert command[:2] == ["fjm-codegen", "generate"], command
    opts = dict(zip(command[2::2], command[3::2]))
    assert opts["--config"] == "sub/tuned.toml" and opts["--loop"] == "fci" and opts["--task"] == "ellipse"
    assert opts["--out"] != "generated"  # never over the default tree
    # the printed command, run as printed, builds the stateful controller for the loop that was tuned
    proc = cli(*command[1:], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    header = (tmp_path / opts["--out"] / "ellipse" / "fjm_ellipse.h").read_text()
    assert "int fjm_ellipse_step(" in header and 'Loop "fci":' in header
    tuned = config.load(tmp_path / "sub" / "tuned.toml").task("ellipse")
    assert f"k = {tuned.slow.k:g}, C1 = {tuned.slow.C1:g}" in header or f"{tuned.slow.C1:g}" in header


def test_loop_tune_reports_every_tuned_gain_against_its_bounds(tmp_path):
    out, log = tmp_path / "t.toml", tmp_path / "log.csv"
    box = {"k": (0.5, 50.0), "C1": (-1000.0, -1.0), "fast k": (1.0, 8.0), "fast C1": (-8.0, -1.0)}
    proc = cli("tune", *LOOP_RUN, "--fast-k-bounds", "1:8", "--fast-c1-bounds", "-8:-1", "--out", out, "--log", log)
    assert proc.returncode == 0, proc.stderr
    text = proc.stdout
    # stability: what was checked is said, and no "nan" is printed for it
    assert "stability nan" not in text and "stability: not linearised" in text
    assert "the run must not diverge and its verdict must be ok" in text
    rows = list(csv.DictReader(log.open()))
    assert all(r["stability"] == "" for r in rows)
    # every searched fast gain is inside the given fast bounds (the configured gains, run first for each
    # fast law, are the reference and may lie outside)
    configured = {k: rows[0][k] for k in ("k", "c1", "k_fast", "c1_fast")}
    for r in (r for r in rows if {k: r[k] for k in configured} != configured):
        assert 1.0 <= float(r["k_fast"]) <= 8.0 and -8.0 <= float(r["c1_fast"]) <= -1.0, r
    task = config.load(out).task("ellipse")
    tuned = {"k": task.slow.k, "C1": task.slow.C1, "fast k": task.fast.k, "fast C1": task.fast.C1}
    line = next(l for l in text.splitlines() if l.startswith("tuned within: "))
    for gain, (lo, hi) in box.items():
        assert lo <= tuned[gain] <= hi, (gain, tuned[gain])
        assert f"{gain}={tuned[gain]:.4g} in [{lo:g}, {hi:g}]" in line, line
        noted = f"{gain} = {tuned[gain]:.4g} is on the" in text
        assert noted == _edge(tuned[gain], lo, hi), (gain, tuned[gain], text)
    assert any(_edge(tuned[g], *box[g]) for g in box)  # this short lattice ends on a corner: it must be said


def test_slow_tune_says_what_is_tuned_and_flags_the_edge(tmp_path):
    out = tmp_path / "t.toml"
    proc = cli("tune", "--task", "ellipse", "--horizon", "1", "--grid", "3", "--max-evaluations", "0",
               "--k-bounds", "0.5:20", "--out", out, "--quiet")
    assert proc.returncode == 0, proc.stderr
    slow = config.load(out).task("ellipse").slow
    assert slow.k <= 20.0
    text = proc.stdout
    assert "not tuned: the fast gains k=10 C1=-100" in text
    line = next(l for l in text.splitlines() if l.strip().startswith("tuned:"))
    margin = float(line.rsplit("stability ", 1)[1].split()[0])
    assert margin < 0 and "largest real part of its eigenvalues" in text
    for gain, value, (lo, hi), option in (("k", slow.k, (0.5, 20.0), "--k-bounds"),
                                          ("C1", slow.C1, (-1000.0, -1.0), "--c1-bounds")):
        noted = f"{gain} = {value:.4g} is on the" in text and f"edge of {option}" in text
        assert noted == _edge(value, lo, hi), text
    assert _edge(slow.k, 0.5, 20.0)  # faster is better here: the tuned k is at the bound, which must be said
    assert "generate --config" in text and "--loop" not in text.splitlines()[-1]


def test_fast_bounds_without_a_loop_are_bad_input(tmp_path):
    proc = cli("tune", "--fast-k-bounds", "1:5", "--out", tmp_path / "t.toml")
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "--fast-k-bounds" in proc.stderr and not (tmp_path / "t.toml").exists()


@pytest.mark.parametrize("args, word", [(["--fast-k-bounds", "5:1"], "--fast-k-bounds"),
                                        (["--fast-c1-bounds", "1:5"], "--fast-c1-bounds"),
                                        (["--fast-c1-bounds", "x"], "--fast-c1-bounds")])
def test_bad_fast_bounds_exit_2(tmp_path, args, word):
    proc = cli("tune", "--task", "ellipse", "--loop", "fci", *args, "--out", tmp_path / "t.toml")
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and word in proc.stderr, proc.stderr
    assert not (tmp_path / "t.toml").exists()
