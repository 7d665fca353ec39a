"""LoopClock: absolute schedule, skip-on-overrun, throttled warnings, sim and hardware pacing."""

from __future__ import annotations

import logging
import time

import pytest

from rtdom.runtime.clock import ClockMode, FakeTime, LoopClock
from rtdom.runtime.config import LoopConfig

MS = 1_000_000  # ns
PERIOD_NS = 10 * MS


def wall_clock(ft: FakeTime, spin_ns: int = 0) -> LoopClock:
    return LoopClock(
        ClockMode.WALL_PERIODIC, PERIOD_NS * 1e-9, now_ns=ft.now_ns, sleep=ft.sleep, spin_ns=spin_ns
    )


def test_first_tick_is_slot_zero_and_starts_immediately() -> None:
    ft = FakeTime(start_ns=5 * MS)
    clock = wall_clock(ft)
    info = clock.tick()
    assert (info.index, info.slot, info.missed, info.dt_ns) == (0, 0, 0, 0)
    assert info.scheduled_ns == info.start_ns == 5 * MS
    assert ft.sleeps_s == []


def test_wall_schedule_is_absolute_with_varying_work_and_late_wakeups() -> None:
    ft = FakeTime(start_ns=0)
    oversleep_ns = 150_000  # every sleep wakes 0.15 ms late

    def late_sleep(s: float) -> None:
        ft.sleep(s)
        ft.advance(oversleep_ns)

    clock = LoopClock(ClockMode.WALL_PERIODIC, 0.01, now_ns=ft.now_ns, sleep=late_sleep, spin_ns=0)
    work_ns = [3 * MS, 7 * MS, 1 * MS, 9 * MS, 0]
    t0 = clock.tick().start_ns
    for k in range(1, 200):
        ft.advance(work_ns[k % len(work_ns)])
        info = clock.tick()
        assert info.slot == k
        assert info.scheduled_ns == t0 + k * PERIOD_NS  # the schedule never drifts
        assert info.jitter_ns == oversleep_ns  # lateness does not accumulate
        assert info.missed == 0
    assert clock.overruns == 0


def test_overrun_counts_and_skips_missed_cycles_without_catch_up_burst() -> None:
    ft = FakeTime(start_ns=0)
    clock = wall_clock(ft)
    clock.tick()  # slot 0 at t = 0
    ft.advance(2 * MS)
    assert clock.tick().slot == 1
    ft.advance(25 * MS)  # slot 1's work ends at 35 ms: slots 2 (20 ms) and 3 (30 ms) passed
    info = clock.tick()
    assert info.missed == 2
    assert info.slot == 4
    assert info.scheduled_ns == 40 * MS
    assert info.start_ns == 40 * MS  # waited for the next future slot, not started late
    assert (clock.overruns, clock.missed_cycles) == (1, 2)
    # No burst: the next tick is exactly one period later.
    ft.advance(1 * MS)
    nxt = clock.tick()
    assert (nxt.slot, nxt.missed, nxt.dt_ns) == (5, 0, PERIOD_NS)


def test_work_ending_exactly_on_the_next_slot_is_not_an_overrun() -> None:
    ft = FakeTime(start_ns=0)
    clock = wall_clock(ft)
    clock.tick()
    ft.advance(PERIOD_NS)
    assert clock.tick().missed == 0
    ft.advance(PERIOD_NS + 1)
    info = clock.tick()
    assert (info.missed, info.slot) == (1, 3)


def test_overrun_warnings_are_throttled_to_one_per_second(
    caplog: pytest.LogCaptureFixture,
) -> None:
    ft = FakeTime(start_ns=0)
    clock = wall_clock(ft)
    clock.tick()
    with caplog.at_level(logging.WARNING, logger="rtdom.runtime.clock"):
        # Every tick's work takes 15 ms at a 10 ms period: one overrun per tick,
        # for 2.5 s of fake time.
        while ft.t_ns < 2_500 * MS:
            ft.advance(15 * MS)
            clock.tick()
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert clock.overruns > 100
    assert len(warnings) == 3  # at ~0 s, ~1 s, ~2 s
    assert "missed cycles: 1" in warnings[0].getMessage()
    # Later warnings report what the throttle suppressed, so nothing is hidden.
    assert "overruns and" in warnings[1].getMessage()
    assert "since the last warning" in warnings[1].getMessage()


def test_spin_wait_sleeps_coarse_then_spins_to_the_slot() -> None:
    ft = FakeTime(start_ns=0, auto_advance_ns=10_000)  # each now_ns() read costs 10 us
    clock = wall_clock(ft, spin_ns=200_000)
    clock.tick()
    ft.advance(1 * MS)
    info = clock.tick()
    assert info.start_ns >= info.scheduled_ns == PERIOD_NS
    assert info.jitter_ns <= 20_000  # woke within two reads of the slot
    # The coarse sleep stopped ~200 us short of the slot; spinning did the rest.
    assert len(ft.sleeps_s) == 1
    assert ft.sleeps_s[0] == pytest.approx((PERIOD_NS - 1 * MS - 200_000 - 20_000) * 1e-9, abs=2e-5)


def test_sim_stepped_is_deterministic_and_never_sleeps() -> None:
    def no_sleep(_: float) -> None:
        raise AssertionError("sim-stepped clock must not sleep")

    def run() -> list[tuple[int, int, int, int]]:
        world_steps_from_ns: list[int] = []
        clock = LoopClock(
            ClockMode.SIM_STEPPED,
            1 / 30,
            pace=lambda: world_steps_from_ns.append(clock.now_ns()),
            sleep=no_sleep,
            now_ns=lambda: 0,
            sim_start_ns=0,
        )
        out = []
        for _ in range(50):
            info = clock.tick()
            out.append((info.index, info.scheduled_ns, info.dt_ns, clock.now_ns()))
        # Lockstep: the world stepped between ticks, each time from the previous slot.
        period = round(1e9 / 30)
        assert world_steps_from_ns == [k * period for k in range(49)]
        return out

    a, b = run(), run()
    assert a == b
    period = round(1e9 / 30)
    assert [s for _, s, _, _ in a] == [k * period for k in range(50)]
    assert all(now == s for _, s, _, now in a)


def test_hardware_clocked_is_paced_by_the_blocking_read() -> None:
    ft = FakeTime(start_ns=0)
    gaps_ns = iter([0, 4 * MS, 4 * MS, 8 * MS, 4 * MS, 12 * MS])
    reads = iter(range(100))

    def read() -> int:
        ft.advance(next(gaps_ns))  # the robot's next message arrives after this gap
        return next(reads)

    clock = LoopClock(ClockMode.HARDWARE_CLOCKED, 0.004, pace=read, now_ns=ft.now_ns)
    infos = [
        (i.index, i.start_ns, i.dt_ns, i.missed, i.result) for i in (clock.tick() for _ in range(6))
    ]
    assert [x[1] for x in infos] == [0, 4 * MS, 8 * MS, 16 * MS, 20 * MS, 32 * MS]
    assert [x[2] for x in infos] == [0, 4 * MS, 4 * MS, 8 * MS, 4 * MS, 12 * MS]
    assert [x[3] for x in infos] == [0, 0, 0, 1, 0, 2]  # skipped robot cycles counted
    assert [x[4] for x in infos] == [0, 1, 2, 3, 4, 5]  # the read's value is handed over
    assert (clock.overruns, clock.missed_cycles) == (2, 3)


def test_restart_reanchors_the_schedule() -> None:
    ft = FakeTime(start_ns=0)
    clock = wall_clock(ft)
    clock.tick()
    ft.advance(5_000 * MS)  # paused for 5 s
    clock.start()
    info = clock.tick()
    assert (info.index, info.slot, info.missed) == (0, 0, 0)
    assert clock.overruns == 0


def test_from_config_and_argument_checks() -> None:
    clock = LoopClock.from_config(LoopConfig(rate_hz=50.0, spin_us=100.0))
    assert clock.mode is ClockMode.WALL_PERIODIC
    assert clock.period_ns == 20 * MS
    for mode in ("wall_periodic", "sim_stepped", "hardware_clocked"):
        assert ClockMode(mode).value == mode
    with pytest.raises(ValueError, match="period_s"):
        LoopClock(ClockMode.WALL_PERIODIC, 0.0)
    with pytest.raises(ValueError, match="pace"):
        LoopClock(ClockMode.HARDWARE_CLOCKED, 0.004)
    with pytest.raises(ValueError, match="pace"):
        LoopClock(ClockMode.WALL_PERIODIC, 0.01, pace=lambda: None)
    with pytest.raises(TypeError, match="mode"):
        LoopClock("wall_periodic", 0.01)  # type: ignore[arg-type]


def test_real_time_schedule_does_not_accumulate_drift() -> None:
    """30 ticks at 100 Hz on the real monotonic clock: slots stay on t0 + k·period.

    Bounds are generous (loaded CI machine); what must hold is that the scheduled times
    are exact multiples of the period from t0, whatever the wake-up lateness.
    """
    clock = LoopClock(ClockMode.WALL_PERIODIC, 0.01)
    t0 = clock.tick().scheduled_ns
    last = None
    for _ in range(29):
        time.sleep(0.001)  # some work
        last = clock.tick()
        assert last.scheduled_ns == t0 + last.slot * PERIOD_NS
        assert last.start_ns >= last.scheduled_ns
        assert last.jitter_ns < 50 * MS
    assert last is not None
    assert last.slot == 29 + clock.missed_cycles
    elapsed = last.start_ns - t0
    # ~290 ms; no drift accumulation means elapsed - slot·period is one wake-up's lateness.
    assert 0 <= elapsed - last.slot * PERIOD_NS < 50 * MS
