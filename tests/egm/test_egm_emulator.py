"""EGM emulator (robot side), alone and against rtdom's backend, over loopback UDP.

The emulator runs in its own thread at 250 Hz per arm; the backend serves in the test's
thread. Loops are bounded in time and every socket is closed.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator

import numpy as np
import pytest
from abb_robot_client._egm_protobuf import egm_pb2

from rtdom.hal.base import BackendEvent, Lifecycle, Status
from rtdom.hal.egm import EgmBackend, MciState
from rtdom.hal.egm_config import EgmConfig, EgmEmulatorConfig, FaultConfig
from rtdom.hal.egm_emulator import EgmEmulator, KinematicPlant, SessionState, StopReason
from rtdom.motion.description import YUMI
from rtdom.motion.smoothing import SmootherConfig
from rtdom.schema import ConfigError, build

DT_S = 0.004
JOINT_ATOL = 2e-3  # rad: tracking tolerance once settled
REST_QD = 1e-4  # rad/s: "at rest"
V_MAX = np.asarray(SmootherConfig().max_velocity_rad_s)
Q0 = {
    "left": np.array([0.3, -1.0, 0.2, 0.5, 0.1, 0.6, 0.4]),
    "right": np.array([-0.3, -1.0, 0.2, -0.5, 0.1, 0.6, -0.4]),
}


def make_backend(**kw: object) -> EgmBackend:
    cfg = EgmConfig(bind_host="127.0.0.1", left_port=0, right_port=0, **kw)  # type: ignore[arg-type]
    backend = EgmBackend(cfg)
    assert backend.configure() is Status.OK and backend.activate() is Status.OK
    return backend


def shutdown(backend: EgmBackend) -> None:
    if backend.lifecycle is Lifecycle.ACTIVE:
        backend.deactivate()
    if backend.lifecycle is Lifecycle.INACTIVE:
        backend.cleanup()


def emulator_for(
    backend: EgmBackend, plant: KinematicPlant, *, log_capacity: int = 0, **kw: object
) -> EgmEmulator:
    cfg = EgmEmulatorConfig(
        left_port=backend.channel("left").local_port,
        right_port=backend.channel("right").local_port,
        **kw,  # type: ignore[arg-type]
    )
    return EgmEmulator(cfg, plant, log_capacity=log_capacity)


def serve_for(
    backend: EgmBackend, seconds: float, target: np.ndarray | None = None
) -> dict[Status, int]:
    seen: dict[Status, int] = {}
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        status = backend.serve_once(0.02)
        seen[status] = seen.get(status, 0) + 1
        backend.read()
        if target is not None and backend.state.valid.all():
            backend.write(target)
    return seen


def wait_until(predicate: object, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():  # type: ignore[operator]
            return True
        time.sleep(0.005)
    return False


@pytest.fixture
def backend() -> Iterator[EgmBackend]:
    b = make_backend()
    yield b
    shutdown(b)


def plant0() -> KinematicPlant:
    return KinematicPlant({arm: q.copy() for arm, q in Q0.items()}, tau_s=0.01)


def test_backend_moves_the_emulated_arms_and_deactivates_to_rest(backend: EgmBackend) -> None:
    plant = plant0()
    with emulator_for(backend, plant) as emulator:
        serve_for(backend, 0.15)  # no target: hold where the arms are
        for arm in ("left", "right"):
            np.testing.assert_allclose(plant.read_q(arm), Q0[arm], atol=1e-9)
        target = np.vstack([Q0["left"] + 0.3, Q0["right"] - 0.3])
        end = time.monotonic() + 4.0
        while time.monotonic() < end:
            serve_for(backend, 0.05, target)
            if all(
                np.allclose(plant.read_q(a), target[i], atol=JOINT_ATOL)
                for i, a in enumerate(("left", "right"))
            ):
                break
        for i, arm in enumerate(("left", "right")):
            np.testing.assert_allclose(plant.read_q(arm), target[i], atol=JOINT_ATOL)
        # Mid-motion deactivation brakes through Ruckig while still answering the robot.
        serve_for(backend, 0.15, np.vstack([Q0["left"], Q0["right"]]))
        assert np.any(np.abs(backend.smoother("left").qd_rad_s) > 0.1)
        assert backend.deactivate() is Status.OK
        assert all(backend.smoother(a).at_rest for a in ("left", "right"))
        time.sleep(0.15)  # the robot settles onto the last reference
        for arm in ("left", "right"):
            assert np.all(np.abs(plant.read_qd(arm)) < REST_QD)
        assert emulator.state("left") is SessionState.RUNNING
    for arm in ("left", "right"):
        c = backend.counters(arm)
        assert c.guard_clamps == 0 and c.smoother_errors == 0 and c.lost_packets == 0
        assert c.sessions == 1


def _assert_no_jumps(emulator: EgmEmulator, arm: str) -> int:
    """References as the robot received them never step beyond the Ruckig velocity bound
    per sensor cycle (sequence numbers count the cycles, lost ones included)."""
    _t, seq, q = emulator.reference_log(arm)
    assert len(seq) > 100
    dseq = np.diff(seq)
    assert np.all(dseq >= 1)  # in order
    step = np.abs(np.diff(q, axis=0))
    bound = V_MAX * DT_S * (1 + 1e-6) * dseq[:, None] + 1e-9
    assert np.all(step <= bound)
    lims = YUMI.arm(arm)
    assert np.all(q >= lims.lower_rad - 1e-9) and np.all(q <= lims.upper_rad + 1e-9)
    return int(np.sum(dseq > 1))


def test_loss_and_jitter_never_produce_a_jump_beyond_the_ruckig_limits(
    backend: EgmBackend,
) -> None:
    plant = plant0()
    faults = FaultConfig(loss_rate=0.05, jitter_s=0.002, seed=3)
    emulator = emulator_for(backend, plant, log_capacity=4096, faults=faults)
    with emulator:
        far = np.vstack([Q0["left"] + 0.8, Q0["right"] - 0.8])  # cruising at the limits
        serve_for(backend, 0.9, far)
        serve_for(backend, 0.6, np.vstack([Q0["left"], Q0["right"]]))
    time.sleep(0.02)
    backend.serve_once(0.0)
    for arm in ("left", "right"):
        gaps = _assert_no_jumps(emulator, arm)
        robot = emulator.stats(arm)
        c = backend.counters(arm)
        assert robot.dropped_tx > 0 and robot.dropped_rx > 0 and gaps > 0
        # Every robot message lost in between was counted (drops at either end are not gaps).
        assert robot.dropped_tx - 3 <= c.lost_packets <= robot.dropped_tx
        assert robot.dropped_rx - 3 <= robot.sensor_seq_gaps <= robot.dropped_rx
        assert c.guard_clamps == 0 and c.smoother_errors == 0
        assert c.sessions == 1 and robot.sessions == 1
        assert robot.delayed == robot.sent - robot.dropped_tx


def test_duplicated_robot_messages_are_answered_without_stepping_twice(
    backend: EgmBackend,
) -> None:
    plant = plant0()
    emulator = emulator_for(
        backend, plant, log_capacity=4096, faults=FaultConfig(duplicate_rate=0.2, seed=5)
    )
    with emulator:
        serve_for(backend, 0.8, np.vstack([Q0["left"] + 0.5, Q0["right"] - 0.5]))
    time.sleep(0.02)
    for _ in range(4):
        backend.serve_once(0.0)
    for arm in ("left", "right"):
        robot = emulator.stats(arm)
        c = backend.counters(arm)
        assert robot.duplicated > 10
        assert robot.duplicated - 2 <= c.duplicates <= robot.duplicated
        assert c.replies == c.messages  # every datagram answered...
        assert c.steps == c.messages - c.duplicates - c.late  # ...Ruckig stepped once per cycle
        assert c.late == 0
        assert c.lost_packets == 0
        _assert_no_jumps(emulator, arm)


def test_stopping_the_sensor_ends_the_session_by_comm_timeout_at_rest(
    backend: EgmBackend,
) -> None:
    plant = plant0()
    with emulator_for(backend, plant, comm_timeout_s=0.3) as emulator:
        serve_for(backend, 0.3, np.vstack([Q0["left"] + 0.6, Q0["right"] - 0.6]))
        assert np.any(np.abs(plant.read_qd("left")) > 0.1)  # moving when the sensor dies
        # The sensor stops answering (crash): no deactivation, no more replies.
        assert wait_until(lambda: emulator.state("left") is SessionState.STOPPED, 3.0)
        assert wait_until(lambda: emulator.state("right") is SessionState.STOPPED, 1.0)
        for arm in ("left", "right"):
            stats = emulator.stats(arm)
            assert stats.stop_reason is StopReason.COMM_TIMEOUT
            assert np.all(np.abs(plant.read_qd(arm)) < REST_QD)
            np.testing.assert_allclose(plant.read_q(arm), plant.reference(arm), atol=1e-6)
        sent = emulator.stats("left").sent
        time.sleep(0.05)
        assert emulator.stats("left").sent == sent  # silent after the session ended
    # The queued messages end with the robot's own MCI_STOPPED.
    for _ in range(400):
        backend.serve_once(0.0)
    assert backend.channel("left").mci is MciState.STOPPED
    assert backend.read() is Status.DEACTIVATE


class SensorSocket:
    """A raw sensor-side socket: receives EgmRobot, replies by hand."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]

    def recv(self, timeout_s: float = 1.0) -> tuple[egm_pb2.EgmRobot, tuple[str, int]] | None:
        self.sock.settimeout(timeout_s)
        try:
            data, addr = self.sock.recvfrom(65536)
        except TimeoutError:
            return None
        msg = egm_pb2.EgmRobot()
        msg.ParseFromString(data)
        return msg, addr

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def sensor() -> Iterator[SensorSocket]:
    s = SensorSocket()
    yield s
    s.close()


def test_out_of_bounds_reference_stops_with_an_error(sensor: SensorSocket) -> None:
    plant = KinematicPlant({"left": Q0["left"]}, arms=("left",))
    cfg = EgmEmulatorConfig(arms=("left",), left_port=sensor.port)
    with EgmEmulator(cfg, plant) as emulator:
        got = sensor.recv()
        assert got is not None
        msg, addr = got
        reply = egm_pb2.EgmSensor()
        reply.header.mtype = egm_pb2.EgmHeader.MSGTYPE_CORRECTION
        q_deg = np.degrees(Q0["left"])
        q_deg[1] = 60.0  # joint_2's upper limit is 43.5 deg
        reply.planned.joints.joints.extend(q_deg[:6].tolist())
        reply.planned.externalJoints.joints.append(float(q_deg[6]))
        sensor.sock.sendto(reply.SerializeToString(), addr)
        assert wait_until(lambda: emulator.state("left") is SessionState.ERROR, 2.0)
        stats = emulator.stats("left")
        assert stats.stop_reason is StopReason.OUT_OF_BOUNDS and stats.out_of_bounds == 1
        np.testing.assert_allclose(plant.reference("left"), Q0["left"])  # never applied
        last = None
        while (got := sensor.recv(0.1)) is not None:
            last = got[0]
        assert last is not None
        assert last.mciState.state == egm_pb2.EgmMCIState.MCI_ERROR
        assert last.rapidExecState.state == egm_pb2.EgmRapidCtrlExecState.RAPID_STOPPED


def test_a_restarted_session_numbers_from_zero(sensor: SensorSocket) -> None:
    plant = KinematicPlant({"left": Q0["left"]}, arms=("left",))
    cfg = EgmEmulatorConfig(arms=("left",), left_port=sensor.port, comm_timeout_s=0.1)
    with EgmEmulator(cfg, plant) as emulator:
        first: list[egm_pb2.EgmRobot] = []
        while (got := sensor.recv(0.3)) is not None:  # never answered: times out
            first.append(got[0])
        assert emulator.state("left") is SessionState.STOPPED
        seqnos = [m.header.seqno for m in first]
        assert seqnos == list(range(len(seqnos))) and len(seqnos) >= 10
        assert all(m.mciState.state == egm_pb2.EgmMCIState.MCI_RUNNING for m in first[:-1])
        assert first[-1].mciState.state == egm_pb2.EgmMCIState.MCI_STOPPED
        # Feedback and planned travel as 6 joints + joint_7 in externalJoints[0].
        fb = list(first[0].feedBack.joints.joints) + list(first[0].feedBack.externalJoints.joints)
        np.testing.assert_allclose(np.radians(fb), Q0["left"], atol=1e-12)
        assert first[0].header.mtype == egm_pb2.EgmHeader.MSGTYPE_DATA
        emulator.start_session("left")
        got = sensor.recv(1.0)
        assert got is not None
        assert got[0].header.seqno == 0
        assert got[0].mciState.state == egm_pb2.EgmMCIState.MCI_RUNNING
        assert emulator.stats("left").sessions == 2


def test_injected_loss_and_duplicates_follow_the_seeded_pattern(sensor: SensorSocket) -> None:
    plant = KinematicPlant({"left": Q0["left"]}, arms=("left",))
    faults = FaultConfig(loss_rate=0.3, duplicate_rate=0.25, seed=11)
    cfg = EgmEmulatorConfig(
        arms=("left",), left_port=sensor.port, comm_timeout_s=0.15, faults=faults
    )
    with EgmEmulator(cfg, plant) as emulator:
        received: list[int] = []
        while (got := sensor.recv(0.3)) is not None:
            received.append(got[0].header.seqno)
        assert emulator.state("left") is SessionState.STOPPED
    n_sent = emulator.stats("left").sent
    # Replay the left arm's robot→sensor stream: four draws per message.
    rng = np.random.default_rng(np.random.SeedSequence(11).spawn(2)[0])
    expected: list[int] = []
    for seq in range(n_sent):
        u_loss, u_dup, _, _ = rng.random(4)
        if u_loss >= 0.3:
            expected += [seq, seq] if u_dup < 0.25 else [seq]
    assert received == expected
    stats = emulator.stats("left")
    assert stats.dropped_tx == n_sent - len(set(expected))
    assert stats.duplicated == len(expected) - len(set(expected))


def test_a_delay_longer_than_the_cycle_still_delivers_a_reference_every_cycle(
    backend: EgmBackend,
) -> None:
    plant = plant0()
    faults = FaultConfig(delay_s=0.006)  # 1.5 EGM cycles one way
    with emulator_for(backend, plant, faults=faults) as emulator:
        serve_for(backend, 0.4)
    robot = emulator.stats("left")
    assert robot.delayed == robot.sent > 50
    # Each reply lands one cycle late, but every cycle still receives one: EGM (which does
    # not echo sequence numbers) sees a steady, older reference, not missing ones.
    # A few cycles may still go without a reply when the OS delays one of the two threads
    # (seen at 13 of 101 with the machine saturated by other real-time processes); a
    # broken delay path misses every cycle.
    slack = max(3, robot.sent // 5)
    assert robot.missed_replies <= slack
    assert robot.references >= robot.sent - slack
    assert backend.counters("left").lost_packets == 0


def test_backend_follows_an_automatic_session_restart() -> None:
    backend = make_backend(comm_timeout_s=0.05)
    plant = plant0()
    try:
        emulator = emulator_for(backend, plant, comm_timeout_s=0.2, auto_restart_s=0.1)
        with emulator:
            serve_for(backend, 0.2, np.vstack([Q0["left"] + 0.2, Q0["right"] - 0.2]))
            time.sleep(0.45)  # the sensor stalls: the robot stops, then restarts
            assert emulator.stats("left").sessions == 2
            seen = serve_for(backend, 0.4, np.vstack([Q0["left"] + 0.2, Q0["right"] - 0.2]))
            assert emulator.state("left") is SessionState.RUNNING
        assert seen.get(Status.OK, 0) > 0
        for arm in ("left", "right"):
            c = backend.counters(arm)
            assert c.sessions == 2 and c.guard_clamps == 0
        kinds = [kind for _, arm, kind in backend.events.drain() if arm == "left"]
        assert kinds.count(BackendEvent.SESSION_START) == 2
        assert BackendEvent.SESSION_END in kinds
    finally:
        shutdown(backend)


def test_emulator_config_is_validated() -> None:
    with pytest.raises(ConfigError, match="faults.loss_rate"):
        build(EgmEmulatorConfig, {"faults": {"loss_rate": 1.5}})
    with pytest.raises(ConfigError, match="sensor_host"):
        build(EgmEmulatorConfig, {"sensor_host": "robot.local"})
    cfg = build(EgmEmulatorConfig, {"comm_timeout_s": 0.8, "faults": {"jitter_s": 0.002}})
    assert cfg.comm_timeout_s == 0.8 and cfg.faults.jitter_s == 0.002
    assert EgmEmulatorConfig().comm_timeout_s == 1.0
