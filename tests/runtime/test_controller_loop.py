"""ControllerLoop with shipped fakes: watchdogs, deadline fallback, envelope, write discipline."""

from __future__ import annotations

import numpy as np

from rtdom.config import Config, loads
from rtdom.control.base import ActionSource, Controller
from rtdom.hal.scene import HOME_Q_RAD
from rtdom.runtime.clock import ClockMode, FakeTime, LoopClock
from rtdom.runtime.deadline import Stage
from rtdom.runtime.goals import Goal
from rtdom.runtime.loop import ControllerLoop
from rtdom.runtime.loop_io import FeatureSample
from rtdom.runtime.modes import HoldReason
from rtdom.transport.channels import ServoCommand
from rtdom.vocabulary import DaemonMode, EventKind

DIM = 4


class Features:
    def __init__(self, now: FakeTime) -> None:
        self.now = now
        self.sample = FeatureSample(values=np.zeros(DIM), valid=True, reason="", seq=0)
        self.frozen = False

    def wait_newer(self, seq: int, timeout_ns: int) -> FeatureSample:
        return self.latest()

    def latest(self) -> FeatureSample:
        if not self.frozen:
            self.sample.seq += 1
            self.sample.stamp_ns = self.sample.recv_ns = self.now.now_ns()
        return self.sample


class Link:
    def __init__(self, now: FakeTime) -> None:
        self.now = now
        self.up = True
        self.writes: list[tuple[np.ndarray, ServoCommand]] = []
        self.stamp_ns = 0

    def read(self, q_out: np.ndarray) -> bool:
        if not self.up:
            return False
        q_out[0] = HOME_Q_RAD["left"]
        q_out[1] = HOME_Q_RAD["right"]
        self.stamp_ns = self.now.now_ns()
        return True

    def write(self, q_target: np.ndarray, command: ServoCommand) -> bool:
        self.writes.append((q_target.copy(), command))
        return True


class Scripted(Controller):
    """Returns a fixed δr; optionally burns fake time in act (a late controller)."""

    name = "scripted"

    def __init__(self, dr: np.ndarray, perf: FakeTime, act_ns: int = 0) -> None:
        super().__init__(DIM, 6, max_step_m=1e9)
        self.dr, self.perf, self.act_ns = dr, perf, act_ns

    def clear(self) -> None:
        pass

    def _act(self, s: np.ndarray, goal: np.ndarray, out: np.ndarray) -> tuple[float, ActionSource]:
        self.perf.advance(self.act_ns)
        out[:] = self.dr
        return 0.0, ActionSource.MEAN

    def _learn(self, ds: np.ndarray, dr: np.ndarray) -> None:
        pass


def build(
    dr: np.ndarray, act_ns: int = 0, cfg: Config | None = None
) -> tuple[ControllerLoop, LoopClock, Features, Link]:
    now, perf = FakeTime(), FakeTime()
    features, link = Features(now), Link(now)
    loop = ControllerLoop(
        cfg or Config(),
        Scripted(dr, perf, act_ns),
        features,
        link,
        now_ns=now.now_ns,
        perf_ns=perf.now_ns,
    )
    clock = LoopClock(ClockMode.SIM_STEPPED, 1 / 30, pace=lambda: now.advance(33_333_333))
    return loop, clock, features, link


def test_nothing_is_written_before_the_servo_reports_joints() -> None:
    loop, clock, _, link = build(np.zeros(6))
    link.up = False
    for _ in range(5):
        out = loop.tick(clock.tick())
    assert link.writes == []
    # Start-up order: waiting for the servo is not a fault (tests/runtime/test_fault_latch.py).
    assert out.hold is HoldReason.SERVO_DOWN and out.mode is DaemonMode.IDLE
    link.up = True
    loop.tick(clock.tick())
    assert len(link.writes) == 1
    assert np.allclose(link.writes[0][0][0], HOME_Q_RAD["left"])  # anchored at the measured pose


def test_no_goal_holds_and_writes_the_measured_pose() -> None:
    loop, clock, _, link = build(np.full(6, 0.003))
    for _ in range(3):
        out = loop.tick(clock.tick())
    assert out.hold is HoldReason.NO_GOAL
    assert all(np.allclose(q, link.writes[0][0]) for q, _ in link.writes)


def test_late_act_is_discarded_for_the_hold_fallback() -> None:
    loop, clock, _, link = build(np.full(6, 0.003), act_ns=20_000_000)  # 20 ms > 5 ms budget
    loop.tick(clock.tick())
    assert loop.set_goal(Goal.single(np.ones(DIM), 0.01)) is None
    q0 = link.writes[-1][0].copy()
    for _ in range(3):
        out = loop.tick(clock.tick())
        assert out.hold is HoldReason.ACT_LATE
    assert np.array_equal(link.writes[-1][0], q0)
    assert loop.monitor.misses(Stage.ACT) == 3
    assert any(e.kind is EventKind.DEADLINE_MISS for e in loop.events)


def test_envelope_holds_whatever_the_controller_outputs() -> None:
    cfg = Config()
    for dr in (
        np.full(6, 1e6),
        np.array([np.nan, 0, 0, 0, 0, 0]),
        np.array([0.0, 5.0, 0, 0, -5.0, 0]),
    ):
        loop, clock, _, _ = build(dr)
        loop.tick(clock.tick())
        loop.set_goal(Goal.single(np.ones(DIM), 0.01))
        r0 = loop.r_cmd.copy()
        for _ in range(20):
            prev = loop.r_cmd.copy()
            loop.tick(clock.tick())
            steps = np.linalg.norm(loop.r_cmd - prev, axis=1)
            assert np.all(steps <= cfg.envelope.max_step_m + 1e-9)
            sep = np.linalg.norm(loop.r_cmd[0] - loop.r_cmd[1])
            assert (
                cfg.envelope.min_separation_m - 1e-9 <= sep <= cfg.envelope.max_separation_m + 1e-9
            )
            assert np.all(np.isfinite(loop.q_target))
        if not np.all(np.isfinite(dr)):
            assert np.array_equal(loop.r_cmd, r0)  # a NaN action commands nothing


def test_the_bring_up_speed_scale_shortens_every_commanded_step() -> None:
    cfg = loads("[servo.smoother]\nspeed_scale = 0.25\n")
    loop, clock, _, _ = build(np.full(6, 1.0), cfg=cfg)  # asks for far more than a step
    loop.tick(clock.tick())
    loop.set_goal(Goal.single(np.ones(DIM), 0.01))
    steps = []
    for _ in range(10):
        prev = loop.r_cmd.copy()
        loop.tick(clock.tick())
        steps.append(np.linalg.norm(loop.r_cmd - prev, axis=1))
    quarter = 0.25 * cfg.envelope.max_step_m
    assert np.max(steps) <= quarter + 1e-12
    assert np.max(steps) > 0.9 * quarter  # it moves, at the scaled step


def test_stale_features_hold_then_resume() -> None:
    loop, clock, features, link = build(np.full(6, 0.001))
    loop.tick(clock.tick())
    loop.set_goal(Goal.single(np.ones(DIM), 0.01))
    loop.tick(clock.tick())
    features.frozen = True
    outs = [loop.tick(clock.tick()).hold for _ in range(6)]
    assert outs[-1] is HoldReason.STALE_FEATURES  # 100 ms = 3 ticks of age
    features.frozen = False
    assert loop.tick(clock.tick()).hold is HoldReason.NONE


def test_stop_command_brakes_through_the_servo() -> None:
    loop, clock, _, link = build(np.full(6, 0.001))
    loop.tick(clock.tick())
    loop.set_goal(Goal.single(np.ones(DIM), 0.01))
    loop.tick(clock.tick())
    loop.stop()
    out = loop.tick(clock.tick())
    assert link.writes[-1][1] is ServoCommand.STOP
    assert out.mode is DaemonMode.IDLE


class LateFeatures(Features):
    """Frames on time until ``late`` is set; then the due frame arrives ``late_ns`` into the
    tick: ``latest`` still has the previous one, ``wait_newer`` (the loop's bounded wait)
    gets the new one after the delay, on both the wall and the work clock."""

    def __init__(self, now: FakeTime, perf: FakeTime, late_ns: int) -> None:
        super().__init__(now)
        self.perf, self.late_ns = perf, late_ns
        self.late = False
        self.waits: list[tuple[int, int]] = []

    def latest(self) -> FeatureSample:
        return self.sample if self.late else super().latest()

    def wait_newer(self, seq: int, timeout_ns: int) -> FeatureSample:
        self.waits.append((seq, timeout_ns))
        self.now.advance(self.late_ns)
        self.perf.advance(self.late_ns)
        self.sample.seq += 1
        self.sample.stamp_ns = self.sample.recv_ns = self.now.now_ns()
        return self.sample


def waiting_loop(
    cfg: Config, features: Features, link: Link, now: FakeTime, perf: FakeTime
) -> tuple[ControllerLoop, LoopClock]:
    """A daemon-style loop (it waits for due frames) with a fixed δr, on fake time."""
    loop = ControllerLoop(
        cfg,
        Scripted(np.full(6, 0.001), perf),
        features,
        link,
        now_ns=now.now_ns,
        perf_ns=perf.now_ns,
        wait_for_features=True,
    )
    clock = LoopClock(ClockMode.SIM_STEPPED, 1 / 30, pace=lambda: now.advance(33_333_333))
    return loop, clock


def test_a_late_frame_is_waited_for_and_the_wait_is_not_compute() -> None:
    now, perf = FakeTime(), FakeTime()
    features, link = LateFeatures(now, perf, late_ns=3_000_000), Link(now)
    cfg = Config()
    loop, clock = waiting_loop(cfg, features, link, now, perf)
    loop.tick(clock.tick())
    assert loop.set_goal(Goal.single(np.ones(DIM), 0.01)) is None
    loop.tick(clock.tick())  # frames on time: no wait
    assert features.waits == []
    features.late = True
    seq_before = features.sample.seq
    out = loop.tick(clock.tick())
    # The loop waited (bounded by loop.feature_wait_ms) for a frame newer than the last one
    # it used, took it, and acted on it.
    assert features.waits[-1] == (seq_before, round(cfg.loop.feature_wait_ms * 1e6))
    assert out.wait_ns == 3_000_000 and features.sample.seq == seq_before + 1
    assert out.hold is HoldReason.NONE
    # Only the wait advanced the work clock: the tick's compute is zero, its slack is not.
    assert loop.monitor.last_compute_ns == 0
    assert loop.monitor.last_slack_ns <= loop.monitor.period_ns - 3_000_000


def test_the_frame_wait_is_not_counted_in_the_read_budget() -> None:
    # The wait for a due frame has its own bound (loop.feature_wait_ms); the read budget is
    # for the read's work. A 4 ms wait with a 1 ms read budget is on time.

    now, perf = FakeTime(), FakeTime()
    features, link = LateFeatures(now, perf, late_ns=4_000_000), Link(now)
    cfg = loads("[loop]\nfeature_wait_ms = 5.0\n[loop.budgets]\nread_ms = 1.0\n")
    loop, clock = waiting_loop(cfg, features, link, now, perf)
    loop.tick(clock.tick())
    assert loop.set_goal(Goal.single(np.ones(DIM), 0.01)) is None
    loop.tick(clock.tick())
    features.late = True
    out = loop.tick(clock.tick())
    assert out.wait_ns == 4_000_000
    assert out.hold is HoldReason.NONE and loop.monitor.misses(Stage.READ) == 0


def test_a_frame_wait_that_does_not_fit_the_period_is_refused() -> None:
    import pytest

    from rtdom.config import ConfigError

    with pytest.raises(ConfigError, match="plus the stage budgets"):
        loads("[loop]\nfeature_wait_ms = 10.0\n")  # 10 ms + 26 ms of budgets > 33.3 ms


class FrameQueue(Features):
    """Frames handed out one at a time: :meth:`latest` is the newest arrived frame;
    :meth:`wait_newer` records the wait and, if a frame is ``pending``, lets it arrive
    ``delay_ns`` into the wait (on the wall and the work clock)."""

    def __init__(self, now: FakeTime, perf: FakeTime) -> None:
        super().__init__(now)
        self.perf = perf
        self.frozen = True
        self.pending: int | None = None  # capture age [ns] of the next frame to arrive
        self.delay_ns = 2_000_000
        self.waits: list[int] = []

    def arrive(self, age_ns: int = 0) -> None:
        self.sample.seq += 1
        self.sample.recv_ns = self.now.now_ns()
        self.sample.stamp_ns = self.sample.recv_ns - age_ns

    def wait_newer(self, seq: int, timeout_ns: int) -> FeatureSample:
        self.waits.append(seq)
        if self.pending is not None:
            self.now.advance(self.delay_ns)
            self.perf.advance(self.delay_ns)
            self.arrive(self.pending)
            self.pending = None
        return self.sample


def test_after_a_held_stale_frame_the_next_tick_waits_for_a_newer_one() -> None:
    # A tick that held on a stale frame has read it: the next tick must wait for a newer
    # frame, not take the same stale one as if it were new and hold again at once (with a
    # slow camera that turned every other tick into a stale hold without a wait).
    now, perf = FakeTime(), FakeTime()
    features, link = FrameQueue(now, perf), Link(now)
    cfg = Config()
    loop, clock = waiting_loop(cfg, features, link, now, perf)
    features.arrive()
    loop.tick(clock.tick())
    assert loop.set_goal(Goal.single(np.ones(DIM), 0.01)) is None
    features.arrive()
    assert loop.tick(clock.tick()).hold is HoldReason.NONE
    # A frame arrives already older than feature_max_age_s (a camera pipeline far behind).
    features.arrive(age_ns=2 * round(cfg.loop.feature_max_age_s * 1e9))
    stale_seq = features.sample.seq
    assert loop.tick(clock.tick()).hold is HoldReason.STALE_FEATURES
    # Next tick: the stale frame is still the newest. The loop waits for one newer than it
    # and acts on that one.
    features.waits.clear()
    features.pending = 0
    out = loop.tick(clock.tick())
    assert features.waits == [stale_seq]
    assert out.wait_ns == features.delay_ns and out.hold is HoldReason.NONE


def test_events_and_modes_are_the_shared_enums_end_to_end() -> None:
    # One vocabulary (rtdom.vocabulary): the loop queues EventKind members and reports
    # DaemonMode members; the daemon's messages carry them unchanged (no string mapping that
    # could turn a misspelt kind into a fault).
    from rtdom.runtime.daemon_messages import event_message, state_message

    loop, clock, _, _ = build(np.full(6, 0.003), act_ns=20_000_000)
    loop.tick(clock.tick())
    assert loop.set_goal(Goal.single(np.ones(DIM), 0.01)) is None
    for _ in range(3):
        out = loop.tick(clock.tick())
    assert isinstance(out.mode, DaemonMode) and out.mode is DaemonMode.HOLDING
    assert state_message(loop, seq=1, overruns=0).mode is out.mode
    kinds = [e.kind for e in loop.events]
    assert EventKind.GOAL_ACCEPTED in kinds and EventKind.DEADLINE_MISS in kinds
    assert all(isinstance(k, EventKind) for k in kinds), kinds
    assert [event_message(e).kind for e in loop.events] == kinds


def test_last_periods_frame_is_skipped_for_the_due_one_that_follows_it() -> None:
    # A frame that came just after the last tick's read is unread at the next tick but a
    # period old. Taking it would leave the frame due now to the tick after, and so on: every
    # tick a period late, while the frames arrive where the phase lock expects them (measured
    # on the 2-core machine: `feature_to_command` p50 ~10 ms for 10-15 s stretches). The loop
    # waits for the due frame and takes that one; if none comes, it takes the old one. Only
    # with periodic frames (the daemon's phase lock says so): with an irregular stream the
    # old frame is taken at once, since no frame may be due.
    now, perf = FakeTime(), FakeTime()
    features, link = FrameQueue(now, perf), Link(now)
    cfg = Config()
    loop, clock = waiting_loop(cfg, features, link, now, perf)
    loop.frames_periodic = True
    features.arrive()
    loop.tick(clock.tick())
    assert loop.set_goal(Goal.single(np.ones(DIM), 0.01)) is None
    features.arrive()
    loop.tick(clock.tick())
    features.arrive()  # after that tick's read: a period old at the next tick's start
    old_seq = features.sample.seq
    features.waits.clear()
    features.pending = 0  # this period's frame comes 2 ms into the wait
    out = loop.tick(clock.tick())
    assert features.waits == [old_seq]
    assert features.sample.seq == old_seq + 1 and out.wait_ns == features.delay_ns
    assert out.hold is HoldReason.NONE and loop.pairs.last_seq == old_seq + 1
    # The camera dropped the due frame: after the bounded wait the old one is still used.
    features.arrive()
    old_seq = features.sample.seq
    features.waits.clear()
    out = loop.tick(clock.tick())
    assert features.waits == [old_seq] and out.hold is HoldReason.NONE
    assert loop.pairs.last_seq == old_seq
    # Irregular frames: last period's frame is taken without a wait.
    loop.frames_periodic = False
    features.arrive()
    old_seq = features.sample.seq
    features.waits.clear()
    features.pending = 0
    out = loop.tick(clock.tick())
    assert features.waits == [] and loop.pairs.last_seq == old_seq
