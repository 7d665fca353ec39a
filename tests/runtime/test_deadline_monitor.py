"""DeadlineMonitor: per-stage misses and fallbacks, slack, learn skipping, rings, snapshot."""

from __future__ import annotations

import pytest

from rtdom.runtime.clock import FakeTime
from rtdom.runtime.config import BudgetsConfig, LoopConfig
from rtdom.runtime.deadline import DEFAULT_FALLBACKS, DeadlineMonitor, Fallback, Stage

MS = 1_000_000  # ns
PERIOD_S = 1 / 30
PERIOD_NS = round(1e9 / 30)


def monitor(ft: FakeTime, window: int = 16, **budgets: float) -> DeadlineMonitor:
    return DeadlineMonitor(BudgetsConfig(**budgets), PERIOD_S, window=window, now_ns=ft.now_ns)


def run_stage(mon: DeadlineMonitor, ft: FakeTime, stage: Stage, dur_ns: int) -> bool:
    mon.begin(stage)
    ft.advance(dur_ns)
    return mon.end(stage)


def test_stage_within_budget_is_on_time() -> None:
    ft = FakeTime()
    mon = monitor(ft)
    mon.begin_tick()
    assert run_stage(mon, ft, Stage.ACT, 5 * MS)  # exactly the budget is on time
    assert mon.misses(Stage.ACT) == 0
    assert not mon.any_missed
    assert mon.last_ns(Stage.ACT) == 5 * MS


def test_late_act_is_a_counted_miss_whose_fallback_is_hold() -> None:
    ft = FakeTime()
    mon = monitor(ft)
    mon.begin_tick()
    assert not run_stage(mon, ft, Stage.ACT, 5 * MS + 1)
    assert mon.misses(Stage.ACT) == 1
    assert mon.missed(Stage.ACT)
    assert mon.fallback(Stage.ACT) is Fallback.HOLD
    assert mon.hold_requested
    mon.end_tick()
    assert mon.ticks_with_miss == 1
    # A new tick clears the per-tick miss state but keeps the counters.
    mon.begin_tick()
    assert not mon.missed(Stage.ACT) and not mon.hold_requested
    assert mon.misses(Stage.ACT) == 1


def test_every_stage_has_a_named_fallback() -> None:
    assert set(DEFAULT_FALLBACKS) == set(Stage)
    ft = FakeTime()
    mon = monitor(ft)
    assert mon.fallback(Stage.IK) is Fallback.HOLD_LAST_TARGET
    mon.begin_tick()
    run_stage(mon, ft, Stage.IK, 6 * MS)
    assert mon.missed(Stage.IK)
    assert not mon.hold_requested  # IK's fallback keeps the last joint targets instead


def test_fallback_overrides() -> None:
    ft = FakeTime()
    mon = DeadlineMonitor(
        BudgetsConfig(), PERIOD_S, now_ns=ft.now_ns, fallbacks={Stage.IK: Fallback.HOLD}
    )
    mon.begin_tick()
    run_stage(mon, ft, Stage.IK, 6 * MS)
    assert mon.hold_requested
    with pytest.raises(TypeError, match="fallbacks"):
        DeadlineMonitor(BudgetsConfig(), PERIOD_S, fallbacks={"ik": Fallback.HOLD})  # type: ignore[dict-item]


def test_context_manager_times_the_stage_and_never_masks_exceptions() -> None:
    ft = FakeTime()
    mon = monitor(ft)
    mon.begin_tick()
    with mon.stage(Stage.ENVELOPE) as t:
        ft.advance(2 * MS)
    assert not t.on_time and mon.misses(Stage.ENVELOPE) == 1
    with pytest.raises(RuntimeError, match="boom"), mon.stage(Stage.READ):
        ft.advance(1 * MS)
        raise RuntimeError("boom")
    assert mon.last_ns(Stage.READ) == 1 * MS
    with mon.stage(Stage.READ) as t2:
        ft.advance(1 * MS)
    assert t2.on_time


def test_slack_counts_the_start_lateness_and_the_work() -> None:
    ft = FakeTime()
    mon = monitor(ft)
    mon.begin_tick(jitter_ns=3 * MS)
    ft.advance(10 * MS)
    assert mon.elapsed_ns() == 13 * MS
    assert mon.slack_ns() == PERIOD_NS - 13 * MS
    ft.advance(30 * MS)
    assert mon.slack_ns() < 0  # overran the period
    assert mon.end_tick() == 40 * MS
    assert mon.last_compute_ns == 40 * MS
    assert mon.last_slack_ns == PERIOD_NS - 43 * MS


def test_learn_runs_only_with_enough_slack_and_skips_are_counted() -> None:
    ft = FakeTime()
    mon = monitor(ft, learn_ms=5.0)
    mon.begin_tick()
    ft.advance(20 * MS)  # 13.3 ms left >= 5 ms
    assert mon.should_learn()
    mon.end_tick()
    mon.begin_tick()
    ft.advance(30 * MS)  # 3.3 ms left < 5 ms
    assert not mon.should_learn()
    mon.end_tick()
    assert mon.learn_skipped == 1


def test_a_late_write_skips_this_ticks_learning() -> None:
    ft = FakeTime()
    mon = monitor(ft)
    mon.begin_tick()
    run_stage(mon, ft, Stage.WRITE, 3 * MS)  # budget 2 ms
    assert mon.fallback(Stage.WRITE) is Fallback.SKIP_LEARN
    assert not mon.should_learn()  # plenty of slack, but the fallback skips learning
    mon.end_tick()
    mon.begin_tick()
    assert mon.should_learn()
    assert mon.learn_skipped == 1


def test_a_late_learn_skips_the_next_learn_only() -> None:
    ft = FakeTime()
    mon = monitor(ft)
    mon.begin_tick()
    assert mon.should_learn()
    assert not run_stage(mon, ft, Stage.LEARN, 8 * MS)  # budget 5 ms
    mon.end_tick()
    mon.begin_tick()
    assert not mon.should_learn()
    mon.end_tick()
    mon.begin_tick()
    assert mon.should_learn()
    assert (mon.learn_skipped, mon.misses(Stage.LEARN)) == (1, 1)


def test_rings_keep_the_last_window_oldest_first() -> None:
    ft = FakeTime()
    mon = monitor(ft, window=4)
    assert mon.recent_ns(Stage.ACT).size == 0
    for k in range(1, 7):
        mon.begin_tick()
        run_stage(mon, ft, Stage.ACT, k * MS)
        if k != 5:  # tick 5 skips IK: left out of the IK ring
            run_stage(mon, ft, Stage.IK, 100 * k)
        mon.end_tick()
    assert mon.recent_ns(Stage.ACT).tolist() == [3 * MS, 4 * MS, 5 * MS, 6 * MS]
    assert mon.recent_ns(Stage.IK).tolist() == [300, 400, 600]
    assert mon.recent_ns().tolist() == [3 * MS + 300, 4 * MS + 400, 5 * MS, 6 * MS + 600]


def test_snapshot_for_the_state_message() -> None:
    ft = FakeTime()
    mon = monitor(ft)
    mon.begin_tick()
    run_stage(mon, ft, Stage.READ, 1 * MS)
    run_stage(mon, ft, Stage.ACT, 7 * MS)
    mon.should_learn()
    mon.end_tick()
    snap = mon.snapshot()
    assert snap["ticks"] == 1 and snap["ticks_with_miss"] == 1
    assert snap["misses"]["act"] == 1 and snap["misses"]["read"] == 0
    assert snap["last_ms"]["act"] == pytest.approx(7.0)
    assert snap["last_ms"]["ik"] is None
    assert snap["budget_ms"]["act"] == pytest.approx(5.0)
    assert snap["prev_compute_ms"] == pytest.approx(8.0)
    assert snap["prev_slack_ms"] == pytest.approx(PERIOD_NS * 1e-6 - 8.0)
    assert snap["compute_max_ms"] == pytest.approx(8.0)
    assert set(snap["misses"]) == {s.label for s in Stage}


def test_from_config() -> None:
    cfg = LoopConfig(rate_hz=20.0, telemetry_window=32, budgets=BudgetsConfig(act_ms=12.0))
    mon = DeadlineMonitor.from_config(cfg)
    assert mon.period_ns == 50 * MS
    assert mon.window == 32
    assert mon.budget_ms(Stage.ACT) == pytest.approx(12.0)
    with pytest.raises(ValueError, match="period_s"):
        DeadlineMonitor(BudgetsConfig(), 0.0)


def test_idle_time_is_not_compute_but_uses_up_the_slack() -> None:
    """The read stage's wait for a due frame (``idle_ns``) is left out of the tick's compute
    time, which telemetry and the state message report, but not out of its slack."""
    ft = FakeTime()
    mon = monitor(ft)
    mon.begin_tick(jitter_ns=1 * MS)
    ft.advance(6 * MS)  # 4 ms waiting for the frame, 2 ms of work
    assert mon.end_tick(idle_ns=4 * MS) == 2 * MS
    assert mon.last_compute_ns == 2 * MS
    assert mon.snapshot()["prev_compute_ms"] == pytest.approx(2.0)
    assert mon.last_slack_ns == PERIOD_NS - 7 * MS
