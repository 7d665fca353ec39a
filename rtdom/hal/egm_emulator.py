"""EGM emulator, robot side: plays the YuMi controller's EGM for hardware-in-the-loop runs.

(About 640 lines, not split: :class:`EgmEmulator` is one state machine per arm, the session,
the fault injection and the 4 ms loop share that state; the plant model is the only separable
piece and is 60 lines.)

Per arm, every ``cycle_s`` (4 ms) on an absolute monotonic schedule, the emulator sends an
``EgmRobot`` to the sensor (rtdom's servo, or any EGM sensor such as ``abb_robot_client``'s
``EGM``) with the plant's joint feedback and the planned (filtered) reference, in degrees,
with joint 7 in ``externalJoints[0]``. It applies the references it receives through the
EGM-like tracking model: a first-order low-pass filter (``ref_filter_hz``, as the
controller's ``\\LpFilter``) whose output is the plant's position reference.

It behaves as the controller does on faults:

- no reference for ``comm_timeout_s`` (RAPID ``\\CommTimeout``, about 1 s) → the session
  stops (one last message with ``MCI_STOPPED``, then silence), the arm holds and comes to rest;
- a reference outside the joint limits → the session stops with an error (``MCI_ERROR``,
  RAPID stopped), the reference is not applied;
- a (re)started session numbers its messages from 0 again.

Fault injection (:class:`~rtdom.hal.egm_config.FaultConfig`, seeded per arm and direction so
the pattern is reproducible by sequence number): datagram loss in both directions, added
delay and uniform jitter on robot messages, duplicated robot messages.

The plant is pluggable (:class:`Plant`): :class:`KinematicPlant` here for tests; the MuJoCo
world provides another. Threads: the emulator runs its own loop thread (:meth:`start`) or in
the caller's thread (:meth:`run_for`); the plant is called only from that loop.
"""

from __future__ import annotations

import dataclasses
import enum
import heapq
import math
import select
import socket
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Protocol, Self

import numpy as np
from abb_robot_client._egm_protobuf import egm_pb2
from google.protobuf.message import DecodeError

from rtdom.hal.base import LatencyRing
from rtdom.hal.egm_config import EgmEmulatorConfig
from rtdom.motion.description import ARMS, N_ARM_JOINTS, YUMI

__all__ = [
    "EgmEmulator",
    "EmulatorArmStats",
    "KinematicPlant",
    "Plant",
    "SessionState",
    "StopReason",
]

_MASK32 = 0xFFFFFFFF
_HALF32 = 0x80000000
_N_MAIN = 6
_RAD = math.pi / 180.0
_DEG = 180.0 / math.pi
_MAX_DRAIN = 64  # datagrams read per socket per wake-up (bounded work)


class Plant(Protocol):
    """What the emulator drives: per-arm joint positions in ABB order [rad]."""

    def read_q(self, arm: str) -> np.ndarray:
        """Measured joint positions of ``arm`` [rad] (7, ABB order)."""
        ...

    def apply(self, arm: str, q_ref_rad: np.ndarray) -> None:
        """Set the position reference of ``arm`` [rad] (7, ABB order)."""
        ...

    def advance(self, dt_s: float) -> None:
        """Advance the plant by ``dt_s`` [s] (both arms)."""
        ...


class KinematicPlant:
    """Arms that follow their reference with a first-order lag ``tau_s`` [s] (0 = perfectly).

    Thread-safe (a lock), so a test can read while the emulator thread drives it.
    """

    def __init__(
        self,
        q0_rad: Mapping[str, Sequence[float] | np.ndarray] | None = None,
        *,
        tau_s: float = 0.01,
        arms: Sequence[str] = ARMS,
    ) -> None:
        if not (math.isfinite(tau_s) and tau_s >= 0.0):
            raise ValueError(f"tau_s: must be >= 0 (got {tau_s!r})")
        self.tau_s = float(tau_s)
        self._lock = threading.Lock()
        self._q: dict[str, np.ndarray] = {}
        self._qd: dict[str, np.ndarray] = {}
        self._ref: dict[str, np.ndarray] = {}
        for arm in arms:
            q = np.zeros(N_ARM_JOINTS)
            if q0_rad is not None and arm in q0_rad:
                q = np.array(q0_rad[arm], dtype=float)
                if q.shape != (N_ARM_JOINTS,) or not np.all(np.isfinite(q)):
                    raise ValueError(f"q0_rad[{arm!r}]: expected 7 finite joint values [rad]")
            self._q[arm] = q
            self._qd[arm] = np.zeros(N_ARM_JOINTS)
            self._ref[arm] = q.copy()
        self.time_s = 0.0

    def read_q(self, arm: str) -> np.ndarray:
        with self._lock:
            return self._q[arm].copy()

    def read_qd(self, arm: str) -> np.ndarray:
        """Joint velocities over the last advance [rad/s]."""
        with self._lock:
            return self._qd[arm].copy()

    def reference(self, arm: str) -> np.ndarray:
        with self._lock:
            return self._ref[arm].copy()

    def apply(self, arm: str, q_ref_rad: np.ndarray) -> None:
        with self._lock:
            self._ref[arm][:] = q_ref_rad

    def advance(self, dt_s: float) -> None:
        alpha = 1.0 if self.tau_s == 0.0 else 1.0 - math.exp(-dt_s / self.tau_s)
        with self._lock:
            for arm, q in self._q.items():
                step = alpha * (self._ref[arm] - q)
                q += step
                self._qd[arm][:] = step / dt_s
            self.time_s += dt_s


class SessionState(enum.Enum):
    IDLE = "idle"  # no session started yet
    RUNNING = "running"
    STOPPED = "stopped"  # ended normally (communication timeout, or requested)
    ERROR = "error"  # ended by a fault (out-of-bounds reference)


class StopReason(enum.Enum):
    NONE = "none"
    COMM_TIMEOUT = "comm_timeout"
    OUT_OF_BOUNDS = "out_of_bounds"
    REQUESTED = "requested"


@dataclass
class EmulatorArmStats:
    """Robot-side counts for one arm (a snapshot from :meth:`EgmEmulator.stats`)."""

    state: SessionState = SessionState.IDLE
    stop_reason: StopReason = StopReason.NONE
    sessions: int = 0
    sent: int = 0  # robot messages produced (before injected loss)
    dropped_tx: int = 0  # robot messages dropped by injection
    duplicated: int = 0
    delayed: int = 0
    references: int = 0  # sensor messages applied
    dropped_rx: int = 0  # sensor messages dropped by injection
    ignored: int = 0  # sensor messages outside a running session
    malformed: int = 0
    out_of_bounds: int = 0
    sensor_seq_gaps: int = 0  # missing sensor sequence numbers (rtdom's sensor counts by 1)
    # Cycles in which no sensor message arrived between two robot messages. EGM does not
    # echo sequence numbers, so a reply delayed past the next cycle counts for that cycle.
    missed_replies: int = 0
    send_errors: int = 0
    rx_errors: int = 0


class _RobotArm:
    """Per-arm robot state (emulator loop thread only)."""

    def __init__(
        self, index: int, arm: str, cfg: EgmEmulatorConfig, log_capacity: int, rtt_capacity: int
    ) -> None:
        spec = YUMI.arm(arm)
        self.index = index
        self.name = arm
        self.sensor_addr = (cfg.sensor_host, cfg.port(arm))
        self.lower = spec.lower_rad - cfg.bounds_tolerance_rad
        self.upper = spec.upper_rad + cfg.bounds_tolerance_rad
        self.sock: socket.socket | None = None
        self.stats = EmulatorArmStats()
        self.seq = 0
        self.session_start_ns = 0
        self.last_ref_ns = 0
        self.stop_ns = 0
        self.final_pending = False
        self.q_ref = np.zeros(N_ARM_JOINTS)
        self.q_filt = np.zeros(N_ARM_JOINTS)
        self._q_new = np.zeros(N_ARM_JOINTS)
        self.awaiting_reply = False
        self.last_send_ns = 0
        self.have_sensor_seq = False
        self.last_sensor_seq = 0
        self.round_trip = LatencyRing(rtt_capacity)
        self.log_t = np.zeros(log_capacity, dtype=np.int64)
        self.log_seq = np.zeros(log_capacity, dtype=np.int64)
        self.log_q = np.zeros((log_capacity, N_ARM_JOINTS))
        self.log_head = 0
        self.log_count = 0
        self.rx = egm_pb2.EgmSensor()
        self.buf = bytearray(65536)
        self.view = memoryview(self.buf)
        self.tx = egm_pb2.EgmRobot()
        tx = self.tx
        tx.header.mtype = egm_pb2.EgmHeader.MSGTYPE_DATA
        tx.feedBack.joints.joints.extend([0.0] * _N_MAIN)
        tx.feedBack.externalJoints.joints.append(0.0)
        tx.planned.joints.joints.extend([0.0] * _N_MAIN)
        tx.planned.externalJoints.joints.append(0.0)
        tx.motorState.state = egm_pb2.EgmMotorState.MOTORS_ON
        tx.mciState.state = egm_pb2.EgmMCIState.MCI_UNDEFINED
        tx.rapidExecState.state = egm_pb2.EgmRapidCtrlExecState.RAPID_RUNNING

    def log(self, t_ns: int, seq: int, q: np.ndarray) -> None:
        cap = self.log_t.shape[0]
        if cap == 0:
            return
        self.log_t[self.log_head] = t_ns
        self.log_seq[self.log_head] = seq
        self.log_q[self.log_head] = q
        self.log_head = (self.log_head + 1) % cap
        self.log_count += 1


class EgmEmulator:
    """The robot side of EGM for the arms in ``cfg.arms``, driving ``plant``.

    ``log_capacity`` > 0 keeps that many received references per arm (time, sensor sequence
    number, joints) for :meth:`reference_log`; ``rtt_capacity`` round-trip samples are kept
    per arm for :meth:`round_trip_ns`. Use as a context manager or call
    :meth:`open`/:meth:`start`/:meth:`stop`/:meth:`close`.
    """

    def __init__(
        self,
        cfg: EgmEmulatorConfig | None,
        plant: Plant,
        *,
        log_capacity: int = 0,
        rtt_capacity: int = 8192,
    ) -> None:
        cfg = EgmEmulatorConfig() if cfg is None else cfg
        cfg.validate()
        if log_capacity < 0:
            raise ValueError(f"log_capacity: must be >= 0 (got {log_capacity})")
        if rtt_capacity < 1:
            raise ValueError(f"rtt_capacity: must be >= 1 (got {rtt_capacity})")
        self.cfg = cfg
        self.plant = plant
        self._arms = [
            _RobotArm(i, arm, cfg, log_capacity, rtt_capacity) for i, arm in enumerate(cfg.arms)
        ]
        self._by_name = {a.name: a for a in self._arms}
        seeds = np.random.SeedSequence(cfg.faults.seed).spawn(2 * len(self._arms))
        self._rng_tx = [np.random.default_rng(seeds[2 * i]) for i in range(len(self._arms))]
        self._rng_rx = [np.random.default_rng(seeds[2 * i + 1]) for i in range(len(self._arms))]
        self._period_ns = round(cfg.cycle_s * 1e9)
        self._timeout_ns = round(cfg.comm_timeout_s * 1e9)
        self._restart_ns = round(cfg.auto_restart_s * 1e9)
        f = cfg.ref_filter_hz
        self._alpha = 1.0 if f == 0.0 else 1.0 - math.exp(-2.0 * math.pi * f * cfg.cycle_s)
        self._delayed: list[tuple[int, int, int, bytes]] = []
        self._delayed_counter = 0
        self._socks: list[socket.socket] = []
        self._sock_arm: dict[int, _RobotArm] = {}
        self._lock = threading.Lock()
        self._requests: list[tuple[str, bool]] = []  # (arm, start?) from other threads
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._epoch_ns = time.perf_counter_ns()
        #: Cycles skipped because the loop ran late (no catch-up burst), and cycles run.
        self.overruns = 0
        self.cycles = 0

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> None:
        """Create the robot-side sockets (bound to ``robot_host``, ephemeral ports)."""
        if self._socks:
            return
        try:
            for arm in self._arms:
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                arm.sock = sock
                sock.bind((self.cfg.robot_host, 0))
                sock.setblocking(False)
                self._socks.append(sock)
                self._sock_arm[sock.fileno()] = arm
        except OSError:
            self.close()
            raise

    def close(self) -> None:
        self.stop()
        for arm in self._arms:
            if arm.sock is not None:
                arm.sock.close()
                arm.sock = None
        self._socks = []
        self._sock_arm = {}

    def start(self) -> None:
        """Open, start a session on every arm, and run the loop in a background thread."""
        self.open()
        if self._thread is not None:
            return
        now = time.perf_counter_ns()
        for arm in self._arms:
            if arm.stats.state is not SessionState.RUNNING:
                self._start_session(arm, now)
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, args=(None,), name="egm-emulator")
        self._thread.daemon = True
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the loop thread (sessions keep their state; the plant stops advancing)."""
        thread = self._thread
        if thread is None:
            return
        self._stop.set()
        thread.join(timeout_s)
        self._thread = None

    def run_for(self, duration_s: float, *, start_sessions: bool = True) -> None:
        """Run the loop in the calling thread for ``duration_s`` [s]."""
        if self._thread is not None:
            raise RuntimeError("run_for: the emulator thread is already running")
        self.open()
        now = time.perf_counter_ns()
        if start_sessions:
            for arm in self._arms:
                if arm.stats.state is not SessionState.RUNNING:
                    self._start_session(arm, now)
        self._stop.clear()
        self._loop(now + round(duration_s * 1e9))

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ------------------------------------------------------------------ control and state
    def start_session(self, arm: str) -> None:
        """(Re)start ``arm``'s session: sequence numbers from 0. Thread-safe."""
        self._request(arm, True)

    def stop_session(self, arm: str) -> None:
        """End ``arm``'s session as if RAPID left EGMRunJoint. Thread-safe."""
        self._request(arm, False)

    def _request(self, arm: str, start: bool) -> None:
        if arm not in self._by_name:
            raise KeyError(f"unknown arm {arm!r}; emulated arms: {', '.join(self._by_name)}")
        if self._thread is None:
            self._apply_request(arm, start, time.perf_counter_ns())
            return
        with self._lock:
            self._requests.append((arm, start))

    def _apply_request(self, name: str, start: bool, now: int) -> None:
        arm = self._by_name[name]
        if start:
            self._start_session(arm, now)
        elif arm.stats.state is SessionState.RUNNING:
            self._end_session(arm, SessionState.STOPPED, StopReason.REQUESTED, now)

    def state(self, arm: str) -> SessionState:
        return self._arm(arm).stats.state

    def stats(self, arm: str) -> EmulatorArmStats:
        """A snapshot of ``arm``'s counters."""
        with self._lock:
            return dataclasses.replace(self._arm(arm).stats)

    def robot_address(self, arm: str) -> tuple[str, int]:
        sock = self._arm(arm).sock
        if sock is None:
            raise RuntimeError("robot_address: the emulator is not open")
        host, port = sock.getsockname()[:2]
        return (str(host), int(port))

    def round_trip_ns(self, arm: str) -> np.ndarray:
        """Robot send → first reply received, per cycle [ns]."""
        return self._arm(arm).round_trip.samples_ns()

    def round_trip_count(self, arm: str) -> int:
        """Round-trip samples recorded so far (including any overwritten in the ring)."""
        return self._arm(arm).round_trip.count

    def reference_log(self, arm: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Received references, oldest first: (t [ns], sensor seqno, q (n, 7) [rad])."""
        a = self._arm(arm)
        cap = a.log_t.shape[0]
        n = min(a.log_count, cap)
        # Once the ring has wrapped, the oldest entry sits at the head.
        idx = np.arange(n) if n < cap else (np.arange(n) + a.log_head) % cap
        return a.log_t[idx].copy(), a.log_seq[idx].copy(), a.log_q[idx].copy()

    def _arm(self, arm: str) -> _RobotArm:
        try:
            return self._by_name[arm]
        except KeyError:
            raise KeyError(
                f"unknown arm {arm!r}; emulated arms: {', '.join(self._by_name)}"
            ) from None

    # ------------------------------------------------------------------ loop
    def _loop(self, until_ns: int | None) -> None:
        period = self._period_ns
        next_ns = time.perf_counter_ns()
        socks = self._socks
        while not self._stop.is_set():
            now = time.perf_counter_ns()
            if until_ns is not None and now >= until_ns:
                break
            wake = next_ns
            if self._delayed and self._delayed[0][0] < wake:
                wake = self._delayed[0][0]
            if until_ns is not None and until_ns < wake:
                wake = until_ns
            if now < wake:
                # select() has µs resolution (epoll only ms): the cycle must stay at 4 ms.
                ready, _, _ = select.select(socks, [], [], (wake - now) * 1e-9)
                if ready:
                    t = time.perf_counter_ns()
                    for sock in ready:
                        self._drain(self._sock_arm[sock.fileno()], t)
                continue
            self._release_delayed(now)
            if now >= next_ns:
                self._cycle(now)
                self.cycles += 1
                next_ns += period
                if next_ns <= now:
                    # Late by more than a period: skip the missed cycles, no catch-up burst.
                    missed = (now - next_ns) // period + 1
                    self.overruns += missed
                    next_ns += missed * period

    def _cycle(self, now: int) -> None:
        # Replies already in the sockets count as received before this cycle: when the loop
        # comes back late (physics or the OS delayed this thread), it has not been in
        # select() since the last send, and a reply the sensor sent in time must not be
        # counted as missed for it.
        for arm in self._arms:
            self._drain(arm, now)
        if self._requests:
            with self._lock:
                requests, self._requests = self._requests, []
            for name, start in requests:
                self._apply_request(name, start, now)
        alpha = self._alpha
        for arm in self._arms:
            st = arm.stats
            if st.state is SessionState.RUNNING:
                if arm.awaiting_reply:
                    st.missed_replies += 1
                    arm.awaiting_reply = False
                if now - arm.last_ref_ns > self._timeout_ns:
                    self._end_session(arm, SessionState.STOPPED, StopReason.COMM_TIMEOUT, now)
            elif (
                st.state is SessionState.STOPPED
                and self._restart_ns > 0
                and now - arm.stop_ns >= self._restart_ns
            ):
                self._start_session(arm, now)
            # EGM's reference filter; after a stop the reference is frozen and the arm settles.
            arm.q_filt += alpha * (arm.q_ref - arm.q_filt)
            self.plant.apply(arm.name, arm.q_filt)
        self.plant.advance(self.cfg.cycle_s)
        for arm in self._arms:
            if arm.stats.state is SessionState.RUNNING or arm.final_pending:
                self._send_robot(arm, now)
                arm.final_pending = False

    def _start_session(self, arm: _RobotArm, now: int) -> None:
        q = np.asarray(self.plant.read_q(arm.name), dtype=float)
        arm.q_ref[:] = q
        arm.q_filt[:] = q
        arm.seq = 0
        arm.session_start_ns = now
        arm.last_ref_ns = now
        arm.awaiting_reply = False
        arm.have_sensor_seq = False
        arm.final_pending = False
        with self._lock:
            arm.stats.state = SessionState.RUNNING
            arm.stats.stop_reason = StopReason.NONE
            arm.stats.sessions += 1
        arm.tx.mciState.state = egm_pb2.EgmMCIState.MCI_RUNNING
        arm.tx.rapidExecState.state = egm_pb2.EgmRapidCtrlExecState.RAPID_RUNNING

    def _end_session(
        self, arm: _RobotArm, state: SessionState, reason: StopReason, now: int
    ) -> None:
        arm.q_ref[:] = arm.q_filt  # hold: the arm decelerates onto the filtered reference
        arm.stop_ns = now
        arm.final_pending = True
        arm.awaiting_reply = False
        with self._lock:
            arm.stats.state = state
            arm.stats.stop_reason = reason
        if state is SessionState.ERROR:
            arm.tx.mciState.state = egm_pb2.EgmMCIState.MCI_ERROR
            arm.tx.rapidExecState.state = egm_pb2.EgmRapidCtrlExecState.RAPID_STOPPED
        else:
            arm.tx.mciState.state = egm_pb2.EgmMCIState.MCI_STOPPED

    def _send_robot(self, arm: _RobotArm, now: int) -> None:
        tx = arm.tx
        tx.header.seqno = arm.seq
        arm.seq = (arm.seq + 1) & _MASK32
        tx.header.tm = ((now - arm.session_start_ns) // 1_000_000) & _MASK32
        q = self.plant.read_q(arm.name)
        fj = tx.feedBack.joints.joints
        pj = tx.planned.joints.joints
        for i in range(_N_MAIN):
            fj[i] = q[i] * _DEG
            pj[i] = arm.q_filt[i] * _DEG
        tx.feedBack.externalJoints.joints[0] = q[_N_MAIN] * _DEG
        tx.planned.externalJoints.joints[0] = arm.q_filt[_N_MAIN] * _DEG
        since = now - self._epoch_ns
        tx.feedBack.time.sec = since // 1_000_000_000
        tx.feedBack.time.usec = (since // 1000) % 1_000_000
        tx.mciConvergenceMet = bool(np.all(np.abs(q - arm.q_ref) < self.cfg.convergence_tol_rad))
        data = tx.SerializeToString()
        faults = self.cfg.faults
        rng = self._rng_tx[arm.index]
        # Fixed number of draws per message, so the pattern depends only on the seqno.
        u_loss, u_dup, u_jit1, u_jit2 = rng.random(4)
        arm.stats.sent += 1
        arm.last_send_ns = now
        if arm.stats.state is SessionState.RUNNING:
            arm.awaiting_reply = True
        if u_loss < faults.loss_rate:
            arm.stats.dropped_tx += 1
            return
        self._emit(arm, data, now, faults.delay_s + u_jit1 * faults.jitter_s)
        if u_dup < faults.duplicate_rate:
            arm.stats.duplicated += 1
            self._emit(arm, data, now, faults.delay_s + u_jit2 * faults.jitter_s)

    def _emit(self, arm: _RobotArm, data: bytes, now: int, delay_s: float) -> None:
        if delay_s <= 0.0:
            self._sendto(arm, data)
            return
        arm.stats.delayed += 1
        self._delayed_counter += 1
        heapq.heappush(
            self._delayed, (now + round(delay_s * 1e9), self._delayed_counter, arm.index, data)
        )

    def _release_delayed(self, now: int) -> None:
        while self._delayed and self._delayed[0][0] <= now:
            _, _, index, data = heapq.heappop(self._delayed)
            self._sendto(self._arms[index], data)

    def _sendto(self, arm: _RobotArm, data: bytes) -> None:
        if arm.sock is None:
            return
        try:
            arm.sock.sendto(data, arm.sensor_addr)
        except OSError:
            # Nobody listening (ICMP port unreachable surfaces here on Linux), buffer full.
            arm.stats.send_errors += 1

    def _drain(self, arm: _RobotArm, now: int) -> None:
        sock = arm.sock
        if sock is None:
            return
        st = arm.stats
        rx = arm.rx
        for _ in range(_MAX_DRAIN):
            try:
                n, _addr = sock.recvfrom_into(arm.buf)
            except BlockingIOError:
                return
            except OSError:
                st.rx_errors += 1
                continue
            if st.state is not SessionState.RUNNING:
                st.ignored += 1
                continue
            if self._rng_rx[arm.index].random() < self.cfg.faults.loss_rate:
                st.dropped_rx += 1
                continue
            try:
                rx.ParseFromString(arm.view[:n])
            except DecodeError:
                st.malformed += 1
                continue
            joints = rx.planned.joints.joints
            if len(joints) < _N_MAIN:
                st.malformed += 1
                continue
            q = arm._q_new
            for i in range(_N_MAIN):
                q[i] = joints[i] * _RAD
            ext = rx.planned.externalJoints.joints
            # A sensor without the 7th axis leaves the arm angle where it is.
            q[_N_MAIN] = ext[0] * _RAD if len(ext) >= 1 else arm.q_ref[_N_MAIN]
            if not (np.all(np.isfinite(q)) and np.all(q >= arm.lower) and np.all(q <= arm.upper)):
                st.out_of_bounds += 1
                self._end_session(arm, SessionState.ERROR, StopReason.OUT_OF_BOUNDS, now)
                continue
            arm.q_ref[:] = q
            arm.last_ref_ns = now
            st.references += 1
            if arm.awaiting_reply:
                arm.awaiting_reply = False
                arm.round_trip.push(now - arm.last_send_ns)
            seq = rx.header.seqno
            if arm.have_sensor_seq:
                d = (seq - arm.last_sensor_seq) & _MASK32
                if 1 < d < _HALF32:
                    st.sensor_seq_gaps += d - 1
            arm.have_sensor_seq = True
            arm.last_sensor_seq = seq
            arm.log(now, seq, q)
