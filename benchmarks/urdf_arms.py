"""URDF arms: agreement of the spatial model with the planar model and with Pinocchio, and what generate costs.

Prints, for the URDF arms of ``tests/urdf/`` (and the Franka Panda when the
``example-robot-data`` package is installed):

- the paper's arm as a URDF against the planar Lagrangian model: largest
  relative difference of M, C q' + G and the tip over random states;
- each URDF arm's CasADi model against Pinocchio (M, C q' + G, tip, J, J' q',
  tip orientation) and its CasADi plant against Pinocchio's ABA;
- the wall time of ``fjm-codegen generate`` per task and the size of the
  emitted C (the machine may be shared: compare ratios, not seconds).

- the wall time of ``fjm-codegen simulate --task circle --loop fci --horizon 10``
  of the Panda: a first run with an empty build cache, the same command again
  (the engine's objects from the cache) and with the cache off; then the same
  stages timed one by one in this process (config, law, estimator design, C
  emission, engine compile, the run).

    python3 benchmarks/urdf_arms.py [--states 200] [--no-generate]
    python3 benchmarks/urdf_arms.py --loop-only [--config tuned.toml]   # only the loop's wall time

The Panda config is ``examples/panda/panda.toml`` (its URDF from
``example-robot-data``): the joint task and the 3-D circle with the tool axis
down and a posture ``S``, with its ``[loop.ideal]`` and ``[loop.fci]``.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

from fjm_codegen.check import reference as ref
from fjm_codegen.config import schema
from fjm_codegen.model import planar
from fjm_codegen.model.plant import UNCERTAIN, plant_function

ROOT = Path(__file__).resolve().parent.parent
URDF = ROOT / "tests" / "urdf"
PANDA_EXAMPLE = ROOT / "examples" / "panda"


def rel(a, b) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


def model_function(model) -> ca.Function:
    p = model.end_effector()
    J = ca.jacobian(p, model.q)
    outs = [model.D, ca.mtimes(model.C, model.dq) + model.G, p, J, ca.jtimes(ca.mtimes(J, model.dq), model.q, model.dq)]
    if getattr(model, "tip_rotation", None) is not None:
        outs.append(model.tip_rotation)
    return ca.Function("f", [model.q, model.dq], outs)


def states(n: int, count: int, seed: int):
    rng = np.random.default_rng(seed)
    return rng.uniform(-np.pi, np.pi, (count, n)), rng.uniform(-4.0, 4.0, (count, n))


def planar_equivalence(count: int) -> None:
    spatial = model_function(planar.derive(schema.load(URDF / "paper_arm.toml").arm))
    flat = model_function(planar.derive(schema.load(None).arm))
    q, dq = states(2, count, 0)
    worst = np.zeros(3)
    for k in range(count):
        s, p = spatial(q[k], dq[k]), flat(q[k], dq[k])
        worst = np.maximum(worst, [rel(s[0], p[0]), rel(s[1], p[1]), rel(np.array(s[2])[:2], p[2])])
    print(f"paper arm as URDF vs planar model, {count} states: M {worst[0]:.2e}, C q' + G {worst[1]:.2e}, "
          f"tip {worst[2]:.2e} (relative)")


def pinocchio_agreement(name: str, cfg, count: int) -> None:
    import pinocchio as pin

    arm, n = cfg.arm, cfg.arm.n
    f = model_function(planar.derive(arm))
    q, dq = states(n, count, 1)
    body = ref.rigid_body(arm, q, dq)
    labels = ("M", "C q' + G", "tip", "J", "J' q'", "R")
    want = (body.M, body.h, body.tip, body.jac, body.jdot_dq, body.rot)
    worst = dict.fromkeys(labels, 0.0)
    for k in range(count):
        for label, g, w in zip(labels, f(q[k], dq[k]), want):
            worst[label] = max(worst[label], rel(np.array(g).reshape(w[k].shape), w[k]))
    plant = plant_function(arm)
    model, _, layout = ref._pinocchio_model(arm.urdf_path, arm.chain.tip, tuple(j.name for j in arm.chain.joints),
                                            tuple(arm.gravity_vector))
    data = model.createData()
    rng = np.random.default_rng(2)
    K = np.asarray(arm.stiffness)
    aba = 0.0
    for k in range(count):
        q_m = q[k] + rng.normal(0.0, 0.01, n)
        dx = np.array(plant(np.concatenate([q[k], dq[k], q_m, dq[k]]), np.zeros(n),
                            np.ones(len(UNCERTAIN) * n))).ravel()
        x, v = pin.neutral(model), np.zeros(model.nv)
        for i, (iq, iv, circle) in enumerate(layout):
            if circle:
                x[iq], x[iq + 1] = np.cos(q[k, i]), np.sin(q[k, i])
            else:
                x[iq] = q[k, i]
            v[iv] = dq[k, i]
        tau = np.zeros(model.nv)
        index = [iv for _, iv, _ in layout]
        tau[index] = K * (q_m - q[k])
        aba = max(aba, rel(dx[n:2 * n], pin.aba(model, data, x, v, tau)[index]))
    parts = ", ".join(f"{label} {v:.2e}" for label, v in worst.items())
    print(f"{name} ({n} joints) vs Pinocchio, {count} states: {parts}; plant vs ABA {aba:.2e} (relative)")


def generate_cost(name: str, config: Path) -> None:
    cfg = schema.load(config)
    with tempfile.TemporaryDirectory() as d:
        for task in cfg.tasks:
            start = time.perf_counter()
            subprocess.run([sys.executable, "-m", "fjm_codegen", "generate", "--config", str(config), "--out", d,
                            "--task", task], check=True, capture_output=True)
            wall = time.perf_counter() - start
            size = (Path(d) / task / f"fjm_{task}.c").stat().st_size
            print(f"{name} task {task}: generate {wall:.1f} s wall, {size / 1024:.0f} KB of C")


def panda_config(tmp: Path) -> Path | None:
    """``examples/panda/panda.toml`` with its URDF in ``tmp`` (None without ``example-robot-data``)."""
    spec = importlib.util.spec_from_file_location("panda_fetch_urdf", PANDA_EXAMPLE / "fetch_urdf.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # before running it: its dataclass looks its module up
    spec.loader.exec_module(module)
    try:
        return module.panda_config(tmp)
    except module.FetchError:
        return None


def loop_wall(config: Path, task: str, loop: str, horizon: float):
    """Wall time of ``fjm-codegen simulate --loop`` as a user runs it, and where it goes, stage by stage."""
    cmd = [sys.executable, "-m", "fjm_codegen", "simulate", "--config", str(config), "--task", task,
           "--loop", loop, "--horizon", f"{horizon:g}"]
    with tempfile.TemporaryDirectory() as store:
        walls = {}
        # a first run (nothing compiled yet: an empty build cache), then the same command again (the cache's objects)
        for name, cache in (("first run", store), ("second run", store), ("cache off", "off")):
            start = time.perf_counter()
            done = subprocess.run(cmd, check=True, capture_output=True, text=True,
                                  env={**os.environ, "FJM_CODEGEN_CACHE": cache})
            walls[name] = time.perf_counter() - start
    summary = done.stdout.strip().splitlines()[0] if done.stdout.strip() else ""
    print(f"panda simulate --task {task} --loop {loop} --horizon {horizon:g}: "
          + ", ".join(f"{name} {sec:.1f} s wall" for name, sec in walls.items())
          + f" (second / first {walls['second run'] / walls['first run']:.2f}; {summary})")
    # the same stages in this process: config, law + estimator + C, engine compile, the run
    from fjm_codegen.codegen.emit import emit_controller
    from fjm_codegen.law.estimator import design
    from fjm_codegen.law.uk import build_law
    from fjm_codegen.sim import loop as loop_engine
    from fjm_codegen.sim.loop import Engine, task_error_function

    stages = []
    t0 = time.perf_counter()
    cfg = schema.load(config)
    stages.append(("config", time.perf_counter() - t0))
    t0 = time.perf_counter()
    model, task_obj, model_loop = planar.derive(cfg.arm), cfg.tasks[task], cfg.loops[loop]
    law = build_law(model, task_obj, cfg.pinv)
    stages.append(("law", time.perf_counter() - t0))
    t0 = time.perf_counter()
    estimator = design(cfg.arm, model_loop)
    stages.append(("estimator", time.perf_counter() - t0))
    t0 = time.perf_counter()
    emitted = emit_controller(law, "double", cfg.source, estimator=estimator)
    stages.append(("emit C", time.perf_counter() - t0))
    t0 = time.perf_counter()
    saved = os.environ.get("FJM_CODEGEN_CACHE")
    os.environ["FJM_CODEGEN_CACHE"] = "off"  # the compile itself, not the cache
    eng = Engine(cfg.arm, task_error_function(model, task_obj), source=emitted, task=task)
    if saved is None:
        del os.environ["FJM_CODEGEN_CACHE"]
    else:
        os.environ["FJM_CODEGEN_CACHE"] = saved
    c_size = max(len(text.encode()) for path, text in emitted.files.items() if path.endswith(".c"))
    opt = loop_engine.controller_opt(c_size)
    stages.append((f"compile (controller at {opt}, engine at -O2, in parallel)",
                   time.perf_counter() - t0))
    t0 = time.perf_counter()
    nominal = eng.run(np.zeros(eng.ny), horizon=horizon, loop=model_loop)
    stages.append(("run", time.perf_counter() - t0))
    print("  stages in one process: " + ", ".join(f"{name} {sec:.1f} s" for name, sec in stages))
    return eng, model_loop, nominal["metrics"]


def ensemble(eng, model_loop, nominal: dict, horizon: float, count: int, bound: float) -> None:
    """Steady error (max over the second half) of the nominal plant beside ``count`` perturbed plants.

    The plants are samples ``0 .. count-1`` of :func:`fjm_codegen.model.plant.sample_plants` with every
    parameter within ``+/-bound`` (``simulate --plant-sample K --uncertainty BOUND`` runs plant K alone).
    """
    from fjm_codegen.config.uncertainty import Uncertainty
    from fjm_codegen.model.plant import sample_plants
    from fjm_codegen.sim.loop import METRICS

    plants = sample_plants(Uncertainty.relative(eng.n, bound), count)
    start = time.perf_counter()
    metrics, _ = eng.batch(np.zeros((count, 0)), plants.theta, horizon=horizon, loop=model_loop)
    wall = time.perf_counter() - start
    steady = metrics[:, METRICS.index("error_steady")]
    diverged = metrics[:, METRICS.index("diverged_at")] >= 0
    peak = metrics[:, METRICS.index("peak_torque_after")]
    print(f"  steady error over [{horizon / 2:g}, {horizon:g}] s: nominal {nominal['error_steady']:.3g} m "
          f"(peak after the transient {nominal['peak_torque_after']:.3g} N m); {count} plants +/-{100 * bound:g} %: "
          f"p95 {np.percentile(steady, 95):.3g} m, worst {steady.max():.3g} m, peak {peak.max():.3g} N m, "
          f"{int(diverged.sum())} diverged ({wall:.0f} s wall)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=200)
    parser.add_argument("--no-generate", action="store_true")
    parser.add_argument("--loop-only", action="store_true",
                        help="only the Panda's simulate --loop fci wall time (and its stages)")
    parser.add_argument("--config", type=Path, default=None,
                        help="with --loop-only: a Panda config (one tune --loop fci wrote); default: the example's")
    parser.add_argument("--horizon", type=float, default=10.0, help="simulated time of the loop run, s")
    parser.add_argument("--plants", type=int, default=8, help="perturbed plants of the loop's ensemble")
    parser.add_argument("--uncertainty", type=float, default=0.1,
                        help="relative bound of every parameter of the ensemble's plants")
    args = parser.parse_args()
    if args.loop_only:
        with tempfile.TemporaryDirectory() as tmp:
            config = args.config or panda_config(Path(tmp))
            if config is None:
                print("panda: skipped (pip install example-robot-data)")
                return
            ensemble(*loop_wall(config, "circle", "fci", args.horizon), args.horizon, args.plants, args.uncertainty)
        return
    planar_equivalence(args.states)
    arms = [("spatial3", URDF / "spatial3.toml"), ("arm3", ROOT / "examples" / "urdf_arm" / "arm3.toml")]
    with tempfile.TemporaryDirectory() as tmp:
        panda = panda_config(Path(tmp))
        if panda is not None:
            arms.append(("panda", panda))
        else:
            print("panda: skipped (pip install example-robot-data)")
        for name, path in arms:
            pinocchio_agreement(name, schema.load(path), args.states if name != "panda" else min(args.states, 50))
        if not args.no_generate:
            for name, path in arms:
                generate_cost(name, path)
        if panda is not None:
            ensemble(*loop_wall(panda, "circle", "fci", args.horizon), args.horizon, args.plants, args.uncertainty)


if __name__ == "__main__":
    main()
