"""The servo process (HAL): the daemon's joint targets → the servo core → the arms, joint state
back.

The servo is the third process of the deployment (DESIGN.md, "Processes and data flow"). It
reads the controller daemon's newest joint targets from the ``joint_targets`` shared-memory
channel, hands them to the backend's servo core (:class:`~rtdom.motion.servo_core.ServoCore`:
Ruckig per arm, the reference guard, the target watchdog), drives the arms, and writes the
measured joints to the ``joint_state`` channel every cycle (layouts in
:mod:`rtdom.transport.channels`).

Backends (``[servo].backend``, :data:`BACKENDS`; or any :class:`~rtdom.hal.base.ArmBackend`
passed to :func:`run_servo`, e.g. the shipped fake). The servo reads only the interface: the
backend's clock source picks the loop clock, and per-arm status, stop, at-rest and stopping
come from the backend, whichever it is:

- ``mujoco``: :class:`~rtdom.hal.sim_backend.SimShmBackend`, the world process through the
  ``sim_reference`` / ``sim_feedback`` channels; wall-periodic at ``rate_hz`` (250 Hz) on
  the monotonic clock, on an absolute schedule; the core steps in ``backend.cycle()``.
- ``egm``: :class:`~rtdom.hal.egm.EgmBackend`, the YuMi (or the EGM emulator) over UDP;
  hardware-clocked by the robot's messages (4 ms): the loop clock's blocking read is the
  backend's, which steps the core per message and answers at once with its newest setpoint.

Per cycle: read the backend; take the newest targets; act on the command word
(:class:`~rtdom.transport.channels.ServoCommand`): ``TRACK`` hands the targets to the core,
``STOP`` brakes the arms to rest through Ruckig (velocity interface, zero target); targets
older than ``target_timeout_s`` on the channel (the daemon stopped writing) stop the arms the
same way, logged once, until fresh targets arrive (the core's own watchdog, at the same
timeout, stops an arm whose targets stop arriving whatever the channel says). SIGTERM/SIGINT:
brake to rest (at most ``stop_timeout_s``), release the channels and return 0. The loop never
raises: backends report :class:`~rtdom.hal.base.Status` values, which go into
``joint_state`` per arm.

One servo per robot on a host (:mod:`rtdom.runtime.identity`): the servo takes the robot's
servo lock before it creates its shared-memory segments (``joint_state``, and the sim
backend's ``sim_reference``). A second servo for a robot that has one logs one line naming
the running one and exits 2 without touching that one's segments.

Statistics for benchmarks (``rtdom servo --stats FILE``): SIGUSR1 marks and the file written
at exit are in :mod:`rtdom.runtime.servo_stats`.

Length: just over 500 lines: the servo process (backend choice, the wait for the daemon's
channel, the cycle and the loop); the servo core and the stats are modules of their own.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rtdom.hal.base import ArmBackend, BackendError, ClockKind, Status
from rtdom.hal.egm import EgmBackend
from rtdom.hal.sim_backend import SimShmBackend
from rtdom.motion.description import ARMS, N_ARM_JOINTS
from rtdom.runtime.clock import ClockMode, LoopClock
from rtdom.runtime.identity import EXIT_CONFLICT, IdentityError, ProcessRole, claim
from rtdom.runtime.marks import mark_signal
from rtdom.runtime.proc_config import ServoConfig
from rtdom.runtime.rt import RealtimeState, apply_realtime, collect_in_slack, restore_gc
from rtdom.runtime.servo_stats import ServoStats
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
    "BACKENDS",
    "EXIT_CONFLICT",
    "EXIT_FAILURE",
    "EXIT_OK",
    "ServoMode",
    "make_backend",
    "run_servo",
    "run_servo_process",
    "servo_config_of",
]

log = logging.getLogger("rtdom.servo")

EXIT_OK = 0
EXIT_FAILURE = 1

#: Poll interval while waiting for the daemon's channel [s] (a stop request is seen this fast).
_WAIT_POLL_S = 0.05
#: How long one hardware-clocked read may block [s]: a few EGM cycles, so a stop is seen.
_HARDWARE_READ_TIMEOUT_S = 0.02


class ServoMode(enum.Enum):
    """What the servo does with the daemon's targets (logged on every change)."""

    WAITING = "waiting for the first joint targets"
    TRACKING = "tracking the joint targets"
    STALE = "stopped: joint targets are stale"
    COMMANDED_STOP = "stopped by the daemon's STOP command"
    INVALID_COMMAND = "stopped: invalid command word"
    SHUTDOWN = "braking to rest for shutdown"


def servo_config_of(cfg: Config, servo_cfg: ServoConfig | None = None) -> ServoConfig:
    """``servo_cfg`` if given, else ``cfg.servo``; validated.

    A missing or wrong section is a TypeError naming it (``servo_cfg`` or ``cfg.servo``), not
    a silent fall-back to the defaults: a servo must not run on settings nobody chose.
    """
    chosen, field = (servo_cfg, "servo_cfg") if servo_cfg is not None else (cfg.servo, "cfg.servo")
    if not isinstance(chosen, ServoConfig):
        raise TypeError(f"{field}: must be a ServoConfig (got {type(chosen).__name__})")
    chosen.validate()
    chosen.smoother.validate()
    chosen.realtime.validate()
    return chosen


# ---------------------------------------------------------------------------- backends


def _sim_backend(cfg: Config, servo_cfg: ServoConfig) -> ArmBackend:
    return SimShmBackend(
        cfg.robot,
        smoother=servo_cfg.smoother,
        rate_hz=servo_cfg.rate_hz,
        feedback_timeout_s=servo_cfg.feedback_timeout_s,
        stop_timeout_s=servo_cfg.stop_timeout_s,
        target_timeout_s=servo_cfg.target_timeout_s,
    )


def _egm_backend(cfg: Config, servo_cfg: ServoConfig) -> ArmBackend:
    egm_cfg = cfg.egm
    if egm_cfg.smoother != servo_cfg.smoother:
        log.info("servo: [servo].smoother replaces [egm].smoother for the EGM backend")
    egm_cfg = dataclasses.replace(
        egm_cfg,
        smoother=servo_cfg.smoother,
        target_timeout_s=max(servo_cfg.target_timeout_s, 2.0 * egm_cfg.cycle_s),
        stop_timeout_s=servo_cfg.stop_timeout_s,
    )
    return EgmBackend(egm_cfg)


#: ``[servo].backend`` → how to build it from the config.
BACKENDS: dict[str, Callable[[Config, ServoConfig], ArmBackend]] = {
    "mujoco": _sim_backend,
    "egm": _egm_backend,
}

#: The loop clock's mode for each kind of backend clock.
_CLOCK_MODES = {
    ClockKind.WALL_PERIODIC: ClockMode.WALL_PERIODIC,
    ClockKind.HARDWARE_CLOCKED: ClockMode.HARDWARE_CLOCKED,
}


def make_backend(cfg: Config, servo_cfg: ServoConfig) -> ArmBackend:
    """The backend ``[servo].backend`` names (:data:`BACKENDS`), built from the config."""
    try:
        factory = BACKENDS[servo_cfg.backend]
    except KeyError:
        raise ValueError(
            f"servo.backend: {servo_cfg.backend!r} is not one of {', '.join(BACKENDS)}"
        ) from None
    return factory(cfg, servo_cfg)


# ---------------------------------------------------------------------------- the loop core


class _ServoCycle:
    """The daemon's channel → the backend (and its servo core) → joint_state, once per cycle
    (servo thread; allocation-free)."""

    def __init__(
        self,
        backend: ArmBackend,
        targets: ChannelFollower,
        state_writer: ShmChannelWriter,
        servo_cfg: ServoConfig,
    ) -> None:
        self.backend = backend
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
            self.backend.stop()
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
        backend = self.backend
        for k, row in enumerate(self.rows):
            q[row] = st.q_rad[k]
            qd[row] = st.qd_rad_s[k]
            status[row] = float(backend.arm_status(k))
        self.cycles += 1
        state[STATE_CYCLES] = float(self.cycles)
        state[STATE_STOPPING] = 1.0 if backend.stopping else 0.0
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
    backend: ArmBackend | None = None,
) -> int:
    """Run the servo process until SIGTERM/SIGINT, ``stop_event`` or ``seconds`` [s] of running.

    ``stats_path``: record SIGUSR1 marks and write this statistics file at exit (module
    docstring; :func:`rtdom.runtime.servo_stats.read_servo_stats` reads it).

    ``backend``: an unconfigured backend to run instead of the one ``[servo].backend`` names
    (e.g. the shipped :class:`~rtdom.hal.fake.FakeArmBackend` in tests, or other hardware);
    the servo runs it through the same interface (its clock source, core, statuses).

    ``servo_cfg`` defaults to ``cfg.servo``. Creates the ``joint_state`` writer (replacing a stale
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
        return _run_servo(cfg, servo_cfg, stop, seconds, stats, backend)


def _run_servo(
    cfg: Config,
    servo_cfg: ServoConfig,
    stop: StopFlag,
    seconds: float | None,
    stats: ServoStats | None = None,
    backend: ArmBackend | None = None,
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
            if backend is None:
                backend = make_backend(cfg, servo_cfg)
            with backend:
                core = _ServoCycle(backend, targets, state_writer, servo_cfg)
                clock = backend.clock
                log.info(
                    "servo: %s active for robot %r (%s, %g ms cycle)",
                    type(backend).__name__,
                    robot,
                    clock.kind.value,
                    clock.period_s * 1e3,
                )
                apply_realtime(servo_cfg.realtime, logger=log, state=rt_state)
                try:
                    _loop(core, servo_cfg, stop, seconds, gc_frozen=rt_state.gc_frozen, stats=stats)
                finally:
                    if stats is not None:
                        try:
                            stats.write(backend)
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
    core: _ServoCycle,
    servo_cfg: ServoConfig,
    stop: StopFlag,
    seconds: float | None,
    *,
    gc_frozen: bool,
    stats: ServoStats | None = None,
) -> None:
    """The servo loop, then braking to rest; returns when the arms are at rest (or after
    ``stop_timeout_s`` of braking)."""
    backend = core.backend
    source = backend.clock
    wait = source.wait
    pace: Callable[[], object] | None = None
    if wait is not None:

        def pace() -> object:
            # The backend's blocking read (EGM: serve the robot's next messages, step the
            # core per message, reply); bounded so a stop request is seen within a few cycles.
            return wait(_HARDWARE_READ_TIMEOUT_S)

    clock = LoopClock(
        _CLOCK_MODES[source.kind],
        source.period_s,
        pace=pace,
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
        cycle_status = backend.cycle()  # wall-periodic: the core's step (else nothing)
        if cycle_status is Status.ERROR:
            core.backend_errors += 1
        core.publish_state(now)
        if stats is not None:
            stats.poll(take)
        if brake_deadline_ns is not None:
            if backend.at_rest:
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
