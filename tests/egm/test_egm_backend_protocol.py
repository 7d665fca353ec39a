"""EGM backend (sensor side) against a scripted robot socket on loopback.

Each test plays the robot by hand (:mod:`scripted_robot`): it sends ``EgmRobot`` datagrams
built with ``abb_robot_client``'s protobuf definitions, lets the backend serve once, and parses
every reply with the same definitions. Single-threaded, so sequencing is exact.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import numpy as np
import pytest
from abb_robot_client._egm_protobuf import egm_pb2
from scripted_robot import Q_FB_DEG, Robot, exchange, planned_rad, wait_for_comm_loss

from rtdom.hal.base import BackendEvent, ClockKind, Lifecycle, Status
from rtdom.hal.egm import EgmBackend, MciState, MotorState, RapidState
from rtdom.hal.egm_config import EgmConfig
from rtdom.motion.description import YUMI
from rtdom.motion.smoothing import ReferenceGuard, SmootherConfig
from rtdom.schema import ConfigError, build

LEFT = YUMI.arm("left")
DT_S = 0.004
V_MAX = np.asarray(SmootherConfig().max_velocity_rad_s)


@pytest.fixture
def backend() -> Iterator[EgmBackend]:
    cfg = EgmConfig(
        bind_host="127.0.0.1", left_port=0, right_port=0, comm_timeout_s=0.05, target_timeout_s=5.0
    )
    b = EgmBackend(cfg)
    assert b.configure() is Status.OK
    assert b.activate() is Status.OK
    yield b
    if b.lifecycle is Lifecycle.ACTIVE:
        b.deactivate()
    if b.lifecycle is Lifecycle.INACTIVE:
        b.cleanup()


@pytest.fixture
def robot(backend: EgmBackend) -> Iterator[Robot]:
    r = Robot(backend.channel("left").local_port)
    yield r
    r.close()


def test_replies_parse_and_carry_joint_7_in_external_joints(
    backend: EgmBackend, robot: Robot
) -> None:
    reply = exchange(backend, robot, 0)
    assert reply.header.mtype == egm_pb2.EgmHeader.MSGTYPE_CORRECTION
    # Feedback is read with the same mapping: joint_7 from externalJoints[0].
    assert backend.read() is Status.OK
    np.testing.assert_allclose(backend.state.q_rad[0], np.radians(Q_FB_DEG), atol=1e-12)
    # The first reply holds the robot where it is, with joint 7 in externalJoints[0].
    np.testing.assert_allclose(list(reply.planned.joints.joints), Q_FB_DEG[:6], atol=1e-9)
    np.testing.assert_allclose(list(reply.planned.externalJoints.joints), [70.0], atol=1e-9)
    # A distinct step per joint ends up in the right slot.
    offsets = np.array([0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07])
    target = np.vstack([np.radians(Q_FB_DEG) + offsets, np.zeros(7)])
    assert backend.write(target) is Status.OK
    for seq in range(1, 300):
        reply = exchange(backend, robot, seq)
    np.testing.assert_allclose(planned_rad(reply), target[0], atol=1e-9)
    assert list(reply.speedRef.joints.joints) == pytest.approx([0.0] * 6, abs=1e-9)
    seqnos = [r.header.seqno for r in robot.replies]
    assert all(b > a for a, b in zip(seqnos, seqnos[1:], strict=False))
    tms = [r.header.tm for r in robot.replies]
    assert all(b >= a for a, b in zip(tms, tms[1:], strict=False))
    assert all(r.header.mtype == egm_pb2.EgmHeader.MSGTYPE_CORRECTION for r in robot.replies)
    assert backend.counters("left").replies == len(robot.replies) == 300


def test_speed_reference_is_the_ruckig_velocity_in_degrees(
    backend: EgmBackend, robot: Robot
) -> None:
    exchange(backend, robot, 0)
    target = np.vstack([np.radians(Q_FB_DEG) + 0.3, np.zeros(7)])
    backend.write(target)
    for seq in range(1, 40):
        reply = exchange(backend, robot, seq)
    qd = backend.smoother("left").qd_rad_s
    speed = list(reply.speedRef.joints.joints) + list(reply.speedRef.externalJoints.joints)
    np.testing.assert_allclose(speed, np.degrees(qd), rtol=1e-12)
    assert np.all(qd > 0.0)


def test_sequence_gaps_duplicates_late_and_restart(backend: EgmBackend, robot: Robot) -> None:
    c = backend.counters("left")
    for seq in (0, 1, 2, 5, 6):  # 3 and 4 lost
        exchange(backend, robot, seq)
    assert (c.sessions, c.lost_packets) == (1, 2)
    q_before = backend.smoother("left").q_rad.copy()
    exchange(backend, robot, 6)  # duplicate: answered, not stepped
    assert c.duplicates == 1
    exchange(backend, robot, 4)  # late (reordered): answered, not used, and not lost after all
    assert (c.late, c.lost_packets) == (1, 1)
    exchange(backend, robot, 4)  # a late copy of it is a duplicate
    assert (c.late, c.duplicates, c.lost_packets) == (1, 2, 1)
    np.testing.assert_array_equal(backend.smoother("left").q_rad, q_before)
    exchange(backend, robot, 7)
    assert c.lost_packets == 1
    # The controller goes silent (longer than comm_timeout_s), then restarts the session at
    # sequence number 0 somewhere else. (A restart while traffic flows is refused:
    # tests/egm/test_egm_security.py.)
    wait_for_comm_loss(backend)
    moved = Q_FB_DEG + 5.0
    reply = exchange(backend, robot, 0, q_deg=moved)
    assert c.sessions == 2 and c.lost_packets == 1
    # Re-seeded at the new feedback: the reference follows the robot, no jump back.
    np.testing.assert_allclose(planned_rad(reply), np.radians(moved), atol=1e-12)
    # A restart whose first messages were lost (a big jump backwards) is a new session too.
    for seq in range(1, 40):
        exchange(backend, robot, seq, q_deg=moved)
    wait_for_comm_loss(backend)
    exchange(backend, robot, 2, q_deg=moved)
    assert c.sessions == 3
    assert c.replies == c.messages
    kinds = [kind for _, _, kind in backend.events.drain()]
    assert kinds.count(BackendEvent.SESSION_START) == 3


def test_robot_states_are_tracked_and_mapped_to_status(backend: EgmBackend, robot: Robot) -> None:
    ch = backend.channel("left")
    exchange(backend, robot, 0)
    assert (ch.motors, ch.mci, ch.rapid) == (MotorState.ON, MciState.RUNNING, RapidState.RUNNING)
    assert backend.read() is Status.OK
    exchange(backend, robot, 1, motors=egm_pb2.EgmMotorState.MOTORS_OFF)
    assert ch.motors is MotorState.OFF and backend.read() is Status.ERROR
    exchange(backend, robot, 2)
    assert backend.read() is Status.OK
    exchange(backend, robot, 3, mci=egm_pb2.EgmMCIState.MCI_STOPPED)
    assert ch.mci is MciState.STOPPED and not ch.in_session
    assert backend.read() is Status.DEACTIVATE
    time.sleep(0.07)  # silence after the robot ended its session is not a communication loss
    assert backend.read() is Status.DEACTIVATE
    # A robot that keeps streaming with EGM stopped (and moves by RAPID meanwhile, at most
    # a degree per cycle) is answered with its own position, and is not a new session on
    # every message.
    for seq in (4, 5):
        moved = Q_FB_DEG + 0.5 * (seq - 3)
        reply = exchange(backend, robot, seq, q_deg=moved, mci=egm_pb2.EgmMCIState.MCI_STOPPED)
        np.testing.assert_allclose(planned_rad(reply), np.radians(moved), atol=1e-12)
    assert backend.counters("left").sessions == 1
    # EGM restarts on the continuing sequence: a new session, seeded where the robot is.
    reply = exchange(backend, robot, 6, q_deg=Q_FB_DEG + 1.5)
    assert backend.counters("left").sessions == 2 and backend.read() is Status.OK
    np.testing.assert_allclose(planned_rad(reply), np.radians(Q_FB_DEG + 1.5), atol=1e-12)
    here = Q_FB_DEG + 1.5
    exchange(backend, robot, 7, q_deg=here, mci=egm_pb2.EgmMCIState.MCI_STOPPED)  # EGM left
    exchange(backend, robot, 0)  # and started again: a new session (the arm may have moved)
    assert backend.counters("left").sessions == 3
    assert backend.read() is Status.OK
    exchange(backend, robot, 1, mci=egm_pb2.EgmMCIState.MCI_ERROR)
    assert backend.read() is Status.ERROR
    kinds = [kind for _, _, kind in backend.events.drain()]
    assert BackendEvent.SESSION_END in kinds and BackendEvent.ROBOT_ERROR in kinds
    assert backend.counters("left").comm_losses == 0


def test_communication_loss_is_detected_counted_and_restored(
    backend: EgmBackend, robot: Robot
) -> None:
    exchange(backend, robot, 0)
    assert backend.serve_once(0.01) in (Status.TIMEOUT, Status.OK)
    deadline = time.monotonic() + 2.0
    status = Status.OK
    while status is not Status.COMM_LOSS and time.monotonic() < deadline:
        status = backend.serve_once(0.02)
    assert status is Status.COMM_LOSS
    assert backend.read() is Status.COMM_LOSS
    assert not backend.state.valid[0]
    backend.serve_once(0.02)
    assert backend.counters("left").comm_losses == 1  # one event per loss, not per call
    exchange(backend, robot, 1)
    assert backend.read() is Status.OK
    kinds = [kind for _, _, kind in backend.events.drain()]
    assert kinds.count(BackendEvent.COMM_LOSS) == 1
    assert kinds.count(BackendEvent.COMM_RESTORED) == 1


def test_out_of_range_targets_are_clamped_and_never_sent(backend: EgmBackend, robot: Robot) -> None:
    exchange(backend, robot, 0)
    far = np.vstack([LEFT.upper_rad + 3.0, np.zeros(7)])
    assert backend.write(far) is Status.OK  # clamped, not refused
    assert backend.counters("left").targets_clamped == 1
    for seq in range(1, 1200):
        exchange(backend, robot, seq)
    assert backend.write(np.full((2, 7), math.nan)) is Status.ERROR
    for seq in range(1200, 1210):
        exchange(backend, robot, seq)
    sent = np.array([planned_rad(r) for r in robot.replies])
    assert np.all(np.isfinite(sent))
    assert np.all(sent >= LEFT.lower_rad - 1e-9) and np.all(sent <= LEFT.upper_rad + 1e-9)
    steps = np.abs(np.diff(sent, axis=0))
    assert np.all(steps <= V_MAX * DT_S * (1 + 1e-6) + 1e-9)
    margin = SmootherConfig().limit_margin_rad
    np.testing.assert_allclose(sent[-1], LEFT.upper_rad - margin, atol=1e-6)
    assert backend.counters("left").targets_refused >= 1
    assert backend.counters("left").guard_clamps == 0  # Ruckig kept the limits by itself


def test_misshaped_targets_are_refused(backend: EgmBackend, robot: Robot) -> None:
    exchange(backend, robot, 0)
    assert backend.write(np.zeros(7)) is Status.ERROR
    assert backend.write(np.zeros((2, 6))) is Status.ERROR


def test_reference_guard_clamps_jumps_and_limits() -> None:
    guard = ReferenceGuard(np.array([-1.0, -1.0]), np.array([1.0, 1.0]), np.array([0.01, 0.01]))
    last = np.array([0.0, 0.995])
    assert guard.apply(np.array([0.5, 2.0]), last)  # a jump and a limit violation
    np.testing.assert_allclose(last, [0.01, 1.0])
    assert not guard.apply(np.array([0.015, 1.0]), last)
    np.testing.assert_allclose(last, [0.015, 1.0])
    assert guard.apply(np.array([math.nan, 0.0]), last)  # non-finite: hold
    np.testing.assert_allclose(last, [0.015, 1.0])


def test_no_replies_before_activation() -> None:
    cfg = EgmConfig(bind_host="127.0.0.1", left_port=0, right_port=0, comm_timeout_s=1.0)
    b = EgmBackend(cfg)
    try:
        assert b.configure() is Status.OK
        r = Robot(b.channel("left").local_port)
        try:
            r.send(0)
            b.serve_once(1.0)
            assert r.recv(0.05) is None  # configured, inactive: tracks, does not command
            assert b.read() is Status.OK and b.state.valid[0]
            assert b.activate() is Status.OK
            r.send(1)
            b.serve_once(1.0)
            reply = r.recv()
            assert reply is not None
            np.testing.assert_allclose(planned_rad(reply), np.radians(Q_FB_DEG), atol=1e-12)
        finally:
            r.close()
    finally:
        b.deactivate()
        b.cleanup()


def test_watchdog_stops_the_arm_when_targets_go_stale() -> None:
    cfg = EgmConfig(
        bind_host="127.0.0.1", left_port=0, right_port=0, comm_timeout_s=0.2, target_timeout_s=0.05
    )
    b = EgmBackend(cfg)
    assert b.configure() is Status.OK and b.activate() is Status.OK
    r = Robot(b.channel("left").local_port)
    try:
        exchange(b, r, 0)
        target = np.vstack([np.radians(Q_FB_DEG) + 1.0, np.zeros(7)])
        b.write(target)
        for seq in range(1, 20):
            exchange(b, r, seq)
        assert np.all(b.smoother("left").qd_rad_s > 0.0)
        time.sleep(0.06)  # the controller goes quiet
        seq = 20
        for seq in range(20, 400):
            exchange(b, r, seq)
            if b.smoother("left").at_rest:
                break
        assert b.counters("left").stale_stops == 1
        assert b.smoother("left").at_rest
        assert np.all(planned_rad(r.replies[-1]) < target[0] - 0.5)  # stopped short
        kinds = [kind for _, _, kind in b.events.drain()]
        assert kinds.count(BackendEvent.TARGET_STALE) == 1
        for s in range(seq + 1, seq + 40):
            b.write(target)  # fresh targets resume (every cycle: the test must not race
            exchange(b, r, s)  # target_timeout_s on a slow machine)
        assert not b.smoother("left").stopping and np.all(b.smoother("left").qd_rad_s > 0.0)
    finally:
        r.close()
        b.deactivate()
        b.cleanup()


def test_malformed_and_foreign_datagrams_are_counted_not_answered(
    backend: EgmBackend, robot: Robot
) -> None:
    robot.sock.sendto(b"\xff\xfe not protobuf", robot.target)
    assert backend.serve_once(1.0) is Status.ERROR
    assert robot.recv(0.05) is None
    msg = egm_pb2.EgmRobot()
    msg.feedBack.joints.joints.extend([0.0] * 6)  # no externalJoints: not a 7-axis arm
    robot.sock.sendto(msg.SerializeToString(), robot.target)
    assert backend.serve_once(1.0) is Status.ERROR
    assert backend.counters("left").malformed == 2
    # Only the configured robot host is answered.
    cfg = EgmConfig(bind_host="127.0.0.1", left_port=0, right_port=0, robot_host="127.0.0.2")
    b = EgmBackend(cfg)
    assert b.configure() is Status.OK and b.activate() is Status.OK
    r = Robot(b.channel("left").local_port)
    try:
        r.send(0)
        b.serve_once(1.0)
        assert r.recv(0.05) is None
        assert b.counters("left").foreign == 1
    finally:
        r.close()
        b.deactivate()
        b.cleanup()


def test_config_is_validated() -> None:
    with pytest.raises(ConfigError, match="right_port"):
        build(EgmConfig, {"left_port": 7000, "right_port": 7000})
    with pytest.raises(ConfigError, match="bind_host"):
        build(EgmConfig, {"bind_host": "localhost"})
    with pytest.raises(ConfigError, match="arms"):
        build(EgmConfig, {"arms": ["left", "middle"]})
    with pytest.raises(ConfigError, match="comm_timeout_s"):
        build(EgmConfig, {"comm_timeout_s": 0.005})
    cfg = build(EgmConfig, {"arms": ["right"], "smoother": {"limit_margin_rad": 0.05}})
    assert cfg.arms == ("right",) and cfg.smoother.limit_margin_rad == 0.05
    assert (EgmConfig().left_port, EgmConfig().right_port) == (6511, 6512)
    assert (EgmConfig().left_mech_unit, EgmConfig().right_mech_unit) == ("rob_l", "rob_r")
    with pytest.raises(ValueError, match="right_port"):
        EgmBackend(EgmConfig(left_port=7000, right_port=7000))


def test_the_backend_is_clocked_by_the_robot_and_the_core_steps_per_message(
    backend: EgmBackend, robot: Robot
) -> None:
    clock = backend.clock
    assert clock.kind is ClockKind.HARDWARE_CLOCKED and clock.period_s == DT_S
    assert clock.wait is not None
    assert clock.wait(0.01) is Status.TIMEOUT  # nothing from the robot yet
    robot.send(0)
    assert clock.wait(1.0) is Status.OK  # the clock's read serves the message
    assert robot.recv() is not None
    target = np.vstack([np.radians(Q_FB_DEG) + 0.2, np.zeros(7)])
    assert backend.write(target) is Status.OK
    steps = backend.counters("left").steps
    for seq in range(1, 6):
        reply = exchange(backend, robot, seq)
        # The reply carries the setpoint the core computed for this very message.
        np.testing.assert_allclose(planned_rad(reply), backend.core.q_ref_rad[0], atol=1e-12)
    assert backend.counters("left").steps == steps + 5  # one core step per robot message
    assert backend.cycle() is Status.OK  # the servo's cycle() steps nothing more
    assert backend.counters("left").steps == steps + 5
    backend.read()  # as the servo does before it publishes the statuses
    assert backend.arm_status(0) is Status.OK and backend.arm_status(1) is Status.COMM_LOSS
