"""Is the tuner's k ~ -C1 the optimum of the cost or an artefact of the search?

Runs, on the compiled closed loop (continuous control, horizon 2 s, torque weight 1):

1. the mirror symmetry: the cost and every metric at (k, C1) and (-C1, -k), on random gains;
2. the tuner from different starts (lattices of 4, 9 and 15 points per axis);
3. a fine log-spaced grid of the cost around the optimum, its minimum, and the cost across the diagonal.

    python3 benchmarks/tune_landscape.py                                  # the paper's arm
    python3 benchmarks/tune_landscape.py --config tests/configs/light_arm.toml
"""
import argparse

import numpy as np

from fjm_codegen.config import schema as config
from fjm_codegen.design.closed_loop import METRICS
from fjm_codegen.design.tune import _Problem, tune
from fjm_codegen.sim.scenario import Scenario


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config")
    ap.add_argument("--task", default="ellipse")
    ap.add_argument("--fine", type=int, default=41, help="fine grid points per axis")
    ap.add_argument("--span", type=float, default=1.5, help="fine grid: optimum / span to optimum * span")
    args = ap.parse_args()
    cfg = config.load(args.config) if args.config else config.load()
    fast = cfg.task(args.task).fast
    prob = _Problem(Scenario.of(cfg, args.task, horizon=2.0, fast=fast), 1.0, 0.1, 2)

    rng = np.random.default_rng(1)
    k, c = np.exp(rng.uniform(np.log(0.5), np.log(50), 30)), np.exp(rng.uniform(0, np.log(1000), 30))
    tail = np.tile([fast.k, fast.C1], (30, 1))
    m1, _ = prob.loop.evaluate(np.column_stack([k, -c, tail]))
    m2, _ = prob.loop.evaluate(np.column_stack([c, -k, tail]))
    rel = np.abs(m1 - m2) / np.maximum(np.abs(m1), 1e-300)
    calm = m1[:, METRICS.index("saturation_time")] <= 0.1  # runs that do not ride the torque limit
    print(f"mirror (k, C1) -> (-C1, -k), 30 random gains, largest relative difference per metric, over the "
          f"{calm.sum()} runs at the torque limit for at most 0.1 s (over all 30):")
    print("  " + "  ".join(f"{name} {a:.1e} ({b:.1e})" for name, a, b in
                           zip(METRICS, rel[calm].max(axis=0), rel.max(axis=0))))

    print("tuner (allow_worse_tracking: the cost alone) from different lattices:")
    found = []
    for grid in (4, 9, 15):
        r = tune(Scenario.of(cfg, args.task, horizon=2.0), grid=grid, allow_worse_tracking=True)
        b = r.best
        found.append((b.k, b.C1, b.cost))
        print(f"  grid {grid:2d}: k={b.k:.4f} C1={b.C1:.4f} cost={b.cost:.7g}  ({r.evaluations} runs)")

    k0, c0 = found[1][0], -found[1][1]
    ks = np.geomspace(k0 / args.span, k0 * args.span, args.fine)
    cs = np.geomspace(c0 / args.span, c0 * args.span, args.fine)
    pts = np.array([(a, -b) for a in ks for b in cs])
    ev = prob.evaluate(pts)
    J = np.array([e.cost for e in ev]).reshape(args.fine, args.fine)
    i, j = np.unravel_index(np.argmin(J), J.shape)
    print(f"fine grid {args.fine} x {args.fine}, k in [{ks[0]:.3g}, {ks[-1]:.3g}], -C1 in [{cs[0]:.3g}, {cs[-1]:.3g}] "
          f"(steps of {100 * (ks[1] / ks[0] - 1):.2g} %): minimum {J[i, j]:.7g} at k={ks[i]:.4f} C1={-cs[j]:.4f}"
          f"{'  (on the grid edge)' if i in (0, args.fine - 1) or j in (0, args.fine - 1) else ''}")
    for kk, cc, jj in found:
        print(f"  tuner k={kk:.4f} C1={cc:.4f}: cost {jj:.7g}, {100 * (jj / J[i, j] - 1):+.3g} % against the grid "
              f"minimum, k/-C1 = {kk / -cc:.4f}")
    # across the diagonal at the optimum's geometric mean: k = g r, -C1 = g / r
    g = np.sqrt(k0 * c0)
    r = np.geomspace(1 / 1.5, 1.5, 11)
    cut = prob.evaluate(np.column_stack([g * r, -g / r]))
    print(f"across the diagonal at sqrt(k |C1|) = {g:.4g}: k/-C1 -> cost")
    print("  " + "  ".join(f"{a * a:.3g}: {e.cost:.6g}" for a, e in zip(r, cut)))


if __name__ == "__main__":
    main()
