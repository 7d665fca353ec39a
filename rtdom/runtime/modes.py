"""The controller loop's mode machine: modes, hold reasons, the fault latch, the commands.

One instance per :class:`~rtdom.runtime.loop.ControllerLoop`, on the loop thread. It keeps
the state that decides *whether* a tick may move (the loop's stages decide *how*): whether
motion is enabled (``stopped``), a ``hold`` command, the servo outage and the latched fault,
and the servo command word. It computes nothing on arrays and allocates nothing per tick.

Modes (:class:`~rtdom.vocabulary.DaemonMode`): ``idle`` (no goal, or after ``stop``),
``running`` (a goal is active and motion is enabled), ``holding`` (enabled but a watchdog or
``hold`` command holds), ``fault`` (the servo was lost; latched, see below). Accepting a goal
enables motion unless a ``hold`` command is in force; ``start`` lifts a ``hold``; ``stop``
cancels the goal and brakes the arms through Ruckig.

The fault latch (:attr:`ModeMachine.fault`, shown as ``ControllerLoop.fault``):

- Before the servo has ever given valid state (start-up order: the daemon may start before
  the servo and the world) the loop waits, holding with :attr:`HoldReason.SERVO_DOWN` in mode
  ``idle`` (``holding`` if a goal was accepted meanwhile); nothing is latched.
- Once it has seen the servo, every tick whose ``read`` fails (no or stale joint state, an
  arm status other than OK, invalid state) holds at once with ``SERVO_DOWN``. Failed reads
  on :data:`SERVO_LOSS_TICKS` consecutive ticks spanning at least ``servo_loss_s`` (default
  :data:`SERVO_LOSS_S`, 1 s) are a *servo loss* and latch the fault. 1 s is the YuMi's own
  EGM ``\\CommTimeout``: a servo silent for as long as the robot tolerates is lost. The
  grace exists because a loaded 2-core machine starves processes now and then (measured
  here at load 5-15: the daemon saw 100-630 ms old joint state from a live servo, the
  servo saw 50 ms gaps in the world's feedback, the daemon itself stalled 660 ms between
  two ticks); that must hold the arm for a moment, not end the task. Both conditions are
  needed: time alone counts one stall of the daemon between two failed reads as an outage,
  ticks alone are short when ticks come late. A killed servo or world latches about
  ``servo_loss_s`` after the hold.
- When the fault latches, the mode is ``fault`` from that tick on, the reason is kept (the
  link's ``down_reason()`` when it has one), a ``fault`` event is queued, the active goal is
  **cancelled** (status ``cancelled``; a goal-free policy is stopped) and the servo is
  commanded ``STOP``. The goal is cancelled rather than suspended because after a servo or
  world restart the arm and the object may be anywhere: the operator decides what to do
  next, and a goal never resumes by itself. Learning pauses too (a restarted world breaks
  the pairing of feature change and gripper motion).
- The latch holds whatever comes back (servo, world, features): the hold reason is
  :attr:`HoldReason.SERVO_DOWN` while the servo is still down and :attr:`HoldReason.FAULT`
  once it is back. Goals are refused with the reason; ``start``, ``hold`` and ``stop`` do
  not leave it.
- Only ``reset`` clears it: back to ``idle``, re-anchored at the measured joints with the
  ``TRACK`` command, so the arm holds where it is. If the servo is still down (and has been
  for ``servo_loss_s``), the next tick latches the fault again.

Goal-free controllers (``controller.goal_free``, the random-forest policy) have no target in
feature space: ``start`` starts the policy (mode ``running``); before it, and after ``stop``
or ``reset``, the loop holds with :attr:`HoldReason.NOT_STARTED` (mode ``idle``). ``hold`` /
``start`` hold and resume it as for a goal. A goal is refused with the reason
:func:`goal_free_reason`: a feature-space target means nothing to the policy, and silently
accepting one would report progress toward a goal nobody pursues.
"""

from __future__ import annotations

import enum

from rtdom.transport.channels import ServoCommand
from rtdom.vocabulary import DaemonMode

__all__ = [
    "MAX_FAULT_TEXT_LEN",
    "SERVO_LOSS_S",
    "SERVO_LOSS_TICKS",
    "HoldReason",
    "ModeMachine",
    "goal_free_reason",
]

#: A latched fault's reason is cut to this many characters (it travels in messages).
MAX_FAULT_TEXT_LEN = 400
#: Servo state missing for this long [s], and on :data:`SERVO_LOSS_TICKS` consecutive
#: ticks, is a servo loss: the fault latches (module docstring, "The fault latch").
SERVO_LOSS_S = 1.0
SERVO_LOSS_TICKS = 5


class HoldReason(enum.IntEnum):
    """Why a tick did not move (telemetry column ``hold_reason``; the status's ``hold``)."""

    NONE = 0
    NO_GOAL = 1
    NO_FEATURES = 2
    INVALID_FEATURES = 3
    STALE_FEATURES = 4
    SERVO_DOWN = 5
    ACT_LATE = 6
    ACT_ERROR = 7
    ENVELOPE = 8
    COMMANDED = 9
    NOT_STARTED = 10  # a goal-free controller before ``start`` (or after ``stop``/``reset``)
    FAULT = 11  # the fault latch: the servo was lost and is back; waiting for ``reset``


def goal_free_reason(controller: str) -> str:
    """Why a goal is refused while the goal-free controller ``controller`` runs."""
    return f"controller {controller!r} is goal-free: send `rtdom cmd start`"


class ModeMachine:
    """Enabled or stopped, commanded hold, servo outage and fault latch (module docstring).

    Loop thread. Args:
        goal_free: the controller runs between ``start`` and ``stop`` without a goal.
        servo_loss_ns: how long the servo's state may be missing before the fault latches
            [ns].
    """

    def __init__(self, *, goal_free: bool, servo_loss_ns: int) -> None:
        self.goal_free = goal_free
        self.servo_loss_ns = servo_loss_ns
        #: Motion disabled: no goal accepted since ``stop``/``reset``/a fault (a goal-free
        #: controller: not started).
        self.stopped = True
        self.hold_commanded = False
        #: The servo command word the write stage sends.
        self.command = ServoCommand.TRACK
        #: Whether the servo ever gave valid state (before that, no fault is latched).
        self.servo_seen = False
        #: The latched fault's reason; "" when there is none.
        self.fault = ""
        #: Faults latched so far.
        self.faults = 0
        self._down_since_ns = -1  # first tick of the current servo outage, -1: none
        self._down_ticks = 0  # consecutive ticks of the current outage

    # -- the servo outage ------------------------------------------------------------------

    def servo_read(self, ok: bool, now_ns: int) -> bool:
        """Count this tick's servo read; True when the fault must latch now (a servo loss)."""
        if ok:
            self.servo_seen = True
            self.servo_back()
            return False
        if not self.servo_seen:
            return False  # start-up: waiting for the servo is not a fault
        # Timed in a fault too, so after a `reset` with the servo still down the next tick
        # latches again instead of granting a new grace period.
        if self._down_since_ns < 0:
            self._down_since_ns = now_ns
        self._down_ticks += 1
        return (
            not self.fault
            and self._down_ticks >= SERVO_LOSS_TICKS
            and now_ns - self._down_since_ns >= self.servo_loss_ns
        )

    def servo_back(self) -> None:
        """The servo gave state: no outage is running."""
        self._down_since_ns = -1
        self._down_ticks = 0

    def latch(self, reason: str) -> None:
        """Latch a fault with ``reason`` (cut to MAX_FAULT_TEXT_LEN): motion disabled, the
        servo commanded ``STOP``. The caller cancels the goal and queues the event."""
        self.fault = (reason or "servo down")[:MAX_FAULT_TEXT_LEN]
        self.faults += 1
        self.stopped = True
        self.command = ServoCommand.STOP

    # -- per tick ---------------------------------------------------------------------------

    def gate(self, hold: HoldReason) -> HoldReason:
        """The read stage's hold after the latch and a ``hold`` command: a latched fault
        holds whatever the inputs say (``SERVO_DOWN`` while the servo is down)."""
        if self.fault and hold is not HoldReason.SERVO_DOWN:
            return HoldReason.FAULT
        if hold is HoldReason.NONE and self.hold_commanded:
            return HoldReason.COMMANDED
        return hold

    def idle_hold(self) -> HoldReason:
        """The hold of a tick with motion disabled."""
        return HoldReason.NOT_STARTED if self.goal_free else HoldReason.NO_GOAL

    def mode(self, hold: HoldReason, goal_active: bool) -> DaemonMode:
        """The mode of this tick: ``fault`` while latched, else from the goal and the hold.

        Before the servo was ever seen a ``SERVO_DOWN`` hold is waiting, not a fault."""
        if self.fault:
            return DaemonMode.FAULT
        if self.stopped or (not self.goal_free and not goal_active):
            return DaemonMode.IDLE
        return DaemonMode.RUNNING if hold is HoldReason.NONE else DaemonMode.HOLDING

    def drive(self, goal_active: bool) -> str:
        """What moves the arms: ``"policy"``, ``"goal"`` or ``"none"``."""
        if self.stopped:
            return "none"
        if self.goal_free:
            return "policy"
        return "goal" if goal_active else "none"

    # -- commands ---------------------------------------------------------------------------

    def goal_refusal(self, controller: str) -> str | None:
        """Why no goal may be accepted now (goal-free controller, latched fault), or None."""
        if self.goal_free:
            return goal_free_reason(controller)
        if self.fault:
            return f"the daemon is in fault ({self.fault}): send `rtdom cmd reset` first"
        return None

    def goal_accepted(self) -> None:
        """A goal was accepted: motion enabled, tracking."""
        self.stopped = False
        self.command = ServoCommand.TRACK

    def start(self) -> bool:
        """``start``: lift a ``hold``; True if a goal-free policy starts now (the loop then
        re-anchors). Nothing starts while a fault is latched."""
        self.hold_commanded = False
        if self.fault or not self.goal_free or not self.stopped:
            return False
        self.stopped = False
        self.command = ServoCommand.TRACK
        return True

    def stop(self) -> None:
        """``stop``: motion disabled, the servo brakes (a latched fault stays latched)."""
        self.stopped = True
        self.command = ServoCommand.STOP

    def reset(self) -> None:
        """``reset``: motion disabled, tracking the anchor, the fault cleared."""
        self.stopped = True
        self.command = ServoCommand.TRACK
        self.fault = ""
