"""The servo process (HAL): the daemon's joint targets → Ruckig → the arms, joint state back.

The servo is the third process of the deployment (DESIGN.md, "Processes and data flow"). It
reads the controller daemon's newest joint targets from the ``joint_targets`` shared-memory
channel, steps one Ruckig smoother per arm, drives the arms, and writes the measured joints to
the ``joint_state`` channel every cycle (layouts in :mod:`rtdom.transport.channels`).

Backends (``[servo].backend``):

- ``mujoco``: :class:`~rtdom.hal.sim_backend.SimShmBackend`, the world process through the
  ``sim_reference`` / ``sim_feedback`` channels; the loop runs on the monotonic clock,
  wall-periodic at ``rate_hz`` (250 Hz), on an absolute schedule.
- ``egm``: :class:`~rtdom.hal.egm.EgmBackend`, the YuMi (or the EGM emulator) over UDP; the
  loop is hardware-clocked by the robot's messages (4 ms), each answered at once with the
  newest Ruckig setpoint.

Per cycle: read the backend; take the newest targets; act on the command word
(:class:`~rtdom.transport.channels.ServoCommand`): ``TRACK`` hands the targets to the smoothers,
``STOP`` brakes the arms to rest through Ruckig (velocity interface, zero target); targets
older than ``target_timeout_s`` (the daemon stopped writing) stop the arms the same way,
logged once, until fresh targets arrive. SIGTERM/SIGINT: brake to rest (at most
``stop_timeout_s``), release the channels and return 0. The loop never raises: backends
report :class:`~rtdom.hal.base.Status` values, which go into ``joint_state`` per arm.

One servo per robot on a host (:mod:`rtdom.runtime.identity`): the servo takes the robot's
servo lock before it creates its shared-memory segments (``joint_state``, and the sim
backend's ``sim_reference``). A second servo for a robot that has one logs one line naming
the running one and exits 2 without touching that one's segments.

Statistics for benchmarks (``rtdom servo --stats FILE``, EGM backend): each SIGUSR1 records a
*mark* on the loop thread after the current cycle (the time, and per arm the backend's
counters and how many reply latencies were recorded so far); at exit the process writes
``FILE`` (npz: the reply-latency samples per arm and the marks as JSON), so a benchmark can
cut out the window between two marks (:func:`read_servo_stats`). The handler only counts the
request; nothing is written during the loop.
"""

from __future__ import annotations

import dataclasses
import enum
import io
import json
import logging
import math
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rtdom.hal.base import ArmBackend, BackendError, Status
from rtdom.hal.egm import EgmBackend, MciState, MotorState, RapidState
from rtdom.hal.sim_backend import SimShmBackend
from rtdom.motion.description import ARMS, N_ARM_JOINTS
from rtdom.runtime.clock import ClockMode, LoopClock
from rtdom.runtime.identity import EXIT_CONFLICT, IdentityError, ProcessRole, claim
from rtdom.runtime.marks import Marks, mark_signal, write_atomic
from rtdom.runtime.proc_config import ServoConfig
from rtdom.runtime.rt import RealtimeState, apply_realtime, collect_in_slack, restore_gc
from rtdom.runtime.signals import StopFlag, stop_signals
from rtdom.transport.base import ChannelError
from rtdom.transport.channels import (
    NQ,
    STATE_CYCLES,
    STATE_LEN,
    STATE_Q,
    STATE_QD,
    STATE_STATUS,
    STATE_STOPPING,
    TARGETS_COMMAND,
    TARGETS_LEN,
    ServoCommand,
    joint_state,
    joint_targets,
)
from rtdom.transport.follower import ChannelFollower
from rtdom.transport.shm_channel import ShmChannelWriter

if TYPE_CHECKING:
    from rtdom.config import Config

__all__ = [
    "EXIT_CONFLICT",
    "EXIT_FAILURE",
    "EXIT_OK",
    "ServoMode",
    "read_servo_stats",
    "run_servo",
    "run_servo_process",
    "servo_config_of",
]

log = logging.getLogger("rtdom.servo")

EXIT_OK = 0
EXIT_FAILURE = 1

#: Poll interval while waiting for the daemon's channel [s] (a stop request is seen this fast).
_WAIT_POLL_S = 0.05
#: How long one hardware-clocked EGM read may block [s]: a few cycles, so a stop is seen.
_EGM_READ_TIMEOUT_S = 0.02


class ServoMode(enum.Enum):
    """What the servo does with the daemon's targets (logged on every change)."""

    WAITING = "waiting for the first joint targets"
    TRACKING = "tracking the joint targets"
    STALE = "stopped: joint targets are stale"
    COMMANDED_STOP = "stopped by the daemon's STOP command"
    INVALID_COMMAND = "stopped: invalid command word"
    SHUTDOWN = "braking to rest for shutdown"


class ServoStats(Marks):
    """SIGUSR1 marks (:class:`~rtdom.runtime.marks.Marks`) and, at exit, the stats file
    (module docstring). The loop polls with :meth:`snapshot` of its backend after each cycle;
    :meth:`write` saves the file atomically (temporary file + rename) after the loop."""

    def __init__(self, path: str | Path) -> None:
        super().__init__()
        self.path = Path(path)

    @staticmethod
    def snapshot(backend: ArmBackend) -> dict[str, Any]:
        """One mark: the time, and for the EGM backend its counters and how many reply
        latencies each arm has recorded."""
        mark: dict[str, Any] = {"t_ns": time.monotonic_ns()}
        if isinstance(backend, EgmBackend):
            mark["counters"] = backend.counters_dict()
            mark["latency_count"] = {a: backend.channel(a).latency.count for a in backend.arms}
        return mark

    def write(self, backend: ArmBackend) -> None:
        final = self.snapshot(backend)
        arrays: dict[str, np.ndarray] = {}
        if isinstance(backend, EgmBackend):
            for arm in backend.arms:
                arrays[f"latency_ns_{arm}"] = backend.channel(arm).latency.samples_ns()
        doc = {"marks": self.marks, "final": final}
        arrays["meta"] = np.frombuffer(json.dumps(doc).encode("utf-8"), dtype=np.uint8)
        buf = io.BytesIO()
        # numpy's stub types **kwds as the keyword-only allow_pickle's bool.
        np.savez(buf, **arrays)  # type: ignore[arg-type]
        write_atomic(self.path, buf.getvalue())


def read_servo_stats(path: str | Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The marks document and the latency samples per arm [ns] of a ``--stats`` file.

    Latency samples are the newest ``len`` of ``final["latency_count"][arm]`` recorded, oldest
    first: sample ``i`` of the array is recording number ``count − len + i``.
    """
    with np.load(path, allow_pickle=False) as z:
        doc = json.loads(bytes(z["meta"]).decode("utf-8"))
        arrays = {k[len("latency_ns_") :]: z[k] for k in z.files if k.startswith("latency_ns_")}
    return doc, arrays


def servo_config_of(cfg: Config, servo_cfg: ServoConfig | None = None) -> ServoConfig:
    """``servo_cfg`` if given, else ``cfg.servo`` (once the top-level Config has it), else the
    defaults; validated."""
    chosen = servo_cfg if servo_cfg is not None else getattr(cfg, "servo", None)
    if chosen is None:
        chosen = ServoConfig()
    if not isinstance(chosen, ServoConfig):
        raise TypeError(f"servo_cfg: must be a ServoConfig (got {type(chosen).__name__})")
    chosen.validate()
    chosen.smoother.validate()
    chosen.realtime.validate()
    return chosen


# ---------------------------------------------------------------------------- backend adapters


class _Adapter(ABC):
    """What the servo loop needs from a backend beyond :class:`ArmBackend` (servo thread)."""

    backend: ArmBackend
    period_s: float  #: nominal servo period [s]

    def cycle(self) -> Status:
        """Step the smoothers once, when the loop (not the hardware) paces them."""
        return Status.OK

    @abstractmethod
    def arm_status(self, index: int) -> Status:
        """Status of the backend's arm ``index`` now (for joint_state)."""

    @abstractmethod
    def stop_arms(self) -> None:
        """Brake every arm through Ruckig (velocity interface, zero target)."""

    @abstractmethod
    def at_rest(self) -> bool:
        """Every commanded arm's setpoint is at rest."""

    @abstractmethod
    def stopping(self) -> bool:
        """Some arm's smoother is braking (or resting) after a stop."""


class _SimAdapter(_Adapter):
    def __init__(self, backend: SimShmBackend) -> None:
        self.backend = backend
        self.sim = backend
        self.period_s = backend.dt_s

    def cycle(self) -> Status:
        return self.sim.cycle()

    def arm_status(self, index: int) -> Status:
        return self.sim.arm_status(index)

    def stop_arms(self) -> None:
        self.sim.stop()

    def at_rest(self) -> bool:
        return self.sim.at_rest

    def stopping(self) -> bool:
        return any(self.sim.smoother(arm).stopping for arm in self.sim.arms)


class _EgmAdapter(_Adapter):
    def __init__(self, backend: EgmBackend) -> None:
        self.backend = backend
        self.egm = backend
        self.period_s = backend.cfg.cycle_s

    def arm_status(self, index: int) -> Status:
        # From the channel's public session state (EgmBackend has no per-arm status accessor).
        egm = self.egm
        ch = egm.channel(egm.arms[index])
        if ch.motors is MotorState.OFF or ch.mci is MciState.ERROR:
            return Status.ERROR
        if egm.feedback_fault(egm.arms[index]):
            return Status.ERROR  # a run of feedback the backend rejected: the arm holds
        if ch.rapid is RapidState.STOPPED or ch.mci is MciState.STOPPED:
            return Status.DEACTIVATE
        if not egm.state.valid[index]:
            return Status.COMM_LOSS  # no session yet, or the robot went silent
        return Status.OK

    def stop_arms(self) -> None:
        for arm in self.egm.arms:
            self.egm.smoother(arm).stop()

    def at_rest(self) -> bool:
        egm = self.egm
        return all(egm.smoother(arm).at_rest or not egm.channel(arm).in_session for arm in egm.arms)

    def stopping(self) -> bool:
        return any(self.egm.smoother(arm).stopping for arm in self.egm.arms)


def _make_adapter(cfg: Config, servo_cfg: ServoConfig) -> _Adapter:
    if servo_cfg.backend == "mujoco":
        return _SimAdapter(
            SimShmBackend(
                cfg.robot,
                smoother=servo_cfg.smoother,
                rate_hz=servo_cfg.rate_hz,
                feedback_timeout_s=servo_cfg.feedback_timeout_s,
                stop_timeout_s=servo_cfg.stop_timeout_s,
            )
        )
    egm_cfg = cfg.egm
    if egm_cfg.smoother != servo_cfg.smoother:
        log.info("servo: [servo].smoother replaces [egm].smoother for the EGM backend")
    egm_cfg = dataclasses.replace(
        egm_cfg,
        smoother=servo_cfg.smoother,
        target_timeout_s=max(servo_cfg.target_timeout_s, 2.0 * egm_cfg.cycle_s),
        stop_timeout_s=servo_cfg.stop_timeout_s,
    )
    return _EgmAdapter(EgmBackend(egm_cfg))


# ---------------------------------------------------------------------------- the loop core


class _ServoCore:
    """Targets → backend → joint_state, once per cycle (servo thread; allocation-free)."""

    def __init__(
        self,
        adapter: _Adapter,
        targets: ChannelFollower,
        state_writer: ShmChannelWriter,
        servo_cfg: ServoConfig,
    ) -> None:
        self.adapter = adapter
        self.backend = adapter.backend
        self.targets = targets
        self.state_writer = state_writer
        self.timeout_ns = round(servo_cfg.target_timeout_s * 1e9)
        arms = self.backend.arms
        # Rows of the channel's (left, right) layout that the backend serves, in its order.
        self.rows = np.array([ARMS.index(a) for a in arms], dtype=np.intp)
        self.q_cmd = np.zeros((len(arms), N_ARM_JOINTS))
        self.state = np.zeros(STATE_LEN)
        self.state[STATE_STATUS] = float(Status.DEACTIVATE)  # arms the backend does not serve
        self.mode = ServoMode.WAITING
        self.cycles = 0
        self.stale_stops = 0
        self.backend_errors = 0

    def _enter(self, mode: ServoMode, detail: str = "") -> None:
        if mode is self.mode:
            return
        previous = self.mode
        self.mode = mode
        if mode is ServoMode.TRACKING:
            log.info("servo: %s (was: %s)", mode.value, previous.value)
        elif mode is ServoMode.WAITING:
            return
        else:
            self.adapter.stop_arms()
            level = logging.INFO if mode is ServoMode.SHUTDOWN else logging.WARNING
            log.log(level, "servo: %s%s", mode.value, detail)

    def take_targets(self, now_ns: int, shutting_down: bool) -> None:
        """Poll the daemon's channel and act on its newest targets."""
        targets = self.targets
        new = targets.poll(now_ns)
        if shutting_down:
            self._enter(ServoMode.SHUTDOWN)
            return
        if not targets.has_value:
            return  # hold where the arms are until the daemon writes
        age_ns = targets.age_ns(now_ns)
        if age_ns > self.timeout_ns:
            if self.mode is not ServoMode.STALE:
                self.stale_stops += 1
                self._enter(
                    ServoMode.STALE,
                    f" (newest is {age_ns * 1e-6:.0f} ms old, limit "
                    f"{self.timeout_ns * 1e-6:.0f} ms; is the daemon running?)",
                )
            return
        values = targets.values
        command = values[TARGETS_COMMAND]
        if command == ServoCommand.TRACK:
            if new or self.mode is not ServoMode.TRACKING:
                # Each daemon write once (30 Hz), so clamp/refusal counts are per target. A
                # smoother (re)seeded meanwhile holds until the next write, ≤ one daemon tick.
                np.take(
                    values[:NQ].reshape(len(ARMS), N_ARM_JOINTS), self.rows, axis=0, out=self.q_cmd
                )
                if self.backend.write(self.q_cmd) is not Status.OK:
                    self.backend_errors += 1
            self._enter(ServoMode.TRACKING)
        elif command == ServoCommand.STOP:
            self._enter(ServoMode.COMMANDED_STOP)
        else:
            self._enter(ServoMode.INVALID_COMMAND, f" ({command!r} is not TRACK or STOP)")

    def publish_state(self, now_ns: int) -> None:
        """Write the measured joints, per-arm status, cycle count and stopping flag."""
        st = self.backend.state
        state = self.state
        q = state[STATE_Q].reshape(len(ARMS), N_ARM_JOINTS)
        qd = state[STATE_QD].reshape(len(ARMS), N_ARM_JOINTS)
        status = state[STATE_STATUS]
        adapter = self.adapter
        for k, row in enumerate(self.rows):
            q[row] = st.q_rad[k]
            qd[row] = st.qd_rad_s[k]
            status[row] = float(adapter.arm_status(k))
        self.cycles += 1
        state[STATE_CYCLES] = float(self.cycles)
        state[STATE_STOPPING] = 1.0 if adapter.stopping() else 0.0
        self.state_writer.write(state, now_ns)


# ---------------------------------------------------------------------------- the process


def _wait_for_targets(
    robot: str, wait_s: float, stop: StopFlag, timeout_s: float
) -> ChannelFollower | None:
    """The daemon's channel, attached; None if ``stop`` was set or ``wait_s`` passed."""
    name = joint_targets(robot)
    follower = ChannelFollower(name, TARGETS_LEN, stale_after_s=timeout_s)
    deadline = time.monotonic() + wait_s
    announced = False
    while not follower.try_attach():
        if stop.is_set():
            return None
        if time.monotonic() >= deadline:
            log.error(
                "servo: the joint_targets channel %r did not appear within %.1f s: start the "
                "controller daemon for robot %r first, or raise [servo].targets_wait_s "
                "(last error: %s)",
                name,
                wait_s,
                robot,
                follower.last_error or "none",
            )
            return None
        if not announced:
            log.info("servo: waiting up to %.1f s for the daemon's channel %r", wait_s, name)
            announced = True
        time.sleep(_WAIT_POLL_S)
    return follower


def run_servo(
    cfg: Config,
    servo_cfg: ServoConfig | None = None,
    *,
    stop_event: StopFlag | None = None,
    seconds: float | None = None,
    stats_path: str | Path | None = None,
) -> int:
    """Run the servo process until SIGTERM/SIGINT, ``stop_event`` or ``seconds`` [s] of running.

    ``stats_path``: record SIGUSR1 marks and write this statistics file at exit (module
    docstring; :func:`read_servo_stats` reads it).

    ``servo_cfg`` defaults to ``cfg.servo`` (once the top-level Config has it) or
    :class:`ServoConfig`'s defaults. Creates the ``joint_state`` writer (replacing a stale
    segment: the servo owns it), waits up to ``targets_wait_s`` for the daemon's
    ``joint_targets`` channel, configures and activates the backend, applies the real-time
    options to this thread, and loops (see the module docstring). On stop it brakes the arms
    to rest, for at most ``stop_timeout_s``, then releases everything.

    Returns :data:`EXIT_OK` (0) after a requested stop, :data:`EXIT_FAILURE` (1) when the
    daemon's channel never appeared or the backend could not start, :data:`EXIT_CONFLICT`
    (2) when the robot already has a servo on this host (nothing created, module
    docstring). Signal handlers are installed only when called from the main thread.
    Raises ValueError/TypeError for a bad config or ``seconds`` (before anything starts).
    """
    servo_cfg = servo_config_of(cfg, servo_cfg)
    if seconds is not None and not (math.isfinite(seconds) and seconds > 0.0):
        raise ValueError(f"seconds: must be a finite number > 0 (got {seconds!r})")
    stop: StopFlag = stop_event if stop_event is not None else threading.Event()
    stats = None if stats_path is None else ServoStats(stats_path)
    try:
        place = claim(cfg, ProcessRole.SERVO)  # before any segment exists
    except IdentityError as exc:
        log.error("servo: %s", exc)
        return EXIT_CONFLICT
    with place, stop_signals(stop, "servo"), mark_signal(stats, log):
        return _run_servo(cfg, servo_cfg, stop, seconds, stats)


def _run_servo(
    cfg: Config,
    servo_cfg: ServoConfig,
    stop: StopFlag,
    seconds: float | None,
    stats: ServoStats | None = None,
) -> int:
    robot = cfg.robot
    try:
        state_writer = ShmChannelWriter(joint_state(robot), STATE_LEN, replace=True)
    except (ChannelError, OSError) as exc:
        log.error("servo: cannot create the joint_state channel: %s", exc)
        return EXIT_FAILURE
    rt_state = RealtimeState()
    try:
        targets = _wait_for_targets(
            robot, servo_cfg.targets_wait_s, stop, servo_cfg.target_timeout_s
        )
        if targets is None:
            return EXIT_OK if stop.is_set() else EXIT_FAILURE
        try:
            adapter = _make_adapter(cfg, servo_cfg)
            with adapter.backend:
                core = _ServoCore(adapter, targets, state_writer, servo_cfg)
                log.info(
                    "servo: %s backend active for robot %r (%s)",
                    servo_cfg.backend,
                    robot,
                    f"{servo_cfg.rate_hz:g} Hz wall-periodic"
                    if servo_cfg.backend == "mujoco"
                    else f"hardware-clocked, {adapter.period_s * 1e3:g} ms EGM cycle",
                )
                apply_realtime(servo_cfg.realtime, logger=log, state=rt_state)
                try:
                    _loop(core, servo_cfg, stop, seconds, gc_frozen=rt_state.gc_frozen, stats=stats)
                finally:
                    if stats is not None:
                        try:
                            stats.write(adapter.backend)
                        except OSError as exc:
                            log.error("servo: cannot write the stats file %s: %s", stats.path, exc)
                log.info(
                    "servo: stopped after %d cycles (stale-target stops %d, backend errors %d)",
                    core.cycles,
                    core.stale_stops,
                    core.backend_errors,
                )
        except BackendError as exc:
            log.error("servo: the %s backend did not start: %s", servo_cfg.backend, exc)
            return EXIT_FAILURE
        finally:
            targets.close()
        return EXIT_OK
    finally:
        if rt_state.gc_frozen:
            restore_gc()
        state_writer.close()


def _loop(
    core: _ServoCore,
    servo_cfg: ServoConfig,
    stop: StopFlag,
    seconds: float | None,
    *,
    gc_frozen: bool,
    stats: ServoStats | None = None,
) -> None:
    """The servo loop, then braking to rest; returns when the arms are at rest (or after
    ``stop_timeout_s`` of braking)."""
    adapter = core.adapter
    backend = core.backend
    if isinstance(adapter, _EgmAdapter):
        clock = LoopClock(
            ClockMode.HARDWARE_CLOCKED, adapter.period_s, pace=_egm_pace(adapter.egm), logger=log
        )
    else:
        clock = LoopClock(
            ClockMode.WALL_PERIODIC,
            adapter.period_s,
            spin_ns=round(servo_cfg.spin_us * 1e3),
            logger=log,
        )
    period_ns = clock.period_ns
    gc_slack_ns = round(servo_cfg.realtime.gc_slack_ms * 1e6)
    end_ns = None if seconds is None else time.monotonic_ns() + round(seconds * 1e9)
    brake_deadline_ns: int | None = None

    def take() -> dict[str, Any]:
        return ServoStats.snapshot(backend)

    while True:
        info = clock.tick()
        if info.result is Status.TIMEOUT:
            # No robot message (none yet, or the robot went quiet): re-anchor the hardware
            # clock so the silence is not counted again as missed cycles on every wake-up.
            clock.start()
        now = time.monotonic_ns()
        if brake_deadline_ns is None and (stop.is_set() or (end_ns is not None and now >= end_ns)):
            brake_deadline_ns = now + round(servo_cfg.stop_timeout_s * 1e9)
        backend.read()  # per-arm statuses are read back in publish_state
        core.take_targets(now, shutting_down=brake_deadline_ns is not None)
        cycle_status = adapter.cycle()
        if cycle_status is Status.ERROR:
            core.backend_errors += 1
        core.publish_state(now)
        if stats is not None:
            stats.poll(take)
        if brake_deadline_ns is not None:
            if adapter.at_rest():
                return
            if now >= brake_deadline_ns:
                log.warning(
                    "servo: arms not at rest %.2f s after the stop request; exiting anyway",
                    servo_cfg.stop_timeout_s,
                )
                return
        if gc_frozen:
            # Slack until the next cycle is due (nominal for the hardware clock).
            collect_in_slack(info.start_ns + period_ns - time.monotonic_ns(), gc_slack_ns)


def _egm_pace(egm: EgmBackend) -> Callable[[], object]:
    """The hardware clock's blocking read: serve the robot's next messages (step, reply)."""

    def pace() -> object:
        return egm.serve_once(_EGM_READ_TIMEOUT_S)

    return pace


def run_servo_process(
    cfg: Config,
    servo_cfg: ServoConfig | None = None,
    *,
    seconds: float | None = None,
    stats_path: str | Path | None = None,
) -> None:
    """Process entry point (``multiprocessing`` target, the CLI): log to stderr at INFO unless
    logging is configured, run :func:`run_servo`, exit with its status."""
    if not logging.getLogger().handlers:
        logging.basicConfig(
            level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s"
        )
    raise SystemExit(run_servo(cfg, servo_cfg, seconds=seconds, stats_path=stats_path))
