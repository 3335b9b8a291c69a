"""``fjm-codegen simulate``: closed-loop simulation of the full flexible-joint arm."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from fjm_codegen.cli.common import values_may_be_negative
from fjm_codegen.sim.verdict import transient_end

EPILOG = """\
modes:
  without --rate the controller is evaluated inside the right-hand side
  (continuous; SciPy LSODA, --rtol/--atol); with --rate HZ it runs at the
  sample instants and its torque is held between them (zero-order hold) while
  the plant is integrated by fixed-step RK4.

CSV columns (--out):
  t                  time, s
  q_link_i           link angle i, rad (i = 1..n; paper: q2)
  dq_link_i          link rate i, rad/s
  q_motor_i          motor angle i, rad (paper: q1)
  dq_motor_i         motor rate i, rad/s
  u_i                motor torque i the controller commanded, N m (with --loop the drive
                     applies it after its rate limit, quantum and delay)
  error              task error norm: ||q_link - q_d|| (rad, joint_angle),
                     ||q_link' - q_d'|| (rad/s, joint_velocity),
                     ||p - p_d|| (m, end_effector), ||A q' - c|| (raw)
  ex, ey             end_effector tasks only: p - p_d, m (and ez with z_d, URDF arms)
  meas_q_link_i      with --loop: link angle i as the controller measured it, rad
  meas_q_motor_i     with --loop: motor angle i as the controller measured it, rad
  r_<slot>           with --reference: the reference at t, one column per slot of r
                     (r_px, r_px_dot, r_px_ddot, ...: the input's unit, per s, per s^2)

run-time inputs and payloads:
  a task with inputs (inputs = ["px", "py"]) needs --reference FILE.csv: a
  column t (s, increasing) and one per input, optionally <name>_dot and
  <name>_ddot (otherwise a smoothing spline gives the derivatives); outside
  the file's time range the reference holds its end values. --payload M,C,I
  puts a body on the last link (mass kg, centre m from the last joint,
  inertia kg m^2 about its centre), from the start or from --payload-at T s.
  A controller whose task declares runtime = ["payload"] is told it through
  p[] at the same instant unless --payload-untold; any other controller is
  never told (a note says so).

summary line: TASK LABEL backend=B: VERDICT; ... where VERDICT is ok, saturated,
lost or diverged (rules: fjm_codegen.sim.verdict; docs/verdicts.md).
"""


#: Limits that keep a run within memory: trajectory rows held at once, control samples.
MAX_ROWS = 5e7
MAX_SAMPLES = 1e9


def _positive_float(what: str):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number of {what}, got {text!r}") from None
        if not math.isfinite(value) or value <= 0:
            raise argparse.ArgumentTypeError(f"must be a positive number of {what}, got {text}")
        return value
    return parse


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _last_sample(rate: float, horizon: float) -> float:
    """Time (s) of the last sample of a run of ``horizon`` s at ``rate`` Hz (as the loop engine counts them)."""
    return math.floor(horizon * rate + 1e-9) / rate


def dropout_samples(dropout: tuple[float, int], rate: float, horizon: float) -> int:
    """How many of the ``N`` samples of ``--dropout T,N`` fall within a run of ``horizon`` s at ``rate`` Hz.

    The loop engine samples at ``t_k = k / rate``, ``k = 0 .. floor(horizon rate)``, and drops the ``N``
    samples from the first with ``t_k >= T`` on.
    """
    t0, count = dropout
    periods = math.floor(horizon * rate + 1e-9)
    first = max(0, math.ceil(t0 * rate - 1e-9))
    return max(0, min(count, periods - first + 1))


def summary_line(result, backend: str = "c") -> str:
    """``TASK LABEL backend=B: VERDICT; ...``: the verdict is the word after the colon."""
    unit = {"joint_angle": "rad", "joint_velocity": "rad/s", "end_effector": "m"}.get(result.task_kind, "")
    m = result.metrics
    what = result.verdict
    if result.diverged:
        what += f" at t = {result.diverged_at:.4g} s"
    elif m.get("bad_status", 0) > 0:
        what += f" ({int(m['bad_status'])} sample(s) with a controller error and zero torque)"
    elif result.reach is not None and not result.reach.reachable:
        what += f" (the reference leaves the workspace at t = {result.reach.first_exit:.3f} s)"
    after = result.horizon - transient_end(result.horizon)
    # a run that stopped (diverged) has no final error, no steady window and no share of the time after the
    # transient: n/a, as in the report's tables, never the zero its accumulators started from
    stopped = result.diverged
    final = "n/a" if stopped or not len(result.error) else f"{result.error[-1]:.3e} {unit}".rstrip()
    steady = m.get("error_steady", math.nan)
    steady = "n/a" if stopped or not math.isfinite(steady) else f"{steady:.3e} {unit}".rstrip()
    sat = "n/a" if stopped or after <= 0 else f"{100 * m.get('saturation_after', 0.0) / after:.3g} %"
    peak = f"{abs(result.u).max():.4g} N m" if result.u.size else "n/a"
    return (f"{result.task} {result.label} backend={backend}: {what}; final error {final}; "
            f"steady max {steady}; max |u| {peak}; "
            f"at the limit {sat} after {transient_end(result.horizon):.3g} s; {len(result.t)} rows; "
            f"wall {result.wall_time:.3f} s")


def register(subparsers, common) -> None:
    from fjm_codegen.cli.common import add_loop_arguments

    p = subparsers.add_parser(
        "simulate", help="simulate the full flexible-joint arm in closed loop (U-K or PID)",
        description="Simulate the full 4n-state flexible-joint arm in closed loop from the zero state.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    common(p, one_task=True)
    p.add_argument("--controller", choices=("uk", "pid"), default="uk",
                   help="uk: the generated U-K controller; pid: the section 4.1 baseline (default: uk)")
    p.add_argument("--backend", choices=("c", "numpy"), default="c",
                   help="c: compiled closed loop; numpy: the NumPy reference and plant (slow; default: c)")
    p.add_argument("--rate", type=_positive_float("Hz"), default=None,
                   help="control rate in Hz for sampled data with zero-order hold (default: continuous)")
    add_loop_arguments(p)
    p.add_argument("--stateless", action="store_true",
                   help="with --loop: run today's stateless controller through the loop (rates by differencing, "
                        "no delay compensation) instead of the stateful one built for it")
    p.add_argument("--dropout", default=None, metavar="T,N",
                   help="with --loop: the N measurements from time T (s) on are not finite (an injected fault)")
    p.add_argument("--delay", type=int, default=None, metavar="N",
                   help="with --loop: the true delay (samples, 0 to 3) of the torque on its way to the plant; the "
                        "controller stays built for the loop's delay (default: the loop's)")
    p.add_argument("--delay-jitter", action="store_true",
                   help="with --loop: the torque reaches the plant the loop's delay (or --delay) late, or one sample "
                        "later, drawn at random each sample (seeded by the loop's seed)")
    p.add_argument("--horizon", type=_positive_float("seconds"), default=10.0, help="simulated time, s (default: 10)")
    p.add_argument("--pid-feedback", choices=("motor", "link"), default="motor",
                   help="angles the PID feeds back: motor (collocated, stable; default) or link (diverges)")
    p.add_argument("--dir", default=None,
                   help="run the controller generated in DIR/<task>/ (for instance a --real float build) "
                        "instead of building it from the config")
    p.add_argument("--real", choices=("double", "float"), default=None,
                   help="with --dir: which build to run when DIR/<task>/ holds both (default: the one there)")
    p.add_argument("--substeps", type=_positive_int, default=None,
                   help="RK4 steps per sample (default: step <= 50 us)")
    p.add_argument("--output-dt", type=_positive_float("seconds"), default=None,
                   help="output spacing, s (default: every sample; 1 ms when continuous)")
    p.add_argument("--rtol", type=_positive_float("(relative)"), default=1e-8, help="continuous mode rtol (1e-8)")
    p.add_argument("--atol", type=_positive_float("(absolute)"), default=1e-10, help="continuous mode atol (1e-10)")
    p.add_argument("--reference", default=None, metavar="FILE.csv",
                   help="the run-time inputs of a task that declares them (columns t and one per input; "
                        "see below)")
    p.add_argument("--payload", default=None, metavar="M,C,I",
                   help="the plant carries a payload on its last link: mass (kg), centre (m from the last "
                        "joint), inertia (kg m^2 about its centre)")
    p.add_argument("--payload-at", type=float, default=None, metavar="T",
                   help="with --payload: the arm picks it up at T s (default: it carries it from the start)")
    p.add_argument("--payload-untold", action="store_true",
                   help="with --payload: the controller's p[] payload stays zero (it is not told)")
    p.add_argument("--plant-sample", type=int, default=None, metavar="SEED",
                   help="run plant sample SEED of the config's [uncertainty] (its parameters, unknown friction and "
                        "encoder noise): member SEED-S of a sweep/tune --monte-carlo ensemble with --seed S, run "
                        "as the ensemble runs it (the stateful controller with its gains as run-time parameters)")
    from fjm_codegen.cli.sweep import add_uncertainty_option

    add_uncertainty_option(p)
    p.add_argument("--out", default=None, help="write the trajectory as CSV (columns below)")
    p.add_argument("--plot", default=None, help="write a PNG of error, angles (or rates) and torques")
    values_may_be_negative(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from fjm_codegen.cli.common import (
        UsageError,
        _load_config,
        loop_and_plant,
        output_file,
    )

    output_file(args.out, "--out")
    output_file(args.plot, "--plot")
    rows = args.horizon / (args.output_dt or (1.0 / args.rate if args.rate else 1e-3))
    if args.rate and args.rate * args.horizon > MAX_SAMPLES:
        raise UsageError(f"--rate: {args.rate:g} Hz over {args.horizon:g} s is more than {MAX_SAMPLES:.0e} samples")
    if rows > MAX_ROWS:
        option = "--output-dt" if args.output_dt else "--horizon"
        raise UsageError(f"{option}: {args.horizon:g} s of output gives more than {MAX_ROWS:.0e} rows "
                         f"(raise --output-dt)")
    cfg = _load_config(args)
    if not args.task or len(args.task) != 1:
        raise UsageError(f"--task: give exactly one task (known: {', '.join(sorted(cfg.tasks))})")
    name = args.task[0]
    task = cfg.task(name)
    loop, plant = loop_and_plant(args, cfg)
    if (loop is not None and not loop.ideal or plant is not None) and args.backend != "c":
        raise UsageError("--backend: loop effects and --plant run on the compiled loop only (--backend c)")
    controller = args.controller
    if args.dir is not None:
        from fjm_codegen.codegen.emit import REALS, controller_stem

        if args.controller != "uk" or args.backend != "c":
            raise UsageError("--dir: runs a generated U-K controller, only with --controller uk --backend c")
        directory = Path(args.dir) / name
        reals = [r for r in ((args.real,) if args.real else REALS)
                 if (directory / f"fjm_{controller_stem(name, r)}.c").exists()]
        if not reals:
            what = f"{args.real} " if args.real else ""
            raise UsageError(f"--dir: no generated {what}controller for task '{name}' in {args.dir}")
        if len(reals) > 1:
            raise UsageError(f"--real: {directory} holds a double and a float build; say which to run")
        controller = directory / f"fjm_{controller_stem(name, reals[0])}.h"
    if args.controller == "pid":
        from fjm_codegen.sim.pid import check_task
        check_task(task)
    dropout = None
    if args.dropout is not None:
        if loop is None:
            raise UsageError("--dropout: needs --loop (faults are injected into the loop's measurements)")
        try:
            t0, count = args.dropout.split(",")
            dropout = (float(t0), int(count))
        except ValueError:
            raise UsageError(f"--dropout: expected T,N (seconds, samples), got {args.dropout!r}") from None
        if not (math.isfinite(dropout[0]) and dropout[0] >= 0 and dropout[1] >= 1):
            raise UsageError(f"--dropout: need T >= 0 and N >= 1, got {args.dropout!r}")
        lost = dropout_samples(dropout, loop.rate, args.horizon)
        if lost == 0:
            raise UsageError(f"--dropout: starts at {dropout[0]:g} s, after the last sample of the run "
                             f"({_last_sample(loop.rate, args.horizon):g} s; --horizon {args.horizon:g}): "
                             f"nothing would be lost")
        if lost < dropout[1]:
            import sys

            from fjm_codegen.cli.common import PROG

            print(f"{PROG}: note: --dropout: the run ends at {args.horizon:g} s, within the dropout: "
                  f"{lost} of its {dropout[1]} samples are lost, the rest would fall after the horizon",
                  file=sys.stderr)
    if args.stateless and loop is None:
        raise UsageError("--stateless: needs --loop (without a loop the controller is the stateless one)")
    _check_delay(args, loop)
    rate = args.rate
    if loop is not None and args.rate is None and args.output_dt is None and loop.rate * args.horizon > MAX_ROWS:
        raise UsageError(f"--output-dt: {args.horizon:g} s at {loop.rate:g} Hz gives more than {MAX_ROWS:.0e} rows")
    reference, payload = _signals(args, cfg, task)
    sample = _plant_sample(args, cfg, loop, name, controller)
    # IntegrationGaveUp: exit 1, one line
    result = _run(args, cfg, name, controller, rate, loop, plant, dropout, reference, payload, sample)
    if payload is not None:
        told = result.info["payload"]["told"]
        when = f"from t = {args.payload_at:g} s" if args.payload_at is not None else "from the start"
        print(f"payload {payload[0]:g} kg, centre {payload[1]:g} m, inertia {payload[2]:g} kg m^2 {when}; "
              f"controller {'told through p[]' if told else 'not told'}")
    print(summary_line(result, args.backend))
    if args.out:
        print(f"wrote {result.to_csv(args.out)}")
    if args.plot:
        result.plot(args.plot)
        print(f"wrote {args.plot}")
    return 0


def _signals(args, cfg, task):
    """``(ReferenceSignal or None, payload or None)`` from --reference and --payload*, checked against the task."""
    import sys

    from fjm_codegen.cli.common import PROG, UsageError
    from fjm_codegen.sim.simulate import check_payload

    reference = None
    if task.inputs and args.controller == "pid":
        raise UsageError(f"--controller: the PID baseline follows a task's own reference; task '{task.name}' "
                         f"takes its reference at run time ({', '.join(task.inputs)})")
    if task.inputs and args.reference is None:
        raise UsageError(f"--reference: task '{task.name}' takes its reference at run time "
                         f"({', '.join(task.inputs)}); give --reference FILE.csv with columns t, "
                         f"{', '.join(task.inputs)}")
    if args.reference is not None:
        if not task.inputs:
            raise UsageError(f"--reference: task '{task.name}' has no run-time inputs (it follows its own "
                             f"reference); give a task with inputs = [...]")
        if args.backend != "c":
            raise UsageError("--reference: runs on the compiled loop only (--backend c)")
        from fjm_codegen.cli.common import load_reference_option

        reference = load_reference_option(args.reference, task.inputs)
        if not reference.covers(0.0, args.horizon):
            print(f"{PROG}: note: {args.reference} covers t in [{reference.t_start:g}, {reference.t_end:g}] s, "
                  f"the run [0, {args.horizon:g}] s; outside the file the reference holds its end value "
                  f"(rates zero)", file=sys.stderr)
    payload = None
    if args.payload is None:
        if args.payload_at is not None:
            raise UsageError("--payload-at: needs --payload M,C,I")
        if args.payload_untold:
            raise UsageError("--payload-untold: needs --payload M,C,I")
        return reference, None
    if cfg.arm.spatial:
        raise UsageError("--payload: a payload on the last link needs a planar arm (on a URDF arm, add the load "
                         "to the tip link's inertial data, or simulate with --plant OTHER.toml)")
    if args.backend != "c":
        raise UsageError("--payload: runs on the compiled loop only (--backend c)")
    parts = args.payload.split(",")
    try:
        if len(parts) != 3:
            raise ValueError(f"expected M,C,I (mass kg, centre m, inertia kg m^2), got {args.payload!r}")
        try:
            values = [float(v) for v in parts]
        except ValueError:
            raise ValueError(f"expected three numbers M,C,I, got {args.payload!r}") from None
        payload = check_payload(values)
    except ValueError as exc:
        raise UsageError(f"--payload: {exc}") from None
    if args.payload_at is not None and not (math.isfinite(args.payload_at) and 0 <= args.payload_at):
        raise UsageError(f"--payload-at: must be a time >= 0 s, got {args.payload_at!r}")
    if "payload" not in task.runtime and args.controller == "uk":
        print(f"{PROG}: note: task '{task.name}' has no run-time payload (runtime = [\"payload\"]): the plant "
              f"carries it, the controller is not told", file=sys.stderr)
    return reference, payload


def _plant_sample(args, cfg, loop, task: str, controller) -> dict:
    """The scenario fields of ``--plant-sample SEED``: the plant's ``theta``, its encoder noise and noise seed,
    and for the stateful U-K controller of a task without run-time inputs its gains as run-time parameters (the
    print the ensembles of ``sweep``/``tune --monte-carlo`` and benchmarks/robustness.py run, so that the run
    repeats its ensemble member exactly)."""
    import sys

    from fjm_codegen.cli.common import PROG, UsageError, uncertainty_of

    if args.plant_sample is None:
        if args.uncertainty is not None:
            raise UsageError("--uncertainty: only with --plant-sample SEED")
        return {}
    if args.plant_sample < 0:
        raise UsageError(f"--plant-sample: plant sample numbers are >= 0, got {args.plant_sample}")
    if args.backend != "c":
        raise UsageError("--plant-sample: runs on the compiled loop only (--backend c)")
    if args.plant is not None:
        raise UsageError("--plant-sample: perturbs the config's own arm; leave --plant out")
    uncertainty = uncertainty_of(args, cfg)
    if uncertainty.payload[1] > 0:
        raise UsageError("--plant-sample: [uncertainty] payload is not sampled; leave it out and give --payload")
    from fjm_codegen.model.plant import sample_plant

    theta, _ = sample_plant(uncertainty, args.plant_sample)
    print(f"{PROG}: note: plant sample {args.plant_sample}: {uncertainty.describe()}", file=sys.stderr)
    fields = dict(theta=tuple(theta.tolist()))
    if loop is not None:
        fields.update(encoder_noise=uncertainty.encoder_noise, noise_seed=args.plant_sample)
        task_obj = cfg.task(task)
        if controller == "uk" and not args.stateless and not task_obj.runtime and not task_obj.inputs:
            fields.update(runtime_gains=True)
    return fields


def _check_delay(args, loop) -> None:
    """``--delay`` and ``--delay-jitter``: only with ``--loop``, the true delay within what the loop engine holds."""
    from fjm_codegen.cli.common import UsageError
    from fjm_codegen.sim.loop import MAX_PLANT_DELAY

    for flag, given in (("--delay", args.delay is not None), ("--delay-jitter", args.delay_jitter)):
        if given and loop is None:
            raise UsageError(f"{flag}: needs --loop (the delay is the loop's)")
    if args.delay is not None:
        top = MAX_PLANT_DELAY - (1 if args.delay_jitter else 0)
        if not 0 <= args.delay <= top:
            extra = " with --delay-jitter" if args.delay_jitter else ""
            raise UsageError(f"--delay: must be a whole number of samples from 0 to {top}{extra}, got {args.delay}")


def _run(args, cfg, name, controller, rate, loop, plant, dropout, reference=None, payload=None, sample=None):
    from fjm_codegen.sim.simulate import simulate

    delays = dict(plant_delay=args.delay, delay_jitter=args.delay_jitter)

    return simulate(cfg, name, controller, rate=rate, horizon=args.horizon, backend=args.backend,
                    pid_feedback=args.pid_feedback, substeps=args.substeps, output_dt=args.output_dt,
                    rtol=args.rtol, atol=args.atol, progress=args.backend == "numpy", loop=loop, plant=plant,
                    stateless=args.stateless, dropout=dropout, reference=reference, payload=payload,
                    payload_at=args.payload_at, payload_told=not args.payload_untold, **delays,
                    **(sample or {}))
