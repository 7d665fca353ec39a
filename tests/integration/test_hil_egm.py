"""Hardware-in-the-loop: the daemon and the EGM servo over UDP on loopback to the emulator.

The servo speaks EGM to ``rtdom sim --egm`` (the robot side, driving the MuJoCo world):
the same bytes on the wire as with the YuMi. The task and tolerance are the MuJoCo-backend
ones (tests/integration/test_daemon_processes.py).

These tests are about the EGM path (sessions, references, faults on the wire, the end of a
session), so the daemon runs the fixed linear servo: a controller that learns online pairs
feature changes with gripper motion at the frames' capture stamps, and on a loaded or slow
machine (frames 20–100 ms old, the act budget overrun) FO-GPR was seen to learn a wrong model
and drive the towel out of the camera's view, which made the goal time out for a reason that
has nothing to do with EGM. FO-GPR over the real deployment is exercised by
``tools/bench_egm.py`` (its smoke run is in tests/egm) and the lockstep suites.
"""

from __future__ import annotations

import dataclasses
import os
import re
import signal
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from rtdom.config import Config
from rtdom.hal.egm_config import FaultConfig
from rtdom.runtime.goals import GoalStatus
from rtdom.runtime.supervisor import Deployment
from rtdom.tasks.shapes import DEFAULT_OFFSETS_M, goal_from_offsets
from rtdom.transport.session import free_tcp_port

pytestmark = pytest.mark.slow

GOAL_TOL = 0.003  # same task, same tolerance as the MuJoCo backend


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def hil_config(faults: FaultConfig | None = None) -> Config:
    cfg = Config()
    left, right = free_udp_port(), free_udp_port()
    egm = dataclasses.replace(cfg.egm, bind_host="127.0.0.1", left_port=left, right_port=right)
    emu = dataclasses.replace(
        cfg.egm_emulator,
        sensor_host="127.0.0.1",
        left_port=left,
        right_port=right,
        faults=faults or FaultConfig(),
    )
    return dataclasses.replace(
        cfg,
        controller=dataclasses.replace(cfg.controller, name="linear"),
        robot=f"h{os.getpid() % 100000}",
        zenoh=cfg.zenoh.replace(hub_port=free_tcp_port()),
        servo=dataclasses.replace(cfg.servo, backend="egm"),
        egm=egm,
        egm_emulator=emu,
    )


@pytest.fixture(scope="module")
def goal() -> np.ndarray:
    return goal_from_offsets(Config(), DEFAULT_OFFSETS_M, tracked=True)


def run_task(cfg: Config, out: Path, goal: np.ndarray) -> tuple[Deployment, dict[str, object]]:
    dep = Deployment(cfg, out)
    try:
        dep.start()
        why = dep.wait_ready(timeout_s=90.0)
        assert why is None, why
        reply = dep.send_goal(goal, GOAL_TOL, timeout_s=40.0)
        assert reply.accepted, reply.reason
        deadline = time.monotonic() + 45.0
        status: dict[str, object] = {}
        while time.monotonic() < deadline:
            status = dep.status()
            if status["goal_status"] != GoalStatus.ACTIVE.value:
                break
            time.sleep(0.2)
    except BaseException:
        dep.close()  # a failed start must not leave the four processes running
        raise
    return dep, status


def test_daemon_over_egm_completes_the_task_and_the_session_ends_by_comm_timeout(
    tmp_path: Path, goal: np.ndarray
) -> None:
    dep, status = run_task(hil_config(), tmp_path, goal)
    try:
        assert status["goal_status"] == "reached", status
        assert float(status["feature_error"]) <= GOAL_TOL  # type: ignore[arg-type]
        # Stop the daemon and the servo: nothing answers the robot any more.
        for name in ("daemon", "servo"):
            proc = dep.children[name].proc
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=5.0) == 0
        time.sleep(cfg_timeout(dep) + 0.5)  # longer than the controller's \\CommTimeout
        sim = dep.children["sim"].proc
        sim.send_signal(signal.SIGTERM)
        assert sim.wait(timeout=5.0) == 0
    finally:
        dep.close()
    log = (tmp_path / "logs" / "sim.log").read_text(encoding="utf-8")
    line = next(ln for ln in log.splitlines() if "EGM stopped after" in ln)
    assert re.search(r"left: stopped \(comm_timeout\)", line), line
    assert re.search(r"right: stopped \(comm_timeout\)", line), line


def cfg_timeout(dep: Deployment) -> float:
    return dep.cfg.egm_emulator.comm_timeout_s


def test_task_completes_with_5_percent_loss_and_2_ms_jitter(
    tmp_path: Path, goal: np.ndarray
) -> None:
    faults = FaultConfig(loss_rate=0.05, jitter_s=0.002, seed=3)
    dep, status = run_task(hil_config(faults), tmp_path, goal)
    try:
        assert status["goal_status"] == "reached", status
    finally:
        codes = dep.stop()
        dep.close()
    assert codes["daemon"] == 0 and codes["servo"] == 0
