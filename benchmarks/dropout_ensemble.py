"""Recovery after a dropout, on the nominal plant and on an ensemble of perturbed plants.

The ellipse controller with the gains ``tune --task ellipse --loop fci`` finds
(slow k = 31.7, C1 = -529; fast k = 12.4, C1 = -0.2; corrected fast law),
generated for the ``fci`` loop, runs 10 s through that loop with ``N`` samples
lost from ``T`` s. Every plant parameter of :data:`fjm_codegen.model.plant.UNCERTAIN`
(m, c, I per link, J, K per joint) is scaled by a factor uniform in
``[1 - U, 1 + U]`` (seeded), unknown to the controller. Printed per dropout:
the samples with zero torque (a controller error status) and the steady error
(max over 8.5-10 s, after the recovery), for the nominal plant and the
ensemble's p95 and worst.

    python3 benchmarks/dropout_ensemble.py [--plants 20] [--uncertainty 0.05]
"""

from __future__ import annotations

import argparse

import numpy as np

from fjm_codegen import config
from fjm_codegen.model.plant import UNCERTAIN
from fjm_codegen.sim.simulate import simulate

TUNED = """
slow = { k = 31.7, C1 = -529.0 }
fast = { k = 12.4, C1 = -0.2 }
fast_law = "corrected"
"""
DROPOUTS = ((3.0, 2000), (6.0, 1000))


def tuned_config():
    import tomllib

    text = config.preset_path("paper").read_text()
    old = 'y_d  = "-0.6*cos(t)"\nslow = { k = 5.0, C1 = -20.0 }\nfast = { k = 10.0, C1 = -100.0 }\n'
    return config.schema.from_dict(tomllib.loads(text.replace(old, 'y_d  = "-0.6*cos(t)"' + TUNED)),
                                   source="tuned.toml")


def figures(cfg, dropout, theta):
    run = simulate(cfg, "ellipse", loop="fci", horizon=10.0, dropout=dropout, theta=theta)
    late = run.t >= 8.5
    return int(np.sum(run.status == 4)), float(np.max(run.error[late])), run.verdict


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plants", type=int, default=20)
    parser.add_argument("--uncertainty", type=float, default=0.05)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    cfg = tuned_config()
    rng = np.random.default_rng(args.seed)
    thetas = 1.0 + args.uncertainty * rng.uniform(-1.0, 1.0, size=(args.plants, len(UNCERTAIN) * cfg.arm.n))
    print("| dropout | plant | zero-torque samples | steady error 8.5-10 s (m) | verdicts |")
    print("| --- | --- | ---: | ---: | --- |")
    for dropout in DROPOUTS:
        lost, err, verdict = figures(cfg, dropout, None)
        print(f"| `{dropout[0]:g},{dropout[1]}` | nominal | {lost} | {err:.3g} | {verdict} |")
        rows = [figures(cfg, dropout, theta) for theta in thetas]
        lost = np.array([r[0] for r in rows])
        err = np.array([r[1] for r in rows])
        verdicts = {v: sum(r[2] == v for r in rows) for v in sorted({r[2] for r in rows})}
        print(f"| `{dropout[0]:g},{dropout[1]}` | {args.plants} plants +/-{100 * args.uncertainty:g} %: p95 / worst "
              f"| {np.percentile(lost, 95):.0f} / {lost.max()} | {np.percentile(err, 95):.3g} / {err.max():.3g} "
              f"| {', '.join(f'{k} {v}' for k, v in verdicts.items())} |")


if __name__ == "__main__":
    main()
