"""The loop's inputs, case by case: future stamps, bad joint vectors, bad feature vectors,
servo stamps, and faults that repeat every tick (rate-limited events).

The loop is built as in test_controller_loop.py, with the package's shipped doubles
(rtdom.runtime.doubles) for the perception process and the servo, and fake time.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from rtdom.config import Config
from rtdom.control.base import ActionSource, Controller, ControllerInputError
from rtdom.runtime.clock import ClockMode, FakeTime, LoopClock
from rtdom.runtime.doubles import ScriptedFeatures, ScriptedServoLink, home_q_rad
from rtdom.runtime.goals import Goal
from rtdom.runtime.loop import ControllerLoop
from rtdom.runtime.loop_events import EVENT_REPEAT_INTERVAL_NS, LoopEvent
from rtdom.runtime.loop_inputs import MEASURED_LIMIT_MARGIN_RAD
from rtdom.runtime.modes import HoldReason
from rtdom.transport.messages import MAX_FEATURE_ABS, MAX_STAMP_SKEW_NS
from rtdom.vocabulary import DaemonMode, EventKind

DIM = 4
TICK_NS = 33_333_333
HOUR_NS = 3600 * 10**9
#: Ten seconds of ticks at 30 Hz (the issue's 10 s at 5 mm per tick).
TEN_S_TICKS = 300


class Constant(Controller):
    """δr fixed (5 mm per TCP, the envelope's step), or an input error every tick."""

    name = "constant"

    def __init__(self, dr_m: float = 0.005, reject: bool = False) -> None:
        super().__init__(DIM, 6, max_step_m=1.0)
        self.dr = np.array([dr_m, 0.0, 0.0, dr_m, 0.0, 0.0])
        self.reject = reject

    def clear(self) -> None:
        pass

    def _act(self, s: np.ndarray, goal: np.ndarray, out: np.ndarray) -> tuple[float, ActionSource]:
        if self.reject:
            raise ControllerInputError("s_goal: magnitude above 1e+150")
        out[:] = self.dr
        return 0.0, ActionSource.MEAN

    def _learn(self, ds: np.ndarray, dr: np.ndarray) -> None:
        pass


class Rig:
    """A loop, its clock, its doubles, and every event it published."""

    def __init__(self, controller: Controller | None = None) -> None:
        self.now = FakeTime(start_ns=10**12)  # as on a host that has been up for a while
        self.features = ScriptedFeatures(DIM, self.now.now_ns)
        self.link = ScriptedServoLink(self.now.now_ns)
        self.events: list[LoopEvent] = []
        self.loop = ControllerLoop(
            Config(),
            controller or Constant(),
            self.features,
            self.link,
            publish=self._drain,
            now_ns=self.now.now_ns,
            perf_ns=FakeTime().now_ns,
        )
        self.clock = LoopClock(
            ClockMode.SIM_STEPPED, 1 / 30, pace=lambda: self.now.advance(TICK_NS)
        )

    def _drain(self, loop: ControllerLoop) -> None:
        while loop.events:
            self.events.append(loop.events.popleft())

    def tick(self, n: int = 1) -> None:
        for _ in range(n):
            self.loop.tick(self.clock.tick())

    def running(self) -> None:
        """Started, a goal far away (never reached), moving."""
        self.tick()
        assert self.loop.set_goal(Goal.single(np.full(DIM, 10.0), 0.01)) is None
        self.tick()
        assert self.loop.out.hold is HoldReason.NONE and self.loop.out.mode is DaemonMode.RUNNING

    def kinds(self, kind: EventKind) -> list[LoopEvent]:
        return [e for e in self.events if e.kind is kind]


def _assert_targets_safe(rig: Rig) -> None:
    lo, hi = rig.loop.q_lower_rad, rig.loop.q_upper_rad
    for q, _ in rig.link.writes:
        assert np.all(np.isfinite(q)) and np.all(q >= lo) and np.all(q <= hi)


# ------------------------------------------------------------------- future stamps


def test_a_future_feature_stamp_does_not_switch_the_staleness_watchdog_off() -> None:
    """The issue: one feature message stamped +1 h, then perception dead; the daemon kept
    moving 5 mm per tick for 10 s. Now the sample is refused and the arms hold."""
    rig = Rig()
    rig.running()
    rig.features.push(np.zeros(DIM), stamp_ns=rig.now.now_ns() + HOUR_NS)  # then nothing new
    r_before, n_writes = rig.loop.r_cmd.copy(), len(rig.link.writes)
    for _ in range(TEN_S_TICKS):
        rig.tick()
        assert rig.loop.out.hold is HoldReason.INVALID_FEATURES
        assert rig.loop.out.mode is DaemonMode.HOLDING
    assert np.array_equal(rig.loop.r_cmd, r_before)  # not a millimetre
    held = rig.link.writes[n_writes - 1][0]
    assert all(np.array_equal(q, held) for q, _ in rig.link.writes[n_writes:])
    assert "in the future" in rig.loop.feature_reason
    assert rig.loop.features_refused == TEN_S_TICKS
    stale = rig.kinds(EventKind.STALE_FEATURES)
    assert len(stale) == 1 and re.search(
        r"\(feature stamp 3599\d{3} ms in the future", stale[0].text
    )


def test_a_stamp_within_the_skew_is_used_and_still_goes_stale() -> None:
    rig = Rig()
    rig.running()
    rig.features.push(np.zeros(DIM), stamp_ns=rig.now.now_ns() + MAX_STAMP_SKEW_NS // 2)
    rig.tick()
    assert rig.loop.out.hold is HoldReason.NONE  # a camera clock a little ahead: fine
    limit_ns = rig.loop.max_feature_age_ns + MAX_STAMP_SKEW_NS
    for _ in range(limit_ns // TICK_NS + 2):
        rig.tick()
    assert rig.loop.out.hold is HoldReason.STALE_FEATURES  # the watchdog holds in time


# -------------------------------------------------------------- joints from the servo


@pytest.mark.parametrize(
    ("arm", "joint", "value"),
    [(0, 2, math.nan), (1, 6, math.inf), (0, 0, -math.inf), (1, 3, 1e9), (0, 4, -1e300)],
    ids=["nan", "inf", "-inf", "1e9", "-1e300"],
)
def test_a_bad_joint_vector_holds_in_fault_and_the_loop_keeps_ticking(
    arm: int, joint: int, value: float
) -> None:
    """The issue: NaN feedback raised ValueError in the TCP record and killed the daemon."""
    rig = Rig()
    rig.running()
    good_q = rig.loop.q_meas.copy()
    r_before = rig.loop.r_cmd.copy()
    rig.link.q_rad[arm, joint] = value
    for _ in range(TEN_S_TICKS):
        rig.tick()
        # Held at once; the fault latches once the servo has been unusable for SERVO_LOSS_S.
        assert rig.loop.out.hold is HoldReason.SERVO_DOWN
        assert rig.loop.out.mode in (DaemonMode.HOLDING, DaemonMode.FAULT)
    assert rig.loop.out.mode is DaemonMode.FAULT and rig.loop.fault
    assert rig.loop.ticks == 2 + TEN_S_TICKS
    assert np.array_equal(rig.loop.q_meas, good_q)  # the last accepted joints, not the bad ones
    assert np.array_equal(rig.loop.r_cmd, r_before)
    _assert_targets_safe(rig)
    assert rig.loop.servo_refused == TEN_S_TICKS
    name = f"{('left', 'right')[arm]}/joint_{joint + 1}"
    assert name in rig.loop.servo_fault
    # One event per second at most, however many ticks repeat it, each saying how many.
    faults = rig.kinds(EventKind.FAULT)
    # (+ 2: the first report, and the fault latch's own event)
    assert 1 <= len(faults) <= TEN_S_TICKS * TICK_NS // EVENT_REPEAT_INTERVAL_NS + 2
    assert name in faults[0].text and "servo joint state refused" in faults[0].text
    assert faults[1].data["repeats"] >= 25
    assert rig.loop.events_suppressed >= TEN_S_TICKS - len(faults)
    # Good joints again: the loop takes them, and stays in the latched fault until `reset`.
    rig.link.q_rad[:] = home_q_rad()
    rig.tick()
    assert rig.loop.out.hold is HoldReason.FAULT and rig.loop.servo_fault == ""


def test_a_bad_joint_vector_before_the_start_anchors_nothing() -> None:
    rig = Rig()
    rig.link.q_rad[0, 1] = math.nan
    rig.tick(5)
    assert not rig.loop.started and rig.link.writes == []
    assert rig.loop.start() is False
    rig.link.q_rad[:] = home_q_rad()
    rig.tick()
    assert rig.loop.started and np.allclose(rig.link.writes[-1][0], home_q_rad())


def test_joints_beyond_the_limits_are_refused_and_targets_never_leave_them() -> None:
    rig = Rig()
    lo, hi = rig.loop.q_lower_rad, rig.loop.q_upper_rad
    # Just beyond a limit, within the margin (a soft limit's overshoot): accepted, and the
    # anchored target is the limit itself.
    rig.link.q_rad[0, 3] = hi[0, 3] + 0.5 * MEASURED_LIMIT_MARGIN_RAD
    rig.tick()
    assert rig.loop.started and rig.loop.q_meas[0, 3] > hi[0, 3]
    assert rig.link.writes[-1][0][0, 3] == hi[0, 3]
    # Beyond the margin: refused, the targets stay where they were.
    rig.link.q_rad[1, 5] = lo[1, 5] - 2 * MEASURED_LIMIT_MARGIN_RAD
    rig.tick(3)
    assert rig.loop.out.hold is HoldReason.SERVO_DOWN
    assert "beyond its limits" in rig.loop.servo_fault and "right/joint_6" in rig.loop.servo_fault
    _assert_targets_safe(rig)


def test_a_servo_stamp_off_the_clock_is_not_recorded_and_raises_nothing() -> None:
    rig = Rig()
    rig.running()
    for stamp in (2**70, -5, rig.now.now_ns() + HOUR_NS):
        rig.link.fixed_stamp_ns = stamp
        rig.tick(2)
        assert rig.loop.out.hold is HoldReason.NONE  # the joints themselves are fine
    assert rig.loop.servo_stamps_refused == 6
    rig.link.fixed_stamp_ns = None
    n = rig.loop.history.count
    rig.tick(2)
    assert rig.loop.history.count == n + 2  # true stamps are recorded again: the ring is not stuck


# ------------------------------------------------------------------ feature vectors


@pytest.mark.parametrize(
    "values",
    [
        np.zeros(DIM + 1),
        np.zeros((2, DIM)),
        np.array([0.0, math.nan, 0.0, 0.0]),
        np.array([0.0, 0.0, 1e300, 0.0]),
        np.full(DIM, MAX_FEATURE_ABS * 2),
        np.array(["a", "b", "c", "d"]),
        [0.0, 0.0, 0.0, 0.0],
    ],
    ids=["too-long", "2d", "nan", "1e300", "over-bound", "strings", "list"],
)
def test_a_valid_sample_with_unusable_values_is_invalid(values: object) -> None:
    rig = Rig()
    rig.running()
    r_before = rig.loop.r_cmd.copy()
    rig.features.push(values)
    rig.tick()
    assert rig.loop.out.hold is HoldReason.INVALID_FEATURES
    assert "feature values" in rig.loop.feature_reason
    assert np.array_equal(rig.loop.r_cmd, r_before)
    rig.features.auto = True
    rig.features.sample.values = np.zeros(DIM)
    rig.tick()
    assert rig.loop.out.hold is HoldReason.NONE


# --------------------------------------------------------------- repeated faults


def test_a_fault_that_repeats_every_tick_is_rate_limited_and_counted() -> None:
    """The issue: targets the controller refused produced 248 fault events in 8 s."""
    rig = Rig(Constant(reject=True))
    rig.tick()
    assert rig.loop.set_goal(Goal.single(np.full(DIM, 10.0), 0.01)) is None
    rig.tick(TEN_S_TICKS)
    assert rig.loop.act_errors == TEN_S_TICKS
    assert rig.loop.out.hold is HoldReason.ACT_ERROR
    faults = rig.kinds(EventKind.FAULT)
    # (+ 2: the first report, and the fault latch's own event)
    assert 1 <= len(faults) <= TEN_S_TICKS * TICK_NS // EVENT_REPEAT_INTERVAL_NS + 2
    repeats = sum(int(e.data.get("repeats", 0)) for e in faults)
    # Every refusal is accounted for: reported, counted as a repeat, or still pending.
    assert len(faults) + repeats <= TEN_S_TICKS <= len(faults) + repeats + 30
    assert rig.loop.events_suppressed == TEN_S_TICKS - len(faults)
    assert "and 29 more like it" in faults[1].text or "and 30 more like it" in faults[1].text


def test_flapping_inputs_cannot_flood_events_and_the_last_change_is_still_reported() -> None:
    """A feature publisher that alternates valid and invalid messages flips the mode every
    tick; the events stay bounded per key, and the final state's events still arrive."""
    rig = Rig()
    rig.running()
    rig.events.clear()
    for i in range(TEN_S_TICKS):
        rig.features.push(np.zeros(DIM), valid=i % 2 == 1, reason="" if i % 2 else "occluded")
        rig.tick()
    per_kind_bound = TEN_S_TICKS * TICK_NS // EVENT_REPEAT_INTERVAL_NS + 2
    changes = rig.kinds(EventKind.MODE_CHANGE)
    assert 2 <= len(changes) <= per_kind_bound  # not one per tick (300 on main)
    # Every change is published, counted as a repeat of a published one, or waiting for the
    # end of the current interval (at most one interval's worth of ticks).
    accounted = len(changes) + sum(int(e.data.get("repeats", 0)) for e in changes)
    assert TEN_S_TICKS - EVENT_REPEAT_INTERVAL_NS // TICK_NS - 1 <= accounted <= TEN_S_TICKS
    assert 1 <= len(rig.kinds(EventKind.STALE_FEATURES)) <= per_kind_bound
    # It stops flapping, held (the camera lost the object): within one interval the newest
    # change is published with the stamp of the tick it happened in.
    rig.features.push(np.zeros(DIM), valid=False, reason="occluded")
    rig.tick()
    t_change = rig.now.now_ns() - TICK_NS  # stamped inside that tick
    rig.events.clear()
    rig.tick(EVENT_REPEAT_INTERVAL_NS // TICK_NS + 2)
    assert rig.loop.out.mode is DaemonMode.HOLDING
    last_mode = rig.kinds(EventKind.MODE_CHANGE)[-1]
    assert last_mode.text.startswith("mode running -> holding")
    assert last_mode.stamp_ns >= t_change - TICK_NS
    stale = rig.kinds(EventKind.STALE_FEATURES)
    assert stale and "occluded" in stale[-1].text


def test_a_transition_soon_after_the_same_one_is_delayed_not_lost() -> None:
    """Perception killed within a second of an earlier stall: the stale event still comes,
    stamped when the loop began to hold."""
    rig = Rig()
    rig.running()
    rig.features.push(np.zeros(DIM))  # frozen: stale after the age limit
    rig.tick(5)
    assert rig.loop.out.hold is HoldReason.STALE_FEATURES
    rig.features.auto = True  # back
    rig.tick()
    rig.events.clear()
    rig.features.push(np.zeros(DIM))  # killed
    t_kill = rig.now.now_ns()
    rig.tick(EVENT_REPEAT_INTERVAL_NS // TICK_NS + 2)
    stale = [e for e in rig.kinds(EventKind.STALE_FEATURES) if e.stamp_ns > t_kill]
    assert stale, [e.text for e in rig.events]
    assert stale[0].stamp_ns - t_kill <= rig.loop.max_feature_age_ns + 2 * TICK_NS
