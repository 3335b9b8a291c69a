"""The loop engine's loop effects against an independent NumPy sampled loop.

The reference here shares nothing with the compiled engine but the config: the
plant is :func:`fjm_codegen.sim.simulate.numpy_plant` (Newton-Euler in NumPy), the
law is :class:`fjm_codegen.check.reference.ReferenceController` (NumPy, not the
symbolic build), and the loop effects (encoder quantiser, backward-difference
rates, torque rate limiter, torque resolution, clipping, delay line) are
written below from the documented semantics of :mod:`fjm_codegen.sim.loop`. The
NumPy loop has no noise; the noise is checked statistically on its own.
Between samples the plant is integrated by SciPy's DOP853 at ``rtol = 1e-12``,
``atol = 1e-13``.

Tolerances. The engine's own error is the RK4 truncation of its sub-steps: at
the default step (50 us) it reaches 1.2e-5 rad/s on the rates and 7e-8 rad on
the angles over these horizons (the 1 kHz cases), and it shrinks 256-fold with
a 4 times finer step. The full-loop comparisons therefore run the engine at 4
times the default number of sub-steps, where the measured gaps are below
3e-10 rad (angles), 5e-8 rad/s (rates) and 6e-6 N m (commanded torque), and
accept

- angles: ``ANGLE_TOL = 1e-9`` rad, 1/6000 of one LSB of a 20-bit encoder
  (6e-6 rad), so a measurement one LSB off is far outside it;
- rates: ``RATE_TOL = 1e-6`` rad/s, 1/6000 of one LSB of a 20-bit encoder
  differenced at 1 kHz (6e-3 rad/s);
- torques: ``TORQUE_TOL = 1e-4`` N m, 1/5000 of the 0.5 N m torque quantum
  tested.

The engine at its default step is compared too, with its RK4 error as the
tolerance: measured gaps up to 7e-8 rad, 1.2e-5 rad/s and 1.6e-3 N m,
accepted up to ``5e-7`` rad, ``1e-4`` rad/s and ``1e-2`` N m (``*_TOL_RK4``).
Each case must also differ from the bare loop at its rate by more than 100
``RATE_TOL``, so that the effect under test is visible to the comparison.

Quantisation makes the loop discontinuous: a difference of 1e-13 rad could
flip a rounding and the two loops would part. So (1) the measured angles the
engine records are checked exactly against this file's quantiser applied to
the engine's own true angles at the same samples, over long horizons, and (2)
the full trajectories are compared up to the first sample where the two loops'
quantised measurements differ, which must be a genuine tie (the true angle
within ``ANGLE_TOL`` of a rounding boundary) and must not come early. On the
horizons below no rounding flips at all.

Horizons are short (0.02 s at 10 kHz, 0.1 s at 1 kHz: 100-200 samples) because
the NumPy loop costs about 10 ms per sample.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import tomllib

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from fjm_codegen.config import schema as config
from fjm_codegen.check import reference
from fjm_codegen.config.schema import LoopModel
from fjm_codegen.sim.loop import MAX_SUBSTEP
from fjm_codegen.sim.simulate import numpy_plant, simulate

ANGLE_TOL, RATE_TOL, TORQUE_TOL = 1e-9, 1e-6, 1e-4
ANGLE_TOL_RK4, RATE_TOL_RK4, TORQUE_TOL_RK4 = 5e-7, 1e-4, 1e-2
#: A rounding flip between the two loops is accepted only this many samples into the run or later.
MIN_AGREEING_SAMPLES = 50

PAPER = config.load()
ARM = PAPER.arm
N = ARM.n
ANGLES = np.r_[0:N, 2 * N:3 * N]  # q_link, q_motor: the measured channels, in the order of ``meas``
RATES = np.r_[N:2 * N, 3 * N:4 * N]


# ---------------------------------------------------------------- the independent loop


def lsb(bits: int | None) -> float:
    """Encoder quantum, rad: ``2 pi / 2^bits`` (0: exact)."""
    return 0.0 if bits is None else 2.0 * math.pi / 2.0 ** bits


def quantise(angle, bits: int | None) -> np.ndarray:
    """``round(angle / LSB) * LSB`` (exact angles when ``bits`` is None)."""
    angle = np.asarray(angle, dtype=float)
    return angle.copy() if bits is None else np.round(angle / lsb(bits)) * lsb(bits)


def channel_bits(loop: LoopModel) -> list:
    """Bits of each measured channel ``[q_link_1..n, q_motor_1..n]``."""
    return [loop.link_encoder_bits] * N + [loop.motor_encoder_bits] * N


def measure(x, loop: LoopModel) -> np.ndarray:
    """The measured angles ``[q_link, q_motor]`` of state(s) ``x`` (no noise)."""
    x = np.atleast_2d(x)
    return np.column_stack([quantise(x[:, ANGLES[i]], b) for i, b in enumerate(channel_bits(loop))])


def flow(x, torque, period: float) -> np.ndarray:
    """The plant from ``x`` over one period under a constant torque (DOP853, tight tolerances)."""
    sol = solve_ivp(lambda _t, y: numpy_plant(ARM, y, torque), (0.0, period), x, method="DOP853",
                    rtol=1e-12, atol=1e-13)
    assert sol.success
    return sol.y[:, -1]


def actuate(u, last, loop: LoopModel) -> np.ndarray:
    """Commanded torque to drive output: rate limit, then the torque quantum, then the limit."""
    v = np.array(u, dtype=float)
    if loop.torque_rate_limit:
        step = loop.torque_rate_limit / loop.rate
        v = np.clip(v, last - step, last + step)
    if loop.torque_resolution:
        v = np.round(v / loop.torque_resolution) * loop.torque_resolution
    limit = np.asarray(ARM.torque_limit, dtype=float)
    return np.clip(v, -limit, limit)


@functools.lru_cache(maxsize=None)
def numpy_loop(loop: LoopModel, horizon: float, task: str = "ellipse") -> dict:
    """The sampled loop of ``loop`` from rest in NumPy: rows ``t``, ``x``, ``u`` (commanded), ``meas``."""
    law = reference.ReferenceController(ARM, PAPER.task(task), PAPER.pinv)
    period = 1.0 / loop.rate
    samples = int(math.floor(horizon * loop.rate + 1e-9))
    x = np.zeros(4 * N)
    prev, last = None, np.zeros(N)
    line = [np.zeros(N)] * (loop.delay + 1)  # line[d]: the drive output d samples ago
    rows = {"t": [], "x": [], "u": [], "meas": []}
    for k in range(samples + 1):
        t = k * period
        meas = measure(x, loop)[0]
        prev = meas if prev is None else prev
        seen = np.empty(4 * N)
        seen[ANGLES] = meas
        seen[RATES] = x[RATES] if loop.velocity == "measured" else (meas - prev) / period
        prev = meas
        u = law(t, seen)
        for key, value in zip(rows, (t, x.copy(), u, meas)):
            rows[key].append(value)
        if k == samples:
            break
        last = actuate(u, last, loop)
        line = [last] + line[:-1]
        x = flow(x, line[loop.delay], period)
    return {key: np.array(value) for key, value in rows.items()}


def default_substeps(rate: float) -> int:
    return max(1, math.ceil(1.0 / rate / MAX_SUBSTEP - 1e-9))


def engine_run(loop: LoopModel, horizon: float, fine: bool = True, **kwargs):
    """The compiled loop; ``fine``: 4 times the default sub-steps (RK4 error 256 times smaller)."""
    substeps = 4 * default_substeps(loop.rate) if fine else None
    return simulate(PAPER, kwargs.pop("task", "ellipse"), "uk", stateless=True, loop=loop, horizon=horizon, substeps=substeps,
                    **kwargs)


def agreeing_rows(run, ref, loop: LoopModel) -> int:
    """Rows over which the two loops may be compared: up to the first rounding flip, which must be a tie."""
    bits = channel_bits(loop)
    quantised = [i for i, b in enumerate(bits) if b is not None]
    rows = len(ref["t"])
    assert run.x.shape[0] == rows, (run.x.shape, rows)
    if not quantised:
        return rows
    differ = np.any(run.meas[:, quantised] != ref["meas"][:, quantised], axis=1)
    if not differ.any():
        return rows
    k = int(np.argmax(differ))
    for i in quantised:
        if run.meas[k, i] != ref["meas"][k, i]:
            q = run.x[k, ANGLES[i]] / lsb(bits[i])
            gap = abs(abs(q - math.floor(q)) - 0.5) * lsb(bits[i])
            assert gap < ANGLE_TOL, f"row {k}, channel {i}: the loops measure differently {gap:.3g} rad from a tie"
    assert k >= MIN_AGREEING_SAMPLES, f"a rounding tie at sample {k}: choose another horizon"
    return k + 1  # the states at row k still agree; the torques from row k on may not


def assert_same_loop(run, ref, loop: LoopModel, tols=(ANGLE_TOL, RATE_TOL, TORQUE_TOL)) -> None:
    rows = agreeing_rows(run, ref, loop)
    np.testing.assert_allclose(run.t[:rows], ref["t"][:rows], rtol=0, atol=1e-15)
    gaps = {
        "angles": (np.max(np.abs(run.x[:rows, ANGLES] - ref["x"][:rows, ANGLES])), tols[0]),
        "rates": (np.max(np.abs(run.x[:rows, RATES] - ref["x"][:rows, RATES])), tols[1]),
        "torques": (np.max(np.abs(run.u[:rows - 1] - ref["u"][:rows - 1])), tols[2]),
    }
    bad = {k: v for k, v in gaps.items() if not v[0] <= v[1]}
    assert not bad, f"{loop.describe()}: gap > tolerance: {bad}"


# ---------------------------------------------------------------- the cases

def loop(rate=10_000.0, **kwargs) -> LoopModel:
    return LoopModel(name="test", rate=rate, **kwargs)


CASES = {
    "delay_0": loop(),
    "delay_1": loop(delay=1),
    "delay_2": loop(1000.0, delay=2),
    "link_17_bit": loop(link_encoder_bits=17),
    "link_20_bit": loop(link_encoder_bits=20),
    "motor_17_bit": loop(motor_encoder_bits=17),
    "motor_20_bit": loop(motor_encoder_bits=20),
    "velocity_estimated": loop(velocity="estimated"),
    "velocity_estimated_1khz": loop(1000.0, velocity="estimated"),
    "torque_rate_limit": loop(torque_rate_limit=2e5),  # 20 N m per sample; the law asks for up to 2000
    "torque_resolution": loop(torque_resolution=0.5),
    "rate_limit_and_resolution": loop(1000.0, torque_rate_limit=1.234e5, torque_resolution=2.0),
    "fci": PAPER.loop("fci"),
    "mcu": PAPER.loop("mcu"),
}


def horizon_of(lp: LoopModel) -> float:
    return 0.02 if lp.rate > 5000 else 0.1


@pytest.mark.parametrize("name", list(CASES))
def test_engine_matches_the_numpy_loop(name):
    lp = CASES[name]
    horizon = horizon_of(lp)
    ref = numpy_loop(lp, horizon)
    fine = engine_run(lp, horizon)
    assert not fine.diverged and fine.x.shape == (round(horizon * lp.rate) + 1, 4 * N)
    assert_same_loop(fine, ref, lp)
    default = engine_run(lp, horizon, fine=False)
    assert_same_loop(default, ref, lp, (ANGLE_TOL_RK4, RATE_TOL_RK4, TORQUE_TOL_RK4))
    if name != "delay_0":
        # the effect is visible: the loop without it (same rate) is far outside the tolerances
        bare = engine_run(loop(lp.rate), horizon)
        effect = np.max(np.abs(bare.x[:, RATES] - ref["x"][:, RATES]))
        assert effect > 100 * RATE_TOL, (name, effect)


def test_rate_limit_binds_and_resolution_rounds():
    """The cases above exercise the limiter and the quantum: the NumPy drive output shows both.

    The step (123.4 N m per sample) is not a multiple of the quantum (2 N m), so
    limiting before rounding (the documented order, which the engine matches
    above) and rounding before limiting give different loops. In that order the
    output can move by up to step + quantum / 2 per sample.
    """
    lp = CASES["rate_limit_and_resolution"]
    ref = numpy_loop(lp, horizon_of(lp))
    last, outs = np.zeros(N), []
    for u in ref["u"][:-1]:
        last = actuate(u, last, lp)
        outs.append(last)
    outs = np.array(outs)
    step = lp.torque_rate_limit / lp.rate
    moves = np.abs(np.diff(outs, axis=0))
    assert np.max(moves) <= step + lp.torque_resolution / 2 + 1e-9
    assert np.count_nonzero(np.abs(moves - step) < 1.0) > 0.5 * len(moves)  # the limiter binds most of the time
    assert np.max(np.abs(np.diff(ref["u"], axis=0))) > 10 * step  # the law asks for more than the drive gives
    np.testing.assert_allclose(outs / lp.torque_resolution, np.round(outs / lp.torque_resolution), atol=1e-9)


# ---------------------------------------------------------------- the measured angles, exactly


@pytest.mark.parametrize("name", ["link_17_bit", "link_20_bit", "motor_17_bit", "motor_20_bit", "fci", "mcu"])
def test_measured_angles_are_the_quantised_true_angles(name):
    # the engine's records over 0.5 s (5000 samples at 10 kHz): meas must be this file's quantiser of
    # the engine's own true angles at the same sample, bit for bit
    lp = CASES[name]
    run = engine_run(lp, 0.5, fine=False)
    np.testing.assert_array_equal(run.meas, measure(run.x, lp))
    for i, bits in enumerate(channel_bits(lp)):
        err = run.meas[:, i] - run.x[:, ANGLES[i]]
        if bits is None:
            assert not err.any()
        else:
            assert np.max(np.abs(err)) <= lsb(bits) / 2 * (1 + 1e-9)
            assert np.max(np.abs(err)) > lsb(bits) / 4  # the angle really moved across many quanta


def test_estimated_rates_are_zero_at_the_first_sample():
    # from a moving start the first estimate has no previous sample: both rates are taken as zero
    x0 = np.array([0.05, -0.05, 0.5, -0.3, 0.05, -0.05, 0.4, -0.2])
    law = reference.ReferenceController(ARM, PAPER.task("ellipse"), PAPER.pinv)
    est = engine_run(loop(velocity="estimated"), 0.001, x0=x0)
    meas = engine_run(loop(), 0.001, x0=x0)
    at_rest = x0.copy()
    at_rest[RATES] = 0.0
    np.testing.assert_allclose(est.u[0], law(0.0, at_rest), rtol=0, atol=TORQUE_TOL)
    np.testing.assert_allclose(meas.u[0], law(0.0, x0), rtol=0, atol=TORQUE_TOL)
    assert np.max(np.abs(est.u[0] - meas.u[0])) > 1.0
    # and from the second sample on, backward differences of the measured angles
    period = 1e-4
    seen = np.empty(4 * N)
    seen[ANGLES] = est.x[1, ANGLES]
    seen[RATES] = (est.x[1, ANGLES] - est.x[0, ANGLES]) / period
    np.testing.assert_allclose(est.u[1], law(period, seen), rtol=0, atol=TORQUE_TOL)


# ---------------------------------------------------------------- the delay


@pytest.mark.parametrize("delay", [0, 1, 2])
def test_delay_shifts_the_applied_torque(delay):
    """Each period of the engine's own trajectory is the plant under the torque commanded ``delay`` samples before.

    One period from the engine's recorded state under the engine's recorded
    command ``u[k - delay]`` (zero before the first) must land on the next
    recorded state within ``RATE_TOL`` (the engine's RK4 error over one period
    at the default step is about 1e-9 rad/s); the other shifts must miss.
    """
    lp = loop(delay=delay)
    run = engine_run(lp, 0.006, fine=False)
    period = 1.0 / lp.rate
    # from rest at the hanging equilibrium, nothing moves until the first torque arrives
    assert not run.x[:delay + 1].any()
    assert np.max(np.abs(run.x[delay + 1])) > 0
    misses = {}
    for shift in (0, 1, 2):
        gaps = []
        for k in range(run.x.shape[0] - 1):
            applied = run.u[k - shift] if k >= shift else np.zeros(N)
            gaps.append(np.max(np.abs(flow(run.x[k], applied, period) - run.x[k + 1])))
        misses[shift] = max(gaps)
    assert misses[delay] < RATE_TOL, misses
    assert all(misses[s] > 1e3 * RATE_TOL for s in misses if s != delay), misses


# ---------------------------------------------------------------- noise


def held_arm() -> config.Config:
    """The paper's arm holding the hanging pose (an equilibrium): the angle task with q_d = 0."""
    text = config.preset_path("paper").read_text(encoding="utf-8")
    assert 'q_d  = ["0.2", "0.3"]' in text
    return config.from_dict(tomllib.loads(text.replace('q_d  = ["0.2", "0.3"]', 'q_d  = ["0", "0"]')))


NOISE = 1e-4


@functools.lru_cache(maxsize=None)
def noisy_run(seed: int, bits: int | None = None):
    lp = loop(noise=NOISE, seed=seed, link_encoder_bits=bits, motor_encoder_bits=bits)
    return simulate(held_arm(), "angle", "uk", stateless=True, loop=lp, horizon=0.5)


def test_noise_is_deterministic_for_a_seed_and_changes_with_it():
    a, b = noisy_run(7), noisy_run(7)
    fresh = simulate(held_arm(), "angle", "uk", stateless=True, loop=loop(noise=NOISE, seed=7), horizon=0.5)
    for r in (b, fresh):
        np.testing.assert_array_equal(r.meas, a.meas)
        np.testing.assert_array_equal(r.x, a.x)
        np.testing.assert_array_equal(r.u, a.u)
    other = noisy_run(8)
    na, no = a.meas - a.x[:, ANGLES], other.meas - other.x[:, ANGLES]
    assert np.count_nonzero(na == no) == 0
    # two seeds give unrelated sequences: correlation within 5 standard errors of zero
    corr = np.corrcoef(na.ravel(), no.ravel())[0, 1]
    assert abs(corr) < 5 / math.sqrt(na.size), corr
    # without noise the seed changes nothing
    quiet = [simulate(PAPER, "ellipse", "uk", stateless=True, loop=loop(seed=s), horizon=0.01) for s in (0, 12345)]
    np.testing.assert_array_equal(quiet[0].x, quiet[1].x)


def test_noise_statistics_on_a_held_arm():
    """White Gaussian noise of standard deviation ``noise`` on each measured angle.

    With exact encoders the noise of each sample is ``meas - true angle``
    exactly. 5001 samples per channel: the sample standard deviation has a
    relative standard error of 1/sqrt(2 N) = 1%, so 5% is 5 standard errors;
    mean, lag-1 autocorrelation and cross-correlations are checked to 5
    standard errors of zero, the kurtosis to 5 standard errors (sqrt(24/N))
    of 3.
    """
    run = noisy_run(3)
    assert not run.diverged
    noise = run.meas - run.x[:, ANGLES]
    count = noise.shape[0]
    assert count == 5001
    se = 1 / math.sqrt(count)
    for i in range(2 * N):
        v = noise[:, i]
        assert abs(np.std(v, ddof=1) / NOISE - 1) < 5 * se / math.sqrt(2), (i, np.std(v, ddof=1))
        assert abs(np.mean(v)) < 5 * NOISE * se, (i, np.mean(v))
        assert abs(np.corrcoef(v[:-1], v[1:])[0, 1]) < 5 * se, i
        kurtosis = np.mean((v - v.mean()) ** 4) / np.var(v) ** 2
        assert abs(kurtosis - 3) < 5 * math.sqrt(24 / count), (i, kurtosis)
    cross = np.corrcoef(noise.T)[np.triu_indices(2 * N, 1)]
    assert np.max(np.abs(cross)) < 5 * se, cross
    # the arm is held: the law answers the noise, but the arm stays within a few noise widths of the pose
    assert np.max(np.abs(run.x[:, ANGLES])) < 10 * NOISE


def test_noise_comes_before_the_encoder():
    # 17-bit encoders (LSB 4.8e-5 rad, half the noise): the measurements lie on the encoder grid and
    # scatter by sqrt(noise^2 + LSB^2 / 12), the noise plus the quantisation error of a random angle
    run = noisy_run(3, 17)
    q = lsb(17)
    np.testing.assert_allclose(run.meas / q, np.round(run.meas / q), rtol=0, atol=1e-6)
    expected = math.sqrt(NOISE ** 2 + q ** 2 / 12)
    spread = np.std(run.meas - run.x[:, ANGLES], axis=0, ddof=1)
    assert np.all(np.abs(spread / expected - 1) < 0.05), spread / expected


# ---------------------------------------------------------------- the preset's loops


def test_ideal_loop_is_a_bare_rate_run_bit_for_bit():
    ideal = simulate(PAPER, "ellipse", "uk", stateless=True, loop="ideal", horizon=0.5)
    bare = simulate(PAPER, "ellipse", "uk", rate=10_000, horizon=0.5)
    assert PAPER.loop("ideal").ideal and ideal.rate == bare.rate == 10_000
    for field in ("t", "x", "u", "meas", "error", "task_error", "status"):
        np.testing.assert_array_equal(getattr(ideal, field), getattr(bare, field), err_msg=field)
    assert ideal.metrics == bare.metrics and ideal.verdict == bare.verdict
    np.testing.assert_array_equal(ideal.meas, ideal.x[:, ANGLES])


def prefix(run, rows):
    return dataclasses.replace(run, t=run.t[:rows], x=run.x[:rows], u=run.u[:rows], meas=run.meas[:rows])


def test_paper_ellipse_diverges_in_fci_and_is_ok_in_ideal():
    # the 1 kHz loop with one sample of delay and differenced 20-bit angles diverges at about 0.8 s
    fci = simulate(PAPER, "ellipse", "uk", stateless=True, loop="fci", horizon=2.0)
    ideal = simulate(PAPER, "ellipse", "uk", stateless=True, loop="ideal", horizon=2.0)
    assert fci.verdict == "diverged", fci.verdict
    assert 0.6 < fci.diverged_at < 1.0, fci.diverged_at
    assert ideal.verdict == "ok", ideal.verdict
    assert not ideal.diverged
    # the blow-up is the loop's, not the engine's: before it the NumPy loop follows the same path
    lp = PAPER.loop("fci")
    ref = numpy_loop(lp, horizon_of(lp))
    assert_same_loop(prefix(fci, len(ref["t"])), ref, lp, (ANGLE_TOL_RK4, RATE_TOL_RK4, TORQUE_TOL_RK4))
