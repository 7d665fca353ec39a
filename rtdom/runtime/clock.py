"""The loop clock: one object that paces a control loop in one of three explicit modes.

- :attr:`ClockMode.WALL_PERIODIC` — the daemon on a PC. Tick ``k`` is scheduled at the
  absolute time ``t0 + k·period`` on ``time.monotonic_ns()``; the clock never sleeps a
  relative interval, so scheduling errors do not accumulate. When the work of a tick runs
  past the next slot (an *overrun*) the missed slots are counted and skipped: the loop
  resumes at the next slot still in the future, with no burst of catch-up ticks
  (ros2_control's ``controller_manager`` does the same). Overrun warnings go through
  :mod:`logging`, at most one per ``warn_interval_s``; each warning carries the counts
  suppressed since the previous one, so throttling hides nothing.
- :attr:`ClockMode.SIM_STEPPED` — lockstep with a simulated world. ``tick()`` never sleeps:
  it advances a virtual clock by exactly one period (and calls the optional ``pace``
  callable, e.g. the world's step over one control period, on every tick after the first,
  so world time and clock time agree), so runs are deterministic and as fast as the
  computation allows.
- :attr:`ClockMode.HARDWARE_CLOCKED` — the robot sets the rate (EGM). ``tick()`` calls the
  blocking ``pace`` callable (e.g. the backend's ``read``) and stamps the tick when it
  returns; the configured period is only the nominal rate used for jitter and for counting
  cycles the hardware skipped.

Sleeping: ``time.sleep`` on Linux wakes 50–100 µs late (the default timer slack is 50 µs),
so the wall-periodic clock sleeps until ``spin_ns`` before the slot and busy-waits the rest.
Measured on the 2-core development machine, 300 ticks at 100 Hz, wake-up lateness
p50 / p99 / max: sleep only 72 / 85 / 398 µs; 50 µs spin 20 / 25 / 33 µs; 200 µs spin
0.2 / 0.2 / 0.3 µs. The default 200 µs spin costs 0.6 % of one core at 30 Hz.

Threading: a clock belongs to the one thread that runs the loop. ``tick()`` reuses one
:class:`TickInfo` (no allocation per tick); copy its fields if you keep them.
"""

from __future__ import annotations

import enum
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from rtdom.runtime.config import LoopConfig

__all__ = ["ClockMode", "FakeTime", "LoopClock", "TickInfo"]

_log = logging.getLogger(__name__)

NowNs = Callable[[], int]
Sleep = Callable[[float], None]


class ClockMode(enum.Enum):
    """How the loop is paced (TOML spelling is the value)."""

    WALL_PERIODIC = "wall_periodic"
    SIM_STEPPED = "sim_stepped"
    HARDWARE_CLOCKED = "hardware_clocked"


@dataclass(slots=True)
class TickInfo:
    """What the clock knows about the tick just started (one instance, reused per tick).

    Times are on the clock's time base: ``time.monotonic_ns()`` (wall-periodic,
    hardware-clocked) or the virtual clock (sim-stepped) [ns].
    """

    index: int = -1  #: ticks returned since start(), 0-based
    slot: int = -1  #: schedule slot k (index plus every skipped slot); wall-periodic / sim
    scheduled_ns: int = 0  #: when this tick should have started [ns]
    start_ns: int = 0  #: when it did start [ns]
    jitter_ns: int = 0  #: start_ns − scheduled_ns [ns]; ≥ 0 except for hardware pacing
    missed: int = 0  #: cycles skipped just before this tick (0 when on time)
    dt_ns: int = 0  #: measured start-to-start time since the previous tick [ns] (0 on the first)
    result: object = None  #: what the hardware-clocked pace callable returned (else None)

    @property
    def dt_s(self) -> float:
        """Measured start-to-start time since the previous tick [s]."""
        return self.dt_ns * 1e-9


class FakeTime:
    """A manual monotonic time source for tests and lockstep tools (shipped test double).

    ``now_ns()`` returns the current fake time and advances it by ``auto_advance_ns`` per
    call (so a busy-wait on it terminates); ``sleep(s)`` advances it by ``s`` seconds and
    records the request. ``advance(ns)`` models work that takes time.
    """

    def __init__(self, start_ns: int = 1_000_000_000, *, auto_advance_ns: int = 0) -> None:
        self.t_ns = int(start_ns)
        self.auto_advance_ns = int(auto_advance_ns)
        self.sleeps_s: list[float] = []

    def now_ns(self) -> int:
        t = self.t_ns
        self.t_ns += self.auto_advance_ns
        return t

    def sleep(self, seconds: float) -> None:
        if seconds < 0:
            raise ValueError(f"seconds: must be >= 0 (got {seconds})")
        self.sleeps_s.append(seconds)
        self.t_ns += round(seconds * 1e9)

    def advance(self, ns: int) -> None:
        self.t_ns += int(ns)


class LoopClock:
    """Paces a loop at ``period_s`` in one :class:`ClockMode` (runs on the loop thread).

    Args:
        mode: the pacing mode.
        period_s: nominal tick period [s], > 0.
        pace: blocking callable that sets the rate in ``HARDWARE_CLOCKED`` mode (required
            there, e.g. ``backend.read``; its return value is put in ``TickInfo.result``);
            in ``SIM_STEPPED`` mode an optional callable that advances the world by one
            period, run on every tick but the first. Not allowed in ``WALL_PERIODIC``
            mode. A hardware read must time out (e.g. after a few periods) so that a
            stop request is seen even when the robot stops sending.
        spin_ns: wall-periodic only: busy-wait the final ``spin_ns`` before a slot [ns].
        warn_interval_s: at most one overrun warning per this interval [s].
        now_ns, sleep: the time source and sleep function (injectable for tests; defaults
            ``time.monotonic_ns`` and ``time.sleep``). Unused in sim-stepped mode.
        sim_start_ns: the virtual clock's time at slot 0 in sim-stepped mode [ns].
        logger: where overrun warnings go.
    """

    def __init__(
        self,
        mode: ClockMode,
        period_s: float,
        *,
        pace: Callable[[], object] | None = None,
        spin_ns: int = 200_000,
        warn_interval_s: float = 1.0,
        now_ns: NowNs = time.monotonic_ns,
        sleep: Sleep = time.sleep,
        sim_start_ns: int = 0,
        logger: logging.Logger | None = None,
    ) -> None:
        if not isinstance(mode, ClockMode):
            raise TypeError(f"mode: must be a ClockMode (got {mode!r})")
        if not (period_s > 0.0 and period_s < float("inf")):
            raise ValueError(f"period_s: must be a finite number > 0 (got {period_s})")
        if spin_ns < 0:
            raise ValueError(f"spin_ns: must be >= 0 (got {spin_ns})")
        if not warn_interval_s > 0.0:
            raise ValueError(f"warn_interval_s: must be > 0 (got {warn_interval_s})")
        if mode is ClockMode.HARDWARE_CLOCKED and pace is None:
            raise ValueError("pace: HARDWARE_CLOCKED needs the backend's blocking read")
        if mode is ClockMode.WALL_PERIODIC and pace is not None:
            raise ValueError("pace: WALL_PERIODIC is paced by the monotonic clock; pass None")
        self.mode = mode
        self.period_ns = round(period_s * 1e9)
        if self.period_ns <= 0:
            raise ValueError(f"period_s: rounds to 0 ns (got {period_s})")
        self._pace = pace
        self._spin_ns = int(spin_ns)
        self._warn_interval_ns = round(warn_interval_s * 1e9)
        self._now_ns = now_ns
        self._sleep = sleep
        self._sim_start_ns = int(sim_start_ns)
        self._log = logger or _log
        self._info = TickInfo()
        self._started = False
        self._t0_ns = 0
        self._sim_now_ns = self._sim_start_ns
        #: overrun events (ticks that started after one or more skipped cycles)
        self.overruns = 0
        #: cycles skipped in total
        self.missed_cycles = 0
        self._last_warn_ns: int | None = None
        self._suppressed_overruns = 0
        self._suppressed_missed = 0

    @classmethod
    def from_config(
        cls,
        cfg: LoopConfig,
        *,
        pace: Callable[[], object] | None = None,
        now_ns: NowNs = time.monotonic_ns,
        sleep: Sleep = time.sleep,
        logger: logging.Logger | None = None,
    ) -> LoopClock:
        """A clock with the rate, mode, spin and warning interval of ``cfg``."""
        return cls(
            ClockMode(cfg.mode),
            cfg.period_s,
            pace=pace,
            spin_ns=round(cfg.spin_us * 1e3),
            warn_interval_s=cfg.overrun_warn_interval_s,
            now_ns=now_ns,
            sleep=sleep,
            logger=logger,
        )

    @property
    def period_s(self) -> float:
        """Nominal tick period [s]."""
        return self.period_ns * 1e-9

    @property
    def started(self) -> bool:
        return self._started

    def start(self) -> None:
        """Reset the schedule: the next ``tick()`` is slot 0, starts immediately and anchors
        ``t0`` (wall-periodic) or restarts the virtual clock at ``sim_start_ns`` (sim).

        Call again after a pause to re-anchor rather than count the pause as overrun.
        The overrun and missed-cycle counters are kept.
        """
        self._started = True
        self._info.index = -1
        self._info.slot = -1
        if self.mode is ClockMode.SIM_STEPPED:
            self._sim_now_ns = self._sim_start_ns
            self._t0_ns = self._sim_start_ns

    def now_ns(self) -> int:
        """The clock's current time [ns]: virtual in sim-stepped mode, else monotonic."""
        if self.mode is ClockMode.SIM_STEPPED:
            return self._sim_now_ns
        return self._now_ns()

    def shift_phase(self, delta_ns: int) -> int:
        """Move the wall-periodic schedule by ``delta_ns`` [ns] (positive: later); returns the
        shift applied.

        The schedule stays absolute (``t0 + k·period``); only ``t0`` moves. The shift is cut
        so the next slot stays at least one spin interval in the future, so it can never
        cause an overrun. Used to lock the loop's phase to its input (the camera). No-op in
        the other modes.
        """
        if self.mode is not ClockMode.WALL_PERIODIC or self._info.index < 0:
            return 0
        now = self._now_ns()
        next_slot = self._t0_ns + (self._info.slot + 1) * self.period_ns
        room = next_slot - now - 2 * self._spin_ns
        shift = int(delta_ns)
        if shift < 0:
            shift = max(shift, -max(room, 0))
        self._t0_ns += shift
        return shift

    def next_slot_ns(self) -> int:
        """Scheduled start of the next slot [ns] (nominal for hardware pacing)."""
        info = self._info
        if info.index < 0:  # slot 0 starts at the first tick(): now
            return self._sim_start_ns if self.mode is ClockMode.SIM_STEPPED else self._now_ns()
        if self.mode is ClockMode.HARDWARE_CLOCKED:
            return info.start_ns + self.period_ns
        return self._t0_ns + (info.slot + 1) * self.period_ns

    def tick(self) -> TickInfo:
        """Wait for (or step to) the next tick and describe it. Never raises in the loop,
        except what a hardware-clocked ``pace`` callable raises.

        Returns the clock's single :class:`TickInfo`, updated in place.
        """
        if not self._started:
            self.start()
        if self.mode is ClockMode.WALL_PERIODIC:
            self._tick_wall()
        elif self.mode is ClockMode.SIM_STEPPED:
            self._tick_sim()
        else:
            self._tick_hardware()
        return self._info

    # -- modes ---------------------------------------------------------------------------

    def _tick_wall(self) -> None:
        info = self._info
        prev_start = info.start_ns
        first = info.index < 0
        now = self._now_ns()
        if first:
            # Slot 0 is now: the schedule is anchored on the first tick, not on start().
            self._t0_ns = now
        slot = 0 if first else info.slot + 1
        target = self._t0_ns + slot * self.period_ns
        missed = 0
        if now > target:
            # The previous tick's work ran past this slot: skip every slot whose start
            # has passed and resume at the next one in the future (no catch-up burst).
            late = now - target
            missed = -(-late // self.period_ns)  # ceil
            slot += missed
            target += missed * self.period_ns
            self._record_overrun(missed, now, late)
        self._sleep_until(target, now)
        start = self._now_ns()
        info.index += 1
        info.slot = slot
        info.scheduled_ns = target
        info.start_ns = start
        info.jitter_ns = start - target
        info.missed = missed
        info.dt_ns = 0 if first else start - prev_start
        info.result = None

    def _sleep_until(self, target_ns: int, now_ns: int) -> None:
        remaining = target_ns - now_ns
        if remaining > self._spin_ns:
            self._sleep((remaining - self._spin_ns) * 1e-9)
        # A coarse sleep can wake early (signals) or late; spin the rest on the
        # absolute target so the schedule stays exact.
        now = self._now_ns()
        while now < target_ns:
            if target_ns - now > self._spin_ns:
                self._sleep((target_ns - now - self._spin_ns) * 1e-9)
            now = self._now_ns()

    def _tick_sim(self) -> None:
        info = self._info
        first = info.index < 0
        slot = 0 if first else info.slot + 1
        t = self._t0_ns + slot * self.period_ns
        if self._pace is not None and not first:
            # Step the world from the previous slot to this one, so that after tick()
            # the world's time and the clock's agree (slot 0 is the initial state).
            self._pace()
        self._sim_now_ns = t
        info.index += 1
        info.slot = slot
        info.scheduled_ns = t
        info.start_ns = t
        info.jitter_ns = 0
        info.missed = 0
        info.dt_ns = 0 if first else self.period_ns
        info.result = None

    def _tick_hardware(self) -> None:
        info = self._info
        prev_start = info.start_ns
        first = info.index < 0
        # __init__ guarantees a pace callable in this mode.
        result = self._pace() if self._pace is not None else None
        start = self._now_ns()
        missed = 0
        if first:
            scheduled = start
            dt = 0
        else:
            scheduled = prev_start + self.period_ns
            dt = start - prev_start
            # The hardware skipped cycles if the gap is closer to 2, 3, … periods than to one.
            cycles = (dt + self.period_ns // 2) // self.period_ns
            if cycles > 1:
                missed = cycles - 1
                self._record_overrun(missed, start, dt - self.period_ns)
        info.index += 1
        info.slot = info.slot + 1 + missed
        info.scheduled_ns = scheduled
        info.start_ns = start
        info.jitter_ns = start - scheduled
        info.missed = missed
        info.dt_ns = dt
        info.result = result

    # -- overrun accounting ----------------------------------------------------------------

    def _record_overrun(self, missed: int, now_ns: int, late_ns: int) -> None:
        self.overruns += 1
        self.missed_cycles += missed
        self._suppressed_overruns += 1
        self._suppressed_missed += missed
        if self._last_warn_ns is not None and now_ns - self._last_warn_ns < self._warn_interval_ns:
            return
        rate_hz = 1e9 / self.period_ns
        extra = ""
        if self._suppressed_overruns > 1:
            extra = (
                f"; {self._suppressed_overruns} overruns and {self._suppressed_missed} missed "
                f"cycles since the last warning"
            )
        self._log.warning(
            "Overrun: the loop missed its %.4g Hz rate by %.3f ms (missed cycles: %d; "
            "total overruns %d, missed cycles %d%s)",
            rate_hz,
            late_ns * 1e-6,
            missed,
            self.overruns,
            self.missed_cycles,
            extra,
        )
        self._last_warn_ns = now_ns
        self._suppressed_overruns = 0
        self._suppressed_missed = 0
