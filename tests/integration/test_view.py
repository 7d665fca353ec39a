"""``rtdom view`` against a real daemon: a Foxglove WebSocket client subscribes to the state
topic and receives the daemon's state messages as JSON, through the deployment's access
control (the viewer is its client user)."""

from __future__ import annotations

import dataclasses
import json
import os
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from websockets.sync.client import connect

from rtdom.config import Config
from rtdom.runtime.supervisor import Deployment
from rtdom.transport.base import RequestTimeout, TransportError
from rtdom.transport.messages import Command
from rtdom.transport.session import free_tcp_port
from rtdom.transport.testing import wait_until

pytestmark = pytest.mark.slow

#: The subprotocol foxglove-sdk 0.30 serves (Foxglove's WebSocket protocol).
SUBPROTOCOL = "foxglove.sdk.v1"
#: Foxglove WebSocket protocol: the server's binary "message data" opcode.
MESSAGE_DATA = 0x01
#: Start-up of a daemon on a loaded 2-core machine (imports, IK model) [s].
START_WITHIN_S = 30.0


@pytest.fixture()
def daemon(tmp_path: Path) -> Iterator[Deployment]:
    cfg = Config()
    cfg = dataclasses.replace(
        cfg, robot=f"view{os.getpid() % 100000}", zenoh=cfg.zenoh.replace(hub_port=free_tcp_port())
    )
    dep = Deployment(cfg, tmp_path, processes=("daemon",))
    try:
        dep.start()

        def answers() -> bool:
            try:
                return dep.command(Command.STATUS, timeout_s=1.0).ok
            except (RequestTimeout, TransportError):
                return False

        assert wait_until(answers, START_WITHIN_S), (dep.logs / "daemon.log").read_text()
        yield dep
    finally:
        dep.close()


def test_a_websocket_client_receives_the_state_topic(daemon: Deployment) -> None:
    port = free_tcp_port()
    argv = [sys.executable, "-m", "rtdom.cli", "view", "--config", str(daemon.config_path)]
    view = subprocess.Popen(
        [*argv, "--port", str(port), "--seconds", "25"], stdout=subprocess.PIPE, text=True
    )
    try:
        assert view.stdout is not None
        line = view.stdout.readline()  # printed once the server listens
        assert f"ws://127.0.0.1:{port}" in line, line
        topic = f"/rtdom/{daemon.cfg.robot}/state"
        with connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL]) as ws:
            channel = None
            deadline = time.monotonic() + 10.0
            while channel is None and time.monotonic() < deadline:
                frame = ws.recv(timeout=10.0)
                if isinstance(frame, str):
                    doc = json.loads(frame)
                    if doc.get("op") == "advertise":
                        for ch in doc["channels"]:
                            if ch["topic"] == topic:
                                channel = ch
            assert channel is not None, f"{topic} was not advertised"
            assert channel["encoding"] == "json" and channel["schemaName"] == "rtdom.StateMsg"
            assert json.loads(channel["schema"])["properties"]["left_q_target_rad"]
            sub = {"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channel["id"]}]}
            ws.send(json.dumps(sub))
            states = []
            while len(states) < 3:
                frame = ws.recv(timeout=10.0)
                if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                    sub_id, _t_ns = struct.unpack_from("<IQ", frame, 1)
                    assert sub_id == 7
                    states.append(json.loads(frame[13:]))
        assert all(s["mode"] == "idle" and len(s["left_q_target_rad"]) == 7 for s in states)
        assert states[0]["seq"] < states[-1]["seq"]  # live: the ticks go on
    finally:
        view.terminate()
        view.wait(timeout=10.0)
