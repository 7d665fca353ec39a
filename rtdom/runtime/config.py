"""Config sections of the controller daemon's loop and of the safety envelope.

:class:`LoopConfig` (``[loop]``) sets the tick rate, the clock mode, the per-stage deadline
budgets, the feature watchdog and the real-time options (the safety envelope's section,
``EnvelopeConfig``, lives in :mod:`rtdom.motion.config`). These are frozen
dataclasses built with :func:`rtdom.schema.param`, so ``rtdom.schema.build(LoopConfig, table)``
rejects unknown keys, wrong types, ranges and broken invariants before anything starts.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Literal

from rtdom.schema import param

#: The loop clock's modes as spelled in TOML (``rtdom.runtime.clock.ClockMode`` values).
ClockModeName = Literal["wall_periodic", "sim_stepped", "hardware_clocked"]


@dataclass(frozen=True)
class BudgetsConfig:
    """Per-stage compute budgets of one controller tick [ms].

    A stage that runs past its budget is a *miss*: it is counted and its named fallback
    applies (see :mod:`rtdom.runtime.deadline`). ``learn_ms`` is the slack a tick must have
    left after the write and publish for learning to start; without it, learning is
    skipped and counted. The sum of all budgets must leave room in the period.

    The defaults are set from the largest stage times measured on the 2-core development
    machine (``tools/bench_loop.py --seconds 40 --rt-priority 50 --camera markers``, eleven
    runs, 2026-12-18): read ≤ 2.0 ms on a quiet machine (budget 4), act ≤ 1.5 (5), IK ≤ 3.5
    (5), publish ≤ 1.8 (2), learn ≤ 6.6 (7: FO-GPR's input rescale rebuilds its factor,
    O(M³), about 3 ms of it; with the earlier 5 ms that rebuild was a miss in most runs).
    """

    read_ms: float = param(
        4.0,
        "read features, goal and robot state [ms] (the bounded wait for a due frame, "
        "loop.feature_wait_ms, is not counted)",
        gt=0.0,
        le=1000.0,
    )
    act_ms: float = param(
        5.0, "controller act(); late result is discarded for hold [ms]", gt=0.0, le=1000.0
    )
    envelope_ms: float = param(1.0, "safety envelope [ms]", gt=0.0, le=1000.0)
    ik_ms: float = param(5.0, "inverse kinematics [ms]", gt=0.0, le=1000.0)
    write_ms: float = param(2.0, "write joint targets to the servo [ms]", gt=0.0, le=1000.0)
    publish_ms: float = param(2.0, "publish the state message [ms]", gt=0.0, le=1000.0)
    learn_ms: float = param(
        7.0, "slack needed to start learn() after the write (FO-GPR update) [ms]", gt=0.0, le=1000.0
    )

    def total_ms(self) -> float:
        """Sum of every stage budget [ms]."""
        return float(sum(getattr(self, f.name) for f in fields(self)))


@dataclass(frozen=True)
class RealtimeConfig:
    """Real-time discipline of the loop thread; each refusal by the OS is logged, never fatal."""

    sched_fifo_priority: int = param(
        0, "SCHED_FIFO priority of the loop thread, 1-99; 0 = off (normal scheduling)", ge=0, le=99
    )
    cpu_affinity: tuple[int, ...] = param(
        (), "CPUs the loop thread may run on; empty = off (inherit)", ge=0, le=4095
    )
    mlock: bool = param(False, "lock all current and future memory (mlockall) to avoid paging")
    gc_freeze: bool = param(
        True, "after start: freeze the objects allocated so far and disable the automatic GC"
    )
    gc_slack_ms: float = param(
        1.0, "slack a tick must have left to run a young-generation GC pass [ms]", gt=0.0
    )
    gil_switch_ms: float = param(
        0.1,
        "Python's GIL switch interval in this process [ms] (sys.setswitchinterval; Python's "
        "default is 5): the longest another thread of the process (the recorder's writer, a "
        "Zenoh callback) keeps the loop thread waiting for the GIL; 0 = leave the default",
        ge=0.0,
        le=100.0,
    )
    blas_threads: int = param(
        1,
        "threads of the BLAS/LAPACK and OpenMP pools in this process; 0 = leave the "
        "library default (one per core). 1: the loop thread never waits for a pool worker "
        "that runs at normal priority",
        ge=0,
        le=256,
    )

    def validate(self) -> None:
        if len(set(self.cpu_affinity)) != len(self.cpu_affinity):
            raise ValueError(f"cpu_affinity: lists a CPU twice ({list(self.cpu_affinity)})")


@dataclass(frozen=True)
class LoopConfig:
    """The controller daemon's tick: rate, clock mode, budgets, watchdogs, real time."""

    rate_hz: float = param(30.0, "controller tick rate [Hz] (paper: 30 FPS)", gt=0.0, le=1000.0)
    mode: ClockModeName = param(
        "wall_periodic",
        "loop clock: wall_periodic (monotonic absolute schedule), sim_stepped (lockstep with "
        "the world), hardware_clocked (paced by the backend's blocking read)",
    )
    spin_us: float = param(
        200.0,
        "wall_periodic: busy-wait this long before each slot instead of sleeping [us]; "
        "0 = sleep only",
        ge=0.0,
        le=5000.0,
    )
    overrun_warn_interval_s: float = param(
        1.0, "at most one overrun warning per this interval [s]", gt=0.0
    )
    phase_lock: bool = param(
        True,
        "shift the wall-periodic schedule so ticks start just after features arrive, at a "
        "learned quantile of their arrival phase (cuts feature-to-command latency from up to a "
        "period to about the arrival jitter)",
    )
    phase_quantile: float = param(
        0.95,
        "phase lock: start ticks after this fraction of the recent feature arrivals (the rest "
        "are waited for up to feature_wait_ms); of the 90 kept, 0.99 is the latest, so one "
        "late frame would move every tick for 3 s",
        gt=0.0,
        le=1.0,
    )
    phase_lead_ms: float = param(
        -3.0,
        "phase lock: start the tick this long after the phase_quantile of the arrivals [ms]; "
        "negative: that long before it, and the read stage waits for the frame (must be "
        "> -feature_wait_ms)",
        ge=-20.0,
        le=20.0,
    )
    feature_wait_ms: float = param(
        7.0,
        "when the phase-locked frame is not in yet at tick start, wait this long for it [ms] "
        "(0: never wait); not counted in the read budget, so the wait plus the stage budgets "
        "must fit in the period",
        ge=0.0,
        le=20.0,
    )
    feature_max_age_s: float = param(
        0.1, "features older than this are stale and the tick holds [s]", gt=0.0, le=10.0
    )
    telemetry_window: int = param(
        256, "ticks kept in the per-stage duration rings for telemetry", ge=8, le=100000
    )
    goal_max_targets: int = param(
        64, "largest number of feature targets a goal may carry", ge=1, le=10000
    )
    budgets: BudgetsConfig = param(BudgetsConfig(), "per-stage compute budgets [ms]")
    realtime: RealtimeConfig = param(RealtimeConfig(), "real-time options of the loop thread")

    @property
    def period_s(self) -> float:
        """Tick period [s]."""
        return 1.0 / self.rate_hz

    @property
    def period_ns(self) -> int:
        """Tick period [ns], rounded to the nearest nanosecond."""
        return round(1e9 / self.rate_hz)

    def validate(self) -> None:
        period_ms = 1e3 / self.rate_hz
        total = self.budgets.total_ms()
        if total >= period_ms:
            raise ValueError(
                f"budgets: the stage budgets sum to {total:g} ms, which must be < the period "
                f"({period_ms:.3f} ms at {self.rate_hz:g} Hz)"
            )
        if self.spin_us * 1e-3 >= period_ms:
            raise ValueError(
                f"spin_us: {self.spin_us:g} us must be < the period ({period_ms:.3f} ms)"
            )
        if self.feature_wait_ms + total >= period_ms:
            raise ValueError(
                f"feature_wait_ms: {self.feature_wait_ms:g} ms plus the stage budgets "
                f"({total:g} ms) must be < the period ({period_ms:.3f} ms): the wait is "
                "not part of any stage's budget"
            )
        lead_ms = self.phase_lead_ms
        if self.phase_lock and lead_ms < 0 and -lead_ms >= self.feature_wait_ms:
            raise ValueError(
                f"phase_lead_ms: {self.phase_lead_ms:g} ms starts ticks so early that the "
                f"{self.feature_wait_ms:g} ms feature wait ends before the phase_quantile's "
                "frames arrive; make it > -feature_wait_ms"
            )
        if self.phase_lead_ms >= period_ms:
            raise ValueError(
                f"phase_lead_ms: {self.phase_lead_ms:g} ms must be < the period "
                f"({period_ms:.3f} ms)"
            )
        if self.feature_max_age_s < 1.0 / self.rate_hz:
            raise ValueError(
                f"feature_max_age_s: {self.feature_max_age_s:g} s is shorter than one tick "
                f"({1.0 / self.rate_hz:.4f} s); every feature would be stale"
            )


@dataclass(frozen=True)
class DaemonConfig:
    """The controller daemon process (``rtdom run``)."""

    runs_dir: str = param("runs", "folder for per-run recordings (one sub-folder per run)")
    telemetry: bool = param(
        True,
        "record the run to recording.mcap in the run folder (ticks, state, features, goals, "
        "commands, events)",
    )
    record_messages: bool = param(
        True,
        "with telemetry on, record the messages too (state, features, goals, commands, "
        "events); false: the tick rows only",
    )
    record_chunk_kb: int = param(
        64, "MCAP chunk size, uncompressed [kB]; a killed daemon loses at most one", ge=4, le=65536
    )
    record_queue_len: int = param(
        1024, "records handed to the recorder's thread before it drops (counted)", ge=16, le=1000000
    )
    stop_timeout_s: float = param(
        0.8, "on SIGTERM, time allowed for the servo to bring the arms to rest [s]", gt=0.0, le=0.95
    )


@dataclass(frozen=True)
class ViewConfig:
    """``rtdom view``: the live Foxglove WebSocket server (read-only)."""

    host: str = param(
        "127.0.0.1", "address the server listens on (loopback; another one is an explicit choice)"
    )
    port: int = param(8765, "server port (Foxglove's default)", ge=0, le=65535)
    camera_hz: float = param(
        5.0,
        "camera RGB images served (and recorded with --record) as JPEG [Hz]; 0 = off",
        ge=0.0,
        le=30.0,
    )
    jpeg_quality: int = param(80, "JPEG quality of the camera images", ge=10, le=100)

    def validate(self) -> None:
        if not self.host:
            raise ValueError("host: must not be empty")
