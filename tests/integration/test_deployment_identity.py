"""Deployment identity and access control with real processes (issues 5 and 7).

One deployment (sim world, servo, perception, daemon: rtdom.runtime.supervisor.Deployment)
runs under its own robot name and a free hub port for the whole module. Beside it:

- a second daemon, servo, sim and perception of the same robot (another hub port) each exit
  2 with one line naming the running one, and the first keeps its shared-memory segments
  (same inodes) and keeps running;
- a daemon of another robot on the same hub port, and ``rtdom demo`` for either, refuse the
  same way, before they start anything;
- Zenoh sessions without the deployment's users (none, or a wrong password) get no goal or
  command answered, and their features do not reach the daemon, while the deployment's own
  users' do. Last, because it stops the deployment's perception.

And without any deployment: ``rtdom run`` on a hub port that another program holds exits 2
with one line on stderr and no traceback.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import tomli_w
import zenoh

from rtdom.config import Config
from rtdom.runtime.supervisor import Deployment
from rtdom.schema import to_dict
from rtdom.transport import channels, keys
from rtdom.transport.messages import CmdRequest, Command, FeatureMsg, GoalRequest
from rtdom.transport.session import free_tcp_port
from rtdom.transport.testing import wait_until
from rtdom.vocabulary import GoalMode

pytestmark = pytest.mark.slow

#: A refused process must be gone within this long [s] (imports and config only).
REFUSE_TIMEOUT_S = 120.0
#: Features are injected for this long [s] at INJECT_HZ.
INJECT_S = 2.0
INJECT_HZ = 30.0


def _cfg(robot: str, port: int) -> Config:
    cfg = Config()
    return dataclasses.replace(cfg, robot=robot, zenoh=cfg.zenoh.replace(hub_port=port))


def _write(cfg: Config, path: Path) -> Path:
    path.write_text(tomli_w.dumps(to_dict(cfg)), encoding="utf-8")
    return path


def _rtdom(*args: str, timeout: float = REFUSE_TIMEOUT_S) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "rtdom.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")},
    )


def _one_line(proc: subprocess.CompletedProcess[str]) -> str:
    """The single non-empty stderr line of a refused process (asserting there is one)."""
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    return lines[0]


def _segments(robot: str) -> dict[str, int]:
    """Inode of each shared-memory segment of ``robot`` (a replaced segment has a new one)."""
    names = [
        channels.joint_targets(robot),
        channels.joint_state(robot),
        channels.sim_reference(robot),
        channels.sim_feedback(robot),
    ]
    return {name: os.stat(f"/dev/shm/{name}").st_ino for name in names}


def _raw_session(port: int, usrpwd: dict[str, str] | None = None) -> zenoh.Session:
    """A plain Zenoh session pointed at the hub, as any local program could open one."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if usrpwd is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
    return zenoh.open(conf)


@pytest.fixture(scope="module")
def dep(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Deployment]:
    cfg = _cfg(f"di{os.getpid() % 100000}", free_tcp_port())
    d = Deployment(cfg, tmp_path_factory.mktemp("first"))
    try:
        d.start()
        why = d.wait_ready(timeout_s=90.0)
        assert why is None, why
        yield d
    finally:
        d.close()


def test_rtdom_run_on_a_taken_hub_port_exits_2_with_one_line(tmp_path: Path) -> None:
    with socket.socket() as other_program:
        other_program.bind(("127.0.0.1", 0))
        other_program.listen()
        port = other_program.getsockname()[1]
        cfg = _cfg(f"tp{os.getpid() % 100000}", port)
        path = _write(cfg, tmp_path / "c.toml")
        proc = _rtdom("run", "--config", str(path), "--seconds", "5")
    assert proc.returncode == 2, proc.stderr
    line = _one_line(proc)
    assert f"hub port {port} (tcp/127.0.0.1:{port}) is in use by another program" in line


def test_a_second_deployment_of_the_robot_refuses_and_leaves_the_first_running(
    dep: Deployment, tmp_path: Path
) -> None:
    robot = dep.cfg.robot
    before = _segments(robot)
    ticks_before = int(dep.status()["ticks"])
    again = _write(_cfg(robot, free_tcp_port()), tmp_path / "again.toml")
    for command, role in (
        ("run", "daemon"),
        ("servo", "servo"),
        ("sim", "sim"),
        ("perception", "perception"),
    ):
        proc = _rtdom(command, "--config", str(again), "--seconds", "5")
        assert proc.returncode == 2, (command, proc.stderr)
        line = _one_line(proc)
        assert f"robot {robot!r} already has a {role} on this host (pid {dep.pid(role)}" in line
    assert _segments(robot) == before  # not one segment replaced or unlinked
    assert dep.dead() == []
    assert int(dep.status()["ticks"]) > ticks_before
    # The servo's state still flows (a loaded machine may show it stale for a moment, so
    # look for a while rather than once).
    assert wait_until(lambda: dep.status()["hold"] != "servo_down", 30.0), dep.status()


def test_a_daemon_of_another_robot_on_the_same_hub_port_refuses(
    dep: Deployment, tmp_path: Path
) -> None:
    port = dep.cfg.zenoh.hub_port
    other = _write(_cfg(f"{dep.cfg.robot}b", port), tmp_path / "other.toml")
    proc = _rtdom("run", "--config", str(other), "--seconds", "5")
    assert proc.returncode == 2, proc.stderr
    line = _one_line(proc)
    assert f"hub port {port} is already the hub of robot {dep.cfg.robot!r}" in line
    assert f"pid {dep.pid('daemon')}" in line
    assert dep.dead() == []


def test_demo_beside_a_running_deployment_refuses(dep: Deployment, tmp_path: Path) -> None:
    robot, port = dep.cfg.robot, dep.cfg.zenoh.hub_port
    cases = {
        "same robot": (_cfg(robot, free_tcp_port()), f"a deployment of robot {robot!r} is"),
        "same hub port": (_cfg(f"{robot}c", port), f"hub port {port} is the hub of the"),
    }
    for name, (cfg, expected) in cases.items():
        out = tmp_path / name.replace(" ", "_")
        path = _write(cfg, tmp_path / f"{out.name}.toml")
        proc = _rtdom("demo", "--config", str(path), "--seconds", "5", "--out", str(out))
        assert proc.returncode == 2, (name, proc.stdout, proc.stderr)
        line = _one_line(proc)
        assert line.startswith("rtdom demo: ") and expected in line, line
        assert not (out / "logs").exists()  # refused before starting anything
    assert dep.dead() == []


def _inject(sessions: list[zenoh.Session], key: str, dim: int, dep: Deployment) -> set[str]:
    """Valid, fresh features of the right dimension from every session at INJECT_HZ for
    INJECT_S; the daemon's hold reasons seen meanwhile."""
    pubs = [s.declare_publisher(key) for s in sessions]
    holds: set[str] = set()
    try:
        seq = 0
        end = time.monotonic() + INJECT_S
        while time.monotonic() < end:
            seq += 1
            msg = FeatureMsg(
                name=dep.cfg.perception.name,
                values=np.full(dim, 0.1),
                valid=True,
                reason="",
                seq=seq,
                stamp_ns=time.monotonic_ns(),
            ).encode()
            for pub in pubs:
                pub.put(msg)
            if seq % 10 == 0:
                holds.add(str(dep.status()["hold"]))
            time.sleep(1.0 / INJECT_HZ)
        holds.add(str(dep.status()["hold"]))
    finally:
        for pub in pubs:
            pub.undeclare()
    return holds


def test_only_the_deployments_users_command_it_or_feed_it_features(dep: Deployment) -> None:
    robot, port = dep.cfg.robot, dep.cfg.zenoh.hub_port
    strangers = [
        _raw_session(port),  # no credentials at all
        _raw_session(port, {"user": "client", "password": "not-the-password"}),
    ]
    goal = GoalRequest(GoalMode.SINGLE, np.zeros((1, 4)), 0.01, 0.0, dep.cfg.perception.name)
    try:
        for s in strangers:
            for key, payload in (
                (keys.goal(robot), goal.encode()),
                (keys.cmd(robot), CmdRequest(Command.STOP).encode()),
            ):
                answers = [r for r in s.get(key, payload=payload, timeout=2.0) if r.ok]
                assert answers == [], f"{key} answered a session without the deployment's users"
        # The deployment's client user (rtdom status) is answered, and the daemon still runs.
        status = _rtdom("status", "--config", str(dep.config_path), timeout=60.0)
        assert status.returncode == 0, status.stderr
        assert f"feature          {dep.cfg.perception.name}" in status.stdout, status.stdout

        # Features: with perception gone the daemon holds on stale features; what strangers
        # and the client user send keeps it there, what the perception user sends does not.
        perception = dep.children["perception"].proc
        perception.send_signal(signal.SIGKILL)
        perception.wait(timeout=10.0)
        deadline = time.monotonic() + 10.0
        while dep.status()["hold"] != "stale_features" and time.monotonic() < deadline:
            time.sleep(0.1)
        assert dep.status()["hold"] == "stale_features"
        dim = int(dep.status()["feature_dim"])
        key = keys.features(dep.cfg.perception.name, robot)
        holds = _inject([*strangers, dep.session], key, dim, dep)
        # Delivered, these valid fresh features would end the stale hold ("no_goal", or
        # "servo_down" while the servo's state looks late on a loaded machine).
        assert "stale_features" in holds and "no_goal" not in holds, holds
        from rtdom.runtime.identity import open_role_session
        from rtdom.transport.auth import Role

        own = open_role_session(dep.cfg, Role.PERCEPTION, create=False)
        try:
            holds = _inject([own], key, dim, dep)
        finally:
            own.close()
        assert "no_goal" in holds, holds  # fresh, valid features: only the goal is missing
    finally:
        for s in strangers:
            s.close()
