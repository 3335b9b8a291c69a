"""From a logged run to the arm's model: the figures of docs/identification.md.

Runs, in a temporary directory, the loop of the command line:

1. ``fjm-codegen excite`` on the paper preset (10 s, fast gains k = 5, C1 = -5 for
   a 1 kHz loop), timed;
2. ``fjm-codegen simulate`` of the ``excite`` task through a 1 kHz loop with
   20-bit encoders on a true plant that differs from the preset by up to 20 %
   and has motor friction; the log holds the measured (quantised) angles;
3. ``fjm-codegen identify``, timed (best of ``--repeat``);
4. the ellipse task on the true plant (ideal 10 kHz loop) under the
   controllers generated from the nominal, the identified and the true
   parameters.

Prints the times, the parameter table (true, nominal, identified +- standard
error) as Markdown, the relative model errors and the steady ellipse errors;
with ``--figure PATH`` writes the closed-loop error before and after
identification as PNG; with ``--write`` writes the excitation's figures into
docs/identification.md (blocks ``excite_figures``, ``identification_results`` and
``identification_cutoffs``; this script is their only source).

    python3 benchmarks/identification.py [--repeat 3] [--figure docs/identification_error.png] [--write]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import re
import tempfile
import time
import tomllib
from pathlib import Path

import doc_markers
import numpy as np
import tomlkit

from fjm_codegen.check import reference
from fjm_codegen.cli import main as cli
from fjm_codegen.config import schema as config
from fjm_codegen.ident import identify, regressor
from fjm_codegen.ident.refine import refine
from fjm_codegen.sim.simulate import simulate

LOG_LOOP = "\n[loop.log]\nrate = 1000.0\nlink_encoder_bits = 20\nmotor_encoder_bits = 20\n"
SCALE = {"mass": (1.2, 0.85), "com": (1.15, 0.82), "inertia": (0.8, 1.18), "motor_inertia": (1.2, 0.83),
         "stiffness": (0.81, 1.19)}
FRICTION = {"motor_viscous": [2.0, 1.5], "motor_coulomb": [3.0, 2.0]}


def quiet(argv):
    with contextlib.redirect_stdout(io.StringIO()) as out:
        code = cli.main([str(a) for a in argv])
    assert code == 0, (argv, out.getvalue())
    return out.getvalue()


#: What ``fjm-codegen excite`` prints, and the sentence of docs/identification.md made of it.
SUMMARY = re.compile(r"condition number (?P<cond>[0-9.]+) \(start (?P<start>[0-9.]+)\); "
                     r"peak \|q\| (?P<q1>[0-9.]+), (?P<q2>[0-9.]+) rad .*?"
                     r"\|q'\| (?P<dq1>[0-9.]+), (?P<dq2>[0-9.]+) rad/s .*?"
                     r"\|u\| (?P<u1>[0-9.]+), (?P<u2>[0-9.]+) N m .*?IPOPT (?P<status>\w+)")


def excite_figures(summary: str, wall: float) -> str:
    """The figures of ``excite``'s summary line as the sentence of docs/identification.md."""
    f = SUMMARY.search(summary).groupdict()
    return (f"On the paper's arm (`fjm-codegen excite --horizon 10`, defaults otherwise): condition number "
            f"{f['cond']} from {f['start']} at the best start; peak `|q|` {f['q1']} and {f['q2']} rad, `|q'|` "
            f"{f['dq1']} and {f['dq2']} rad/s, `|u|` {f['u1']} and {f['u2']} N m; {wall:.0f} s of wall time on a "
            f"shared 2-core machine (goal: under 60 s); IPOPT status `{f['status']}`.\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3, help="identify runs; the best time is printed")
    parser.add_argument("--figure", default=None, help="write the closed-loop error figure here (PNG)")
    parser.add_argument("--cutoffs", default="10,20,40,80,150",
                        help="filter cutoffs (Hz) at which to print the errors of J and D (comma list)")
    parser.add_argument("--write", action="store_true",
                        help="write the excitation's figures into docs/identification.md (block excite_figures)")
    args = parser.parse_args()
    d = Path(tempfile.mkdtemp())
    excite = d / "excite.toml"
    start = time.perf_counter()
    summary = quiet(["excite", "--horizon", 10, "--fast-k", 5, "--fast-c1", -5, "--quiet", "--out", excite])
    t_excite = time.perf_counter() - start
    print(summary.splitlines()[0])
    figures = excite_figures(summary.splitlines()[0], t_excite)
    print(figures, end="")
    if args.write:
        doc_markers.replace("docs/identification.md", "excite_figures", figures)
    excite.write_text(excite.read_text() + LOG_LOOP)
    data = tomllib.loads(excite.read_text())
    for key, factors in SCALE.items():
        data["arm"][key] = [v * f for v, f in zip(data["arm"][key], factors)]
    data["arm"].update(FRICTION)
    true_path = d / "true.toml"
    true_path.write_text(tomlkit.dumps(data))
    run = d / "run.csv"
    quiet(["simulate", "--config", excite, "--task", "excite", "--loop", "log", "--horizon", 10, "--plant",
           true_path, "--out", run])
    table = np.genfromtxt(run, delimiter=",", names=True)
    cols = ["t", "meas_q_link_1", "meas_q_link_2", "meas_q_motor_1", "meas_q_motor_2", "u_1", "u_2"]
    log = d / "log.csv"
    np.savetxt(log, np.column_stack([table[c] for c in cols]), fmt="%.17g", delimiter=",", comments="",
               header="t,q_link_1,q_link_2,q_motor_1,q_motor_2,u_1,u_2")
    identified = d / "identified.toml"
    times = []
    for _ in range(max(1, args.repeat)):
        start = time.perf_counter()
        quiet(["identify", "--config", excite, "--log", log, "--out", identified])
        times.append(time.perf_counter() - start)
    print(f"excite: {t_excite:.1f} s wall (goal < 60 s); identify: best {min(times):.2f} s of {len(times)} "
          f"(goal < 30 s), {len(table)} samples")

    nominal, true, ident = config.load(excite), config.load(true_path), config.load(identified)
    result = identify.identify(nominal, identify.read_log(log, 2))
    lay = regressor.layout(true.arm)
    t_true = lay.of(true.arm)
    ptable = ["| parameter | unit | true | nominal | identified | std. error | error |",
              "| --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    for j, (name, unit) in enumerate(zip(lay.names(), lay.units())):
        if result.determined[j]:
            est, se = f"{result.theta[j]:.6g}", f"{result.std_error[j]:.2g}"
            err = f"{(result.theta[j] - t_true[j]) / t_true[j]:+.2%}" if t_true[j] else f"{result.theta[j]:+.3g}"
        else:
            est = f"not determined (fit: {result.dropped[j]:.2g} +- {result.dropped_se[j]:.2g})"
            se, err = "", ""
        ptable.append(f"| `{name}` | {unit} | {t_true[j]:.6g} | {result.nominal[j]:.6g} | {est} | {se} | {err} |")
    print("\n" + "\n".join(ptable))
    rng = np.random.default_rng(0)
    eD = eG = 0.0
    gmax = max(np.linalg.norm(reference.bias(true.arm, q, np.zeros(2))) for q in rng.uniform(-np.pi, np.pi, (200, 2)))
    for q in rng.uniform(-np.pi, np.pi, (500, 2)):
        Dt = reference.mass_matrix(true.arm, q)
        eD = max(eD, np.linalg.norm(reference.mass_matrix(ident.arm, q) - Dt, 2) / np.linalg.norm(Dt, 2))
        Gt = reference.bias(true.arm, q, np.zeros(2))
        if np.linalg.norm(Gt) > 0.1 * gmax:
            eG = max(eG, np.linalg.norm(reference.bias(ident.arm, q, np.zeros(2)) - Gt) / np.linalg.norm(Gt))
    print(f"\nlargest relative error over 500 random q: D {eD:.2e}, G {eG:.2e} (where |G| > 10 % of its max)")

    ctable = ["| cutoff (Hz) | J1 | J2 | largest D error (100 random q) | largest error of any identified parameter |",
              "| ---: | ---: | ---: | ---: | ---: |"]
    for cutoff in (float(c) for c in args.cutoffs.split(",") if c):
        r = identify.identify(nominal, identify.read_log(log, 2), cutoff=cutoff, max_rel_error=0.1)
        Jerr = (np.asarray(r.arm.motor_inertia) - true.arm.motor_inertia) / true.arm.motor_inertia
        worst = max(np.linalg.norm(reference.mass_matrix(r.arm, q) - reference.mass_matrix(true.arm, q), 2)
                    / np.linalg.norm(reference.mass_matrix(true.arm, q), 2) for q in rng.uniform(-np.pi, np.pi, (100, 2)))
        errs = [abs(r.theta[j] - t_true[j]) / t_true[j] for j in range(lay.size) if t_true[j] and r.determined[j]]
        ctable.append(f"| {cutoff:g} | {Jerr[0]:+.2%} | {Jerr[1]:+.2%} | {worst:.2e} | {max(errs):.2%} |")
    print("\n" + "\n".join(ctable))
    if args.write:
        doc_markers.replace("docs/identification.md", "identification_results", "\n".join(ptable))
        doc_markers.replace("docs/identification.md", "identification_cutoffs", "\n".join(ctable))

    rtable = ["| least squares at | D error, least squares | after `--refine` | largest parameter error, least squares "
              "| after `--refine` | angle residual RMS | `identify --refine` |",
              "| ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for cutoff in (20.0, 150.0):
        ls = identify.identify(nominal, identify.read_log(log, 2), cutoff=cutoff, max_rel_error=0.1)
        start = time.perf_counter()
        ref = refine(nominal, identify.read_log(log, 2),
                     identify.identify(nominal, identify.read_log(log, 2), cutoff=cutoff, max_rel_error=0.1))
        t_ref = time.perf_counter() - start
        errs = []
        for r in (ls, ref):
            worst = max(np.linalg.norm(reference.mass_matrix(r.arm, q) - reference.mass_matrix(true.arm, q), 2)
                        / np.linalg.norm(reference.mass_matrix(true.arm, q), 2) for q in rng.uniform(-np.pi, np.pi, (100, 2)))
            par = max(abs(r.theta[j] - t_true[j]) / t_true[j] for j in range(lay.size) if t_true[j] and r.determined[j])
            errs.append((worst, par))
        info = ref.refinement
        print(f"--refine from the {cutoff:g} Hz fit: D error {errs[0][0]:.2e} -> {errs[1][0]:.2e}, largest parameter "
              f"error {errs[0][1]:.2%} -> {errs[1][1]:.2%}, angle RMS {info['rms_rad_start']:.3g} -> "
              f"{info['rms_rad']:.3g} rad, IPOPT {info['status']}, identify --refine {t_ref:.1f} s")
        rtable.append(f"| {cutoff:g} Hz{' (default)' if cutoff == 20.0 else ''} | {errs[0][0]:.2g} | {errs[1][0]:.2g} "
                      f"| {errs[0][1]:.2%} | {errs[1][1]:.2%} | {info['rms_rad_start']:.3g} -> {info['rms_rad']:.3g} rad "
                      f"| {t_ref:.0f} s |")
    if args.write:
        doc_markers.replace("docs/identification.md", "identification_refine", "\n".join(rtable))

    runs = {}
    for label, cfg in (("nominal model", nominal), ("identified model", ident), ("true parameters", true)):
        runs[label] = simulate(cfg, "ellipse", loop="ideal", horizon=10.0, plant=true.arm)
    ideal = runs["true parameters"].metrics["error_steady"]
    print("\nellipse on the true plant, ideal 10 kHz loop, steady error (max over [5, 10] s):")
    etable = ["| controller generated from | steady error | vs. true parameters |", "| --- | ---: | ---: |"]
    for label, r in runs.items():
        print(f"  {label:17s} {r.metrics['error_steady']:.3e} m  ({r.metrics['error_steady'] / ideal:.3g}x), "
              f"verdict {r.verdict}")
        etable.append(f"| the {label.replace(' model', ' config')} | {r.metrics['error_steady']:.4g} m "
                      f"| {r.metrics['error_steady'] / ideal:.3g}x |")
    if args.write:
        doc_markers.replace("docs/identification.md", "identification_ellipse", "\n".join(etable))
        doc_markers.replace("docs/identification.md", "identification_model",
                            f"- Over 500 random `q`, the identified `D(q)` is within {eD:.2g} of the true one\n"
                            f"  (spectral norm, relative) and `G(q)` within {eG:.2g} (where `|G|` exceeds 10 %\n"
                            f"  of its largest value, so that a relative error means something). Goal: 1 %.\n"
                            f"- `identify` takes {min(times):.1f} s on {len(table)} samples (goal: under 30 s).")
    if args.figure:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(8, 4.5), layout="constrained")
        for label, r in runs.items():
            ax.semilogy(r.t[::10], np.maximum(r.error[::10], 1e-9), label=f"controller from the {label}")
        ax.set_xlabel("time t (s)")
        ax.set_ylabel("end-effector error |p - p_d| (m)")
        ax.set_title("Ellipse task on the true plant (+-20 % parameters, motor friction), 10 kHz")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
        fig.savefig(args.figure, dpi=110)
        print(f"wrote {args.figure}")


if __name__ == "__main__":
    main()
