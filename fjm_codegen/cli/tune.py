"""``fjm-codegen tune``: the gains (slow, or all four in a loop) by a global-then-local search, written back as a config."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from fjm_codegen.cli.common import grid_scenario, values_may_be_negative
from fjm_codegen.cli.sweep import _fast, _task, add_loop_options
from fjm_codegen.config.schema import preset_path

HELP_EPILOG = """\
what is tuned:
  without --loop: the slow gains k, C1 only, within --k-bounds x --c1-bounds;
    the fast gains stay fixed (the task's, or --fast-k/--fast-c1). A --rate
    too slow for them finds nothing and says so (exit 2).
  with --loop NAME: all four gains, through that loop model (its rate, delay,
    encoders, ...) on the stateful controller built for it: the slow gains
    within --k-bounds x --c1-bounds, the fast gains within --fast-k-bounds x
    --fast-c1-bounds, whose default puts the fast poles -k_fast/sqrt(mu) and
    C1_fast/sqrt(mu) (mu = 1/min stiffness) between 0.02 and 2 rad per sample:
    HI = 2 sqrt(mu) rate, LO = HI/100 (0.2:20 and -20:-0.2 for the paper's arm
    at 1 kHz); and both fast laws unless --fast-law is given.
  The summary prints every tuned gain against its bounds and notes one that
  lies on an edge (within 1 %): the best gains may lie beyond it.

cost: (1/T) int ||e||^2 dt + rho (1/T) int sum (u_i/u_max)^2 dt over the
horizon T, e the task error (end-effector position error for end-effector
tasks), u the applied torques, rho = --torque-weight; with --loop both
integrals start after the transient. The printed cost is the sum of the
printed terms. Feasible gains keep some torque at the limit for at most
--max-saturation s, do not diverge, get the verdict ok (docs/verdicts.md)
and, unless --allow-worse-tracking, track no worse than the configured gains
(tracking term and error at the horizon). Stability: without --loop, and when
the task constrains as many rows as the arm has links, the loop linearised at
the horizon must be stable (printed: the largest real part of its
eigenvalues, or with --rate the spectral radius of the one-sample map minus
1; < 0 stable); with --loop, or on a redundant arm, no linearisation is made
and the run itself judges it (it must not diverge, verdict ok): the summary
says which. Search: the configured gains, a --grid x --grid log-spaced
lattice over the bounds, then bounded Nelder-Mead from the best feasible
point; the result never costs more than the configured gains. The config
written to --out is the input config with the task's tuned gains (and with
--loop the fast law) replaced; the command printed last regenerates the C
that was tuned (with --loop NAME the stateful controller for that loop).

robust tuning (--monte-carlo N, needs --loop NAME): all four gains, the
loop's disturbance bandwidth (within --bandwidth-bounds, default 0.25x to 8x
the configured one, at most a quarter of the rate) and its estimator's process
noise (within --process-noise-bounds, default 0.1x to 30x the configured one;
--k-bounds default 0.5:500) for N plants drawn from the config's [uncertainty] table
(--uncertainty U: every parameter +/-U; plant samples --seed .. --seed+N-1,
each reproduced by simulate --plant-sample).
Each run starts from rest and lasts --horizon (default 10 s); the cost is the
--percentile (default 95) of the steady error, the largest task error over the
second half of the run, over the plants. A controller is feasible when on every
plant the verdict is ok, no controller call returns an error status and no
torque rides the limit for more than --max-saturation s, and, with the torque's
true delay one sample shorter, one longer and jittering between the built
delay and one more (the controller built for the loop's delay), on the
nominal plant and the first --delay-plants plants (default 1): the verdict
ok, no error status and a steady error of at most --delay-error (default
1e-4; --no-delay-cases: not judged). With --nominal-error E (in the task's
units; default 3e-6; inf: not judged) a last stage judges the nominal plant at the
built delay (the median of 5 runs, 4 of them with 1e-7 rad more noise on
the angles): when the cheapest controller found is above E, it searches
from there (each disturbance model at lower bandwidths with each dead zone,
the motor-side scales, process noises and inertial fits, then the gains) for the cheapest one within E and
keeps it; when none is, it keeps the cheapest and the summary gives the
closest.
Search: the
configured controller; --grid bandwidths; a --grid x --grid lattice of the fast
gains; one of the slow gains and its diagonal; Nelder-Mead over all four gains
(--max-evaluations controllers, default 40); the bandwidths again; all of it
for both fast laws unless --fast-law is given. Every stage
runs its controllers x plants as one batch on --workers threads, or on a Dask
cluster with --scheduler tcp://HOST:PORT. The config written to --out has the
task's gains and [loop.NAME] disturbance_bandwidth replaced (and process_noise,
motor_disturbance_scale where the tuned ones differ from the input's).
Start-up shaping (unless --no-start-shaping): every candidate runs, and the
config written gets, the task's approach_speed (default 1 m/s) and
approach_acceleration (default 10 m/s^2) and [pinv] singular_damping 0.1
below singular_band 0.15 (the task's and [pinv]'s own values where set), so
that a start far off the path or at a singular pose costs no torque burst
(docs/law.md). A controller whose commanded torque exceeds --torque-bound
(N_M N m, or P% of each joint's own [arm] torque_limit) anywhere in any run
is infeasible (default: 15%, 150 N m on the paper's arm; none: not judged).
The search runs for each of the estimator's disturbance models of
--disturbance-models M1,M2 (docs/real_loop.md: "constant" random walks,
"ramp", "link_ramp": the link side's as ramps; default: the loop's own, then
link_ramp): the loop's own first, from the configured controller, then each
other one once, from the best controller so far; the best controller's model
is written to [loop.NAME] disturbance_model when it differs. With --friction
adapted (the default when the loop estimates disturbances and the ensemble has
unknown Coulomb friction) every candidate fits the motors' Coulomb friction
online (docs/real_loop.md), and the config gets [loop.NAME] friction = "adapted";
the fit's window is then tried at the tuned gains at --friction-windows W1,W2
(s; default: the configured friction_window times 0.5, 1, 2, 3, 4 and 8), and
written to [loop.NAME] friction_window when another one is better. With
quantised encoders, last, the residuals' dead zone ([loop.NAME]
measurement_deadzone, docs/real_loop.md) is tried at --deadzones D1,D2
(encoder steps; default 0, 0.2 and 0.3), each with every bandwidth of the
grid, then Nelder-Mead there once more when that moved the estimator. Before
the dead zones, on a planar arm, the online fit of the link inertial parameters
([loop.NAME] inertial = "adapted", docs/real_loop.md) is tried on and off
(--inertial M1,M2), then Nelder-Mead there once more when that moved it.
CSV columns of a robust --log: k, c1, k_fast, c1_fast, fast_law, disturbance_model, bandwidth (Hz),
process_noise (N m), motor_scale (the motor-side disturbance intensity over the
link side's), friction_window (s, the Coulomb-friction fit's; empty when not fitted), deadzone (encoder
steps), inertial (adapted or none: the link inertial parameters' online fit), cost (the percentile's steady error, m; empty if infeasible), percentile_error,
median, worst (m), peak_torque (N m, also over the delay cases),
saturation_time (s), the largest over the plants; delay_worst (m, the largest steady error of the delay cases,
empty when they did not run); nominal_error (m, the nominal plant's at the built delay, the median of 5 runs;
empty but for --nominal-error's last stage);
feasible (0/1); reason.

CSV columns (--log): k, c1 (slow gains); k_fast, c1_fast (fast gains);
cost (empty if infeasible); tracking, torque (the two terms, unweighted);
error (at the horizon); saturation_time (s at the limit); stability (< 0:
stable; empty if not linearised or diverged); feasible (0/1); verdict (ok,
saturated, lost, diverged); reason (why infeasible).
"""


def _bounds(text: str, name: str) -> tuple[float, float]:
    from fjm_codegen.cli.common import UsageError

    parts = text.split(":")
    try:
        lo, hi = (float(v) for v in parts)
    except ValueError:
        raise UsageError(f"{name}: expected LO:HI, got {text!r}") from None
    return lo, hi


def generate_command(args, task: str) -> str:
    """The ``generate`` command that builds the C that was tuned: the written config (the path as given),
    an output directory beside it (not the default ``generated``), the task and, with ``--loop``, the
    stateful controller for that loop."""
    import shlex

    from fjm_codegen.cli.common import PROG

    out = Path(args.out)
    parts = [PROG, "generate", "--config", args.out, "--out", str(out.with_name(f"{out.stem}_generated")),
             "--task", task]
    if args.loop:
        parts += ["--loop", args.loop]
    return shlex.join(parts)


def cmd_tune(args) -> int:
    from fjm_codegen.cli.common import (
        UsageError,
        _load_config,
        loop_and_plant,
        output_file,
    )
    from fjm_codegen.config.write import relocate_urdf, write_text
    from fjm_codegen.design.tune import TuneError, tune, tuned_config_text

    output_file(args.out, "--out", make_parent=True)
    output_file(args.log, "--log")
    cfg = _load_config(args)
    task = _task(args, cfg)
    loop, plant = loop_and_plant(args, cfg)
    source = Path(args.config) if args.config else preset_path("paper")
    if args.workers < 1:
        raise UsageError(f"--workers: must be at least 1, got {args.workers}")
    if args.monte_carlo is not None:
        return _robust(args, cfg, task, loop, plant, source)
    if args.no_delay_cases or args.delay_plants != 1 or args.delay_error is not None:
        raise UsageError("--delay-plants/--delay-error/--no-delay-cases: only with --monte-carlo N (robust tuning)")
    if args.torque_bound is not None or args.no_start_shaping:
        raise UsageError("--torque-bound/--no-start-shaping: only with --monte-carlo N (robust tuning)")
    for option in ("uncertainty", "percentile", "scheduler", "bandwidth_bounds", "process_noise_bounds", "seed",
                   "disturbance_models", "friction", "friction_windows", "deadzones", "nominal_error", "inertial"):
        if getattr(args, option) is not None:
            raise UsageError(f"--{option.replace('_', '-')}: only with --monte-carlo N (robust tuning)")
    args.grid = 9 if args.grid is None else args.grid
    args.k_bounds = args.k_bounds or "0.5:50"
    args.max_evaluations = 150 if args.max_evaluations is None else args.max_evaluations
    try:
        from fjm_codegen.design.tune import LOOP_HORIZON

        horizon = args.horizon if args.horizon is not None else (LOOP_HORIZON if loop else 2.0)
        rho = args.torque_weight if args.torque_weight is not None else (0.0 if loop else 1.0)
        scenario = grid_scenario(cfg, task, horizon=horizon, rate=args.rate, fast=_fast(args, cfg, task),
                                 step=args.step, loop=loop, plant=plant)
        result = tune(scenario, torque_weight=rho, max_saturation=args.max_saturation,
                      k_bounds=_bounds(args.k_bounds, "--k-bounds"), c1_bounds=_bounds(args.c1_bounds, "--c1-bounds"),
                      grid=args.grid, max_evaluations=args.max_evaluations, workers=args.workers,
                      allow_worse_tracking=args.allow_worse_tracking,
                      progress=not args.quiet, search_fast_law=args.fast_law is None,
                      fast_k_bounds=None if args.fast_k_bounds is None else _bounds(args.fast_k_bounds,
                                                                                      "--fast-k-bounds"),
                      fast_c1_bounds=None if args.fast_c1_bounds is None else _bounds(args.fast_c1_bounds,
                                                                                        "--fast-c1-bounds"))
    except TuneError as exc:
        raise UsageError(str(exc)) from None
    print(result.summary())
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_text(out, relocate_urdf(tuned_config_text(source, result), Path(source).parent, out.parent))
    what = f"the stateful controller for the loop {args.loop}" if args.loop else "the C"
    print(f"{args.out}: config with the tuned gains; regenerate {what} with: {generate_command(args, task)}")
    if args.log:
        print(f"{result.to_csv(args.log)}: {len(result.history)} evaluations (CSV)")
    return 0


#: Default --k-bounds of robust tuning: a stiffer slow loop than the nominal tuner's range holds pays off there.
ROBUST_K_BOUNDS = "0.5:500"


#: Default --torque-bound of robust tuning, as a share of each joint's [arm] torque_limit (150 N m of 1000).
TORQUE_BOUND_FRACTION = 0.15


def _values(text: str | None, option: str, noun: str, form: str) -> tuple[float, ...] | None:
    """``--OPTION V1,V2``: the finite numbers, or None; the error names them as ``noun`` (``windows``) in ``form``
    (``W1,W2 (s)``)."""
    from fjm_codegen.cli.common import UsageError

    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise UsageError(f"{option}: expected {form}, got {text!r}") from None
    if not values or not all(math.isfinite(v) for v in values):
        raise UsageError(f"{option}: expected finite {noun} {form}, got {text!r}")
    return values


def _nominal_error(value: float | None) -> float | None:
    """``--nominal-error E``: the bound; :data:`~fjm_codegen.design.robust_options.NOMINAL_ERROR` when not
    given, None for ``inf`` (not judged)."""
    from fjm_codegen.design.robust_options import NOMINAL_ERROR

    if value is None:
        return NOMINAL_ERROR
    return None if value == math.inf else value


def _torque_bound(text: str | None):
    """``--torque-bound``: N m on every joint, ``P%`` of each joint's own torque limit, ``none`` (not judged);
    by default :data:`TORQUE_BOUND_FRACTION` of each joint's limit."""
    from fjm_codegen.cli.common import UsageError
    from fjm_codegen.design.robust_options import TorqueBound

    if text is None:
        return TorqueBound(TORQUE_BOUND_FRACTION, share=True)
    text = text.strip()
    if text.lower() == "none":
        return None
    share = text.endswith("%")
    reason = "must be a positive number of N m, a share of each joint's limit such as 15%, or none"
    try:
        value = float(text[:-1] if share else text)
    except ValueError:
        raise UsageError(f"--torque-bound: {reason}, got {text!r}") from None
    if not (math.isfinite(value) and value > 0) or (share and value > 100):
        raise UsageError(f"--torque-bound: {reason}, got {text}")
    return TorqueBound(value / 100 if share else value, share=share)


def _robust(args, cfg, task, loop, plant, source) -> int:
    """``tune --monte-carlo N``: the robust controller of a loop for an ensemble of plants."""
    from fjm_codegen.cli.common import UsageError, uncertainty_of
    from fjm_codegen.config.write import write_text
    from fjm_codegen.design.sweep import GridError
    from fjm_codegen.design.robust import robust_config_text, robust_tune
    from fjm_codegen.design.robust_options import DELAY_ERROR, ROBUST_HORIZON, RobustSearch, StartShaping
    from fjm_codegen.design.tune import TuneError

    if loop is None:
        raise UsageError("--monte-carlo: robust tuning runs in a loop model: give --loop NAME")
    if plant is not None:
        raise UsageError("--plant: robust tuning samples its plants from [uncertainty]; leave --plant out")
    if args.monte_carlo < 1:
        raise UsageError(f"--monte-carlo: must be at least 1, got {args.monte_carlo}")
    if args.torque_weight is not None or args.allow_worse_tracking:
        raise UsageError("--torque-weight/--allow-worse-tracking: robust tuning's cost is a percentile of the "
                         "steady error; leave them out")
    uncertainty = uncertainty_of(args, cfg)
    horizon = args.horizon if args.horizon is not None else ROBUST_HORIZON
    torque_bound = _torque_bound(args.torque_bound)
    start = None if args.no_start_shaping else StartShaping.of(cfg.task(task), cfg.pinv)
    try:
        scenario = grid_scenario(cfg, task, horizon=horizon, fast=_fast(args, cfg, task), step=args.step, loop=loop)
        search = RobustSearch(
            monte_carlo=args.monte_carlo, percentile=95.0 if args.percentile is None else args.percentile,
            seed=args.seed or 0, k_bounds=_bounds(args.k_bounds or ROBUST_K_BOUNDS, "--k-bounds"),
            c1_bounds=_bounds(args.c1_bounds, "--c1-bounds"),
            fast_k_bounds=None if args.fast_k_bounds is None else _bounds(args.fast_k_bounds, "--fast-k-bounds"),
            fast_c1_bounds=None if args.fast_c1_bounds is None else _bounds(args.fast_c1_bounds, "--fast-c1-bounds"),
            bandwidth_bounds=None if args.bandwidth_bounds is None else _bounds(args.bandwidth_bounds,
                                                                                "--bandwidth-bounds"),
            process_noise_bounds=None if args.process_noise_bounds is None else _bounds(
                args.process_noise_bounds, "--process-noise-bounds"),
            grid=4 if args.grid is None else args.grid,
            max_evaluations=40 if args.max_evaluations is None else args.max_evaluations,
            max_saturation=args.max_saturation, workers=args.workers, scheduler=args.scheduler,
            progress=not args.quiet, search_fast_law=args.fast_law is None,
            delay_cases=() if args.no_delay_cases else None, delay_plants=args.delay_plants,
            delay_error=DELAY_ERROR if args.delay_error is None else args.delay_error,
            torque_bound=torque_bound, start=start,
            disturbance_models=None if args.disturbance_models is None else tuple(
                m.strip() for m in args.disturbance_models.split(",") if m.strip()),
            friction=args.friction,
            friction_windows=_values(args.friction_windows, "--friction-windows", "windows", "W1,W2 (s)"),
            deadzones=_values(args.deadzones, "--deadzones", "dead zones", "D1,D2 (encoder steps)"),
            inertial=None if args.inertial is None else tuple(m.strip() for m in args.inertial.split(",") if m.strip()),
            nominal_error=_nominal_error(args.nominal_error))
        result = robust_tune(scenario, uncertainty, search)
    except (TuneError, GridError) as exc:
        raise UsageError(str(exc)) from None
    print(result.summary())
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_text(out, robust_config_text(source, result))
    print(f"{args.out}: config with the robust gains and bandwidth; regenerate the stateful controller for the "
          f"loop {args.loop} with: {generate_command(args, task)}")
    if args.log:
        print(f"{result.to_csv(args.log)}: {len(result.history)} controllers (CSV)")
    return 0


def register(subparsers, common) -> None:
    p = subparsers.add_parser("tune", help="tune the slow gains k, C1 (with --loop all four gains) and write "
                                           "them back as a config",
                              description="Minimise tracking error plus a torque penalty over the slow gains of "
                                          "one task (with --loop NAME over the slow and the fast gains, in that "
                                          "loop model), subject to the torque limit and closed-loop stability.",
                              epilog=HELP_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    common(p, one_task=True, default_task="ellipse")
    values_may_be_negative(p)
    add_loop_options(p)
    p.add_argument("--torque-weight", type=float, default=None,
                   help="rho of the cost (default: 1; with --loop 0: steady tracking only)")
    p.add_argument("--allow-worse-tracking", action="store_true",
                   help="let the cost trade tracking for torque; by default the tuned gains track no worse than "
                        "the configured ones (tracking term and error at the horizon)")
    p.add_argument("--max-saturation", type=float, default=0.1,
                   help="longest time in s with a torque at the limit (default: 0.1)")
    p.add_argument("--k-bounds", default=None,
                   help="search range of the slow k, LO:HI (default: 0.5:50; robust: 0.5:500)")
    p.add_argument("--c1-bounds", default="-1000:-1",
                   help="search range of the slow C1, LO:HI (default: -1000:-1)")
    p.add_argument("--fast-k-bounds", default=None,
                   help="with --loop: search range of the fast k, LO:HI (default: from the loop's rate, "
                        "2 sqrt(mu) rate / 100 : 2 sqrt(mu) rate, see below)")
    p.add_argument("--fast-c1-bounds", default=None,
                   help="with --loop: search range of the fast C1, LO:HI (default: the negatives of the fast k's)")
    p.add_argument("--grid", type=int, default=None,
                   help="lattice points per axis of the global stage (default: 9; robust: 4)")
    p.add_argument("--max-evaluations", type=int, default=None,
                   help="closed-loop runs of the local stage (default: 150; robust: 40 controllers)")
    p.add_argument("--monte-carlo", type=int, default=None, metavar="N",
                   help="robust tuning (with --loop): the cost is a percentile of the steady error over N plants "
                        "drawn from [uncertainty] (see below)")
    from fjm_codegen.cli.sweep import add_uncertainty_option

    add_uncertainty_option(p)
    p.add_argument("--percentile", type=float, default=None,
                   help="robust: percentile of the steady error over the plants that is minimised (default: 95)")
    p.add_argument("--seed", type=int, default=None, help="robust: first plant-sample number (default: 0)")
    p.add_argument("--bandwidth-bounds", default=None,
                   help="robust: range of the disturbance bandwidth in Hz, LO:HI (default: 0.25x to 8x the loop's)")
    p.add_argument("--process-noise-bounds", default=None,
                   help="robust: range of the estimator's process noise in N m, LO:HI (default: 0.1x to 30x the "
                        "loop's process_noise)")
    p.add_argument("--delay-plants", type=int, default=1, metavar="K",
                   help="robust: the delay cases run on the nominal plant and the first K plants (default: 1)")
    p.add_argument("--delay-error", type=float, default=None, metavar="E",
                   help="robust: largest steady error of a delay case, in the task's units (default: 1e-4)")
    p.add_argument("--no-delay-cases", action="store_true",
                   help="robust: do not judge the controllers with the true delay off the built one")
    p.add_argument("--torque-bound", default=None, metavar="N_M|P%",
                   help="robust: reject a controller whose commanded torque exceeds N_M N m, or P %% of its joint's "
                        "own torque limit, on any joint, plant or delay case over the whole run; none: not judged "
                        "(default: 15%%, 150 N m on the paper's arm)")
    p.add_argument("--no-start-shaping", action="store_true",
                   help="robust: tune the task's law as configured, without the approach speed, acceleration and "
                        "the damping near a singularity that are otherwise added (see below)")
    p.add_argument("--disturbance-models", default=None, metavar="M1,M2",
                   help="robust: the estimator's disturbance models to search, each after the first from the best "
                        "so far, the best written (constant, ramp, link_ramp); default: the loop's own, then link_ramp")
    p.add_argument("--friction", default=None, choices=("adapted", "none"),
                   help="robust: the motor friction of every candidate ([loop.NAME] friction); default: adapted "
                        "when the loop estimates disturbances and the ensemble has unknown Coulomb friction")
    p.add_argument("--friction-windows", default=None, metavar="W1,W2",
                   help="robust, with the friction fitted: the fit's windows (s) tried at the tuned gains besides "
                        "the configured one (default: the configured friction_window times 0.5, 1, 2, 3, 4, 8)")
    p.add_argument("--deadzones", default=None, metavar="D1,D2",
                   help="robust, with quantised encoders: the residuals' dead zones (encoder steps, [0, 0.5)) tried "
                        "at the tuned gains with every bandwidth besides the configured one (default: 0, 0.2, 0.3)")
    p.add_argument("--inertial", default=None, metavar="M1,M2",
                   help="robust: the online fit of the link inertial parameters ([loop.NAME] inertial: adapted, "
                        "none) tried at the tuned gains besides the configured one (default: both on a planar arm "
                        "when the loop estimates disturbances)")
    p.add_argument("--nominal-error", type=float, default=None, metavar="E",
                   help="robust: bound on the nominal plant's steady error at the built delay (the median of 5 "
                        "runs), in the task's units: a last stage searches from the cheapest controller for the "
                        "cheapest one within it (default: 3e-6; inf: not judged)")
    p.add_argument("--scheduler", help="robust: Dask scheduler address (tcp://HOST:PORT); default: run locally")
    p.add_argument("--out", default="tuned.toml", help="config to write (default: tuned.toml)")
    p.add_argument("--log", default=None, help="write every evaluation as CSV (columns below)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_tune)
