"""The robust tuner's last stage (``tune --monte-carlo N --nominal-error E``) run alone from a tuned config: what
a bound on the nominal plant costs the ensemble.

    python3 benchmarks/nominal_stage.py [--config benchmarks/robustness_configs/robust_mcu.toml] [--loop mcu]
        [--bound 3e-6] [--plants 100] [--draws 10] [--out nominal_stage.toml]

The stage starts from the config's controller (as the tuner's starts from the cheapest one it found) in the
boxes ``tune --task ellipse --loop L --monte-carlo 20 --uncertainty 0.1`` searches from the paper preset: the
tuning plants 0-19, the delay cases, the torque bound, the nominal plant judged on the median of
``NOMINAL_DRAWS`` runs. It prints the controller it starts from, the one it keeps and the closest to the bound
it found, each with:

- ``tuning p95``: the stage's cost, the p95 of the steady error over the 20 tuning plants;
- ``nominal (median of 5)``: what the stage judges;
- ``nominal``: one run of the nominal plant as the loop measures it, the gains as run-time inputs;
- ``generated, nominal``: the same with the controller ``generate`` writes, gains compiled in (the robustness
  page's column, its verdict beside it);
- ``nominal, D draws``: the median and largest over ``--draws`` runs with 1e-7 rad of white noise on the angles;
- ``p95`` and ``worst`` over ``--plants`` of the page's plants (samples 1000 on), which the stage never saw.

Steady error: the largest end-effector error over 5-10 s of the ellipse from rest, m. The kept controller's
config is written to ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

from fjm_codegen.config.schema import load, preset_path
from fjm_codegen.config.uncertainty import FRICTION, RELATIVE
from fjm_codegen.config.write import update_text
from fjm_codegen.design.closed_loop import METRICS
from fjm_codegen.design.robust import (DELAY_ERROR, EstimatorSetting, RobustSearch, SearchBoxes, TorqueBound,
                                       _nominal_stage, _RobustProblem, default_delay_cases)
from fjm_codegen.design.sweep import evaluate_points
from fjm_codegen.model.plant import nominal_theta, sample_plants
from fjm_codegen.sim.scenario import Scenario
from robustness import single  # the robustness page's run of a generated controller

CONFIG = Path(__file__).parent / "robustness_configs" / "robust_mcu.toml"


def errors(sc: Scenario, gains, theta, seeds=None, noise=0.0) -> np.ndarray:
    m, div = evaluate_points(sc, np.tile(gains, (len(theta), 1)), theta, seeds=seeds, encoder_noise=noise,
                             progress=False)
    return np.where(div, np.inf, m[:, METRICS.index("error_steady")])


def main() -> None:
    from fjm_codegen.cli.tune import ROBUST_K_BOUNDS, TORQUE_BOUND_FRACTION

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=CONFIG)
    parser.add_argument("--loop", default="mcu")
    parser.add_argument("--bound", type=float, default=3e-6)
    parser.add_argument("--plants", type=int, default=100)
    parser.add_argument("--draws", type=int, default=10)
    parser.add_argument("--out", type=Path, default=Path("nominal_stage.toml"))
    args = parser.parse_args()
    cfg, preset = load(args.config), load(preset_path("paper"))
    task = "ellipse"
    base = Scenario.of(cfg, task, loop=args.loop, horizon=10.0)
    model, source = base.loop.model, preset.loop(args.loop)
    search = RobustSearch(k_bounds=tuple(map(float, ROBUST_K_BOUNDS.split(":"))), progress=True,
                          delay_error=DELAY_ERROR, torque_bound=TorqueBound(TORQUE_BOUND_FRACTION, share=True),
                          nominal_error=args.bound)
    boxes = SearchBoxes.of(cfg, model, search, centre=source)
    plants = sample_plants(cfg.uncertainty, search.monte_carlo, search.seed)
    g = cfg.task(task)
    gains = [g.slow.k, g.slow.C1, g.fast.k, g.fast.C1]
    start_time = time.perf_counter()
    plain = _RobustProblem(base, plants, search, default_delay_cases(model.delay))
    start = plain.evaluate([gains], EstimatorSetting.of(model))[0]
    plain.bar.close()
    if not start.feasible:
        sys.exit(f"{args.config}: the config's controller is infeasible on the tuning plants: {start.reason}")
    stage = _RobustProblem(base, plants, search, default_delay_cases(model.delay), nominal_bound=args.bound)
    try:
        kept, closest = _nominal_stage(stage, start, boxes, search.max_evaluations)
    finally:
        stage.bar.close()
    seconds = time.perf_counter() - start_time
    first = stage.history[0]
    off = {key: (0.0,) * cfg.arm.n for key in RELATIVE}
    off.update({key: ((0.0, 0.0),) * cfg.arm.n for key in FRICTION})
    draws = sample_plants(dataclasses.replace(cfg.uncertainty, encoder_noise=1e-7, **off), args.draws, 1000)
    page = sample_plants(cfg.uncertainty, args.plants, 1000)
    theta0 = nominal_theta(cfg.arm.n)[None, :]
    print(f"{args.config.name}, loop {args.loop}, bound {args.bound:g} m: {len(stage.history)} controllers in the "
          f"stage ({seconds / 60:.1f} min); met: {kept.nominal_excess == 0 and kept.feasible}")
    text = args.config.read_text(encoding="utf-8")
    source_loop = tomllib.loads(text).get("loop", {}).get(args.loop, {})

    def config_text(e) -> str:
        keys = e.setting.loop_keys(first.setting.but(model=source_loop.get("disturbance_model", "constant"),
                                                     friction=source_loop.get("friction", "none")))
        updates = {f"task.{task}": {"slow": {"k": float(f"{e.k:.10g}"), "C1": float(f"{e.C1:.10g}")},
                                    "fast": {"k": float(f"{e.k_fast:.10g}"), "C1": float(f"{e.C1_fast:.10g}")}}}
        if keys:
            updates[f"loop.{args.loop}"] = keys
        return update_text(text, updates)

    print(f"| controller | gains (slow k, C1; fast k, C1) | estimator | tuning p95 | nominal (median of 5) "
          f"| nominal | generated, nominal | nominal, {args.draws} draws: median / largest "
          f"| p95 ({args.plants} plants) | worst |")
    print("| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    with tempfile.TemporaryDirectory() as tmp:
        for label, e in (("start", first), ("kept", kept), ("closest", closest)):
            sc = stage.scenario(e.setting)
            nom = errors(sc, e.gains(), theta0)[0]
            path = Path(tmp) / f"{label}.toml"
            path.write_text(config_text(e), encoding="utf-8")
            generated = single(load(path), args.loop)
            drawn = errors(sc, e.gains(), draws.theta, draws.seeds, draws.encoder_noise)
            ens = errors(sc, e.gains(), page.theta, page.seeds, page.encoder_noise)
            print(f"| {label} | {e.k:.4g}, {e.C1:.4g}; {e.k_fast:.4g}, {e.C1_fast:.4g} |{e.setting.describe()} "
                  f"| {e.percentile_error:.3g} | {e.nominal_error:.3g} | {nom:.3g} | {generated['steady']:.3g} "
                  f"({generated['verdict']}) | {np.median(drawn):.3g} / {np.max(drawn):.3g} "
                  f"| {np.percentile(ens, 95):.3g} | {np.max(ens):.3g} |", flush=True)
    args.out.write_text(config_text(kept), encoding="utf-8")
    print(f"{args.out}: the kept controller's config")

if __name__ == "__main__":
    main()
