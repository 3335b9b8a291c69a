"""Disturbance estimation in the stateful controller: the bandwidth trade-off, and the delay the plant really has.

The ellipse controller with the gains ``tune --task ellipse --loop fci`` finds
(slow k = 31.7, C1 = -529; fast k = 12.4, C1 = -0.2; corrected fast law),
generated for the ``fci`` loop with ``disturbance = "none"`` and with
``disturbance = "estimated"`` at several ``disturbance_bandwidth`` values, runs
10 s through that loop from rest. Steady error is the max over 5-10 s, peak
torque the largest ``|u|`` after the first second. Plants:

- nominal: the controller's model;
- perturbed: both masses +10 % and motor friction 0.5 N m s/rad viscous and
  1 N m Coulomb per joint, unknown to the controller;
- ensemble: that friction, and every m, c, I per link and J, K per joint
  scaled by a factor uniform in ``[1 - U, 1 + U]`` (seeded), p95 and worst.

Then the build at the default bandwidth with the plant's true delay 0 and 2 samples,
and jittering between 1 and 2, on the nominal plant (``simulate --delay``,
``--delay-jitter``).

``--limits`` prints instead what limits the steady error: two gain sets (the robust
tuner's, paper fast law; the loop-tuned one above, corrected fast law) at
several bandwidths, each on the nominal plant without and with 1e-5 rad of
encoder noise, with both masses +10 % alone, and with the motor friction
alone (no encoder noise on those).

    python3 benchmarks/disturbance.py [--plants 10] [--uncertainty 0.1] [--bandwidths 5,10,20,40]
    python3 benchmarks/disturbance.py --limits [--bandwidths 10,20,40]
"""

from __future__ import annotations

import argparse
import tomllib
from dataclasses import replace

import numpy as np

from fjm_codegen import config
from fjm_codegen.config.schema import DISTURBANCE_BANDWIDTH as DEFAULT_BANDWIDTH
from fjm_codegen.model.plant import UNCERTAIN
from fjm_codegen.sim.simulate import simulate

TUNED = """
fast_law = "corrected"
slow = { k = 31.7, C1 = -529.0 }
fast = { k = 12.4, C1 = -0.2 }
"""


#: Gains found by a grid over the four gains (at 20 Hz bandwidth) with the plant's true delay 0, 1, 2 and
#: jittering 1-2 as the cost: slower fast loop (poles -200 and -100 rad/s), stiffer slow one.
DELAY_TOLERANT = """
fast_law = "corrected"
slow = { k = 80.0, C1 = -30.0 }
fast = { k = 2.0, C1 = -1.0 }
"""


#: The robust tuner's fci gains (``tune --task ellipse --loop fci --monte-carlo 20 --uncertainty 0.1``,
#: before its delay cases; docs/robustness.md), paper fast law.
ROBUST = """
slow = { k = 41.88, C1 = -148.4 }
fast = { k = 2.031, C1 = -8.566 }
"""


def limits(bandwidths: list[float]) -> None:
    """The steady error split by cause: the gains' own floor, encoder noise, mass error, friction."""
    print("| gains | bandwidth (Hz) | nominal, no noise (m) | nominal, 1e-5 rad noise (m) | masses +10 % (m) "
          "| friction (m) | peak after 1 s, noise (N m) |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, gains in (("robust (paper fast law)", ROBUST), ("loop-tuned (corrected fast law)", TUNED)):
        for b in bandwidths:
            cfg = tuned_config("estimated", b, gains=gains)
            arm = cfg.arm
            heavy = replace(arm, mass=tuple(1.1 * m for m in arm.mass))
            rough = replace(arm, motor_viscous=(0.5,) * arm.n, motor_coulomb=(1.0,) * arm.n)
            nom = figures(simulate(cfg, "ellipse", loop="fci", horizon=10.0))
            noisy = figures(simulate(cfg, "ellipse", loop="fci", horizon=10.0, encoder_noise=1e-5, noise_seed=1))
            mass = figures(simulate(cfg, "ellipse", loop="fci", horizon=10.0, plant=heavy))
            fric = figures(simulate(cfg, "ellipse", loop="fci", horizon=10.0, plant=rough))
            print(f"| {name} | {b:g} | {nom[0]:.3g} | {noisy[0]:.3g} | {mass[0]:.3g} | {fric[0]:.3g} "
                  f"| {noisy[1]:.4g} |")


def tuned_config(disturbance: str = "estimated", bandwidth: float | None = None, gains: str = TUNED):
    text = config.preset_path("paper").read_text()
    old = 'y_d  = "-0.6*cos(t)"\nslow = { k = 5.0, C1 = -20.0 }\nfast = { k = 10.0, C1 = -100.0 }\n'
    text = text.replace(old, 'y_d  = "-0.6*cos(t)"' + gains)
    data = tomllib.loads(text)
    data["loop"]["fci"]["disturbance"] = disturbance
    if bandwidth is not None:
        data["loop"]["fci"]["disturbance_bandwidth"] = bandwidth
    return config.schema.from_dict(data, source="tuned.toml")


def figures(run) -> tuple[float, float, str, int]:
    after = run.t >= 1.0
    return (run.metrics["error_steady"], float(np.max(np.abs(run.u[after]))), run.verdict,
            int(run.metrics["bad_status"]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plants", type=int, default=10)
    parser.add_argument("--uncertainty", type=float, default=0.1)
    parser.add_argument("--bandwidths", default="5,10,20,40")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--limits", action="store_true", help="print what limits the steady error instead")
    args = parser.parse_args()
    if args.limits:
        limits([float(b) for b in (args.bandwidths if args.bandwidths != "5,10,20,40" else "10,20,40").split(",")])
        return
    rng = np.random.default_rng(args.seed)
    n = 2
    thetas = 1.0 + args.uncertainty * rng.uniform(-1.0, 1.0, size=(args.plants, len(UNCERTAIN) * n))
    print("| controller | nominal: steady error (m) | peak (N m) | perturbed: steady error (m) | peak (N m) "
          f"| {args.plants} plants +/-{100 * args.uncertainty:g} %: p95 / worst (m) | verdicts |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | --- |")
    builds = [("disturbance none", tuned_config("none"))]
    builds += [(f"estimated, {float(b):g} Hz", tuned_config("estimated", float(b))) for b in args.bandwidths.split(",")]
    for label, cfg in builds:
        arm = cfg.arm
        plant = replace(arm, mass=tuple(1.1 * m for m in arm.mass), motor_viscous=(0.5,) * n,
                        motor_coulomb=(1.0,) * n)
        rough = replace(arm, motor_viscous=(0.5,) * n, motor_coulomb=(1.0,) * n)
        nom = figures(simulate(cfg, "ellipse", loop="fci", horizon=10.0))
        per = figures(simulate(cfg, "ellipse", loop="fci", horizon=10.0, plant=plant))
        ens = [figures(simulate(cfg, "ellipse", loop="fci", horizon=10.0, plant=rough, theta=th)) for th in thetas]
        err = np.array([e[0] for e in ens])
        verdicts = {v: sum(e[2] == v for e in ens) for v in sorted({e[2] for e in ens})}
        print(f"| {label} | {nom[0]:.3g} | {nom[1]:.4g} | {per[0]:.3g} | {per[1]:.4g} "
              f"| {np.percentile(err, 95):.3g} / {err.max():.3g} | {', '.join(f'{k} {v}' for k, v in verdicts.items())} |")
    print()
    print(f"| build ({DEFAULT_BANDWIDTH:g} Hz) | plant's true delay | nominal plant: verdict | steady error (m) | peak (N m) "
          "| samples with an error status | perturbed plant: verdict | steady error (m) |")
    print("| --- | --- | --- | ---: | ---: | ---: | --- | ---: |")
    for name, gains in (("loop-tuned gains", TUNED), ("delay-tolerant gains (slow k = 80, C1 = -30; fast k = 2, "
                                                       "C1 = -1)", DELAY_TOLERANT)):
        cfg = tuned_config("estimated", gains=gains)
        arm = cfg.arm
        plant = replace(arm, mass=tuple(1.1 * m for m in arm.mass), motor_viscous=(0.5,) * n,
                        motor_coulomb=(1.0,) * n)
        for label, changes in (("1 (as built)", {}), ("0", dict(plant_delay=0)), ("2", dict(plant_delay=2)),
                               ("jitter 1-2", dict(delay_jitter=True))):
            err, peak, verdict, bad = figures(simulate(cfg, "ellipse", loop="fci", horizon=10.0, **changes))
            perr, _, pverdict, _ = figures(simulate(cfg, "ellipse", loop="fci", horizon=10.0, plant=plant, **changes))
            print(f"| {name} | {label} | {verdict} | {err:.3g} | {peak:.4g} | {bad} | {pverdict} | {perr:.3g} |")


if __name__ == "__main__":
    main()
