"""The steady Kalman gain of a stateful controller's estimator, written out for the tests from SciPy's Riccati
solver and the controller's own step function (not from ``fjm_codegen.law.estimator.design``); and the preset
with keys added to its ``[loop.fci]``, generated for that loop, as the estimator's tests write it."""
from __future__ import annotations

import casadi as ca
import numpy as np
from scipy.linalg import solve_discrete_are

from fjm_codegen.law.estimator import _link_input, step_function

_FCI_END = 'velocity = "estimated"\n\n[loop.mcu]'


def fci_config(tmp_path, name: str, lines: str):
    """The paper preset with ``lines`` (TOML, newline-terminated) added to ``[loop.fci]``, written to ``tmp_path``."""
    from fjm_codegen.config.schema import preset_path

    text = preset_path("paper").read_text(encoding="utf-8")
    assert text.count(_FCI_END) == 1
    path = tmp_path / f"{name}.toml"
    path.write_text(text.replace(_FCI_END, f'velocity = "estimated"\n{lines}\n[loop.mcu]', 1), encoding="utf-8")
    return path


def fci_header(tmp_path, path) -> str:
    """``generate --loop fci`` of the ellipse in ``path``: the header's text."""
    from fjm_codegen.cli import main as cli

    assert cli.main(["generate", "--config", str(path), "--task", "ellipse", "--loop", "fci",
                     "--out", str(tmp_path / "gen")]) == 0
    return (tmp_path / "gen" / "ellipse" / "fjm_ellipse.h").read_text()


def kalman_gain(arm, loop, pose, disturbance_noise: float | None = None) -> np.ndarray:
    """``L`` for ``loop`` linearised at rest in ``pose``: a white torque of ``loop.process_noise`` N m on every
    link and motor, the encoders' ``LSB^2 / 12 + noise^2``; with ``disturbance_noise`` (the design's ``q_d``) the
    2n random-walk disturbances too, the motor side's intensity ``loop.motor_disturbance_scale`` times it."""
    n, T = arm.n, 1.0 / loop.rate
    extra = 2 * n if disturbance_noise is not None else 0
    phi = step_function(arm, T, 1, disturbance=disturbance_noise is not None)
    x, a = ca.SX.sym("x", 4 * n + extra), ca.SX.sym("a", n)
    x0 = np.zeros(4 * n + extra)
    x0[:n], x0[2 * n:3 * n] = pose, pose
    A = np.array(ca.Function("A", [x, a], [ca.jacobian(phi(x, a), x)])(x0, np.zeros(n)))
    Ba = np.array(ca.Function("B", [x, a], [ca.jacobian(phi(x, a), a)])(x0, np.zeros(n)))
    G = np.hstack([Ba[:4 * n], _link_input(arm, T, 1, pose)])  # a link torque: the period's response to it
    Q = np.zeros((4 * n + extra, 4 * n + extra))
    Q[:4 * n, :4 * n] = loop.process_noise ** 2 * T * G @ G.T + 1e-18 * np.eye(4 * n)
    if extra:
        Q[4 * n:, 4 * n:] = disturbance_noise * T * np.diag([1.0] * n + [loop.motor_disturbance_scale] * n)
    C = np.zeros((2 * n, 4 * n + extra))
    C[np.arange(2 * n), list(range(n)) + list(range(2 * n, 3 * n))] = 1.0
    R = np.diag([loop.lsb("link") ** 2 / 12 + loop.noise ** 2] * n
                + [loop.lsb("motor") ** 2 / 12 + loop.noise ** 2] * n)
    P = solve_discrete_are(A.T, C.T, Q, R)
    return P @ C.T @ np.linalg.inv(C @ P @ C.T + R)
