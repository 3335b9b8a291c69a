"""Verification of compiled controllers against the independent NumPy reference.

States are drawn in three families: broad random states, states near the slow
manifold (motor deflection close to what the slow law asks for, so that the
torque is mostly below the limit and the comparison is not masked by the
clip), and singular ones (second link angle exactly zero or within 1e-9..1e-3
of it, where the end-effector Jacobian loses rank).

The error measure is ``max_i |u_c,i - u_ref,i| / max(max_i |u_ref,i|, 1e-3 * torque_limit)``:
relative to the torque, with a floor of one thousandth of the limit so that
torques that are almost zero do not divide by almost nothing.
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

    @property
    def passed(self) -> bool:
        return self.bad_status == 0 and self.max_error <= self.tolerance

    def summary(self) -> str:
        flag = "PASS" if self.passed else "FAIL"
        return (f"{flag} {self.task:<12} states={self.samples} singular={self.singular} "
                f"unsaturated={self.unsaturated} max_rel_err={self.max_error:.2e} "
                f"(unsaturated {self.max_error_unsaturated:.2e}, tol {self.tolerance:.0e})")


def sample_states(reference: ReferenceController, count: int, rng: np.random.Generator):
    """Draw ``count`` test states: returns ``(t, x, singular_mask)``."""
    arm = reference.arm
    n = arm.n
    K = np.asarray(arm.stiffness)
    t = rng.uniform(0.0, 20.0, count)
    q = rng.uniform(-np.pi, np.pi, (count, n))
    dq = rng.normal(0.0, 1.5, (count, n))
    family = rng.integers(0, 5, count)  # 0-1 broad, 2-3 near manifold, 4 singular
    singular = np.zeros(count, dtype=bool)
    # The corrected fast law differentiates e_s, whose pseudo-inverse jumps
    # where the rank changes; its finite-difference reference is meaningful
    # only away from such points, so singular states are not drawn for it.
    if reference.task.fast_law == "corrected":
        family[family == 4] = 2
    if n >= 2:
        singular = family == 4
        exact = singular & (rng.random(count) < 0.5)
        q[singular, 1] = rng.choice([-1, 1], singular.sum()) * 10 ** rng.uniform(-9, -3, singular.sum())
        q[exact, 1] = 0.0
    x = np.zeros((count, 4 * n))
    x[:, :n], x[:, n:2 * n] = q, dq
    for i in range(count):
        if family[i] <= 1:
            x[i, 2 * n:3 * n] = q[i] + rng.normal(0.0, 1e-2, n)
            x[i, 3 * n:] = dq[i] + rng.normal(0.0, 0.1, n)
        else:  # on the constraint (z ~ 0) with the deflection the slow law asks for
            if family[i] <= 3:
                q[i] = rng.uniform(-1.0, 1.0, n)
            if n >= 2 and singular[i]:
                q[i, 1] = x[i, 1]
            A, _, z0, _ = reference._task.evaluate(t[i], q[i], np.zeros(n), reference.task.slow.k)
            dq[i] = np.linalg.pinv(A) @ (-z0)
            dq[i] *= min(1.0, 10.0 / max(np.max(np.abs(dq[i])), 1e-300))  # at most 10 rad/s
            dq[i] += rng.normal(0.0, 1e-2, n)
            x[i, :n], x[i, n:2 * n] = q[i], dq[i]
            probe = np.concatenate([q[i], dq[i], q[i], dq[i]])
            e_s = reference.parts(t[i], probe)["u_s"]  # e_s differs from u_s by J q''_s only
            x[i, 2 * n:3 * n] = q[i] + (e_s + rng.normal(0.0, 1.0, n)) / K
            x[i, 3 * n:] = dq[i] + rng.normal(0.0, 1e-3, n)
    return t, x, singular


def compare(controller: CompiledController, reference: ReferenceController, t, x, singular,
            tolerance: float = TOLERANCE) -> VerifyResult:
    status, u_c = controller.batch(t, x)
    limit = reference.arm.torque_limit
    errors = np.zeros(len(t))
    unsaturated = np.zeros(len(t), dtype=bool)
    for i in range(len(t)):
        parts = reference.parts(t[i], x[i])
        u_r = parts["u"]
        scale = max(np.max(np.abs(u_r)), 1e-3 * limit)
        errors[i] = np.max(np.abs(u_c[i] - u_r)) / scale
        unsaturated[i] = np.all(np.abs(parts["u_raw"]) < limit)
    errors[~np.isfinite(errors)] = np.inf
    return VerifyResult(
        task=controller.name,
        samples=len(t),
        singular=int(singular.sum()),
        unsaturated=int(unsaturated.sum()),
        max_error=float(errors.max()),
        max_error_unsaturated=float(errors[unsaturated].max()) if unsaturated.any() else 0.0,
        bad_status=int(np.count_nonzero(status)),
        tolerance=tolerance,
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
