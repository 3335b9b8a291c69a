"""A payload pick-up: the figures, the figure and the CSV of docs/simulation.md ("Payload step").

The paper's arm follows the paper's ellipse (px = 0.3 sin t, py = -0.6 cos t),
given at run time to the ``track`` task of ``examples/runtime.toml`` (the
paper's law and gains, with run-time gains and payload), sampled at 10 kHz
from rest for 10 s. At t = 5 s the arm picks up 2 kg whose centre lies 0.6 m
from the last joint (the end of the last link), inertia 0. Three runs:

- ``none``: no payload (the reference level);
- ``told``: the payload, and the controller is told through ``p[]`` at 5 s;
- ``untold``: the payload, the controller's ``p[]`` payload stays zero.

It prints the task error (end-effector position error, m) over 2-5 s (before
the pick-up), 5-7 s (after it) and 7-10 s (settled), and the ratio of each
run's 7-10 s error to the no-payload run's. The goal is ``told`` within 2x.

    python3 benchmarks/payload_step.py [--figure docs/payload_step.png] [--csv docs/payload_step.csv]
                                       [--write-reference ellipse.csv]

The same runs from the command line, replaying the ellipse written by
``--write-reference`` (columns t, px, px_dot, px_ddot, py, py_dot, py_ddot at
1 kHz over 0-10.1 s; ``--out`` writes the full trajectory)::

    fjm-codegen simulate --config examples/runtime.toml --task track --rate 10000 --horizon 10 \\
        --reference ellipse.csv --payload 2,0.6,0 --payload-at 5 [--payload-untold]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from fjm_codegen.config import schema as config
from fjm_codegen.sim import signals
from fjm_codegen.sim.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]
PAYLOAD = (2.0, 0.6, 0.0)  # kg, m from the last joint, kg m^2 about its centre
PICK_UP = 5.0  # s
HORIZON = 10.0
RATE = 10000.0
WINDOWS = {"before (2-5 s)": (2.0, 5.0), "after (5-7 s)": (5.0, 7.0), "settled (7-10 s)": (7.0, 10.0)}
CSV_STEP = 0.01  # s between the rows of the CSV

#: Columns of the CSV, with their meaning (docs/simulation.md repeats them).
COLUMNS = {
    "t": "time, s",
    "error_none": "end-effector position error without payload, m",
    "error_told": "the same, payload picked up at 5 s, controller told through p[], m",
    "error_untold": "the same, payload picked up at 5 s, controller not told, m",
    "u_1_told": "motor torque 1 the told controller commands, N m",
    "u_2_told": "motor torque 2 the told controller commands, N m",
    "u_1_untold": "motor torque 1 the untold controller commands, N m",
    "u_2_untold": "motor torque 2 the untold controller commands, N m",
}


def ellipse(t: float) -> list[float]:
    return [0.3 * np.sin(t), 0.3 * np.cos(t), -0.3 * np.sin(t), -0.6 * np.cos(t), 0.6 * np.sin(t), 0.6 * np.cos(t)]


def window_max(r, a: float, b: float) -> float:
    keep = (r.t >= a - 1e-9) & (r.t <= b + 1e-9)
    return float(np.max(r.error[keep]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--figure", type=Path, help="write the PNG figure here")
    parser.add_argument("--csv", type=Path, help="write the error and torque traces here (columns: see COLUMNS)")
    parser.add_argument("--write-reference", type=Path, help="write the ellipse as a reference CSV for the CLI")
    args = parser.parse_args()
    if args.write_reference:
        t = np.arange(0.0, HORIZON + 0.1 + 5e-4, 1e-3)
        rows = np.column_stack([t, *np.array([ellipse(tk) for tk in t]).T])
        np.savetxt(args.write_reference, rows, fmt="%.17g", delimiter=",",
                   header="t,px,px_dot,px_ddot,py,py_dot,py_ddot", comments="")
        print(f"wrote {args.write_reference}")
    cfg = config.load(ROOT / "examples" / "runtime.toml")
    reference = signals.from_function(cfg.task("track").inputs, ellipse)
    runs = {}
    start = time.perf_counter()
    for name, kw in (("none", {}), ("told", dict(payload=PAYLOAD, payload_at=PICK_UP)),
                     ("untold", dict(payload=PAYLOAD, payload_at=PICK_UP, payload_told=False))):
        runs[name] = simulate(cfg, "track", rate=RATE, horizon=HORIZON, reference=reference, output_dt=1e-3, **kw)
        print(f"{name}: {runs[name].verdict} ({time.perf_counter() - start:.1f} s)", file=sys.stderr)
    base = window_max(runs["none"], *WINDOWS["settled (7-10 s)"])
    print(f"track on the ellipse, paper's arm and gains, {RATE / 1000:g} kHz; payload {PAYLOAD[0]:g} kg at "
          f"{PAYLOAD[1]:g} m (inertia {PAYLOAD[2]:g}) picked up at {PICK_UP:g} s")
    print("| run | " + " | ".join(f"max error {w} (m)" for w in WINDOWS) + " | settled / no payload "
          "| peak torque 5-7 s (N m) |")
    print("| --- | " + " | ".join("---:" for _ in WINDOWS) + " | ---: | ---: |")
    for name, r in runs.items():
        values = [window_max(r, *span) for span in WINDOWS.values()]
        peak = float(np.max(np.abs(r.u[(r.t >= PICK_UP - 1e-9) & (r.t <= 7.0)])))
        print(f"| `{name}` | " + " | ".join(f"{v:.3e}" for v in values) + f" | {values[-1] / base:.3g} "
              f"| {peak:.4g} |")
    told = window_max(runs["told"], *WINDOWS["settled (7-10 s)"]) / base
    print(f"goal (told within 2x of no payload over 7-10 s): {'met' if told <= 2.0 else 'NOT met'} ({told:.3g}x)")
    if args.csv:
        write_csv(runs, args.csv)
        print(f"wrote {args.csv}")
    if args.figure:
        figure(runs, args.figure)
        print(f"wrote {args.figure}")


def write_csv(runs: dict, path: Path) -> None:
    every = int(round(CSV_STEP / 1e-3))
    r0 = runs["none"]
    cols = [r0.t, r0.error, runs["told"].error, runs["untold"].error, *runs["told"].u.T, *runs["untold"].u.T]
    data = np.column_stack(cols)[::every]
    header = "\n".join(f"{k}: {v}" for k, v in COLUMNS.items())
    with open(path, "w", encoding="utf-8") as fh:
        fh.write("\n".join(f"# {line}" for line in ("payload step, benchmarks/payload_step.py; one row every "
                                                     f"{CSV_STEP:g} s", *header.splitlines())) + "\n")
        np.savetxt(fh, data, fmt="%.9g", delimiter=",", header=",".join(COLUMNS), comments="")


def figure(runs: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(8, 7), sharex=True, layout="constrained")
    style = {"none": ("0.4", "no payload"), "told": ("tab:blue", "2 kg at 5 s, controller told"),
             "untold": ("tab:red", "2 kg at 5 s, controller not told")}
    for name, r in runs.items():
        colour, label = style[name]
        axes[0].semilogy(r.t, np.maximum(r.error, 1e-9), color=colour, lw=1, label=label)
        axes[1].plot(r.t, r.u[:, 1], color=colour, lw=0.8, label=label)
    for ax in axes:
        ax.axvline(PICK_UP, color="0.6", lw=0.8, ls="--")
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("end-effector error (m)")
    axes[1].set_ylabel("u_2 (N m)")
    axes[1].set_ylim(-150, 150)
    axes[1].set_xlabel("time (s)")
    axes[0].legend(fontsize=8, loc="upper right")
    fig.suptitle("track on the ellipse: a 2 kg payload picked up at 5 s (10 kHz)")
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
