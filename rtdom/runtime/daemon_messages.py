"""The daemon's messages: features in, goals and commands in, state and events out.

What the daemon does with each Zenoh message, apart from the daemon's own life cycle
(:mod:`rtdom.runtime.daemon`): :class:`ZenohFeatures` turns feature messages into the
loop's :class:`~rtdom.runtime.loop_io.FeatureSample`; :func:`goal_reply` and
:func:`run_command` apply a decoded goal or command to the loop; :func:`state_message` and
:func:`event_message` build what the publish stage sends. Loop thread (the ticks and the
slack); the builders never raise for values the loop holds (a value a message would refuse
is left out or clipped, see each function).
"""

from __future__ import annotations

import math
import time

import numpy as np

from rtdom.runtime.deadline import DeadlineMonitor, Stage
from rtdom.runtime.goals import Goal
from rtdom.runtime.loop import ControllerLoop
from rtdom.runtime.loop_events import LoopEvent
from rtdom.runtime.loop_io import FeatureSample
from rtdom.runtime.modes import goal_free_reason
from rtdom.transport.messages import (
    MAX_DURATION_MS,
    MAX_FEATURE_ERROR,
    MAX_TEXT_LEN,
    Command,
    EventMsg,
    FeatureMsg,
    GoalReply,
    GoalRequest,
    LoopStats,
    Scalar,
    StateMsg,
)
from rtdom.transport.session import LatestValue

__all__ = [
    "ZenohFeatures",
    "event_message",
    "goal_reply",
    "run_command",
    "start_to_write_ms",
    "state_message",
]


class ZenohFeatures:
    """Feature source over Zenoh: decode the newest FeatureMsg once per tick (loop thread)."""

    def __init__(self, sub: LatestValue[FeatureMsg], dim: int) -> None:
        self.sub = sub
        self.dim = dim
        self.sample = FeatureSample(values=np.zeros(dim))
        self._have = False
        self.dimension_errors = 0
        #: The newest message taken, as received (the recorder's copy; None before one).
        self.last_msg: FeatureMsg | None = None

    def wait_newer(self, seq: int, timeout_ns: int) -> FeatureSample | None:
        """The newest sample, waiting up to ``timeout_ns`` [ns] for one newer than ``seq``.

        Blocks in the subscriber's wake-up (:meth:`LatestValue.wait`), so it returns when
        the message arrives, not at the next poll. A payload that does not decode, or
        repeats ``seq``, does not end the wait early.
        """
        deadline = time.monotonic_ns() + timeout_ns
        sample = self.latest()
        while sample is None or sample.seq == seq:
            left_ns = deadline - time.monotonic_ns()
            if left_ns <= 0 or not self.sub.wait(left_ns * 1e-9):
                break
            sample = self.latest()
        return sample

    def latest(self) -> FeatureSample | None:
        rec = self.sub.take()
        if rec is not None:
            msg = self.last_msg = rec.msg
            s = self.sample
            s.seq = msg.seq
            s.stamp_ns = msg.stamp_ns
            s.recv_ns = rec.recv_ns
            if msg.valid and msg.values.shape == (self.dim,):
                s.values[:] = msg.values
                s.valid, s.reason = True, ""
            elif msg.valid:
                self.dimension_errors += 1
                s.valid = False
                s.reason = f"feature {msg.name!r} has {msg.values.size} values, the controller expects {self.dim}"
            else:
                s.valid, s.reason = False, msg.reason or "invalid"
            self._have = True
        return self.sample if self._have else None


def start_to_write_ms(mon: DeadlineMonitor) -> float:
    """Tick start → joint targets written [ms]: the stages up to and including write."""
    total = 0
    for stage in (Stage.READ, Stage.ACT, Stage.ENVELOPE, Stage.IK, Stage.WRITE):
        total += max(mon.last_ns(stage), 0)
    return total / 1e6


def goal_reply(loop: ControllerLoop, feature: str, req: GoalRequest) -> GoalReply:
    """The daemon's answer to a decoded goal for ``loop``, which controls ``feature``;
    accepting it sets the goal (loop thread).

    The decoder checked the goal (:func:`rtdom.transport.messages.check_goal`); this checks
    only what depends on the daemon: a controller that takes goals and the feature name.
    The dimension and the capacity are the goal manager's (:func:`rtdom.runtime.goals.validate`).
    """
    if loop.goal_free:  # first: whatever the goal, this controller takes none
        return GoalReply.rejected(goal_free_reason(loop.controller.name))
    if req.feature != feature:
        return GoalReply.rejected(
            f"goal is for feature {req.feature!r}; this daemon controls {feature!r}"
        )
    reason = loop.set_goal(Goal.from_request(req))
    if reason is not None:
        return GoalReply.rejected(reason)
    return GoalReply(accepted=True, reason="", goal_id=loop.goal_id)


def run_command(loop: ControllerLoop, command: Command) -> None:
    """What a decoded command does to ``loop`` (``status`` nothing; loop thread)."""
    if command is Command.START:
        loop.start_command()  # lifts a hold; starts a goal-free policy
    elif command is Command.HOLD:
        loop.hold()
    elif command is Command.STOP:
        loop.stop()
    elif command is Command.RESET:
        loop.reset_model()


_DEADLINE_KEYS = tuple(s.label for s in Stage)


def state_message(loop: ControllerLoop, seq: int, overruns: int) -> StateMsg:
    """The state message for ``loop``'s last tick (publish stage, loop thread).

    Values a message would refuse are left out rather than failing: a feature error that is
    not finite or beyond MAX_FEATURE_ERROR is "none", durations are clipped to
    [0, MAX_DURATION_MS]. The joints are the loop's, finite and within the limits (plus the
    measured margin) by the loop's checks; a MessageError here means that guarantee broke.
    """
    mon = loop.monitor
    info = loop.last_tick
    err = loop.out.feature_error
    stats = LoopStats(
        ticks=loop.ticks,
        overruns=overruns,
        deadline_misses={k: mon.misses(s) for k, s in zip(_DEADLINE_KEYS, Stage, strict=True)},
        last_compute_ms=_duration_ms(mon.last_compute_ns / 1e6),
        prev_tick_latency_ms=_duration_ms(start_to_write_ms(mon)),
    )
    return StateMsg(
        seq=seq,
        stamp_ns=info.start_ns if info is not None else time.monotonic_ns(),
        mode=loop.out.mode,
        controller=loop.controller.name,
        goal_id=loop.goal_id,
        feature_error=float(err) if 0.0 <= err <= MAX_FEATURE_ERROR else None,
        loop=stats,
        left_q_target_rad=loop.q_target[0],
        right_q_target_rad=loop.q_target[1],
        left_q_rad=loop.q_meas[0],
        right_q_rad=loop.q_meas[1],
        fault=loop.fault,
    )


def event_message(ev: LoopEvent) -> EventMsg:
    """The event message for a loop event (its kind is already an :class:`EventKind`): the
    text is cut to the cap, non-finite data values become none."""
    return EventMsg(
        kind=ev.kind,
        text=ev.text[:MAX_TEXT_LEN],
        stamp_ns=ev.stamp_ns,
        data={k: _display_scalar(v) for k, v in ev.data.items()},
    )


def _duration_ms(ms: float) -> float:
    """A loop timing for the state message: within [0, MAX_DURATION_MS] [ms]."""
    return ms if 0.0 <= ms <= MAX_DURATION_MS else (0.0 if not ms > 0.0 else MAX_DURATION_MS)


def _display_scalar(v: Scalar) -> Scalar:
    """An event data value the message takes: non-finite floats become None, long texts
    are cut to the cap."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, str):
        return v[:MAX_TEXT_LEN]
    return v
