"""Verification of compiled controllers against the independent NumPy reference.

States are drawn in three families: broad random states, states near the slow
manifold (motor deflection close to what the slow law asks for, so that the
torque is mostly below the limit and the comparison is not masked by the
clip), and singular ones (second link angle exactly zero or within 1e-9..1e-3
of it, where the end-effector Jacobian loses rank).

The error measure is ``max_i |u_c,i - u_ref,i| / max(max_i |u_ref,i|, 1e-3 * torque_limit)``:
relative to the torque, with a floor of one thousandth of the (largest
per-joint) limit so that torques that are almost zero do not divide by almost
nothing. A controller with ``fjm_<task>_control_raw`` is called through it,
and its torques before the clip, ``u_raw``, are compared the same way (with
``u_raw`` in place of ``u``): the clip hides any error of the law at a
saturated state, ``u_raw`` does not.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import Config
from .harness import CompiledController
from .reference import ReferenceController

TOLERANCE = 1e-9
#: The corrected fast law's reference differentiates e_s by finite differences
#: (fourth order), which are good to about 1e-10 relative; allow 1e-8.
TOLERANCE_CORRECTED = 1e-8
#: ``u_raw`` is not clipped, so near a singular pose it carries the full
#: sensitivity of the pseudo-inverse: two correct implementations differ by
#: about machine epsilon times cond(A M^-1 B) (at 10,000 ellipse states the C
#: and the reference differed by up to 80 eps cond, at cond up to 1.6e9, where
#: |u_raw| reaches 1e11 N m). Its tolerance at a state is therefore
#: ``tolerance + RAW_COND_FACTOR * eps * cond``.
RAW_COND_FACTOR = 1000.0


@dataclass(frozen=True)
class VerifyResult:
    """Outcome of comparing one controller with the reference."""

    task: str
    samples: int
    singular: int
    unsaturated: int
    max_error: float
    max_error_unsaturated: float
    bad_status: int
    tolerance: float
    #: the same measure on u_raw (before the clip); None if the controller has no _control_raw
    max_error_raw: float | None = None
    #: largest ratio of the u_raw error to its per-state tolerance (see RAW_COND_FACTOR)
    raw_budget_used: float | None = None

    @property
    def passed(self) -> bool:
        raw_ok = self.raw_budget_used is None or self.raw_budget_used <= 1.0
        return self.bad_status == 0 and self.max_error <= self.tolerance and raw_ok

    def summary(self) -> str:
        flag = "PASS" if self.passed else "FAIL"
        raw = ("" if self.max_error_raw is None else
               f", before the clip {self.max_error_raw:.2e} using {self.raw_budget_used:.2f} of its budget")
        return (f"{flag} {self.task:<12} states={self.samples} singular={self.singular} "
                f"unsaturated={self.unsaturated} max_rel_err={self.max_error:.2e} "
                f"(unsaturated {self.max_error_unsaturated:.2e}{raw}, tol {self.tolerance:.0e})")


def sample_states(reference: ReferenceController, count: int, rng: np.random.Generator):
    """Draw ``count`` test states: returns ``(t, x, singular_mask)``."""
    n = reference.arm.n
    K = np.asarray(reference.arm.stiffness)
    t = rng.uniform(0.0, 20.0, count)
    family = rng.integers(0, 5, count)  # 0-1 broad, 2-3 near the manifold, 4 singular
    # The corrected fast law differentiates e_s, whose pseudo-inverse varies
    # like 1/sigma^2 near a rank change; its finite-difference reference is
    # accurate only away from one, so for it states with cond(A M^-1 B) > 1e3
    # are redrawn and no singular ones are drawn.
    corrected = reference.task.fast_law == "corrected"
    if corrected or n < 2:
        family[family == 4] = 2
    x = np.zeros((count, 4 * n))
    for i in range(count):
        if family[i] <= 1:
            q = rng.uniform(-np.pi, np.pi, n)
            while corrected and np.linalg.cond(reference.slow(t[i], q, np.zeros(n))["Phi"]) > 1e3:
                q = rng.uniform(-np.pi, np.pi, n)
            dq = rng.normal(0.0, 1.5, n)
            x[i] = np.concatenate([q, dq, q + rng.normal(0.0, 1e-2, n), dq + rng.normal(0.0, 0.1, n)])
            continue
        q = rng.uniform(-1.0, 1.0, n)
        while corrected and np.linalg.cond(reference.slow(t[i], q, np.zeros(n))["Phi"]) > 1e3:
            q = rng.uniform(-1.0, 1.0, n)
        if family[i] == 4:  # second link stretched: exactly, or within 1e-9..1e-3 rad
            q[1] = 0.0 if rng.random() < 0.5 else rng.choice([-1, 1]) * 10 ** rng.uniform(-9, -3)
        # on the constraint (z ~ 0), at most 10 rad/s, with the deflection the slow law asks for
        A, _, z0, _ = reference.constraint(t[i], q, np.zeros(n))
        dq = np.linalg.pinv(A) @ (-z0)
        dq *= min(1.0, 10.0 / max(np.max(np.abs(dq)), 1e-300))
        dq += rng.normal(0.0, 1e-2, n)
        e_s = reference.slow(t[i], q, dq)["e_s"]
        x[i] = np.concatenate([q, dq, q + (e_s + rng.normal(0.0, 1.0, n)) / K, dq + rng.normal(0.0, 1e-3, n)])
    return t, x, family == 4


def _kept_condition(Phi: np.ndarray, pinv) -> float:
    """Condition number of the part of ``Phi`` its pseudo-inverse inverts.

    Moore-Penrose: the largest over the smallest singular value above the
    cutoff; damped least squares: the largest over max(smallest, damping).
    """
    sv = np.linalg.svd(Phi, compute_uv=False)
    if sv[0] == 0:
        return 1.0
    if pinv.method == "svd":
        return float(sv[0] / sv[sv > pinv.rcond * sv[0]].min())
    return float(sv[0] / max(sv[-1], pinv.damping))


def compare(controller: CompiledController, reference: ReferenceController, t, x, singular,
            tolerance: float = TOLERANCE) -> VerifyResult:
    raw = getattr(controller, "has_raw", False)
    if raw:
        status, u_c, u_raw_c = controller.batch_raw(t, x)
    else:
        status, u_c = controller.batch(t, x)
    limit = np.asarray(reference.arm.torque_limit, dtype=float)  # per joint
    floor = 1e-3 * float(limit.max())
    errors = np.zeros(len(t))
    raw_errors = np.zeros(len(t))
    raw_used = np.zeros(len(t))
    unsaturated = np.zeros(len(t), dtype=bool)
    for i in range(len(t)):
        parts = reference.parts(t[i], x[i])
        u_r = parts["u"]
        scale = max(np.max(np.abs(u_r)), floor)
        errors[i] = np.max(np.abs(u_c[i] - u_r)) / scale
        unsaturated[i] = np.all(np.abs(parts["u_raw"]) < limit)
        if raw:
            raw_scale = max(np.max(np.abs(parts["u_raw"])), floor)
            raw_errors[i] = np.max(np.abs(u_raw_c[i] - parts["u_raw"])) / raw_scale
            cond = _kept_condition(parts["Phi"], reference.pinv)
            raw_used[i] = raw_errors[i] / (tolerance + RAW_COND_FACTOR * np.finfo(float).eps * cond)
    errors[~np.isfinite(errors)] = np.inf
    raw_errors[~np.isfinite(raw_errors)] = np.inf
    raw_used[~np.isfinite(raw_used)] = np.inf
    return VerifyResult(
        task=controller.name,
        samples=len(t),
        singular=int(singular.sum()),
        unsaturated=int(unsaturated.sum()),
        max_error=float(errors.max()),
        max_error_unsaturated=float(errors[unsaturated].max()) if unsaturated.any() else 0.0,
        bad_status=int(np.count_nonzero(status)),
        tolerance=tolerance,
        max_error_raw=float(raw_errors.max()) if raw else None,
        raw_budget_used=float(raw_used.max()) if raw else None,
    )


def verify_controller(config: Config, task: str, controller: CompiledController, samples: int = 10_000,
                      seed: int = 0, tolerance: float | None = None) -> VerifyResult:
    """Compare ``controller`` with the reference for ``task`` at ``samples`` states.

    ``tolerance`` defaults to :data:`TOLERANCE`, or :data:`TOLERANCE_CORRECTED`
    for the corrected fast law.
    """
    reference = ReferenceController(config.arm, config.task(task), config.pinv)
    if tolerance is None:
        tolerance = TOLERANCE_CORRECTED if config.task(task).fast_law == "corrected" else TOLERANCE
    rng = np.random.default_rng([seed, samples, *task.encode()])
    t, x, singular = sample_states(reference, samples, rng)
    return compare(controller, reference, t, x, singular, tolerance)
