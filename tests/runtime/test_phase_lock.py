"""The phase lock learns the features' arrival phase and places the tick after most of them.

Pure arithmetic on synthetic arrival times: a camera that delivers features at some phase of
the daemon's period with jitter, a schedule that the lock moves. No clocks, no sleeps.
"""

from __future__ import annotations

import numpy as np
import pytest

from rtdom.runtime.config import LoopConfig
from rtdom.runtime.phase import ArrivalPhaseLock

PERIOD_NS = 33_333_333
MARGIN_NS = 500_000


def run_lock(
    phase_ns: float,
    jitter_ns: np.ndarray,
    *,
    slot0_ns: int = 0,
    drift_ns_per_frame: float = 0.0,
    quantile: float = 0.95,
    margin_ns: int = MARGIN_NS,
) -> tuple[ArrivalPhaseLock, np.ndarray, np.ndarray]:
    """Drive the lock like the daemon does: each period one frame arrives (base phase plus
    jitter), the lock observes it and shifts the next slot. Returns the lock, the arrival
    times and the slot starts [ns]."""
    lock = ArrivalPhaseLock(PERIOD_NS, quantile=quantile, margin_ns=margin_ns)
    slot = slot0_ns
    arrivals, slots = [], []
    for k, jitter in enumerate(jitter_ns):
        t_arrive = int(k * PERIOD_NS + phase_ns + k * drift_ns_per_frame + jitter)
        lock.observe(t_arrive)
        slot += PERIOD_NS
        slot += lock.correction_ns(slot)
        arrivals.append(t_arrive)
        slots.append(slot)
    return lock, np.array(arrivals), np.array(slots)


def late_fraction(arrivals: np.ndarray, slots: np.ndarray) -> float:
    """Fraction of frames that arrive after the tick that should take them has started."""
    phase_a = arrivals % PERIOD_NS
    phase_s = slots % PERIOD_NS
    late = (phase_a - phase_s + PERIOD_NS / 2) % PERIOD_NS - PERIOD_NS / 2
    return float(np.mean(late > 0))


@pytest.mark.parametrize("phase_ms", [3.0, 17.0, 32.9])  # 32.9: the spread crosses the boundary
def test_ticks_settle_after_the_chosen_quantile_of_the_arrivals(phase_ms: float) -> None:
    rng = np.random.default_rng(1)
    jitter = rng.exponential(1.5e6, size=900)  # a late tail, as a loaded machine makes
    lock, arrivals, slots = run_lock(phase_ms * 1e6, jitter, slot0_ns=12_000_000)
    settled = slice(300, None)
    frac = late_fraction(arrivals[settled], slots[settled])
    assert 0.01 < frac < 0.10  # about 1 - quantile of the frames arrive after the tick
    # The tick starts the margin after the 95 % point of the arrival phase.
    q95 = (phase_ms * 1e6 + np.quantile(jitter, 0.95)) % PERIOD_NS
    err = (slots[-1] % PERIOD_NS - q95 - MARGIN_NS + PERIOD_NS / 2) % PERIOD_NS - PERIOD_NS / 2
    assert abs(err) < 1.0e6
    assert lock.spread_ns > 0.0


def test_a_fixed_lead_would_miss_the_late_tail_the_learned_phase_catches() -> None:
    """The reason for learning: with a wide arrival spread, a tick placed a fixed 1 ms after
    the typical arrival starts before a third of the frames; the learned phase before ~5 %."""
    rng = np.random.default_rng(2)
    jitter = rng.normal(0.0, 3e6, size=900)
    _, arrivals, slots = run_lock(10e6, jitter)
    learned = late_fraction(arrivals[300:], slots[300:])
    fixed_slots = (np.arange(900) + 1) * PERIOD_NS + 10e6 + 1e6
    fixed = late_fraction(arrivals[300:], fixed_slots[300:])
    assert learned < 0.10 < 0.25 < fixed


def waited_latency_ns(arrivals: np.ndarray, slots: np.ndarray, wait_ns: float) -> np.ndarray:
    """The daemon's read stage: a frame in before the tick waits for the tick start; one that
    comes within ``wait_ns`` after it is taken on arrival; a later one waits for the next
    tick (a period later)."""
    late = (arrivals % PERIOD_NS - slots % PERIOD_NS + PERIOD_NS / 2) % PERIOD_NS - PERIOD_NS / 2
    return np.where(late <= 0, -late, np.where(late <= wait_ns, 0.0, PERIOD_NS - late))


def shipped() -> tuple[float, int, float]:
    """The daemon's shipped phase-lock setting: quantile, lead [ns], frame wait [ns]."""
    loop = LoopConfig()
    return loop.phase_quantile, round(loop.phase_lead_ms * 1e6), loop.feature_wait_ms * 1e6


def test_a_negative_lead_with_a_longer_wait_takes_frames_on_arrival() -> None:
    """The shipped setting (0.95, −3 ms, 7 ms wait) against the one of session 3 (0.95,
    +0.5 ms, 5 ms), on arrivals spread like the 2-core machine's (about 6 ms from p1 to p99):
    a third of the frames are taken the moment they arrive, the rest wait less, and the late
    tail stays inside the wait, so both the typical and the p99 latency drop."""
    quantile, lead_ns, wait_ns = shipped()
    rng = np.random.default_rng(4)
    jitter = rng.normal(0.0, 1.5e6, size=1800)
    _, a_new, s_new = run_lock(12e6, jitter, quantile=quantile, margin_ns=lead_ns)
    _, a_old, s_old = run_lock(12e6, jitter, quantile=0.95, margin_ns=500_000)
    new = waited_latency_ns(a_new[300:], s_new[300:], wait_ns)
    old = waited_latency_ns(a_old[300:], s_old[300:], 5e6)
    assert np.mean(new == 0.0) > 0.25 > 0.05 > np.mean(old == 0.0)
    assert np.percentile(new, 99) < 0.8 * np.percentile(old, 99)
    assert np.percentile(new, 50) < 0.5 * np.percentile(old, 50)


def test_a_few_late_frames_do_not_move_the_ticks_of_all_the_others() -> None:
    """One frame in 150 comes 10 ms late (the simulated camera does this when its physics
    chunk runs long; measured: 4-9 such frames in a 40 s run). With a 90-frame window the
    0.99 quantile is the latest arrival, so each late frame put the tick 7 ms after the
    bulk for 3 s and every other frame waited for it; the shipped 0.95 quantile ignores the
    few and keeps the bulk taken on arrival (session 6's change, measured on recorded runs:
    `tools/phase_replay.py`)."""
    quantile, lead_ns, wait_ns = shipped()
    rng = np.random.default_rng(5)
    jitter = rng.normal(0.0, 0.5e6, size=1800)
    jitter[::150] += 10e6
    _, a_new, s_new = run_lock(12e6, jitter, quantile=quantile, margin_ns=lead_ns)
    _, a_max, s_max = run_lock(12e6, jitter, quantile=0.99, margin_ns=lead_ns)
    new = waited_latency_ns(a_new[300:], s_new[300:], wait_ns)
    old = waited_latency_ns(a_max[300:], s_max[300:], wait_ns)
    assert np.percentile(new, 99) < 2e6 < 6e6 < np.percentile(old, 99)
    assert np.median(new) < 0.5e6 and np.median(old) > 2e6


def test_follows_a_camera_whose_clock_drifts() -> None:
    rng = np.random.default_rng(3)
    jitter = rng.uniform(0.0, 1e6, size=1800)
    # 20 us per frame: the camera's phase walks through 36 ms (more than a period) in 60 s.
    _, arrivals, slots = run_lock(5e6, jitter, drift_ns_per_frame=20_000)
    assert late_fraction(arrivals[300:], slots[300:]) < 0.10


def test_no_correction_before_enough_arrivals_and_each_step_is_bounded() -> None:
    lock = ArrivalPhaseLock(PERIOD_NS, margin_ns=MARGIN_NS, min_samples=10, max_step_ns=500_000)
    for k in range(9):
        lock.observe(k * PERIOD_NS + 16_000_000)
        assert lock.correction_ns(k * PERIOD_NS) == 0
    lock.observe(9 * PERIOD_NS + 16_000_000)
    step = lock.correction_ns(10 * PERIOD_NS)  # slot 16 ms before the arrivals: move later
    assert step == 500_000


@pytest.mark.parametrize(
    "kwargs",
    [
        {"quantile": 0.0},
        {"quantile": 1.5},
        {"margin_ns": -PERIOD_NS // 2},
        {"margin_ns": PERIOD_NS},
        {"window": 1},
        {"min_samples": 200},
        {"gain": 0.0},
    ],
)
def test_bad_parameters_are_refused_by_name(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        ArrivalPhaseLock(PERIOD_NS, **kwargs)  # type: ignore[arg-type]
