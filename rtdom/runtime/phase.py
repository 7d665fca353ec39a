"""Phase lock of the daemon's schedule to the camera: learn when features arrive, tick after.

The daemon ticks on an absolute wall-periodic schedule (:class:`~rtdom.runtime.clock.LoopClock`)
at the camera's rate, but the two are not in phase: a feature message arrives at some point of
the daemon's period, after the frame's capture, render or transfer and the extraction, each
with its own jitter. A tick that starts just before a frame arrives commands from the previous
frame, a whole period (33 ms) late; one that starts long after wastes the difference.

:class:`ArrivalPhaseLock` keeps the arrival *phases* of the last ``window`` feature messages
(receive time modulo the period, in the fixed frame of the monotonic clock, so shifting the
schedule does not move the samples) and places the tick ``margin_ns`` after the ``quantile``
of those phases (a negative margin: before it). The quantile is taken on the circle,
unwrapped around the samples' circular mean, so a distribution that straddles the period
boundary is handled like any other.

Where in the spread to start (the daemon's ``loop.phase_quantile``, ``loop.phase_lead_ms``,
``loop.feature_wait_ms``): a frame that is in before the tick waits for the tick's start; one
that comes during the read stage's bounded wait is taken the moment it arrives; one later
than the wait is a period late. So the tick starts *before* most arrivals and the wait spans
the late tail: the shipped 0.95 quantile, −3 ms and a 7 ms wait cover arrivals up to 4 ms
after the 95 % point, and frames in the bulk are waited for, not waited on. Measured on the
2-core machine (``tools/bench_loop.py --seconds 40 --rt-priority 50 --camera markers``,
alternated on an idle machine, 2026-12-18): ``feature_to_command`` p50 2.2 / 3.6 ms and p99
5.5 / 5.3 ms, against 4.3 / 5.2 ms and 8.5 / 8.5 ms with the earlier setting (0.95, +0.5 ms
after it, 5 ms wait), which started every tick after nearly every frame and so added the
whole spread of the arrivals (about 6 ms) to the typical frame.

Why 0.95 and not the 0.99 of 2026-12-18 to 12-25: with the 90-sample window the 0.99
quantile is the latest arrival of the last 3 s, and the simulated camera sends a few frames
7-13 ms late (a long physics chunk; 4-9 in a 40 s run). Each of them put the ticks ~7 ms after
the bulk for 3 s, so every other frame waited for the tick. The 0.95 quantile ignores up to
four such frames per window. Five 40 s runs each, alternated (2026-12-25):
``feature_to_command`` p99 5.9-7.6 ms against 8.1-10.9 ms. With it goes the read stage's rule
for last period's frame (:meth:`rtdom.runtime.loop.ControllerLoop._newest_sample`), without
which a late frame can start a chain of frames each taken a period late; the daemon enables
the rule while :attr:`spread_ns` is under the frame wait (``frames_periodic``), so an
irregular stream is not waited on. Five more runs of that build: p99 2.3-2.9 ms, 0 misses.
The cost of any setting: a frame later than the wait's end waits a whole period.

Why learned rather than a fixed lead: the spread of the arrival phase is a property of the
machine and its load (measured on the 2-core development machine: with the daemon under
SCHED_FIFO and perception not, frames came later than a fixed 1 ms lead plus the 5 ms wait
often enough that ``feature_to_command`` p99 was 32 ms — the previous frame). The lock follows
a camera whose clock drifts against the host's (a window of 90 samples is 3 s at 30 Hz).

Thread: the daemon's loop thread, in the slack after the tick's work. ``observe`` and
``correction_ns`` do not allocate (preallocated rings, in-place sort).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["ArrivalPhaseLock"]


class ArrivalPhaseLock:
    """Where in the period features arrive, and how far to move the schedule to tick after.

    Args:
        period_ns: the loop period [ns].
        quantile: fraction of arrivals the tick should start after, in (0, 1].
        margin_ns: start this long after that quantile [ns]; negative: that long before it
            (the caller then waits for the frame), |margin_ns| < period_ns / 2.
        window: arrivals kept (the newest ``window``).
        min_samples: no correction before this many arrivals.
        max_step_ns: largest shift per call [ns] (no bunching of ticks; the lock settles in a
            few seconds).
        gain: fraction of the phase error corrected per call, in (0, 1].
    """

    def __init__(
        self,
        period_ns: int,
        *,
        quantile: float = 0.95,
        margin_ns: int = 500_000,
        window: int = 90,
        min_samples: int = 10,
        max_step_ns: int = 500_000,
        gain: float = 0.5,
    ) -> None:
        if period_ns <= 0:
            raise ValueError(f"period_ns: must be > 0 (got {period_ns})")
        if not 0.0 < quantile <= 1.0:
            raise ValueError(f"quantile: must be in (0, 1] (got {quantile})")
        if not -period_ns / 2 < margin_ns < period_ns / 2:
            raise ValueError(f"margin_ns: must be in (-period_ns/2, period_ns/2) (got {margin_ns})")
        if window < 2 or not 1 <= min_samples <= window:
            raise ValueError(
                f"window, min_samples: need window >= 2 and 1 <= min_samples <= window "
                f"(got {window}, {min_samples})"
            )
        if max_step_ns <= 0 or not 0.0 < gain <= 1.0:
            raise ValueError(f"max_step_ns > 0 and gain in (0, 1] (got {max_step_ns}, {gain})")
        self.period_ns = int(period_ns)
        self.quantile = float(quantile)
        self.margin_ns = int(margin_ns)
        self.min_samples = int(min_samples)
        self.max_step_ns = int(max_step_ns)
        self.gain = float(gain)
        self._phase = np.zeros(window)  # arrival phase [rad] in [0, 2π)
        self._cos = np.zeros(window)
        self._sin = np.zeros(window)
        self._unwrapped = np.zeros(window)
        self._n = 0
        #: The arrival-phase quantile the schedule aims at, [ns] into the period (NaN before
        #: ``min_samples`` arrivals).
        self.target_phase_ns = math.nan
        #: Spread of the arrival phase, quantile minus median [ns] (NaN before min_samples).
        self.spread_ns = math.nan

    @property
    def samples(self) -> int:
        """Arrivals observed so far (not capped at the window)."""
        return self._n

    def observe(self, recv_ns: int) -> None:
        """Record one feature arrival at ``recv_ns`` (``time.monotonic_ns()``) [ns]."""
        i = self._n % self._phase.size
        phase = (recv_ns % self.period_ns) * (2.0 * math.pi / self.period_ns)
        self._phase[i] = phase
        self._cos[i] = math.cos(phase)
        self._sin[i] = math.sin(phase)
        self._n += 1

    def correction_ns(self, next_slot_ns: int) -> int:
        """How far to move the schedule whose next slot is at ``next_slot_ns`` [ns] (positive:
        later), so that ticks start ``margin_ns`` after the arrival-phase quantile; 0 until
        ``min_samples`` arrivals. Bounded by ``max_step_ns``."""
        n = min(self._n, self._phase.size)
        if n < self.min_samples:
            return 0
        two_pi = 2.0 * math.pi
        centre = math.atan2(float(self._sin[:n].sum()), float(self._cos[:n].sum()))
        u = self._unwrapped[:n]
        # Unwrap around the circular mean into [centre - π, centre + π).
        np.subtract(self._phase[:n], centre - math.pi, out=u)
        np.mod(u, two_pi, out=u)
        u.sort()
        k = min(n - 1, max(0, math.ceil(self.quantile * n) - 1))
        to_ns = self.period_ns / two_pi
        q_ns = (u[k] + centre - math.pi) * to_ns
        self.spread_ns = (u[k] - u[(n - 1) // 2]) * to_ns
        self.target_phase_ns = q_ns % self.period_ns
        target = q_ns + self.margin_ns
        err = (target - next_slot_ns) % self.period_ns  # in [0, period)
        if err >= self.period_ns / 2:
            err -= self.period_ns  # the shorter way round
        step = self.gain * err
        return round(max(-self.max_step_ns, min(self.max_step_ns, step)))
