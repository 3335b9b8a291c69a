"""``fjm-codegen compare-fast-laws``: the paper's fast law against the corrected one."""

from __future__ import annotations

from pathlib import Path

from fjm_codegen.cli.common import values_may_be_negative


def register(subparsers, common) -> None:
    from fjm_codegen.cli.common import add_loop_arguments

    p = subparsers.add_parser(
        "compare-fast-laws", help="compare the paper's fast law with the corrected one on the config's tasks",
        description="Simulate every task of the config (for the paper preset: angle, velocity and ellipse) "
                    "with both fast laws (continuous and 10 kHz), measure "
                    "the float32 per-step cost on the Cortex-M4F (if the ARM toolchain and QEMU are installed) "
                    "and the error under Monte-Carlo plant uncertainty; write fast_law_comparison.md into --out. "
                    "With --loop NAME every run (tracking and Monte-Carlo) goes through the config's "
                    "[loop.NAME] with the stateful controller built for it, at the loop's rate.")
    p.add_argument("--config", help="TOML config, any number of links and tasks (default: the paper preset)")
    p.add_argument("--out", required=True, help="output directory (created if needed)")
    p.add_argument("--monte-carlo", type=int, default=100, help="perturbed plants per task and law (default: 100)")
    p.add_argument("--uncertainty", type=float, action="append", default=None,
                   help="relative parameter half-width, repeatable (default: 0.001, 0.01 and 0.1)")
    p.add_argument("--horizon", type=float, default=10.0,
                   help="seconds per run (default: 10; the steady error is the max over the last half)")
    p.add_argument("--no-target", action="store_true",
                   help="skip the Cortex-M4F cost (it needs the ARM toolchain and QEMU, and takes a while)")
    add_loop_arguments(p)
    values_may_be_negative(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from fjm_codegen.cli.common import UsageError, closed_form_tasks, loop_and_plant
    from fjm_codegen.config import schema as config_mod
    from fjm_codegen.reports.fast_laws import build_fast_law_report

    cfg = closed_form_tasks(config_mod.load(args.config), "compare-fast-laws")
    loop, plant = loop_and_plant(args, cfg)
    if not 0 < args.horizon <= 1000:
        raise UsageError(f"--horizon: must be a positive number of seconds up to 1000, got {args.horizon:g}")
    if args.monte_carlo < 1:
        raise UsageError(f"--monte-carlo: must be at least 1, got {args.monte_carlo}")
    uncertainties = tuple(args.uncertainty or (0.001, 0.01, 0.1))
    for u in uncertainties:
        if not 0 < u < 1:
            raise UsageError(f"--uncertainty: must lie in (0, 1), got {u:g}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} exists and is not a directory")
    command = "fjm-codegen compare-fast-laws" + (f" --config {args.config}" if args.config else "")
    command += f" --out {args.out}"
    command += f" --loop {args.loop}" if loop is not None else ""
    command += f" --plant {args.plant}" if plant is not None else ""
    command += f" --horizon {args.horizon:g}" if args.horizon != 10.0 else ""
    command += " --no-target" if args.no_target else ""
    result = build_fast_law_report(cfg, out, args.monte_carlo, uncertainties, command=command, loop=loop, plant=plant,
                                   horizon=args.horizon, target=not args.no_target)
    print(f"wrote {result['path']}")
    return 0
