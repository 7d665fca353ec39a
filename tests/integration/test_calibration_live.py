"""``rtdom calibrate camera --live`` on running processes: ``rtdom sim --board left`` (the
world with the board in the left gripper, rendering and publishing its camera frames over
Zenoh) and ``rtdom servo`` (Ruckig on the shared-memory channels), as on the robot PC with
the servo's EGM backend and the camera process in their place. The calibration stands where
the daemon stands; it must recover the simulated camera's pose (3 mm, 0.3°), and it refuses
beside a running daemon."""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rtdom.config import Config, load
from rtdom.hal.world import World
from rtdom.runtime.camera_process import T_base_camera_from_config
from rtdom.runtime.identity import ProcessRole, claim
from rtdom.runtime.supervisor import Deployment
from rtdom.tasks.calibration import CalibrationRefused, pose_error
from rtdom.tasks.calibration_live import LiveRig
from rtdom.transport.session import free_tcp_port
from rtdom.transport.testing import wait_until

pytestmark = pytest.mark.slow

#: The issue's figure.
CAMERA_POS_TOL_M = 0.003
CAMERA_ANGLE_TOL_RAD = math.radians(0.3)
#: Spawn, imports, world build and first render on a loaded 2-core machine [s].
START_WITHIN_S = 60.0
#: The whole calibration: 12 poses of a few seconds each, in real time [s].
CALIBRATE_WITHIN_S = 300.0


def _cfg() -> Config:
    cfg = Config()
    return dataclasses.replace(
        cfg,
        robot=f"cal{os.getpid() % 100000}",
        zenoh=cfg.zenoh.replace(hub_port=free_tcp_port()),
        calibration=dataclasses.replace(cfg.calibration, poses=12),
        # The servo waits for the joint_targets channel, which the rig (not a daemon) makes.
        servo=dataclasses.replace(cfg.servo, targets_wait_s=300.0),
    )


def test_calibrates_over_the_running_servo_and_world_and_refuses_beside_a_daemon(
    tmp_path: Path,
) -> None:
    cfg = _cfg()
    dep = Deployment(
        cfg, tmp_path / "dep", processes=("sim", "servo"), sim_args=("--board", "left")
    )
    try:
        dep.start()
        # No daemon, so no hub yet: the processes find one another once the rig opens it.
        sim_log, servo_log = dep.logs / "sim.log", dep.logs / "servo.log"
        assert wait_until(
            lambda: "world ready" in sim_log.read_text() and "waiting" in servo_log.read_text(),
            START_WITHIN_S,
        ), sim_log.read_text() + servo_log.read_text()

        # A daemon holds the place: the live rig refuses with the reason, touching nothing.
        place = claim(cfg, ProcessRole.DAEMON)
        try:
            with pytest.raises(CalibrationRefused, match="stop the daemon before calibrating"):
                LiveRig(cfg, "left")
        finally:
            place.release()

        out = tmp_path / "camera_calibration.toml"
        argv = [sys.executable, "-m", "rtdom.cli", "calibrate", "camera", "--live"]
        done = subprocess.run(
            [*argv, "--config", str(dep.config_path), "--out", str(out)],
            capture_output=True,
            text=True,
            timeout=CALIBRATE_WITHIN_S,
        )
        assert done.returncode == 0, done.stdout + done.stderr
        assert "the running servo and camera" in done.stdout
    finally:
        dep.close()

    main = tmp_path / "robot.toml"
    main.write_text(f'include = ["{out.name}"]\n', encoding="utf-8")
    found = T_base_camera_from_config(load(main).camera)
    world = World(cfg.world)
    try:
        truth = np.linalg.inv(world.T_world_base) @ world.T_world_camera
    finally:
        world.close()
    dp, da = pose_error(found, truth)
    print(f"live calibration: {dp * 1000:.3f} mm, {math.degrees(da):.4f} deg; {done.stdout}")
    assert dp < CAMERA_POS_TOL_M, f"position error {dp * 1000:.2f} mm"
    assert da < CAMERA_ANGLE_TOL_RAD, f"angle error {math.degrees(da):.3f} deg"
