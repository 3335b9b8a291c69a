"""How much angle noise identification tolerates: the noise table of docs/identification.md.

Designs the excitation with ``fjm-codegen excite`` on the paper preset (10 s,
fast gains k = 5, C1 = -5 for a 1 kHz loop), runs it with ``fjm-codegen
simulate`` on the true plant of docs/identification.md (up to 20 % off the
preset, with motor friction) through a 1 kHz loop with 20-bit link and motor
encoders and white angle noise of each level (``[loop.log] noise``, added
before the quantisation), for 10 s (the two periods the design has; the
first holds the start transient) and for 40 s (eight periods), and
identifies the measured angles (``--measured``). Prints, per noise level and
log length, the noise estimated from the log, the periods averaged, and the
error of every parameter the true plant has (``*``: relative standard error
above the 1 % at which it counts as determined), and writes the table into
docs/identification.md (block ``identification_noise``) with ``--write``.

    python3 benchmarks/identification_noise.py [--write]
"""
from __future__ import annotations

import argparse
import contextlib
import io
import tempfile
import time
import tomllib
from pathlib import Path

import doc_markers
import numpy as np
import tomlkit

from fjm_codegen.cli import main as cli
from fjm_codegen.config import schema as config
from fjm_codegen.ident import identify, regressor

SCALE = {"mass": (1.2, 0.85), "com": (1.15, 0.82), "inertia": (0.8, 1.18), "motor_inertia": (1.2, 0.83),
         "stiffness": (0.81, 1.19)}
FRICTION = {"motor_viscous": [2.0, 1.5], "motor_coulomb": [3.0, 2.0]}
NOISES = (0.0, 1e-5, 3e-5, 1e-4, 3e-4, 1e-3)
HORIZONS = (10.0, 40.0)
GOAL = 0.01


def quiet(argv):
    with contextlib.redirect_stdout(io.StringIO()) as out:
        code = cli.main([str(a) for a in argv])
    assert code == 0, (argv, out.getvalue())
    return out.getvalue()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="write the table into docs/identification.md")
    args = parser.parse_args()
    start = time.perf_counter()
    d = Path(tempfile.mkdtemp())
    excite = d / "excite.toml"
    quiet(["excite", "--horizon", 10, "--fast-k", 5, "--fast-c1", -5, "--quiet", "--out", excite])
    data = tomllib.loads(excite.read_text())
    for key, factors in SCALE.items():
        data["arm"][key] = [v * f for v, f in zip(data["arm"][key], factors)]
    data["arm"].update(FRICTION)
    true_path = d / "true.toml"
    true_path.write_text(tomlkit.dumps(data))
    true = config.load(true_path)
    lay = regressor.layout(true.arm)
    truth = lay.of(true.arm)
    shown = [j for j in range(lay.size) if truth[j]]
    names = lay.names()
    lsb = 2 * np.pi / 2 ** 20
    head = ("| angle noise (rad) | in the log (rad) | log (s) | periods averaged | "
            + " | ".join(f"`{names[j]}`" for j in shown) + " | largest |")
    lines = [head, "| " + " | ".join(["---:"] * (5 + len(shown))) + " |"]
    for horizon in HORIZONS:
        for noise in NOISES:
            cfg = d / f"ex_{noise:g}.toml"
            cfg.write_text(excite.read_text() + "\n[loop.log]\nrate = 1000.0\nlink_encoder_bits = 20\n"
                           f"motor_encoder_bits = 20\nnoise = {noise!r}\n")
            run = d / f"run_{noise:g}_{horizon:g}.csv"
            quiet(["simulate", "--config", cfg, "--task", "excite", "--loop", "log", "--horizon", horizon,
                   "--plant", true_path, "--out", run])
            log = identify.read_log(run, 2, measured=True)
            r = identify.identify(config.load(cfg), log, max_rel_error=0.5)
            cells, worst, ok = [], 0.0, True
            for j in shown:
                err = (r.theta[j] - truth[j]) / truth[j]
                rel = r.std_error[j] / abs(r.theta[j]) if r.determined[j] else np.inf
                worst = max(worst, abs(err)) if r.determined[j] else np.inf
                ok = ok and rel <= identify.MAX_REL_ERROR and abs(err) <= GOAL
                cells.append(f"{err:+.2%}" + ("" if rel <= identify.MAX_REL_ERROR else "*") if r.determined[j]
                             else "n.d.")
            level = f"{np.sqrt(noise ** 2 + lsb ** 2 / 12):.2g} (est. {np.max(r.noise):.2g})"
            lines.append(f"| {noise:g} | {level} | {horizon:g} | {r.signals.periods} | " + " | ".join(cells)
                         + f" | {worst:.2%} |")
            print(lines[-1], flush=True)
    # the largest level of the list up to which every level meets the goal
    summary = []
    for horizon in HORIZONS:
        best = None
        for line in lines[2:]:
            cells = [c.strip() for c in line.strip("|").split("|")]
            if float(cells[2]) != horizon:
                continue
            if "*" in line or "n.d." in line or float(cells[-1].rstrip("%")) > 100 * GOAL:
                break
            best = float(cells[0])
        summary.append(f"{horizon:g} s: {best:g} rad" if best is not None else f"{horizon:g} s: none of the levels")
    body = "\n".join(lines) + ("\n\nThe largest noise up to which every parameter is determined (relative standard "
                               "error at most 1 %) and within 1 % of the true value: " + "; ".join(summary)
                               + ".\n")
    print(body)
    print(f"{time.perf_counter() - start:.0f} s of wall time")
    if args.write:
        doc_markers.replace("docs/identification.md", "identification_noise", body)


if __name__ == "__main__":
    main()
