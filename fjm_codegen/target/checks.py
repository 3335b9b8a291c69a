"""Checks of a generated controller on the target: bit-exactness against the host build and the reference."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fjm_codegen.codegen.emit import EmittedController
from fjm_codegen.config.schema import Config
from fjm_codegen.target.cases import (
    DOUBLE_HOST_TOLERANCE,
    MIN_UNCLIPPED_FRACTION,
    Cases,
    make_cases,
    unclipped_needed,
)
from fjm_codegen.target.firmware import TargetRun, run_on_target
from fjm_codegen.target.toolchain import QEMU_TIMEOUT, CORTEX_M4F, Cpu, TargetError, cpu_named, emit_task


@dataclass
class TargetCheck:
    """One controller run on the target and compared with the reference and the host build.

    ``max_error`` is ``max |u_target - u_ref| / scale`` (scale as in
    :mod:`fjm_codegen.check.verify`); ``budget_used`` the largest ratio of the error to
    the per-torque tolerance (float: :func:`float_budget`). ``host_error`` is the
    largest difference to the same controller compiled for the host, relative
    to the scale: float builds must agree bit for bit (same IEEE single
    operations, no contraction under ``-std=c99``, the same sine and cosine
    code), double builds to :data:`DOUBLE_HOST_TOLERANCE` (libm's ``sin``/``cos``
    differ in the last bit).
    """

    cases: Cases
    run: TargetRun
    max_error: float
    budget_used: float
    host_error: float
    host_identical: int
    exact: TargetRun | None = None
    exact_identical: int = 0

    @property
    def status_ok(self) -> bool:
        """Every case returned the status it must (``FJM_OK``, or the error code of an error case)."""
        return len(self.run.status) == len(self.cases.status) and np.array_equal(self.run.status, self.cases.status)

    @property
    def instructions(self) -> np.ndarray:
        """Instructions per call at the sampled states (the error cases, which return early, left out)."""
        return self.run.instructions[self.cases.valid]

    @property
    def unclipped(self) -> int:
        """Sampled states compared with every torque below the limit."""
        return int(np.sum(self.cases.unclipped))

    @property
    def enough_unclipped(self) -> bool:
        """At least :data:`MIN_UNCLIPPED_FRACTION` of the sampled states compared unclipped."""
        return self.unclipped >= unclipped_needed(int(np.sum(self.cases.valid)), MIN_UNCLIPPED_FRACTION)

    @property
    def passed(self) -> bool:
        host_ok = (self.host_identical == len(self.cases.t) if self.cases.real == "float"
                   else self.host_error <= DOUBLE_HOST_TOLERANCE)
        exact_ok = self.exact is None or (self.exact.passed and self.exact_identical == len(self.cases.t))
        return (self.run.passed and self.status_ok and self.budget_used <= 1.0 and host_ok
                and self.enough_unclipped and exact_ok)

    def unclipped_text(self) -> str:
        valid = int(np.sum(self.cases.valid))
        text = f"unclipped={self.unclipped}/{valid}"
        if not self.enough_unclipped:
            text += (f" (TOO FEW: at least {unclipped_needed(valid, MIN_UNCLIPPED_FRACTION)} must be compared "
                     f"below the torque limit)")
        return text

    def summary(self) -> str:
        r, c = self.run, self.cases
        n_err = int(np.sum(~c.valid))
        errors = (f" error_cases={n_err} ({'statuses ok' if self.status_ok else 'WRONG STATUS'})"
                  if n_err else "")
        runtime = f" r[{c.r.shape[1]}] p[{c.p.shape[1]}]" if c.r.shape[1] or c.p.shape[1] else ""
        insn = self.instructions
        cpu = "" if r.cpu == CORTEX_M4F.name else f"cpu={r.cpu} "
        return (f"{'PASS' if self.passed else 'FAIL'} {r.task:<10} {r.real:<6} {cpu}states={int(np.sum(c.valid))}"
                f"{runtime}{errors} {self.unclipped_text()} max_rel_err={self.max_error:.2e} "
                f"budget_used={self.budget_used:.2f} "
                f"host_diff={self.host_error:.1e} (identical {self.host_identical}/{len(r.u)}) "
                f"instructions mean={insn.mean():.0f} max={insn.max():.0f} "
                f"stack={r.stack_measured.max()} B" + self.exact_text())

    def exact_text(self) -> str:
        """The bit-for-bit comparison with a shared sine and cosine (empty without one)."""
        if self.exact is None:
            return ""
        return (f" bit_for_bit(shared sin/cos)={self.exact_identical}/{len(self.cases.t)}"
                f"{'' if self.exact.passed else ' (FAIL against the reference)'}")


def check_on_target(config: Config, task: str, real: str, count: int = 48, reps: int = 8, seed: int = 0,
                    directory: Path | None = None, timeout: float = QEMU_TIMEOUT,
                    emitted: EmittedController | None = None, cpu: str | Cpu | None = None) -> TargetCheck:
    """Emit ``task`` in ``real``, run it under QEMU at ``count`` states and compare (see :class:`TargetCheck`).

    ``emitted``, if given, is checked instead of a fresh emission (for
    instance files read by :func:`load_emitted`); its arithmetic must be ``real``.
    ``cpu`` is the core (:data:`~fjm_codegen.target.toolchain.CPUS`; default the Cortex-M4F).
    """
    from fjm_codegen.codegen.harness import compile_emitted

    if emitted is None:
        emitted = emit_task(config, task, real)
    elif emitted.real != real:
        raise ValueError(f"the controller is a {emitted.real} build, not {real}")
    cases = make_cases(config, task, real, count, seed)
    cpu = cpu_named(cpu)
    run = run_on_target(emitted, cases, reps=reps, directory=directory, timeout=timeout, cpu=cpu)
    if len(run.u) != len(cases.t):
        raise TargetError(f"expected {len(cases.t)} cases, the target printed {len(run.u)}")
    _, u_host = compile_emitted(emitted).batch(cases.t, cases.x, r=cases.r, p=cases.p)
    extra = {}
    if cpu.double_fpu and emitted.real == "double":
        exact, u_exact_host = shared_libm_runs(emitted, cases, cpu, timeout=timeout,
                                               directory=None if directory is None else Path(directory) / "libm")
        extra = dict(exact=exact, exact_identical=int(np.sum(np.all(exact.u == u_exact_host, axis=1))))
    return TargetCheck(cases=cases, run=run, **_errors(cases, run.u, u_host), **extra)


def shared_libm_runs(emitted: EmittedController, cases: Cases, cpu: str | Cpu | None = None,
                     timeout: float = QEMU_TIMEOUT, directory: Path | None = None) -> tuple[TargetRun, np.ndarray]:
    """The double controller on the target and on the host, both with the sine and cosine of the firmware's own.

    The target's object is the controller compiled as for any run
    (:func:`~fjm_codegen.target.toolchain.compile_object`), linked with
    ``templates/firmware_libm.c.j2`` ahead of newlib's libm; the host's build is
    the usual ``cc -O2`` one (:func:`~fjm_codegen.codegen.harness.compile_emitted`)
    with the same file compiled in. Returns the target's run (one timed call
    per state) and the host's torques at the same states.
    """
    import tempfile

    from fjm_codegen.codegen.emit import template_environment
    from fjm_codegen.codegen.harness import STRICT_CFLAGS, compile_emitted
    from fjm_codegen.target.toolchain import ARM_CC, _run, compile_object

    cpu = cpu_named(cpu)
    with tempfile.TemporaryDirectory(prefix="fjm-libm-") as tmp:
        work = Path(directory or tmp)
        work.mkdir(parents=True, exist_ok=True)
        libm = work / "firmware_libm.c"
        libm.write_text(template_environment().get_template("firmware_libm.c.j2").render())
        obj = compile_object(emitted, work, cpu)[0]
        libm_obj = work / "firmware_libm.o"
        _run([ARM_CC, *cpu.cflags, *STRICT_CFLAGS, "-c", libm, "-o", libm_obj])
        run = run_on_target(emitted, cases, reps=1, directory=work / "firmware", timeout=timeout,
                            objects=[obj, libm_obj], cpu=cpu)
        _, u_host = compile_emitted(emitted, cflags=("-O2", str(libm))).batch(cases.t, cases.x, r=cases.r,
                                                                               p=cases.p)
    if len(run.u) != len(cases.t):
        raise TargetError(f"expected {len(cases.t)} cases, the target printed {len(run.u)}")
    return run, u_host


def _errors(cases: Cases, u: np.ndarray, u_host: np.ndarray) -> dict:
    """``max_error``, ``budget_used``, ``host_error`` and ``host_identical`` of torques ``u``.

    The error cases must give exactly zero torque: any other value uses an
    infinite budget.
    """
    err = np.abs(u - cases.u_ref)
    ok = cases.valid
    used = (err[ok] / cases.tol[ok]).max() if ok.any() else 0.0
    if np.any(err[~ok] != 0):
        used = np.inf
    return dict(max_error=float((err.max(axis=1) / cases.scale).max()), budget_used=float(used),
                host_error=float((np.abs(u - u_host).max(axis=1) / cases.scale).max()),
                host_identical=int(np.sum(np.all(u == u_host, axis=1))))


#: Goal for a float controller that takes r and p: instructions per step at most this many times the
#: baked ellipse's (the paper preset, float).
RUNTIME_COST_GOAL = 1.15


def baked_baseline(count: int = 48, reps: int = 8, seed: int = 0, timeout: float = QEMU_TIMEOUT,
                   cpu: str | Cpu | None = None) -> TargetCheck:
    """The paper preset's ``ellipse`` task (its reference and gains baked in), float, checked on ``cpu``.

    The baseline against which :data:`RUNTIME_COST_GOAL` is measured.
    """
    from fjm_codegen.config.schema import load

    return check_on_target(load(), "ellipse", "float", count=count, reps=reps, seed=seed, timeout=timeout, cpu=cpu)


def check_float_on_host(config: Config, task: str, controller, count: int = 200,
                        seed: int = 0) -> tuple[float, float, Cases]:
    """Compare a float controller compiled for the host with the reference under :func:`float_budget`.

    ``controller`` is a :class:`fjm_codegen.codegen.harness.CompiledController` of a
    float build. The host build computes what the target computes bit for bit
    (see :class:`TargetCheck`), so this checks more states quickly. Returns
    ``(max relative error, budget used, cases)``; the budget holds when the
    second value is at most 1 and every status is ``FJM_OK``.
    """
    cases = make_cases(config, task, "float", count, seed)
    status, u = controller.batch(cases.t, cases.x, r=cases.r, p=cases.p)
    e = _errors(cases, u, u)
    used = e["budget_used"] if np.array_equal(status, cases.status) else np.inf
    return e["max_error"], used, cases


# ---------------------------------------------------------------- the stateful controller of a loop

