"""The controller loop's fault latch, with fakes of the loop's ``ServoLink`` protocol.

Fake time throughout (30 Hz ticks of 33.3 ms), so the grace period before a servo loss
latches is counted in ticks, not waited for.
"""

from __future__ import annotations

import numpy as np
import pytest

from rtdom.config import Config
from rtdom.control.base import ActionSource, Controller
from rtdom.hal.scene import HOME_Q_RAD
from rtdom.motion.description import ARMS
from rtdom.runtime.clock import ClockMode, FakeTime, LoopClock
from rtdom.runtime.goals import Goal, GoalStatus
from rtdom.runtime.loop import ControllerLoop
from rtdom.runtime.loop_io import FeatureSample
from rtdom.runtime.modes import SERVO_LOSS_S, SERVO_LOSS_TICKS, HoldReason
from rtdom.transport.channels import ServoCommand
from rtdom.transport.messages import LoopStats, StateMsg
from rtdom.vocabulary import DaemonMode, EventKind

DIM = 4
TICK_NS = 33_333_333
#: Ticks that outlast the grace period before a servo loss latches (plus one).
LOSS_TICKS = int(SERVO_LOSS_S * 1e9 / TICK_NS) + 2
HOME = np.stack([HOME_Q_RAD[a] for a in ARMS])


class Features:
    """A fresh valid feature sample every tick."""

    def __init__(self, now: FakeTime) -> None:
        self.now = now
        self.sample = FeatureSample(values=np.zeros(DIM), valid=True, reason="", seq=0)

    def wait_newer(self, seq: int, timeout_ns: int) -> FeatureSample:
        return self.latest()

    def latest(self) -> FeatureSample:
        self.sample.seq += 1
        self.sample.stamp_ns = self.sample.recv_ns = self.now.now_ns()
        return self.sample


class BareServo:
    """The protocol's minimal link (read, write): joints follow the targets at once; ``up``
    switches it off and on, ``q`` is where the arms are (a restarted world may put them
    elsewhere)."""

    def __init__(self, now: FakeTime) -> None:
        self.now = now
        self.up = True
        self.q = HOME.copy()
        self.stamp_ns = 0
        self.writes: list[tuple[np.ndarray, ServoCommand]] = []
        self.reason = "servo down: joint state is 700 ms old"

    def read(self, q_out: np.ndarray) -> bool:
        if not self.up:
            return False
        q_out[:] = self.q
        self.stamp_ns = self.now.now_ns()
        return True

    def write(self, q_target: np.ndarray, command: ServoCommand) -> bool:
        self.writes.append((q_target.copy(), command))
        if self.up and command is ServoCommand.TRACK:
            self.q[:] = q_target
        return True


class Servo(BareServo):
    """A link that says why it is down, as :class:`rtdom.runtime.servo_link.ShmServoLink` does."""

    def down_reason(self) -> str:
        return self.reason


class Constant(Controller):
    """δr is a constant (towards nowhere in particular); a goal-free variant below."""

    name = "constant"

    def __init__(self, dr: np.ndarray) -> None:
        super().__init__(DIM, 6, max_step_m=1e9)
        self.dr = dr

    def clear(self) -> None:
        pass

    def _act(self, s: np.ndarray, goal: np.ndarray, out: np.ndarray) -> tuple[float, ActionSource]:
        out[:] = self.dr
        return 0.0, ActionSource.MEAN

    def _learn(self, ds: np.ndarray, dr: np.ndarray) -> None:
        pass


class GoalFree(Constant):
    name = "goalfree"
    goal_free = True


class Rig:
    def __init__(self, *, goal_free: bool = False, servo: type[BareServo] = Servo) -> None:
        self.now, perf = FakeTime(), FakeTime()
        self.features, self.servo = Features(self.now), servo(self.now)
        dr = np.array([0.001, 0.0, 0.0, 0.001, 0.0, 0.0])
        controller = GoalFree(dr) if goal_free else Constant(dr)
        self.loop = ControllerLoop(
            Config(),
            controller,
            self.features,
            self.servo,
            now_ns=self.now.now_ns,
            perf_ns=perf.now_ns,
        )
        self.clock = LoopClock(
            ClockMode.SIM_STEPPED, 1 / 30, pace=lambda: self.now.advance(TICK_NS)
        )

    def ticks(self, n: int) -> None:
        for _ in range(n):
            self.loop.tick(self.clock.tick())

    @property
    def out(self) -> tuple[DaemonMode, HoldReason]:
        return self.loop.out.mode, self.loop.out.hold

    def goal(self) -> Goal:
        return Goal.single(np.ones(DIM), 1e-9)  # never reached: the loop keeps servoing


def test_start_up_waits_for_the_servo_without_latching_a_fault() -> None:
    rig = Rig()
    rig.servo.up = False
    rig.ticks(3 * LOSS_TICKS)  # far longer than the grace period
    assert rig.out == (DaemonMode.IDLE, HoldReason.SERVO_DOWN)
    assert rig.loop.fault == "" and rig.loop.faults == 0
    assert rig.servo.writes == []  # nothing is written before the loop anchored
    assert rig.loop.set_goal(rig.goal()) is None  # a goal may wait for the servo
    rig.ticks(2)
    assert rig.out == (DaemonMode.HOLDING, HoldReason.SERVO_DOWN)
    rig.servo.up = True
    rig.ticks(3)
    assert rig.out == (DaemonMode.RUNNING, HoldReason.NONE)
    assert not any(e.kind is EventKind.FAULT for e in rig.loop.events)


def test_a_short_servo_gap_holds_without_latching() -> None:
    rig = Rig()
    rig.ticks(2)
    assert rig.loop.set_goal(rig.goal()) is None
    rig.ticks(2)
    rig.servo.up = False
    rig.ticks(LOSS_TICKS - 3)  # shorter than the grace period
    assert rig.out == (DaemonMode.HOLDING, HoldReason.SERVO_DOWN)
    assert rig.loop.fault == ""
    rig.servo.up = True
    rig.ticks(2)
    assert rig.out == (DaemonMode.RUNNING, HoldReason.NONE)
    assert rig.loop.goals.status is GoalStatus.ACTIVE


def test_servo_loss_latches_fault_cancels_the_goal_and_only_reset_clears_it() -> None:
    rig = Rig()
    loop, servo = rig.loop, rig.servo
    rig.ticks(2)
    assert loop.set_goal(rig.goal()) is None
    goal_id = loop.goal_id
    rig.ticks(5)
    assert rig.out == (DaemonMode.RUNNING, HoldReason.NONE)
    servo.up = False
    rig.ticks(LOSS_TICKS)
    assert rig.out == (DaemonMode.FAULT, HoldReason.SERVO_DOWN)
    assert loop.fault == servo.reason and loop.faults == 1
    assert loop.goals.status is GoalStatus.CANCELLED
    assert servo.writes[-1][1] is ServoCommand.STOP
    faults = [e for e in loop.events if e.kind is EventKind.FAULT]
    assert len(faults) == 1 and servo.reason in faults[0].text
    assert f"goal {goal_id} cancelled" in faults[0].text

    # The servo and its world come back, the arm elsewhere (a restarted world): still FAULT,
    # nothing moves, the STOP command stays, the old goal does not resume.
    servo.q = HOME + 0.05
    servo.up = True
    q_held = loop.q_target.copy()
    rig.ticks(3 * LOSS_TICKS)
    assert rig.out == (DaemonMode.FAULT, HoldReason.FAULT)
    assert loop.goals.status is GoalStatus.CANCELLED and loop.drive == "none"
    for q, command in servo.writes[-3 * LOSS_TICKS :]:
        assert command is ServoCommand.STOP and np.array_equal(q, q_held)
    # Neither a goal, nor start, hold or stop leaves the fault.
    reason = loop.set_goal(rig.goal())
    assert reason is not None and "fault" in reason and "reset" in reason
    loop.start_command()
    loop.hold()
    loop.resume()
    loop.stop()
    rig.ticks(3)
    assert rig.out[0] is DaemonMode.FAULT and loop.fault == servo.reason

    # reset: idle at once (the status a reply carries), anchored at the measured joints.
    loop.reset_model()
    assert loop.fault == "" and rig.out == (DaemonMode.IDLE, HoldReason.NO_GOAL)
    rig.ticks(2)
    assert rig.out == (DaemonMode.IDLE, HoldReason.NO_GOAL)
    q, command = servo.writes[-1]
    assert command is ServoCommand.TRACK and np.allclose(q, HOME + 0.05)  # holds where it is
    assert any(e.kind is EventKind.MODE_CHANGE and "fault -> idle" in e.text for e in loop.events)
    # A new goal is accepted and servoed.
    assert loop.set_goal(rig.goal()) is None
    r0 = loop.r_cmd.copy()
    rig.ticks(5)
    assert rig.out == (DaemonMode.RUNNING, HoldReason.NONE)
    assert np.linalg.norm(loop.r_cmd - r0) > 1e-3


def test_reset_while_the_servo_is_still_down_faults_again_on_the_next_tick() -> None:
    rig = Rig()
    rig.ticks(3)
    rig.servo.up = False
    rig.ticks(LOSS_TICKS)
    assert rig.out[0] is DaemonMode.FAULT
    rig.loop.reset_model()
    assert rig.out == (DaemonMode.IDLE, HoldReason.SERVO_DOWN) and rig.loop.fault == ""
    rig.ticks(1)
    assert rig.out == (DaemonMode.FAULT, HoldReason.SERVO_DOWN)
    assert rig.loop.faults == 2


def test_a_fault_stops_a_goal_free_policy_until_reset_and_start() -> None:
    rig = Rig(goal_free=True)
    loop = rig.loop
    rig.ticks(2)
    loop.start_command()
    rig.ticks(3)
    assert rig.out == (DaemonMode.RUNNING, HoldReason.NONE) and loop.drive == "policy"
    rig.servo.up = False
    rig.ticks(LOSS_TICKS)
    rig.servo.up = True
    rig.ticks(3)
    assert rig.out == (DaemonMode.FAULT, HoldReason.FAULT) and loop.drive == "none"
    loop.start_command()  # start does not leave a fault
    rig.ticks(3)
    assert rig.out == (DaemonMode.FAULT, HoldReason.FAULT)
    loop.reset_model()
    rig.ticks(2)
    assert rig.out == (DaemonMode.IDLE, HoldReason.NOT_STARTED)
    loop.start_command()
    rig.ticks(3)
    assert rig.out == (DaemonMode.RUNNING, HoldReason.NONE)


def test_a_link_without_down_reason_latches_servo_down() -> None:
    rig = Rig(servo=BareServo)
    rig.ticks(2)
    rig.servo.up = False
    rig.ticks(LOSS_TICKS)
    assert rig.out[0] is DaemonMode.FAULT and rig.loop.fault == "servo down"


def test_one_stall_of_the_daemon_between_two_failed_reads_is_not_a_servo_loss() -> None:
    rig = Rig()
    rig.ticks(3)
    assert rig.loop.set_goal(rig.goal()) is None
    rig.ticks(2)
    rig.servo.up = False
    rig.ticks(1)
    rig.now.advance(2 * round(SERVO_LOSS_S * 1e9))  # the daemon itself is not scheduled
    rig.ticks(SERVO_LOSS_TICKS - 2)
    assert rig.out == (DaemonMode.HOLDING, HoldReason.SERVO_DOWN) and rig.loop.fault == ""
    rig.servo.up = True
    rig.ticks(1)
    assert rig.out == (DaemonMode.RUNNING, HoldReason.NONE)
    rig.servo.up = False  # a new outage counts from its own first tick
    rig.ticks(SERVO_LOSS_TICKS - 1)
    assert rig.loop.fault == ""
    rig.ticks(LOSS_TICKS)
    assert rig.out[0] is DaemonMode.FAULT


def test_servo_loss_s_is_validated() -> None:
    now = FakeTime()
    with pytest.raises(ValueError, match="servo_loss_s"):
        ControllerLoop(
            Config(), Constant(np.zeros(6)), Features(now), Servo(now), servo_loss_s=float("nan")
        )


def test_the_state_message_carries_the_fault_reason() -> None:
    zeros = np.zeros(7)
    msg = StateMsg(
        seq=1,
        stamp_ns=1,
        mode=DaemonMode.FAULT,
        controller="fogpr",
        goal_id=0,
        feature_error=None,
        loop=LoopStats(
            ticks=1, overruns=0, deadline_misses={}, last_compute_ms=0.0, prev_tick_latency_ms=0.0
        ),
        left_q_target_rad=zeros,
        right_q_target_rad=zeros,
        left_q_rad=zeros,
        right_q_rad=zeros,
        fault="servo down: joint state is 700 ms old",
    )
    back = StateMsg.decode(msg.encode())
    assert back.mode is DaemonMode.FAULT and back.fault == msg.fault
