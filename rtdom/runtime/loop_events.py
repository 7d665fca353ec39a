"""The controller loop's events: typed, queued for the publish stage, rate-limited.

The loop queues :class:`LoopEvent` (kind an :class:`~rtdom.vocabulary.EventKind`) in an
:class:`EventQueue`; the daemon pops them in its publish callback and sends each as an
:class:`~rtdom.transport.messages.EventMsg` with the same kind.

Rate limit: one key per source of a repeated fault, one per kind of transition (mode change,
features stale, act late) and kind + text otherwise (goals) publishes at most once per
:data:`EVENT_REPEAT_INTERVAL_NS`; the repeats in between are counted (``suppressed``) and
the next published one says how many (``repeats``), so a fault that recurs every tick, or
inputs that make the mode flap, cannot flood ``rtdom/{robot}/events``. A suppressed
transition is not lost: the newest of its kind is published, with its own stamp, when the
interval ends, so the last mode change published is the mode the loop is in.

Loop thread only. Nothing allocates unless an event is queued or kept.
"""

from __future__ import annotations

import collections
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from rtdom.runtime.goals import GoalStatus
from rtdom.runtime.modes import HoldReason
from rtdom.vocabulary import DaemonMode, EventKind

if TYPE_CHECKING:
    from rtdom.runtime.loop import ControllerLoop

__all__ = [
    "EVENT_KEYS_MAX",
    "EVENT_QUEUE_LEN",
    "EVENT_REPEAT_INTERVAL_NS",
    "EventQueue",
    "LoopEvent",
    "Transitions",
]

#: Events kept for publication; older ones are dropped (and counted) if nobody publishes.
EVENT_QUEUE_LEN = 64
#: Events under one key publish at most once per this interval [ns] (rate limit).
EVENT_REPEAT_INTERVAL_NS = 1_000_000_000
#: Keys the event rate limiter tracks; past this, keys idle for an interval are forgotten.
EVENT_KEYS_MAX = 64
_FEATURE_HOLDS = (HoldReason.STALE_FEATURES, HoldReason.NO_FEATURES, HoldReason.INVALID_FEATURES)


@dataclass
class LoopEvent:
    """One event for ``rtdom/{robot}/events``; ``stamp_ns`` on the loop's clock [ns]."""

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


class EventQueue:
    """The queue of events to publish, behind the rate limiter (module docstring).

    Args:
        now_ns: the loop's monotonic clock [ns] (stamps and intervals).
    """

    def __init__(self, now_ns: Callable[[], int]) -> None:
        self._now_ns = now_ns
        self.events: collections.deque[LoopEvent] = collections.deque(maxlen=EVENT_QUEUE_LEN)
        #: Events not queued by the rate limiter, and queued events dropped unpublished.
        self.suppressed = 0
        self.dropped = 0
        self._slots: dict[str, _EventSlot] = {}
        self._repeats = 0  # repeats of the key may_report last allowed
        self._pending = 0  # slots holding a suppressed event to publish later

    def event(
        self, kind: EventKind, text: str, *, key: str | None = None, **data: float | int | str
    ) -> None:
        """Queue an event, rate-limited under ``key`` (default: kind and text).

        A suppressed one is kept (the newest per key, with its own stamp) and queued when the
        key's interval ends (:meth:`flush_due`), so the last of a run of changes is always
        reported, at most once per interval per key, never lost.
        """
        k = key if key is not None else f"{kind.value}: {text}"
        if self.may_report(k):
            self.queue(kind, text, **data)
            return
        slot = self._slots[k]
        if slot.pending is None:
            self._pending += 1
        slot.pending = LoopEvent(kind, text, self._now_ns(), dict(data))

    def may_report(self, key: str) -> bool:
        """The rate limiter: True if an event under ``key`` may be queued now.

        At most one per :data:`EVENT_REPEAT_INTERVAL_NS` per key; a refused one is counted
        (``suppressed``, and for the key: the next queued event carries ``repeats``). Call
        before formatting an event's text, so a suppressed repeat costs no string.
        """
        now = self._now_ns()
        slot = self._slots.get(key)
        if slot is None:
            if len(self._slots) >= EVENT_KEYS_MAX:
                for k in [
                    k
                    for k, v in self._slots.items()
                    if v.pending is None and now - v.last_ns >= EVENT_REPEAT_INTERVAL_NS
                ]:
                    del self._slots[k]
                if len(self._slots) >= EVENT_KEYS_MAX:
                    self.flush_due(force=True)  # all recent and distinct: start over
                    self._slots.clear()
            self._slots[key] = _EventSlot(now)
            self._repeats = 0
            return True
        if now - slot.last_ns >= EVENT_REPEAT_INTERVAL_NS:
            if slot.pending is not None:  # superseded by this newer one (already counted)
                slot.pending = None
                self._pending -= 1
            self._repeats = slot.repeats
            slot.last_ns, slot.repeats = now, 0
            return True
        slot.repeats += 1
        self.suppressed += 1
        return False

    def flush_due(self, *, force: bool = False) -> None:
        """Queue the kept events whose key's interval has ended, oldest first (end of every
        tick; ``force``: all of them). Allocates only when there are some."""
        if not self._pending:
            return
        now = self._now_ns()
        due = [
            slot
            for slot in self._slots.values()
            if slot.pending is not None
            and (force or now - slot.last_ns >= EVENT_REPEAT_INTERVAL_NS)
        ]
        due.sort(key=lambda slot: slot.pending.stamp_ns if slot.pending is not None else 0)
        for slot in due:
            ev = slot.pending
            if ev is None:  # not reachable (selected above); narrows the type
                continue
            slot.pending = None
            self._pending -= 1
            self.suppressed -= 1  # published after all
            repeats = slot.repeats - 1  # the others it stands for
            slot.last_ns, slot.repeats = now, 0
            if repeats:
                ev.data["repeats"] = repeats
                ev.text = f"{ev.text} (and {repeats} more like it since the last report)"
            self._append(ev)

    def queue(self, kind: EventKind, text: str, **data: float | int | str) -> None:
        """Append an event now (after :meth:`may_report` said yes), with the repeats it
        stands for."""
        if self._repeats:
            data["repeats"] = self._repeats
            text = f"{text} (and {self._repeats} more like it since the last report)"
            self._repeats = 0
        self._append(LoopEvent(kind, text, self._now_ns(), dict(data)))

    def _append(self, ev: LoopEvent) -> None:
        """Into the queue; counts one dropped when it is full (nobody published)."""
        if len(self.events) == self.events.maxlen:
            self.dropped += 1  # the deque drops the oldest
        self.events.append(ev)


class Transitions:
    """The events of what changed from one tick to the next: the goal's status (reached,
    timed out), the mode, the hold (features stale or invalid, act late). One key per kind
    of transition, so a suppressed one is superseded by the newest and the last mode change
    published is the current mode (module docstring). Loop thread, publish stage.
    """

    def __init__(self, queue: EventQueue) -> None:
        self.queue = queue
        self.last_goal_status = GoalStatus.NONE
        self.last_mode = DaemonMode.IDLE
        self.last_hold = HoldReason.NO_GOAL

    def report(self, loop: ControllerLoop, mode: DaemonMode, hold: HoldReason) -> None:
        """Queue the events for ``loop``'s tick that ended in ``mode`` and ``hold``."""
        q = self.queue
        goals = loop.goals
        status = goals.status
        if status is not self.last_goal_status:
            if status is GoalStatus.REACHED:
                q.event(
                    EventKind.GOAL_REACHED, f"goal {loop.goal_id} reached", error=goals.distance
                )
            elif status is GoalStatus.TIMED_OUT:
                q.event(
                    EventKind.GOAL_TIMEOUT, f"goal {loop.goal_id} timed out", error=goals.distance
                )
            self.last_goal_status = status
        if mode is not self.last_mode:
            policy = loop.goal_free and not loop.stopped
            by = f" (policy {loop.controller.name!r})" if policy else ""
            q.event(
                EventKind.MODE_CHANGE,
                f"mode {self.last_mode.value} -> {mode.value}{by}",
                key="mode_change",
            )
            self.last_mode = mode
        if hold is not self.last_hold:
            if hold in _FEATURE_HOLDS:
                why = loop.feature_reason
                q.event(
                    EventKind.STALE_FEATURES,
                    f"holding: {hold.name.lower().replace('_', ' ')}"
                    + (f" ({why})" if why else ""),
                    key="stale_features",
                )
            elif hold is HoldReason.ACT_LATE:
                q.event(
                    EventKind.DEADLINE_MISS,
                    "act exceeded its budget: holding this tick",
                    key="act_late",
                )
            self.last_hold = hold
