"""``fjm-codegen report``: closed-loop report of a config's tasks; for the paper preset, section 4 of the paper."""

from __future__ import annotations

from pathlib import Path

from fjm_codegen.cli.common import values_may_be_negative


def register(subparsers, common) -> None:
    from fjm_codegen.cli.common import add_loop_arguments

    p = subparsers.add_parser(
        "report", help="closed-loop report: U-K against PID per task; for the paper preset Figs 3-10 and its claims",
        description="Simulate every task of the config with U-K and the PID baseline on the full flexible plant "
                    "and write report.md, metrics.csv and PNG figures into --out. For the paper preset (its arm "
                    "and tasks, whatever the file is called) the report is section 4 of the paper: Figs 3-10, "
                    "the sampled-data rates and the paper's claims checked. With --loop NAME every run goes through "
                    "the config's [loop.NAME] (U-K: the stateful controller built for it, plus the stateless "
                    "one as a table row; PID: the same loop); the report then states the loop and checks "
                    "no claims of the paper, which are about the ideal loop.")
    p.add_argument("--config", help="TOML config, any number of links and tasks (default: the paper preset)")
    p.add_argument("--out", required=True, help="output directory (created if needed)")
    p.add_argument("--fast-law", choices=("paper", "corrected"), default=None,
                   help="fast law of the U-K runs (default: each task's fast_law)")
    p.add_argument("--horizon", type=float, default=10.0,
                   help="seconds per run (default: 10, what the paper's claims are about; another horizon checks "
                        "no claims)")
    add_loop_arguments(p)
    values_may_be_negative(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from fjm_codegen.cli.common import (
        UsageError,
        _load_config,
        closed_form_tasks,
        loop_and_plant,
    )
    from fjm_codegen.reports.report import build_report

    cfg = closed_form_tasks(_load_config(args), "report")
    loop, plant = loop_and_plant(args, cfg)
    if not (args.horizon > 0 and args.horizon <= 1000):
        raise UsageError(f"--horizon: must be a positive number of seconds up to 1000, got {args.horizon:g}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} exists and is not a directory")
    command = "fjm-codegen report" + (f" --config {args.config}" if args.config else "") + f" --out {args.out}"
    command += f" --fast-law {args.fast_law}" if args.fast_law else ""
    command += f" --loop {args.loop}" if loop is not None else ""
    command += f" --plant {args.plant}" if plant is not None else ""
    command += f" --horizon {args.horizon:g}" if args.horizon != 10.0 else ""
    result = build_report(cfg, out, horizon=args.horizon, command=command, loop=loop, plant=plant)
    through = f" through the loop {loop.name} ({loop.describe()})" if loop is not None else ""
    if result["paper"] and (loop is not None or plant is not None or args.horizon != 10.0):
        print(f"wrote {out / 'report.md'}, {out / 'metrics.csv'} and figures{through}; the paper's claims are "
              f"about the ideal loop, the paper's arm and 10 s runs, so none are checked")
    elif result["paper"]:
        held = sum(c.holds for c in result["claims"])
        print(f"wrote {out / 'report.md'}, {out / 'metrics.csv'} and figures; "
              f"{held} of {len(result['claims'])} claims of the paper hold here")
    else:
        print(f"wrote {out / 'report.md'}, {out / 'metrics.csv'} and {len(result['figures'])} figures for "
              f"{len(cfg.tasks)} task(s){through}; not the paper preset, so no claims of the paper are checked")
    return 0
