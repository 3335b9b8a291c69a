"""``fjm-codegen identify``: estimate the arm from a logged run and write it as a config."""

from __future__ import annotations

import argparse
from pathlib import Path

from fjm_codegen.cli.common import values_may_be_negative

EPILOG = """\
log (--log): CSV with a header and the columns t (s, increasing, uniformly
sampled), q_link_i and q_motor_i (rad), u_i (N m, the torque applied from that
sample on) for i = 1..n; other columns are ignored. fjm-codegen simulate --out
writes such a file; through --loop its meas_q_link_i / meas_q_motor_i are the
measured angles (quantised, noisy), which --measured takes instead. Errors
name a place in the log by its line number (the header is line 1).

method: zero-phase Butterworth low-pass (filtfilt, order 4, --cutoff Hz) of
angles and torques, central differences for rates and accelerations; the
motor and link equations as a regressor linear in the base parameters (CasADi
AD of the symbolic model); generalised least squares (the equations of a
sample whitened by their residual covariance) with standard errors. A
periodic log (the excite task) is first averaged over its settled periods
(--period). A parameter with a relative standard error above --max-rel-error
(default 1 %) is reported as not determined and keeps its nominal value; if a
link combination, a motor inertia or a stiffness is not determined, identify
says whether the angle noise (estimated from the log) or the excitation is at
fault, and exits 2. --refine then fits the full
flexible plant's simulated angles to the logged ones over 20 windows of 50
samples (IPOPT with a Gauss-Newton Hessian). Printed: each parameter with
nominal value, estimate, standard error and status, and the residual RMS of
each equation.

written (--out): the nominal config with the identified [arm]. The link
masses cannot be identified: they keep their nominal values, and centres of
mass and inertias are chosen to reproduce the identified combinations (the
identified D(q) and G(q)). Regenerate the controllers with
fjm-codegen generate --config identified.toml.
"""


def run(args) -> int:
    import tomllib

    from fjm_codegen.cli.common import UsageError, _load_config, output_file
    from fjm_codegen.config.schema import ConfigError, from_dict, preset_path
    from fjm_codegen.config.write import update_text, write_text
    from fjm_codegen.ident.identify import (
        IdentifyError,
        header_lines,
        identified_updates,
        identify,
        read_log,
    )
    from fjm_codegen.ident.refine import refine

    out = output_file(args.out, "--out")
    cfg = _load_config(args)
    if cfg.arm.spatial:
        raise UsageError("--config: identification fits a planar arm's link masses, centres and inertias; "
                         "a URDF arm's inertial data come from its URDF")
    source = Path(args.config) if args.config else preset_path("paper")
    try:
        log = read_log(args.log, cfg.arm.n, rate=args.rate, measured=args.measured)
        result = identify(cfg, log, cutoff=args.cutoff, max_rel_error=args.max_rel_error, period=args.period)
        if args.refine:
            result = refine(cfg, log, result)
    except IdentifyError as exc:
        raise UsageError(str(exc)) from None
    # the source config with the identified values in place: its comments and layout are kept
    text = update_text(source.read_text(encoding="utf-8"), identified_updates(result), header_lines(result)[:-1])
    try:
        from_dict(tomllib.loads(text), source=str(out))
    except ConfigError as exc:
        raise UsageError(f"--out: the identified arm is not a valid config ({exc})") from None
    print(result.table())
    write_text(out, text)
    print(f"{out}: config with the identified arm; regenerate the C with: fjm-codegen generate --config {out}")
    return 0


def register(subparsers, common) -> None:
    from fjm_codegen.cli.simulate import _positive_float

    p = subparsers.add_parser("identify", help="identify the arm (link combinations, J, K, friction) from a log",
                              description="Estimate the arm's identifiable link parameters, motor inertias, joint "
                                          "stiffnesses and friction from a logged run, and write a config.",
                              epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    common(p)
    p.add_argument("--log", required=True, help="CSV log (columns above)")
    p.add_argument("--measured", action="store_true",
                   help="take the angles from the columns meas_q_link_i, meas_q_motor_i (the measured angles "
                        "that simulate --loop writes) instead of q_link_i, q_motor_i")
    p.add_argument("--rate", type=_positive_float("Hz"), default=None,
                   help="sample rate of the log, Hz, checked against its t (default: from t)")
    p.add_argument("--cutoff", type=_positive_float("Hz"), default=None,
                   help="low-pass cutoff, Hz (default: 20, at most a fifth of the sample rate)")
    p.add_argument("--max-rel-error", type=float, default=0.01,
                   help="relative standard error above which a parameter is not determined (default: 0.01)")
    p.add_argument("--period", type=float, default=None,
                   help="period of the excitation, s: the settled periods at the end of the log are averaged "
                        "before the fit (default: found in the log; 0: no averaging)")
    p.add_argument("--refine", action="store_true",
                   help="refine the least-squares estimates by output error over the full flexible plant (IPOPT, "
                        "Gauss-Newton; 20 windows of 50 samples)")
    p.add_argument("--out", default="identified.toml", help="config to write (default: identified.toml)")
    p.add_argument("--quiet", action="store_true", help="accepted for symmetry with the other commands (no progress bar)")
    values_may_be_negative(p)
    p.set_defaults(func=run)
