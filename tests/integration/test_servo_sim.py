"""Servo + simulated world in real processes, with this test playing the controller daemon.

The servo (``mujoco`` backend) and the world process run as ``multiprocessing`` spawn
children, exactly as the deployment runs them; the test writes the ``joint_targets`` channel
at 30 Hz from a thread (the daemon's side), reads ``joint_state`` and ``sim_feedback``, and
subscribes to the world's camera frames and ground truth over real Zenoh sessions on loopback.
The first tests check the pieces in-process (world stepping, the backend's guard and
communication-loss handling) with real shared-memory channels.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import multiprocessing as mp
import os
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from multiprocessing.process import BaseProcess

import numpy as np
import pytest
import zenoh
from servo_daemon import FakeDaemon

from rtdom.config import Config
from rtdom.hal.base import Status
from rtdom.hal.scene import HOME_Q_RAD
from rtdom.hal.sim_backend import SimShmBackend
from rtdom.hal.world import World
from rtdom.motion.description import ARMS, N_ARM_JOINTS, YUMI
from rtdom.motion.smoothing import SmootherConfig
from rtdom.runtime.proc_config import ServoConfig, SimConfig
from rtdom.runtime.servo import run_servo, run_servo_process
from rtdom.runtime.sim_process import GT_MARKERS_FEATURE, run_sim_process
from rtdom.schema import ConfigError, build
from rtdom.transport import channels, keys
from rtdom.transport.base import ChannelError
from rtdom.transport.channels import (
    NQ,
    SIM_FEEDBACK_LEN,
    SIM_REFERENCE_LEN,
    STATE_CYCLES,
    STATE_LEN,
    STATE_Q,
    STATE_QD,
    STATE_STATUS,
    STATE_STOPPING,
    ServoCommand,
)
from rtdom.transport.config import ZenohConfig
from rtdom.transport.messages import FeatureMsg, RgbdFrameMsg
from rtdom.transport.session import LatestValue, free_tcp_port, open_session
from rtdom.transport.shm_channel import ShmChannelReader, ShmChannelWriter
from rtdom.transport.testing import loopback_auth, make_users
from rtdom.world.config import CameraConfig, HumanConfig, WorldConfig

pytestmark = pytest.mark.slow

JOINT_ATOL = 0.01  # rad: the simulated joint must arrive this close to its target
REST_QD_TOL = 0.02  # rad/s: a joint slower than this is at rest
GT_ATOL = 0.03  # m: a re-draped cloth vs a freshly reset one (the base offset is 5-10 cm)
SERVO_V_MAX = 0.5  # rad/s per joint in these tests: slow enough to stop a move half way
SHUTDOWN_S = 1.0  # s: SIGTERM → exit 0 within this (the processes' shutdown contract)
START_TIMEOUT_S = 30.0  # s: spawn, imports, world build (generous for a loaded 2-core CI)
MOVE_TIMEOUT_S = 10.0  # s

HOME = np.array([HOME_Q_RAD[arm] for arm in ARMS])  # (2, 7) [rad]
LEFT, J1, J6 = 0, 0, 5  # row of the left arm; ABB joint_1 and joint_6 (indices)

SPAWN = mp.get_context("spawn")


def _robot() -> str:
    """A robot name unique to this test: the shm channels and Zenoh keys are named after it."""
    return f"it{os.getpid()}{uuid.uuid4().hex[:6]}"


def _world_cfg() -> WorldConfig:
    # Human off (the markers are then a function of the arms only), a small camera image, and
    # the base off the world origin so the ground truth's frame (base, not world) matters.
    return WorldConfig(
        human=HumanConfig(enabled=False),
        camera=CameraConfig(width_px=160, height_px=120),
        robot_base_pos_m=(0.05, 0.0, 0.1),
    )


def _servo_cfg() -> ServoConfig:
    return ServoConfig(
        smoother=SmootherConfig(max_velocity_rad_s=(SERVO_V_MAX,) * N_ARM_JOINTS),
        targets_wait_s=START_TIMEOUT_S,
    )


def _unlink(name: str) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(f"/dev/shm/{name}")


def _wait(condition: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.005)


class StateView:
    """The test's reader of ``joint_state`` (servo → daemon) and ``sim_feedback`` (world)."""

    def __init__(self, robot: str) -> None:
        self.robot = robot
        self._open()
        self._s = np.zeros(STATE_LEN)
        self._f = np.zeros(SIM_FEEDBACK_LEN)

    def _open(self) -> None:
        self.state = ShmChannelReader(
            channels.joint_state(self.robot), STATE_LEN, timeout_s=START_TIMEOUT_S
        )
        self.feedback = ShmChannelReader(
            channels.sim_feedback(self.robot), SIM_FEEDBACK_LEN, timeout_s=START_TIMEOUT_S
        )

    def reopen(self) -> None:
        """Map the channels again (a restarted servo or world made new segments)."""
        self.close()
        self._open()

    def read_state(self) -> np.ndarray:
        assert self.state.read(self._s) > 0
        return self._s.copy()

    def q(self) -> np.ndarray:
        return self.read_state()[STATE_Q].reshape(len(ARMS), N_ARM_JOINTS)

    def sim_q_qd(self) -> tuple[np.ndarray, np.ndarray]:
        assert self.feedback.read(self._f) > 0
        q = self._f[:NQ].reshape(len(ARMS), N_ARM_JOINTS).copy()
        qd = self._f[NQ : 2 * NQ].reshape(len(ARMS), N_ARM_JOINTS).copy()
        return q, qd

    def healthy(self) -> bool:
        if self.state.read(self._s) <= 0:
            return False
        return bool(np.all(self._s[STATE_STATUS] == float(Status.OK)))

    def close(self) -> None:
        self.state.close()
        self.feedback.close()


@dataclass
class Deployment:
    robot: str
    cfg: Config
    daemon: FakeDaemon
    view: StateView
    sim: BaseProcess
    servo: BaseProcess
    hub: zenoh.Session | None  # the Zenoh peer the world process connects to


def _stop(proc: BaseProcess) -> None:
    if proc.is_alive():
        proc.terminate()
        proc.join(5.0)
    if proc.is_alive():
        proc.kill()
        proc.join(5.0)


@contextlib.contextmanager
def deployment(*, frames: bool) -> Iterator[Deployment]:
    """Daemon (this test) + world process + servo process for a fresh robot name; everything
    is stopped and every shm segment removed on exit."""
    robot = _robot()
    names = [
        channels.joint_targets(robot),
        channels.joint_state(robot),
        channels.sim_reference(robot),
        channels.sim_feedback(robot),
    ]
    sim_cfg = SimConfig(publish_frames=frames, publish_ground_truth=frames)
    procs: list[BaseProcess] = []
    daemon: FakeDaemon | None = None
    view: StateView | None = None
    hub: zenoh.Session | None = None
    try:
        zenoh_cfg = ZenohConfig()
        if frames:
            # The test is the hub on a free loopback port; the world process connects to it
            # (the default config listens on an ephemeral port and connects nowhere). Both
            # are users of one throwaway deployment (rtdom.transport.auth).
            users = make_users()
            port = free_tcp_port()
            hub = open_session(ZenohConfig.listening_on(port), loopback_auth(users=users))
            zenoh_cfg = ZenohConfig.connecting_to(port).replace(
                credentials_dir=str(users.path.parent)
            )
        cfg = dataclasses.replace(Config(), robot=robot, world=_world_cfg(), zenoh=zenoh_cfg)
        daemon = FakeDaemon(robot, HOME)
        sim = SPAWN.Process(
            target=run_sim_process, args=(cfg,), kwargs={"sim_cfg": sim_cfg}, name="sim"
        )
        servo = SPAWN.Process(target=run_servo_process, args=(cfg, _servo_cfg()), name="servo")
        procs += [servo, sim]  # stopped in this order: the servo first, as in a deployment
        sim.start()
        servo.start()
        view = StateView(robot)
        _wait(view.healthy, START_TIMEOUT_S, "the servo to report both arms OK")
        yield Deployment(robot, cfg, daemon, view, sim, servo, hub)
    finally:
        for proc in procs:
            _stop(proc)
        if hub is not None:
            hub.close()
        if view is not None:
            view.close()
        if daemon is not None:
            daemon.close()
        for name in names:
            _unlink(name)


def _start_servo(cfg: Config) -> BaseProcess:
    servo = SPAWN.Process(target=run_servo_process, args=(cfg, _servo_cfg()), name="servo")
    servo.start()
    return servo


def _start_sim(cfg: Config) -> BaseProcess:
    sim_cfg = SimConfig(publish_frames=False, publish_ground_truth=False)
    sim = SPAWN.Process(
        target=run_sim_process, args=(cfg,), kwargs={"sim_cfg": sim_cfg}, name="sim"
    )
    sim.start()
    return sim


def _inode(name: str) -> int:
    """The segment's inode (a new segment under the same name has a new one); -1 if absent."""
    try:
        return os.stat(f"/dev/shm/{name}").st_ino
    except FileNotFoundError:
        return -1


def _wait_reopened(d: Deployment, what: str) -> None:
    """Re-map the view's channels until the new process reports both arms OK."""

    def healthy() -> bool:
        try:
            d.view.reopen()
        except (ChannelError, AssertionError):
            return False
        return d.view.healthy()

    _wait(healthy, START_TIMEOUT_S, what)


def _arrive(d: Deployment, q_goal: np.ndarray) -> None:
    """Command ``q_goal`` and wait until both the servo's report and the world are there."""
    d.daemon.track(q_goal)

    def there() -> bool:
        q_sim, _ = d.view.sim_q_qd()
        return bool(
            np.abs(d.view.q() - q_goal).max() < JOINT_ATOL
            and np.abs(q_sim - q_goal).max() < JOINT_ATOL
        )

    _wait(there, MOVE_TIMEOUT_S, f"the joints to reach {q_goal.round(3).tolist()}")


def _at_rest(d: Deployment) -> bool:
    _, qd = d.view.sim_q_qd()
    return bool(np.abs(qd).max() < REST_QD_TOL)


# ---------------------------------------------------------------------------- in-process pieces


def test_world_step_physics_is_step_in_any_chunking() -> None:
    cfg = _world_cfg()
    a, b = World(cfg), World(cfg)
    target = HOME[LEFT].copy()
    target[J1] += 0.05
    a.set_joint_targets("left", target)
    b.set_joint_targets("left", target)
    for _ in range(3):
        a.step()
    b.step_physics(5)
    b.step_physics(3 * cfg.substeps - 5)
    np.testing.assert_array_equal(a.data.qpos, b.data.qpos)  # bit-identical trajectory
    q, qd = np.zeros(N_ARM_JOINTS), np.zeros(N_ARM_JOINTS)
    b.joint_state_into("left", q, qd)
    q_ref, qd_ref = b.joint_state("left")
    np.testing.assert_array_equal(q, q_ref)
    np.testing.assert_array_equal(qd, qd_ref)
    b.step_physics(0)
    assert b.time_s == a.time_s
    with pytest.raises(ValueError, match="n_steps"):
        b.step_physics(-1)


def test_sim_backend_never_writes_outside_the_limits_and_reports_comm_loss() -> None:
    robot = _robot()
    t = [10**12]  # fake monotonic time [ns]

    def now_ns() -> int:
        return t[0]

    feedback = ShmChannelWriter(channels.sim_feedback(robot), SIM_FEEDBACK_LEN)
    try:
        fb = np.zeros(SIM_FEEDBACK_LEN)
        fb[:NQ] = HOME.reshape(-1)
        feedback.write(fb, t[0])
        backend = SimShmBackend(robot, rate_hz=250.0, feedback_timeout_s=0.05, now_ns=now_ns)
        with backend, ShmChannelReader(channels.sim_reference(robot), SIM_REFERENCE_LEN) as ref:
            assert backend.read() is Status.OK and backend.seeded
            np.testing.assert_allclose(backend.state.q_rad, HOME)
            upper = np.array([YUMI.arm(a).upper_rad for a in ARMS])
            lower = np.array([YUMI.arm(a).lower_rad for a in ARMS])
            beyond = upper + 1.0  # every joint 1 rad past its upper limit
            assert backend.write(beyond) is Status.OK
            assert backend.targets_clamped == 2
            out = np.zeros(SIM_REFERENCE_LEN)
            for _ in range(1500):  # 6 s of servo cycles: long enough to reach the limits
                t[0] += 4_000_000
                fb[:NQ] = backend.reference_rad.reshape(-1)  # a perfect world
                feedback.write(fb, t[0])
                assert backend.read() is Status.OK
                assert backend.cycle() is Status.OK
                assert ref.read(out) > 0 and ref.stamp_ns == t[0]
                q = out.reshape(len(ARMS), N_ARM_JOINTS)
                assert np.all(q <= upper) and np.all(q >= lower)
            margin = SmootherConfig().limit_margin_rad
            np.testing.assert_allclose(q, upper - margin, atol=1e-6)  # arrived at the clamp
            assert backend.write(np.full((2, 7), np.nan)) is Status.ERROR  # refused
            assert backend.write(np.zeros(14)) is Status.ERROR  # misshaped
            # The world stops writing: 50 ms later the feedback is stale.
            t[0] += 40_000_000
            assert backend.read() is Status.OK
            t[0] += 20_000_000
            assert backend.read() is Status.COMM_LOSS
            assert backend.arm_status(0) is Status.COMM_LOSS and not backend.state.valid.any()
            assert backend.comm_losses == 1
            # Feedback again (a restarted world at home): re-seeded there, no jump back.
            fb[:NQ] = HOME.reshape(-1)
            feedback.write(fb, t[0])
            assert backend.read() is Status.OK and backend.seeded
            assert backend.cycle() is Status.OK
            ref.read(out)
            np.testing.assert_allclose(out.reshape(2, 7), HOME, atol=1e-9)
    finally:
        feedback.close()
        _unlink(channels.sim_reference(robot))


def test_servo_and_sim_configs_validate_through_the_schema() -> None:
    cfg = build(ServoConfig, {"backend": "egm", "realtime": {"sched_fifo_priority": 80}})
    assert cfg.backend == "egm" and cfg.realtime.sched_fifo_priority == 80
    assert cfg.smoother == SmootherConfig()
    with pytest.raises(ConfigError, match="servo.backend"):
        build(ServoConfig, {"backend": "ur5"}, prefix="servo")
    with pytest.raises(ConfigError, match="target_timeout_s"):
        build(ServoConfig, {"target_timeout_s": 0.005})  # under two 4 ms cycles
    sim = build(SimConfig, {"camera_rate_hz": 15, "publish_frames": False})
    assert sim.camera_rate_hz == 15.0 and not sim.publish_frames
    with pytest.raises(ConfigError, match="chunk_steps"):
        build(SimConfig, {"chunk_steps": 0})


def test_servo_without_a_daemon_fails_with_a_clear_message(
    caplog: pytest.LogCaptureFixture,
) -> None:
    robot = _robot()
    cfg = dataclasses.replace(Config(), robot=robot)
    try:
        with caplog.at_level(logging.ERROR, logger="rtdom.servo"):
            assert run_servo(cfg, ServoConfig(targets_wait_s=0.2)) == 1
        assert channels.joint_targets(robot) in caplog.text
        assert "controller daemon" in caplog.text
        stop = threading.Event()
        stop.set()  # a stop request while waiting ends the servo cleanly
        assert run_servo(cfg, ServoConfig(targets_wait_s=5.0), stop_event=stop) == 0
        assert not os.path.exists(f"/dev/shm/{channels.joint_state(robot)}")  # released
    finally:
        _unlink(channels.joint_state(robot))


# ---------------------------------------------------------------------------- real processes


@pytest.fixture(scope="module")
def running() -> Iterator[Deployment]:
    with deployment(frames=True) as d:
        yield d


def test_servo_drives_the_simulated_joint_to_the_target(running: Deployment) -> None:
    d = running
    _arrive(d, HOME)
    cycles_before = d.view.read_state()[STATE_CYCLES]
    goal = HOME.copy()
    goal[LEFT, J1] += 0.1
    _arrive(d, goal)
    state = d.view.read_state()
    assert state[STATE_STOPPING] == 0.0
    assert np.all(state[STATE_STATUS] == float(Status.OK))
    assert state[STATE_CYCLES] > cycles_before  # the servo writes joint_state every cycle
    np.testing.assert_allclose(state[STATE_Q].reshape(2, 7), goal, atol=JOINT_ATOL)


def test_stale_targets_stop_the_arm_and_fresh_targets_resume(running: Deployment) -> None:
    d = running
    _arrive(d, HOME)
    far = HOME.copy()
    far[LEFT, J6] += 1.0  # 2 s away at SERVO_V_MAX
    d.daemon.pause()
    d.daemon.write_once(far)  # one target, then the daemon goes silent
    _wait(lambda: d.view.read_state()[STATE_STOPPING] == 1.0, 2.0, "the servo to stop")
    _wait(lambda: _at_rest(d), MOVE_TIMEOUT_S, "the arm to come to rest")
    time.sleep(0.2)
    assert _at_rest(d)  # stays at rest
    moved = d.view.q()[LEFT, J6] - HOME[LEFT, J6]
    assert 0.01 < moved < 0.5, moved  # it started toward the target and stopped short
    state = d.view.read_state()
    assert np.abs(state[STATE_QD]).max() < REST_QD_TOL
    _arrive(d, HOME)  # fresh targets: tracking again
    assert d.view.read_state()[STATE_STOPPING] == 0.0


def test_stop_command_brakes_while_targets_stay_fresh(running: Deployment) -> None:
    d = running
    _arrive(d, HOME)
    far = HOME.copy()
    far[LEFT, J6] -= 1.0
    d.daemon.track(far)
    _wait(lambda: abs(d.view.q()[LEFT, J6] - HOME[LEFT, J6]) > 0.05, 5.0, "the move to start")
    d.daemon.track(far, ServoCommand.STOP)
    _wait(lambda: d.view.read_state()[STATE_STOPPING] == 1.0, 2.0, "the servo to stop")
    _wait(lambda: _at_rest(d), MOVE_TIMEOUT_S, "the arm to come to rest")
    assert abs(d.view.q()[LEFT, J6] - far[LEFT, J6]) > 0.3  # short of the target
    _arrive(d, HOME)


def test_camera_frames_and_ground_truth_reach_a_zenoh_subscriber(running: Deployment) -> None:
    d = running
    assert d.hub is not None
    _arrive(d, HOME)
    cfg = d.cfg
    with (
        LatestValue(d.hub, keys.camera_rgbd(d.robot), RgbdFrameMsg) as frames,
        LatestValue(d.hub, keys.features(GT_MARKERS_FEATURE, d.robot), FeatureMsg) as truth,
    ):
        assert frames.wait(START_TIMEOUT_S), "no camera frame arrived"
        assert truth.wait(START_TIMEOUT_S), "no ground truth arrived"
        frame = frames.take(raise_errors=True)
        gt = truth.take(raise_errors=True)
    assert frame is not None and gt is not None
    cam = cfg.world.camera
    f = frame.msg
    assert f.rgb.shape == (cam.height_px, cam.width_px, 3)
    assert f.depth_m.shape == (cam.height_px, cam.width_px)
    fy = 0.5 * cam.height_px / math.tan(math.radians(cam.fovy_deg) / 2.0)
    np.testing.assert_allclose(f.intrinsics[:2], (fy, fy), rtol=1e-6)
    np.testing.assert_allclose(f.T_world_camera[:3, 3], cam.pos_m, atol=1e-9)
    assert (f.depth_m > 0).mean() > 0.5  # the table and the robot fill most of the view
    now = time.monotonic_ns()
    assert 0 < now - f.stamp_ns < 10**10 and 0 < now - gt.msg.stamp_ns < 10**10
    # Ground truth: the world's markers in the robot base frame, 3 values per marker.
    reference = World(cfg.world)
    p_world = reference.marker_positions()
    p_base = (p_world - reference.T_world_base[:3, 3]) @ reference.T_world_base[:3, :3]
    assert gt.msg.name == GT_MARKERS_FEATURE and gt.msg.valid
    assert gt.msg.values.shape == (3 * len(reference.marker_names),)
    # Arms back at home and no human: the cloth rests near its pose in a freshly reset world
    # (the earlier moves leave it a little differently draped); values in the world frame
    # instead would be off by the base offset, 5 cm in x and 10 cm in z.
    np.testing.assert_allclose(gt.msg.values.reshape(-1, 3), p_base, atol=GT_ATOL)


def test_sigterm_brakes_the_arm_and_both_processes_exit_cleanly() -> None:
    with deployment(frames=False) as d:
        far = HOME.copy()
        far[LEFT, J6] += 1.0
        d.daemon.track(far)

        def moving() -> bool:
            return bool(abs(d.view.read_state()[STATE_QD][J6]) > 0.3)  # left joint_6

        _wait(moving, 5.0, "the arm to move")
        d.servo.terminate()  # SIGTERM while the arm moves toward a target 1 rad away
        t0 = time.monotonic()
        d.servo.join(SHUTDOWN_S)
        servo_exit_s = time.monotonic() - t0
        assert d.servo.exitcode == 0, (d.servo.exitcode, servo_exit_s)
        last = d.view.read_state()  # the servo's final joint_state (segment now unlinked)
        assert last[STATE_STOPPING] == 1.0
        _wait(lambda: _at_rest(d), 2.0, "the world's arm to come to rest")
        q_sim, _ = d.view.sim_q_qd()
        assert abs(q_sim[LEFT, J6] - far[LEFT, J6]) > 0.3  # braked, did not finish the move
        d.sim.terminate()
        t0 = time.monotonic()
        d.sim.join(SHUTDOWN_S)
        assert d.sim.exitcode == 0, (d.sim.exitcode, time.monotonic() - t0)


def test_a_restarted_servo_takes_the_daemons_targets_again() -> None:
    """kill -9 of the servo: the daemon's joint_targets segment stays the daemon's, the new
    servo attaches to it, drives the arm again and writes a new joint_state."""
    with deployment(frames=False) as d:
        _arrive(d, HOME)
        targets = channels.joint_targets(d.robot)
        inode = _inode(targets)
        state_inode = _inode(channels.joint_state(d.robot))
        d.servo.kill()
        d.servo.join(5.0)
        servo = _start_servo(d.cfg)
        try:
            _wait(
                lambda: _inode(channels.joint_state(d.robot)) != state_inode,
                START_TIMEOUT_S,
                "the new servo's joint_state segment",
            )
            _wait_reopened(d, "the new servo to report both arms OK")
            assert _inode(targets) == inode  # the servo never replaces the daemon's channel
            goal = HOME.copy()
            goal[LEFT, J1] += 0.1
            _arrive(d, goal)
        finally:
            _stop(servo)


def test_the_servo_follows_a_restarted_world() -> None:
    """kill -9 of the world: the servo reports the loss; a new world process (a new
    sim_feedback segment, arms at home) is followed and driven without restarting the servo."""
    with deployment(frames=False) as d:
        goal = HOME.copy()
        goal[LEFT, J1] += 0.1
        _arrive(d, goal)
        d.daemon.track(HOME)  # the world restarts at home: nothing to move meanwhile
        _arrive(d, HOME)
        d.sim.kill()
        d.sim.join(5.0)
        _wait(lambda: not d.view.healthy(), START_TIMEOUT_S, "the servo to report the loss")
        lost = d.view.read_state()[STATE_STATUS]
        assert np.all(lost == float(Status.COMM_LOSS)), lost
        sim = _start_sim(d.cfg)
        try:
            _wait_reopened(d, "the servo to report both arms OK with the new world")
            _arrive(d, goal)  # the new world follows the servo's references again
        finally:
            _stop(sim)
