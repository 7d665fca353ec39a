"""One controller tick, the same object in the daemon and in lockstep.

(About 650 lines, over the ~500 the project aims for, for a reason: this is one class, the
tick's seven stages in their order and the command surface the daemon and lockstep call,
each method short. Every concern with state of its own is in a module of its own (below);
splitting the class further would spread the order of one tick over several files.)

:meth:`ControllerLoop.tick` runs these stages in order (30 Hz, the loop thread), each a
method of its own, each timed by the :class:`~rtdom.runtime.deadline.DeadlineMonitor`:

1. **read** (:meth:`~ControllerLoop._read`) — measured joints (:class:`ServoLink`) and the
   newest feature sample (:class:`FeatureSource`); the watchdogs decide whether this tick
   may move: features missing, invalid or older than ``loop.feature_max_age_s`` → hold; no
   active goal (a goal-free controller: not started) → hold; servo state invalid → hold
   (and after a servo loss the fault latches). Nothing the sources hand over is trusted
   (:mod:`rtdom.runtime.loop_inputs`).
2. **act** — the goal manager picks the active target ``s*``, the controller is given the
   state ``r`` (the commanded TCP positions, :meth:`Controller.set_state`) and computes
   ``δr = H(η·(s* − s))`` (a goal-free policy: ``δr`` from ``s`` and ``r`` alone). If
   ``act`` raised or exceeded its budget, the late result is discarded and the tick
   commands the fallback, zero ``δr`` (hold).
3. **envelope** — the leash (:func:`~rtdom.motion.envelope.leash`), then
   :class:`~rtdom.motion.envelope.SafetyEnvelope` limits ``δr`` (workspace box per TCP, max
   step per tick, gripper separation band), whatever the controller said; a step the band
   stopped slides along it (:func:`~rtdom.motion.envelope.slide_along_band`).
4. **ik** — the commanded TCP positions ``r_cmd += δr`` go through the IK (orientation held
   at the grippers' orientation when the loop started), seeded with the previous joint
   targets. A late IK keeps the previous joint targets (``HOLD_LAST_TARGET``). A target the
   IK cannot reach is replaced by the reachable point it found, so the command never winds
   up beyond the robot's reach; the IK never returns joints outside the limits.
5. **write** — joint targets to the servo (Ruckig smooths them at the servo's rate).
6. **publish** — the mode and its transition events, then the state message and pending
   events (the daemon's callback).
7. **learn** — in the slack only, from the pairs of :mod:`rtdom.runtime.learning`: the
   measured feature change and the measured TCP displacement between two frames' capture
   stamps.

Action space: ``δr`` is 6-D, left TCP xyz then right TCP xyz, robot base frame [m].

The rest lives beside the loop, each in its own small module: the mode machine (modes, hold
reasons, the fault latch, start / stop / reset: :mod:`rtdom.runtime.modes`, whose docstring
states the rules), the input checks (:mod:`rtdom.runtime.loop_inputs`), the learning pairs
(:mod:`rtdom.runtime.learning`), the rate-limited event queue and the transition events
(:mod:`rtdom.runtime.loop_events`), the protocols of its sources (:mod:`rtdom.runtime.loop_io`).

Goal-free controllers (``controller.goal_free``, the random-forest policy) run in *policy*
mode (:attr:`ControllerLoop.drive` is ``"policy"``): ``start`` starts the policy,
re-anchoring the commanded TCPs at the measured pose on the next tick; a goal is refused
with the reason :func:`~rtdom.runtime.modes.goal_free_reason`; ``feature_error`` is NaN (the
state message's ``None``): it is the distance to a feature-space goal, and there is none.
The size of the policy's step is in :attr:`TickOutput.action_m`. Every watchdog, the
envelope, the leash and the IK apply unchanged.

Inputs: nothing a source hands the loop can raise out of :meth:`ControllerLoop.tick` or
reach the joint targets unchecked; the tick holds with a reason instead. Refused joints
hold as for a servo that is down (``SERVO_DOWN``, the reason in
:attr:`ControllerLoop.servo_fault`, a rate-limited ``fault`` event) and ``q_meas`` keeps the
last accepted joints. The targets anchored at the measured pose are clipped into the limits,
and the write stage clips every target into them, so a joint target is always finite and
within the limits. A servo stamp that is not a time on the loop's clock is not entered into
the TCP history. The controller: an input error or a numeric failure (``ArithmeticError``,
``LinAlgError``) in ``act`` or ``learn`` holds the tick (``ACT_ERROR``); any other exception
is a bug and leaves the tick (the daemon's last-resort guard stops the arms).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from rtdom.config import Config
from rtdom.control.base import Controller, ControllerInputError
from rtdom.motion.description import ARMS
from rtdom.motion.envelope import (
    EnvelopeFlag,
    EnvelopeResult,
    SafetyEnvelope,
    leash,
    slide_along_band,
)
from rtdom.motion.kinematics import YumiKinematics
from rtdom.runtime.clock import TickInfo
from rtdom.runtime.deadline import DeadlineMonitor, Stage
from rtdom.runtime.goals import Goal, GoalManager, GoalStatus
from rtdom.runtime.learning import LearningPairs, TcpHistory
from rtdom.runtime.loop_events import EventQueue, Transitions
from rtdom.runtime.loop_inputs import FeatureGate, JointGate, clamp_i64
from rtdom.runtime.loop_io import FeatureSample, FeatureSource, ServoLink, TickOutput
from rtdom.runtime.modes import SERVO_LOSS_S, HoldReason, ModeMachine
from rtdom.runtime.recording import RunRecorder
from rtdom.transport.channels import ServoCommand
from rtdom.vocabulary import DaemonMode, EventKind

#: How far the commanded TCP may lead the measured one [m] (two max steps).
MAX_LEAD_M = 0.01
_SEPARATION = EnvelopeFlag.SEPARATION_MAX | EnvelopeFlag.SEPARATION_MIN
#: Controller failures that hold the tick: inputs it refuses, numeric failures on them.
_NUMERIC_ERRORS = (ControllerInputError, ArithmeticError, np.linalg.LinAlgError)


class ControllerLoop:
    """The controller's tick; see the module docstring. One instance per loop thread.

    Args:
        cfg: the validated config (loop, envelope, ik sections are used).
        controller: the controller (feature_dim, action_dim = 6).
        features: the feature source.
        link: the servo link.
        publish: called in the publish stage with the loop (state message, events).
        telemetry: optional run recorder; each tick fills one of its preallocated rows and
            hands it to its writer thread (:mod:`rtdom.runtime.recording`).
        now_ns: monotonic clock for staleness and goal timeouts [ns].
        perf_ns: clock for stage timing [ns].
        wait_for_features: let the read stage wait ``loop.feature_wait_ms`` for a due frame
            (the daemon, whose ticks are phase-locked to the camera; not lockstep).
        servo_loss_s: how long the servo's state may be missing before the fault latches
            [s] (:mod:`rtdom.runtime.modes`, "The fault latch").
    """

    def __init__(
        self,
        cfg: Config,
        controller: Controller,
        features: FeatureSource,
        link: ServoLink,
        *,
        publish: Callable[[ControllerLoop], None] | None = None,
        telemetry: RunRecorder | None = None,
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
        if not (math.isfinite(servo_loss_s) and servo_loss_s >= 0.0):
            raise ValueError(f"servo_loss_s: must be a finite number >= 0 (got {servo_loss_s!r})")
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
        # The bring-up speed scale slows the commanded steps as the servo slows the joints.
        scale = cfg.servo.smoother.speed_scale
        self.envelope = SafetyEnvelope(
            replace(cfg.envelope, max_step_m=cfg.envelope.max_step_m * scale)
            if scale != 1.0
            else cfg.envelope
        )
        self._now_ns = now_ns
        self._perf_ns = perf_ns
        self.max_feature_age_ns = round(cfg.loop.feature_max_age_s * 1e9)
        self.servo_loss_ns = round(servo_loss_s * 1e9)
        self.feature_wait_ns = round(cfg.loop.feature_wait_ms * 1e6) if wait_for_features else 0
        #: An unread frame older than this at tick start is last period's (half a period)
        #: [ns]; the read stage then waits for the due one (:meth:`_newest_sample`).
        self.stale_frame_ns = cfg.loop.period_ns // 2
        #: Frames arrive once per period at a steady phase (set each tick by the daemon's
        #: phase lock); only then does the read stage wait past last period's frame.
        self.frames_periodic = False
        #: The mode machine: enabled / stopped, hold command, fault latch, servo command.
        self.modes = ModeMachine(
            goal_free=bool(controller.goal_free), servo_loss_ns=self.servo_loss_ns
        )
        #: A goal-free controller runs between ``start`` and ``stop`` without a goal.
        self.goal_free = self.modes.goal_free
        # Joint limits (ABB order per arm): targets are clipped into them, measured joints
        # are accepted up to MEASURED_LIMIT_MARGIN_RAD beyond them.
        self.q_lower_rad = np.stack([self.kin.lower_rad(a) for a in ARMS])
        self.q_upper_rad = np.stack([self.kin.upper_rad(a) for a in ARMS])
        self.joints = JointGate(self.q_lower_rad, self.q_upper_rad)
        self.feature_gate = FeatureGate(self.feature_dim, self.max_feature_age_ns)
        self.history = TcpHistory(self.kin)
        self.pairs = LearningPairs(self.feature_dim)
        self.event_queue = EventQueue(now_ns)
        self.transitions = Transitions(self.event_queue)
        #: Events for the publish stage (the daemon pops them).
        self.events = self.event_queue.events
        # Preallocated state.
        self._q_read = np.zeros((2, 7))  # the link writes here; copied to q_meas if usable
        self.q_meas = np.zeros((2, 7))
        self.q_target = np.zeros((2, 7))
        self.r_cmd = np.zeros((2, 3))  # commanded TCP positions, base frame [m]
        # The controller's state r: a flat view of r_cmd (every write to r_cmd is in place).
        self._r_state = self.r_cmd.reshape(-1)
        self.R_hold = np.tile(np.eye(3), (2, 1, 1))
        self._dr = np.zeros(6)
        self._s = np.zeros(self.feature_dim)
        self._r_new = np.zeros((2, 3))
        self._q_new = np.zeros((2, 7))
        self.out = TickOutput()
        #: Whether the targets are anchored at measured joints (nothing is written before).
        self.started = False
        self.goal_id = 0
        self.ticks = 0
        self.learned = 0
        self.act_errors = 0
        self.ik_failures = 0
        #: Servo stamps not entered into the TCP history (not a time on the loop's clock).
        self.servo_stamps_refused = 0
        self.last_tick: TickInfo | None = None
        # This tick's stage results (attributes, so the stages pass nothing around).
        self._now = 0
        self._hold = HoldReason.NONE
        self._servo_ok = False
        self._fresh = False
        self._sample: FeatureSample | None = None
        #: seq of the newest sample a tick has read (used or held); -1 before any.
        self._read_seq = -1
        self._moved = False
        self._res: EnvelopeResult | None = None

    # -- state the mode machine and the gates keep (read-only views) -------------------------

    @property
    def fault(self) -> str:
        """The latched fault's reason; "" when there is none (:mod:`rtdom.runtime.modes`)."""
        return self.modes.fault

    @property
    def faults(self) -> int:
        """Faults latched so far."""
        return self.modes.faults

    @property
    def servo_seen(self) -> bool:
        """Whether the servo ever gave valid state (before that, no fault is latched)."""
        return self.modes.servo_seen

    @property
    def stopped(self) -> bool:
        """Motion disabled (no goal since ``stop``/``reset``, or a goal-free policy not started)."""
        return self.modes.stopped

    @property
    def command(self) -> ServoCommand:
        """The servo command word the write stage sends."""
        return self.modes.command

    @property
    def servo_fault(self) -> str:
        """Why the servo's joints were last refused ("" if accepted). Formats a string."""
        return self.joints.reason

    @property
    def servo_refused(self) -> int:
        """Joint vectors from the servo link refused (non-finite, beyond the limits)."""
        return self.joints.refused

    @property
    def feature_reason(self) -> str:
        """Why the newest feature sample was not used ("" if it was). Formats a string."""
        return self.feature_gate.reason

    @property
    def features_refused(self) -> int:
        """Valid feature samples refused (future stamp, bad values or shape)."""
        return self.feature_gate.refused

    @property
    def events_suppressed(self) -> int:
        """Events not queued by the rate limiter (:mod:`rtdom.runtime.loop_events`)."""
        return self.event_queue.suppressed

    @property
    def events_dropped(self) -> int:
        """Queued events dropped unpublished (the queue was full)."""
        return self.event_queue.dropped

    @property
    def drive(self) -> str:
        """What moves the arms: ``"policy"`` (a started goal-free controller), ``"goal"`` (an
        active goal) or ``"none"``. Watchdogs and ``hold`` may still hold a tick."""
        return self.modes.drive(self.goals.status is GoalStatus.ACTIVE)

    # -- lifecycle and commands (loop thread) ---------------------------------------------

    def start(self) -> bool:
        """Anchor the commanded TCPs at the measured pose. False if the servo has no usable
        state (unavailable, or joints refused: see :mod:`rtdom.runtime.loop_inputs`)."""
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
        self.pairs.restart()
        self.started = True

    def _read_servo(self) -> bool:
        """Read the link; accept the joints into ``q_meas`` if usable (no allocation)."""
        if not self.link.read(self._q_read):
            self.joints.unavailable()
            return False
        if self.joints.accept(self._q_read, self.q_meas):
            return True
        if self.event_queue.may_report("servo_joints"):
            self.event_queue.queue(
                EventKind.FAULT, f"servo joint state refused: {self.servo_fault}"
            )
        return False

    def set_goal(self, goal: Goal, now_ns: int | None = None) -> str | None:
        """Accept or reject a goal (None = accepted). Accepting enables motion.

        A goal-free controller refuses every goal (:func:`goal_free_reason`); the policy, if
        running, keeps running. While a fault is latched every goal is refused with the
        fault's reason (only ``reset`` leaves the fault).
        """
        refusal = self.modes.goal_refusal(self.controller.name)
        if refusal is not None:
            return refusal
        now = self._now_ns() if now_ns is None else now_ns
        reason = self.goals.set_goal(goal, now)
        if reason is not None:
            return reason
        self.goal_id += 1
        self.controller.reset(None)  # the loop passes the active target to act() each tick
        self.modes.goal_accepted()
        self.event_queue.event(
            EventKind.GOAL_ACCEPTED,
            f"goal {self.goal_id} accepted ({goal.mode.value}, {len(goal.targets)} targets)",
        )
        return None

    def hold(self) -> None:
        self.modes.hold_commanded = True

    def resume(self) -> None:
        self.modes.hold_commanded = False

    def start_command(self) -> None:
        """The daemon's ``start`` command: lift a ``hold``; start a goal-free controller.

        For a goal-driven controller that is all (a goal starts the motion). A goal-free
        controller that was not running starts acting from the next tick, after the read
        stage re-anchors the commanded TCPs at the measured pose: after a ``stop`` the servo
        braked the arms short of the last command, and tracking that stale command again
        would jump toward it before the policy had any say. Idempotent while running.
        While a fault is latched it does not start anything: only ``reset`` leaves a fault.
        """
        if self.modes.start():
            self.started = False  # the next tick with servo state anchors (read stage)

    def stop(self) -> None:
        """Cancel the goal and brake the arms to rest through the servo's Ruckig (a latched
        fault stays latched)."""
        self.goals.cancel()
        self.modes.stop()

    def reset_model(self) -> None:
        """Cancel the goal, forget what the controller learned, clear a latched fault and
        re-anchor at the measured pose (``idle``; the servo is told ``TRACK`` of the measured
        joints, so the arm holds where it is). With the servo still down the next tick
        latches the fault again. Loop thread (the daemon's slack).

        :attr:`out` shows the new mode at once (``idle``; the hold ``servo_down`` when the
        servo gave no state), so a status taken right after the reset says what it did."""
        self.goals.cancel()
        self.controller.clear()
        self.modes.reset()  # the next tick's mode_change event says "fault -> idle"
        anchored = self.start()
        self.out.mode = DaemonMode.IDLE
        if not anchored:
            self.out.hold = HoldReason.SERVO_DOWN
        else:
            self.modes.servo_back()
            self.out.hold = self.modes.idle_hold()

    # -- the tick --------------------------------------------------------------------------

    def tick(self, info: TickInfo) -> TickOutput:
        """Run one tick: the stages of the module docstring, in order. Never raises for bad
        inputs."""
        mon = self.monitor
        self.last_tick = info
        mon.begin_tick(max(info.jitter_ns, 0))
        self._now = self._now_ns()
        row = self.telemetry.row() if self.telemetry is not None else None
        self._read()
        self._act()
        self._limit()
        self._ik()
        self._write()
        self._publish()
        if self._fresh and self._servo_ok and not self.modes.fault and self._sample is not None:
            self._learn(self._sample.seq, self._sample.stamp_ns)
        compute_ns = mon.end_tick(idle_ns=self.out.wait_ns)
        if row is not None and self.telemetry is not None:
            self._fill_row(row, info, compute_ns)
            self.telemetry.commit()  # to the writer thread; a full ring drops, never blocks
        self.ticks += 1
        return self.out

    def _read(self) -> None:
        """Stage 1: servo joints (fault latch, anchor, TCP history), then the feature sample
        and the watchdogs; sets this tick's hold."""
        mon, out = self.monitor, self.out
        mon.begin(Stage.READ)
        servo_ok = self._servo_ok = self._read_servo()
        if self.modes.servo_read(servo_ok, self._now):
            self._latch_fault()
        if servo_ok:
            if not self.started:
                self._anchor()
            if not self.history.record(self.link.stamp_ns, self._now, self.q_meas):
                self.servo_stamps_refused += 1
        sample = self._sample = self._newest_sample()
        self._fresh = False
        self.feature_gate.clear()
        if not (servo_ok and self.started):
            hold = HoldReason.SERVO_DOWN
        elif sample is None:
            hold = HoldReason.NO_FEATURES
        else:
            hold = self.feature_gate.check(sample, self._now)
            if hold is HoldReason.NONE:
                self._s[:] = sample.values
                self._fresh = sample.seq != self.pairs.last_seq
        out.feature_age_ns = self.feature_gate.age_ns
        hold = self.modes.gate(hold)
        if not mon.end(Stage.READ, idle_ns=self.out.wait_ns) and hold is HoldReason.NONE:
            hold = HoldReason.ACT_LATE
        self._hold = hold

    def _newest_sample(self) -> FeatureSample | None:
        """The newest feature sample; waits (bounded) for one that is due (daemon only).

        "Due" means newer than the last sample a tick *read*, whether that tick used it or
        held on it (stale, invalid): a held sample is not waited on as if it were new, and
        the tick after it waits for the next frame like any other.
        """
        sample = self.features.latest()
        seen = self._read_seq
        wait = self.feature_wait_ns > 0 and self.started
        if wait and sample is not None and sample.seq != seen:
            # With frames at the loop's rate, an unread frame received more than half a
            # period ago came after the last tick's read: it is last period's frame, and
            # this period's is due now. Taking the old one would leave the new one for the
            # next tick, and every tick after would do the same (a chain of frames each a
            # period late that the phase lock cannot see: they arrive where it expects
            # them). So wait for the due one too. Not with irregular frames: none may be due.
            wait = (
                self.frames_periodic
                and sample.recv_ns > 0
                and self._now - sample.recv_ns > self.stale_frame_ns
            )
            seen = sample.seq
        elif wait:
            wait = sample is None or sample.seq == seen
        if wait:
            # The phase lock places the tick just after the frame is due; a frame that is
            # a little late is waited for (bounded, inside the read budget) rather than
            # left for the next tick, a whole period later.
            t_wait = self._now_ns()
            sample = self.features.wait_newer(seen, self.feature_wait_ns)
            self._now = self._now_ns()
            self.out.wait_ns = self._now - t_wait
        else:
            self.out.wait_ns = 0
        if sample is not None:
            self._read_seq = sample.seq
        return sample

    def _act(self) -> None:
        """Stage 2: the active target and the controller's δr (zero when the tick holds)."""
        mon, out = self.monitor, self.out
        hold = self._hold
        mon.begin(Stage.ACT)
        self._dr[:] = 0.0
        out.variance = math.nan
        out.action_m = math.nan
        target = None
        if self.goal_free:
            out.feature_error = math.nan  # no feature-space goal (module docstring)
        elif hold is HoldReason.NONE or hold is HoldReason.COMMANDED:
            target = self.goals.active_target(self._s, self._now)
            out.feature_error = self.goals.distance
        if hold is HoldReason.NONE:
            if self.modes.stopped:
                hold = self.modes.idle_hold()
            elif target is None and not self.goal_free:
                hold = HoldReason.NO_GOAL
            else:
                hold = self._act_controller(target)
        if not mon.end(Stage.ACT) and hold is HoldReason.NONE:
            hold = HoldReason.ACT_LATE  # fallback HOLD: the late result is discarded
        if hold is not HoldReason.NONE:
            self._dr[:] = 0.0
        self._hold = hold

    def _act_controller(self, target: np.ndarray | None) -> HoldReason:
        """Ask the controller for δr toward ``target`` (None: a goal-free policy)."""
        out = self.out
        try:
            # The state is the *commanded* TCP positions, not the measured ones. With an
            # absolute-target policy (δr = gain·(r* − r)) the command then follows
            # r_cmd ← r_cmd + gain·(r* − r_cmd): a first-order filter that settles on r*,
            # while the servo's Ruckig brings the arm after it. With the measured r,
            # δr = gain·(r* − r_meas) would be integrated into r_cmd every tick while the arm
            # lags the command by several ticks (Ruckig, the frame's age): the command winds
            # up past r* and overshoots (bounded only by the leash), an integral controller
            # with delay. Controllers whose law does not use r ignore the call.
            self.controller.set_state(self._r_state)
            action = self.controller.act(self._s, target)
            self._dr[:] = action.dr
            out.variance = action.variance
            out.action_m = math.sqrt(float(np.dot(self._dr, self._dr)))
        except _NUMERIC_ERRORS as exc:
            # Inputs the controller cannot use (or a numeric failure on them): hold.
            self.act_errors += 1
            if self.event_queue.may_report("act_error"):
                self.event_queue.queue(
                    EventKind.FAULT,
                    f"controller rejected its input: {type(exc).__name__}: {exc}",
                )
            return HoldReason.ACT_ERROR
        return HoldReason.NONE

    def _limit(self) -> None:
        """Stage 3 (envelope): the leash, the safety envelope, sliding along the band."""
        mon = self.monitor
        mon.begin(Stage.ENVELOPE)
        if self._servo_ok and self.started and self.history.count:
            leash(self.r_cmd, self.history.newest, MAX_LEAD_M)
        res = self.envelope.limit(self.r_cmd, self._dr)
        # The separation band stopped (most of) the step: ask again without the part of the
        # relative motion that pushes past the band, so the grippers can still move along
        # it; the envelope checks the new request in full like any other.
        if (
            res.flags & _SEPARATION
            and res.separation_scale < 0.5
            and slide_along_band(self.r_cmd, self._dr, res.flags)
        ):
            res = self.envelope.limit(self.r_cmd, self._dr)
        self._res = res
        self.out.envelope_flags = int(res.flags)
        if not mon.end(Stage.ENVELOPE) and self._hold is HoldReason.NONE:
            self._hold = HoldReason.ENVELOPE
        self._moved = self._hold is HoldReason.NONE and not res.flags.held

    def _ik(self) -> None:
        """Stage 4: joint targets for ``r_cmd + δr`` (kept only if the IK was on time)."""
        mon, out = self.monitor, self.out
        mon.begin(Stage.IK)
        out.ik_converged = True
        res = self._res
        if not (self._moved and res is not None):
            mon.end(Stage.IK)
            return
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

    def _write(self) -> None:
        """Stage 5: the joint targets and the command word to the servo."""
        mon, out = self.monitor, self.out
        mon.begin(Stage.WRITE)
        # Nothing is written before the loop has anchored its targets at measured joints:
        # the servo then holds the arm (stale targets → Ruckig stop) instead of being sent
        # the zero-initialised buffer.
        written = (
            self.started
            and self._targets_safe()
            and self.link.write(self.q_target, self.modes.command)
        )
        mon.end(Stage.WRITE)
        sample = self._sample
        if written and self._fresh and sample is not None and self._moved:
            out.feature_to_command_ns = clamp_i64(self._now_ns() - sample.recv_ns)
        else:
            out.feature_to_command_ns = -1

    def _publish(self) -> None:
        """Stage 6: this tick's mode and its transition events, then the daemon's callback."""
        out, hold = self.out, self._hold
        out.hold = hold
        out.mode = self.modes.mode(hold, self.goals.status is GoalStatus.ACTIVE)
        self.transitions.report(self, out.mode, hold)
        self.event_queue.flush_due()
        self.monitor.begin(Stage.PUBLISH)
        if self.publish_cb is not None:
            self.publish_cb(self)
        self.monitor.end(Stage.PUBLISH)

    def _learn(self, seq: int, stamp_ns: int) -> None:
        """Stage 7 (slack only, not in a fault): learn from the newest pair, if any."""
        if not (self.pairs.pair(self._s, seq, stamp_ns, self.history)):
            return
        if not self.monitor.should_learn():
            return
        self.monitor.begin(Stage.LEARN)
        try:
            self.controller.learn(self.pairs.ds, self.pairs.dr)
            self.learned += 1
        except _NUMERIC_ERRORS as exc:
            if self.event_queue.may_report("learn_error"):
                self.event_queue.queue(
                    EventKind.FAULT,
                    f"controller rejected a learning pair: {type(exc).__name__}: {exc}",
                )
        self.monitor.end(Stage.LEARN)

    # -- helpers ---------------------------------------------------------------------------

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
        if self.event_queue.may_report("targets"):
            self.event_queue.queue(
                EventKind.FAULT, "joint targets not finite: not written, re-anchoring"
            )
        return False

    def _latch_fault(self) -> None:
        """Latch a fault (:mod:`rtdom.runtime.modes`): cancel the goal (or stop the policy),
        command the servo ``STOP``, queue the ``fault`` event. Once per fault."""
        describe = getattr(self.link, "down_reason", None)
        reason = str(describe()) if callable(describe) else ""
        goal = self.goal_id if self.goals.status is GoalStatus.ACTIVE else 0
        self.goals.cancel()
        self.modes.latch(reason)
        self.pairs.restart()
        cancelled = f"; goal {goal} cancelled" if goal else ""
        self.event_queue.event(
            EventKind.FAULT, f"fault: {self.modes.fault}{cancelled}; send `rtdom cmd reset`"
        )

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
        row["q_target_rad"] = self.q_target
        row["tcp_cmd_m"] = self.r_cmd


__all__ = ["MAX_LEAD_M", "ControllerLoop"]
