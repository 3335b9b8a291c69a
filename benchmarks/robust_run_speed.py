"""Speed of what the robust tuner spends its time on: 10 s runs of the ellipse through a loop's stateful
controller (run-time gains, as the tuner builds it) over sampled plants.

    python3 benchmarks/robust_run_speed.py [--config benchmarks/robustness_configs/robust_mcu.toml]
        [--loop mcu] [--plants 6] [--repeat 3]

For each optimisation level of the controller's own C unit (``-O0`` and ``-O2``; the engine's unit, the plant,
is at ``-O2`` in both), in one process after a first build at ``-O1`` that designs the law and the estimator
once: the build (printing the C and compiling both units, the build cache off) and the runs of ``--plants`` plants on
one thread, best of ``--repeat``. Prints the seconds per run, the ratio of the two levels, the size of the
controller's C and the level :func:`fjm_codegen.sim.loop.controller_opt` picks for it, and the largest difference
in any metric between the two (0: the level does not change a result). The machine may be shared: the ratio is
the figure to compare.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from fjm_codegen.config.schema import load
from fjm_codegen.design.closed_loop import _CACHE as closed_loop_cache
from fjm_codegen.design.closed_loop import closed_loop
from fjm_codegen.design.sweep import evaluate_points
from fjm_codegen.model.plant import sample_plants
from fjm_codegen.sim import loop as loop_engine
from fjm_codegen.sim.scenario import Scenario

CONFIG = Path(__file__).parent / "robustness_configs" / "robust_mcu.toml"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=CONFIG)
    parser.add_argument("--loop", default="mcu")
    parser.add_argument("--plants", type=int, default=6)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    cfg = load(args.config)
    sc = Scenario.of(cfg, "ellipse", loop=args.loop, horizon=10.0)
    g = cfg.task("ellipse")
    gains = np.tile([g.slow.k, g.slow.C1, g.fast.k, g.fast.C1], (args.plants, 1))
    plants = sample_plants(cfg.uncertainty, args.plants, 0)
    os.environ["FJM_CODEGEN_CACHE"] = "off"  # the compile itself
    real = loop_engine.controller_opt
    out, sizes = {}, []
    for opt in ("-O1", "-O0", "-O2"):  # the first builds the law and the estimator once (cached after): not timed
        loop_engine.controller_opt = lambda size, opt=opt: (sizes.append(size), opt)[1]
        loop_engine._CACHE.clear()
        closed_loop_cache.clear()
        t0 = time.perf_counter()
        closed_loop(sc)  # builds and compiles the engine
        build = time.perf_counter() - t0
        best, metrics = float("inf"), None
        for _ in range(args.repeat if opt != "-O1" else 1):
            t0 = time.perf_counter()
            metrics, _ = evaluate_points(sc, gains, plants.theta, seeds=plants.seeds,
                                         encoder_noise=plants.encoder_noise, workers=1, progress=False)
            best = min(best, time.perf_counter() - t0)
        out[opt] = (build, best / args.plants, np.asarray(metrics))
        if opt == "-O1":
            continue
        print(f"controller unit at {opt}: compile {build:.2f} s, {best / args.plants:.3f} s per 10 s run "
              f"(best of {args.repeat}, {args.plants} plants, one thread)", flush=True)
    loop_engine.controller_opt = real
    a, b = out["-O0"][2], out["-O2"][2]
    diff = float(np.max(np.abs(a - b)[np.isfinite(a - b)])) if a.size else float("nan")
    print(f"-O0 / -O2 run time: {out['-O0'][1] / out['-O2'][1]:.2f}x; compile -O2 - -O0: "
          f"{out['-O2'][0] - out['-O0'][0]:+.2f} s; controller C {max(sizes)} bytes, controller_opt picks "
          f"{real(max(sizes))}; largest metric difference {diff:g}")


if __name__ == "__main__":
    main()
