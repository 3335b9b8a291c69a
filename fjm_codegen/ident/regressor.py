"""The identification regressor of the flexible-joint arm, by CasADi AD from the symbolic model.

The equations, per joint, with ``d = q_m - q`` (deflection) and ``d' = q_m' - q'``:

- motor: ``J q_m'' + K d + D_j d' + b_v q_m' + f_c tanh(q_m' / s) = u``;
- link:  ``D(q) q'' + C(q, q') q' + G(q) - K d - D_j d' = 0``.

Both are linear in the parameters. The link side is linear in each link's
standard parameters ``m_i``, ``h_i = m_i c_i`` (first moment) and
``Io_i = I_i + m_i c_i^2`` (inertia about the joint): :func:`link_torque` builds
``D q'' + C q' + G`` with :func:`fjm_codegen.model.planar.derive` on an arm whose
mass, centre of mass and inertia are written through them
(``c = h / m``, ``I = Io - h^2 / m``), and the regressor is its Jacobian with
respect to them, taken by AD. Not all of them act on the motion: numerically
(:func:`base_parameters`) the standard parameters are reduced to a set of base
parameters, the combinations the data can determine. For a planar chain they
are ``Io_i + l_i^2 (m_{i+1} + ... + m_n)`` and ``h_i + l_i (m_{i+1} + ... + m_n)``;
for the two-link arm ``m1 c1^2 + I1 + m2 l1^2``, ``m1 c1 + m2 l1`` (times g in G),
``m2 c2^2 + I2`` and ``m2 c2`` (which with l1 known gives ``m2 l1 c2``). The masses
on their own are not determined.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import casadi as ca
import numpy as np

from fjm_codegen.config.schema import Arm
from fjm_codegen.model.base_parameters import (  # noqa: F401 (part of this module's API)
    BaseParameters,
    _key,
    _link_jacobian,
    base_parameters,
    link_torque,
    standard_names,
    standard_parameters,
)

#: Per-joint parameter groups beyond the link's inertial ones, in order, with units.
JOINT_GROUPS = (("motor_inertia", "J", "kg m^2"), ("stiffness", "K", "N m/rad"),
                ("joint_damping", "d_j", "N m s/rad"), ("motor_viscous", "b_v", "N m s/rad"),
                ("motor_coulomb", "f_c", "N m"))


@dataclass(frozen=True)
class Layout:
    """Names, units and order of the identified parameters ``theta``.

    ``theta = [beta (base parameters), J, K, d_j, b_v, f_c]`` (one per joint each
    for the last five).
    """

    base: BaseParameters
    n: int

    @property
    def n_base(self) -> int:
        return len(self.base.independent)

    @property
    def size(self) -> int:
        return self.n_base + len(JOINT_GROUPS) * self.n

    def names(self) -> list[str]:
        out = list(self.base.names)
        for _, short, _ in JOINT_GROUPS:
            out += [f"{short}{i + 1}" for i in range(self.n)]
        return out

    def units(self) -> list[str]:
        out = list(self.base.units)
        for _, _, unit in JOINT_GROUPS:
            out += [unit] * self.n
        return out

    def group(self, key: str) -> slice:
        """Slice of ``theta`` holding the per-joint group ``key`` (an :data:`JOINT_GROUPS` key)."""
        k = [g[0] for g in JOINT_GROUPS].index(key)
        start = self.n_base + k * self.n
        return slice(start, start + self.n)

    def of(self, arm: Arm) -> np.ndarray:
        """``theta`` of ``arm``."""
        parts = [self.base.of(standard_parameters(arm))]
        parts += [np.asarray(getattr(arm, key), dtype=float) for key, _, _ in JOINT_GROUPS]
        return np.concatenate(parts)


def layout(arm: Arm) -> Layout:
    return Layout(base=base_parameters(arm), n=arm.n)


@functools.lru_cache(maxsize=8)
def _stacked_cached(key, smoothing: float) -> ca.Function:
    n, length, gravity = key
    arm = Arm(mass=(1.0,) * n, length=length, com=tuple(0.5 * v for v in length), inertia=(1.0,) * n,
              motor_inertia=(1.0,) * n, stiffness=(1.0,) * n, gravity=gravity)
    lay = layout(arm)
    base = lay.base
    q, dq, ddq = (ca.SX.sym(s, n) for s in ("q", "dq", "ddq"))
    qm, dqm, ddqm = (ca.SX.sym(s, n) for s in ("qm", "dqm", "ddqm"))
    u = ca.SX.sym("u", n)
    pi = ca.SX.sym("pi", 3 * n)
    J, K, Dj, Bv, Fc = (ca.SX.sym(s, n) for s in ("J", "K", "Dj", "Bv", "Fc"))
    d, dd = qm - q, dqm - dq
    motor = J * ddqm + K * d + Dj * dd + Bv * dqm + Fc * ca.tanh(dqm / smoothing) - u
    link = link_torque(arm)(q, dq, ddq, pi) - K * d - Dj * dd
    residual = ca.vertcat(motor, link)
    theta_std = ca.vertcat(pi, J, K, Dj, Bv, Fc)
    Y_std = ca.jacobian(residual, theta_std)  # residual = Y_std theta_std - [u; 0]
    # the link part is linear in pi: evaluate its Jacobian at any pi with m != 0
    Y_std = ca.substitute(Y_std, pi, ca.DM(standard_parameters(arm)))
    cols = list(base.independent) + list(range(3 * n, 3 * n + 5 * n))
    Y_b = Y_std[:, cols]
    # the dependent standard columns are already folded in: Y_std[:, dep] = Y_std[:, indep] K_d
    rhs = ca.vertcat(u, ca.SX.zeros(n))
    signals = ca.vertcat(q, dq, ddq, qm, dqm, ddqm, u)
    return ca.Function("regressor", [signals], [Y_b, rhs], ["signals"], ["Y", "y"])


def stacked(arm: Arm, signals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The stacked regressor ``Y theta = y`` at ``N`` samples.

    ``signals`` is (N, 7n): ``q, q', q'', q_m, q_m', q_m'', u``. Rows come per
    sample: n motor equations, then n link equations; ``theta`` is in the order
    of :class:`Layout`.
    """
    f = _stacked_cached(_key(arm), float(arm.coulomb_smoothing))
    signals = np.asarray(signals, dtype=float)
    N, n = signals.shape[0], arm.n
    fm = f.map(N)
    Y, y = fm(signals.T)
    Y = np.array(Y).reshape(2 * n, N, -1).transpose(1, 0, 2).reshape(N * 2 * n, -1)
    y = np.array(y).T.reshape(-1)
    return Y, y


def stacked_function(arm: Arm) -> ca.Function:
    """The CasADi Function ``signals (7n) -> (Y (2n x p), y (2n))`` of one sample (see :func:`stacked`)."""
    return _stacked_cached(_key(arm), float(arm.coulomb_smoothing))
