"""Speed of ``fjm-codegen verify``: the paper's three tasks at 10,000 states each.

Prints, per task, where the time goes (the steps of
:func:`fjm_codegen.check.verify.verify_controller`, timed one by one):

- compile: the generated C and its batch harness, with the system compiler;
- placement: :func:`fjm_codegen.check.verify.sample_states` (inverse kinematics, slow law, fast-part scaling);
- C: the compiled controller at every state, one call;
- reference: the NumPy law at every state, one batch;

and the same placement and reference state by state (a batch of one per
state, on ``--per-state`` states) with the ratio per state. Then the wall
time of the command itself, ``python -m fjm_codegen verify``, in a
subprocess. The machine may be shared: the ratios are the figures to compare.

    python3 benchmarks/verify_speed.py [--samples 10000] [--per-state 300] [--dir generated]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from fjm_codegen.check.reference import ReferenceController
from fjm_codegen.check.verify import _near_manifold, sample_states
from fjm_codegen.codegen.harness import CompiledController
from fjm_codegen.config import schema as config

ROOT = Path(__file__).resolve().parent.parent
TASKS = ("angle", "velocity", "ellipse")


def timed(fn):
    start = time.perf_counter()
    result = fn()
    return time.perf_counter() - start, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=10_000)
    parser.add_argument("--per-state", type=int, default=300, help="states timed one by one (0: skip)")
    parser.add_argument("--dir", default=str(ROOT / "generated"))
    args = parser.parse_args()
    cfg = config.load()
    totals = np.zeros(5)
    print(f"{'task':<10} {'compile':>8} {'placement':>10} {'C':>8} {'reference':>10} {'total':>8}   "
          f"per state, one by one / batched: placement, reference")
    for name in TASKS:
        t_compile, controller = timed(lambda: CompiledController(Path(args.dir) / name))
        reference = ReferenceController(cfg.arm, cfg.task(name), cfg.pinv)
        rng = np.random.default_rng([0, args.samples, *name.encode()])  # as verify_controller seeds it
        t_place, (t, x, singular) = timed(lambda: sample_states(reference, args.samples, rng))
        t_c, _ = timed(lambda: controller.batch_raw(t, x))
        t_ref, _ = timed(lambda: reference.parts(t, x))
        split = np.array([t_compile, t_place, t_c, t_ref, t_compile + t_place + t_c + t_ref])
        totals += split
        ratios = ""
        if args.per_state:
            k = min(args.per_state, args.samples)
            one_rng = np.random.default_rng(1)  # each state placed near the manifold (95 % are), alone
            t_one_place, _ = timed(lambda: [_near_manifold(reference, t[i:i + 1], one_rng, singular[i:i + 1])
                                            for i in range(k)])
            t_one_ref, _ = timed(lambda: [reference.parts(t[i], x[i]) for i in range(k)])
            per_place = (t_one_place / k) / (t_place / args.samples)
            per_ref = (t_one_ref / k) / (t_ref / args.samples)
            ratios = (f"   {1e3 * t_one_place / k:.2f} / {1e3 * t_place / args.samples:.3f} ms "
                      f"({per_place:.0f}x), {1e3 * t_one_ref / k:.2f} / {1e3 * t_ref / args.samples:.4f} ms "
                      f"({per_ref:.0f}x)")
        print(f"{name:<10} " + " ".join(f"{v:>{w}.2f}" for v, w in zip(split, (8, 10, 8, 10, 8))) + " s" + ratios)
    print(f"{'sum':<10} " + " ".join(f"{v:>{w}.2f}" for v, w in zip(totals, (8, 10, 8, 10, 8))) + " s")
    cmd = [sys.executable, "-m", "fjm_codegen", "verify", "--dir", args.dir, "--samples", str(args.samples)]
    t_cli, proc = timed(lambda: subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT))
    print(proc.stdout.rstrip())
    if proc.returncode != 0:
        print(proc.stderr.rstrip())
    print(f"fjm-codegen verify (one process, imports and compilation included): {t_cli:.2f} s wall")


if __name__ == "__main__":
    main()
