"""The loop's mode machine on its own: modes, the servo-loss rule, commands, the latch."""

from __future__ import annotations

from rtdom.runtime.modes import SERVO_LOSS_TICKS, HoldReason, ModeMachine
from rtdom.transport.channels import ServoCommand
from rtdom.vocabulary import DaemonMode

S = 1_000_000_000  # ns per s


def test_a_servo_loss_needs_both_the_ticks_and_the_time() -> None:
    m = ModeMachine(goal_free=False, servo_loss_ns=S)
    assert not m.servo_read(False, 0)  # never seen: waiting at start-up, not a loss
    assert not m.servo_seen
    assert not m.servo_read(True, 0)
    # Many failed reads within the time: not yet a loss (a loaded machine's stall).
    assert not any(m.servo_read(False, t) for t in range(1, 3 * SERVO_LOSS_TICKS))
    assert not m.servo_read(True, 10)
    # Long enough, but too few ticks (one stall of the daemon itself): not yet.
    assert not m.servo_read(False, 20)
    assert not m.servo_read(False, 20 + 2 * S)
    # Ticks 3, 4, 5 of the outage: the fifth latches.
    losses = [m.servo_read(False, 20 + 2 * S + k) for k in range(1, SERVO_LOSS_TICKS - 1)]
    assert losses[-1] and not any(losses[:-1])


def test_the_latch_holds_until_reset_and_refuses_goals() -> None:
    m = ModeMachine(goal_free=False, servo_loss_ns=S)
    m.goal_accepted()
    assert m.mode(HoldReason.NONE, goal_active=True) is DaemonMode.RUNNING
    m.latch("servo: no joint state for 1.2 s")
    assert m.command is ServoCommand.STOP and m.stopped and m.faults == 1
    assert m.mode(HoldReason.NONE, goal_active=False) is DaemonMode.FAULT
    assert m.gate(HoldReason.NONE) is HoldReason.FAULT
    assert m.gate(HoldReason.SERVO_DOWN) is HoldReason.SERVO_DOWN
    refusal = m.goal_refusal("fogpr")
    assert refusal is not None and "reset" in refusal
    assert not m.start() and m.fault  # start does not leave a fault
    m.reset()
    assert m.fault == "" and m.command is ServoCommand.TRACK
    assert m.mode(HoldReason.NONE, goal_active=False) is DaemonMode.IDLE


def test_a_goal_free_policy_starts_and_stops_without_a_goal() -> None:
    m = ModeMachine(goal_free=True, servo_loss_ns=S)
    assert m.idle_hold() is HoldReason.NOT_STARTED and m.drive(False) == "none"
    assert m.goal_refusal("forest") == "controller 'forest' is goal-free: send `rtdom cmd start`"
    m.hold_commanded = True
    assert m.start() and not m.hold_commanded  # starts and lifts the hold
    assert not m.start()  # idempotent while running
    assert m.drive(False) == "policy"
    assert m.mode(HoldReason.NONE, goal_active=False) is DaemonMode.RUNNING
    m.stop()
    assert m.command is ServoCommand.STOP and m.drive(False) == "none"
