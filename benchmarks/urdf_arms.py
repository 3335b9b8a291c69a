"""URDF arms: agreement of the spatial model with the planar model and with Pinocchio, and what generate costs.

Prints, for the URDF arms of ``tests/urdf/`` (and the Franka Panda when the
``example-robot-data`` package is installed):

- the paper's arm as a URDF against the planar Lagrangian model: largest
  relative difference of M, C q' + G and the tip over random states;
- each URDF arm's CasADi model against Pinocchio (M, C q' + G, tip, J, J' q',
  tip orientation) and its CasADi plant against Pinocchio's ABA;
- the wall time of ``fjm-codegen generate`` per task and the size of the
  emitted C (the machine may be shared: compare ratios, not seconds).

    python3 benchmarks/urdf_arms.py [--states 200] [--no-generate]
    python3 benchmarks/urdf_arms.py --write-panda panda.toml   # only write the Panda config used here

The Panda config has the joint task and the 3-D circle with the tool axis
down and a posture ``S``, and a 10 kHz exact-state ``[loop.ideal]``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

import casadi as ca
import numpy as np

from fjm_codegen.check import reference as ref
from fjm_codegen.config import schema
from fjm_codegen.model import planar
from fjm_codegen.model.plant import UNCERTAIN, plant_function

ROOT = Path(__file__).resolve().parent.parent
URDF = ROOT / "tests" / "urdf"
PANDA = """
[arm]
urdf = "{urdf}"
tip = "panda_hand"
motor_inertia = [0.4, 0.4, 0.3, 0.3, 0.1, 0.1, 0.1]
stiffness = [1.5e4, 1.5e4, 1e4, 1e4, 5e3, 5e3, 5e3]
torque_limit = [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]
gravity = [0.0, 0.0, -9.81]

[task.angle]
kind = "joint_angle"
q_d = ["0", "-0.5", "0", "-2", "0", "1.5", "0.8"]
slow = {{ k = 5.0, C1 = -20.0 }}
fast = {{ k = 10.0, C1 = -100.0 }}

[task.circle]
kind = "end_effector"
x_d = "0.45 + 0.1*cos(t)"
y_d = "0.1*sin(t)"
z_d = "0.5"
tool_axis = [0.0, 0.0, 1.0]
axis_d = ["0", "0", "-1"]
S = ["-10*q1 - 5*dq1", "-10*(q2 + 0.5) - 5*dq2", "-10*q3 - 5*dq3", "-10*(q4 + 2) - 5*dq4", "-10*q5 - 5*dq5",
     "-10*(q6 - 1.5) - 5*dq6", "-10*(q7 - 0.8) - 5*dq7"]
slow = {{ k = 5.0, C1 = -20.0 }}
fast = {{ k = 10.0, C1 = -100.0 }}

[loop.ideal]
rate = 10000.0
"""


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


def panda_config(tmp: Path, name: str = "panda.toml") -> Path | None:
    try:
        dist = metadata.distribution("example-robot-data")
    except metadata.PackageNotFoundError:
        return None
    urdf = Path(dist.locate_file("cmeel.prefix/share/example-robot-data/robots/panda_description/urdf/panda.urdf"))
    if not urdf.is_file():
        return None
    path = tmp / name
    path.write_text(PANDA.format(urdf=urdf.as_posix()))
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=200)
    parser.add_argument("--no-generate", action="store_true")
    parser.add_argument("--write-panda", metavar="PATH", help="write the Panda config to PATH and stop")
    args = parser.parse_args()
    if args.write_panda:
        written = panda_config(Path(args.write_panda).parent, Path(args.write_panda).name)
        print(f"wrote {args.write_panda}" if written else "example-robot-data is not installed")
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


if __name__ == "__main__":
    main()
