"""Closed-loop report: U-K against the PID baseline on the full flexible plant.

For the paper's preset (:func:`is_paper_preset`: the config's arm and tasks
are those of the built-in ``paper`` preset) this is section 4 of the paper
reproduced: Figs 3-10, a metrics table, the sampled-data rates and the paper's
claims checked. For any other config (1 to 4 links, tasks of any kind) it is a
generic report of the tasks the config has: per task the error norm, the link
angles (rates for a ``joint_velocity`` task), the torques, the end-effector
path for an ``end_effector`` task, and the metrics table; no claims.

Every run starts from the paper's initial state (zero) on the full flexible
plant. The main runs are continuous (controller inside the right-hand side,
LSODA at rtol 1e-8, atol 1e-10), like the paper's MATLAB simulation; the
effect of a sampled-data implementation is shown separately for a few rates.

With a loop model (``loop``, ``--loop NAME``: a ``[loop.NAME]`` of the config)
every run goes through it instead: the U-K runs use the stateful controller
built for that loop (``generate --loop NAME``), the PIDs the same loop, and the
row ``U-K, stateless, through the loop`` runs the stateless controller through
it, to show what the estimator does. The report states the loop; the rate
section is left out (the loop sets the rate) and the paper's claims, which are
about the ideal loop, are not checked. ``plant`` (``--plant FILE``) simulates
another arm under the controller designed for the config's; the claims are
then not checked either.

Metrics (all from the task error ``e(t)`` of :class:`~fjm_codegen.sim.simulate.SimulationResult`):

- settling time: the first time after which ``||e||`` stays within 2 % of
  ``||e(0)||`` until the end of the run, provided that it then stays there
  for at least 10 % of the run (``SETTLE_HOLD``: 1 s of a 10 s run);
  ``None`` (not settled) otherwise, and for a diverged run. A run that only
  enters the band in its last moments has not shown that it settled;
- overshoot: for each error component that starts non-zero, how far it swings
  past zero to the other side, in % of ``||e(0)||``; the largest is reported;
- error at 2 s: ``||e(2 s)||``;
- steady error: the largest and the RMS ``||e||`` over the last 5 s of a 10 s run;
- peak torque: ``max |u_i|``;
- time saturated: total time during which some ``|u_i|`` is at the torque limit;
- torque settling time: the first time after which every ``|u_i'|`` stays
  below 0.2 torque limits per second (200 N m/s for the paper's arm; the
  torques that follow the paper's references change at most about 100 N m/s)
  and no ``|u_i|`` is at the limit, i.e. when the torque has stopped
  oscillating (the claim of Figs 9-10); under the same rule as the settling
  time: it must then hold for at least 10 % of the run, else ``None``. A
  torque that rides the limit to the end has not settled, even where it is
  held at the limit (zero rate) for the last samples.

``metrics.csv`` has one row per run: ``task``, ``controller`` (the labels of
the tables), ``rate_hz`` (``continuous``, the sampled-data rate in Hz, or the
loop model's rate for a report through a loop), then
the fields of :class:`Metrics` in order, in SI units and the units of the task
error (rad, rad/s, m, or those of ``c`` for a ``raw`` task); empty where a
metric is undefined (``n/a`` in the tables). The ``verdict`` column is the
run's verdict (``ok``, ``saturated``, ``lost``, ``diverged``;
:mod:`fjm_codegen.sim.verdict`).
"""

from __future__ import annotations

from pathlib import Path

from fjm_codegen.config.schema import Arm, Config, LoopModel
from fjm_codegen.reports.figures import figures, generic_figures
from fjm_codegen.reports.markdown import (
    _metrics_csv,
    claims,
    generic_markdown,
    markdown,
)
from fjm_codegen.reports.runs import (
    RATES,
    is_paper_preset,
    metrics,
    run_all,
    run_corrected,
)

# ---------------------------------------------------------------- runs


# ---------------------------------------------------------------- figures


# ---------------------------------------------------------------- claims


# ---------------------------------------------------------------- markdown


def build_report(config: Config, out: Path, horizon: float = 10.0, rates=RATES, progress: bool = True,
                 command: str = "fjm-codegen report --out docs/report", loop: LoopModel | str | None = None,
                 plant: Arm | None = None) -> dict:
    """Run every simulation and write ``report.md``, ``metrics.csv`` and the PNG figures into ``out``.

    The paper preset (:func:`is_paper_preset`) gets section 4 of the paper with
    its claims; any other config the generic report of its own tasks
    (``claims`` is then empty). With a ``loop`` (a :class:`LoopModel` or the
    name of one of the config's) every run goes through it; with a ``plant``
    that arm is simulated; either way the paper's claims are not checked.
    Returns ``{"runs", "metrics", "claims", "paper", "figures", "loop"}``.
    """
    out = Path(out)
    if isinstance(loop, str):
        loop = config.loop(loop)
    paper = is_paper_preset(config)
    runs = dict(run_all(config, horizon, rates, progress, loop=loop, plant=plant))
    if paper:  # comparison rows only; the figures show the paper's law
        runs.update(run_corrected(config, horizon, loop=loop, plant=plant))
    table = {key: metrics(r) for key, r in runs.items()}
    claim_list = claims(runs, table) if paper and loop is None and plant is None and horizon == 10.0 else []
    out.mkdir(parents=True, exist_ok=True)
    if paper:
        paths = figures(runs, config, out, rates, loop=loop)
        text = markdown(runs, table, claim_list, config, rates, command, loop=loop, plant=plant)
    else:
        paths = generic_figures(runs, config, out, loop=loop)
        text = generic_markdown(table, config, command, horizon, loop=loop, plant=plant)
    (out / "report.md").write_text(text, encoding="utf-8")
    _metrics_csv(table, out / "metrics.csv", None if loop is None else loop.rate)
    return {"runs": runs, "metrics": table, "claims": claim_list, "paper": paper, "figures": paths, "loop": loop}


# ---------------------------------------------------------------- any other config

