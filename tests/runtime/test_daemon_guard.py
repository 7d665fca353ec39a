"""The daemon's last-resort guard, with a real daemon: Zenoh hub, shared-memory targets.

The daemon runs (``Daemon.run``, its own thread, real Zenoh queries) with the package's
scripted servo link in its loop in place of the robot; the link's ``read`` then raises, a
driver bug the loop cannot know about. The daemon must not die holding the hub port: it
logs the traceback once, commands the servo's STOP every tick, answers queries in mode
``fault`` (goals and ``start`` refused with the reason), and a ``reset`` brings it back.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from rtdom.config import Config
from rtdom.runtime.daemon import Daemon
from rtdom.runtime.doubles import ScriptedServoLink
from rtdom.runtime.identity import open_role_session
from rtdom.runtime.sdnotify import SdNotify
from rtdom.transport import keys
from rtdom.transport.auth import Role
from rtdom.transport.channels import ServoCommand
from rtdom.transport.messages import CmdReply, CmdRequest, Command, GoalRequest
from rtdom.transport.session import free_tcp_port, request
from rtdom.vocabulary import GoalMode

#: Generous waits for a loaded machine [s]; conditions are polled, never slept for.
WAIT_S = 30.0


def _cfg() -> Config:
    cfg = Config()
    return dataclasses.replace(
        cfg,
        robot=f"guard{os.getpid() % 100000}",
        zenoh=cfg.zenoh.replace(hub_port=free_tcp_port()),
    )


@pytest.fixture()
def daemon() -> Iterator[tuple[Daemon, ScriptedServoLink, threading.Thread, list[int]]]:
    d = Daemon(_cfg(), run_dir=None)
    link = ScriptedServoLink(time.monotonic_ns)
    d.loop.link = link  # the servo (the robot) is the double; Zenoh and the loop are real
    codes: list[int] = []
    thread = threading.Thread(
        target=lambda: codes.append(d.run(seconds=300.0, notify=SdNotify({}))), daemon=True
    )
    thread.start()
    try:
        yield d, link, thread, codes
    finally:
        d.stop_requested.set()
        thread.join(WAIT_S)


def _until(cond: object, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        if cond():  # type: ignore[operator]
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def test_an_exception_in_a_tick_stops_the_arms_and_the_daemon_keeps_answering(
    daemon: tuple[Daemon, ScriptedServoLink, threading.Thread, list[int]],
    caplog: pytest.LogCaptureFixture,
) -> None:
    d, link, thread, codes = daemon
    robot = d.cfg.robot
    _until(lambda: d.loop.started and d.loop.ticks > 3, "the loop to start on the servo double")
    caplog.set_level(logging.ERROR, logger="rtdom.daemon")
    link.raise_on_read = RuntimeError("driver bug")
    session = open_role_session(d.cfg, Role.CLIENT, create=False)
    try:

        def status() -> CmdReply:
            return request(session, keys.cmd(robot), CmdRequest(Command.STATUS), timeout_s=10.0)

        _until(lambda: status().status["mode"] == "fault", "mode fault")
        assert thread.is_alive()  # the loop thread did not die of it
        reply = status()
        assert "internal error" in reply.reason and "RuntimeError: driver bug" in reply.reason
        assert "rtdom cmd reset" in reply.reason
        # The servo is told to stop, tick after tick (the loop's own writes have stopped).
        n = len(link.writes)
        _until(lambda: len(link.writes) > n + 3, "STOP writes while latched")
        assert all(cmd is ServoCommand.STOP for _, cmd in link.writes[n - 1 :])
        ticks = d.loop.ticks
        _until(lambda: len(link.writes) > n + 6, "more STOP writes")
        assert d.loop.ticks == ticks  # the loop itself is not run while latched
        # Goals and start are refused with the reason; the goal was cancelled.
        goal = GoalRequest(
            GoalMode.SINGLE, np.zeros((1, d.feature_dim)), 0.01, 0.0, d.cfg.perception.name
        )
        g = request(session, keys.goal(robot), goal, timeout_s=10.0)
        assert not g.accepted and "rtdom cmd reset" in g.reason
        s = request(session, keys.cmd(robot), CmdRequest(Command.START), timeout_s=10.0)
        assert not s.ok and "internal error" in s.reason
        # Logged once, with the traceback, however many ticks raised meanwhile.
        _until(lambda: d.internal_errors >= 3, "the error to repeat (the latched tick reads)")
        logged = [r for r in caplog.records if r.name == "rtdom.daemon" and r.exc_info]
        assert len(logged) == 1 and "driver bug" in str(logged[0].exc_info[1])
        # Reset clears the latch; the loop runs again on a servo that works.
        link.raise_on_read = None
        r = request(session, keys.cmd(robot), CmdRequest(Command.RESET), timeout_s=10.0)
        assert r.ok
        _until(lambda: status().status["mode"] != "fault", "the fault to clear")
        assert d.internal_fault is None and d.loop.ticks > ticks
        g = request(session, keys.goal(robot), goal, timeout_s=10.0)
        assert g.accepted, g.reason
    finally:
        session.close()
    d.stop_requested.set()
    thread.join(WAIT_S)
    assert codes == [0]  # and it still stops cleanly
