"""Speed of the closed-loop simulation: the 10 s ellipse of section 4.3 on the full plant.

Runs, in one process:

- compiled, sampled data at 10 kHz (controller + RK4 plant loop in C, one call);
- compiled, continuous (SciPy LSODA driving the compiled closed-loop right-hand side);
- the baseline: a plain SciPy ``solve_ivp`` (LSODA, same tolerances) of the NumPy
  reference controller on the NumPy plant.

Prints wall times (best of ``--repeat`` for the compiled runs; compilation is
timed separately and excluded) and the ratio baseline / compiled. The machine
may be shared, so the ratios are the figures to compare.

    python3 benchmarks/simulate_speed.py [--repeat 5] [--horizon 10]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.integrate import solve_ivp

from fjm_codegen.config import schema as config
from fjm_codegen.check.reference import ReferenceController
from fjm_codegen.sim.simulate import ATOL, RTOL, numpy_plant, simulate


def best_of(repeat, fn):
    times, result = [], None
    for _ in range(repeat):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return min(times), result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--horizon", type=float, default=10.0)
    args = parser.parse_args()
    cfg = config.load()
    task = "ellipse"
    # first calls build and compile; later ones reuse the compiled loop
    start = time.perf_counter()
    simulate(cfg, task, "uk", rate=10_000, horizon=0.01)
    simulate(cfg, task, "uk", horizon=0.01)
    print(f"build + compile (first calls, excluded below): {time.perf_counter() - start:.3f} s")

    t_sampled, r_sampled = best_of(args.repeat, lambda: simulate(cfg, task, "uk", rate=10_000, horizon=args.horizon))
    t_cont, r_cont = best_of(args.repeat, lambda: simulate(cfg, task, "uk", horizon=args.horizon))

    ref = ReferenceController(cfg.arm, cfg.task(task), cfg.pinv)

    def rhs(t, x):
        return numpy_plant(cfg.arm, x, ref(t, x))

    t_eval = np.linspace(0.0, args.horizon, int(round(args.horizon / 1e-3)) + 1)
    start = time.perf_counter()
    sol = solve_ivp(rhs, (0.0, args.horizon), np.zeros(8), method="LSODA", t_eval=t_eval, rtol=RTOL, atol=ATOL)
    t_numpy = time.perf_counter() - start
    gap = np.max(np.abs(sol.y.T[:, :2] - r_cont.q_link))

    print(f"{args.horizon:g} s ellipse, full flexible plant, U-K controller")
    print(f"  compiled, sampled 10 kHz (RK4, {r_sampled.substeps} substeps): {t_sampled:8.3f} s wall "
          f"({len(r_sampled.t) - 1} samples)")
    print(f"  compiled, continuous (LSODA rtol {RTOL:g}, atol {ATOL:g}): {t_cont:8.3f} s wall "
          f"({r_cont.info['nfev']} rhs calls)")
    print(f"  NumPy reference, plain solve_ivp (LSODA, same tol):  {t_numpy:8.3f} s wall ({sol.nfev} rhs calls)")
    print(f"  ratio NumPy / compiled sampled 10 kHz:  {t_numpy / t_sampled:8.1f}x")
    print(f"  ratio NumPy / compiled continuous:      {t_numpy / t_cont:8.1f}x")
    print(f"  goal 10 kHz run < 1 s: {'met' if t_sampled < 1.0 else 'NOT met'}")
    print(f"  check: max |q_link NumPy - q_link compiled continuous| = {gap:.2e} rad")


if __name__ == "__main__":
    main()
