"""The encoders' residual dead zone (``[loop.NAME] measurement_deadzone``) on the ``mcu`` loop: the nominal
plant's error and the ensemble's, per dead zone and disturbance bandwidth, with fixed gains.

    python3 benchmarks/deadzone.py [--plants 20] [--draws 10]

The gains and estimator are the robust ``mcu`` controller tuned before the dead zone existed
(``tune --task ellipse --loop mcu --monte-carlo 20 --uncertainty 0.1``: slow k = 81.19, C1 = -485.1; fast
k = 9.428, C1 = -8.917, the paper's fast law; process noise 0.1 N m, motor side x30, the Coulomb friction
fitted, designed at the link angles (0.2587, 2.637); the start-up shaping the tuner writes), 10 s of the
ellipse from rest, steady error the largest over 5-10 s. The runs are the compiled stateful C on the batch
loop engine, the gains as run-time inputs.

Columns printed (one markdown row per dead zone and bandwidth):

- ``nominal``: the nominal plant as the loop measures it (17-bit steps, no other noise): one run;
- ``nominal, D draws``: the median and largest over ``--draws`` runs of the nominal plant with 1e-7 rad of
  white noise on the angles (a hundredth of a step: the same plant, its steps falling a little otherwise:
  how much of the single run is luck);
- ``ensemble p95`` and ``worst``: the first ``--plants`` plant samples from 1000 of the preset's
  ``[uncertainty]`` (the robustness page's plants).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import numpy as np

from fjm_codegen.config.schema import from_dict, preset_path
from fjm_codegen.config.uncertainty import FRICTION, RELATIVE
from fjm_codegen.config.write import update_text
from fjm_codegen.design.closed_loop import METRICS
from fjm_codegen.design.robust_options import StartShaping
from fjm_codegen.design.sweep import evaluate_points
from fjm_codegen.model.plant import nominal_theta, sample_plants
from fjm_codegen.sim.scenario import Scenario

GAINS = {"slow": {"k": 81.19, "C1": -485.1}, "fast": {"k": 9.428, "C1": -8.917}}
LOOP = {"process_noise": 0.1, "motor_disturbance_scale": 30.0, "friction": "adapted",
        "estimator_pose": [0.2587, 2.637]}
ZONES = (0.0, 0.2, 0.3, 0.4)
BANDWIDTHS = (7.88, 5.0, 4.0, 3.0)


def config(zone: float, bandwidth: float):
    import tomllib

    text = update_text(preset_path("paper").read_text(encoding="utf-8"),
                       {"task.ellipse": GAINS,
                        "loop.mcu": {**LOOP, "disturbance_bandwidth": bandwidth, "measurement_deadzone": zone}})
    cfg = from_dict(tomllib.loads(text))
    return StartShaping.of(cfg.task("ellipse"), cfg.pinv).apply(cfg, "ellipse")


def errors(cfg, theta, seeds=None, noise=0.0) -> np.ndarray:
    task = cfg.task("ellipse")
    gains = [task.slow.k, task.slow.C1, task.fast.k, task.fast.C1]
    sc = Scenario.of(cfg, "ellipse", loop="mcu", horizon=10.0)
    m, div = evaluate_points(sc, np.tile(gains, (len(theta), 1)), theta, seeds=seeds, encoder_noise=noise,
                             progress=False)
    return np.where(div, np.inf, m[:, METRICS.index("error_steady")])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plants", type=int, default=20)
    parser.add_argument("--draws", type=int, default=10)
    args = parser.parse_args()
    base = config(0.0, BANDWIDTHS[0])
    off = {key: (0.0,) * base.arm.n for key in RELATIVE}
    off.update({key: ((0.0, 0.0),) * base.arm.n for key in FRICTION})
    draws = sample_plants(dataclasses.replace(base.uncertainty, encoder_noise=1e-7, **off), args.draws, 1000)
    plants = sample_plants(base.uncertainty, args.plants, 1000)
    start = time.perf_counter()
    print(f"| dead zone (steps) | bandwidth | nominal | nominal, {args.draws} draws: median / largest "
          f"| ensemble p95 ({args.plants} plants) | worst |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: |")
    for bandwidth in BANDWIDTHS:
        for zone in ZONES:
            cfg = config(zone, bandwidth)
            nominal = errors(cfg, nominal_theta(cfg.arm.n)[None, :])[0]
            drawn = errors(cfg, draws.theta, draws.seeds, draws.encoder_noise)
            ens = errors(cfg, plants.theta, plants.seeds, plants.encoder_noise)
            print(f"| {zone:g} | {bandwidth:g} Hz | {nominal:.3g} m | {np.median(drawn):.3g} / {np.max(drawn):.3g} m "
                  f"| {np.percentile(ens, 95):.3g} m | {np.max(ens):.3g} m |", flush=True)
    print(f"({time.perf_counter() - start:.0f} s)", file=sys.stderr)


if __name__ == "__main__":
    main()
