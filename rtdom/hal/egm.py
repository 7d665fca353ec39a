"""ABB EGM backend, sensor side: rtdom's servo answering the YuMi controller over UDP.

Protocol (EGM joint mode, ``abb_robot_client``'s ``egm.proto``): the robot starts a session
and sends ``EgmRobot`` every 4 ms per arm; the sensor replies to the sender with an
``EgmSensor`` (``header.mtype = MSGTYPE_CORRECTION``, increasing ``header.seqno``, ``tm`` in
ms) carrying joint references in **degrees**. For the YuMi's 7-axis arms ABB joint 7 (the
arm angle) travels in ``externalJoints[0]`` and joints 1–6 in ``joints``, both for the
robot's feedback and for the sensor's ``planned`` references; rtdom's vectors are in ABB
order, so the mapping is ``q[0:6] ↔ joints`` and ``q[6] ↔ externalJoints[0]``.

Hardware-clocked loop: :meth:`EgmBackend.serve_once` (the backend's
:class:`~rtdom.hal.base.ClockSource` wait) blocks on the robot messages; each new message
steps that arm's servo core once (:class:`~rtdom.motion.servo_core.ServoCore`: the target
watchdog, Ruckig with ``dt`` = the EGM cycle, 4 ms, and the final
:class:`~rtdom.motion.smoothing.ReferenceGuard`: joint limits and the per-cycle Ruckig
velocity bound) and replies at once with the core's reference for that arm. The core is
stepped *inside* ``serve_once``, between the receive and the send, rather than once per servo
cycle outside it: each arm is clocked by its own robot (the two arms' messages need not arrive
together), and the reply carries the setpoint computed for the message it answers, with no
extra cycle of delay. The controller's targets arrive through :meth:`EgmBackend.write` (the
base's: into the core) between calls, in the same thread.

Session tracking per arm: the first message and any restart (sequence number 0, or a jump
backwards beyond any plausible reordering) start a session, in which the smoother is
re-seeded at the robot's feedback and holds there until a target arrives; sequence gaps are
counted as lost packets, duplicates and late (reordered) datagrams are answered without
stepping; the robot's motor, RAPID and EGM (MCI) states are tracked; silence longer than
``comm_timeout_s`` during a session is a communication loss (status ``COMM_LOSS``, event).

Security (what a datagram must be to reach the joint state). EGM itself has no
authentication, so the servo binds each arm's session to one peer and checks every value:

- **One peer per session.** The session belongs to one robot address *and port*: the first
  accepted datagram binds both (the host must be ``robot_host`` when that is set; with an
  empty ``robot_host`` the first sender's host is learned and then fixed for the channel's
  life). Datagrams from any other address or port are dropped and counted (``foreign``)
  without being parsed into any state. :meth:`EgmConfig.validate` refuses an empty
  ``robot_host`` unless ``bind_host`` is loopback (127.0.0.0/8), so on a robot network the
  host is always fixed by configuration.
- **A new session only after the old one ended.** A session start (sequence number 0, a jump
  backwards beyond :data:`REORDER_WINDOW`, or the robot's MCI state going from stopped/error
  to running) is accepted only from the session's host, and only when a restart is possible:
  the robot reported the session's end (MCI stopped or error), or nothing came from the
  session's peer for longer than ``comm_timeout_s`` (a communication loss). Only then may the
  port change (a restarted controller opens a new socket); a datagram from the host on a new
  port then starts a session whatever its sequence number, because a restarted controller's
  first messages may have been lost. A session start while the session's traffic flows is
  dropped without a reply and counted (``restarts_refused``, event ``RESTART_REFUSED`` once
  per run); it does not refresh the session's liveness, so a controller that really
  restarted without reporting it is accepted once ``comm_timeout_s`` has passed.
- **Feedback is checked at the wire**, before any of it is used, and a message that fails
  changes neither ``q_fb_rad`` / ``qd_fb_rad_s`` nor the robot states nor the backend state:
  non-finite joints (``feedback_nonfinite``); joints beyond the limits of
  :data:`rtdom.motion.description.YUMI` by more than :data:`FEEDBACK_LIMIT_MARGIN_RAD`
  (``feedback_out_of_range``); and, within a session, a change from the last accepted
  feedback larger than the joint's velocity limit (the robot description's, the hardware's:
  between sessions RAPID may move the arm at full speed) × the elapsed cycles (from the
  sequence numbers) × :data:`FEEDBACK_JUMP_MARGIN` + :data:`FEEDBACK_JUMP_SLACK_RAD`
  (``feedback_implausible``). A session start is checked for finiteness and range only: the
  arm may have moved anywhere between sessions.
- **What a rejected message does.** Within a running session it is answered with the last
  guarded reference and zero speed (the arm holds for that cycle and EGM stays alive), and
  Ruckig is *not* stepped: a message that cannot be trusted does not clock the motion. Its
  sequence number is tracked (it is not a lost packet). A rejected session start is not
  answered and starts nothing. The first rejection of a run pushes ``FEEDBACK_REJECTED``.
- **A run of rejections is a fault.** :data:`FEEDBACK_FAULT_RUN` consecutive rejected
  messages (20 ms at 4 ms) latch a feedback fault on the arm (``feedback_faults``, event
  ``FEEDBACK_FAULT``): its status is ``ERROR``, its state is not ``valid``, the smoother is
  braked and no longer stepped, the reference is held and targets are ignored. The latch
  clears only with a new session (the robot restarted EGM after a session end or a
  communication loss) or a re-activation of the backend, never by itself.

A party that can forge the robot's source address and port on the robot network is not
stopped by these checks (EGM has no authentication): keep the robot network separate.

Why this module is about 900 lines and not split: it is one protocol. The wire checks of the
channel (:class:`EgmArmChannel`: peer binding, sequence tracking, feedback checks) and the
backend's session handling (:class:`EgmBackend`: what a rejected, refused or new-session
message does to the arm, the fault latch, the reply) implement the security rules above
together, and the rules are read and reviewed as one; the tests of those rules import both
sides' constants from here. Ruckig, the guard and the watchdog are no longer here (the servo
core, :mod:`rtdom.motion.servo_core`).
"""

from __future__ import annotations

import enum
import logging
import math
import select
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from abb_robot_client._egm_protobuf import egm_pb2
from google.protobuf.message import DecodeError

from rtdom.hal.base import (
    ArmBackend,
    BackendEvent,
    ClockKind,
    ClockSource,
    LatencyRing,
    Lifecycle,
    Status,
    worst,
)
from rtdom.hal.egm_config import EgmConfig
from rtdom.motion.description import FEEDBACK_LIMIT_MARGIN_RAD, N_ARM_JOINTS, YUMI
from rtdom.motion.servo_core import CoreCounters

__all__ = [
    "FEEDBACK_FAULT_RUN",
    "FEEDBACK_JUMP_MARGIN",
    "FEEDBACK_JUMP_SLACK_RAD",
    "FEEDBACK_LIMIT_MARGIN_RAD",
    "EgmArmChannel",
    "EgmArmCounters",
    "EgmBackend",
    "MciState",
    "MotorState",
    "RapidState",
    "RxKind",
]

log = logging.getLogger(__name__)

_MASK32 = 0xFFFFFFFF
_HALF32 = 0x80000000
#: A sequence number this far behind the newest is a restarted robot, not a reordering.
REORDER_WINDOW = 16
_WINDOW_MASK = (1 << 64) - 1
#: Factor on the hardware velocity limit × elapsed time that a joint may move between two
#: accepted feedback messages: a real arm never exceeds its limit; 1.5 absorbs the robot's
#: sampling jitter and the rounding of its degree values.
FEEDBACK_JUMP_MARGIN = 1.5
#: Constant allowance on top [rad] (0.05 deg): measurement noise on an arm at rest.
FEEDBACK_JUMP_SLACK_RAD = math.radians(0.05)
#: Consecutive rejected messages that latch a feedback fault on the arm (20 ms at 4 ms):
#: one odd datagram is dropped and survived; a robot that keeps sending feedback the servo
#: cannot trust must not be commanded on the strength of the last good sample.
FEEDBACK_FAULT_RUN = 5
_N_MAIN = 6  # joints 1-6 in ``joints``; joint 7 in ``externalJoints[0]``
_RAD = math.pi / 180.0
_DEG = 180.0 / math.pi


class MciState(enum.IntEnum):
    """EGM (motion correction interface) state reported by the robot (``EgmMCIState``)."""

    UNDEFINED = egm_pb2.EgmMCIState.MCI_UNDEFINED
    ERROR = egm_pb2.EgmMCIState.MCI_ERROR
    STOPPED = egm_pb2.EgmMCIState.MCI_STOPPED
    RUNNING = egm_pb2.EgmMCIState.MCI_RUNNING


class MotorState(enum.IntEnum):
    UNDEFINED = egm_pb2.EgmMotorState.MOTORS_UNDEFINED
    ON = egm_pb2.EgmMotorState.MOTORS_ON
    OFF = egm_pb2.EgmMotorState.MOTORS_OFF


class RapidState(enum.IntEnum):
    UNDEFINED = egm_pb2.EgmRapidCtrlExecState.RAPID_UNDEFINED
    STOPPED = egm_pb2.EgmRapidCtrlExecState.RAPID_STOPPED
    RUNNING = egm_pb2.EgmRapidCtrlExecState.RAPID_RUNNING


class RxKind(enum.Enum):
    """What :meth:`EgmArmChannel.receive` found."""

    NONE = "none"  # nothing to read
    DATA = "data"  # the next message of the running session (maybe after a gap)
    NEW_SESSION = "new_session"
    DUPLICATE = "duplicate"  # same sequence number as the newest
    LATE = "late"  # older than the newest (reordered): answered, not used
    MALFORMED = "malformed"  # not an EgmRobot, or without the 6 + 1 joints
    FOREIGN = "foreign"  # not from the session's robot address and port (or robot_host)
    REFUSED = "refused"  # a session start while the running session's traffic flows: dropped
    REJECTED = "rejected"  # in-session feedback that fails the checks: held, not used
    REJECTED_START = "rejected_start"  # a session start whose feedback fails: nothing started
    IO_ERROR = "io_error"


@dataclass
class EgmArmCounters(CoreCounters):
    """Per-arm event counts since configure (plain ints; :meth:`as_dict` for telemetry): the
    servo core's (``steps``: one per new in-session message while active, target clamps and
    refusals, guard clamps, Ruckig errors, watchdog stops) and the channel's."""

    messages: int = 0  # robot messages accepted (not malformed/foreign/refused/rejected)
    replies: int = 0
    sessions: int = 0
    lost_packets: int = 0  # sequence gaps within sessions
    duplicates: int = 0
    late: int = 0  # reordered: arrived after a newer one (not counted as lost)
    malformed: int = 0
    foreign: int = 0  # from another address or port than the session's: dropped unparsed
    restarts_refused: int = 0  # session starts while the session's traffic flowed: dropped
    feedback_nonfinite: int = 0  # rejected: NaN or inf joints
    feedback_out_of_range: int = 0  # rejected: beyond the joint limits + the margin
    feedback_implausible: int = 0  # rejected: a jump no joint can make in the elapsed cycles
    feedback_faults: int = 0  # runs of FEEDBACK_FAULT_RUN rejections (arm latched to ERROR)
    rx_errors: int = 0
    send_errors: int = 0
    missed_replies: int = 0  # robot messages (while active) that got no reply
    comm_losses: int = 0


class EgmArmChannel:
    """One arm's EGM channel: a UDP socket bound to ``bind_host:port``, bound in turn to one
    robot peer (address and port) per session, replying to that peer.

    The peer is learned from the first accepted datagram (its host must be ``robot_host`` when
    set); see the module docstring for when the port may change and what feedback is refused.
    Preallocates the receive buffer and both protobuf messages. Holds the newest *accepted*
    feedback (``q_fb_rad`` [rad], ``qd_fb_rad_s`` [rad/s], the robot's own ``q_planned_rad``),
    the robot's states and the session's sequence tracking. Thread: the servo thread.
    """

    def __init__(
        self,
        arm: str,
        *,
        bind_host: str,
        port: int,
        cycle_s: float = 0.004,
        robot_host: str = "",
        mech_unit: str = "",
        latency_capacity: int = 8192,
        send_speed_ref: bool = True,
        comm_timeout_s: float = 0.05,
    ) -> None:
        self.arm = arm
        self.label = f"{arm} ({mech_unit})" if mech_unit else arm
        self.bind_host = bind_host
        self.port = port
        self.cycle_s = cycle_s
        self.robot_host = robot_host
        self.comm_timeout_ns = round(comm_timeout_s * 1e9)
        self.counters = EgmArmCounters()
        self.latency = LatencyRing(latency_capacity)
        #: The session's peer (host, port); None until the first accepted datagram.
        self.robot_addr: tuple[str, int] | None = None
        # The robot's host: fixed by configuration, or learned once from the first peer.
        self._robot_host: str | None = robot_host or None
        self._sock: socket.socket | None = None
        self._buf = bytearray(65536)
        self._view = memoryview(self._buf)
        self._rx = egm_pb2.EgmRobot()
        self._tx = egm_pb2.EgmSensor()
        self._tx.header.mtype = egm_pb2.EgmHeader.MSGTYPE_CORRECTION
        self._tx.planned.joints.joints.extend([0.0] * _N_MAIN)
        self._tx.planned.externalJoints.joints.append(0.0)
        self._pj = self._tx.planned.joints.joints
        self._pe = self._tx.planned.externalJoints.joints
        self._send_speed = send_speed_ref
        if send_speed_ref:
            self._tx.speedRef.joints.joints.extend([0.0] * _N_MAIN)
            self._tx.speedRef.externalJoints.joints.append(0.0)
        self._sj = self._tx.speedRef.joints.joints
        self._se = self._tx.speedRef.externalJoints.joints
        self._tx_seq = 0
        self._epoch_ns = time.perf_counter_ns()
        # Feedback checks: the limits widened by the margin, and the largest step per cycle a
        # joint can make (hardware velocity limit x cycle x margin) [rad].
        spec = YUMI.arm(arm)
        self._fb_lower = [float(v) - FEEDBACK_LIMIT_MARGIN_RAD for v in spec.lower_rad]
        self._fb_upper = [float(v) + FEEDBACK_LIMIT_MARGIN_RAD for v in spec.upper_rad]
        self._fb_step = [float(v) * cycle_s * FEEDBACK_JUMP_MARGIN for v in spec.velocity_rad_s]
        self._q_new = np.zeros(N_ARM_JOINTS)  # a datagram's joints [rad] until they pass
        # Feedback and robot state.
        self.q_fb_rad = np.zeros(N_ARM_JOINTS)
        self.qd_fb_rad_s = np.zeros(N_ARM_JOINTS)
        self.q_planned_rad = np.zeros(N_ARM_JOINTS)
        self.has_feedback = False
        self._fb_seq = 0  # sequence number of the feedback in q_fb_rad
        self.motors = MotorState.UNDEFINED
        self.mci = MciState.UNDEFINED
        self.rapid = RapidState.UNDEFINED
        self.convergence_met = False
        self.utilization = 0.0
        # Session.
        self.in_session = False
        self.last_seq = 0
        self._have_seq = False
        self._window = 0  # received bitmap of the newest sequence numbers
        #: Receive time [ns] of the newest datagram from the session's peer that was not
        #: refused (the session's liveness; a refused restart does not refresh it).
        self.last_rx_ns = 0
        self.session_start_ns = 0
        #: Consecutive rejected messages (reset by an accepted one), and consecutive refused
        #: session starts (reset by any accepted message).
        self.reject_run = 0
        self.refuse_run = 0

    # ------------------------------------------------------------------ socket
    def open(self) -> None:
        """Create and bind the socket (non-blocking). Raises ``OSError`` (configure time)."""
        if self._sock is not None:
            return
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.bind_host, self.port))
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        self._sock = sock

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def fileno(self) -> int:
        return -1 if self._sock is None else self._sock.fileno()

    @property
    def local_address(self) -> tuple[str, int]:
        """(host, port) actually bound (the port is the ephemeral one if configured as 0)."""
        if self._sock is None:
            return (self.bind_host, self.port)
        host, port = self._sock.getsockname()[:2]
        return (str(host), int(port))

    @property
    def local_port(self) -> int:
        return self.local_address[1]

    # ------------------------------------------------------------------ receive
    def restart_allowed(self, t_ns: int) -> bool:
        """Whether a new session may start now: none yet, the robot reported the session's end
        (MCI stopped or error), or its peer has been silent for longer than the comm timeout."""
        return (
            self.robot_addr is None
            or not self.in_session
            or t_ns - self.last_rx_ns > self.comm_timeout_ns
        )

    def receive(self, t_ns: int) -> RxKind:
        """Read at most one datagram (never blocks) and update feedback and session state, if
        the datagram passes the session and feedback checks (module docstring).

        ``t_ns`` is the ``perf_counter_ns`` time the loop woke for it (the latency origin and
        the liveness clock). Servo thread; allocation-free apart from protobuf's parse.
        """
        sock = self._sock
        if sock is None:
            return RxKind.NONE
        try:
            n, addr = sock.recvfrom_into(self._buf)
        except BlockingIOError:
            return RxKind.NONE
        except OSError:
            # e.g. ECONNREFUSED queued by an ICMP error after a reply to a closed port.
            self.counters.rx_errors += 1
            return RxKind.IO_ERROR
        host = self._robot_host
        if host is not None and addr[0] != host:
            self.counters.foreign += 1
            return RxKind.FOREIGN
        peer = self.robot_addr
        new_peer = peer is None or addr[1] != peer[1]
        if new_peer and peer is not None and not self.restart_allowed(t_ns):
            # The robot host on another port while the session runs: not the session's peer.
            self.counters.foreign += 1
            return RxKind.FOREIGN
        rx = self._rx
        try:
            rx.ParseFromString(self._view[:n])
        except DecodeError:
            self.counters.malformed += 1
            return RxKind.MALFORMED
        fb = rx.feedBack
        joints = fb.joints.joints
        ext = fb.externalJoints.joints
        if len(joints) < _N_MAIN or len(ext) < 1:
            self.counters.malformed += 1
            return RxKind.MALFORMED
        seq = rx.header.seqno
        # A new peer (first datagram, or a restarted controller's new socket) always starts a
        # session: its first messages may have been lost, so its sequence number says nothing.
        kind = RxKind.NEW_SESSION if new_peer else self._classify(seq)
        if kind is RxKind.DUPLICATE or kind is RxKind.LATE:
            self._commit_seq(kind, seq)
            self.last_rx_ns = t_ns
            self.counters.messages += 1
            if kind is RxKind.DUPLICATE:
                self.counters.duplicates += 1
            else:
                self.counters.late += 1
            return kind
        if kind is RxKind.NEW_SESSION and not self.restart_allowed(t_ns):
            # seqno 0 (or a jump back) while the session's traffic flows: a stranger's or a
            # confused datagram, not a restart. Not answered; liveness is not refreshed.
            self.counters.restarts_refused += 1
            self.refuse_run += 1
            return RxKind.REFUSED
        if not self._check_feedback(joints, ext, seq, fresh=kind is RxKind.NEW_SESSION):
            self.reject_run += 1
            if kind is RxKind.NEW_SESSION:
                return RxKind.REJECTED_START
            self._commit_seq(kind, seq)  # received, so not a lost packet
            self.last_rx_ns = t_ns
            return RxKind.REJECTED
        # Accepted: from here on the datagram is the session's truth.
        if new_peer:
            self.robot_addr = addr
            self._robot_host = addr[0]
        self._commit_seq(kind, seq)
        self.last_rx_ns = t_ns
        self.counters.messages += 1
        self.reject_run = 0
        self.refuse_run = 0
        ended_before = self.mci is MciState.STOPPED or self.mci is MciState.ERROR
        self._read_states(rx)
        ended = self.mci is MciState.STOPPED or self.mci is MciState.ERROR
        if kind is RxKind.DATA and ended_before and not ended:
            kind = RxKind.NEW_SESSION  # EGM restarted while the sequence continued
        if kind is RxKind.NEW_SESSION:
            self.counters.sessions += 1
            self.session_start_ns = t_ns
        # A session lasts until the robot reports that it stopped EGM (or errored).
        self.in_session = not ended
        q = self.q_fb_rad
        qd = self.qd_fb_rad_s
        fresh = kind is RxKind.NEW_SESSION or not self.has_feedback
        # Velocity over the robot cycles since the feedback held (rejected ones in between).
        dt = self.cycle_s * ((seq - self._fb_seq) & _MASK32 or 1)
        q_new = self._q_new
        for i in range(N_ARM_JOINTS):
            value = float(q_new[i])
            qd[i] = 0.0 if fresh else (value - q[i]) / dt
            q[i] = value
        self.has_feedback = True
        self._fb_seq = seq
        if rx.HasField("planned"):
            pj = rx.planned.joints.joints
            pe = rx.planned.externalJoints.joints
            if len(pj) >= _N_MAIN and len(pe) >= 1:
                # The robot's own plan is informative only; a non-finite one is not kept.
                finite = math.isfinite(pe[0])
                for i in range(_N_MAIN):
                    finite = finite and math.isfinite(pj[i])
                if finite:
                    planned = self.q_planned_rad
                    for i in range(_N_MAIN):
                        planned[i] = pj[i] * _RAD
                    planned[_N_MAIN] = pe[0] * _RAD
        return kind

    def _check_feedback(
        self, joints: Sequence[float], ext: Sequence[float], seq: int, *, fresh: bool
    ) -> bool:
        """Convert a datagram's joints [deg] into :attr:`_q_new` [rad] and check them: finite,
        within the limits + :data:`FEEDBACK_LIMIT_MARGIN_RAD`, and (unless ``fresh``, a
        session start) no jump beyond what each joint can move in the cycles elapsed since the
        held feedback. Counts the reason of a rejection; False if rejected. Allocation-free."""
        q_new = self._q_new
        for i in range(_N_MAIN):
            q_new[i] = joints[i] * _RAD
        q_new[_N_MAIN] = ext[0] * _RAD
        counters = self.counters
        lower = self._fb_lower
        upper = self._fb_upper
        for i in range(N_ARM_JOINTS):
            v = float(q_new[i])
            if not math.isfinite(v):
                counters.feedback_nonfinite += 1
                return False
            if v < lower[i] or v > upper[i]:
                counters.feedback_out_of_range += 1
                return False
        if fresh or not self.has_feedback:
            return True
        cycles = (seq - self._fb_seq) & _MASK32
        q = self.q_fb_rad
        step = self._fb_step
        for i in range(N_ARM_JOINTS):
            if abs(float(q_new[i]) - float(q[i])) > step[i] * cycles + FEEDBACK_JUMP_SLACK_RAD:
                counters.feedback_implausible += 1
                return False
        return True

    def _classify(self, seq: int) -> RxKind:
        """What ``seq`` is relative to the session's sequence (no state changes; see
        :meth:`_commit_seq`). Tracking uses a received-window bitmap (bit k: ``last_seq - k``
        arrived), so a reordered datagram first counted as lost is un-counted when it shows
        up."""
        if not self._have_seq:
            return RxKind.NEW_SESSION
        diff = (seq - self.last_seq) & _MASK32
        if diff == 0:
            return RxKind.DUPLICATE
        if seq == 0 and self.last_seq != _MASK32:
            return RxKind.NEW_SESSION  # the controller numbers every session from 0
        if diff < _HALF32:
            return RxKind.DATA
        back = (self.last_seq - seq) & _MASK32
        if back > REORDER_WINDOW:
            return RxKind.NEW_SESSION  # restarted, and its first messages were lost
        if (self._window >> back) & 1:
            return RxKind.DUPLICATE  # a late copy of one already received
        return RxKind.LATE

    def _commit_seq(self, kind: RxKind, seq: int) -> None:
        """Record ``seq`` (classified as ``kind`` by :meth:`_classify`) as received."""
        if kind is RxKind.NEW_SESSION:
            self._window = 1
        elif kind is RxKind.DATA:
            diff = (seq - self.last_seq) & _MASK32
            self.counters.lost_packets += diff - 1
            self._window = ((self._window << diff) | 1) & _WINDOW_MASK if diff < 64 else 1
        elif kind is RxKind.LATE:
            self._window |= 1 << ((self.last_seq - seq) & _MASK32)
            self.counters.lost_packets -= 1  # it was counted as a gap: not lost, only late
            return
        else:
            return
        self.last_seq = seq
        self._have_seq = True

    def _read_states(self, rx: egm_pb2.EgmRobot) -> None:
        if rx.HasField("motorState"):
            self.motors = MotorState(rx.motorState.state)
        if rx.HasField("rapidExecState"):
            self.rapid = RapidState(rx.rapidExecState.state)
        if rx.HasField("mciState"):
            self.mci = MciState(rx.mciState.state)
        self.convergence_met = rx.mciConvergenceMet
        self.utilization = rx.utilizationRate

    # ------------------------------------------------------------------ reply
    def send_reference(
        self, q_ref_rad: np.ndarray, qd_ref_rad_s: np.ndarray | None, t_ns: int
    ) -> bool:
        """Reply to the robot with the references [rad] (and speed [rad/s]); False on failure.

        Records the latency from ``t_ns`` (wake-up for the robot message) to the send.
        """
        sock = self._sock
        addr = self.robot_addr
        if sock is None or addr is None:
            self.counters.missed_replies += 1
            return False
        tx = self._tx
        tx.header.seqno = self._tx_seq
        self._tx_seq = (self._tx_seq + 1) & _MASK32
        tx.header.tm = ((t_ns - self._epoch_ns) // 1_000_000) & _MASK32
        pj = self._pj
        for i in range(_N_MAIN):
            pj[i] = q_ref_rad[i] * _DEG
        self._pe[0] = q_ref_rad[_N_MAIN] * _DEG
        if self._send_speed and qd_ref_rad_s is not None:
            sj = self._sj
            for i in range(_N_MAIN):
                sj[i] = qd_ref_rad_s[i] * _DEG
            self._se[0] = qd_ref_rad_s[_N_MAIN] * _DEG
        data = tx.SerializeToString()
        try:
            sock.sendto(data, addr)
        except OSError:
            self.counters.send_errors += 1
            self.counters.missed_replies += 1
            return False
        self.counters.replies += 1
        self.latency.push(time.perf_counter_ns() - t_ns)
        return True


class EgmBackend(ArmBackend):
    """Both YuMi arms over EGM (sensor side), one :class:`EgmArmChannel` per arm, and the
    servo core (:attr:`core`, Ruckig per arm) stepped inside :meth:`serve_once`.

    Loop (servo thread, hardware-clocked)::

        with EgmBackend(cfg) as egm:
            while running:
                status = egm.serve_once(timeout_s=0.1)   # blocks on the robot, replies
                egm.read()                               # state for the controller
                if new_target: egm.write(q_target_rad)   # (n_arms, 7) [rad]

    Before :meth:`activate` (and after :meth:`deactivate`) messages are tracked but not
    answered. Every reference sent has passed the core's guard. Rejected feedback,
    refused restarts and the feedback-fault latch are described in the module docstring.
    """

    def __init__(self, cfg: EgmConfig | None = None) -> None:
        cfg = EgmConfig() if cfg is None else cfg
        cfg.validate()
        self._channels: list[EgmArmChannel] = []  # before the base asks for their counters
        super().__init__(
            cfg.arms,
            clock=ClockSource(ClockKind.HARDWARE_CLOCKED, cfg.cycle_s, wait=self.serve_once),
            smoother=cfg.smoother,
            target_timeout_s=cfg.target_timeout_s,
            event_capacity=cfg.event_capacity,
            now_ns=time.perf_counter_ns,
        )
        self.cfg = cfg
        n = len(self.arms)
        self._fd_index: dict[int, int] = {}
        self._epoll: select.epoll | None = None
        self._needs_reseed = np.ones(n, dtype=bool)
        self._comm_lost = np.zeros(n, dtype=bool)
        self._fault = np.zeros(n, dtype=bool)
        # Latched by a run of rejected feedback; cleared by a new session or activate().
        self._feedback_fault = np.zeros(n, dtype=bool)
        self._zero_qd = np.zeros(N_ARM_JOINTS)  # the speed reference of a held reference
        self._prev_mci = [MciState.UNDEFINED] * n
        self._comm_timeout_ns = round(cfg.comm_timeout_s * 1e9)

    def _core_counters(self) -> list[CoreCounters] | None:
        # The core counts into the channels' counters: one set of figures per arm.
        return [ch.counters for ch in self._channels] if self._channels else None

    # ------------------------------------------------------------------ accessors (after configure)
    def channel(self, arm: str) -> EgmArmChannel:
        return self._channels[self.state.index(arm)]

    def counters(self, arm: str) -> EgmArmCounters:
        return self.channel(arm).counters

    def feedback_fault(self, arm: str) -> bool:
        """Whether ``arm`` is latched in a feedback fault (a run of rejected feedback): its
        status is ``ERROR`` until a new session or :meth:`activate`."""
        return bool(self._feedback_fault[self.state.index(arm)])

    def reply_latency_ns(self) -> np.ndarray:
        """Reply latencies of all arms [ns] (robot message woke the loop → reply sent)."""
        rings = [ch.latency.samples_ns() for ch in self._channels]
        return np.concatenate(rings) if rings else np.zeros(0, dtype=np.int64)

    # ------------------------------------------------------------------ lifecycle
    def _on_configure(self) -> Status:
        cfg = self.cfg
        channels = [
            EgmArmChannel(
                arm,
                bind_host=cfg.bind_host,
                port=cfg.port(arm),
                cycle_s=cfg.cycle_s,
                robot_host=cfg.robot_host,
                mech_unit=cfg.mech_unit(arm),
                latency_capacity=cfg.latency_capacity,
                send_speed_ref=cfg.send_speed_ref,
                comm_timeout_s=cfg.comm_timeout_s,
            )
            for arm in self.arms
        ]
        try:
            for ch in channels:
                ch.open()
        except OSError as exc:
            log.error("EGM: cannot bind %s:%s: %s", cfg.bind_host, ch.port, exc.strerror)
            for c in channels:
                c.close()
            return Status.ERROR
        self._channels = channels
        self._epoll = select.epoll()
        self._fd_index = {}
        for i, ch in enumerate(self._channels):
            self._epoll.register(ch.fileno(), select.EPOLLIN)
            self._fd_index[ch.fileno()] = i
        self._needs_reseed[:] = True
        self._feedback_fault[:] = False
        return Status.OK

    def _on_activate(self) -> Status:
        """Hold each arm where the robot is. Clears a feedback fault: re-activating is the
        operator's decision to command the arm again from its last accepted feedback."""
        self._feedback_fault[:] = False
        for i, ch in enumerate(self._channels):
            if ch.has_feedback:
                self._reseed(i)
            else:
                self._needs_reseed[i] = True
        return Status.OK

    def _on_deactivate(self) -> Status:
        """Brake both arms to rest through Ruckig while still answering the robot."""
        self.stop()
        deadline = time.perf_counter_ns() + round(self.cfg.stop_timeout_s * 1e9)
        core = self.core
        while True:
            moving = [
                i for i in range(len(self._channels)) if self._engaged(i) and not core.at_rest(i)
            ]
            if not moving:
                return Status.OK
            remaining = deadline - time.perf_counter_ns()
            if remaining <= 0:
                log.warning(
                    "EGM: arms %s not at rest after %.1f s", moving, self.cfg.stop_timeout_s
                )
                return Status.ERROR
            self.serve_once(min(0.05, remaining * 1e-9))

    def _on_cleanup(self) -> Status:
        if self._epoll is not None:
            self._epoll.close()
            self._epoll = None
        for ch in self._channels:
            ch.close()
        self._fd_index = {}
        return Status.OK

    # ------------------------------------------------------------------ loop
    def serve_once(self, timeout_s: float) -> Status:
        """Block up to ``timeout_s`` [s] for robot messages; answer each one (stepping Ruckig
        once per new message when active); return the combined status of the arms.

        ``TIMEOUT`` means nothing arrived (and nothing is wrong yet). Runs in the servo thread
        at the robot's rate (250 Hz per arm); handles at most one datagram per arm per call.
        """
        if self._epoll is None:
            return Status.ERROR
        self._fault[:] = False
        ready = self._epoll.poll(timeout_s)
        t_wake = time.perf_counter_ns()
        received = False
        for fd, _mask in ready:
            i = self._fd_index[fd]
            ch = self._channels[i]
            kind = ch.receive(t_wake)
            if kind is RxKind.NONE or kind is RxKind.FOREIGN:
                continue
            if kind is RxKind.REFUSED:
                if ch.refuse_run == 1:  # one event per run: a flood must not fill the ring
                    self.events.push(t_wake, i, BackendEvent.RESTART_REFUSED)
                continue
            if kind is RxKind.REJECTED or kind is RxKind.REJECTED_START:
                self._on_rejected(i, kind, t_wake)
                received = kind is RxKind.REJECTED or received
                continue
            if kind is RxKind.MALFORMED or kind is RxKind.IO_ERROR:
                self._fault[i] = True
                event = (
                    BackendEvent.MALFORMED if kind is RxKind.MALFORMED else BackendEvent.IO_ERROR
                )
                self.events.push(t_wake, i, event)
                continue
            received = True
            self._on_robot_message(i, kind, t_wake)
        return self._status(time.perf_counter_ns(), received)

    def _on_robot_message(self, i: int, kind: RxKind, t_ns: int) -> None:
        ch = self._channels[i]
        if self._comm_lost[i]:
            self._comm_lost[i] = False
            self.events.push(t_ns, i, BackendEvent.COMM_RESTORED)
        mci = ch.mci
        prev = self._prev_mci[i]
        if mci is not prev:
            if mci is MciState.STOPPED:
                self.events.push(t_ns, i, BackendEvent.SESSION_END)
            elif mci is MciState.ERROR:
                self.events.push(t_ns, i, BackendEvent.ROBOT_ERROR)
            self._prev_mci[i] = mci
        if kind is RxKind.NEW_SESSION:
            self.events.push(t_ns, i, BackendEvent.SESSION_START)
            self._needs_reseed[i] = True
            self._feedback_fault[i] = False  # the robot restarted EGM: seeded afresh
        running = ch.in_session
        if self._lifecycle is not Lifecycle.ACTIVE:
            self._needs_reseed[i] = True  # track only; seed at activation
            return
        core = self.core
        moving = running and not self._feedback_fault[i]
        if not running:
            # Hold at the robot's position so a restart never sees a stale reference.
            core.hold(i, ch.q_fb_rad)
            self._needs_reseed[i] = True
        elif moving:
            if self._needs_reseed[i]:
                self._reseed(i)
            # The servo core's cycle for this arm, clocked by this message; the reply below
            # carries the setpoint it produced.
            stepped = kind is RxKind.DATA or kind is RxKind.NEW_SESSION
            if stepped and self._step_arm(i, t_ns):
                self._fault[i] = True
        # (A feedback fault holds the last reference: the feedback cannot be trusted.)
        qd = core.smoothers[i].qd_rad_s if moving else self._zero_qd
        if not ch.send_reference(core.q_ref_rad[i], qd, t_ns):
            self._fault[i] = True
            self.events.push(t_ns, i, BackendEvent.IO_ERROR)

    def _on_rejected(self, i: int, kind: RxKind, t_ns: int) -> None:
        """Arm ``i``'s newest datagram carried feedback that failed the checks (module
        docstring): count the run, latch a fault at :data:`FEEDBACK_FAULT_RUN`, and answer an
        in-session one with the last guarded reference at zero speed, without a Ruckig step."""
        ch = self._channels[i]
        run = ch.reject_run
        if run == 1:
            self.events.push(t_ns, i, BackendEvent.FEEDBACK_REJECTED)
        if run == FEEDBACK_FAULT_RUN and not self._feedback_fault[i]:
            self._feedback_fault[i] = True
            ch.counters.feedback_faults += 1
            self.events.push(t_ns, i, BackendEvent.FEEDBACK_FAULT)
            # The reference is held from now on; the smoother is braked so that whatever
            # steps it later (a re-seed replaces it) starts from a stop, not from a motion.
            self.core.stop(i)
            log.error(
                "EGM %s: %d consecutive messages with feedback that fails the checks; arm "
                "holds in ERROR until the robot restarts EGM or the backend is re-activated",
                ch.label,
                run,
            )
        if kind is not RxKind.REJECTED or self._lifecycle is not Lifecycle.ACTIVE:
            return  # a rejected session start is not answered: no session, no reference
        if not ch.send_reference(self.core.q_ref_rad[i], self._zero_qd, t_ns):
            self._fault[i] = True
            self.events.push(t_ns, i, BackendEvent.IO_ERROR)

    def _reseed(self, i: int) -> None:
        """Seed arm ``i``'s core at the robot's feedback (clipped into the limits), at rest,
        holding there until a target."""
        self.core.seed(i, self._channels[i].q_fb_rad)
        self._needs_reseed[i] = False

    def _status(self, now_ns: int, received: bool) -> Status:
        status = Status.OK
        for i, ch in enumerate(self._channels):
            status = worst(status, self._arm_status(i, ch, now_ns))
        if not received and status is Status.OK:
            return Status.TIMEOUT
        return status

    def _arm_status(self, i: int, ch: EgmArmChannel, now_ns: int) -> Status:
        if self._fault[i] or self._feedback_fault[i]:
            return Status.ERROR
        if ch.in_session:
            if now_ns - ch.last_rx_ns > self._comm_timeout_ns:
                if not self._comm_lost[i]:
                    self._comm_lost[i] = True
                    ch.counters.comm_losses += 1
                    self.events.push(now_ns, i, BackendEvent.COMM_LOSS)
                return Status.COMM_LOSS
            if ch.motors is MotorState.OFF:
                return Status.ERROR
            if ch.rapid is RapidState.STOPPED:
                return Status.DEACTIVATE
            return Status.OK
        if ch.mci is MciState.ERROR:
            return Status.ERROR
        if ch.mci is MciState.STOPPED:
            return Status.DEACTIVATE
        return Status.OK

    def read(self) -> Status:
        """Copy the newest feedback into :attr:`state` (no I/O); status of the arms now."""
        if self._lifecycle is Lifecycle.UNCONFIGURED:
            return Status.ERROR
        st = self.state
        stamp = 0
        for i, ch in enumerate(self._channels):
            st.q_rad[i] = ch.q_fb_rad
            st.qd_rad_s[i] = ch.qd_fb_rad_s
            st.q_ref_rad[i] = self.core.q_ref_rad[i]
            st.valid[i] = (
                ch.has_feedback
                and ch.in_session
                and not self._comm_lost[i]
                and not self._feedback_fault[i]
            )
            stamp = max(stamp, ch.last_rx_ns)
        st.stamp_ns = stamp
        return self._status(time.perf_counter_ns(), True)

    # write() is the base's (into the core), gated per arm by _takes_target:
    def _takes_target(self, index: int) -> bool:
        """An arm without a running EGM session ignores targets: when its session starts it
        holds at the robot's position until the next target (targets written before the
        session would be based on a state the robot may have left). So does an arm latched
        in a feedback fault (it holds until a new session or re-activation); a target now
        would be thrown away by the re-seed anyway."""
        return not (self._needs_reseed[index] or self._feedback_fault[index])

    def _engaged(self, index: int) -> bool:
        # Only an arm in a live session, not latched, is stepped (and so can come to rest).
        if not self._channels:
            return False  # not configured: nothing is commanded
        ch = self._channels[index]
        return ch.in_session and not self._comm_lost[index] and not self._feedback_fault[index]

    def arm_status(self, index: int) -> Status:
        """Status of arm ``index`` as the servo publishes it: ``ERROR`` with motors off, the
        robot's EGM in error or a feedback fault latched; ``DEACTIVATE`` when RAPID or EGM
        stopped; ``COMM_LOSS`` without a live session (none yet, or the robot went silent);
        else ``OK``. From the session state the last :meth:`serve_once` left; no I/O."""
        ch = self._channels[index] if self._channels else None
        if ch is None:
            return Status.ERROR
        if ch.motors is MotorState.OFF or ch.mci is MciState.ERROR:
            return Status.ERROR
        if self._feedback_fault[index]:
            return Status.ERROR  # a run of feedback the backend rejected: the arm holds
        if ch.rapid is RapidState.STOPPED or ch.mci is MciState.STOPPED:
            return Status.DEACTIVATE
        if not self.state.valid[index]:
            return Status.COMM_LOSS  # no session yet, or the robot went silent
        return Status.OK

    def latency_ring(self, arm: str) -> LatencyRing | None:
        """Reply latencies of ``arm`` [ns] (robot message woke the loop → reply sent)."""
        return self.channel(arm).latency

    def counters_dict(self) -> dict[str, dict[str, int]]:
        """All counters by arm (telemetry; allocates)."""
        return {arm: self._channels[i].counters.as_dict() for i, arm in enumerate(self.arms)}
