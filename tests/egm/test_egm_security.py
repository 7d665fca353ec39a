"""EGM session security: who may talk to the servo, and what feedback reaches the joint state.

Real UDP sockets on loopback; the robot and the strangers are scripted (:mod:`scripted_robot`)
with ``abb_robot_client``'s protobuf definitions. Single-threaded and in lockstep: each
datagram is sent, then served once, so the order is exact. ``comm_timeout_s`` is long
(``COMM_TIMEOUT_S``) so that a loaded machine never turns a pause between two statements into
a communication loss; the tests that need one wait for it.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from abb_robot_client._egm_protobuf import egm_pb2
from scripted_robot import Q_FB_DEG, Robot, exchange, planned_rad, wait_for_comm_loss

from rtdom.config import load, loads
from rtdom.hal.base import BackendEvent, Lifecycle, Status
from rtdom.hal.egm import (
    FEEDBACK_FAULT_RUN,
    FEEDBACK_JUMP_MARGIN,
    FEEDBACK_LIMIT_MARGIN_RAD,
    EgmBackend,
)
from rtdom.hal.egm_config import EgmConfig
from rtdom.motion.description import YUMI
from rtdom.schema import ConfigError, build

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"
COMM_TIMEOUT_S = 1.0  # s: long against any scheduling pause between two lockstep exchanges
LEFT = YUMI.arm("left")
STOPPED = egm_pb2.EgmMCIState.MCI_STOPPED

FEEDBACK_COUNTERS = ("feedback_nonfinite", "feedback_out_of_range", "feedback_implausible")


def make_backend(**kw: object) -> EgmBackend:
    cfg = EgmConfig(
        bind_host="127.0.0.1",
        left_port=0,
        right_port=0,
        comm_timeout_s=COMM_TIMEOUT_S,
        target_timeout_s=5.0,
        **kw,  # type: ignore[arg-type]
    )
    backend = EgmBackend(cfg)
    assert backend.configure() is Status.OK and backend.activate() is Status.OK
    return backend


def shutdown(backend: EgmBackend) -> None:
    if backend.lifecycle is Lifecycle.ACTIVE:
        backend.deactivate()
    if backend.lifecycle is Lifecycle.INACTIVE:
        backend.cleanup()


@pytest.fixture
def backend() -> Iterator[EgmBackend]:
    b = make_backend()
    yield b
    shutdown(b)


@pytest.fixture
def robot(backend: EgmBackend) -> Iterator[Robot]:
    r = Robot(backend.channel("left").local_port)
    yield r
    r.close()


@pytest.fixture
def stranger(backend: EgmBackend) -> Iterator[Robot]:
    """Another socket on the robot's host (loopback), aimed at the left arm's port."""
    r = Robot(backend.channel("left").local_port)
    yield r
    r.close()


def start_moving(backend: EgmBackend, robot: Robot, q_deg: np.ndarray = Q_FB_DEG) -> int:
    """Start a session at ``q_deg`` and servo toward a target 0.3 rad away, so that the
    smoother is moving (a Ruckig step would show). Returns the next sequence number."""
    exchange(backend, robot, 0, q_deg=q_deg)
    target = np.vstack([np.radians(q_deg) + 0.3, np.zeros(7)])
    assert backend.write(target) is Status.OK
    for seq in range(1, 20):
        exchange(backend, robot, seq, q_deg=q_deg)
    assert np.all(backend.smoother("left").qd_rad_s > 0.0)
    return 20


def speed_deg_s(reply: egm_pb2.EgmSensor) -> np.ndarray:
    return np.array(list(reply.speedRef.joints.joints) + list(reply.speedRef.externalJoints.joints))


def event_kinds(backend: EgmBackend) -> list[BackendEvent]:
    return [kind for _, arm, kind in backend.events.drain() if arm == "left"]


def _with(index: int, value: float) -> np.ndarray:
    q = Q_FB_DEG.copy()
    q[index] = value
    return q


#: (bad feedback [deg], the counter that must count it), from the bound robot, mid-session.
BAD_FEEDBACK = {
    "nan_joint_1": (_with(0, math.nan), "feedback_nonfinite"),
    "inf_joint_4": (_with(3, math.inf), "feedback_nonfinite"),
    "minus_inf_joint_7_in_external_joints": (_with(6, -math.inf), "feedback_nonfinite"),
    "1e9_deg_joint_1": (_with(0, 1e9), "feedback_out_of_range"),
    # joint_2's upper limit is 43.5 deg: 3 deg beyond it (more than the 2 deg margin).
    "beyond_limit_joint_2": (
        _with(1, math.degrees(LEFT.upper_rad[1] + FEEDBACK_LIMIT_MARGIN_RAD) + 1.0),
        "feedback_out_of_range",
    ),
    # 5 deg in one 4 ms cycle: 1250 deg/s, beyond joint_1's 180 deg/s, inside its limits.
    "jump_joint_1": (_with(0, Q_FB_DEG[0] + 5.0), "feedback_implausible"),
    "jump_joint_7": (_with(6, Q_FB_DEG[6] - 3.0), "feedback_implausible"),
}


@pytest.mark.parametrize("case", list(BAD_FEEDBACK), ids=list(BAD_FEEDBACK))
def test_bad_feedback_from_the_robot_is_rejected_at_the_wire(
    backend: EgmBackend, robot: Robot, case: str
) -> None:
    bad_deg, counter = BAD_FEEDBACK[case]
    seq = start_moving(backend, robot)
    ch = backend.channel("left")
    c = backend.counters("left")
    assert backend.read() is Status.OK
    q_fb, qd_fb = ch.q_fb_rad.copy(), ch.qd_fb_rad_s.copy()
    state_q, state_qd = backend.state.q_rad.copy(), backend.state.qd_rad_s.copy()
    sm_q = backend.smoother("left").q_rad.copy()
    steps = c.steps
    held = planned_rad(robot.replies[-1])
    event_kinds(backend)

    reply = exchange(backend, robot, seq, q_deg=bad_deg)

    # Nothing of it reaches the feedback or the backend state.
    np.testing.assert_array_equal(ch.q_fb_rad, q_fb)
    np.testing.assert_array_equal(ch.qd_fb_rad_s, qd_fb)
    assert backend.read() is Status.OK  # one odd datagram is survived
    np.testing.assert_array_equal(backend.state.q_rad, state_q)
    np.testing.assert_array_equal(backend.state.qd_rad_s, state_qd)
    assert np.all(np.isfinite(backend.state.q_rad)) and np.all(np.isfinite(backend.state.qd_rad_s))
    # No Ruckig step: the answer is the last guarded reference, held at zero speed.
    assert c.steps == steps
    np.testing.assert_array_equal(backend.smoother("left").q_rad, sm_q)
    np.testing.assert_array_equal(planned_rad(reply), held)
    np.testing.assert_array_equal(speed_deg_s(reply), np.zeros(7))
    # Counted under its reason, and reported once.
    assert getattr(c, counter) == 1
    assert sum(getattr(c, name) for name in FEEDBACK_COUNTERS) == 1
    assert event_kinds(backend) == [BackendEvent.FEEDBACK_REJECTED]
    # The next good message is stepped again; the rejected one was received, not lost.
    exchange(backend, robot, seq + 1)
    assert c.steps == steps + 1 and c.lost_packets == 0
    assert backend.read() is Status.OK


def test_the_jump_bound_grows_with_the_elapsed_cycles(backend: EgmBackend, robot: Robot) -> None:
    # joint_1 (180 deg/s): 1.0 deg is plausible in one cycle (limit x 4 ms x margin = 1.08);
    # 3 deg are not in one cycle but are after 3 cycles (lost packets in between).
    assert math.degrees(LEFT.velocity_rad_s[0]) * 0.004 * FEEDBACK_JUMP_MARGIN > 1.0
    c = backend.counters("left")
    ch = backend.channel("left")
    exchange(backend, robot, 0)
    exchange(backend, robot, 1, q_deg=_with(0, Q_FB_DEG[0] + 1.0))
    np.testing.assert_allclose(ch.q_fb_rad[0], math.radians(11.0))  # taken
    exchange(backend, robot, 2, q_deg=_with(0, Q_FB_DEG[0] + 4.0))
    np.testing.assert_allclose(ch.q_fb_rad[0], math.radians(11.0))  # not taken
    assert c.feedback_implausible == 1
    exchange(backend, robot, 5, q_deg=_with(0, Q_FB_DEG[0] + 4.0))  # 4 cycles after seq 1
    np.testing.assert_allclose(ch.q_fb_rad[0], math.radians(14.0))  # taken
    assert c.feedback_implausible == 1
    # The velocity is taken over the cycles since the feedback held (seq 1), not since seq 2.
    qd_expected = math.radians(3.0) / (4 * 0.004)
    np.testing.assert_allclose(ch.qd_fb_rad_s[0], qd_expected, rtol=1e-9)


def test_a_run_of_rejected_feedback_latches_the_arm_in_error(
    backend: EgmBackend, robot: Robot
) -> None:
    seq = start_moving(backend, robot)
    c = backend.counters("left")
    event_kinds(backend)
    nan = _with(0, math.nan)
    for k in range(FEEDBACK_FAULT_RUN - 1):
        exchange(backend, robot, seq + k, q_deg=nan)
        assert backend.read() is Status.OK  # not yet: a few odd datagrams are survived
    held = planned_rad(exchange(backend, robot, seq + FEEDBACK_FAULT_RUN - 1, q_deg=nan))
    seq += FEEDBACK_FAULT_RUN
    # The arm is in ERROR (and so is what the servo publishes for it), its state not valid.
    assert backend.read() is Status.ERROR
    assert not backend.state.valid[0]
    assert backend.arm_status(0) is Status.ERROR
    assert backend.feedback_fault("left")
    assert c.feedback_faults == 1 and c.feedback_nonfinite == FEEDBACK_FAULT_RUN
    assert event_kinds(backend) == [BackendEvent.FEEDBACK_REJECTED, BackendEvent.FEEDBACK_FAULT]
    # Good feedback again does not resume: the reference stays held, targets are ignored,
    # nothing is stepped, until the robot restarts EGM.
    steps = c.steps
    assert backend.write(np.vstack([np.radians(Q_FB_DEG) - 0.3, np.zeros(7)])) is Status.OK
    for k in range(10):
        reply = exchange(backend, robot, seq + k)
        np.testing.assert_array_equal(planned_rad(reply), held)
        np.testing.assert_array_equal(speed_deg_s(reply), np.zeros(7))
    seq += 10
    assert c.steps == steps and backend.read() is Status.ERROR
    # The robot ends EGM and starts it again somewhere else: a new session clears the latch.
    exchange(backend, robot, seq, mci=STOPPED)
    moved = Q_FB_DEG + 10.0
    reply = exchange(backend, robot, 0, q_deg=moved)
    np.testing.assert_allclose(planned_rad(reply), np.radians(moved), atol=1e-12)
    assert not backend.feedback_fault("left") and backend.read() is Status.OK
    assert backend.state.valid[0]


def test_a_rejected_session_start_starts_nothing(backend: EgmBackend, robot: Robot) -> None:
    c = backend.counters("left")
    robot.send(0, _with(2, math.nan))
    backend.serve_once(1.0)
    assert robot.recv(0.05) is None  # not answered: no session, no reference
    assert c.sessions == 0 and c.feedback_nonfinite == 1
    assert not backend.channel("left").has_feedback and not backend.state.valid[0]
    robot.send(0, _with(0, 1e9))
    backend.serve_once(1.0)
    assert robot.recv(0.05) is None and c.sessions == 0 and c.feedback_out_of_range == 1
    reply = exchange(backend, robot, 0)
    assert c.sessions == 1
    np.testing.assert_allclose(planned_rad(reply), np.radians(Q_FB_DEG), atol=1e-12)


def test_a_stranger_on_another_port_cannot_restart_the_session_or_move_the_arm(
    backend: EgmBackend, robot: Robot, stranger: Robot
) -> None:
    # The tester's case: the robot holds left joint_1 at 22 deg, the daemon is idle (no
    # targets); a stranger on the same host sends seqno 0 with joint_1 at 54 deg. On main the
    # servo re-seeded there and the arm went 22 -> 54 deg in 175 ms.
    at_22 = _with(0, 22.0)
    wild = _with(0, 54.0)
    exchange(backend, robot, 0, q_deg=at_22)
    c = backend.counters("left")
    for seq in range(1, 45):  # 44 robot cycles: 176 ms, a stranger's restart in each
        stranger.send(0, wild)
        backend.serve_once(1.0)
        reply = exchange(backend, robot, seq, q_deg=at_22)
        np.testing.assert_allclose(planned_rad(reply), np.radians(at_22), atol=1e-12)
    assert stranger.recv(0.05) is None  # never answered
    assert c.foreign == 44 and c.sessions == 1 and c.restarts_refused == 0
    np.testing.assert_allclose(backend.channel("left").q_fb_rad, np.radians(at_22), atol=1e-12)
    assert backend.read() is Status.OK
    # Wild values from the stranger are never parsed into anything either.
    stranger.send(0, _with(0, 1e9))
    backend.serve_once(1.0)
    assert c.foreign == 45 and c.feedback_out_of_range == 0


def test_with_robot_host_set_strangers_on_other_addresses_and_ports_are_foreign() -> None:
    backend = make_backend(robot_host="127.0.0.1")
    port = backend.channel("left").local_port
    robot, other_host, other_port = Robot(port), Robot(port, host="127.0.0.2"), Robot(port)
    try:
        exchange(backend, robot, 0)
        c = backend.counters("left")
        for seq in range(1, 20):
            for s in (other_host, other_port):
                s.send(0, Q_FB_DEG + 20.0)
                backend.serve_once(1.0)
            reply = exchange(backend, robot, seq)
            np.testing.assert_allclose(planned_rad(reply), np.radians(Q_FB_DEG), atol=1e-12)
        assert other_host.recv(0.05) is None and other_port.recv(0.05) is None
        assert c.foreign == 38 and c.sessions == 1
    finally:
        for r in (robot, other_host, other_port):
            r.close()
        shutdown(backend)


def test_seqno_zero_from_the_robot_mid_session_is_refused_after_a_comm_loss_it_restarts(
    backend: EgmBackend, robot: Robot
) -> None:
    c = backend.counters("left")
    for seq in range(6):
        exchange(backend, robot, seq)
    event_kinds(backend)
    moved = Q_FB_DEG + 1.0
    for _ in range(3):  # seqno 0 while the session's traffic flows: not a new session
        robot.send(0, moved)
        backend.serve_once(1.0)
        assert robot.recv(0.05) is None  # dropped, not answered
    assert c.restarts_refused == 3 and c.sessions == 1
    np.testing.assert_allclose(backend.channel("left").q_fb_rad, np.radians(Q_FB_DEG), atol=1e-12)
    assert event_kinds(backend) == [BackendEvent.RESTART_REFUSED]  # once per run
    # The session goes on where it was, without a gap.
    reply = exchange(backend, robot, 6)
    np.testing.assert_allclose(planned_rad(reply), np.radians(Q_FB_DEG), atol=1e-12)
    assert c.lost_packets == 0 and backend.read() is Status.OK
    # After a communication loss the same datagram is a new session, seeded where the robot is.
    wait_for_comm_loss(backend)
    reply = exchange(backend, robot, 0, q_deg=moved)
    assert c.sessions == 2
    np.testing.assert_allclose(planned_rad(reply), np.radians(moved), atol=1e-12)
    assert backend.read() is Status.OK


def test_after_a_session_end_or_comm_loss_the_port_may_change_but_not_the_host(
    backend: EgmBackend, robot: Robot
) -> None:
    port = backend.channel("left").local_port
    c = backend.counters("left")
    for seq in range(3):
        exchange(backend, robot, seq)
    exchange(backend, robot, 3, mci=STOPPED)  # the robot reports the session's end
    # Even now, another host is not the robot (its host was learned from the first datagram).
    other_host = Robot(port, host="127.0.0.2")
    restarted = Robot(port)  # the restarted controller's new socket
    try:
        other_host.send(0, Q_FB_DEG + 20.0)
        backend.serve_once(1.0)
        assert other_host.recv(0.05) is None and c.foreign == 1
        moved = Q_FB_DEG + 2.0
        reply = exchange(backend, restarted, 0, q_deg=moved)
        np.testing.assert_allclose(planned_rad(reply), np.radians(moved), atol=1e-12)
        assert c.sessions == 2 and backend.channel("left").robot_addr == (
            "127.0.0.1",
            restarted.sock.getsockname()[1],
        )
        # The old socket is now a stranger.
        robot.send(4)
        backend.serve_once(1.0)
        assert robot.recv(0.05) is None and c.foreign == 2
        exchange(backend, restarted, 1, q_deg=moved)
        # After a communication loss, a controller restarted again whose first messages were
        # lost (its first datagram has seqno 7) starts a session from its new port.
        wait_for_comm_loss(backend)
        again = Robot(port)
        try:
            reply = exchange(backend, again, 7, q_deg=Q_FB_DEG)
            np.testing.assert_allclose(planned_rad(reply), np.radians(Q_FB_DEG), atol=1e-12)
            assert c.sessions == 3 and backend.read() is Status.OK
        finally:
            again.close()
    finally:
        other_host.close()
        restarted.close()


# ---------------------------------------------------------------------------- config


@pytest.mark.parametrize("bind_host", ["0.0.0.0", "192.168.125.50"])
def test_a_network_bind_without_robot_host_is_refused_with_the_reason(bind_host: str) -> None:
    with pytest.raises(ConfigError) as info:
        build(EgmConfig, {"bind_host": bind_host}, source="robot.toml")
    assert info.value.field == "robot_host"
    text = str(info.value)
    assert "must be set when bind_host is not a loopback address" in text
    assert "set robot_host to the robot controller's IPv4 address" in text
    with pytest.raises(ValueError, match="robot_host: must be set"):
        EgmBackend(EgmConfig(bind_host=bind_host))
    # Naming the controller makes the same bind valid; loopback needs no robot_host.
    build(EgmConfig, {"bind_host": bind_host, "robot_host": "192.168.125.1"})
    build(EgmConfig, {"bind_host": "127.0.0.5"})
    EgmConfig().validate()  # the default binds loopback


@pytest.mark.parametrize("robot_host", ["0.0.0.0", "255.255.255.255", "224.0.0.251"])
def test_robot_host_must_be_one_unicast_address(robot_host: str) -> None:
    with pytest.raises(ConfigError, match="robot_host: must be the robot controller's unicast"):
        build(EgmConfig, {"bind_host": "0.0.0.0", "robot_host": robot_host})


def test_the_yumi_config_names_its_controller_and_loads() -> None:
    cfg = load(CONFIG_DIR / "yumi.toml")
    assert cfg.servo.backend == "egm"
    assert cfg.egm.robot_host == "192.168.125.1"
    text = (CONFIG_DIR / "yumi.toml").read_text(encoding="utf-8")
    assert 'robot_host = "192.168.125.1"' in text
    # The same file without the controller's address is refused, naming the field.
    open_text = text.replace('robot_host = "192.168.125.1"', 'robot_host = ""')
    with pytest.raises(ConfigError) as info:
        loads(open_text, source="yumi.toml")
    assert info.value.field == "egm.robot_host"
    hil = load(CONFIG_DIR / "hil.toml")
    assert hil.egm.robot_host == hil.egm_emulator.robot_host == "127.0.0.1"
