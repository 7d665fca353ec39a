"""Hardware-in-the-loop: the servo's real EGM backend drives the MuJoCo world through the emulator.

``run_sim(egm=True)`` plays the YuMi controller (the EGM emulator over UDP on loopback) with
the MuJoCo world as its plant; the servo process (``backend = "egm"``) answers it, and this
test plays the controller daemon on the ``joint_targets`` channel. Same bytes on the wire as
with the robot. The plant itself is checked in-process first.
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing as mp
import os
import threading
import time
import uuid
from collections.abc import Callable

import numpy as np
import pytest

from rtdom.config import Config
from rtdom.hal.base import Status
from rtdom.hal.egm_config import EgmConfig, EgmEmulatorConfig
from rtdom.hal.mujoco_plant import MuJoCoPlant
from rtdom.hal.scene import HOME_Q_RAD
from rtdom.hal.world import World
from rtdom.motion.description import ARMS, N_ARM_JOINTS
from rtdom.runtime.proc_config import ServoConfig, SimConfig
from rtdom.runtime.servo import run_servo_process
from rtdom.runtime.sim_process import run_sim, run_sim_process
from rtdom.transport import channels
from rtdom.transport.channels import (
    NQ,
    STATE_LEN,
    STATE_Q,
    STATE_STATUS,
    STATE_STOPPING,
    TARGETS_COMMAND,
    TARGETS_LEN,
    ServoCommand,
)
from rtdom.transport.session import free_udp_ports
from rtdom.transport.shm_channel import ShmChannelReader, ShmChannelWriter
from rtdom.world.config import CameraConfig, HumanConfig, WorldConfig

pytestmark = pytest.mark.slow

JOINT_ATOL = 0.01  # rad
SHUTDOWN_S = 1.0  # s: SIGTERM → exit 0 within this
START_TIMEOUT_S = 30.0  # s: spawn, imports, world build (generous for a loaded 2-core CI)
MOVE_TIMEOUT_S = 10.0  # s
EGM_CYCLE_S = 0.004
PHYSICS_RATE_HZ = 480.0

HOME = np.array([HOME_Q_RAD[arm] for arm in ARMS])  # (2, 7) [rad]
SPAWN = mp.get_context("spawn")


def _world_cfg() -> WorldConfig:
    return WorldConfig(
        human=HumanConfig(enabled=False), camera=CameraConfig(width_px=160, height_px=120)
    )


def _wait(condition: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.005)


# ---------------------------------------------------------------------------- the plant


def test_mujoco_plant_runs_whole_physics_steps_without_drift() -> None:
    world = World(_world_cfg())
    hook_calls = []
    plant = MuJoCoPlant(world, after_advance=lambda: hook_calls.append(plant.steps))
    goal = HOME[0].copy()
    goal[0] += 0.1
    plant.apply("left", goal)
    per_cycle = []
    for _ in range(250):  # one second of EGM cycles (4 ms does not divide by 1/480 s)
        before = plant.steps
        plant.advance(EGM_CYCLE_S)
        per_cycle.append(plant.steps - before)
    assert plant.steps == round(PHYSICS_RATE_HZ)  # exactly 480 steps in 1 s: no drift
    assert set(per_cycle) == {1, 2}
    assert world.time_s == pytest.approx(1.0, abs=1e-9)
    assert len(hook_calls) == 250  # after every advance that stepped (all of them here)
    np.testing.assert_allclose(plant.read_q("left"), goal, atol=JOINT_ATOL)
    q, qd = world.joint_state("left")
    np.testing.assert_array_equal(plant.read_q("left"), q)
    np.testing.assert_array_equal(plant.read_qd("left"), qd)
    with pytest.raises(ValueError, match="dt_s"):
        plant.advance(0.0)
    errors: list[BaseException] = []

    def other_thread() -> None:
        try:
            plant.advance(EGM_CYCLE_S)
        except RuntimeError as exc:
            errors.append(exc)

    t = threading.Thread(target=other_thread)
    t.start()
    t.join()
    assert len(errors) == 1 and "one thread" in str(errors[0])


def test_run_sim_egm_stops_on_its_event_and_rejects_bad_ports() -> None:
    cfg = dataclasses.replace(Config(), world=_world_cfg())
    with pytest.raises(ValueError, match="left_port"):
        run_sim(cfg, egm=True, left_port=0)
    stop = threading.Event()
    stop.set()  # already requested: returns at once, sockets released
    (port,) = free_udp_ports(1)
    assert (
        run_sim(
            cfg,
            egm=True,
            stop_event=stop,
            left_port=port,
            right_port=port + 1 if port < 65535 else port - 1,
            sim_cfg=SimConfig(publish_frames=False, publish_ground_truth=False),
        )
        == 0
    )


# ---------------------------------------------------------------------------- real processes


def test_egm_servo_moves_the_simulated_arm_through_the_emulator() -> None:
    robot = f"it{os.getpid()}{uuid.uuid4().hex[:6]}"
    left_port, right_port = free_udp_ports(2)
    # The servo's EGM sockets on the test's ports; the emulator reaches them through
    # run_sim's port flags (its own config keeps the defaults 6511/6512).
    cfg = dataclasses.replace(
        Config(),
        robot=robot,
        world=_world_cfg(),
        egm=EgmConfig(bind_host="127.0.0.1", left_port=left_port, right_port=right_port),
        egm_emulator=EgmEmulatorConfig(auto_restart_s=0.5),
    )
    servo_cfg = ServoConfig(backend="egm", targets_wait_s=START_TIMEOUT_S)
    sim_cfg = SimConfig(publish_frames=False, publish_ground_truth=False)
    names = [channels.joint_targets(robot), channels.joint_state(robot)]
    targets = ShmChannelWriter(channels.joint_targets(robot), TARGETS_LEN, replace=True)
    payload = np.zeros(TARGETS_LEN)
    payload[:NQ] = HOME.reshape(-1)
    payload[TARGETS_COMMAND] = float(ServoCommand.TRACK)
    servo = SPAWN.Process(target=run_servo_process, args=(cfg, servo_cfg), name="servo")
    sim = SPAWN.Process(
        target=run_sim_process,
        args=(cfg,),
        kwargs={
            "egm": True,
            "sensor_host": "127.0.0.1",
            "left_port": left_port,
            "right_port": right_port,
            "sim_cfg": sim_cfg,
        },
        name="sim",
    )
    state_reader: ShmChannelReader | None = None
    try:
        servo.start()
        state_reader = ShmChannelReader(
            channels.joint_state(robot), STATE_LEN, timeout_s=START_TIMEOUT_S
        )
        state = np.zeros(STATE_LEN)

        def read_state() -> np.ndarray:
            # The daemon's side: write the targets as it does every tick, then read the state.
            targets.write(payload, time.monotonic_ns())
            state_reader.read(state)
            return state

        # The servo writes joint_state once its EGM sockets listen: start the robot side now.
        _wait(lambda: state_reader.read(state) > 0, START_TIMEOUT_S, "the servo's joint_state")
        sim.start()
        _wait(
            lambda: bool(np.all(read_state()[STATE_STATUS] == float(Status.OK))),
            START_TIMEOUT_S,
            "EGM sessions on both arms",
        )
        np.testing.assert_allclose(read_state()[STATE_Q].reshape(2, 7), HOME, atol=JOINT_ATOL)
        goal = HOME.copy()
        goal[0, 0] += 0.1  # left joint_1
        goal[1, 2] -= 0.1  # right joint_3
        payload[:NQ] = goal.reshape(-1)

        def arrived() -> bool:
            q = read_state()[STATE_Q].reshape(len(ARMS), N_ARM_JOINTS)
            return bool(np.abs(q - goal).max() < JOINT_ATOL)

        _wait(arrived, MOVE_TIMEOUT_S, "the simulated arms to reach the target over EGM")
        assert read_state()[STATE_STOPPING] == 0.0
        servo.terminate()
        servo.join(SHUTDOWN_S)
        assert servo.exitcode == 0
        sim.terminate()
        sim.join(SHUTDOWN_S)
        assert sim.exitcode == 0
    finally:
        for proc in (servo, sim):
            if proc.is_alive():
                proc.terminate()
                proc.join(5.0)
            if proc.is_alive():
                proc.kill()
                proc.join(5.0)
        if state_reader is not None:
            state_reader.close()
        targets.close()
        for name in names:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(f"/dev/shm/{name}")
