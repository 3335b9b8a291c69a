"""target: what a PASS compared, counted, and never clipped torques alone."""
import re
from pathlib import Path

import numpy as np
import pytest

from fjm_codegen import target
from fjm_codegen.check.reference import ReferenceController
from fjm_codegen.codegen.emit import pinv_for
from fjm_codegen.config import schema as config

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"

pytestmark = pytest.mark.skipif(bool(target.missing_tools()), reason="needs the ARM toolchain and QEMU")


def _unclipped(line: str, after: str = "") -> tuple[int, int]:
    m = re.search(re.escape(after) + r".*?unclipped(?: torques)?=(\d+)/(\d+)", line)
    assert m, line
    return int(m[1]), int(m[2])


def _scale_unclipped_torque(source: str) -> str:
    """The law's first torque 10 % larger where it is below the limit; a clipped one is unchanged."""
    lines = source.split("\n")
    i = next(k for k, line in enumerate(lines) if re.match(r"\s+u\[0\] = w\[\d+\];$", line))
    clip = re.compile(r"\(w\[(\d+)\] != w\[\1\] \|\| w\[(\d+)\] > w\[\1\]\) \? w\[\2\]")
    j = next(k for k in range(i - 1, i - 4, -1) if clip.search(lines[k]))
    lines[j] = clip.sub(lambda m: m[0][:-len(f"w[{m[2]}]")] + f"1.1f * w[{m[2]}]", lines[j], count=1)
    return "\n".join(lines)


def test_stateful_pass_does_not_rest_on_clipped_torques(tmp_path, capsys):
    """The user's run: examples/runtime.toml's track through fci, from rest, where every torque of the
    recorded sequence is at the limit. A law 10 % off below the limit is invisible in those steps; the
    check must count them, warn, and still fail the wrong law."""
    from fjm_codegen.cli.main import main

    t = np.linspace(0.0, 2.0, 201)
    traj = tmp_path / "traj.csv"
    traj.write_text("t,px,py\n" + "".join(f"{a:.4f},{0.3 * np.sin(a):.12g},{-0.6 * np.cos(a):.12g}\n" for a in t))
    out = tmp_path / "gen"
    cfg = str(EXAMPLES / "runtime.toml")
    assert main(["generate", "--config", cfg, "--loop", "fci", "--real", "float", "--task", "track",
                 "--out", str(out)]) == 0
    capsys.readouterr()
    args = ["target", "--config", cfg, "--dir", str(out), "--loop", "fci", "--task", "track", "--reference",
            str(traj), "--states", "12", "--reps", "1"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert text.startswith("PASS track")
    below, computed = _unclipped(text, "ref_err=")
    # the torques of the recorded run, independently: the loop simulation at the same samples
    from fjm_codegen.sim.signals import load_reference
    from fjm_codegen.sim.simulate import simulate

    runtime = config.load(cfg)
    ref = load_reference(traj, ["px", "py"])
    run = simulate(runtime, "track", loop="fci", horizon=12 / 1000.0, reference=ref,
                   payload=target.step_payload(runtime, "track"))
    assert int(np.sum(np.abs(run.u[:12]) < 1000.0)) == below == 0 and computed == 24
    assert "warning: only 0 of the 24 torques" in text and "law at sampled states: pass" in text
    src = out / "track" / "fjm_track_f.c"
    src.write_text(_scale_unclipped_torque(src.read_text()))
    assert main(args) == 1
    text = capsys.readouterr().out
    assert text.startswith("FAIL track") and "law at sampled states: FAIL" in text, text


def test_stateless_check_counts_the_states_compared_unclipped(capsys):
    from fjm_codegen.cli.main import main

    assert main(["target", "--task", "ellipse", "--real", "float", "--states", "8", "--reps", "1"]) == 0
    line = capsys.readouterr().out
    k, n = _unclipped(line)
    # recomputed from the reference before the clip, at the states the check sampled
    paper = config.load()
    cases = target.make_cases(paper, "ellipse", "float", 8, seed=0)
    ref = ReferenceController(paper.arm, paper.task("ellipse"), pinv_for(paper.pinv, "float"))
    below = [np.all(np.abs(ref.parts(t, x)["u_raw"]) < 1000.0) for t, x in zip(cases.t_exact, cases.x_exact)]
    assert (k, n) == (int(np.sum(below)), 8) and k >= 4


def test_a_check_of_clipped_torques_only_fails():
    paper = config.load()
    cases = target.make_cases(paper, "angle", "double", 4, seed=0)
    clipped = target.Cases(**{**cases.__dict__, "u_ref": np.full_like(cases.u_ref, 1000.0)})
    run = target.TargetRun(task="angle", real="double", status=np.zeros(4, dtype=int), u=clipped.u_ref.copy(),
                           instructions=np.ones(4), stack_measured=np.ones(4, dtype=int),
                           in_tolerance=np.ones(4, dtype=bool), passed=True, result_line="FJM-RESULT PASS",
                           instructions_per_tick=40.0)
    check = target.TargetCheck(cases=clipped, run=run, max_error=0.0, budget_used=0.0, host_error=0.0,
                               host_identical=4)
    assert not check.passed and "TOO FEW" in check.summary()


def test_verify_of_a_float_build_counts_the_states_compared_unclipped(tmp_path, capsys):
    from fjm_codegen.cli.main import main

    out = tmp_path / "gen"
    assert main(["generate", "--real", "float", "--task", "angle", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["verify", "--dir", str(out), "--task", "angle", "--samples", "40"]) == 0
    k, n = _unclipped(capsys.readouterr().out)
    paper = config.load()
    cases = target.make_cases(paper, "angle", "float", 40, seed=0)
    ref = ReferenceController(paper.arm, paper.task("angle"), pinv_for(paper.pinv, "float"))
    below = [np.all(np.abs(ref.parts(t, x)["u_raw"]) < 1000.0) for t, x in zip(cases.t_exact, cases.x_exact)]
    assert (k, n) == (int(np.sum(below)), 40) and k >= 20
