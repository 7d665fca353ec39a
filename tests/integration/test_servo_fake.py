"""The servo process's loop driven with the shipped fake backend (orchestration tier: fast).

The fake stands in for the arms; everything else is real: the servo loop of
:func:`rtdom.runtime.servo.run_servo` on its wall-periodic clock, the backend's servo core
(Ruckig, guard, watchdog), and the daemon's ``joint_targets`` / ``joint_state`` shared-memory
channels, written and read here as the daemon would. Timeouts are generous and nothing
asserts speed: the loop may run slower than 250 Hz on a loaded machine.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import threading
import time
import uuid
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from servo_daemon import FakeDaemon

from rtdom.config import Config
from rtdom.hal.base import Lifecycle, Status
from rtdom.hal.fake import FakeArmBackend
from rtdom.motion.description import ARMS, N_ARM_JOINTS
from rtdom.motion.smoothing import SmootherConfig
from rtdom.runtime.proc_config import ServoConfig
from rtdom.runtime.servo import run_servo
from rtdom.transport import channels
from rtdom.transport.channels import STATE_CYCLES, STATE_STATUS, STATE_STOPPING, ServoCommand
from rtdom.transport.shm_channel import ShmChannelReader

WAIT_S = 20.0  # s: generous for a loaded 2-core machine
JOINT_ATOL = 1e-3  # rad: the fake's joints arrive this close to a reachable target
REST_QD_TOL = 1e-3  # rad/s: slower than this is at rest
V_MAX = 0.5  # rad/s: slow enough that a stop lands well short of a far target
TARGET_TIMEOUT_S = 0.2  # s
Q0 = np.array([[0.1, -0.5, 0.2, 0.3, 0.4, 0.5, 0.6], [-0.1, -0.5, 0.2, -0.3, 0.4, 0.5, -0.6]])


class State:
    """The daemon's reader of ``joint_state``."""

    def __init__(self, robot: str) -> None:
        n = channels.STATE_LEN
        self.reader = ShmChannelReader(channels.joint_state(robot), n, timeout_s=WAIT_S)
        self.values = np.zeros(n)

    def read(self) -> np.ndarray:
        self.reader.read(self.values)
        return self.values

    @property
    def q(self) -> np.ndarray:
        return self.read()[channels.STATE_Q].reshape(len(ARMS), N_ARM_JOINTS)

    @property
    def qd(self) -> np.ndarray:
        return self.read()[channels.STATE_QD].reshape(len(ARMS), N_ARM_JOINTS)

    def close(self) -> None:
        self.reader.close()


def wait_until(condition: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.005)


def at_rest(state: State) -> bool:
    """The arms have been still for a few cycles (not just one sample at a reversal)."""
    cycles = state.read()[STATE_CYCLES]
    if not np.all(np.abs(state.qd) < REST_QD_TOL):
        return False
    wait_until(lambda: state.read()[STATE_CYCLES] >= cycles + 5, "five more servo cycles")
    return bool(np.all(np.abs(state.qd) < REST_QD_TOL))


@dataclasses.dataclass
class Running:
    fake: FakeArmBackend
    daemon: FakeDaemon
    state: State
    stop: threading.Event
    result: list[int]
    thread: threading.Thread


@pytest.fixture
def running() -> Iterator[Running]:
    robot = f"fk{os.getpid()}{uuid.uuid4().hex[:6]}"
    cfg = dataclasses.replace(Config(), robot=robot)
    servo_cfg = ServoConfig(
        target_timeout_s=TARGET_TIMEOUT_S,
        targets_wait_s=WAIT_S,
        smoother=SmootherConfig(max_velocity_rad_s=(V_MAX,) * N_ARM_JOINTS),
    )
    fake = FakeArmBackend(
        q0_rad=dict(zip(ARMS, Q0, strict=True)),
        tau_s=0.02,
        smoother=servo_cfg.smoother,
        target_timeout_s=TARGET_TIMEOUT_S,
    )
    daemon = FakeDaemon(robot, Q0)
    stop = threading.Event()
    result: list[int] = []
    thread = threading.Thread(
        target=lambda: result.append(run_servo(cfg, servo_cfg, stop_event=stop, backend=fake)),
        daemon=True,
    )
    thread.start()
    state = None
    try:
        state = State(robot)
        wait_until(lambda: state.read()[STATE_CYCLES] > 0, "the servo's first joint_state")
        yield Running(fake, daemon, state, stop, result, thread)
    finally:
        stop.set()
        thread.join(WAIT_S)
        if state is not None:
            state.close()
        daemon.close()
        for name in (channels.joint_state(robot), channels.joint_targets(robot)):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(f"/dev/shm/{name}")


def test_the_fake_drives_the_servo_targets_in_joint_state_out(running: Running) -> None:
    state = running.state
    np.testing.assert_allclose(state.q, Q0, atol=JOINT_ATOL)  # held where the arms were
    assert np.all(state.read()[STATE_STATUS] == float(Status.OK))
    target = Q0 + np.array([0.3, -0.2, 0.1, 0.2, -0.1, 0.3, -0.2])
    running.daemon.track(target)
    wait_until(lambda: np.allclose(state.q, target, atol=JOINT_ATOL), "the joints at the target")
    assert running.fake.core.counters[0].steps > 0  # through the servo core (Ruckig)
    assert state.read()[STATE_STOPPING] == 0.0
    assert np.all(state.read()[STATE_STATUS] == float(Status.OK))


def test_a_stop_command_brakes_short_of_the_target(running: Running) -> None:
    state = running.state
    far = Q0 + 1.0  # 2 s away at V_MAX
    running.daemon.track(far)
    wait_until(lambda: np.all(state.qd[:, 0] > 0.5 * V_MAX), "the arms moving")
    running.daemon.track(far, ServoCommand.STOP)  # fresh targets, but STOP
    wait_until(lambda: state.read()[STATE_STOPPING] == 1.0, "the stopping flag")
    wait_until(lambda: at_rest(state), "the arms at rest")
    assert np.all(state.q[:, 0] < far[:, 0] - 0.3)  # braked, not arrived
    assert state.read()[STATE_STOPPING] == 1.0


def test_stale_targets_stop_the_arms_and_fresh_ones_resume(running: Running) -> None:
    state = running.state
    far = Q0 + 1.0
    running.daemon.track(far)
    wait_until(lambda: np.all(state.qd[:, 0] > 0.5 * V_MAX), "the arms moving")
    running.daemon.pause()  # the daemon hangs
    wait_until(lambda: state.read()[STATE_STOPPING] == 1.0, "the stopping flag")
    wait_until(lambda: at_rest(state), "the arms at rest")
    assert np.all(state.q[:, 0] < far[:, 0] - 0.3)
    running.daemon.track(far)  # the daemon is back: tracking resumes
    wait_until(lambda: np.allclose(state.q, far, atol=JOINT_ATOL), "the joints at the target")
    assert state.read()[STATE_STOPPING] == 0.0


def test_stopping_the_servo_brakes_and_releases_the_fake(running: Running) -> None:
    state = running.state
    running.daemon.track(Q0 + 1.0)
    wait_until(lambda: np.all(state.qd[:, 0] > 0.5 * V_MAX), "the arms moving")
    running.stop.set()
    running.thread.join(WAIT_S)
    assert running.result == [0]
    fake = running.fake
    assert fake.lifecycle is Lifecycle.UNCONFIGURED and fake.cleaned_up_count == 1
    assert all(sm.at_rest for sm in fake.core.smoothers)  # braked through Ruckig
    np.testing.assert_array_equal(fake.state.qd_rad_s, 0.0)
