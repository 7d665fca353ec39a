"""The arm-backend interface of the servo (HAL), after ros2_control's hardware components.

A backend drives both YuMi arms (or a subset) through a lifecycle::

    UNCONFIGURED --configure()--> INACTIVE --activate()--> ACTIVE
    ACTIVE --deactivate()--> INACTIVE --cleanup()--> UNCONFIGURED

``configure()`` allocates everything the loop needs (sockets, buffers, Ruckig parameters,
message objects); ``read()`` and ``write()`` run in the servo loop and return a
:class:`Status` instead of raising; ``deactivate()`` brings the arms to rest. The backend is
a context manager: ``with backend:`` configures and activates, and its exit brings the arms to
rest and releases resources without masking an exception that is already unwinding.

What the servo needs, the same for every backend (so the servo process needs no adapter and
no ``isinstance``):

- **the servo core**: every backend owns one :class:`~rtdom.motion.servo_core.ServoCore`
  (:attr:`ArmBackend.core`: Ruckig per arm, the final reference guard, the target watchdog),
  fed by :meth:`ArmBackend.write` and stepped once per cycle of the arm;
- **the clock source** (:attr:`ArmBackend.clock`, a :class:`ClockSource`): wall-periodic at a
  period (the servo sleeps to an absolute schedule and calls :meth:`ArmBackend.cycle`, which
  steps the core and hands the references to the hardware), or hardware-clocked by a
  blocking read the backend provides (EGM: the robot's messages set the rate; the core is
  stepped inside that read, per message, and the reply carries its newest setpoint);
- **per-arm status** (:meth:`ArmBackend.arm_status`), **stop** (:meth:`ArmBackend.stop`:
  brake every arm through Ruckig), **at rest** (:attr:`ArmBackend.at_rest`) and
  :attr:`ArmBackend.stopping`; counters for telemetry (:meth:`ArmBackend.counters_dict`) and,
  where the backend replies to hardware, the reply-latency rings
  (:meth:`ArmBackend.latency_ring`).

Joint vectors are per arm in ABB order (joint_1 … joint_7) [rad]; arrays that cover several
arms are shaped ``(n_arms, 7)`` in the order of :attr:`ArmBackend.arms`.
Implementations: :class:`rtdom.hal.fake.FakeArmBackend` (test double),
:class:`rtdom.hal.sim_backend.SimShmBackend` (the MuJoCo world process),
:class:`rtdom.hal.egm.EgmBackend` (ABB EGM, sensor side).

(A little over 500 lines: this is the package's one interface file, and the vocabulary every
backend and the servo share, statuses, events, rings and the joint state, lives beside it.)
"""

from __future__ import annotations

import enum
import logging
import math
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Self

import numpy as np

from rtdom.motion.description import ARMS, N_ARM_JOINTS
from rtdom.motion.servo_core import CoreCounters, ServoCore, StepEvents
from rtdom.motion.smoothing import JointSmoother, SmootherConfig, TargetStatus

__all__ = [
    "ArmBackend",
    "BackendError",
    "BackendEvent",
    "ClockKind",
    "ClockSource",
    "EventRing",
    "JointState",
    "LatencyRing",
    "Lifecycle",
    "Status",
    "worst",
]

log = logging.getLogger(__name__)


class Status(enum.IntEnum):
    """Result of a backend call; larger values are worse (see :func:`worst`).

    - ``OK``: done, all arms healthy.
    - ``TIMEOUT``: a blocking call returned without data (nothing wrong yet).
    - ``DEACTIVATE``: the hardware ended motion on its own (e.g. the robot stopped its EGM
      session); the caller should deactivate, as ros2_control's ``DEACTIVATE``.
    - ``COMM_LOSS``: an arm's robot went silent for longer than the communication timeout.
    - ``ERROR``: a fault (robot error state, motors off in a session, refused input, I/O error).
    """

    OK = 0
    TIMEOUT = 1
    DEACTIVATE = 2
    COMM_LOSS = 3
    ERROR = 4


def worst(a: Status, b: Status) -> Status:
    """The more severe of two statuses."""
    return a if a >= b else b


class Lifecycle(enum.Enum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"


class ClockKind(enum.Enum):
    """What sets a backend's servo rate."""

    WALL_PERIODIC = "wall-periodic"  # the servo's monotonic clock, on an absolute schedule
    HARDWARE_CLOCKED = "hardware-clocked"  # a blocking read of the hardware (EGM's robot)


@dataclass(frozen=True)
class ClockSource:
    """How a backend is clocked: ``kind``, the nominal period ``period_s`` [s] (the core's
    Ruckig cycle), and for ``HARDWARE_CLOCKED`` the blocking read ``wait(timeout_s) ->
    Status`` that serves the hardware's next messages (``TIMEOUT`` when none came)."""

    kind: ClockKind
    period_s: float
    wait: Callable[[float], Status] | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period_s) and self.period_s > 0.0):
            raise ValueError(f"period_s: must be > 0 (got {self.period_s!r})")
        if (self.wait is None) is (self.kind is ClockKind.HARDWARE_CLOCKED):
            raise ValueError(
                "wait: a HARDWARE_CLOCKED source needs the blocking read; "
                "a WALL_PERIODIC one has none"
            )


class BackendError(RuntimeError):
    """Raised only outside the loop: entering the context manager when configure/activate fail."""


class BackendEvent(enum.IntEnum):
    """Things a backend reports once when they happen (kept in an :class:`EventRing`)."""

    SESSION_START = 1  # the robot started streaming (first message, or a new sequence)
    SESSION_END = 2  # the robot reports its motion session stopped
    ROBOT_ERROR = 3  # the robot reports an error state or motors off during a session
    COMM_LOSS = 4  # no robot message within the communication timeout
    COMM_RESTORED = 5
    TARGET_CLAMPED = 6  # a target outside the joint limits was clamped
    TARGET_REFUSED = 7  # a non-finite or misshaped target was refused
    TARGET_STALE = 8  # no target within the watchdog time: the arm is stopped
    GUARD_CLAMP = 9  # the final reference guard clamped a reference before sending
    SMOOTHER_ERROR = 10  # Ruckig returned an error; the arm fell back to a stop
    IO_ERROR = 11  # a socket send/receive failed
    MALFORMED = 12  # a message that could not be parsed or lacked the joints
    FEEDBACK_REJECTED = 13  # feedback failed the checks (first of a run): not used
    FEEDBACK_FAULT = 14  # a run of rejected feedback: the arm is latched to ERROR
    RESTART_REFUSED = 15  # a session start while the session ran (first of a run): dropped


class EventRing:
    """Fixed-size ring of (stamp [ns], arm index, :class:`BackendEvent`); the oldest are
    overwritten (and counted in :attr:`overwritten`). ``push`` does not allocate.
    Thread: written by the servo thread; drained by the same thread (or under its lock)."""

    def __init__(self, capacity: int, arms: Sequence[str] = ARMS) -> None:
        if capacity < 1:
            raise ValueError(f"capacity: must be >= 1 (got {capacity})")
        self.arms = tuple(arms)
        self._stamp = np.zeros(capacity, dtype=np.int64)
        self._arm = np.zeros(capacity, dtype=np.int16)
        self._kind = np.zeros(capacity, dtype=np.int16)
        self._head = 0
        self._size = 0
        self.overwritten = 0
        self.total = 0

    def push(self, stamp_ns: int, arm_index: int, kind: BackendEvent) -> None:
        cap = self._stamp.shape[0]
        self._stamp[self._head] = stamp_ns
        self._arm[self._head] = arm_index
        self._kind[self._head] = kind
        self._head = (self._head + 1) % cap
        if self._size < cap:
            self._size += 1
        else:
            self.overwritten += 1
        self.total += 1

    def __len__(self) -> int:
        return self._size

    def drain(self) -> list[tuple[int, str, BackendEvent]]:
        """Pop every stored event, oldest first, as (stamp_ns, arm name, kind). Allocates."""
        cap = self._stamp.shape[0]
        start = (self._head - self._size) % cap
        out = []
        for k in range(self._size):
            i = (start + k) % cap
            arm = int(self._arm[i])
            name = self.arms[arm] if 0 <= arm < len(self.arms) else "?"
            out.append((int(self._stamp[i]), name, BackendEvent(int(self._kind[i]))))
        self._size = 0
        return out


class LatencyRing:
    """Fixed-size ring of latency samples [ns]; ``push`` does not allocate."""

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity: must be >= 1 (got {capacity})")
        self._buf = np.zeros(capacity, dtype=np.int64)
        self._head = 0
        self.count = 0  # total pushed, including overwritten samples

    def push(self, value_ns: int) -> None:
        self._buf[self._head] = value_ns
        self._head = (self._head + 1) % self._buf.shape[0]
        self.count += 1

    def clear(self) -> None:
        self._head = 0
        self.count = 0

    def samples_ns(self) -> np.ndarray:
        """The stored samples, oldest first (a copy)."""
        cap = self._buf.shape[0]
        if self.count < cap:
            return self._buf[: self.count].copy()
        return np.concatenate((self._buf[self._head :], self._buf[: self._head]))


class JointState:
    """Preallocated joint state of the served arms, filled in place by ``read()``.

    ``q_rad``/``qd_rad_s``: measured position [rad] and velocity [rad/s], ``(n_arms, 7)``.
    ``q_ref_rad``: the newest reference sent to each arm [rad]. ``valid``: per arm, whether
    the values come from the hardware (False before the first feedback). ``stamp_ns``: the
    ``time.perf_counter_ns()`` time of the newest feedback.
    """

    __slots__ = ("arms", "q_rad", "qd_rad_s", "q_ref_rad", "valid", "stamp_ns")

    def __init__(self, arms: Sequence[str] = ARMS) -> None:
        self.arms = tuple(arms)
        n = len(self.arms)
        self.q_rad = np.zeros((n, N_ARM_JOINTS))
        self.qd_rad_s = np.zeros((n, N_ARM_JOINTS))
        self.q_ref_rad = np.zeros((n, N_ARM_JOINTS))
        self.valid = np.zeros(n, dtype=bool)
        self.stamp_ns = 0

    def index(self, arm: str) -> int:
        try:
            return self.arms.index(arm)
        except ValueError:
            raise KeyError(f"unknown arm {arm!r}; valid arms: {', '.join(self.arms)}") from None


class ArmBackend(ABC):
    """Lifecycle-managed arm backend around one servo core (module docstring). Subclasses
    implement the ``_on_*`` hooks, ``read``, ``arm_status`` and, when wall-periodic,
    ``cycle``; the public lifecycle methods enforce the state machine and never raise.

    Args:
        arms: the arms served, distinct names among ``left``, ``right``.
        clock: how the backend is clocked; ``clock.period_s`` is the core's Ruckig cycle.
        smoother: the Ruckig limits (defaults: :class:`SmootherConfig`).
        target_timeout_s: the core's target watchdog [s] (None: none).
        event_capacity: size of :attr:`events`.
        now_ns: the clock of targets and events [ns] (the backend's feedback clock).

    Thread: one servo thread calls everything (not thread-safe).
    """

    def __init__(
        self,
        arms: Sequence[str] = ARMS,
        *,
        clock: ClockSource,
        smoother: SmootherConfig | None = None,
        target_timeout_s: float | None = None,
        event_capacity: int = 256,
        now_ns: Callable[[], int] = time.perf_counter_ns,
    ) -> None:
        arms = tuple(arms)
        unknown = [a for a in arms if a not in ARMS]
        if not arms or unknown or len(set(arms)) != len(arms):
            raise ValueError(f"arms: must be distinct names among {', '.join(ARMS)} (got {arms})")
        if target_timeout_s is not None and not (
            math.isfinite(target_timeout_s) and target_timeout_s > 0.0
        ):
            raise ValueError(f"target_timeout_s: must be > 0 or None (got {target_timeout_s!r})")
        self.arms: tuple[str, ...] = arms
        self.state = JointState(arms)
        self.events = EventRing(event_capacity, arms)
        self.clock = clock
        self.smoother_cfg = SmootherConfig() if smoother is None else smoother
        self.smoother_cfg.validate()
        self.target_timeout_s = target_timeout_s
        self._now_ns = now_ns
        self._lifecycle = Lifecycle.UNCONFIGURED
        #: The servo core (replaced by a fresh one at each configure).
        self.core = self._new_core()

    def _new_core(self) -> ServoCore:
        return ServoCore(
            self.arms,
            self.smoother_cfg,
            self.clock.period_s,
            target_timeout_s=self.target_timeout_s,
            counters=self._core_counters(),
        )

    def _core_counters(self) -> Sequence[CoreCounters] | None:
        """The per-arm counters the core updates (None: its own). Called at configure."""
        return None

    @property
    def lifecycle(self) -> Lifecycle:
        return self._lifecycle

    # ------------------------------------------------------------------ lifecycle
    def configure(self) -> Status:
        """Allocate resources (sockets, buffers, a fresh servo core). UNCONFIGURED → INACTIVE."""
        if self._lifecycle is not Lifecycle.UNCONFIGURED:
            return Status.ERROR
        status = self._on_configure()
        if status is Status.OK:
            self.core = self._new_core()
            self._lifecycle = Lifecycle.INACTIVE
        return status

    def activate(self) -> Status:
        """Start commanding the arms (holding where they are). INACTIVE → ACTIVE."""
        if self._lifecycle is not Lifecycle.INACTIVE:
            return Status.ERROR
        status = self._on_activate()
        if status is Status.OK:
            self._lifecycle = Lifecycle.ACTIVE
        return status

    def deactivate(self) -> Status:
        """Bring the arms to rest and stop commanding them. ACTIVE → INACTIVE.

        The transition happens even if the arms could not be confirmed at rest (the status
        then says so): a deactivation request is never refused.
        """
        if self._lifecycle is not Lifecycle.ACTIVE:
            return Status.ERROR
        try:
            status = self._on_deactivate()
        finally:
            self._lifecycle = Lifecycle.INACTIVE
        return status

    def cleanup(self) -> Status:
        """Release resources. INACTIVE → UNCONFIGURED."""
        if self._lifecycle is not Lifecycle.INACTIVE:
            return Status.ERROR
        try:
            status = self._on_cleanup()
        finally:
            self._lifecycle = Lifecycle.UNCONFIGURED
        return status

    @abstractmethod
    def _on_configure(self) -> Status: ...

    @abstractmethod
    def _on_activate(self) -> Status: ...

    @abstractmethod
    def _on_deactivate(self) -> Status: ...

    @abstractmethod
    def _on_cleanup(self) -> Status: ...

    # ------------------------------------------------------------------ what the servo reads
    def smoother(self, arm: str) -> JointSmoother:
        """The Ruckig smoother of ``arm`` (the core's)."""
        return self.core.smoothers[self.state.index(arm)]

    @abstractmethod
    def arm_status(self, index: int) -> Status:
        """Status of arm ``index`` (in :attr:`arms` order) now, as the servo publishes it in
        ``joint_state``. Servo thread; no I/O."""

    def _engaged(self, index: int) -> bool:
        """Whether arm ``index``'s core is being stepped (a backend that cannot step an arm
        now, e.g. no EGM session, says False: that arm does not hold :attr:`at_rest` up)."""
        return True

    def _takes_target(self, index: int) -> bool:
        """Whether arm ``index`` takes targets now (False e.g. before its core is seeded at
        the measured joints: a target then would be based on a state the arm may not be in)."""
        return True

    @property
    def at_rest(self) -> bool:
        """Every engaged arm's setpoint is at rest (Ruckig finished, zero velocity)."""
        core = self.core
        return all(core.at_rest(i) or not self._engaged(i) for i in range(len(self.arms)))

    @property
    def stopping(self) -> bool:
        """Some arm's smoother is braking to rest (after :meth:`stop`, the watchdog or an
        error) or resting after one, until its next target."""
        core = self.core
        return any(core.stopping(i) for i in range(len(self.arms)))

    @property
    def targets_clamped(self) -> int:
        """Targets clamped into the limits since configure (all arms)."""
        return sum(c.targets_clamped for c in self.core.counters)

    @property
    def targets_refused(self) -> int:
        """Targets refused since configure (all arms; a misshaped array counts once)."""
        return sum(c.targets_refused for c in self.core.counters)

    def counters_dict(self) -> dict[str, dict[str, int]]:
        """All counters by arm (telemetry, statistics files; allocates)."""
        return {arm: self.core.counters[i].as_dict() for i, arm in enumerate(self.arms)}

    def latency_ring(self, arm: str) -> LatencyRing | None:
        """The reply-latency ring of ``arm`` [ns], for backends that reply to hardware
        messages (EGM); None otherwise."""
        return None

    # ------------------------------------------------------------------ loop
    @abstractmethod
    def read(self) -> Status:
        """Fill :attr:`state` in place with the newest feedback (servo rate; no blocking)."""

    def write(self, q_target_rad: np.ndarray) -> Status:
        """Hand the newest joint targets, ``(n_arms, 7)`` [rad] in :attr:`arms` order, to the
        core. Out-of-range joints are clamped (event ``TARGET_CLAMPED``), non-finite rows or a
        misshaped array refused (``ERROR``, event ``TARGET_REFUSED``); nothing outside the
        limits is ever sent. Arms that do not take targets now (:meth:`_takes_target`) skip
        theirs. Servo thread; no I/O, no allocation."""
        if self._lifecycle is not Lifecycle.ACTIVE:
            return Status.ERROR
        now = self._now_ns()
        core = self.core
        if not isinstance(q_target_rad, np.ndarray) or q_target_rad.shape != (
            len(self.arms),
            N_ARM_JOINTS,
        ):
            core.refuse_misshaped()
            self.events.push(now, 0, BackendEvent.TARGET_REFUSED)
            return Status.ERROR
        status = Status.OK
        for i in range(len(self.arms)):
            if not self._takes_target(i):
                continue
            result = core.set_target(i, q_target_rad[i], now)
            if result is TargetStatus.REFUSED:
                self.events.push(now, i, BackendEvent.TARGET_REFUSED)
                status = Status.ERROR
            elif result is TargetStatus.CLAMPED:
                self.events.push(now, i, BackendEvent.TARGET_CLAMPED)
        return status

    def stop(self) -> None:
        """Brake every arm to rest through Ruckig (velocity interface, zero target); the next
        :meth:`write` resumes tracking. Servo thread."""
        self.core.stop_all()

    def cycle(self) -> Status:
        """One wall-periodic servo cycle: step the core once per engaged arm and hand the
        references to the hardware. Servo thread, at the clock's rate; allocation-free.

        A hardware-clocked backend steps its core inside its blocking read
        (:attr:`ClockSource.wait`), so for it this does nothing and returns ``OK``."""
        if self._lifecycle is not Lifecycle.ACTIVE:
            return Status.ERROR
        return Status.OK

    def _step_arm(self, index: int, t_ns: int) -> bool:
        """Step arm ``index``'s core once at ``t_ns`` and record what happened as events;
        True when Ruckig reported an error (the arm fell back to a stop)."""
        happened = self.core.step(index, t_ns)
        if not happened:
            return False  # the common case, without touching the flags
        if happened & StepEvents.TARGET_STALE:
            self.events.push(t_ns, index, BackendEvent.TARGET_STALE)
        if happened & StepEvents.SMOOTHER_ERROR:
            self.events.push(t_ns, index, BackendEvent.SMOOTHER_ERROR)
        if happened & StepEvents.GUARD_CLAMP:
            self.events.push(t_ns, index, BackendEvent.GUARD_CLAMP)
        return bool(happened & StepEvents.SMOOTHER_ERROR)

    # ------------------------------------------------------------------ context manager
    def __enter__(self) -> Self:
        if self._lifecycle is Lifecycle.UNCONFIGURED:
            status = self.configure()
            if status is not Status.OK:
                raise BackendError(f"{type(self).__name__}.configure() returned {status.name}")
        if self._lifecycle is Lifecycle.INACTIVE:
            status = self.activate()
            if status is not Status.OK:
                self.cleanup()
                raise BackendError(f"{type(self).__name__}.activate() returned {status.name}")
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        unwinding = exc_type is not None
        for step in (self._exit_deactivate, self._exit_cleanup):
            try:
                step()
            except Exception:
                if not unwinding:
                    raise
                # Never replace the exception already unwinding; record this one.
                log.exception("%s: error while stopping during an exception", type(self).__name__)

    def _exit_deactivate(self) -> None:
        if self._lifecycle is Lifecycle.ACTIVE:
            status = self.deactivate()
            if status is not Status.OK:
                log.warning("%s: deactivate returned %s", type(self).__name__, status.name)

    def _exit_cleanup(self) -> None:
        if self._lifecycle is Lifecycle.INACTIVE:
            self.cleanup()
