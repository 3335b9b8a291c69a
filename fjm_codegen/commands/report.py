"""``fjm-codegen report``: section 4 of the paper reproduced (Figs 3-10, metrics, claims)."""

from __future__ import annotations

from pathlib import Path


def register(subparsers, common) -> None:
    p = subparsers.add_parser(
        "report", help="reproduce section 4 of the paper: Figs 3-10, metrics table, claims checked",
        description="Simulate the angle, velocity and ellipse tasks with U-K and the PID baseline on the full "
                    "flexible plant and write report.md, metrics.csv and PNG figures into --out.")
    p.add_argument("--config", help="TOML config with tasks angle, velocity and ellipse (default: the paper preset)")
    p.add_argument("--out", required=True, help="output directory (created if needed)")
    p.add_argument("--fast-law", choices=("paper", "corrected"), default=None,
                   help="fast law of the U-K runs (default: each task's fast_law)")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..cli import UsageError, _load_config
    from ..report import build_report

    cfg = _load_config(args)
    missing = [t for t in ("angle", "velocity", "ellipse") if t not in cfg.tasks]
    if missing:
        raise UsageError(f"--config: the report needs tasks angle, velocity and ellipse (missing: {', '.join(missing)})")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} exists and is not a directory")
    command = f"fjm-codegen report --out {args.out}" + (f" --fast-law {args.fast_law}" if args.fast_law else "")
    result = build_report(cfg, out, command=command)
    held = sum(c.holds for c in result["claims"])
    print(f"wrote {out / 'report.md'}, {out / 'metrics.csv'} and figures; "
          f"{held} of {len(result['claims'])} claims of the paper hold here")
    return 0
