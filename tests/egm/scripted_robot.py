"""A scripted EGM robot for the backend tests: one arm's controller side, by hand.

Tests send ``EgmRobot`` datagrams built with ``abb_robot_client``'s protobuf definitions from a
real UDP socket on loopback and parse every reply with the same definitions.
"""

from __future__ import annotations

import socket
import time

import numpy as np
from abb_robot_client._egm_protobuf import egm_pb2

from rtdom.hal.base import Status
from rtdom.hal.egm import EgmBackend

#: Distinct per-joint feedback [deg] in ABB order: joint_7 (70) must travel in externalJoints.
Q_FB_DEG = np.array([10.0, -20.0, 30.0, -40.0, 50.0, -60.0, 70.0])


class Robot:
    """The controller's side of one arm's channel, by hand."""

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, 0))
        self.target = ("127.0.0.1", port)
        self.replies: list[egm_pb2.EgmSensor] = []

    def send(
        self,
        seq: int,
        q_deg: np.ndarray = Q_FB_DEG,
        *,
        mci: int = egm_pb2.EgmMCIState.MCI_RUNNING,
        motors: int = egm_pb2.EgmMotorState.MOTORS_ON,
        rapid: int = egm_pb2.EgmRapidCtrlExecState.RAPID_RUNNING,
    ) -> None:
        msg = egm_pb2.EgmRobot()
        msg.header.seqno = seq
        msg.header.mtype = egm_pb2.EgmHeader.MSGTYPE_DATA
        msg.feedBack.joints.joints.extend([float(v) for v in q_deg[:6]])
        msg.feedBack.externalJoints.joints.append(float(q_deg[6]))
        msg.motorState.state = motors
        msg.mciState.state = mci
        msg.rapidExecState.state = rapid
        self.sock.sendto(msg.SerializeToString(), self.target)

    def recv(self, timeout_s: float = 1.0) -> egm_pb2.EgmSensor | None:
        self.sock.settimeout(timeout_s)
        try:
            data, _ = self.sock.recvfrom(65536)
        except TimeoutError:
            return None
        reply = egm_pb2.EgmSensor()
        reply.ParseFromString(data)  # every reply must parse with the package's definitions
        self.replies.append(reply)
        return reply

    def close(self) -> None:
        self.sock.close()


def exchange(backend: EgmBackend, robot: Robot, seq: int, **kw: object) -> egm_pb2.EgmSensor:
    robot.send(seq, **kw)  # type: ignore[arg-type]
    backend.serve_once(1.0)
    reply = robot.recv()
    assert reply is not None, f"no reply to seq {seq}"
    return reply


def wait_for_comm_loss(backend: EgmBackend, timeout_s: float = 5.0) -> None:
    """Serve (nothing arrives) until the backend reports the communication loss."""
    deadline = time.monotonic() + timeout_s
    while backend.serve_once(0.02) is not Status.COMM_LOSS:
        assert time.monotonic() < deadline, "no COMM_LOSS"


def planned_rad(reply: egm_pb2.EgmSensor) -> np.ndarray:
    joints = list(reply.planned.joints.joints)
    ext = list(reply.planned.externalJoints.joints)
    assert len(joints) == 6 and len(ext) == 1
    return np.radians(np.array(joints + ext))
