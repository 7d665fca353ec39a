"""The deadline monitor: per-stage budgets, named fallbacks, counters and slack for one tick.

A controller tick is a fixed sequence of stages (:class:`Stage`): read → act → envelope →
IK → write → publish, then learn in whatever time is left of the period (the *slack*).
Each stage has a budget (:class:`~rtdom.runtime.config.BudgetsConfig`, ms) and a named
:class:`Fallback` that the tick applies when the stage misses it:

======== ===================== ========================================================
stage    fallback              what the tick does on a miss
======== ===================== ========================================================
read     HOLD                  command zero δr this tick (inputs arrived too late)
act      HOLD                  discard the late action; command zero δr
envelope HOLD                  discard the late result; command zero δr
ik       HOLD_LAST_TARGET      do not send the late joint targets; keep the previous
write    SKIP_LEARN            the write happened; skip this tick's learning
publish  SKIP_LEARN            the state went out; skip this tick's learning
learn    SKIP_NEXT_LEARN       learning ran into the next tick; skip the next learn
======== ===================== ========================================================

Python cannot pre-empt ``act``: the rule is *measure, then decide* — if the measured time
of a stage exceeded its budget its result is discarded and the fallback is commanded
instead, so the tick's outcome never depends on a late computation. Every miss is counted
per stage; learning that finds too little slack is skipped and counted.

Timing uses ``time.perf_counter_ns`` (injectable). History lives in fixed-size rings
(numpy int64, one row per stage) for telemetry; nothing grows per tick.

Threading: one monitor per loop thread; every method runs on that thread at the tick rate,
except :meth:`snapshot` and :meth:`recent_ns`, which allocate and are meant for the state
message (once per tick) or for telemetry off the hot path.
"""

from __future__ import annotations

import enum
import time
from collections.abc import Callable, Mapping
from types import TracebackType
from typing import Any

import numpy as np

from rtdom.runtime.config import BudgetsConfig, LoopConfig

__all__ = ["DEFAULT_FALLBACKS", "DeadlineMonitor", "Fallback", "Stage", "StageTimer"]


class Stage(enum.IntEnum):
    """The stages of one controller tick, in execution order."""

    READ = 0
    ACT = 1
    ENVELOPE = 2
    IK = 3
    WRITE = 4
    PUBLISH = 5
    LEARN = 6

    @property
    def label(self) -> str:
        """Lower-case name used in config keys and telemetry (``act``, ``ik``, …)."""
        return self.name.lower()


N_STAGES = len(Stage)


class Fallback(enum.Enum):
    """What a tick does instead when a stage misses its budget."""

    #: Command zero δr (hold the TCPs where they are) instead of the late result.
    HOLD = "hold"
    #: Keep the previous joint targets; the late IK result is not written.
    HOLD_LAST_TARGET = "hold_last_target"
    #: The late work is done and cannot be undone; skip this tick's learning to win time back.
    SKIP_LEARN = "skip_learn"
    #: Learning overran into the next period; skip the next tick's learning.
    SKIP_NEXT_LEARN = "skip_next_learn"


DEFAULT_FALLBACKS: Mapping[Stage, Fallback] = {
    Stage.READ: Fallback.HOLD,
    Stage.ACT: Fallback.HOLD,
    Stage.ENVELOPE: Fallback.HOLD,
    Stage.IK: Fallback.HOLD_LAST_TARGET,
    Stage.WRITE: Fallback.SKIP_LEARN,
    Stage.PUBLISH: Fallback.SKIP_LEARN,
    Stage.LEARN: Fallback.SKIP_NEXT_LEARN,
}

_NOT_RUN = -1  # ring value for a stage that did not run in a tick


class StageTimer:
    """Context manager timing one stage (preallocated, one per stage).

    ``on_time`` is set on exit: False when the stage missed its budget. An exception raised
    inside the block still records the duration and keeps unwinding (never masked).
    """

    __slots__ = ("_monitor", "_stage", "on_time")

    def __init__(self, monitor: DeadlineMonitor, stage: Stage) -> None:
        self._monitor = monitor
        self._stage = stage
        self.on_time = True

    def __enter__(self) -> StageTimer:
        self._monitor.begin(self._stage)
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.on_time = self._monitor.end(self._stage)


class DeadlineMonitor:
    """Per-stage budgets and fallbacks for a loop of period ``period_s`` (loop thread).

    Per tick: :meth:`begin_tick`, then :meth:`begin` / :meth:`end` (or ``with
    monitor.stage(s)``) around each stage, :meth:`should_learn` before learning, and
    :meth:`end_tick` last.

    Args:
        budgets: per-stage budgets [ms].
        period_s: the loop period [s]; slack is measured against it.
        window: ticks kept in the duration rings.
        now_ns: the time source [ns] (default ``time.perf_counter_ns``; inject for tests).
        fallbacks: overrides of :data:`DEFAULT_FALLBACKS`.
    """

    def __init__(
        self,
        budgets: BudgetsConfig,
        period_s: float,
        *,
        window: int = 256,
        now_ns: Callable[[], int] = time.perf_counter_ns,
        fallbacks: Mapping[Stage, Fallback] | None = None,
    ) -> None:
        if not (period_s > 0.0 and period_s < float("inf")):
            raise ValueError(f"period_s: must be a finite number > 0 (got {period_s})")
        if window < 1:
            raise ValueError(f"window: must be >= 1 (got {window})")
        self.period_ns = round(period_s * 1e9)
        self.budget_ns = np.array(
            [round(getattr(budgets, f"{s.label}_ms") * 1e6) for s in Stage], dtype=np.int64
        )
        if np.any(self.budget_ns <= 0):
            raise ValueError("budgets: every stage budget must be > 0 ms")
        merged = dict(DEFAULT_FALLBACKS)
        if fallbacks is not None:
            for stage, fb in fallbacks.items():
                if not isinstance(stage, Stage) or not isinstance(fb, Fallback):
                    raise TypeError(
                        f"fallbacks: expected Stage -> Fallback (got {stage!r}: {fb!r})"
                    )
                merged[stage] = fb
        self._fallbacks: tuple[Fallback, ...] = tuple(merged[s] for s in Stage)
        # Bit masks (bit = stage) of the stages whose miss asks for a hold / a learn skip.
        self._hold_mask = sum(1 << s for s in Stage if merged[s] is Fallback.HOLD)
        self._skip_learn_mask = sum(1 << s for s in Stage if merged[s] is Fallback.SKIP_LEARN)
        self._now_ns = now_ns
        self.window = int(window)
        # Python ints for the per-stage hot-path state (cheaper than numpy scalars).
        self._budget = [int(b) for b in self.budget_ns]
        self._begin_ns = [0] * N_STAGES
        self._last_ns = [_NOT_RUN] * N_STAGES
        self._misses = [0] * N_STAGES
        self._ring = np.full((N_STAGES, self.window), _NOT_RUN, dtype=np.int64)
        self._compute_ring = np.full(self.window, _NOT_RUN, dtype=np.int64)
        self._timers = tuple(StageTimer(self, s) for s in Stage)
        self._col = -1
        self._tick_start_ns = 0
        self._jitter_ns = 0
        self._tick_miss_mask = 0
        self._skip_next_learn = False
        self.ticks = 0  #: ticks completed (end_tick calls)
        self.ticks_with_miss = 0  #: ticks in which at least one stage missed its budget
        self.learn_skipped = 0  #: learns skipped for lack of slack or by a fallback
        self.last_compute_ns = 0  #: previous tick's work time, begin_tick → end_tick less idle [ns]
        self.last_slack_ns = 0  #: previous tick's slack at end_tick [ns]

    @classmethod
    def from_config(
        cls, cfg: LoopConfig, *, now_ns: Callable[[], int] = time.perf_counter_ns
    ) -> DeadlineMonitor:
        """A monitor with the budgets, period and window of a :class:`LoopConfig`."""
        return cls(cfg.budgets, cfg.period_s, window=cfg.telemetry_window, now_ns=now_ns)

    # -- per tick ------------------------------------------------------------------------

    def begin_tick(self, jitter_ns: int = 0) -> None:
        """Start timing a tick. ``jitter_ns``: how late the tick started versus its slot
        (``TickInfo.jitter_ns``, ≥ 0 counts against the slack) [ns]."""
        self._tick_start_ns = self._now_ns()
        self._jitter_ns = max(int(jitter_ns), 0)
        self._col = (self._col + 1) % self.window
        self._ring[:, self._col] = _NOT_RUN
        for i in range(N_STAGES):
            self._last_ns[i] = _NOT_RUN
        self._tick_miss_mask = 0

    def begin(self, stage: Stage) -> None:
        """Mark the start of ``stage``."""
        self._begin_ns[stage] = self._now_ns()

    def end(self, stage: Stage, idle_ns: int = 0) -> bool:
        """Mark the end of ``stage``; True when it met its budget, False on a miss (counted;
        apply :meth:`fallback`). ``idle_ns``: time the stage spent waiting, not working (the
        read stage's bounded wait for a due frame, which has its own bound,
        ``loop.feature_wait_ms``); it is left out of the stage's time and budget [ns]."""
        dur = self._now_ns() - self._begin_ns[stage] - max(int(idle_ns), 0)
        self._last_ns[stage] = dur
        if self._col >= 0:
            self._ring[stage, self._col] = dur
        if dur > self._budget[stage]:
            self._misses[stage] += 1
            self._tick_miss_mask |= 1 << stage
            if self._fallbacks[stage] is Fallback.SKIP_NEXT_LEARN:
                self._skip_next_learn = True
            return False
        return True

    def stage(self, stage: Stage) -> StageTimer:
        """``with monitor.stage(Stage.ACT) as t: …`` then ``t.on_time`` (preallocated)."""
        return self._timers[stage]

    def elapsed_ns(self) -> int:
        """Time since the tick's slot began (start lateness included) [ns]."""
        return self._now_ns() - self._tick_start_ns + self._jitter_ns

    def slack_ns(self) -> int:
        """Time left in the current period [ns]; negative once the tick has overrun."""
        return self.period_ns - self.elapsed_ns()

    def should_learn(self) -> bool:
        """Whether learning may start now: no learning-skip fallback is pending and the
        slack covers the learn budget. A False answer counts as a skipped learn."""
        skip = self._skip_next_learn or bool(self._tick_miss_mask & self._skip_learn_mask)
        self._skip_next_learn = False
        if skip or self.slack_ns() < self._budget[Stage.LEARN]:
            self.learn_skipped += 1
            return False
        return True

    def end_tick(self, idle_ns: int = 0) -> int:
        """Finish the tick: record its compute time and return it [ns].

        ``idle_ns``: time within the tick spent waiting rather than working (the read
        stage's wait for a due frame); it is not compute, but it is used up, so it still
        counts against the slack.
        """
        elapsed = self._now_ns() - self._tick_start_ns
        compute = elapsed - idle_ns
        self.last_compute_ns = compute
        self.last_slack_ns = self.period_ns - elapsed - self._jitter_ns
        if self._col >= 0:
            self._compute_ring[self._col] = compute
        self.ticks += 1
        if self._tick_miss_mask:
            self.ticks_with_miss += 1
        return compute

    # -- queries -------------------------------------------------------------------------

    def fallback(self, stage: Stage) -> Fallback:
        """The named fallback of ``stage``."""
        return self._fallbacks[stage]

    def missed(self, stage: Stage) -> bool:
        """Whether ``stage`` missed its budget in the current (or last finished) tick."""
        return bool(self._tick_miss_mask & (1 << stage))

    @property
    def any_missed(self) -> bool:
        """Whether any stage missed its budget in the current (or last finished) tick."""
        return self._tick_miss_mask != 0

    @property
    def hold_requested(self) -> bool:
        """Whether a miss this tick calls for :attr:`Fallback.HOLD` (command zero δr)."""
        return bool(self._tick_miss_mask & self._hold_mask)

    def misses(self, stage: Stage) -> int:
        """Misses of ``stage`` since construction."""
        return self._misses[stage]

    def last_ns(self, stage: Stage) -> int:
        """Duration of ``stage`` in the current (or last) tick [ns]; -1 if it did not run."""
        return self._last_ns[stage]

    def budget_ms(self, stage: Stage) -> float:
        """The budget of ``stage`` [ms]."""
        return self._budget[stage] * 1e-6

    def recent_ns(self, stage: Stage | None = None) -> np.ndarray:
        """The last ``window`` durations of ``stage`` (or the tick compute times when None),
        oldest first, ticks where it did not run left out [ns]. Allocates (telemetry)."""
        row = self._compute_ring if stage is None else self._ring[stage]
        if self._col < 0:
            return np.empty(0, dtype=np.int64)
        ordered = np.roll(row, -(self._col + 1))
        return ordered[ordered != _NOT_RUN]

    def snapshot(self) -> dict[str, Any]:
        """Counters and the last tick's figures for the state message (plain types).

        Keys: ``ticks``, ``ticks_with_miss``, ``learn_skipped``, ``misses`` (per stage),
        ``last_ms`` (per stage, None when it did not run), ``budget_ms`` (per stage),
        ``prev_compute_ms`` (Polymetis' ``prev_controller_latency_ms``),
        ``prev_slack_ms``, ``compute_max_ms`` (over the ring window).
        """
        valid = self._compute_ring[self._compute_ring != _NOT_RUN]
        return {
            "ticks": self.ticks,
            "ticks_with_miss": self.ticks_with_miss,
            "learn_skipped": self.learn_skipped,
            "misses": {s.label: self._misses[s] for s in Stage},
            "last_ms": {
                s.label: (None if self._last_ns[s] == _NOT_RUN else self._last_ns[s] * 1e-6)
                for s in Stage
            },
            "budget_ms": {s.label: self._budget[s] * 1e-6 for s in Stage},
            "prev_compute_ms": self.last_compute_ns * 1e-6,
            "prev_slack_ms": self.last_slack_ns * 1e-6,
            "compute_max_ms": float(valid.max()) * 1e-6 if valid.size else 0.0,
        }
