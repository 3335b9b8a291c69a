"""The states a target run evaluates, and the float error budget each torque is checked against."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fjm_codegen.check.reference import ReferenceController
from fjm_codegen.check.verify import TOLERANCE, sample_states, sample_states_runtime
from fjm_codegen.codegen.emit import pinv_for
from fjm_codegen.config.schema import Config

#: Unit roundoff of IEEE single precision.
FLOAT_UNIT_ROUNDOFF = 2.0 ** -24


#: Float error budget factor: see :func:`float_budget`.
FLOAT_BUDGET_FACTOR = 8.0


#: Double builds on the target against the NumPy reference (relative to the torque scale).
DOUBLE_TOLERANCE = TOLERANCE


#: Double builds on the target against the host's double build (relative to the torque scale). The two
#: libms' ``sin``/``cos`` differ in the last bit, and the law amplifies that by its conditioning: the
#: Franka Panda's 3-D circle with the tool axis differs by 1.2e-12 where the planar tasks stay below
#: 1e-13. Bit-for-bit agreement is checked separately, with one shared sine and cosine (Cortex-M7).
DOUBLE_HOST_TOLERANCE = 1e-10


#: States whose singular-value ratio lies within this factor of the pseudo-inverse
#: cutoff are not used: Moore-Penrose is discontinuous there.
CUTOFF_MARGIN = 1.05


@dataclass
class Cases:
    """States for an on-target run, with the reference torques and tolerances.

    ``x`` and ``t`` are what the target receives (rounded to ``float`` for a float
    build); ``u_ref`` is the reference at the unrounded ``t_exact``, ``x_exact``.
    For a task with run-time inputs or parameters, ``r`` and ``p`` are the rows
    the target receives (rounded likewise; ``r_exact``, ``p_exact`` unrounded);
    they have zero columns otherwise. ``status`` is the status each case must
    return: ``FJM_OK`` for the sampled states, and for a task with ``r`` or
    ``p`` a few cases at the end (:data:`ERROR_CASES`) with a non-finite or an
    invalid entry, which must return the error code and zero torque
    (``u_ref`` and ``tol`` zero). ``limit`` is the torque limit of each joint:
    a case whose reference torques are all below it (:attr:`unclipped`)
    compares the law itself, one at the limit only the clip.
    """

    task: str
    real: str
    t: np.ndarray
    x: np.ndarray
    t_exact: np.ndarray
    x_exact: np.ndarray
    u_ref: np.ndarray
    tol: np.ndarray
    scale: np.ndarray
    singular: np.ndarray
    r: np.ndarray | None = None
    p: np.ndarray | None = None
    r_exact: np.ndarray | None = None
    p_exact: np.ndarray | None = None
    status: np.ndarray | None = None
    limit: np.ndarray | None = None

    def __post_init__(self):
        count = len(self.t)
        for name in ("r", "p", "r_exact", "p_exact"):
            if getattr(self, name) is None:
                setattr(self, name, np.zeros((count, 0)))
        if self.status is None:
            self.status = np.zeros(count, dtype=int)

    @property
    def valid(self) -> np.ndarray:
        """The cases that must return ``FJM_OK`` (the sampled states)."""
        return self.status == 0

    @property
    def unclipped(self) -> np.ndarray:
        """The sampled states whose reference torques are all below the limit (compared before any clip)."""
        if self.limit is None:
            return self.valid.copy()
        return self.valid & np.all(np.abs(self.u_ref) < np.asarray(self.limit, dtype=float), axis=1)


#: A check compares the law only where its torques are below the limit: a stateless check on the target
#: fails unless at least this fraction of its sampled states is compared unclipped (the verification
#: states are placed for it: about 9 in 10 are, see :func:`fjm_codegen.check.verify.sample_states`).
MIN_UNCLIPPED_FRACTION = 0.5
#: A stateful check warns when fewer than this fraction of the torques of its recorded sequence lie below
#: the limit (from rest the law starts at the limit, and at 1 kHz the paper's fast gains
#: keep it there); the law of the build is then judged at sampled states (:class:`StepCheck`).
MIN_STEP_UNCLIPPED_FRACTION = 0.25


def unclipped_needed(count: int, fraction: float) -> int:
    """How many of ``count`` compared cases must be unclipped: ``ceil(fraction * count)``, at least 1."""
    return max(1, math.ceil(fraction * count - 1e-9))


#: Status codes of the generated C (``FJM_ERR_NONFINITE_INPUT``, ``FJM_ERR_INVALID_PARAMETER``).
NONFINITE_INPUT = 1


INVALID_PARAMETER = 5


#: The error cases appended for a task with run-time inputs or parameters: (what, array, slot, value,
#: expected status); ``slot`` None is k_fast, or the payload mass without run-time gains (valid: > 0, >= 0).
ERROR_CASES = (("r[0] = NaN", "r", 0, np.nan, NONFINITE_INPUT), ("p[last] = +inf", "p", -1, np.inf, NONFINITE_INPUT),
               ("k_fast (or, without run-time gains, the payload mass) = -1", "p", None, -1.0, INVALID_PARAMETER))


def input_sensitivity(reference: ReferenceController, t: float, x: np.ndarray, r=None, p=None) -> np.ndarray:
    """``sum_j |du_i/dv_j| |v_j|`` over the inputs ``v = (t, x[, r, p])``, by central differences.

    Rounding input ``v_j`` to float moves it by at most ``u |v_j|`` (``u`` the unit
    roundoff), so ``u`` times this is the first-order torque error that the float
    representation of the inputs alone causes. ``r`` and ``p`` are the run-time
    inputs and parameters ``reference`` is bound to (see
    :meth:`~fjm_codegen.check.reference.ReferenceController.bind`); they are rounded too.
    """
    r = np.zeros(0) if r is None else np.asarray(r, dtype=float).reshape(-1)
    p = np.zeros(0) if p is None else np.asarray(p, dtype=float).reshape(-1)
    nx = len(x)
    v = np.concatenate([[t], x, r, p])
    has_r, has_p = bool(reference.task.inputs), bool(reference.task.runtime)

    def torque(w):
        if w is v or (not r.size and not p.size):
            return reference(w[0], w[1:1 + nx])
        rr, pp = w[1 + nx:1 + nx + r.size], w[1 + nx + r.size:]
        bound = reference.bind(rr if has_r else None, pp if has_p else None)
        return bound(w[0], w[1:1 + nx])

    total = np.zeros(reference.arm.n)
    for j in range(v.size):
        if v[j] == 0.0:
            continue
        h = 1e-6 * abs(v[j])
        hi, lo = v.copy(), v.copy()
        hi[j] += h
        lo[j] -= h
        du = (torque(hi) - torque(lo)) / (2 * h)
        total += np.abs(du) * abs(v[j])
    return total


def fast_gain(reference: ReferenceController, t: float, x: np.ndarray) -> float:
    """``max_ij |du_raw_i / dq_motor_j| / K_j``: how much the fast law amplifies a torque error.

    The fast law acts on ``e_f = K (q_motor - q_link) - e_s``, so an error in any
    torque-sized quantity (``e_s``, the slow torque) reaches ``u`` multiplied by
    this gain; for the paper's law it is ``1 + |C1_f| k_f J / (mu K)``, about 150.
    ``u_raw`` is linear in ``q_motor``, so a difference quotient is exact.
    """
    n = reference.arm.n
    K = np.asarray(reference.arm.stiffness)
    base = reference.parts(t, x)["u_raw"]
    gain = 0.0
    for j in range(n):
        h = 1e-6 * max(1.0, abs(x[2 * n + j]))
        xp = x.copy()
        xp[2 * n + j] += h
        gain = max(gain, float(np.max(np.abs(reference.parts(t, xp)["u_raw"] - base))) / h / K[j])
    return gain


def float_budget(reference: ReferenceController, t: float, x: np.ndarray, r=None, p=None) -> np.ndarray:
    """Absolute tolerance (N m, per torque) of a float32 controller at ``(t, x)``.

    For a task with run-time inputs or parameters, ``reference`` is bound to
    ``r`` and ``p`` (their rounding counts among the inputs).

    ``FLOAT_BUDGET_FACTOR * u * (input_sensitivity + G * scale)`` with the unit
    roundoff ``u = 2^-24``, ``G`` the :func:`fast_gain` and ``scale =
    max(max_i |u_raw,i|, 1e-3 * torque_limit)``.

    - The first term is the unavoidable error of feeding float inputs: through
      ``e = K (q_motor - q_link)`` the stiff joint multiplies the rounding of
      each angle by ``K`` and by ``G`` (for the paper's arm about 0.06 N m at
      ``|q| = pi``).
    - The second is the rounding of the law's torque-sized intermediates
      (unclipped), which the fast law passes on multiplied by ``G``.
    - The factor covers the number of such roundings that add up: at 6000
      sampled states of the paper's three tasks the error reached 2.1 times
      ``u * (...)``, so 8 leaves a margin of about 4.
    """
    u_raw = reference.parts(t, x)["u_raw"]  # the sums are formed at this size, before the clip
    scale = max(np.max(np.abs(u_raw)), 1e-3 * max(reference.arm.torque_limit))
    return FLOAT_BUDGET_FACTOR * FLOAT_UNIT_ROUNDOFF * (input_sensitivity(reference, t, x, r, p)
                                                        + fast_gain(reference, t, x) * scale)


def _near_cutoff(reference: ReferenceController, t: float, x: np.ndarray) -> bool:
    if reference.pinv.method != "svd":
        return False
    s = np.linalg.svd(reference.parts(t, x)["Phi"], compute_uv=False)
    if s[0] == 0:
        return False
    ratio = s[-1] / s[0] / reference.pinv.rcond
    return 1 / CUTOFF_MARGIN < ratio < CUTOFF_MARGIN


def make_cases(config: Config, task: str, real: str, count: int, seed: int = 0) -> Cases:
    """``count`` verification states of ``task`` (the families of :func:`fjm_codegen.check.verify.sample_states`).

    For a task with run-time inputs or parameters the states come with ``r``
    and ``p`` drawn by :func:`fjm_codegen.check.verify.sample_runtime` (the
    reference bound to each state's), and the :data:`ERROR_CASES` follow them.
    """
    spec = config.task(task)
    reference = ReferenceController(config.arm, spec, pinv_for(config.pinv, real))
    rng = np.random.default_rng([seed, count, *task.encode(), real == "float"])
    runtime = bool(spec.inputs or spec.runtime)
    if runtime:
        t, x, singular, r, p = sample_states_runtime(reference, 2 * count, rng)
        bound = [reference.bind(r[i] if spec.inputs else None, p[i] if spec.runtime else None)
                 for i in range(len(t))]
    else:
        t, x, singular = sample_states(reference, 2 * count, rng)
        r, p = np.zeros((len(t), 0)), np.zeros((len(t), 0))
        bound = [reference] * len(t)
    keep = np.array([not _near_cutoff(bound[i], t[i], x[i]) for i in range(len(t))])
    index = np.flatnonzero(keep)[:count]
    t, x, singular, r, p = t[index], x[index], singular[index], r[index], p[index]
    bound = [bound[i] for i in index]
    dtype = np.float32 if real == "float" else np.float64

    def rounded(a):
        return a.astype(dtype).astype(float)

    parts = [bound[i].parts(t[i], x[i]) for i in range(len(t))]
    u_ref = np.array([part["u"] for part in parts])
    scale = np.maximum(np.abs(u_ref).max(axis=1), 1e-3 * max(config.arm.torque_limit))
    if real == "float":
        tol = np.array([float_budget(bound[i], t[i], x[i], r[i], p[i]) for i in range(len(t))])
    else:
        tol = DOUBLE_TOLERANCE * np.repeat(scale[:, None], config.arm.n, axis=1)
    # plus what the reference cannot resolve itself (the corrected law's rate, ReferenceController.parts)
    tol = tol + np.array([part["u_uncertainty"] for part in parts])
    status = np.zeros(len(t), dtype=int)
    if runtime:  # the error cases: at the first state, one bad entry each
        extra = []
        layout = spec.parameter_layout()
        for _what, array, slot, value, code in ERROR_CASES:
            rows = {"r": r[0].copy(), "p": p[0].copy()}
            if not rows[array].size:
                continue
            if slot is None:
                slot = layout.index("k_fast" if "k_fast" in layout else "payload_mass")
            rows[array][slot] = value
            extra.append((rows["r"], rows["p"], code))
        n = config.arm.n
        t = np.concatenate([t, np.full(len(extra), t[0])])
        x = np.vstack([x, np.repeat(x[:1], len(extra), axis=0)])
        r = np.vstack([r, [e[0] for e in extra]]) if extra else r
        p = np.vstack([p, [e[1] for e in extra]]) if extra else p
        u_ref = np.vstack([u_ref, np.zeros((len(extra), n))])
        tol = np.vstack([tol, np.zeros((len(extra), n))])
        scale = np.concatenate([scale, np.full(len(extra), 1e-3 * max(config.arm.torque_limit))])
        singular = np.concatenate([singular, np.zeros(len(extra), dtype=bool)])
        status = np.concatenate([status, [e[2] for e in extra]]).astype(int)
    return Cases(task, real, rounded(t), rounded(x), t, x, u_ref, tol, scale, singular,
                 r=rounded(r), p=rounded(p), r_exact=r, p_exact=p, status=status,
                 limit=np.broadcast_to(np.asarray(config.arm.torque_limit, dtype=float), (config.arm.n,)).copy())
