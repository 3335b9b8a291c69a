"""``fjm-codegen excite``: design an excitation trajectory and write it as a config task ``excite``."""

from __future__ import annotations

import argparse
from pathlib import Path

from fjm_codegen.cli.common import values_may_be_negative

EPILOG = """\
trajectory: per joint q_i(t) = sum_l a_il sin(l w t) + b_il (cos(l w t) - 1),
w = 2 pi / period, with q(0) = 0 and q'(0) = 0 (the arm starts hanging at rest).
It minimises the condition number of the stacked identification regressor
(column-scaled, nominal model) by IPOPT, within the [excite] limits of the
config: angle_limit (rad, default 1.5), rate_limit (rad/s, default 3.0) and
torque_limit (N m, on the rigid-body torque M q'' + C q' + G + F(q'), default
half of arm.torque_limit); each a number or one per joint.

The config written to --out is the input config plus a joint_angle task
'excite' that tracks the trajectory with the given gains. Run it through a
loop model with encoders, say [loop.log] (rate = 1000.0, link_encoder_bits =
20, motor_encoder_bits = 20), log it and identify the arm from the measured
angles:

  fjm-codegen simulate --config excite.toml --task excite --loop log --horizon 10 --out run.csv
  fjm-codegen identify --config excite.toml --log run.csv --measured --out identified.toml
"""


def _gains_pair(k: float, c1: float, what: str):
    from fjm_codegen.cli.common import UsageError
    from fjm_codegen.config.schema import Gains

    if not (k > 0 and c1 < 0):
        raise UsageError(f"--{what}-k/--{what}-c1: need k > 0 and C1 < 0, got k = {k:g}, C1 = {c1:g}")
    return Gains(k=k, C1=c1)


def run(args) -> int:
    import tomllib

    from fjm_codegen.cli.common import UsageError, _load_config, output_file
    from fjm_codegen.config.schema import ConfigError, from_dict, preset_path
    from fjm_codegen.config.write import relocate_urdf, update_text, write_text
    from fjm_codegen.ident.excite import ExciteError, design, excite_updates

    out = output_file(args.out, "--out")
    slow = _gains_pair(args.slow_k, args.slow_c1, "slow")
    fast = _gains_pair(args.fast_k, args.fast_c1, "fast")
    cfg = _load_config(args)
    if cfg.arm.spatial:
        raise UsageError("--config: an excitation is designed for identifying a planar arm's link parameters; "
                         "a URDF arm's inertial data come from its URDF")
    source = Path(args.config) if args.config else preset_path("paper")
    try:
        result = design(cfg, horizon=args.horizon, period=args.period, harmonics=args.harmonics,
                        points=args.points, starts=args.starts, seed=args.seed, progress=not args.quiet)
    except ExciteError as exc:
        raise UsageError(str(exc)) from None
    head = [f"# Excitation designed by fjm-codegen excite: {result.a.shape[1]} harmonics, period "
            f"{result.period:g} s, condition number {result.cond:.4g}."]
    # the source config with the task added: its comments and layout are kept
    text = update_text(source.read_text(encoding="utf-8"), excite_updates(result, slow, fast), head)
    text = relocate_urdf(text, source.parent, Path(out).parent)
    data = tomllib.loads(text)
    try:
        from_dict(data, source=str(out), base=Path(out).parent)
    except ConfigError as exc:  # pragma: no cover - the design always gives a valid task
        raise UsageError(f"--out: the designed config does not load ({exc})") from None
    print(result.summary())
    write_text(out, text)
    print(next_steps(out, args.horizon, "log" in data.get("loop", {})))
    return 0


def next_steps(out, horizon: float, has_log_loop: bool) -> str:
    """The line that tells how to log the written task and identify the arm from the log.

    Its commands run as printed: ``simulate`` through the loop model ``[loop.log]``
    (a sampled loop with encoders; without one in the config, the line says to add it),
    writing ``run.csv``, and ``identify`` on that log's measured angles.
    """
    commands = (f"fjm-codegen simulate --config {out} --task excite --loop log --horizon {horizon:g} --out run.csv"
                f" && fjm-codegen identify --config {out} --log run.csv --measured --out identified.toml")
    add = "" if has_log_loop else (f"add a loop model to {out} (for example [loop.log] with rate = 1000.0, "
                                   "link_encoder_bits = 20, motor_encoder_bits = 20), then ")
    return f"{out}: config with the joint_angle task 'excite'; to log it and identify the arm, {add}run: {commands}"


def register(subparsers, common) -> None:
    from fjm_codegen.cli.simulate import _positive_float

    p = subparsers.add_parser("excite", help="design a periodic excitation trajectory for identification",
                              description="Design a Fourier-series joint trajectory that minimises the condition "
                                          "number of the identification regressor within the [excite] limits, and "
                                          "write it as a joint_angle task 'excite'.",
                              epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    common(p)
    p.add_argument("--horizon", type=_positive_float("seconds"), default=10.0,
                   help="length of the run to log, s (default: 10)")
    p.add_argument("--period", type=_positive_float("seconds"), default=None,
                   help="period of the series, s; it must divide the horizon (default: horizon / 2)")
    p.add_argument("--harmonics", type=int, default=5, help="harmonics per joint (default: 5)")
    p.add_argument("--points", type=int, default=60,
                   help="instants per period in the regressor (constraints at 4x as many; default: 60)")
    p.add_argument("--starts", type=int, default=3, help="seeded IPOPT starts; the best is kept (default: 3)")
    p.add_argument("--seed", type=int, default=0, help="seed of the starts (default: 0)")
    p.add_argument("--slow-k", type=float, default=5.0, help="slow gain k of the task (default: 5)")
    p.add_argument("--slow-c1", type=float, default=-20.0, help="slow gain C1 of the task (default: -20)")
    p.add_argument("--fast-k", type=float, default=10.0,
                   help="fast gain k of the task (default: 10; the lowest control rate is in the header)")
    p.add_argument("--fast-c1", type=float, default=-100.0, help="fast gain C1 of the task (default: -100)")
    p.add_argument("--out", default="excite.toml", help="config to write (default: excite.toml)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    values_may_be_negative(p)
    p.set_defaults(func=run)
