"""What the online fit of the link inertial parameters (``[loop.NAME] inertial = "adapted"``) does on the ensemble
and on the nominal plant, beside the controller told each plant's true link parameters.

    python3 benchmarks/inertial_fit.py [--config CONFIG] [--loop mcu] [--plants 20] [--windows 0.3,1,3]

For the config's stateful controller of the ellipse in the loop (default: ``benchmarks/robustness_configs/
robust_mcu.toml``; docs/real_loop.md runs it also on the nominal-plant stage's controller), 10 s runs of the loop
engine, gains as run-time inputs, and for each of: the fit off, the fit on at each ``--windows`` window (s):

- ``nominal``: the nominal plant, one run with the loop's own measurement, and the median and largest of 10 runs
  (that one and 9 with 1e-7 rad of white noise on the angles: the same plant, the encoders' steps falling a little
  differently);
- ``p95`` and ``worst`` of the steady error over ``--plants`` of the robustness page's plants (samples 1000 on);
- the largest commanded torque over them.

Then the reference: the controller without the fit built for each plant's true link masses, centres of mass and
inertias (its friction, stiffness, motor inertia and noise still unknown to it), over the same plants. The fit can
do a little better than that reference: it also takes up part of the other errors that move with its regressor. Steady error: the largest
end-effector error over 5-10 s, m.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

from fjm_codegen.config.schema import load
from fjm_codegen.design.closed_loop import METRICS
from fjm_codegen.design.robust import NOMINAL_DITHER
from fjm_codegen.design.sweep import evaluate_points
from fjm_codegen.model.plant import UNCERTAIN, nominal_theta, sample_plants
from fjm_codegen.sim.scenario import Scenario

CONFIG = Path(__file__).parent / "robustness_configs" / "robust_mcu.toml"
COL, PEAK = METRICS.index("error_steady"), METRICS.index("peak_torque")
LINK = ("mass", "com", "inertia")


def runs(cfg, loop: str, theta, seeds=None, noise=0.0) -> np.ndarray:
    g = cfg.task("ellipse")
    sc = Scenario.of(cfg, "ellipse", loop=loop, horizon=10.0)
    m, div = evaluate_points(sc, np.tile([g.slow.k, g.slow.C1, g.fast.k, g.fast.C1], (len(theta), 1)), theta,
                             seeds=seeds, encoder_noise=noise, progress=False)
    m = np.array(m)
    m[div, COL] = np.inf
    return m


def with_loop(cfg, loop: str, **changes):
    return dataclasses.replace(cfg, loops={**cfg.loops, loop: dataclasses.replace(cfg.loop(loop), **changes)})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=CONFIG)
    parser.add_argument("--loop", default="mcu")
    parser.add_argument("--plants", type=int, default=20)
    parser.add_argument("--windows", default="0.3,1,3")
    args = parser.parse_args()
    cfg = load(args.config)
    n = cfg.arm.n
    page = sample_plants(cfg.uncertainty, args.plants, 1000)
    th0 = nominal_theta(n)[None, :]
    print(f"{args.config.name}, loop {args.loop} ({cfg.loop(args.loop).describe_disturbance()}), "
          f"{args.plants} page plants")
    print("| fit | nominal: one run | 10 draws: median / largest | p95 | worst | peak torque (N m) |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    cases = [("off", dict(inertial="none"))] + [(f"on, {float(w):g} s", dict(inertial="adapted",
                                                                              inertial_window=float(w)))
                                                 for w in args.windows.split(",")]
    for label, changes in cases:
        t0 = time.perf_counter()
        c = with_loop(cfg, args.loop, **changes)
        one = runs(c, args.loop, th0)[0, COL]
        drawn = np.concatenate([[one], runs(c, args.loop, np.tile(th0, (9, 1)), np.arange(1000, 1009),
                                            NOMINAL_DITHER)[:, COL]])
        ens = runs(c, args.loop, page.theta, page.seeds, page.encoder_noise)
        print(f"| {label} | {one:.3g} | {np.median(drawn):.3g} / {drawn.max():.3g} | "
              f"{np.percentile(ens[:, COL], 95):.3g} | {ens[:, COL].max():.3g} | {ens[:, PEAK].max():.4g} |  "
              f"[{time.perf_counter() - t0:.0f} s]", flush=True)
    plain = with_loop(cfg, args.loop, inertial="none")
    known = []
    for i in range(args.plants):
        theta = page.theta[i].copy()
        arm = plain.arm
        changes = {}
        for j, name in enumerate(UNCERTAIN):
            if name in LINK:
                changes[name] = tuple(getattr(arm, name)[a] * theta[j * n + a] for a in range(n))
                theta[j * n:(j + 1) * n] = 1.0
        told = dataclasses.replace(plain, arm=dataclasses.replace(arm, **changes))
        known.append(runs(told, args.loop, theta[None, :], page.seeds[i:i + 1], page.encoder_noise)[0, COL])
    known = np.array(known)
    print(f"reference: the fit off, the controller built for each plant's true link masses, centres of mass and "
          f"inertias: p95 {np.percentile(known, 95):.3g}, worst {known.max():.3g}")


if __name__ == "__main__":
    main()
