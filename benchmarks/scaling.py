"""How the emitted law grows with the number of joints.

For planar arms of 2 to 7 links (:func:`planar_arm`), each with a joint-angle
task (``joint``, n constraint rows) and a 2-row end-effector task (``tip``, a
circle in front of the arm), it prints:

- ``C source``: the size of the double controller's ``.c`` (KB);
- ``x86 instr/step``: x86-64 instructions per call of ``fjm_<task>_control``,
  double, ``-O2``, counted with valgrind callgrind (mean over the states of
  :func:`fjm_codegen.target.make_cases`);
- ``M4F .text``: ``.text`` of the float controller's object for the Cortex-M4F
  (the target flags of :mod:`fjm_codegen.target.toolchain`, ``-Os``), KB;
- ``generate``: seconds to derive the arm, build the law and print both builds.

A URDF arm (the Franka Panda) gets a row when the config loader knows
``arm.urdf`` (``examples/panda/panda.toml``, or ``--urdf-config PATH``); otherwise
the script says so and skips it.

Run from the repository root::

    python3 benchmarks/scaling.py                # 2..7 links, both tasks
    python3 benchmarks/scaling.py --links 2 4    # a subset
    python3 benchmarks/scaling.py --csv scaling.csv
    python3 benchmarks/scaling.py --fast-law corrected   # the corrected fast law (e_s' by AD)

``--csv PATH`` writes one row per controller with the columns ``arm``,
``links``, ``task``, ``rows`` (constraint rows m), ``c_source_bytes``,
``x86_instructions`` (per step), ``m4f_text_bytes`` and ``generate_s``.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

from tqdm import tqdm

from fjm_codegen import target
from fjm_codegen.codegen.emit import emit_controller, pinv_for
from fjm_codegen.config import schema
from fjm_codegen.law.uk import build_law
from fjm_codegen.model.planar import derive

#: States per controller for the instruction count.
STATES = 20


def planar_arm(n: int, fast_law: str = "paper") -> dict:
    """The config (as a dict) of an n-link planar arm about 1 m long, with a joint and a tip task.

    Both tasks use the fast law ``fast_law`` (``paper`` or ``corrected``).
    """
    length = [round(1.0 / n, 4)] * n
    mass = [round(2.0 * (1.0 - 0.08 * i), 4) for i in range(n)]
    arm = dict(
        mass=mass, length=length, com=[round(0.5 * v, 4) for v in length],
        inertia=[round(m * l * l / 12, 6) for m, l in zip(mass, length)],
        motor_inertia=[0.02] * n, stiffness=[4000.0] * n, torque_limit=500.0,
    )
    joint = dict(kind="joint_angle", q_d=[f"{0.3 / (1 + i):.4g}*sin(t)" for i in range(n)],
                 slow=dict(k=5.0, C1=-20.0), fast=dict(k=10.0, C1=-100.0))
    tip = dict(kind="end_effector", x_d="0.6 + 0.1*cos(t)", y_d="0.2 + 0.1*sin(t)",
               slow=dict(k=5.0, C1=-20.0), fast=dict(k=10.0, C1=-100.0))
    joint["fast_law"] = tip["fast_law"] = fast_law
    if n > 2:  # a redundant arm needs a posture term in the null space
        tip["S"] = [f"-10*q{i + 1} - 2*dq{i + 1}" for i in range(n)]
    return dict(arm=arm, task=dict(joint=joint, tip=tip))


def measure(cfg: schema.Config, label: str, links: int, tasks: list[str]) -> list[dict]:
    rows = []
    for task in tasks:
        start = time.perf_counter()
        model = derive(cfg.arm)
        spec = cfg.task(task)
        built = {real: emit_controller(build_law(model, spec, pinv_for(cfg.pinv, real)), real, cfg.source)
                 for real in ("double", "float")}
        seconds = time.perf_counter() - start
        double = built["double"]
        source = next(text for rel, text in double.files.items() if rel.endswith(".c"))
        cases = target.make_cases(cfg, task, "double", STATES)
        host = target.host_cost(double, cases, passes=1)
        fp = target.footprint(built["float"])
        rows.append(dict(arm=label, links=links, task=task, rows=_rows(cfg, task, links),
                         c_source_bytes=len(source.encode()), x86_instructions=host.instructions,
                         m4f_text_bytes=fp.text, generate_s=seconds))
    return rows


def _rows(cfg: schema.Config, task: str, links: int) -> int:
    spec = cfg.task(task)
    if spec.kind in ("joint_angle", "joint_velocity"):
        return links
    if spec.kind == "end_effector":  # the tip's position rows, then three of a tool axis
        return len(spec.position_d) + (3 if spec.tool_axis is not None else 0)
    return -1


#: The Panda config of the URDF example, measured unless ``--urdf-config`` names another.
PANDA_CONFIG = Path(__file__).resolve().parent.parent / "examples" / "panda" / "panda.toml"


def urdf_config(path: Path = PANDA_CONFIG) -> schema.Config | None:
    """The URDF arm of ``path``, or ``None`` (with a message) when the loader has no ``arm.urdf``."""
    arm = schema.Arm.__dataclass_fields__
    if "urdf" not in arm:
        print("Panda row skipped: this version's config loader does not read arm.urdf", file=sys.stderr)
        return None
    try:
        return schema.load(path)
    except (OSError, schema.ConfigError) as exc:
        print(f"Panda row skipped: {exc}", file=sys.stderr)
        return None


def table(rows: list[dict]) -> str:
    out = ["| arm | task | rows | C source | x86 instr/step | M4F .text | generate |",
           "| --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        out.append(f"| {r['arm']} | {r['task']} | {r['rows']} | {r['c_source_bytes'] / 1024:.0f} KB | "
                   f"{r['x86_instructions']:,.0f} | {r['m4f_text_bytes'] / 1024:.0f} KB | {r['generate_s']:.1f} s |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--links", type=int, nargs="+", default=list(range(2, 8)))
    parser.add_argument("--tasks", nargs="+", default=["joint", "tip"])
    parser.add_argument("--fast-law", choices=["paper", "corrected"], default="paper")
    parser.add_argument("--no-urdf", action="store_true", help="skip the Panda row")
    parser.add_argument("--urdf-config", type=Path, default=PANDA_CONFIG, help="the URDF arm's config")
    parser.add_argument("--csv", type=Path)
    args = parser.parse_args(argv)
    missing = target.missing_tools()
    if missing:
        print(f"needs {', '.join(missing)} on PATH", file=sys.stderr)
        return 2
    rows = []
    for n in tqdm(args.links, desc="arms"):
        cfg = schema.from_dict(planar_arm(n, args.fast_law), f"<planar {n}-link>")
        rows += measure(cfg, f"planar {n}-link", n, args.tasks)
    panda = None if args.no_urdf else urdf_config(args.urdf_config)
    if panda is not None:
        rows += measure(panda, "Panda (URDF)", panda.arm.n, list(panda.tasks))
    print(table(rows))
    if args.csv:
        with args.csv.open("w", newline="", encoding="utf-8") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
