"""Deployment identity in one process: role locks, the hub lock, the look that refuses a demo,
and where each process finds its Zenoh users (rtdom.runtime.identity)."""

from __future__ import annotations

import dataclasses
import os
import socket
import threading
import uuid
from pathlib import Path

import pytest

from rtdom.config import Config
from rtdom.runtime.identity import (
    DeploymentConflict,
    ProcessRole,
    claim,
    hub_owner,
    open_role_session,
    robot_processes,
    running,
    session_auth,
)
from rtdom.transport.auth import USERS_FILE, CredentialsMissing, Role, runtime_dir
from rtdom.transport.session import free_tcp_port
from rtdom.transport.testing import wait_until


def _cfg(robot: str | None = None, port: int | None = None, **zenoh: object) -> Config:
    cfg = Config()
    return dataclasses.replace(
        cfg,
        robot=robot or f"id{os.getpid()}{uuid.uuid4().hex[:6]}",
        zenoh=cfg.zenoh.replace(hub_port=port if port is not None else free_tcp_port(), **zenoh),
    )


def test_a_second_process_of_a_role_is_refused_with_the_running_one() -> None:
    cfg = _cfg()
    with claim(cfg, ProcessRole.SERVO) as first:
        assert first.held
        with pytest.raises(DeploymentConflict) as info:
            claim(cfg, ProcessRole.SERVO)
        line = str(info.value)
        assert "\n" not in line
        assert f"robot {cfg.robot!r} already has a servo on this host (pid {os.getpid()}" in line
        assert "leaves it and its shared-memory channels alone" in line
        with claim(cfg, ProcessRole.SIM):  # another role of the same robot is fine
            held = {r for r, _ in robot_processes(cfg.robot)}
            assert held == {ProcessRole.SERVO, ProcessRole.SIM}
    with claim(cfg, ProcessRole.SERVO):  # released: a restart claims it again
        pass
    assert robot_processes(cfg.robot) == []


def test_a_daemon_holds_its_robot_and_its_hub_port() -> None:
    cfg = _cfg()
    with claim(cfg, ProcessRole.DAEMON):
        owner = hub_owner(cfg.zenoh.hub_port)
        assert owner is not None and owner.robot == cfg.robot and owner.pid == os.getpid()
        other_robot = _cfg(port=cfg.zenoh.hub_port)
        with pytest.raises(
            DeploymentConflict,
            match=rf"hub port {cfg.zenoh.hub_port} is already the hub of robot {cfg.robot!r}",
        ):
            claim(other_robot, ProcessRole.DAEMON)
        assert robot_processes(other_robot.robot) == []  # it let go of its robot lock too
        other_port = dataclasses.replace(cfg, zenoh=cfg.zenoh.replace(hub_port=free_tcp_port()))
        with pytest.raises(DeploymentConflict, match=r"already has a daemon"):
            claim(other_port, ProcessRole.DAEMON)
    assert hub_owner(cfg.zenoh.hub_port) is None


def test_running_names_what_a_new_deployment_would_collide_with() -> None:
    cfg = _cfg()
    assert running(cfg) is None
    with claim(cfg, ProcessRole.DAEMON), claim(cfg, ProcessRole.SERVO):
        why = running(cfg)
        assert why is not None and why.startswith(f"a deployment of robot {cfg.robot!r} is already")
        assert "daemon pid" in why and "servo pid" in why
        why = running(_cfg(port=cfg.zenoh.hub_port))
        assert why is not None and f"hub port {cfg.zenoh.hub_port} is the hub" in why
    with socket.socket() as s:  # another program on the hub port
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        why = running(_cfg(port=port))
        assert why == f"hub port {port} (tcp/127.0.0.1:{port}) is in use by another program"


def test_a_look_never_makes_a_starting_process_fail() -> None:
    cfg = _cfg()
    stop = threading.Event()

    def look() -> None:
        while not stop.is_set():
            running(cfg)

    lookers = [threading.Thread(target=look) for _ in range(2)]
    for t in lookers:
        t.start()
    try:
        for _ in range(50):
            claim(cfg, ProcessRole.DAEMON).release()
    finally:
        stop.set()
        for t in lookers:
            t.join()


def test_removing_lock_files_on_release_never_lets_two_holders_in() -> None:
    cfg = _cfg()
    path = runtime_dir(cfg.robot) / "servo.lock"
    holders, most = [0], [0]
    guard = threading.Lock()

    def contend() -> None:
        for _ in range(200):
            try:
                c = claim(cfg, ProcessRole.SERVO)
            except DeploymentConflict:
                continue
            with guard:
                holders[0] += 1
                most[0] = max(most[0], holders[0])
            with guard:
                holders[0] -= 1
            c.release()

    threads = [threading.Thread(target=contend) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert most[0] == 1
    assert not path.exists()  # the last holder removed it


def test_the_deployment_makes_its_users_file_and_clients_only_read_it(tmp_path: Path) -> None:
    cfg = _cfg()
    with pytest.raises(CredentialsMissing, match=rf"no Zenoh users for robot {cfg.robot!r}"):
        session_auth(cfg, Role.CLIENT, create=False)
    made = session_auth(cfg, Role.SIM, create=True)
    assert made is not None and made.users.path == runtime_dir(cfg.robot) / USERS_FILE
    client = session_auth(cfg, Role.CLIENT, create=False)
    assert client is not None and client.users.passwords == made.users.passwords
    # An explicit folder (the robot PC) is never made on the fly.
    explicit = _cfg(credentials_dir=str(tmp_path / "etc"))
    with pytest.raises(CredentialsMissing, match=r"rtdom credentials init"):
        session_auth(explicit, Role.DAEMON, create=True)
    assert session_auth(_cfg(access_control=False), Role.CLIENT, create=False) is None


def test_a_client_session_of_the_deployment_reaches_its_daemon_session() -> None:
    cfg = _cfg()
    with claim(cfg, ProcessRole.DAEMON):
        daemon = open_role_session(cfg, Role.DAEMON)  # makes the users file
        client = open_role_session(cfg, Role.CLIENT, create=False)
        try:
            assert wait_until(lambda: bool(list(client.info.peers_zid())), 5.0)
        finally:
            client.close()
            daemon.close()
