"""The stateful controller of a loop on the target: step cases from a recorded run, host and QEMU runs, checks."""

from __future__ import annotations

import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fjm_codegen.check.reference import ReferenceController
from fjm_codegen.check.verify import TOLERANCE
from fjm_codegen.codegen.emit import (
    EmittedController,
    emit_controller,
    pinv_for,
    template_environment,
)
from fjm_codegen.codegen.harness import STRICT_CFLAGS, compiler
from fjm_codegen.config.schema import Config
from fjm_codegen.law.uk import build_law
from fjm_codegen.model.planar import derive
from fjm_codegen.target.cases import DOUBLE_HOST_TOLERANCE
from fjm_codegen.target.cost import Footprint, footprint
from fjm_codegen.target.firmware import _c_value, _decode, _hex_literal, write_image_files
from fjm_codegen.target.toolchain import (
    ARM_CC,
    FLOAT_CFLAGS,
    QEMU_TIMEOUT,
    Cpu,
    TargetError,
    _real_of,
    _run,
    compile_object,
    cpu_named,
    run_qemu,
    write_sources,
)

#: Double builds of a stateful controller on the target against the independent Python evaluation of
#: the step (CasADi's ``Phi``, NumPy's law): the tolerance of ``verify``, relative to the torque scale
#: (and to ``max(1, |x|)`` for the estimate). Measured on the paper's ellipse: below 6e-12.
STEP_DOUBLE_TOLERANCE = TOLERANCE
from fjm_codegen.target.cases import MIN_STEP_UNCLIPPED_FRACTION, unclipped_needed
from fjm_codegen.target.checks import TargetCheck, check_on_target

#: Float builds against the same double evaluation of each step from the build's own state, relative
#: as above. Empirical, not derived: over 300 samples of the paper's three tasks at 1 and 10 kHz the
#: torques reached 9.2e-4 of the torque scale and the estimate 2.2e-6, and a stateless float step
#: reaches 6e-3 (:func:`float_budget`). It catches a wrong model or law, not a last-bit difference
#: (the bit-for-bit host comparison does that).
STEP_FLOAT_TOLERANCE = 1e-2


#: Samples of the recorded sequence that carry no measurement (a dropout, as ``simulate --dropout``).
STEP_DROPOUT = 3


def emit_loop_task(config: Config, task: str, real: str, loop: str) -> EmittedController:
    """Emit ``task`` with the stateful API for the config's ``[loop.<loop>]`` (as ``generate --loop``)."""
    from fjm_codegen.law.estimator import design

    est = design(config.arm, config.loop(loop))
    return emit_controller(build_law(derive(config.arm), config.task(task), config.pinv), real, config.source,
                           estimator=est)


@dataclass
class StepCases:
    """A sequence of measurements for a stateful controller, with the Python evaluation of its steps.

    ``t[k]``, ``y[k]`` are what sample ``k`` receives (rounded to ``float`` for a
    float build; some ``y`` are not finite), ``x0`` what ``init`` receives.
    ``status_ref``, ``u_ref`` and ``x_ref`` (the estimate after the step) are
    :func:`reference_steps` of exactly these inputs, in double, run on its own
    (the whole sequence, from ``x0``). ``scale`` is the torque scale of each
    sample, ``max(|u_ref|, 1e-3 * torque_limit)``.
    """

    task: str
    real: str
    loop: str
    x0: np.ndarray
    t: np.ndarray
    y: np.ndarray
    status_ref: np.ndarray
    u_ref: np.ndarray
    x_ref: np.ndarray
    scale: np.ndarray
    r: np.ndarray | None = None
    p: np.ndarray | None = None


def step_payload(config: Config, task: str) -> tuple[float, float, float] | None:
    """The payload of a recorded run of a task with a runtime payload: half the last link's mass at its tip.

    ``None`` for a task without a runtime payload.
    """
    if "payload" not in config.task(task).runtime:
        return None
    return 0.5 * config.arm.mass[-1], float(config.arm.length[-1]), 0.1 * config.arm.inertia[-1]


def reference_steps(config: Config, task: str, real: str, loop: str, x0, t, y, observed=None, r=None, p=None):
    """``(status, u, x)`` of every step, computed in Python from the same design as the generated code.

    ``r[k]`` and ``p[k]`` (finite and valid) are what step ``k`` receives for a
    task with run-time inputs or parameters: the law is bound to them and the
    predictions carry ``p[k]``'s payload.

    With ``observed = (u, x)``, the torques and estimates a build printed after
    each step, every step ``k`` starts from that build's state after step
    ``k - 1`` (its estimate and committed torques; which measurements were
    used does not depend on them), so each step is checked on its own and
    rounding differences are not carried from step to step.

    An independent evaluation of what ``fjm_<stem>_step`` does (see
    :mod:`fjm_codegen.law.estimator`): ``Phi`` evaluated by CasADi, the correction
    with the designed gain in NumPy, the law by
    :class:`~fjm_codegen.check.reference.ReferenceController` (with the cutoff of a
    ``real`` build), the measurement check and coasting as documented in the
    generated header.
    """
    from fjm_codegen.law.estimator import SINCE_MAX, design
    from fjm_codegen.sim.loop import COASTING

    est = design(config.arm, config.loop(loop))
    spec = config.task(task)
    with_payload = "payload" in spec.runtime
    phi = est.predictor(config.arm, payload=with_payload)
    base = ReferenceController(config.arm, spec, pinv_for(config.pinv, real))
    law = base
    at = spec.parameter_layout().index("payload_mass") if with_payload else 0
    n, delay, meas = config.arm.n, est.loop.delay, list(est.measured)
    x = np.concatenate([np.array(x0, dtype=float), np.zeros(est.nxe - 4 * n)])
    a = np.zeros((delay + 1, n))
    y_last, since, started = x[meas].copy(), 0, False
    # [loop] friction = "adapted" (the header's "Coulomb friction adapted"): per motor the fitted Coulomb friction,
    # the low-passed regressor and motor-side disturbance, and the regressor the disturbance carries
    friction = est.disturbance and est.loop.friction == "adapted"
    if friction:
        from fjm_codegen.check.verify import torque_limits
        from fjm_codegen.law.estimator import FRICTION_MAX_SHARE, friction_fit_rates

        f_c, sigma_lp, d_lp, sigma = (np.zeros(n) for _ in range(4))
        f_max = FRICTION_MAX_SHARE * torque_limits(config.arm)
        speed = est.loop.friction_speed
        fit_gain, fit_pass = friction_fit_rates(est.loop, est.period)

        def regressor(rates):
            return np.clip(rates / speed, -1.0, 1.0)
    # [loop] inertial = "adapted" (the header's "Link inertial parameters adapted"): the fitted base-parameter error
    # theta (d_link = Y theta), the regressor the link-side disturbances carry, its low-pass and the disturbances'
    inertial = est.disturbance and est.loop.inertial == "adapted"
    if inertial:
        from fjm_codegen.model.base_parameters import base_parameters, standard_parameters
        from fjm_codegen.law.estimator import (INERTIAL_FLOOR, INERTIAL_MAX_SHARE, inertial_fit_rates,
                                               inertial_regressor)

        reg = inertial_regressor(config.arm, est.nxe)
        theta_max = INERTIAL_MAX_SHARE * np.abs(base_parameters(config.arm).of(standard_parameters(config.arm)))
        theta = np.zeros(theta_max.size)
        fit_gain_l, fit_pass_l = inertial_fit_rates(est.loop, est.period)
        y_reg = y_lp = dl_lp = None

        def link_regressor(v):  # n x p
            return np.array(reg(v)).reshape(theta.size, n).T
    status, us, xs = [], [], []
    for k in range(len(t)):
        if observed is not None and k > 0:
            u_obs, x_obs = observed
            x = np.array(x_obs[k - 1], dtype=float)
            a = np.array([u_obs[k - 1 - delay + j] if k - 1 - delay + j >= 0 else np.zeros(n)
                          for j in range(delay + 1)], dtype=float)
            if friction:  # the regressor the build's disturbance carries: its motor rates' (the step leaves them)
                sigma = regressor(x[3 * n:4 * n])
        if spec.inputs or spec.runtime:
            law = base.bind(r[k] if spec.inputs else None, p[k] if spec.runtime else None)
        predict = ((lambda v, w, load=np.asarray(p[k][at:at + 3], dtype=float): phi(v, w, load)) if with_payload
                   else phi)
        xp = np.array(predict(x, a[0])).ravel() if started else x.copy()
        yk = np.asarray(y[k], dtype=float)
        use = bool(np.all(np.isfinite(yk)) and np.all(np.abs(yk - y_last) <= est.max_jump * (since + 2)
                                                           + est.jump_floor))
        if use and since > est.max_coast:  # the first sample after the torque was zeroed: restart from it
            x = xp.copy()
            x[meas] = yk
            y_last, since = yk.copy(), 0
        elif use:
            res = yk - xp[meas]
            if est.deadzone:  # [loop] measurement_deadzone: what lies beyond the dead zone corrects
                res = np.sign(res) * np.maximum(np.abs(res) - np.asarray(est.deadzone), 0.0)
            x = xp + est.gain @ res
            y_last, since = yk.copy(), 0
        else:
            x = xp
            since = min(since + 1, SINCE_MAX)
        started = True
        if friction:  # the disturbance steps where the regressor moves; the fit moves with a measurement used
            s_now = regressor(x[3 * n:4 * n])
            x[5 * n:6 * n] -= f_c * (s_now - sigma)
            sigma = s_now
            s_h, d_h = sigma - sigma_lp, x[5 * n:6 * n] - d_lp
            e = d_h + f_c * s_h
            fits = np.isfinite(e) & use
            moved = f_c - fit_gain * s_h * e
            f_c = np.where(fits, np.where(moved > 0, np.minimum(moved, f_max), 0.0), f_c)
            sigma_lp = np.where(fits, sigma_lp + fit_pass * s_h, sigma_lp)
            d_lp = np.where(fits, d_lp + fit_pass * d_h, d_lp)
        if inertial:  # the link-side disturbance steps with the regressor; the fit moves with a measurement used
            y_now = link_regressor(x)
            if y_reg is None:
                y_reg, y_lp, dl_lp = y_now.copy(), y_now.copy(), x[4 * n:5 * n].copy()
            x[4 * n:5 * n] += (y_now - y_reg) @ theta
            y_reg = y_now
            y_h, dl_h = y_now - y_lp, x[4 * n:5 * n] - dl_lp
            e, norm = dl_h - y_h @ theta, float(np.sum(y_h * y_h))
            if use and np.all(np.isfinite(e)) and np.isfinite(norm):
                theta = np.clip(theta + fit_gain_l * (y_h.T @ e) / (norm + INERTIAL_FLOOR), -theta_max, theta_max)
                y_lp, dl_lp = y_lp + fit_pass_l * y_h, dl_lp + fit_pass_l * dl_h
        z = x.copy()
        for j in range(1, delay + 1):
            z = np.array(predict(z, a[j])).ravel()
        if friction and delay:  # the law's disturbance carries the regressor at the predicted motor rates
            z[5 * n:6 * n] -= f_c * (regressor(z[3 * n:4 * n]) - sigma)
        code, u = 0, np.zeros(n)
        if not np.isfinite(t[k]):
            code = 1
        if not np.all(np.isfinite(z)):
            code = 2
        if since > est.max_coast:
            code = 4
        if code == 0:
            parts = law.parts(t[k] + delay * est.period, z[:4 * n], disturbance=z[4 * n:6 * n] if est.disturbance else None)
            u = parts["u"] if np.all(np.isfinite(parts["u_raw"])) else np.zeros(n)
            code = 0 if np.all(np.isfinite(parts["u_raw"])) else 2
        if code == 0 and since > 0:
            code = COASTING
        a[:-1] = a[1:]
        a[-1] = u
        status.append(code)
        us.append(u.copy())
        xs.append(x.copy())
    return np.array(status), np.array(us), np.array(xs)


def make_step_cases(config: Config, task: str, real: str, loop: str, count: int, reference=None) -> StepCases:
    """``count`` samples measured in a closed-loop run of ``task`` through ``[loop.<loop>]``.

    The run is :func:`fjm_codegen.sim.simulate.simulate` from rest with the double
    stateful controller, a dropout of :data:`STEP_DROPOUT` samples (not
    finite) from sample ``count // 2``, and afterwards one angle of one more
    sample replaced by infinity; ``y`` holds the quantised angles the
    controller measured (and with measured rates the exact rates, as the loop
    engine gives them). Deterministic.

    A task with run-time inputs needs ``reference`` (a
    :class:`~fjm_codegen.sim.signals.ReferenceSignal`); step ``k`` gets ``r`` at
    ``t[k] + delay / rate``, when its torque acts. A task with run-time
    parameters gets the configured gains and, with a runtime payload, the
    payload of :func:`step_payload`, which the recorded run's plant carries
    too.
    """
    from fjm_codegen.sim.simulate import simulate

    lm = config.loop(loop)
    n = config.arm.n
    spec = config.task(task)
    if spec.inputs and reference is None:
        raise ValueError(f"task '{task}' takes its reference at run time ({', '.join(spec.inputs)}): "
                         f"give reference=")
    load = step_payload(config, task)
    k_drop = count // 2
    run = simulate(config, task, loop=loop, horizon=count / lm.rate, dropout=(k_drop / lm.rate, STEP_DROPOUT),
                   reference=reference if spec.inputs else None, payload=load)
    t, meas, xs = run.t[:count], run.meas[:count].copy(), run.x[:count]
    if len(t) < count:
        raise TargetError(f"the recorded run has {len(t)} samples, not {count}")
    k_inf = min(k_drop + STEP_DROPOUT + 4, count - 1)
    meas[k_inf, n - 1] = np.inf  # one channel of one sample: the whole sample is not used
    y = meas
    from fjm_codegen.law.estimator import design

    ny = design(config.arm, lm).ny
    if ny > 2 * n:  # measured rates: exact, [dq_link, dq_motor]
        y = np.hstack([meas, xs[:, n:2 * n], xs[:, 3 * n:4 * n]])
    dtype = np.float32 if real == "float" else np.float64
    t_in = t.astype(dtype).astype(float)
    y_in = y.astype(dtype).astype(float)
    x0 = np.zeros(4 * n)
    r_in = (np.asarray(reference(t + lm.delay / lm.rate)).reshape(len(t), spec.n_r).astype(dtype).astype(float)
            if spec.inputs else np.zeros((len(t), 0)))
    p_in = np.tile(np.array(spec.parameter_values(load), dtype=float), (len(t), 1)).astype(dtype).astype(float)
    status, u_ref, x_ref = reference_steps(config, task, real, loop, x0, t_in, y_in, r=r_in, p=p_in)
    scale = np.maximum(np.abs(u_ref).max(axis=1), 1e-3 * max(config.arm.torque_limit))
    return StepCases(task, real, loop, x0, t_in, y_in, status, u_ref, x_ref, scale, r=r_in, p=p_in)


@dataclass
class StepRun:
    """The parsed output of one run of the stateful driver (target or host).

    ``u[k]`` and ``x[k]`` are the torques and the state estimate after the step
    of sample ``k``; on the target ``instructions[k]`` is the count of one step
    (the copy of the state and the timing loop's own overhead removed) and
    ``stack_measured[k]`` the stack it used.
    """

    status: np.ndarray
    u: np.ndarray
    x: np.ndarray
    instructions: np.ndarray
    stack_measured: np.ndarray
    in_tolerance: np.ndarray
    passed: bool
    result_line: str
    output: str = field(repr=False, default="")
    cpu: str = "cortex-m4"  #: the core it ran on (the host's run keeps the default)


def _render_step_main(emitted: EmittedController, cases: StepCases, host: bool, reps: int = 8,
                      cal_spins: int = 20000, expected=None) -> str:
    from fjm_codegen.codegen.harness import controller_info

    info = controller_info(emitted.header)
    real = info.real
    ny = cases.y.shape[1]
    rows = []
    for k in range(len(cases.t)):
        row = dict(t=_c_value(cases.t[k], real), y=[_c_value(v, real) for v in cases.y[k]],
                   r=[_c_value(v, real) for v in cases.r[k]] if cases.r is not None else [],
                   p=[_c_value(v, real) for v in cases.p[k]] if cases.p is not None else [])
        if expected is not None:
            status, u, tol = expected
            row.update(status=int(status[k]), u_ref=[_hex_literal(v, "double") for v in u[k]],
                       tol=[_hex_literal(v, "double") for v in tol[k]])
        rows.append(row)
    stem = emitted.stem.upper()
    rates = re.search(rf"#define FJM_{stem}_DISTURBANCE_RATES (\d+)\b", emitted.header)
    nxe = (info.n_state + (2 * info.n_links if re.search(rf"#define FJM_{stem}_DISTURBANCE 1\b", emitted.header) else 0)
           + (int(rates.group(1)) if rates else 0))
    return template_environment().get_template("firmware_step_main.c.j2").render(
        name=emitted.stem, real=real, n=info.n_links, nx=info.n_state, ny=ny, count=len(rows), reps=reps,
        nxe=nxe,
        n_r=info.n_r, n_p=info.n_p,
        cal_spins=cal_spins, host=host, x0=[_c_value(v, real) for v in cases.x0], cases=rows)


def parse_step_output(output: str, real: str, reps: int, target: bool = True) -> StepRun:
    """Turn the FJM-S lines of the stateful driver into arrays (see ``templates/firmware_step_main.c.j2``)."""
    per_tick, null_ticks = 1.0, 0
    if target:
        spins, t1, t2 = map(int, re.search(r"^FJM-CAL (\d+) (\d+) (\d+)$", output, re.M).groups())
        per_tick = 2 * spins / (t2 - t1)
        null_ticks = int(re.search(r"^FJM-NULL \d+ (\d+)$", output, re.M).group(1))
    status, u, x, insn, stack, ok = [], [], [], [], [], []
    for line in output.splitlines():
        if line.startswith("FJM-S "):
            head, tail = line.split(" :")
            parts = head.split()
            status.append(int(parts[2]))
            insn.append((int(parts[3]) - null_ticks) * per_tick / reps if target else 0.0)
            stack.append(int(parts[4]))
            ok.append(parts[5] == "ok")
            u.append([_decode(w, real) for w in parts[6:]])
            x.append([_decode(w, real) for w in tail.split()])
    result = re.search(r"^FJM-RESULT .*$", output, re.M).group(0)
    return StepRun(status=np.array(status), u=np.array(u), x=np.array(x), instructions=np.array(insn),
                   stack_measured=np.array(stack), in_tolerance=np.array(ok),
                   passed=result.startswith("FJM-RESULT PASS"), result_line=result, output=output)


def run_steps_on_host(emitted: EmittedController, cases: StepCases, directory: Path | None = None) -> StepRun:
    """The same sequence through the same controller source compiled for the host (``cc -O2``, strict flags)."""
    with tempfile.TemporaryDirectory(prefix="fjm-hoststep-") as tmp:
        work = Path(directory or tmp)
        work.mkdir(parents=True, exist_ok=True)
        src = write_sources(emitted, work)
        real = _real_of(emitted)
        main = work / "host_step_main.c"
        main.write_text(_render_step_main(emitted, cases, host=True))
        exe = work / f"host_step_{emitted.stem}"
        _run([*compiler(), *STRICT_CFLAGS, *(FLOAT_CFLAGS if real == "float" else ()), "-O2", f"-I{src}",
              src / f"fjm_{emitted.stem}.c", main, "-lm", "-o", exe])
        return parse_step_output(_run([exe]).stdout, real, 1, target=False)


def build_step_firmware(emitted: EmittedController, cases: StepCases, expected, directory: Path,
                        reps: int = 8, cpu: str | Cpu | None = None) -> Path:
    """Cross-compile the stateful controller and its test firmware for ``cpu``; returns the ELF image.

    ``expected`` is ``(status, u, tol)`` per sample, against which the firmware
    gives its own verdict.
    """
    directory = Path(directory)
    real = _real_of(emitted)
    obj = compile_object(emitted, directory, cpu)[0]
    main = directory / "firmware_step_main.c"
    main.write_text(_render_step_main(emitted, cases, host=False, reps=reps, expected=expected))
    startup, script = write_image_files(directory, cpu)
    image = directory / f"fjm_{emitted.stem}_{real}_step.elf"
    _run([ARM_CC, *cpu_named(cpu).cflags, *(FLOAT_CFLAGS if real == "float" else ()), f"-I{directory / emitted.task}",
          "--specs=rdimon.specs", "-T", script, startup, main, obj, "-lm", "-o", image])
    return image


@dataclass
class StepCheck:
    """A stateful controller run on the target over a measured sequence, against the host and Python.

    - ``host_error``: largest ``|u_target - u_host| / scale``; float builds must
      be bit-identical to the host's build in every torque and every component
      of the estimate (``host_identical`` counts the samples that are), double
      builds within :data:`DOUBLE_HOST_TOLERANCE` (libm's ``sin``/``cos`` differ in
      the last bit between newlib and the host's C library).
    - ``host_state_error``, ``ref_state_error``: the same for the state
      estimate after each step, relative to ``max(1, |x|_inf)`` of that step
      (at 1 kHz the law saturates at most samples, so the torques alone say
      little; the estimate carries everything the step computed), under the
      same tolerances.
    - ``ref_error``: largest ``|u_target - u_ref| / scale`` against
      :func:`reference_steps` of each step from the target's own state before
      it (``observed``); double builds must stay within
      :data:`STEP_DOUBLE_TOLERANCE`, float builds within the empirical
      :data:`STEP_FLOAT_TOLERANCE`. Step by step, because the sequence as a
      whole amplifies rounding where the loop's rate is below what the fast
      gains need (1 kHz for the paper's 10 kHz law): from ``x0`` on, double
      runs on two machines drift apart by a factor of about 10 every 10 to 20
      samples there.
    - ``drift``: largest difference of the estimate to the reference run on
      its own over the whole sequence (``x_ref``), relative to ``max(1, |x|)``;
      reported, not checked (see above).
    - every status must equal the host's and the step-by-step reference's.
    - ``unclipped``: torques of the steps whose torques were computed
      (status ``FJM_OK`` or ``FJM_COASTING``; ``computed`` counts these
      torques, steps times joints) that lie below the limit in the reference,
      i.e. where the comparison sees the law and not only the clip. From rest
      the law starts at the limit, and at 1 kHz the paper's fast gains keep it
      there (in ``fci``, of 96 torques: 6 for the paper's angle task, 5 for
      velocity, 3 for the ellipse, 0 for ``examples/runtime.toml``'s track),
      so the summary warns below :data:`MIN_STEP_UNCLIPPED_FRACTION`.
    - ``law``: the same build's ``fjm_<stem>_control`` (the law ``step``
      calls, the same static function) checked at sampled verification
      states like ``target run`` without ``--loop`` (:class:`TargetCheck`,
      with its own :data:`MIN_UNCLIPPED_FRACTION`); it must pass too, so a
      PASS never rests on clipped torques alone.
    """

    cases: StepCases
    run: StepRun
    host: StepRun
    host_error: float
    host_identical: int
    ref_error: float
    host_state_error: float
    ref_state_error: float
    status_ref: np.ndarray
    drift: float
    footprint: Footprint | None = None
    unclipped: int = 0
    computed: int = 0  # torques computed (steps with FJM_OK or FJM_COASTING in the reference, times joints)
    law: TargetCheck | None = None

    @property
    def status_ok(self) -> bool:
        return (np.array_equal(self.run.status, self.host.status)
                and np.array_equal(self.run.status, self.status_ref))

    @property
    def passed(self) -> bool:
        if self.cases.real == "float":
            host_ok = self.host_identical == len(self.cases.t)
            ref_ok = max(self.ref_error, self.ref_state_error) <= STEP_FLOAT_TOLERANCE
        else:
            host_ok = max(self.host_error, self.host_state_error) <= DOUBLE_HOST_TOLERANCE
            ref_ok = max(self.ref_error, self.ref_state_error) <= STEP_DOUBLE_TOLERANCE
        law_ok = self.law is None or self.law.passed
        return self.run.passed and self.status_ok and host_ok and ref_ok and law_ok

    @property
    def few_unclipped(self) -> bool:
        return self.unclipped < unclipped_needed(self.computed, MIN_STEP_UNCLIPPED_FRACTION)

    def summary(self) -> str:
        r, c = self.run, self.cases
        codes = ", ".join(f"{code}:{int(np.sum(r.status == code))}" for code in sorted(set(r.status.tolist())))
        cpu = "" if r.cpu == "cortex-m4" else f"cpu={r.cpu} "
        line = (f"{'PASS' if self.passed else 'FAIL'} {c.task:<10} {c.real:<6} {cpu}loop={c.loop} steps={len(r.u)} "
                f"(status {codes}) host_diff={self.host_error:.1e} (estimate {self.host_state_error:.1e}; "
                f"identical {self.host_identical}/{len(r.u)}) ref_err={self.ref_error:.1e} "
                f"(estimate {self.ref_state_error:.1e}; drift {self.drift:.1e}) "
                f"unclipped torques={self.unclipped}/{self.computed} "
                f"instructions/step mean={r.instructions.mean():.0f} max={r.instructions.max():.0f} stack={r.stack_measured.max()} B")
        if self.footprint is not None:
            fp = self.footprint
            line += f" text={fp.text} data={fp.data} bss={fp.bss} stack_static={fp.stack} B"
        if self.law is not None:
            law = self.law
            line += (f"; law at sampled states: {'pass' if law.passed else 'FAIL'} states={int(np.sum(law.cases.valid))} "
                     f"{law.unclipped_text()} max_rel_err={law.max_error:.2e} budget_used={law.budget_used:.2f}")
        if self.few_unclipped:
            needed = unclipped_needed(self.computed, MIN_STEP_UNCLIPPED_FRACTION)
            line += (f"\n  warning: only {self.unclipped} of the {self.computed} torques of the steps are below the limit "
                     f"(fewer than {needed}, {100 * MIN_STEP_UNCLIPPED_FRACTION:g} %): the sequence compares "
                     f"mostly clipped torques; "
                     + ("the law is judged at the sampled states above" if self.law is not None
                        else "the law itself is not compared"))
        return line


def check_steps_on_target(config: Config, task: str, real: str, loop: str, count: int = 48, reps: int = 8,
                          directory: Path | None = None, timeout: float = QEMU_TIMEOUT,
                          emitted: EmittedController | None = None, with_footprint: bool = True,
                          reference=None, check_law: bool = True, seed: int = 0,
                          cpu: str | Cpu | None = None) -> StepCheck:
    """Emit the stateful ``task`` for ``loop`` in ``real``, run it under QEMU over a measured sequence, compare.

    See :func:`make_step_cases` for the sequence (and ``reference``, the
    run-time inputs of a task that declares them) and :class:`StepCheck` for
    the verdict; ``emitted``, if given, is checked instead of a fresh emission.
    With ``check_law`` the same build's law is also checked at ``count``
    sampled states (seeded by ``seed``), see :class:`StepCheck`. ``cpu`` is the
    core (default: the Cortex-M4F).
    """
    if emitted is None:
        emitted = emit_loop_task(config, task, real, loop)
    elif emitted.real != real:
        raise ValueError(f"the controller is a {emitted.real} build, not {real}")
    if f"int fjm_{emitted.stem}_step(" not in emitted.header:
        raise ValueError(f"fjm_{emitted.stem}.h has no stateful API (generate it with --loop)")
    cases = make_step_cases(config, task, real, loop, count, reference=reference)
    with tempfile.TemporaryDirectory(prefix="fjm-step-") as tmp:
        work = Path(directory or tmp)
        work.mkdir(parents=True, exist_ok=True)
        host = run_steps_on_host(emitted, cases, work / "host")
        scale = np.maximum(np.abs(host.u).max(axis=1), 1e-3 * max(config.arm.torque_limit))
        tol = (np.zeros_like(host.u) if real == "float"
               else DOUBLE_HOST_TOLERANCE * np.repeat(scale[:, None], host.u.shape[1], axis=1))
        image = build_step_firmware(emitted, cases, (host.status, host.u, tol), work / "target", reps=reps,
                                    cpu=cpu)
        run = parse_step_output(run_qemu(image, timeout, cpu), real, reps)
        run.cpu = cpu_named(cpu).name
        fp = footprint(emitted, work / "size", entry=f"fjm_{emitted.stem}_step",
                       keep=(f"fjm_{emitted.stem}_init",), cpu=cpu) if with_footprint else None
    if len(run.u) != len(cases.t) or len(host.u) != len(cases.t):
        raise TargetError(f"expected {len(cases.t)} steps, the target printed {len(run.u)}, the host {len(host.u)}")
    same = np.all(run.u == host.u, axis=1) & np.all(run.x == host.x, axis=1)

    def state_error(a, b):
        return float((np.abs(a - b).max(axis=1) / np.maximum(1.0, np.abs(b).max(axis=1))).max())

    status, u_ref, x_ref = reference_steps(config, task, real, loop, cases.x0, cases.t, cases.y,
                                           observed=(run.u, run.x), r=cases.r, p=cases.p)
    scale = np.maximum(np.abs(u_ref).max(axis=1), 1e-3 * max(config.arm.torque_limit))
    limit = np.broadcast_to(np.asarray(config.arm.torque_limit, dtype=float), (config.arm.n,))
    from fjm_codegen.sim.loop import COASTING

    computed = np.repeat(np.isin(status, (0, COASTING))[:, None], config.arm.n, axis=1)
    unclipped = computed & (np.abs(u_ref) < limit)
    law = None
    if check_law:
        law = check_on_target(config, task, real, count=count, reps=reps, seed=seed, timeout=timeout,
                              directory=None if directory is None else Path(directory) / "law", emitted=emitted,
                              cpu=cpu)
    return StepCheck(cases=cases, run=run, host=host,
                     host_error=float((np.abs(run.u - host.u).max(axis=1) / cases.scale).max()),
                     host_identical=int(np.sum(same)),
                     ref_error=float((np.abs(run.u - u_ref).max(axis=1) / scale).max()),
                     host_state_error=state_error(run.x, host.x), ref_state_error=state_error(run.x, x_ref),
                     status_ref=status, drift=state_error(run.x, cases.x_ref), footprint=fp,
                     unclipped=int(np.sum(unclipped)), computed=int(np.sum(computed)), law=law)
