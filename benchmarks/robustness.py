"""Robustness of the ellipse controllers for real loops: docs/robustness.md, its figure and its data.

For each loop (``fci``, ``mcu``) these stateful controllers are built:

- the paper's gains (slow k = 5, C1 = -20; fast k = 10, C1 = -100);
- the nominal one: ``fjm-codegen tune --task ellipse --loop L`` (tuned on the
  plant that is exactly the controller's model);
- the robust one: ``fjm-codegen tune --task ellipse --loop L --monte-carlo T
  --uncertainty 0.1`` (``T`` = ``--tune-plants``, plant samples 0 .. T-1), which
  also keeps the controller ``ok`` with the true delay 0, 2 and jittering 1-2 and
  searches the loop's own disturbance model (random walks) and then ``link_ramp``,
  every candidate fitting the motors' Coulomb friction online (``[loop.NAME] friction = "adapted"``);
- the same without the friction fit (``--friction none``), and in ``fci`` also with the random walks alone
  (``--disturbance-models constant --friction none``); these variants, and the two below, leave the nominal
  plant unjudged (``--nominal-error inf``), the robust one bounds it at the default 3e-6 m;
- in ``fci`` also the robust one without those delay cases (``--no-delay-cases``,
  random walks alone, no friction fit), to show what they cost there, and the robust one tuned on
  a loop whose link-side disturbances are ramps (``disturbance_model =
  "link_ramp"``, the tuning started from :data:`LINK_RAMP`, no friction fit).

Each runs 10 s from rest on the paper preset's ``[uncertainty]`` ensemble
(every m, c, I, J, K within +/-10 %, unknown motor friction, viscous in [0, 1]
N m s/rad and Coulomb in [0, 2] N m per joint, 1e-5 rad encoder noise) drawn as
plant samples 1000 .. 1000+N-1 (``--plants N``), which the robust tuner never
saw; on the nominal plant; with the torque's true delay 0 and 2 samples and
jittering between 1 and 2 (the controllers are built for 1); and with a 2 kg
point payload picked up at the tip at 5 s that the controller is not told.
Steady error = the largest end-effector error over 5-10 s; peak torque over
the whole run (the start from rest) and after the first second.

    python3 benchmarks/robustness.py [--plants 100] [--tune-plants 20] [--work DIR] [--out docs/robustness.md]

``--work DIR`` (default: :data:`CONFIGS`, committed: the tuned configs this page was made from) keeps the
tuned configs and reuses them: a controller whose config is there is evaluated as it is, one whose config is
missing is tuned first and written there (with a ``.seconds`` file of the tuning's wall time). An empty
``--work`` tunes every controller again (some hours on two cores).
"""

from __future__ import annotations

import argparse
import math
import contextlib
import csv
import io
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fjm_codegen import config
from fjm_codegen.cli import main as cli
from fjm_codegen.design.closed_loop import METRICS
from fjm_codegen.design.sweep import evaluate_points
from fjm_codegen.config.uncertainty import FRICTION, RELATIVE
from fjm_codegen.model.plant import sample_plants
from fjm_codegen.sim.loop import COASTING
from fjm_codegen.sim.scenario import Scenario
from fjm_codegen.sim.simulate import simulate
from fjm_codegen.sim.verdict import classify_rows, task_scale

ROOT = Path(__file__).resolve().parents[1]
#: The tuned configs of the page (``--work``'s default): ``KIND_LOOP.toml``, and ``KIND_LOOP.seconds`` the wall time
#: of the tuning run that wrote it.
CONFIGS = ROOT / "benchmarks" / "robustness_configs"
LOOPS = ("fci", "mcu")
CONTROLLERS = ("paper", "nominal", "robust_no_delay", "robust", "robust_no_friction", "robust_constant",
               "robust_link_ramp")
LABELS = {"paper": "paper's gains", "nominal": "nominal `tune --loop`",
          "robust_no_delay": "robust `tune --monte-carlo --no-delay-cases --disturbance-models constant "
                             "--friction none --nominal-error inf`",
          "robust": "robust `tune --monte-carlo`",
          "robust_no_friction": "robust `tune --monte-carlo --friction none --nominal-error inf`",
          "robust_constant": "robust `tune --monte-carlo --disturbance-models constant --friction none "
                             "--nominal-error inf`",
          "robust_link_ramp": "robust `tune --monte-carlo --friction none --nominal-error inf`, from a `link_ramp` "
                              "loop"}
#: The figure's labels of the controllers whose names are long.
TICKS = {"robust_no_delay": "robust,\nno delay cases", "robust_no_friction": "robust,\nno friction fit",
         "robust_constant": "robust,\nrandom walks", "robust_link_ramp": "robust, from\nlink_ramp"}
#: The controllers per loop: in ``fci`` also the robust tuner without its delay cases (the price of them there)
#: and the robust tuner on a loop whose link-side disturbances are ramps (:data:`LINK_RAMP`).
LOOP_CONTROLLERS = {"fci": CONTROLLERS, "mcu": ("paper", "nominal", "robust", "robust_no_friction")}
#: The robust controllers, in order, whose start-up shaping and (in ``mcu``) nominal-plant error the page takes
#: apart: the first of them that was measured in each loop.
TAKEN_APART = ("robust", "robust_no_friction")
#: The ``[loop.NAME]`` keys the ``robust_link_ramp`` tuning starts from (the preset's loop otherwise).
LINK_RAMP = {"disturbance_model": "link_ramp", "disturbance_bandwidth": 10.0, "motor_disturbance_scale": 30.0,
             "process_noise": 30.0}
#: First plant-sample number of the evaluation ensemble (the robust tuner uses 0 .. tune-plants - 1).
EVAL_SEED = 1000
HORIZON = 10.0
#: ``--no-tune``: a controller without its config in ``--work`` is left out instead of tuned.
NO_TUNE = False
#: Search options of the robust tuning per loop (beyond ``--monte-carlo T --uncertainty 0.1``).
ROBUST_OPTIONS: dict[str, list[str]] = {}
#: The tuning runs this invocation made (the others were reused from ``--work``).
TUNED_NOW: list[tuple[str, str]] = []
#: CSV columns, one row per controller and plant (docs/robustness.md repeats them).
COLUMNS = ("loop", "controller", "plant_sample", "error_steady", "peak_torque", "peak_torque_after",
           "verdict", "bad_status")
#: The peak-torque goal (N m): the nominal run reports when the torque last exceeded it.
PEAK_GOAL = 150.0
#: The ensemble's sources of error, one at a time (the others off, each plant's draws unchanged): label, the
#: ``[uncertainty]`` fields kept.
SOURCES = (("model parameters (m, c, I, J, K)", RELATIVE), ("unknown motor friction", FRICTION),
           ("encoder noise", ("encoder_noise",)))


@dataclass
class Measured:
    """What one run of this script measured, per loop and controller, for :func:`page`."""

    table: list = field(default_factory=list)  # (loop, kind, p95, worst, peak, peak after 1 s, nominal run, bad, status)
    extra: list = field(default_factory=list)  # (loop, kind, delay runs, payload run)
    tune_times: dict = field(default_factory=dict)  # (loop, kind) -> s of wall time of its tuning
    gains: dict = field(default_factory=dict)  # (loop, kind) -> one line: gains, estimator, verify
    starts: list = field(default_factory=list)  # (loop, kind, start_remedies(...))
    split: list = field(default_factory=list)  # (loop, kind, sources(...))
    generated: list = field(default_factory=list)  # (loop, kind, generated_ensemble(...))
    limits: list = field(default_factory=list)  # nominal_limits(...) of a robust mcu controller
    limits_of: str = ""  # its kind


def log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def tuned(work: Path, loop: str, kind: str, tune_plants: int) -> tuple[Path, float]:
    """The config of the ``kind`` controller for ``loop``: tuned by the command line unless already in ``work``."""
    path = work / f"{kind}_{loop}.toml"
    if kind == "paper":
        return config.preset_path("paper"), 0.0
    if not path.exists() and NO_TUNE:
        log(f"{loop} {kind}: no {path.name} in --work: left out (--no-tune)")
        return None, float("nan")
    if path.exists():
        log(f"{loop} {kind}: reusing {path.name}")
        timed = path.with_suffix(".seconds")  # the wall time of the tuning run, when it was recorded
        return path, float(timed.read_text()) if timed.exists() else float("nan")
    argv = ["tune", "--task", "ellipse", "--loop", loop, "--out", str(path), "--quiet"]
    if kind == "robust_link_ramp":
        from fjm_codegen.config.write import update_text

        start = work / f"link_ramp_start_{loop}.toml"
        start.write_text(update_text(config.preset_path("paper").read_text(encoding="utf-8"),
                                     {f"loop.{loop}": LINK_RAMP}), encoding="utf-8")
        argv += ["--config", str(start)]
    if kind.startswith("robust"):
        argv += ["--monte-carlo", str(tune_plants), "--uncertainty", "0.1", *ROBUST_OPTIONS.get(loop, [])]
    if kind == "robust_no_delay":
        argv += ["--no-delay-cases"]
    if kind in ("robust_no_delay", "robust_constant"):
        argv += ["--disturbance-models", "constant"]
    if kind.startswith("robust") and kind != "robust":
        argv += ["--friction", "none", "--nominal-error", "inf"]  # the variants: what each search alone gives
    log(f"{loop} {kind}: fjm-codegen {' '.join(argv[:-3] + argv[-1:])} ...")
    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()) as out:
        code = cli.main(argv)
    if code != 0:
        raise SystemExit(f"tune failed ({code}): {out.getvalue()}")
    seconds = time.perf_counter() - start
    TUNED_NOW.append((loop, kind))
    path.with_suffix(".seconds").write_text(f"{seconds:.1f}\n")
    return path, seconds


def verified(path: Path, loop: str) -> str:
    """``generate --loop`` and ``verify`` of the controller in ``path``: the verify line of the ellipse."""
    with tempfile.TemporaryDirectory(prefix="robustness-gen-") as tmp, \
            contextlib.redirect_stdout(io.StringIO()) as out:
        code = cli.main(["generate", "--config", str(path), "--task", "ellipse", "--loop", loop, "--out", tmp])
        if code == 0:
            code = cli.main(["verify", "--config", str(path), "--task", "ellipse", "--dir", tmp])
    line = next((row for row in out.getvalue().splitlines() if row.startswith(("PASS", "FAIL"))), "")
    words = dict(w.split("=", 1) for w in line.split() if "=" in w)
    return f"{line[:4] or 'FAIL'} (max_rel_err {words.get('max_rel_err', '?')}, exit {code})"


def ensemble(cfg, loop: str, plants) -> dict[str, np.ndarray]:
    task = cfg.task("ellipse")
    gains = [task.slow.k, task.slow.C1, task.fast.k, task.fast.C1]
    sc = Scenario.of(cfg, "ellipse", loop=loop, horizon=HORIZON)
    m, div = evaluate_points(sc, np.tile(gains, (len(plants), 1)), plants.theta, seeds=plants.seeds,
                             encoder_noise=plants.encoder_noise, progress=False, desc=f"{loop} ensemble")
    verdicts = classify_rows(m, METRICS, HORIZON, task_scale(cfg.arm, task), True)
    col = {name: m[:, i] for i, name in enumerate(METRICS)}
    return dict(error_steady=np.where(div, np.inf, col["error_steady"]), peak_torque=col["peak_torque"],
                peak_torque_after=col["peak_torque_after"], verdict=np.array(verdicts, dtype=object),
                bad_status=col["bad_status"])


def generated_ensemble(cfg, loop: str, plants) -> dict:
    """The controller ``generate --loop`` writes (gains compiled in) on the plants, one ``simulate`` run each:
    steady errors, and how many plants are not ``ok`` or saw an error status."""
    err, notok, bad = [], 0, 0
    for theta, seed in zip(plants.theta, plants.seeds):
        run = simulate(cfg, "ellipse", loop=cfg.loop(loop), horizon=HORIZON, theta=tuple(theta.tolist()),
                       encoder_noise=plants.encoder_noise, noise_seed=int(seed))
        err.append(run.metrics["error_steady"] if run.verdict != "diverged" else math.inf)
        notok += run.verdict != "ok"
        bad += bool(np.any((run.status != 0) & (run.status != COASTING)))
    return dict(error_steady=np.array(err), notok=notok, bad=bad)


def single(cfg, loop: str, **changes) -> dict:
    run = simulate(cfg, "ellipse", loop=cfg.loop(loop), horizon=HORIZON, **changes)
    bad = int(np.sum((run.status != 0) & (run.status != COASTING)))
    late = run.t >= 8.0
    size = np.max(np.abs(run.u), axis=1)
    above = np.nonzero(size > PEAK_GOAL)[0]
    limit = np.any(np.abs(run.u) >= np.asarray(cfg.arm.torque_limit, dtype=float) * (1 - 1e-9), axis=1)
    def most(values) -> float:  # inf over a window a run that stopped diverging never reached
        return float(np.max(values)) if values.size else math.inf

    return dict(verdict=run.verdict, steady=run.metrics["error_steady"], late=most(run.error[late]),
                peak=float(np.max(size)), peak_after=most(size[run.t >= 1.0]), bad=bad,
                above_until=float(run.t[above[-1]]) if above.size else 0.0, above=int(above.size),
                at_limit=int(np.sum(limit)), peak_steady=most(size[run.t >= HORIZON / 2]))


#: The start-up shaping keys ``tune --monte-carlo`` writes ([law.md](law.md#approach-from-far-off-the-path)).
SHAPING_KEYS = ("approach_speed", "approach_acceleration", "singular_damping", "singular_band")
#: The start variants on the robust controller: (label, keep the shaping).
START_VARIANTS = (("as tuned, with the start-up shaping", True), ("the same gains without the shaping", False))


def only(uncertainty, keep):
    """``uncertainty`` with every source but the fields ``keep`` switched off."""
    import dataclasses

    off = {key: (0.0,) * uncertainty.n for key in RELATIVE if key not in keep}
    off.update({key: ((0.0, 0.0),) * uncertainty.n for key in FRICTION if key not in keep})
    if "encoder_noise" not in keep:
        off["encoder_noise"] = 0.0
    return dataclasses.replace(uncertainty, **off)


def sources(cfg, loop: str, count: int) -> list[tuple[str, float, float]]:
    """The controller on the ensemble's plants with one source of error at a time: (label, p95, worst)."""
    out = []
    for label, keep in SOURCES:
        err = ensemble(cfg, loop, sample_plants(only(cfg.uncertainty, keep), count, EVAL_SEED))["error_steady"]
        out.append((label, float(np.percentile(err, 95)), float(np.max(err))))
    return out


#: Variants of the robust ``mcu`` controller that show what its nominal-plant error is made of: (label, loop keys).
MCU_VARIANTS = (
    ("as tuned", {}),
    ("link-side disturbance bandwidth 2 Hz", {"disturbance_bandwidth": 2.0}),
    ("no disturbance estimate", {"disturbance": "none"}),
    ("20-bit link encoder", {"link_encoder_bits": 20}),
    ("20-bit link and motor encoders", {"link_encoder_bits": 20, "motor_encoder_bits": 20}),
    # the same variance as the 17-bit steps, LSB^2 / 12, but white: what the steps' correlation costs
    ("no encoder dead zone", {"measurement_deadzone": 0.0}),
    ("the 17-bit steps replaced by white noise of their variance (1.38e-5 rad)",
     {"link_encoder_bits": None, "motor_encoder_bits": None, "noise": 2 * math.pi / 2 ** 17 / math.sqrt(12)}),
)


def nominal_limits(cfg, loop: str, plants) -> list[tuple[str, float, float, float]]:
    """The controller with each of :data:`MCU_VARIANTS`' loop changes: (label, nominal, ensemble p95, worst)."""
    import dataclasses

    out = []
    for label, keys in MCU_VARIANTS:
        model = dataclasses.replace(cfg.loop(loop), **keys)
        variant = dataclasses.replace(cfg, loops={**cfg.loops, loop: model})
        err = ensemble(variant, loop, plants)["error_steady"]
        out.append((label, single(variant, loop)["steady"], float(np.percentile(err, 95)), float(np.max(err))))
    return out


def start_remedies(path: Path, loop: str, work: Path) -> list[tuple[str, dict]]:
    """The robust controller on the nominal plant with and without its start-up shaping (:data:`START_VARIANTS`)."""
    out = []
    text = path.read_text(encoding="utf-8")
    for i, (label, keep) in enumerate(START_VARIANTS):
        lines = text.splitlines()
        if not keep:
            lines = [line for line in lines if line.split("=")[0].strip() not in SHAPING_KEYS]
        variant = work / f"start_{loop}_{i}.toml"
        variant.write_text("\n".join(lines) + "\n", encoding="utf-8")
        out.append((label, single(config.load(variant), loop)))
    return out


def _last(run: dict) -> str:
    """When the torque was last above the goal: a time, or a dash when it never was."""
    return f"{run['above_until']:.3f} s" if run["above"] else "–"


def fmt(v: float) -> str:
    return "inf" if not np.isfinite(v) else f"{v:.2g}" if v >= 100 else f"{v:.2e}".replace("e-0", "e-")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plants", type=int, default=100, help="plants of the evaluation ensemble (default: 100)")
    parser.add_argument("--tune-plants", type=int, default=20, help="plants the robust tuner uses (default: 20)")
    parser.add_argument("--work", default=str(CONFIGS),
                        help="directory that keeps (and reuses) the tuned configs (default: benchmarks/robustness_configs, "
                             "the page's own)")
    parser.add_argument("--out", default="docs/robustness.md", help="page to write (default: docs/robustness.md)")
    parser.add_argument("--no-tune", action="store_true",
                        help="leave out a controller whose config is not in --work instead of tuning it")
    args = parser.parse_args()
    global NO_TUNE
    NO_TUNE = args.no_tune
    start = time.perf_counter()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    out = ROOT / args.out if not Path(args.out).is_absolute() else Path(args.out)
    base = config.load()
    plants = sample_plants(base.uncertainty, args.plants, EVAL_SEED)
    rows, got = [], Measured()
    data: dict = {}
    missing: list[tuple[str, str]] = []
    arm_tip = base.arm.length[-1]
    for loop in LOOPS:
        for kind in LOOP_CONTROLLERS[loop]:
            path, seconds = tuned(work, loop, kind, args.tune_plants)
            if path is None:
                missing.append((loop, kind))
                continue
            got.tune_times[(loop, kind)] = seconds
            cfg = config.load(path)
            t, lm = cfg.task("ellipse"), cfg.loop(loop)
            got.gains[(loop, kind)] = (f"k={t.slow.k:.4g}, C1={t.slow.C1:.4g}; fast k={t.fast.k:.4g}, "
                                   f"C1={t.fast.C1:.4g} ({t.fast_law}); {lm.describe_disturbance()}; "
                                   f"`verify` {verified(path, loop)}")
            log(f"{loop} {kind}: {args.plants} plants ...")
            e = ensemble(cfg, loop, plants)
            data[(loop, kind)] = e
            for i, s in enumerate(plants.seeds):
                rows.append([loop, kind, int(s), f"{e['error_steady'][i]:.6g}", f"{e['peak_torque'][i]:.6g}",
                             f"{e['peak_torque_after'][i]:.6g}", e["verdict"][i], int(e["bad_status"][i])])
            nominal = single(cfg, loop)
            err = e["error_steady"]
            bad = {v: int(np.sum(e["verdict"] == v)) for v in ("saturated", "lost", "diverged")}
            got.table.append((loop, kind, np.percentile(err, 95), np.max(err), np.max(e["peak_torque"]),
                          np.max(e["peak_torque_after"]), nominal, bad, int(np.sum(e["bad_status"] > 0))))
            delays = {"delay 0": single(cfg, loop, plant_delay=0), "delay 2": single(cfg, loop, plant_delay=2),
                      "jitter 1-2": single(cfg, loop, plant_delay=1, delay_jitter=True)}
            payload = single(cfg, loop, payload=(2.0, arm_tip, 0.0), payload_at=5.0, payload_told=False)
            got.extra.append((loop, kind, delays, payload))
            apart = kind in TAKEN_APART and loop not in {s[0] for s in got.starts}
            if apart:
                got.starts.append((loop, kind, start_remedies(path, loop, work)))
            if kind == "robust" or (kind in TAKEN_APART and loop not in {g[0] for g in got.generated}):
                log(f"{loop} {kind}: the generated controller on {args.plants} plants ...")
                got.generated.append((loop, kind, generated_ensemble(cfg, loop, plants)))
            if kind.startswith("robust"):
                log(f"{loop} {kind}: {args.plants} plants per source of error ...")
                got.split.append((loop, kind, sources(cfg, loop, args.plants)))
            if apart and loop == "mcu":
                log(f"{loop} {kind}: what the nominal plant's error is made of ...")
                got.limits, got.limits_of = nominal_limits(cfg, loop, plants), kind
    elapsed = time.perf_counter() - start
    csv_path = out.with_suffix(".csv")
    with csv_path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(COLUMNS)
        writer.writerows(rows)
    png = out.with_suffix(".png")
    figure(data, png, args.plants)
    text = page(args, got, elapsed, csv_path.name, png.name)
    if missing:
        text += ("\nNot measured in this run (no tuned config in `--work`, `--no-tune`): "
                 + ", ".join(f"`{loop}` {LABELS[kind]}" for loop, kind in missing) + ".\n")
    out.write_text(text, encoding="utf-8")
    log(f"wrote {out}, {csv_path.name}, {png.name} in {elapsed:.0f} s")


def figure(data, path: Path, plants: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    counts = [sum((loop, k) in data for k in CONTROLLERS) for loop in LOOPS]
    fig, axes = plt.subplots(1, len(LOOPS), figsize=(12, 4.6), sharey=True,
                             gridspec_kw=dict(width_ratios=[max(c, 1) for c in counts]))
    for ax, loop in zip(axes, LOOPS):
        kinds = [k for k in CONTROLLERS if (loop, k) in data]
        values = [np.clip(data[(loop, k)]["error_steady"], 1e-8, 10.0) for k in kinds]
        ax.boxplot(values, whis=(0, 100))
        ax.set_xticks(range(1, len(kinds) + 1), [TICKS.get(k, k) for k in kinds], rotation=30, ha="right",
                      fontsize=9)
        for j, v in enumerate(values):
            ax.plot(np.full(len(v), j + 1) + np.random.default_rng(j).uniform(-0.15, 0.15, len(v)), v, ".",
                    ms=3, alpha=0.5)
        ax.set_yscale("log")
        ax.set_title(f"loop {loop}: {plants} plants")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("steady error, max over 5-10 s (m)")
    fig.suptitle("ellipse, 10 s from rest: m, c, I, J, K within ±10 %, unknown friction, 1e-5 rad noise",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def page(args, got: Measured, elapsed, csv_name, png_name) -> str:
    table, extra, tune_times, gains = got.table, got.extra, got.tune_times, got.gains
    starts, split, limits = got.starts, got.split, got.limits
    reused = len(TUNED_NOW) < sum(len(LOOP_CONTROLLERS[loop]) - 1 for loop in LOOPS)
    lines = [
        "# Robustness on the real loops",
        "",
        "<!-- written by python3 benchmarks/robustness.py, do not edit -->",
        "",
        "The ellipse task, 10 s from rest, through the `fci` (1 kHz, 20-bit encoders) and `mcu` (10 kHz, 17-bit)",
        "loop models, each with one sample of delay. The plants are the paper preset's `[uncertainty]` table",
        "([config.md](config.md#uncertainty)): every m, c, I per link and J, K per joint uniform within ±10 %,",
        "motor friction the controller is not told (viscous uniform in [0, 1] N m s/rad and Coulomb in [0, 2] N m",
        f"per joint) and 1e-5 rad of white noise on every measured angle. {args.plants} plants, the plant samples",
        f"{EVAL_SEED} to {EVAL_SEED + args.plants - 1}, none of which the robust tuner saw (it tunes on samples 0",
        f"to {args.tune_plants - 1}); any of them runs alone with",
        "`fjm-codegen simulate --config C.toml --task ellipse --loop L --plant-sample SEED`, which gives its figure",
        "here: the ensemble runs on the batch engine with the gains as run-time parameters, and `--plant-sample`",
        "runs that print of the controller. The controller `generate` writes has its gains compiled in; it",
        "rounds differently, and the encoders' quantisation turns that into other encoder steps, so its steady",
        "error on a plant differs from the figure here (`simulate` without `--plant-sample`; the table after the",
        "next one compares the two over the ensemble).",
        "",
        "Steady error: the largest end-effector error over 5-10 s. Peak torque: the largest commanded |u_i| over",
        "the joints, the plants of the ensemble and the whole run, and the same after the first second.",
        "",
        "| loop | controller | ensemble p95 | ensemble worst | peak torque (after 1 s) | nominal plant | "
        "not ok on the ensemble |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for loop, kind, p95, worst, peak, peak_after, nominal, bad, status in table:
        flags = ", ".join(f"{v} {k}" for k, v in bad.items() if v) or "none"
        if status:
            flags += f"; error status on {status}"
        lines.append(f"| `{loop}` | {LABELS[kind]} | {fmt(p95)} m | {fmt(worst)} m | {peak:.4g} N m "
                     f"({peak_after:.4g} N m) | {fmt(nominal['steady'])} m ({nominal['verdict']}) | {flags} |")
    if got.generated:
        lines += [
            "",
            "The controllers `generate --loop` writes have their gains compiled in. The same robust controllers so",
            "printed, run by `simulate` on the same plants (their parameters, friction and noise through the API,",
            "as `tests/test_robust_ensemble.py` runs them): the print rounds differently from the batch engine's,",
            "and the encoders' quantisation turns that into other encoder steps (the two runs of a plant agree to",
            "1e-10 for the first seconds, until one encoder reading falls the other way). A single plant's steady",
            "error then moves by up to a third either way; the ensemble's p95 and worst by less:",
            "",
            "| loop | controller | ensemble p95: batch / generated | ensemble worst: batch / generated | "
            "not ok or error status (generated) |",
            "| --- | --- | --- | --- | --- |",
        ]
        batch = {(r[0], r[1]): r for r in table}
        for loop, kind, g in got.generated:
            b, err = batch[(loop, kind)], g["error_steady"]
            lines.append(f"| `{loop}` | {LABELS[kind]} | {fmt(b[2])} / {fmt(np.percentile(err, 95))} m | "
                         f"{fmt(b[3])} / {fmt(np.max(err))} m | {g['notok']} / {g['bad']} |")
    start_only = [f"`{loop}` {LABELS[kind]}" for loop, kind, *_, nominal, _b, _s in table
                  if 0 < nominal["above"] and nominal["above_until"] < 1.0]
    lines += [
        "",
        f"Where the peak is, on the nominal plant: the torque is above {PEAK_GOAL:g} N m only in the first second "
        f"for {', '.join(start_only) if start_only else 'none of them'}.",
        "Each run starts from rest hanging straight down, 0.6 m below the ellipse's first point; the straight arm is a",
        "singular pose of the end-effector task (the tip cannot move radially to first order). The law of the paper",
        "pulls the arm off it with a burst at the torque limit; the robust tuner's controllers carry the start-up",
        "shaping of [law.md](law.md#approach-from-far-off-the-path) (a bounded approach speed and acceleration in",
        "the servo constraint, damping of the pseudo-inverse only near the singularity), which removes the burst.",
        "After the start the torque is the tracking torque plus what the estimate carries of the encoder noise",
        "(the ensemble's peak after 1 s above).",
        "",
        f"| loop | controller | samples above {PEAK_GOAL:g} N m (at the limit) | the last one at | "
        f"peak after 1 s | peak over 5-10 s |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for loop, kind, *_, nominal, _bad, _status in table:
        lines.append(f"| `{loop}` | {LABELS[kind]} | {nominal['above']} ({nominal['at_limit']}) | "
                     f"{_last(nominal)} | {nominal['peak_after']:.4g} N m | "
                     f"{nominal['peak_steady']:.4g} N m |")
    lines += [
        "",
        "The robust controllers on the nominal plant with and without their start-up shaping (the same gains,",
        "the shaping's keys removed from the config):",
        "",
        f"| loop | controller | start | peak torque | samples above {PEAK_GOAL:g} N m | the last one at "
        "| steady error |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for loop, kind, variants in starts:
        for label, r in variants:
            lines.append(f"| `{loop}` | {LABELS[kind]} | {label} | {r['peak']:.4g} N m | {r['above']} | {_last(r)} | "
                         f"{fmt(r['steady'])} m ({r['verdict']}) |")
    lines += [
        "",
        "What the robust controllers' ensemble error is made of: the same plants with one source of error at a",
        "time, the others switched off (each plant's draws of the source kept):",
        "",
        "| loop | controller | source | ensemble p95 | ensemble worst |",
        "| --- | --- | --- | --- | --- |",
    ]
    for loop, kind, parts in split:
        for label, p95, worst in parts:
            lines.append(f"| `{loop}` | {LABELS[kind]} | {label} | {fmt(p95)} m | {fmt(worst)} m |")
    if limits:
        lines += [
            "",
            f"What the `mcu` {LABELS[got.limits_of]} controller's nominal-plant error is made of: the same gains",
            "with one change to the loop at a time. The 17-bit link encoder's steps pass through the link-side",
            "disturbance estimate into the torque; a slower estimate filters them but follows the ensemble's model "
            "error",
            "worse, and without the estimate the ensemble's error is that of a controller without integral action.",
            "The estimator is designed for the steps' variance as white noise; white noise of that variance (the",
            "last row: exact encoders, the same estimator) costs less than the steps do, because where a link moves",
            "slowly the encoder stays in one step for many samples and its error does not average out:",
            "",
            "| loop change | nominal plant | ensemble p95 | ensemble worst |",
            "| --- | --- | --- | --- |",
        ]
        for label, nominal, p95, worst in limits:
            lines.append(f"| {label} | {fmt(nominal)} m | {fmt(p95)} m | {fmt(worst)} m |")
    lines += [
        "",
        "The goals: `fci` p95 ≤ 2e-5 m, worst ≤ 5e-5 m; `mcu` p95 ≤ 5e-5 m, worst ≤ 1e-4 m; peak torque ≤ 150 N m;",
        "nominal plant ≤ 3e-6 m; no plant lost or diverged.",
        "",
        "Delay and payload, on the nominal plant: the controllers are built for a delay of one sample; the torque",
        "reaches the plant 0 or 2 samples late, or 1 or 2 at random from sample to sample (`simulate --delay`,",
        "`--delay-jitter`). Payload: a 2 kg point mass picked up at the tip at 5 s, not told to the controller",
        "(`simulate --payload 2,0.6,0 --payload-at 5 --payload-untold`); its error is the largest over 8-10 s.",
        "",
        "| loop | controller | delay 0 | delay 2 | jitter 1-2 | untold 2 kg payload at 5 s |",
        "| --- | --- | --- | --- | --- | --- |",
    ]

    def cell(r):
        status = f", {r['bad']} error status" if r["bad"] else ""
        return f"{r['verdict']}, {fmt(r['steady'])} m{status}"

    for loop, kind, delays, payload in extra:
        lines.append(f"| `{loop}` | {LABELS[kind]} | {cell(delays['delay 0'])} | {cell(delays['delay 2'])} | "
                     f"{cell(delays['jitter 1-2'])} | {payload['verdict']}, {fmt(payload['late'])} m |")
    lines += ["", "Goals: delay 0, delay 2 and jitter: verdict ok, steady error ≤ 1e-4 m, no error status;",
              "payload ≤ 2e-5 m in `fci`. The robust tuner runs these three delay cases on the nominal plant and",
              "on the first of its plants for every candidate that passes the ensemble, and rejects one that is not",
              "ok, returns an error status or leaves a steady error above 1e-4 m in any of them",
              "([sweep.md](sweep.md#robust-tuning-tune---loop-name---monte-carlo-n)); the nominal tuner does not.",
              "", "The controllers:", ""]
    for (loop, kind), text in gains.items():
        t = tune_times[(loop, kind)]
        took = "" if kind == "paper" else (" (tuning time not recorded)" if not np.isfinite(t) else
                                           f" (tuned in {t / 60:.1f} min of wall time)")
        lines.append(f"- `{loop}`, {LABELS[kind]}: {text}{took}")
    lines += [
        "",
        f"![steady error over the ensemble per controller]({png_name})",
        "",
        f"Data: [{csv_name}]({csv_name}), one row per loop, controller and plant: `loop`, `controller` (paper,",
        "nominal, robust_no_delay, robust, robust_no_friction, robust_constant, robust_link_ramp), `plant_sample`",
        "(the `--plant-sample` number), `error_steady` (m, max",
        "over 5-10 s; inf if the run diverged), `peak_torque` (N m, whole run), `peak_torque_after` (N m, after",
        "1 s), `verdict` (ok, saturated, lost, diverged; [verdicts.md](verdicts.md)), `bad_status` (controller",
        "calls that returned an error status).",
        "",
        f"Regenerate: `python3 benchmarks/robustness.py --plants {args.plants}`: the evaluation of the tuned configs",
        "in `benchmarks/robustness_configs/` (each tuned by the command of its row; `--work EMPTY_DIR` tunes them",
        f"all again first). This page took {elapsed / 60:.0f} min of wall time on two cores shared with other work"
        f"{', the tuned configs reused' if reused else ', the tuning runs included'}.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
