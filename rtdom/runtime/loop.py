"""One controller tick, the same object in the daemon and in lockstep.

Per tick (30 Hz, the loop thread), in order, each stage timed by the
:class:`~rtdom.runtime.deadline.DeadlineMonitor`:

1. **read** — newest feature sample (:class:`FeatureSource`) and measured joints
   (:class:`ServoLink`); the watchdogs decide whether this tick may move: features missing,
   invalid or older than ``loop.feature_max_age_s`` → hold; no active goal (a goal-free
   controller: not started) → hold; servo state invalid → hold (and the mode turns ``fault``).
   Nothing the sources hand over is trusted (see "Inputs" below).
2. **act** — the goal manager picks the active target ``s*``, the controller is given the
   state ``r`` (the commanded TCP positions, :meth:`Controller.set_state`) and computes
   ``δr = H(η·(s* − s))`` (a goal-free policy: ``δr`` from ``s`` and ``r`` alone). If
   ``act`` raised or exceeded its budget, the late result is discarded and the tick
   commands the fallback, zero ``δr`` (hold).
3. **envelope** — :class:`~rtdom.motion.envelope.SafetyEnvelope` limits ``δr`` (workspace
   box per TCP, max step per tick, gripper separation band), whatever the controller said.
4. **ik** — the commanded TCP positions ``r_cmd += δr`` go through the IK (orientation held
   at the grippers' orientation when the loop started), seeded with the previous joint
   targets. A late IK keeps the previous joint targets (``HOLD_LAST_TARGET``). A target the
   IK cannot reach is replaced by the reachable point it found, so the command never winds
   up beyond the robot's reach; the IK never returns joints outside the limits.
5. **write** — joint targets to the servo (Ruckig smooths them at the servo's rate).
6. **publish** — the state message and pending events (the daemon's callback).
7. **learn** — in the slack only: the pair ``(δs, δr)`` with ``δs`` the measured feature
   change between two fresh samples and ``δr`` the *measured* TCP displacement over the same
   interval (FK of the servo's joint state), so the model learns what the object did under
   what the grippers really did, not under what was asked. The interval is the one between
   the two frames' capture stamps: the TCP positions at those instants are interpolated
   from a short history of stamped joint measurements, because a frame is 10–40 ms old when
   its features arrive and pairing it with the newest joints would credit the object's
   motion to the wrong gripper motion. Pairs with almost no gripper
   motion (< :data:`MIN_LEARN_STEP_M`) carry no information about H and are skipped.

Action space: ``δr`` is 6-D, left TCP xyz then right TCP xyz, robot base frame [m].

Modes: ``idle`` (no goal, or after ``stop``), ``running`` (a goal is active and motion is
enabled), ``holding`` (enabled but a watchdog or ``hold`` command holds), ``fault`` (the
servo was lost; latched, see below). Accepting a goal enables motion unless a ``hold``
command is in force; ``start`` lifts a ``hold``; ``stop`` cancels the goal and brakes the
arms through Ruckig.

The fault latch (:attr:`ControllerLoop.fault`):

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
- Only ``reset`` (:meth:`ControllerLoop.reset_model`) clears it: back to ``idle``,
  re-anchored at the measured joints with the ``TRACK`` command, so the arm holds where it
  is. If the servo is still down (and has been for ``servo_loss_s``), the next tick
  latches the fault again.

Goal-free controllers (``controller.goal_free``, the random-forest policy) have no target in
feature space: the trained policy maps the frame's features to where the grippers should be.
The loop then runs in *policy* mode (:attr:`ControllerLoop.drive` is ``"policy"``):

- ``start`` (:meth:`ControllerLoop.start_command`) starts the policy (mode ``running``),
  re-anchoring the commanded TCPs at the measured pose on the next tick; before it, and
  after ``stop`` or ``reset``, the loop holds with :attr:`HoldReason.NOT_STARTED` (mode
  ``idle``). ``hold`` / ``start`` hold and resume it as for a goal.
- A goal is refused with the reason :func:`goal_free_reason` ("controller 'forest' is
  goal-free: send `rtdom cmd start`"): a feature-space target means nothing to the policy,
  and silently accepting one would report progress toward a goal nobody pursues.
- ``feature_error`` is NaN (the state message's ``None``): it is the distance to a
  feature-space goal, and there is none. The size of the policy's step is in
  :attr:`TickOutput.action_m` (``action_m`` in the status).
- Every watchdog, the envelope, the leash and the IK apply unchanged.

Inputs: nothing a source hands the loop can raise out of :meth:`ControllerLoop.tick` or
reach the joint targets unchecked; the tick holds with a reason instead.

- Joints from the servo link: a vector that is not finite, or beyond a joint limit by more
  than :data:`MEASURED_LIMIT_MARGIN_RAD`, is refused (``servo_refused``, the reason in
  :attr:`ControllerLoop.servo_fault`, a rate-limited ``fault`` event); the tick holds as
  for a servo that is down (``SERVO_DOWN``, mode ``fault``) and ``q_meas`` keeps the last
  accepted joints. The targets anchored at the measured pose are clipped into the limits,
  and the write stage clips every target into them, so a joint target is always finite and
  within the limits. A servo stamp that is not a time on the loop's clock (negative, or in
  its future beyond ``MAX_STAMP_SKEW_NS``) is not entered into the TCP history.
- Feature samples: the stamp is not trusted. A sample stamped more than
  ``MAX_STAMP_SKEW_NS`` in the future of the loop's clock is invalid
  (``INVALID_FEATURES``, the reason in :attr:`ControllerLoop.feature_reason`): were it
  accepted, its negative age would keep it "fresh" until the clock caught up with the stamp,
  and the staleness watchdog would be off for that long. A valid sample whose values are not
  a length-``D`` vector of finite numbers within ``MAX_FEATURE_ABS`` is invalid too.
- The controller: an input error or a numeric failure (``ArithmeticError``, ``LinAlgError``)
  in ``act`` or ``learn`` holds the tick (``ACT_ERROR``); any other exception is a bug and
  leaves the tick (the daemon's last-resort guard stops the arms).
- Events: one key per source of a repeated fault, one per kind of transition (mode change,
  features stale, act late) and kind + text otherwise (goals) publishes at most once per
  :data:`EVENT_REPEAT_INTERVAL_NS`; the repeats in between are counted
  (``events_suppressed``) and the next published one says how many (``repeats``), so a
  fault that recurs every tick, or inputs that make the mode flap, cannot flood
  ``rtdom/{robot}/events``. A suppressed transition (mode change, features stale …) is not
  lost: the newest of its kind is published, with its own stamp, when the interval ends, so
  the last mode change published is the mode the loop is in.
"""

from __future__ import annotations

import collections
import enum
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from rtdom.config import Config
from rtdom.control.base import Controller, ControllerInputError
from rtdom.motion.description import ARMS, FEEDBACK_LIMIT_MARGIN_RAD
from rtdom.motion.envelope import EnvelopeFlag, SafetyEnvelope
from rtdom.motion.kinematics import YumiKinematics
from rtdom.runtime.clock import TickInfo
from rtdom.runtime.deadline import DeadlineMonitor, Stage
from rtdom.runtime.goals import Goal, GoalManager, GoalStatus
from rtdom.runtime.telemetry import TelemetryRecorder
from rtdom.transport.channels import ServoCommand
from rtdom.transport.messages import MAX_FEATURE_ABS, MAX_STAMP_SKEW_NS
from rtdom.vocabulary import DaemonMode, EventKind

#: How far the commanded TCP may lead the measured one [m] (two max steps).
MAX_LEAD_M = 0.01
#: Gripper motion below this between two samples is not learned from [m].
MIN_LEARN_STEP_M = 1e-4
#: Events kept for publication; older ones are dropped (and counted) if nobody publishes.
EVENT_QUEUE_LEN = 64
_SEPARATION = EnvelopeFlag.SEPARATION_MAX | EnvelopeFlag.SEPARATION_MIN
#: Controller failures that hold the tick: inputs it refuses, numeric failures on them.
_NUMERIC_ERRORS = (ControllerInputError, ArithmeticError, np.linalg.LinAlgError)
#: Measured TCP positions kept to pair feature changes with gripper motion (≈ 1 s at 30 Hz).
TCP_HISTORY_LEN = 32
#: A latched fault's reason is cut to this many characters (it travels in messages).
MAX_FAULT_TEXT_LEN = 400
#: Servo state missing for this long [s], and on :data:`SERVO_LOSS_TICKS` consecutive
#: ticks, is a servo loss: the fault latches (module docstring, "The fault latch").
SERVO_LOSS_S = 1.0
SERVO_LOSS_TICKS = 5
#: Measured joints may read this far beyond a joint limit and still be accepted [rad]
#: (the robot description's one margin; the servo refuses the same readings).
MEASURED_LIMIT_MARGIN_RAD = FEEDBACK_LIMIT_MARGIN_RAD
#: Events under one key publish at most once per this interval [ns] (rate limit).
EVENT_REPEAT_INTERVAL_NS = 1_000_000_000
#: Keys the event rate limiter tracks; past this, keys idle for an interval are forgotten.
EVENT_KEYS_MAX = 64
_INT64_MIN, _INT64_MAX = -(1 << 63), (1 << 63) - 1


def _clamp_i64(v: int) -> int:
    """``v`` limited to int64 (telemetry columns), for differences of untrusted stamps."""
    return _INT64_MIN if v < _INT64_MIN else _INT64_MAX if v > _INT64_MAX else v


class _FeatureFault(enum.IntEnum):
    """Why the loop refused the newest feature sample (formatted only when reported)."""

    NONE = 0
    INVALID = 1  # the source said so (its reason)
    FUTURE_STAMP = 2
    BAD_VALUES = 3  # not finite or beyond MAX_FEATURE_ABS
    BAD_SHAPE = 4  # not a numeric length-D vector


class _ServoFault(enum.IntEnum):
    """Why the loop refused the servo's joints (formatted only when reported)."""

    NONE = 0
    UNAVAILABLE = 1  # the link said no
    NON_FINITE = 2
    BEYOND_LIMITS = 3


class HoldReason(enum.IntEnum):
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


@dataclass
class FeatureSample:
    """The newest feature vector as the loop sees it (one preallocated instance per source).

    Attributes:
        values: feature vector ``(D,)`` (meaningful only when ``valid``).
        valid: whether the extractor produced a usable vector.
        reason: why not, when invalid.
        seq: the extractor's sequence number (a new sample has a new seq).
        stamp_ns: capture time of the frame it came from (``time.monotonic_ns``).
        recv_ns: when the daemon received it (``time.monotonic_ns``).
    """

    values: np.ndarray
    valid: bool = False
    reason: str = "no features yet"
    seq: int = -1
    stamp_ns: int = 0
    recv_ns: int = 0


class FeatureSource(Protocol):
    """Where the loop gets features: Zenoh in the daemon, the world in lockstep."""

    def latest(self) -> FeatureSample | None:
        """The newest sample, or None if nothing ever arrived. Never blocks, never raises."""

    def wait_newer(self, seq: int, timeout_ns: int) -> FeatureSample | None:
        """Like :meth:`latest`, but wait up to ``timeout_ns`` for a sample newer than ``seq``."""


class ServoLink(Protocol):
    """The loop's side of the servo: measured joints up, joint targets down.

    A link may also offer ``down_reason() -> str``, one line saying why its last
    :meth:`read` failed; the loop calls it once when it latches a fault (module docstring)
    and shows the text as :attr:`ControllerLoop.fault`. Without it the reason is
    ``"servo down"``.
    """

    #: When the joints returned by the last successful :meth:`read` were measured
    #: (``time.monotonic_ns``, or the sim clock in lockstep) [ns].
    stamp_ns: int

    def read(self, q_out: np.ndarray) -> bool:
        """Fill ``q_out`` (2, 7) [rad] with the newest measured joints; False if unavailable."""

    def write(self, q_target: np.ndarray, command: ServoCommand) -> bool:
        """Send joint targets (2, 7) [rad] and the servo command; False if it failed."""


@dataclass
class LoopEvent:
    kind: EventKind
    text: str
    stamp_ns: int
    data: dict[str, float | int | str] = field(default_factory=dict)


@dataclass
class _EventSlot:
    """The rate limiter's state for one event key."""

    last_ns: int  # when an event under this key was last queued
    repeats: int = 0  # suppressed since then
    pending: LoopEvent | None = None  # the newest suppressed one, queued when the interval ends


@dataclass
class TickOutput:
    """What the last tick did (preallocated, overwritten every tick)."""

    mode: DaemonMode = DaemonMode.IDLE
    hold: HoldReason = HoldReason.NO_GOAL
    feature_error: float = math.nan
    feature_age_ns: int = -1
    feature_to_command_ns: int = -1
    variance: float = math.nan
    action_m: float = math.nan  # ‖δr‖ the controller asked for [m]; NaN when it did not act
    envelope_flags: int = 0
    ik_converged: bool = True
    wait_ns: int = 0  # time the read stage waited for a due frame [ns] (not work)


class ControllerLoop:
    """The controller's tick; see the module docstring. One instance per loop thread.

    Args:
        cfg: the validated config (loop, envelope, ik sections are used).
        controller: the controller (feature_dim, action_dim = 6).
        features: the feature source.
        link: the servo link.
        publish: called in the publish stage with the loop (state message, events).
        telemetry: optional per-tick recorder (flushed in the slack).
        now_ns: monotonic clock for staleness and goal timeouts [ns].
        perf_ns: clock for stage timing [ns].
        wait_for_features: let the read stage wait ``loop.feature_wait_ms`` for a due frame
            (the daemon, whose ticks are phase-locked to the camera; not lockstep).
        servo_loss_s: how long the servo's state may be missing before the fault latches
            [s] (module docstring, "The fault latch").
    """

    def __init__(
        self,
        cfg: Config,
        controller: Controller,
        features: FeatureSource,
        link: ServoLink,
        *,
        publish: Callable[[ControllerLoop], None] | None = None,
        telemetry: TelemetryRecorder | None = None,
        kinematics: YumiKinematics | None = None,
        now_ns: Callable[[], int] = time.monotonic_ns,
        perf_ns: Callable[[], int] = time.perf_counter_ns,
        wait_for_features: bool = False,
        servo_loss_s: float = SERVO_LOSS_S,
    ) -> None:
        if controller.action_dim != 6:
            raise ValueError(
                f"controller: action_dim must be 6 (two TCPs xyz), got {controller.action_dim}"
            )
        self.cfg = cfg
        self.controller = controller
        self.feature_dim = controller.feature_dim
        self.features = features
        self.link = link
        self.publish_cb = publish
        self.telemetry = telemetry
        self.kin = kinematics or YumiKinematics(cfg.ik)
        self.goals = GoalManager(self.feature_dim, cfg.loop.goal_max_targets)
        self.monitor = DeadlineMonitor.from_config(cfg.loop, now_ns=perf_ns)
        self.envelope = SafetyEnvelope(cfg.envelope)
        self._now_ns = now_ns
        self._perf_ns = perf_ns
        self.max_feature_age_ns = round(cfg.loop.feature_max_age_s * 1e9)
        if not (math.isfinite(servo_loss_s) and servo_loss_s >= 0.0):
            raise ValueError(f"servo_loss_s: must be a finite number >= 0 (got {servo_loss_s!r})")
        self.servo_loss_ns = round(servo_loss_s * 1e9)
        # Joint limits (ABB order per arm): targets are clipped into them, measured joints
        # are accepted up to MEASURED_LIMIT_MARGIN_RAD beyond them.
        self.q_lower_rad = np.stack([self.kin.lower_rad(a) for a in ARMS])
        self.q_upper_rad = np.stack([self.kin.upper_rad(a) for a in ARMS])
        self._q_lower_meas = self.q_lower_rad - MEASURED_LIMIT_MARGIN_RAD
        self._q_upper_meas = self.q_upper_rad + MEASURED_LIMIT_MARGIN_RAD
        self._q_read = np.zeros((2, 7))  # the link writes here; copied to q_meas if usable
        self._q_excess = np.zeros((2, 7))
        self.feature_wait_ns = round(cfg.loop.feature_wait_ms * 1e6) if wait_for_features else 0
        # Preallocated state.
        self.q_meas = np.zeros((2, 7))
        self.q_target = np.zeros((2, 7))
        self.r_cmd = np.zeros((2, 3))  # commanded TCP positions, base frame [m]
        # The controller's state r: a flat view of r_cmd (every write to r_cmd is in place).
        self._r_state = self.r_cmd.reshape(-1)
        self.R_hold = np.tile(np.eye(3), (2, 1, 1))
        self._dr = np.zeros(6)
        self._s = np.zeros(self.feature_dim)
        self._s_prev = np.zeros(self.feature_dim)
        self._ds = np.zeros(self.feature_dim)
        self._r_meas = np.zeros((2, 3))
        self._r_meas_prev = np.zeros((2, 3))
        self._dr_meas = np.zeros(6)
        self._r_new = np.zeros((2, 3))
        self._q_new = np.zeros((2, 7))
        self._have_prev = False
        self._last_seq = -1
        self._hist_t = np.zeros(TCP_HISTORY_LEN, dtype=np.int64)
        self._hist_r = np.zeros((TCP_HISTORY_LEN, 2, 3))
        self._hist_n = 0  # entries written (the ring index is n % len)
        self.out = TickOutput()
        self.events: collections.deque[LoopEvent] = collections.deque(maxlen=EVENT_QUEUE_LEN)
        self.started = False
        #: Whether the servo ever gave valid state (before that, no fault is latched).
        self.servo_seen = False
        #: The latched fault's reason; "" when there is none (module docstring).
        self.fault = ""
        #: Faults latched so far.
        self.faults = 0
        self._servo_down_since_ns = -1  # first tick of the current servo outage, -1: none
        self._servo_down_ticks = 0  # consecutive ticks of the current outage
        self.hold_commanded = False
        self.stopped = True
        #: A goal-free controller runs between ``start`` and ``stop`` without a goal.
        self.goal_free = bool(controller.goal_free)
        self.command = ServoCommand.TRACK
        self.goal_id = 0
        self.ticks = 0
        self.learned = 0
        self.act_errors = 0
        self.ik_failures = 0
        #: Joint vectors from the servo link refused (non-finite, beyond the limits).
        self.servo_refused = 0
        #: Servo stamps not entered into the TCP history (not a time on the loop's clock).
        self.servo_stamps_refused = 0
        #: Valid feature samples refused (future stamp, bad values or shape).
        self.features_refused = 0
        #: Events not queued by the rate limiter, and queued events dropped unpublished.
        self.events_suppressed = 0
        self.events_dropped = 0
        self._event_slots: dict[str, _EventSlot] = {}
        self._repeats = 0  # repeats of the key _may_report last allowed
        self._pending_events = 0  # slots holding a suppressed event to publish later
        self._feature_fault = _FeatureFault.NONE
        self._feature_fault_ns = 0  # how far in the future (FUTURE_STAMP) [ns]
        self._feature_invalid_reason = ""  # the source's reason (INVALID), a reference
        self._servo_fault = _ServoFault.NONE
        self._servo_fault_at = (0, 0, 0.0)  # arm, joint index, value of the first bad joint
        self.last_tick: TickInfo | None = None
        self._last_goal_status = GoalStatus.NONE
        self._last_mode = DaemonMode.IDLE
        self._last_hold = HoldReason.NO_GOAL

    # -- lifecycle and commands (loop thread) ---------------------------------------------

    def start(self) -> bool:
        """Anchor the commanded TCPs at the measured pose. False if the servo has no usable
        state (unavailable, or joints refused: see the module docstring, "Inputs")."""
        if not self._read_servo():
            return False
        self._anchor()
        return True

    def _anchor(self) -> None:
        """Targets and commanded TCPs at the (accepted) measured joints ``q_meas``.

        The joint targets are the measured joints clipped into the limits (they may read up
        to MEASURED_LIMIT_MARGIN_RAD beyond), so no target is ever outside them.
        """
        np.clip(self.q_meas, self.q_lower_rad, self.q_upper_rad, out=self.q_target)
        for i, arm in enumerate(ARMS):
            T = self.kin.fk(arm, self.q_target[i])
            self.r_cmd[i] = T[:3, 3]
            self.R_hold[i] = T[:3, :3]
        self._have_prev = False
        self.started = True

    def _read_servo(self) -> bool:
        """Read the link; accept the joints into ``q_meas`` if usable. Loop thread, no
        allocation: two reductions decide (NaN fails both comparisons)."""
        if not self.link.read(self._q_read):
            self._servo_fault = _ServoFault.UNAVAILABLE
            return False
        q = self._q_read
        np.subtract(q, self._q_upper_meas, out=self._q_excess)
        above = float(self._q_excess.max())
        np.subtract(self._q_lower_meas, q, out=self._q_excess)
        below = float(self._q_excess.max())
        if above <= 0.0 and below <= 0.0:
            self._servo_fault = _ServoFault.NONE
            self.q_meas[:] = q
            return True
        # The fault path (the tick holds): small temporaries are fine here.
        self.servo_refused += 1
        finite = np.isfinite(q)
        if not finite.all():
            self._servo_fault = _ServoFault.NON_FINITE
            arm, j = (int(x) for x in np.argwhere(~finite)[0])
        else:
            self._servo_fault = _ServoFault.BEYOND_LIMITS
            beyond = (q > self._q_upper_meas) | (q < self._q_lower_meas)
            arm, j = (int(x) for x in np.argwhere(beyond)[0])
        self._servo_fault_at = (arm, j, float(q[arm, j]))
        if self._may_report("servo_joints"):
            self._queue_event(EventKind.FAULT, f"servo joint state refused: {self.servo_fault}")
        return False

    @property
    def servo_fault(self) -> str:
        """Why the servo's joints were last refused ("" if they were accepted or the link had
        none). Formats a string: for reports, not the hot path."""
        f = self._servo_fault
        if f is _ServoFault.NONE:
            return ""
        if f is _ServoFault.UNAVAILABLE:
            return "servo link has no joint state"
        arm, j, v = self._servo_fault_at
        name = f"{ARMS[arm]}/joint_{j + 1}"
        if f is _ServoFault.NON_FINITE:
            return f"{name} = {v} rad is not finite; holding (fault)"
        lo, hi = self.q_lower_rad[arm, j], self.q_upper_rad[arm, j]
        return (
            f"{name} = {v:.6g} rad is beyond its limits [{lo:.4f}, {hi:.4f}] rad by more than "
            f"{MEASURED_LIMIT_MARGIN_RAD} rad; holding (fault)"
        )

    @property
    def feature_reason(self) -> str:
        """Why the newest feature sample was not used ("" if it was). Formats a string."""
        f = self._feature_fault
        if f is _FeatureFault.NONE:
            return ""
        if f is _FeatureFault.INVALID:
            return self._feature_invalid_reason or "invalid"
        if f is _FeatureFault.FUTURE_STAMP:
            return (
                f"feature stamp {self._feature_fault_ns / 1e6:.0f} ms in the future of the "
                f"loop's clock (at most {MAX_STAMP_SKEW_NS / 1e6:g} ms): not trusted as fresh"
            )
        if f is _FeatureFault.BAD_VALUES:
            return f"feature values not finite or beyond the bound {MAX_FEATURE_ABS:g}"
        return f"feature values are not a numeric vector of {self.feature_dim} values"

    def _features_usable(self, values: object) -> bool:
        """Whether a valid sample's ``values`` may enter the controller (no allocation)."""
        if (
            not isinstance(values, np.ndarray)
            or values.shape != (self.feature_dim,)
            or values.dtype.kind not in "fiu"
        ):
            self._feature_fault = _FeatureFault.BAD_SHAPE
            return False
        if not (float(values.min()) >= -MAX_FEATURE_ABS and float(values.max()) <= MAX_FEATURE_ABS):
            self._feature_fault = _FeatureFault.BAD_VALUES
            return False
        return True

    @property
    def drive(self) -> str:
        """What moves the arms: ``"policy"`` (a started goal-free controller), ``"goal"`` (an
        active goal) or ``"none"``. Watchdogs and ``hold`` may still hold a tick."""
        if self.stopped:
            return "none"
        if self.goal_free:
            return "policy"
        return "goal" if self.goals.status is GoalStatus.ACTIVE else "none"

    def set_goal(self, goal: Goal, now_ns: int | None = None) -> str | None:
        """Accept or reject a goal (None = accepted). Accepting enables motion.

        A goal-free controller refuses every goal (:func:`goal_free_reason`); the policy, if
        running, keeps running. While a fault is latched every goal is refused with the
        fault's reason (only ``reset`` leaves the fault).
        """
        if self.goal_free:
            return goal_free_reason(self.controller.name)
        if self.fault:
            return f"the daemon is in fault ({self.fault}): send `rtdom cmd reset` first"
        now = self._now_ns() if now_ns is None else now_ns
        reason = self.goals.set_goal(goal, now)
        if reason is not None:
            return reason
        self.goal_id += 1
        self.controller.reset(None)  # the loop passes the active target to act() each tick
        self.stopped = False
        self.command = ServoCommand.TRACK
        self._event(
            EventKind.GOAL_ACCEPTED,
            f"goal {self.goal_id} accepted ({goal.mode.value}, {len(goal.targets)} targets)",
        )
        return None

    def hold(self) -> None:
        self.hold_commanded = True

    def resume(self) -> None:
        self.hold_commanded = False

    def start_command(self) -> None:
        """The daemon's ``start`` command: lift a ``hold``; start a goal-free controller.

        For a goal-driven controller that is all (a goal starts the motion). A goal-free
        controller that was not running starts acting from the next tick, after the read
        stage re-anchors the commanded TCPs at the measured pose: after a ``stop`` the servo
        braked the arms short of the last command, and tracking that stale command again
        would jump toward it before the policy had any say. Idempotent while running.
        While a fault is latched it does not start anything: only ``reset`` leaves a fault.
        """
        self.hold_commanded = False
        if self.fault or not self.goal_free or not self.stopped:
            return
        self.started = False  # the next tick with servo state anchors (read stage)
        self.stopped = False
        self.command = ServoCommand.TRACK

    def stop(self) -> None:
        """Cancel the goal and brake the arms to rest through the servo's Ruckig (a latched
        fault stays latched)."""
        self.goals.cancel()
        self.stopped = True
        self.command = ServoCommand.STOP

    def reset_model(self) -> None:
        """Cancel the goal, forget what the controller learned, clear a latched fault and
        re-anchor at the measured pose (``idle``; the servo is told ``TRACK`` of the measured
        joints, so the arm holds where it is). With the servo still down the next tick
        latches the fault again. Loop thread (the daemon's slack).

        :attr:`out` shows the new mode at once (``idle``; the hold ``servo_down`` when the
        servo gave no state), so a status taken right after the reset says what it did."""
        self.goals.cancel()
        self.controller.clear()
        self.stopped = True
        self.command = ServoCommand.TRACK
        self.fault = ""  # the next tick's mode_change event says "fault -> idle"
        anchored = self.start()
        self.out.mode = DaemonMode.IDLE
        if not anchored:
            self.out.hold = HoldReason.SERVO_DOWN
        else:
            self._servo_down_since_ns = -1
            self._servo_down_ticks = 0
            self.out.hold = HoldReason.NOT_STARTED if self.goal_free else HoldReason.NO_GOAL

    # -- the tick --------------------------------------------------------------------------

    def tick(self, info: TickInfo) -> TickOutput:
        """Run one tick (see the module docstring). Never raises for bad inputs."""
        mon = self.monitor
        out = self.out
        self.last_tick = info
        mon.begin_tick(max(info.jitter_ns, 0))
        now = self._now_ns()
        row = self.telemetry.row() if self.telemetry is not None else None

        # 1. read
        mon.begin(Stage.READ)
        servo_ok = self._read_servo()
        if servo_ok:
            self.servo_seen = True
            self._servo_down_since_ns = -1
            self._servo_down_ticks = 0
        elif self.servo_seen:
            # Timed in a fault too, so after a `reset` with the servo still down the next
            # tick latches again instead of granting a new grace period.
            if self._servo_down_since_ns < 0:
                self._servo_down_since_ns = now
            self._servo_down_ticks += 1
            if (
                not self.fault
                and self._servo_down_ticks >= SERVO_LOSS_TICKS
                and now - self._servo_down_since_ns >= self.servo_loss_ns
            ):
                self._latch_fault()
        if servo_ok and not self.started:
            self._anchor()
        if servo_ok:
            self._record_tcp(self.link.stamp_ns, now)
        sample = self.features.latest()
        if (
            self.feature_wait_ns > 0
            and self.started
            and (sample is None or sample.seq == self._last_seq)
        ):
            # The phase lock places the tick just after the frame is due; a frame that is
            # a little late is waited for (bounded, inside the read budget) rather than
            # left for the next tick, a whole period later.
            t_wait = self._now_ns()
            sample = self.features.wait_newer(self._last_seq, self.feature_wait_ns)
            now = self._now_ns()
            out.wait_ns = now - t_wait
        else:
            out.wait_ns = 0
        hold = HoldReason.NONE
        fresh = False
        out.feature_age_ns = -1
        self._feature_fault = _FeatureFault.NONE
        if not (servo_ok and self.started):
            hold = HoldReason.SERVO_DOWN
        elif sample is None:
            hold = HoldReason.NO_FEATURES
        else:
            # The stamp comes from outside: its age may be anything (clamped for telemetry).
            age_ns = now - sample.stamp_ns
            out.feature_age_ns = _clamp_i64(age_ns)
            if not sample.valid:
                hold = HoldReason.INVALID_FEATURES
                self._feature_fault = _FeatureFault.INVALID
                self._feature_invalid_reason = sample.reason
            elif age_ns < -MAX_STAMP_SKEW_NS:
                # A future stamp would read as fresh until the clock reached it: not trusted.
                hold = HoldReason.INVALID_FEATURES
                self._feature_fault = _FeatureFault.FUTURE_STAMP
                self._feature_fault_ns = -out.feature_age_ns
                self.features_refused += 1
            elif age_ns > self.max_feature_age_ns:
                hold = HoldReason.STALE_FEATURES
            elif not self._features_usable(sample.values):
                hold = HoldReason.INVALID_FEATURES
                self.features_refused += 1
            else:
                self._s[:] = sample.values
                fresh = sample.seq != self._last_seq
        if self.fault and hold is not HoldReason.SERVO_DOWN:
            hold = HoldReason.FAULT  # latched until `reset`, whatever the inputs say now
        if hold is HoldReason.NONE and self.hold_commanded:
            hold = HoldReason.COMMANDED
        if not mon.end(Stage.READ) and hold is HoldReason.NONE:
            hold = HoldReason.ACT_LATE

        # 2. act
        mon.begin(Stage.ACT)
        self._dr[:] = 0.0
        out.variance = math.nan
        out.action_m = math.nan
        target = None
        if self.goal_free:
            out.feature_error = math.nan  # no feature-space goal (module docstring)
        elif hold is HoldReason.NONE or hold is HoldReason.COMMANDED:
            target = self.goals.active_target(self._s, now)
            out.feature_error = self.goals.distance
        if hold is HoldReason.NONE:
            if self.stopped:
                hold = HoldReason.NOT_STARTED if self.goal_free else HoldReason.NO_GOAL
            elif target is None and not self.goal_free:
                hold = HoldReason.NO_GOAL
            else:
                try:
                    # The state is the *commanded* TCP positions, not the measured ones. With
                    # an absolute-target policy (δr = gain·(r* − r)) the command then follows
                    # r_cmd ← r_cmd + gain·(r* − r_cmd): a first-order filter that settles on
                    # r*, while the servo's Ruckig brings the arm after it. With the measured
                    # r, δr = gain·(r* − r_meas) would be integrated into r_cmd every tick
                    # while the arm lags the command by several ticks (Ruckig, the frame's
                    # age): the command winds up past r* and overshoots (bounded only by
                    # the leash), an integral controller with delay. Controllers whose law
                    # does not use r ignore the call.
                    self.controller.set_state(self._r_state)
                    action = self.controller.act(self._s, target)
                    self._dr[:] = action.dr
                    out.variance = action.variance
                    out.action_m = math.sqrt(float(np.dot(self._dr, self._dr)))
                except _NUMERIC_ERRORS as exc:
                    # Inputs the controller cannot use (or a numeric failure on them): hold.
                    self.act_errors += 1
                    hold = HoldReason.ACT_ERROR
                    if self._may_report("act_error"):
                        self._queue_event(
                            EventKind.FAULT,
                            f"controller rejected its input: {type(exc).__name__}: {exc}",
                        )
        if not mon.end(Stage.ACT) and hold is HoldReason.NONE:
            hold = HoldReason.ACT_LATE  # fallback HOLD: the late result is discarded
        if hold is not HoldReason.NONE:
            self._dr[:] = 0.0

        # 3. envelope
        mon.begin(Stage.ENVELOPE)
        if servo_ok and self.started and self._hist_n:
            self._leash(self._hist_r[(self._hist_n - 1) % TCP_HISTORY_LEN])
        res = self.envelope.limit(self.r_cmd, self._dr)
        # The separation band stopped (most of) the step: ask again without the part of the
        # relative motion that pushes past the band, so the grippers can still move along
        # it; the envelope checks the new request in full like any other.
        if (
            res.flags & _SEPARATION
            and res.separation_scale < 0.5
            and self._slide_along_band(res.flags)
        ):
            res = self.envelope.limit(self.r_cmd, self._dr)
        out.envelope_flags = int(res.flags)
        if not mon.end(Stage.ENVELOPE) and hold is HoldReason.NONE:
            hold = HoldReason.ENVELOPE
        moved = hold is HoldReason.NONE and not res.flags.held

        # 4. ik
        mon.begin(Stage.IK)
        out.ik_converged = True
        if moved:
            r_new, q_new = self._r_new, self._q_new
            np.add(self.r_cmd, res.dr_m.reshape(2, 3), out=r_new)
            q_new[:] = self.q_target
            for i, arm in enumerate(ARMS):
                result = self.kin.ik(arm, r_new[i], self.q_target[i], R_target=self.R_hold[i])
                q_new[i] = result.q_rad
                if not result.converged:
                    out.ik_converged = False
                    self.ik_failures += 1
                    r_new[i] = self.kin.fk(arm, result.q_rad)[:3, 3]
            if mon.end(Stage.IK):
                self.r_cmd[:] = r_new
                self.q_target[:] = q_new
        else:
            mon.end(Stage.IK)

        # 5. write
        mon.begin(Stage.WRITE)
        # Nothing is written before the loop has anchored its targets at measured joints:
        # the servo then holds the arm (stale targets → Ruckig stop) instead of being sent
        # the zero-initialised buffer.
        written = (
            self.started and self._targets_safe() and self.link.write(self.q_target, self.command)
        )
        mon.end(Stage.WRITE)
        if written and fresh and sample is not None and moved:
            out.feature_to_command_ns = _clamp_i64(self._now_ns() - sample.recv_ns)
        else:
            out.feature_to_command_ns = -1

        # mode and events
        out.hold = hold
        mode = self._mode(hold)
        out.mode = mode
        self._transitions(mode, hold)

        # 6. publish
        mon.begin(Stage.PUBLISH)
        if self.publish_cb is not None:
            self.publish_cb(self)
        mon.end(Stage.PUBLISH)

        # 7. learn (slack only; not in a fault, see the module docstring)
        if fresh and servo_ok and not self.fault and sample is not None:
            self._learn_from(sample.seq, sample.stamp_ns)
        compute_ns = mon.end_tick(idle_ns=self.out.wait_ns)
        if row is not None and self.telemetry is not None:
            self._fill_row(row, info, compute_ns)
            self.telemetry.commit()
            # After the tick's work: one ~40 kB write every CHUNK_ROWS ticks, in the slack.
            self.telemetry.flush_if_due()
        self.ticks += 1
        return out

    # -- helpers ---------------------------------------------------------------------------

    def _leash(self, r_meas: np.ndarray) -> None:
        """Keep each commanded TCP within ``MAX_LEAD_M`` of the measured one.

        The command integrates δr every tick while the arm follows through Ruckig a few ticks
        later; without a bound the command would run ahead of the object's response (and
        wind up against anything that holds the arm back), and the loop would act on an
        error the arm has not had time to reduce.
        """
        for i in range(2):
            d = self.r_cmd[i] - r_meas[i]
            n = float(np.linalg.norm(d))
            if n > MAX_LEAD_M:
                self.r_cmd[i] = r_meas[i] + d * (MAX_LEAD_M / n)

    def _slide_along_band(self, flags: EnvelopeFlag) -> bool:
        """Remove from ``self._dr`` the relative motion that leaves the separation band."""
        sep = self.r_cmd[0] - self.r_cmd[1]
        n = float(np.linalg.norm(sep))
        if n < 1e-9:
            return False
        u = sep / n
        dr = self._dr.reshape(2, 3)
        rate = float(u @ (dr[0] - dr[1]))
        if (flags & EnvelopeFlag.SEPARATION_MAX and rate > 0.0) or (
            flags & EnvelopeFlag.SEPARATION_MIN and rate < 0.0
        ):
            # Remove the radial part; then, at the upper bound, pull in by the second-order
            # growth |rel⊥|²/(2n) (with 10 % margin) so turning the pair does not lengthen it.
            dr[0] -= 0.5 * rate * u
            dr[1] += 0.5 * rate * u
            if flags & EnvelopeFlag.SEPARATION_MAX:
                rel = dr[0] - dr[1]
                pull = 1.1 * float(rel @ rel) / (2.0 * n)
                dr[0] -= 0.5 * pull * u
                dr[1] += 0.5 * pull * u
            return True
        return False

    def _targets_safe(self) -> bool:
        """Last line before the write: every joint target finite and within the limits.

        The anchor clips and the IK clamps, so this changes nothing unless a bug slipped a
        bad target through; then the clip keeps it within the limits, and a non-finite
        target is not written at all: the loop re-anchors at the measured pose next tick
        (the servo holds on the stale targets meanwhile). No allocation.
        """
        np.clip(self.q_target, self.q_lower_rad, self.q_upper_rad, out=self.q_target)
        if math.isfinite(float(np.sum(self.q_target))):
            return True
        self.started = False
        if self._may_report("targets"):
            self._queue_event(
                EventKind.FAULT, "joint targets not finite: not written, re-anchoring"
            )
        return False

    def _record_tcp(self, stamp_ns: int, now_ns: int) -> None:
        """Append the measured TCPs (FK of the servo's joints) at ``stamp_ns`` to the ring.

        ``stamp_ns`` comes from the link: one that is not an integer time on the loop's
        clock up to ``now_ns`` + MAX_STAMP_SKEW_NS is not recorded (counted), since a future
        stamp would also block every later, true one (the ring only moves forward).
        """
        if (
            isinstance(stamp_ns, bool)
            or not isinstance(stamp_ns, int | np.integer)
            or not 0 <= stamp_ns <= now_ns + MAX_STAMP_SKEW_NS
        ):
            self.servo_stamps_refused += 1
            return
        n = self._hist_n
        if n and stamp_ns <= self._hist_t[(n - 1) % TCP_HISTORY_LEN]:
            return  # the servo has not written since the last read
        i = n % TCP_HISTORY_LEN
        self._hist_t[i] = stamp_ns
        for a, arm in enumerate(ARMS):
            self._hist_r[i, a] = self.kin.fk(arm, self.q_meas[a])[:3, 3]
        self._hist_n = n + 1

    def _tcp_at(self, stamp_ns: int, out: np.ndarray) -> bool:
        """Measured TCPs (2, 3) at ``stamp_ns``, interpolated; False if outside the history."""
        n = min(self._hist_n, TCP_HISTORY_LEN)
        if n < 2:
            return False
        newest = (self._hist_n - 1) % TCP_HISTORY_LEN
        oldest = (self._hist_n - n) % TCP_HISTORY_LEN
        if stamp_ns < self._hist_t[oldest]:
            return False
        if stamp_ns >= self._hist_t[newest]:
            out[:] = self._hist_r[newest]  # newer than any measurement: the newest is closest
            return True
        for k in range(1, n):
            j = (self._hist_n - 1 - k) % TCP_HISTORY_LEN
            if self._hist_t[j] <= stamp_ns:
                j1 = (j + 1) % TCP_HISTORY_LEN
                t0, t1 = int(self._hist_t[j]), int(self._hist_t[j1])
                w = (stamp_ns - t0) / max(t1 - t0, 1)
                np.multiply(self._hist_r[j], 1.0 - w, out=out)
                out += w * self._hist_r[j1]
                return True
        return False

    def _learn_from(self, seq: int, stamp_ns: int) -> None:
        if not self._tcp_at(stamp_ns, self._r_meas):
            self._have_prev = False  # no gripper position for this frame: restart the pair
            self._last_seq = seq
            return
        if self._have_prev:
            np.subtract(self._s, self._s_prev, out=self._ds)
            np.subtract(self._r_meas, self._r_meas_prev, out=self._dr_meas.reshape(2, 3))
            if (
                float(np.linalg.norm(self._dr_meas)) >= MIN_LEARN_STEP_M
                and self.monitor.should_learn()
            ):
                self.monitor.begin(Stage.LEARN)
                try:
                    self.controller.learn(self._ds, self._dr_meas)
                    self.learned += 1
                except _NUMERIC_ERRORS as exc:
                    if self._may_report("learn_error"):
                        self._queue_event(
                            EventKind.FAULT,
                            f"controller rejected a learning pair: {type(exc).__name__}: {exc}",
                        )
                self.monitor.end(Stage.LEARN)
        self._s_prev[:] = self._s
        self._r_meas_prev[:] = self._r_meas
        self._have_prev = True
        self._last_seq = seq

    def _latch_fault(self) -> None:
        """Latch a fault (module docstring): cancel the goal (or stop the policy), command the
        servo ``STOP``, queue the ``fault`` event. Once per fault (builds the reason text)."""
        describe = getattr(self.link, "down_reason", None)
        reason = str(describe()) if callable(describe) else ""
        self.fault = (reason or "servo down")[:MAX_FAULT_TEXT_LEN]
        self.faults += 1
        goal = self.goal_id if self.goals.status is GoalStatus.ACTIVE else 0
        self.goals.cancel()
        self.stopped = True
        self.command = ServoCommand.STOP
        self._have_prev = False
        cancelled = f"; goal {goal} cancelled" if goal else ""
        self._event(EventKind.FAULT, f"fault: {self.fault}{cancelled}; send `rtdom cmd reset`")

    def _mode(self, hold: HoldReason) -> DaemonMode:
        """The mode of this tick: ``fault`` while latched, else from the goal and the hold.

        Before the servo was ever seen a ``SERVO_DOWN`` hold is waiting, not a fault."""
        if self.fault:
            return DaemonMode.FAULT
        if self.stopped or (not self.goal_free and self.goals.status is not GoalStatus.ACTIVE):
            return DaemonMode.IDLE
        return DaemonMode.RUNNING if hold is HoldReason.NONE else DaemonMode.HOLDING

    def _transitions(self, mode: DaemonMode, hold: HoldReason) -> None:
        status = self.goals.status
        if status is not self._last_goal_status:
            if status is GoalStatus.REACHED:
                self._event(
                    EventKind.GOAL_REACHED,
                    f"goal {self.goal_id} reached",
                    error=self.goals.distance,
                )
            elif status is GoalStatus.TIMED_OUT:
                self._event(
                    EventKind.GOAL_TIMEOUT,
                    f"goal {self.goal_id} timed out",
                    error=self.goals.distance,
                )
            self._last_goal_status = status
        if mode is not self._last_mode:
            by = (
                f" (policy {self.controller.name!r})" if self.goal_free and not self.stopped else ""
            )
            # One key per kind of transition: a suppressed one is superseded by the newest,
            # so the last published mode change is the current mode.
            self._event(
                EventKind.MODE_CHANGE,
                f"mode {self._last_mode.name.lower()} -> {mode.name.lower()}{by}",
                key="mode_change",
            )
            self._last_mode = mode
        if hold is not self._last_hold:
            if hold in (
                HoldReason.STALE_FEATURES,
                HoldReason.NO_FEATURES,
                HoldReason.INVALID_FEATURES,
            ):
                why = self.feature_reason
                self._event(
                    EventKind.STALE_FEATURES,
                    f"holding: {hold.name.lower().replace('_', ' ')}"
                    + (f" ({why})" if why else ""),
                    key="stale_features",
                )
            elif hold is HoldReason.ACT_LATE:
                self._event(
                    EventKind.DEADLINE_MISS,
                    "act exceeded its budget: holding this tick",
                    key="act_late",
                )
            self._last_hold = hold
        self._flush_coalesced()

    def _event(
        self, kind: EventKind, text: str, *, key: str | None = None, **data: float | int | str
    ) -> None:
        """Queue an event, rate-limited under ``key`` (default: kind and text).

        A suppressed one is kept (the newest per key, with its own stamp) and queued when the
        key's interval ends (:meth:`_flush_coalesced`), so the last of a run of changes is
        always reported, at most once per interval per key, never lost.
        """
        k = key if key is not None else f"{kind.value}: {text}"
        if self._may_report(k):
            self._queue_event(kind, text, **data)
            return
        slot = self._event_slots[k]
        if slot.pending is None:
            self._pending_events += 1
        slot.pending = LoopEvent(kind, text, self._now_ns(), dict(data))

    def _may_report(self, key: str) -> bool:
        """The rate limiter: True if an event under ``key`` may be queued now.

        At most one per :data:`EVENT_REPEAT_INTERVAL_NS` per key; a refused one is counted
        (``events_suppressed``, and for the key: the next queued event carries ``repeats``).
        Call before formatting an event's text, so a suppressed repeat costs no string.
        """
        now = self._now_ns()
        slot = self._event_slots.get(key)
        if slot is None:
            if len(self._event_slots) >= EVENT_KEYS_MAX:
                for k in [
                    k
                    for k, v in self._event_slots.items()
                    if v.pending is None and now - v.last_ns >= EVENT_REPEAT_INTERVAL_NS
                ]:
                    del self._event_slots[k]
                if len(self._event_slots) >= EVENT_KEYS_MAX:
                    self._flush_coalesced(force=True)  # all recent and distinct: start over
                    self._event_slots.clear()
            self._event_slots[key] = _EventSlot(now)
            self._repeats = 0
            return True
        if now - slot.last_ns >= EVENT_REPEAT_INTERVAL_NS:
            if slot.pending is not None:  # superseded by this newer one (already counted)
                slot.pending = None
                self._pending_events -= 1
            self._repeats = slot.repeats
            slot.last_ns, slot.repeats = now, 0
            return True
        slot.repeats += 1
        self.events_suppressed += 1
        return False

    def _flush_coalesced(self, *, force: bool = False) -> None:
        """Queue the kept events whose key's interval has ended, oldest first (end of every
        tick; ``force``: all of them). Allocates only when there are some."""
        if not self._pending_events:
            return
        now = self._now_ns()
        due = [
            slot
            for slot in self._event_slots.values()
            if slot.pending is not None
            and (force or now - slot.last_ns >= EVENT_REPEAT_INTERVAL_NS)
        ]
        due.sort(key=lambda slot: slot.pending.stamp_ns if slot.pending is not None else 0)
        for slot in due:
            ev = slot.pending
            if ev is None:  # not reachable (selected above); narrows the type
                continue
            slot.pending = None
            self._pending_events -= 1
            self.events_suppressed -= 1  # published after all
            repeats = slot.repeats - 1  # the others it stands for
            slot.last_ns, slot.repeats = now, 0
            if repeats:
                ev.data["repeats"] = repeats
                ev.text = f"{ev.text} (and {repeats} more like it since the last report)"
            self._append_event(ev)

    def _queue_event(self, kind: EventKind, text: str, **data: float | int | str) -> None:
        """Append an event now (after :meth:`_may_report` said yes), with the repeats it
        stands for."""
        if self._repeats:
            data["repeats"] = self._repeats
            text = f"{text} (and {self._repeats} more like it since the last report)"
            self._repeats = 0
        self._append_event(LoopEvent(kind, text, self._now_ns(), dict(data)))

    def _append_event(self, ev: LoopEvent) -> None:
        """Into the queue; counts one dropped when it is full (nobody published)."""
        if len(self.events) == self.events.maxlen:
            self.events_dropped += 1  # the deque drops the oldest
        self.events.append(ev)

    def _fill_row(self, row: np.void, info: TickInfo, compute_ns: int) -> None:
        mon = self.monitor
        row["tick"] = info.index
        row["scheduled_ns"] = info.scheduled_ns
        row["start_ns"] = info.start_ns
        row["jitter_ns"] = info.jitter_ns
        row["missed"] = info.missed
        row["compute_ns"] = compute_ns  # work only; the wait is below
        row["wait_ns"] = self.out.wait_ns
        for s in Stage:
            row["stage_ns"][s] = mon.last_ns(s)
        mask = 0
        for s in Stage:
            if mon.missed(s):
                mask |= 1 << int(s)
        row["miss_mask"] = mask
        out = self.out
        row["feature_age_ns"] = out.feature_age_ns
        row["feature_to_command_ns"] = out.feature_to_command_ns
        row["feature_error"] = out.feature_error
        row["mode"] = out.mode.code
        row["held"] = 0 if out.hold is HoldReason.NONE else 1
        row["hold_reason"] = int(out.hold)
        row["envelope_flags"] = out.envelope_flags
        row["variance"] = out.variance
