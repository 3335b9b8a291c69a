"""Speed of the Fig. 11 sweep: a 21 x 21 grid of 2 s closed-loop runs of the ellipse task.

Runs, in one process:

- the law built as CasADi SX and printed into the loop engine, compiled with
  ``$CC`` (timed together), then the 441 runs on ``--workers`` threads (best of
  ``--repeat``; the target is <= 10 s wall on a 2-core machine);
- the same grid through the paper preset's ``fci`` and ``mcu`` loop models
  (1 and 10 kHz, one sample of delay, quantised angles, differenced rates),
  as a ratio to the ideal grid (the target is <= 2x);
- the baseline: one plain SciPy ``solve_ivp`` (LSODA, rtol 1e-8, atol 1e-10) of
  the NumPy reference controller on the NumPy plant, same 2 s and gains.

Prints wall and CPU times and the ratios. The machine may be shared, so the
ratios are the figures to compare; the CPU/wall ratio of the grid shows how
many cores it actually got.

    python3 benchmarks/sweep_speed.py [--repeat 3] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from scipy.integrate import solve_ivp

from fjm_codegen.design import closed_loop as cl
from fjm_codegen.sim.scenario import Scenario
from fjm_codegen.config import schema as config
from fjm_codegen.check.reference import ReferenceController
from fjm_codegen.sim.simulate import ATOL, RTOL, numpy_plant
from fjm_codegen.design.sweep import parse_grid


def cpu() -> float:
    t = os.times()
    return t.user + t.system


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()

    cfg = config.load()
    horizon = 2.0
    k_values, c1_values = parse_grid("1:10:21", "k"), parse_grid("-100:-5:21", "c1")
    kk, cc = (a.ravel() for a in np.meshgrid(k_values, c1_values, indexing="ij"))
    gains = np.column_stack([kk, cc, np.full_like(kk, 10.0), np.full_like(kk, -100.0)])

    start = time.perf_counter()
    loop = cl.closed_loop(Scenario.of(cfg, "ellipse", horizon=horizon))
    t_build = time.perf_counter() - start

    def best(closed):
        walls, cpus = [], []
        for _ in range(args.repeat):
            c0, start = cpu(), time.perf_counter()
            closed.evaluate(gains, workers=args.workers)
            walls.append(time.perf_counter() - start)
            cpus.append(cpu() - c0)
        i = int(np.argmin(walls))
        return walls[i], cpus[i]

    t_grid, c_grid = best(loop)
    t_loops = {name: best(cl.closed_loop(Scenario.of(cfg, "ellipse", horizon=horizon, loop=cfg.loop(name))))[0]
               for name in ("fci", "mcu")}

    # baseline: one plain SciPy run of the NumPy reference at the paper's gains
    ctrl = ReferenceController(cfg.arm, cfg.task("ellipse"), cfg.pinv)
    arm = cfg.arm
    c0, start = cpu(), time.perf_counter()
    sol = solve_ivp(lambda t, x: numpy_plant(arm, x, ctrl(t, x)), (0.0, horizon), np.zeros(4 * arm.n),
                    method="LSODA", rtol=RTOL, atol=ATOL)
    t_scipy, c_scipy = time.perf_counter() - start, cpu() - c0
    assert sol.success

    runs = gains.shape[0]
    steps = loop.n_periods * loop.substeps
    print(f"grid               {len(k_values)} x {len(c1_values)} = {runs} runs of {horizon:g} s, "
          f"RK4 step {loop.step:.3g} s ({steps} steps per run), {args.workers} threads")
    print(f"build + compile    {t_build:8.2f} s")
    print(f"grid evaluation    {t_grid:8.2f} s wall, {c_grid:.2f} s CPU (best of {args.repeat}; "
          f"CPU/wall {c_grid / t_grid:.2f})  {runs / t_grid:.1f} runs/s")
    print(f"grid incl. build   {t_build + t_grid:8.2f} s wall  (target <= 10 s)")
    for name, wall in t_loops.items():
        print(f"grid, loop {name:<7} {wall:8.2f} s wall  ratio to the ideal grid {wall / t_grid:.2f} (target <= 2)")
    print(f"one SciPy run      {t_scipy:8.2f} s wall, {c_scipy:.2f} s CPU (NumPy reference, LSODA rtol {RTOL:g}, "
          f"{sol.nfev} evaluations)")
    print(f"ratio              one SciPy run / whole grid = {t_scipy / t_grid:.2f}; "
          f"per run {t_scipy / (t_grid / runs):.0f}x faster")


if __name__ == "__main__":
    main()
