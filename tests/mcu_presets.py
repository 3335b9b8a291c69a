"""The paper preset with other ``ellipse`` gains and ``[loop.mcu]`` keys: the configs of the ``mcu`` tests.

The preset's text is edited, not rebuilt, so that everything else in it (arm, pinv, uncertainty) stays the
preset's; the fragments replaced must each occur exactly once in it.
"""

from __future__ import annotations

from fjm_codegen.config.schema import load, preset_path
from fjm_codegen.design.robust_options import StartShaping

#: The preset's ellipse gains and its ``[loop.mcu]`` table, as written there.
ELLIPSE = '''x_d  = "0.3*sin(t)"
y_d  = "-0.6*cos(t)"
slow = { k = 5.0, C1 = -20.0 }
fast = { k = 10.0, C1 = -100.0 }'''
MCU = '''[loop.mcu]                  # a joint-drive MCU at 10 kHz: 17-bit encoders, no rate sensors
rate = 10000.0
delay = 1
link_encoder_bits = 17
motor_encoder_bits = 17
velocity = "estimated"'''


def mcu_config(tmp_path, name: str, gains: tuple[float, float, float, float], loop: str,
               fast_law: str | None = None):
    """The preset with the ellipse's gains ``(k, C1, fast k, fast C1)`` (and ``fast_law`` when given) and
    ``loop`` (TOML lines) added to ``[loop.mcu]``, written to ``tmp_path / name.toml`` and loaded, start-up
    shaped as the robust tuner's."""
    text = preset_path("paper").read_text(encoding="utf-8")
    assert text.count(ELLIPSE) == 1 and text.count(MCU) == 1
    k, c1, fk, fc1 = gains
    ellipse = ELLIPSE.split("\nslow")[0] + f"\nslow = {{ k = {k!r}, C1 = {c1!r} }}\nfast = {{ k = {fk!r}, C1 = {fc1!r} }}"
    if fast_law is not None:
        ellipse += f'\nfast_law = "{fast_law}"'
    path = tmp_path / f"{name}.toml"
    path.write_text(text.replace(ELLIPSE, ellipse).replace(MCU, MCU + ("\n" + loop if loop else "")),
                    encoding="utf-8")
    cfg = load(path)
    return StartShaping.of(cfg.task("ellipse"), cfg.pinv).apply(cfg, "ellipse")


def batch_errors(cfg, theta, seeds=None, noise=0.0, loop: str = "mcu"):
    """Steady errors (m; inf where a run diverged) and error-status counts of the ellipse at ``cfg``'s gains on
    the plants ``theta``, 10 s each: the compiled stateful C on the batch loop engine, gains as run-time inputs."""
    import numpy as np

    from fjm_codegen.design.closed_loop import METRICS
    from fjm_codegen.design.sweep import evaluate_points
    from fjm_codegen.sim.scenario import Scenario

    task = cfg.task("ellipse")
    gains = [task.slow.k, task.slow.C1, task.fast.k, task.fast.C1]
    sc = Scenario.of(cfg, "ellipse", loop=loop, horizon=10.0)
    m, div = evaluate_points(sc, np.tile(gains, (len(theta), 1)), theta, seeds=seeds, encoder_noise=noise,
                             progress=False)
    return np.where(div, np.inf, m[:, METRICS.index("error_steady")]), m[:, METRICS.index("bad_status")]
