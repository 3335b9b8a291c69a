"""The controller on a real loop: the tables and the figure of docs/real_loop.md.

For the paper's arm and each loop model of the preset (``ideal``, ``mcu``,
``fci``) it runs, from rest, 10 s of

- today's stateless controller with the paper's law and gains, through the
  loop (rates by differencing, no delay compensation);
- the stateful controller ``generate --loop NAME`` emits, with the paper's gains;
- the stateful controller with the gains and fast law ``tune --loop NAME`` finds
  (the tuner is run here, exactly as ``fjm-codegen tune --task T --loop NAME``);

and measures the steady error (max over 5-10 s) and the peak torque (max over
1-10 s), plus a 5-sample dropout at 6 s in ``fci``.

    python3 benchmarks/real_loop.py [--update-doc docs/real_loop.md] [--figure docs/real_loop.png]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from fjm_codegen.config import schema as config
from fjm_codegen.design.tune import tune
from fjm_codegen.sim.scenario import Scenario
from fjm_codegen.sim.simulate import simulate

LOOPS = ("ideal", "mcu", "fci")
GOALS = {"fci": (2e-5, 100.0), "mcu": (1e-4, 100.0)}
UNITS = {"ellipse": "m", "angle": "rad", "velocity": "rad/s"}


def measure(r) -> tuple[str, float, float]:
    steady = float(np.max(r.error[r.t >= 5.0 - 1e-9])) if r.t[-1] >= 10.0 - 1e-9 else float("nan")
    peak = float(np.max(np.abs(r.u[r.t >= 1.0 - 1e-9]))) if r.t[-1] >= 1.0 else float("nan")
    what = r.verdict + (f" at {r.diverged_at:.2f} s" if r.diverged else "")
    return what, steady, peak


def tuned_config(cfg, task: str, loop: str):
    import dataclasses

    result = tune(Scenario.of(cfg, task, loop=cfg.loop(loop), horizon=4.0), torque_weight=0.0)
    out = cfg.with_gains(task, slow=config.Gains(result.best.k, result.best.C1), fast=result.fast)
    out = dataclasses.replace(out, tasks={**out.tasks, task: dataclasses.replace(out.task(task),
                                                                                 fast_law=result.fast_law)})
    return out, result


def fmt(v: float) -> str:
    return "n/a" if not np.isfinite(v) else f"{v:.2e}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--update-doc", type=Path, help="write the markdown page here")
    parser.add_argument("--figure", type=Path, help="write the PNG figure here")
    args = parser.parse_args()
    paper = config.load()
    rows: dict[str, list] = {}
    traces = {}
    start = time.perf_counter()
    for task in ("ellipse", "angle", "velocity"):
        rows[task] = []
        for name in LOOPS:
            stateless = simulate(paper, task, loop=name, horizon=10.0, stateless=True)
            stateful = simulate(paper, task, loop=name, horizon=10.0)
            rows[task].append((name, "paper's law and gains, stateless controller", *measure(stateless)))
            rows[task].append((name, "paper's law and gains, stateful controller", *measure(stateful)))
            if task != "velocity":  # a joint_velocity task has no slow gain k to tune
                cfg, res = tuned_config(paper, task, name)
                tuned = simulate(cfg, task, loop=name, horizon=10.0)
                g = cfg.task(task)
                label = (f"tuned for the loop ({g.fast_law} fast law; slow k = {g.slow.k:.3g}, C1 = {g.slow.C1:.3g};"
                         f" fast k = {g.fast.k:.3g}, C1 = {g.fast.C1:.3g})")
                rows[task].append((name, label, *measure(tuned)))
                if task == "ellipse":
                    traces[(name, "tuned")] = tuned
                    if name == "fci":
                        drop = simulate(cfg, task, loop=name, horizon=10.0, dropout=(6.0, 5))
                        rows[task].append((name, label.replace("tuned for the loop", "the same, 5 samples lost "
                                                               "at 6 s"), *measure(drop)))
            if task == "ellipse":
                traces[(name, "paper")] = stateful if name != "fci" else stateless
        print(f"{task}: done ({time.perf_counter() - start:.0f} s)", file=sys.stderr)
    lines = []
    for task, table in rows.items():
        unit = UNITS[task]
        lines += [f"### {task}", "", f"| loop | controller | verdict | steady error ({unit}) | peak torque (N m) |",
                  "| --- | --- | --- | ---: | ---: |"]
        for name, label, verdict, steady, peak in table:
            lines.append(f"| `{name}` | {label} | {verdict} | {fmt(steady)} | {'n/a' if not np.isfinite(peak) else f'{peak:.4g}'} |")
        lines.append("")
    for line in lines:
        print(line)
    if args.figure:
        figure(traces, args.figure)
    if args.update_doc:
        update_doc(args.update_doc, "\n".join(lines))


def figure(traces: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(8, 7), sharex=True, layout="constrained")
    colours = {"ideal": "tab:blue", "mcu": "tab:green", "fci": "tab:red"}
    for (name, which), r in sorted(traces.items()):
        style = "-" if which == "tuned" else ":"
        label = f"{name}: " + ("tuned for the loop" if which == "tuned" else
                               ("paper's gains, stateless (diverges)" if name == "fci" else "paper's gains"))
        axes[0].semilogy(r.t, np.maximum(r.error, 1e-9), style, color=colours[name], lw=1, label=label)
        axes[1].plot(r.t, np.max(np.abs(r.u), axis=1), style, color=colours[name], lw=0.8, label=label)
    axes[0].set_ylabel("end-effector error (m)")
    axes[1].set_ylabel("max |u_i| (N m)")
    axes[1].set_ylim(0, 200)
    axes[1].set_xlabel("time (s)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper right")
    fig.suptitle("ellipse task through the loop models of the paper preset")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def update_doc(path: Path, tables: str) -> None:
    begin, end = "<!-- tables: python3 benchmarks/real_loop.py --update-doc docs/real_loop.md -->", "<!-- end tables -->"
    text = path.read_text(encoding="utf-8")
    a, b = text.index(begin) + len(begin), text.index(end)
    path.write_text(text[:a] + "\n\n" + tables + "\n" + text[b:], encoding="utf-8")


if __name__ == "__main__":
    main()
