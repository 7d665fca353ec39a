"""sd_notify client against a real AF_UNIX datagram socket (path and abstract namespace)."""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

from rtdom.runtime.sdnotify import SdNotify


@pytest.fixture
def listener(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(2.0)
    yield sock, path
    sock.close()


def recv(sock: socket.socket) -> str:
    return sock.recv(4096).decode()


def test_no_notify_socket_is_a_no_op() -> None:
    n = SdNotify(environ={})
    assert not n.enabled
    assert not n.ready() and not n.watchdog() and not n.stopping() and not n.status("x")
    assert n.watchdog_interval_s() is None
    assert not n.watchdog_if_due(0)


def test_messages_reach_a_filesystem_socket(listener: tuple[socket.socket, str]) -> None:
    sock, path = listener
    n = SdNotify(environ={"NOTIFY_SOCKET": path})
    assert n.enabled
    assert n.ready()
    assert recv(sock) == "READY=1"
    assert n.ready(status="running at 30 Hz")
    assert recv(sock) == "READY=1\nSTATUS=running at 30 Hz"
    assert n.watchdog()
    assert recv(sock) == "WATCHDOG=1"
    assert n.status("two\nlines")
    assert recv(sock) == "STATUS=two lines"  # a newline would start a new assignment
    assert n.stopping()
    assert recv(sock) == "STOPPING=1"
    n.close()


def test_abstract_namespace_address() -> None:
    name = f"rtdom-test-notify-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    try:
        n = SdNotify(environ={"NOTIFY_SOCKET": "@" + name})
        assert n.ready()
        assert recv(sock) == "READY=1"
        n.close()
    finally:
        sock.close()


def test_watchdog_interval_from_the_environment() -> None:
    assert SdNotify(environ={"WATCHDOG_USEC": "500000"}).watchdog_interval_s() == 0.5
    mine = {"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}
    assert SdNotify(environ=mine).watchdog_interval_s() == 2.0
    other = {"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid() + 1)}
    assert SdNotify(environ=other).watchdog_interval_s() is None
    assert SdNotify(environ={"WATCHDOG_USEC": "soon"}).watchdog_interval_s() is None
    assert SdNotify(environ={"WATCHDOG_USEC": "0"}).watchdog_interval_s() is None


def test_watchdog_pings_at_half_the_interval(listener: tuple[socket.socket, str]) -> None:
    sock, path = listener
    n = SdNotify(environ={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000"})
    ms = 1_000_000
    sent = [n.watchdog_if_due(t * ms) for t in (0, 100, 499, 500, 700, 1001)]
    assert sent == [True, False, False, True, False, True]
    assert [recv(sock) for _ in range(3)] == ["WATCHDOG=1"] * 3
    n.close()


def test_send_failure_returns_false_and_warns_once(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    n = SdNotify(environ={"NOTIFY_SOCKET": str(tmp_path / "nobody-listens.sock")})
    with caplog.at_level(logging.WARNING, logger="rtdom.runtime.sdnotify"):
        assert not n.ready()
        assert not n.watchdog()
    assert len([r for r in caplog.records if "sd_notify" in r.getMessage()]) == 1
    n.close()
