"""Per-step cost and footprint of every controller on a Cortex-M target (M4F or M7) and on the host.

For each task of the config and each arithmetic (float, double):

- target instructions per control step: QEMU mps2-an386 with ``-icount shift=0``
  and SysTick (exact, repeatable; mean and max over the states);
- footprint: ``.text``/``.data``/``.bss`` of the controller object, the text of
  an image holding only the controller and the library code it pulls in, and
  the worst-case stack (static call-graph bound / measured on the target);
- host: instructions per step from valgrind callgrind, and ns per step (median
  of repeated passes; noisy on a shared machine, compare ratios).

For each loop model of the config with delay or estimated rates (the paper's
``fci`` at 1 kHz and ``mcu`` at 10 kHz), the stateful controller ``generate
--loop NAME`` emits is measured the same way, per call of ``fjm_<stem>_step``
(estimator prediction, correction, delay predictor, law), over a sequence of
measurements recorded in a closed-loop run with a dropout
(:func:`fjm_codegen.target.checks.check_steps_on_target`, ``--steps`` samples). The
goal for the float ellipse controller is at most 4,500 instructions per step
(:data:`STEP_GOAL`), with disturbance estimation and the online fits included.

For scale, the ellipse law is also measured as CasADi's own code generator
prints it (same law, same states, same firmware): in double; in float with
CasADi's double literals and double math left in; and in float after a textual
rewrite of its literals and math calls to float.

Run from the repository root::

    python3 benchmarks/target_cost.py                          # print the table
    python3 benchmarks/target_cost.py --update-doc docs/target.md
    python3 benchmarks/target_cost.py --cpu cortex-m7 --update-doc docs/target.md

``--cpu`` picks the core (``fjm_codegen.target.CPUS``; default the Cortex-M4F
on mps2-an386; ``cortex-m7`` is the double-precision Cortex-M7 on
mps2-an500). For a core other than the M4F the table has one more column:
how many states gave torques bit for bit those of the host's build (float:
as built; double: both linked with the firmware's shared sine and cosine, see
:func:`fjm_codegen.target.checks.shared_libm_runs`), and its block in the
document is ``<!-- target-cost-<cpu>:begin -->`` ... ``end -->``.

``--update-doc`` replaces the block between ``<!-- target-cost:begin -->`` and
``<!-- target-cost:end -->`` in that file with the table. The state sample is
:func:`fjm_codegen.target.checks.make_cases` (seeded); only the ns columns vary
between runs.

``--csv PATH`` also writes one row per controller with the columns ``task``,
``real``, ``target_instructions_mean``, ``target_instructions_max`` (per control
step on the M4F), ``passed`` (on-target check, 1/0), ``text``, ``data``, ``bss``
(bytes of the controller object), ``linked_text``, ``linked_data``,
``linked_bss`` (bytes of the image with only the controller and its library
code), ``stack_static``, ``stack_measured`` (bytes), ``host_instructions``
(callgrind, per step) and ``host_ns`` (median ns per step).
"""

from __future__ import annotations

import argparse
import csv
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import casadi as ca
from tqdm import tqdm

from fjm_codegen.config import schema as config_mod
from fjm_codegen import target
from fjm_codegen.codegen.emit import controller_stem, pinv_for
from fjm_codegen.law.uk import build_law
from fjm_codegen.model.planar import derive

BEGIN, END = "<!-- target-cost:begin -->", "<!-- target-cost:end -->"
#: M4F instructions allowed per stateful float step of the ellipse controller
STEP_GOAL = 4500
_MATH = r"\b(sin|cos|tan|sqrt|fabs|fmin|fmax|exp|log|pow|atan2|asin|acos|atan)\("


def casadi_controller(law, directory: Path, real: str, truly_float: bool, cpu=target.CORTEX_M4F) -> Path:
    """CasADi's C for ``law`` plus an adapter to the fjm API, cross-compiled; returns the object."""
    f = law.function()
    name = law.task.name
    directory.mkdir(parents=True, exist_ok=True)
    gen = ca.CodeGenerator(f"casadi_{name}.c", {"casadi_real": real})
    gen.add(f)
    gen.generate(str(directory) + "/")
    src = directory / f"casadi_{name}.c"
    if truly_float:
        text = src.read_text()
        text = re.sub(r"(?<![\w.])(\d+\.\d*(?:e[-+]?\d+)?)(?![\w.])", r"\1f", text)
        text = re.sub(_MATH, r"\1f(", text)
        src.write_text(text)
    n, nx = law.model.n, 4 * law.model.n
    adapter = directory / f"casadi_{name}_adapter.c"
    stem = controller_stem(name, real)  # the float build's names end in _f
    adapter.write_text(f"""#include "fjm_{stem}.h"
#define casadi_real {real}
#define casadi_int long long int
int fjm_{name}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);
int fjm_{stem}_control({real} t, const {real} x[], {real} u[])
{{
    static casadi_int iw[{max(f.sz_iw(), 1)}];
    static casadi_real w[{max(f.sz_w(), 1)}];
    {real} u_raw[{n}];
    const casadi_real *arg[{max(f.sz_arg(), 2)}];
    casadi_real *res[{max(f.sz_res(), 2)}];
    arg[0] = &t;
    arg[1] = x;
    res[0] = u;
    res[1] = u_raw;
    (void)sizeof(x[{nx - 1}]);
    return fjm_{name}(arg, res, iw, w, 0);
}}
""")
    objects = []
    for c in (src, adapter):
        obj = c.with_suffix(".o")
        subprocess.run([target.ARM_CC, *cpu.flags, "-Os", "-std=c99", f"-I{directory / name}", "-c",
                        str(c), "-o", str(obj)], check=True, capture_output=True)
        objects.append(obj)
    return objects


def short_name(cpu) -> str:
    """``M4F``, ``M7``: how the table's columns name the core."""
    return cpu.label.replace("Cortex-", "")


def host_identical(emitted, cases, cpu, run) -> int:
    """States whose torques on the target equal the host build's bit for bit (double: shared sin/cos)."""
    from fjm_codegen.codegen.harness import compile_emitted

    if emitted.real == "double":
        run, u_host = target.checks.shared_libm_runs(emitted, cases, cpu)
    else:
        _, u_host = compile_emitted(emitted).batch(cases.t, cases.x, r=cases.r, p=cases.p)
    return int((run.u == u_host).all(axis=1).sum())


def measure(cfg, tasks, states, reps, baseline, progress=True, cpu=target.CORTEX_M4F):
    rows, base_rows = [], []
    jobs = [(task, real) for task in tasks for real in ("float", "double")]
    model = derive(cfg.arm)
    with tempfile.TemporaryDirectory(prefix="fjm-cost-") as tmp:
        for task, real in tqdm(jobs, desc="controllers", disable=not progress):
            emitted = target.emit_task(cfg, task, real)
            cases = target.make_cases(cfg, task, real, states)
            run = target.run_on_target(emitted, cases, reps=reps, cpu=cpu)
            fp = target.footprint(emitted, cpu=cpu)
            host = target.host_cost(emitted, cases)
            same = None if cpu is target.CORTEX_M4F else host_identical(emitted, cases, cpu, run)
            rows.append(dict(task=task, real=real, mean=run.instructions.mean(), max=run.instructions.max(),
                             passed=run.passed, fp=fp, stack_measured=int(run.stack_measured.max()), host=host,
                             same=same, count=len(cases.t)))
        if baseline and "ellipse" in tasks:
            for real, truly, label in (("double", False, "CasADi codegen, double"),
                                       ("float", False, "CasADi codegen, casadi_real=float"),
                                       ("float", True, "CasADi codegen, float literals and math")):
                law = build_law(model, cfg.task("ellipse"), pinv_for(cfg.pinv, real))
                emitted = target.emit_task(cfg, "ellipse", real)
                cases = target.make_cases(cfg, "ellipse", real, states)
                work = Path(tmp) / f"casadi_{real}_{truly}"
                target.write_sources(emitted, work)
                objects = casadi_controller(law, work, real, truly, cpu)
                run = target.run_on_target(emitted, cases, reps=reps, objects=objects, cpu=cpu)
                base_rows.append(dict(label=label, mean=run.instructions.mean(), max=run.instructions.max(),
                                      passed=run.passed))
    return rows, base_rows


def measure_loops(cfg, tasks, steps, reps, progress=True, cpu=target.CORTEX_M4F):
    loops = [name for name, lm in cfg.loops.items() if not lm.ideal]
    jobs = [(loop, task, real) for loop in loops for task in tasks for real in ("float", "double")]
    rows = []
    for loop, task, real in tqdm(jobs, desc="stateful controllers", disable=not progress):
        check = target.check_steps_on_target(cfg, task, real, loop, count=steps, reps=reps, cpu=cpu)
        rows.append(dict(loop=loop, task=task, real=real, check=check))
    return rows


def loop_table(rows, cpu=target.CORTEX_M4F) -> str:
    out = ["Stateful controllers (`generate --loop NAME`), per call of `fjm_<stem>_step`:", "",
           f"| controller | loop | real | {short_name(cpu)} instructions/step, mean | max | on-target check "
           "| .text | .data | .bss "
           "| linked .text | stack, static / measured (B) |",
           "| --- | --- | --- | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        c = r["check"]
        fp = c.footprint
        out.append(f"| {r['task']} | {r['loop']} | {r['real']} | {c.run.instructions.mean():.0f} | "
                   f"{c.run.instructions.max():.0f} | {'PASS' if c.passed else 'FAIL'} | {fp.text} | {fp.data} | "
                   f"{fp.bss} | {fp.linked_text} | {fp.stack} / {int(c.run.stack_measured.max())} |")
    goal = [r for r in rows if (r["task"], r["real"]) == ("ellipse", "float")]
    for r in goal:
        mean = r["check"].run.instructions.mean()
        peak = r["check"].run.instructions.max()
        out += ["", f"Goal, float ellipse for `{r['loop']}`: at most {STEP_GOAL:,} instructions per step; measured "
                    f"{mean:.0f} (max {peak:.0f}): {'met' if peak <= STEP_GOAL else 'NOT met'}."]
    return "\n".join(out)


def table(rows, base_rows, cpu=target.CORTEX_M4F) -> str:
    same = cpu is not target.CORTEX_M4F
    out = [f"| controller | real | {short_name(cpu)} instructions/step, mean | max | on-target check | .text | "
           ".data | .bss | linked .text | stack, static / measured (B) | host instructions/step | host ns/step |"
           + (" bit for bit with the host |" if same else ""),
           "| --- | --- | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"
           + (" ---: |" if same else "")]
    for r in rows:
        fp = r["fp"]
        out.append(f"| {r['task']} | {r['real']} | {r['mean']:.0f} | {r['max']:.0f} | "
                   f"{'PASS' if r['passed'] else 'FAIL'} | {fp.text} | {fp.data} | {fp.bss} | {fp.linked_text} | "
                   f"{fp.stack} / {r['stack_measured']} | {r['host'].instructions:.0f} | {r['host'].ns:.0f} |"
                   + (f" {r['same']}/{r['count']} |" if same else ""))
    if base_rows:
        out += ["", "Same ellipse law, same states and firmware, as CasADi's code generator prints it:", "",
                f"| implementation | {short_name(cpu)} instructions/step, mean | max | on-target check |",
                "| --- | ---: | ---: | --- |"]
        for b in base_rows:
            out.append(f"| {b['label']} | {b['mean']:.0f} | {b['max']:.0f} | {'PASS' if b['passed'] else 'FAIL'} |")
    return "\n".join(out)


def write_csv(rows, path: Path) -> None:
    with path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(["task", "real", "target_instructions_mean", "target_instructions_max", "passed", "text",
                         "data", "bss", "linked_text", "linked_data", "linked_bss", "stack_static",
                         "stack_measured", "host_instructions", "host_ns"])
        for r in rows:
            fp = r["fp"]
            writer.writerow([r["task"], r["real"], f"{r['mean']:.1f}", f"{r['max']:.1f}", int(r["passed"]), fp.text,
                             fp.data, fp.bss, fp.linked_text, fp.linked_data, fp.linked_bss, fp.stack,
                             r["stack_measured"], f"{r['host'].instructions:.1f}", f"{r['host'].ns:.1f}"])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", help="TOML config (default: the paper preset)")
    parser.add_argument("--states", type=int, default=64, help="states per controller (default: 64)")
    parser.add_argument("--reps", type=int, default=16, help="timed calls per state (default: 16)")
    parser.add_argument("--steps", type=int, default=48,
                        help="samples of the measured sequence per stateful controller (default: 48)")
    parser.add_argument("--no-loops", action="store_true", help="skip the stateful controllers")
    parser.add_argument("--no-baseline", action="store_true", help="skip the CasADi code-generator rows")
    parser.add_argument("--update-doc", help="markdown file whose target-cost block is replaced by the table")
    parser.add_argument("--csv", help="also write the per-controller figures as CSV (columns: see above)")
    parser.add_argument("--cpu", choices=tuple(target.CPUS), default=target.CORTEX_M4F.name,
                        help="the core (default: cortex-m4, the Cortex-M4F)")
    args = parser.parse_args(argv)
    missing = target.missing_tools()
    if missing:
        print(f"target_cost: {', '.join(missing)} not found", file=sys.stderr)
        return 2
    cfg = config_mod.load(args.config)
    cpu = target.cpu_named(args.cpu)
    rows, base_rows = measure(cfg, list(cfg.tasks), args.states, args.reps, not args.no_baseline, cpu=cpu)
    text = table(rows, base_rows, cpu)
    if not args.no_loops:
        text += "\n\n" + loop_table(measure_loops(cfg, list(cfg.tasks), args.steps, args.reps, cpu=cpu), cpu)
    print(text)
    if args.csv:
        write_csv(rows, Path(args.csv))
        print(f"wrote {args.csv}")
    if args.update_doc:
        begin, end = BEGIN, END
        if cpu is not target.CORTEX_M4F:
            begin, end = (m.replace("target-cost", f"target-cost-{cpu.name}") for m in (BEGIN, END))
        path = Path(args.update_doc)
        doc = path.read_text(encoding="utf-8")
        if begin not in doc or end not in doc:
            print(f"target_cost: {path} has no {begin} ... {end} block", file=sys.stderr)
            return 2
        head, rest = doc.split(begin, 1)
        path.write_text(f"{head}{begin}\n{text}\n{end}{rest.split(end, 1)[1]}", encoding="utf-8")
        print(f"updated {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
