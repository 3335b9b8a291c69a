"""Where the stateful controller stops tracking as its fast poles approach the control rate.

For the paper's arm and the ellipse, through loops like ``fci`` (one sample of
delay, 20-bit encoders, rates estimated) at several rates, the stateful
controller ``generate --loop`` emits runs 10 s from rest with fast gains whose
fastest pole ``|lambda_max| = max(k, |C1|) / sqrt(mu)`` puts ``|lambda_max| T``
between 0.5 and 3, both fast laws, the paper's slow gains and the ones tuned
for ``fci``. It prints, per case, the verdict and the steady error (max over
5-10 s) at each ``|lambda_max| T``, and the largest ``|lambda_max| T`` up to
which every run is ``ok`` with a steady error within 2x that at
``|lambda_max| T = 0.5`` (over the cases that track at 0.5). The bound of
:data:`fjm_codegen.law.estimator.STEP_RATE_BOUND` rests on it.

    python3 benchmarks/stateful_rate.py
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time

import numpy as np

from fjm_codegen.config import schema as config
from fjm_codegen.design.closed_loop import closed_loop
from fjm_codegen.sim.loop import METRICS
from fjm_codegen.sim.scenario import Scenario
from fjm_codegen.sim.verdict import classify, task_scale

RATIOS = (0.5, 1.0, 1.25, 1.5, 1.625, 1.75, 1.875, 2.0, 2.25, 2.5, 3.0)
RATES = (1000.0, 2000.0, 5000.0)
SLOW = {"paper slow gains": (5.0, -20.0), "fci-tuned slow gains": (31.7, -529.0)}
FAST_C1_SHARE = 0.0161  # C1_fast / k_fast of the gains tuned for fci (12.4, -0.2)
HORIZON = 10.0


def main() -> None:
    paper = config.load()
    scale = task_scale(paper.arm, paper.task("ellipse"))
    root = math.sqrt(1.0 / min(paper.arm.stiffness))
    edges = []
    start = time.perf_counter()
    for fast_law in ("paper", "corrected"):
        cfg = dataclasses.replace(paper, tasks={**paper.tasks, "ellipse": dataclasses.replace(
            paper.task("ellipse"), fast_law=fast_law)})
        for rate in RATES:
            loop = dataclasses.replace(paper.loop("fci"), name=f"fci_{rate:g}", rate=rate)
            cl = closed_loop(Scenario.of(cfg, "ellipse", horizon=HORIZON, loop=loop))
            for what, (k, c1) in SLOW.items():
                gains = []
                for ratio in RATIOS:
                    k_fast = ratio * rate * root  # |lambda_max| = k_fast / sqrt(mu)
                    gains.append([k, c1, k_fast, -FAST_C1_SHARE * k_fast])
                metrics, _ = cl.evaluate(np.array(gains), workers=2)
                rows = [dict(zip(METRICS, m)) for m in metrics]
                verdicts = [classify(m, HORIZON, scale) for m in rows]
                steady = [m["error_steady"] for m in rows]
                edge = 0.0
                for ratio, v, e in zip(RATIOS, verdicts, steady):
                    if v != "ok" or not e <= 2 * steady[0]:
                        break
                    edge = ratio
                if verdicts[0] == "ok":  # a case that does not track even with slow fast poles says nothing here
                    edges.append(edge)
                cells = "  ".join(f"{r:g}:{v}/{e:.2e}" if v != "diverged" else f"{r:g}:{v}"
                                  for r, v, e in zip(RATIOS, verdicts, steady))
                head = f"tracks up to |lambda|T = {edge:g}" if verdicts[0] == "ok" else "does not track at 0.5"
                print(f"{fast_law:9s} {rate:6g} Hz {what:21s} {head}   {cells}", flush=True)
    print(f"smallest edge over the {len(edges)} cases that track at 0.5: |lambda_max| T = {min(edges):g} "
          f"({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    sys.exit(main())
