"""A real daemon's recording: every topic with its schema, counts that match the ticks, and
a file that still reads after SIGKILL (MCAP's chunks, no footer needed).

The daemon runs alone (no servo, no world: it holds for ``servo_down``, ticks at 30 Hz and
records); the test sends features as the deployment's perception user, and goals and
commands as its client, so every topic gets messages.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from rtdom.config import Config
from rtdom.runtime.identity import open_role_session
from rtdom.runtime.record_json import topics
from rtdom.runtime.recording import RECORDING_FILE, read_messages, read_run
from rtdom.runtime.supervisor import Deployment
from rtdom.transport import keys
from rtdom.transport.auth import Role
from rtdom.transport.base import RequestTimeout, TransportError
from rtdom.transport.messages import Command, FeatureMsg
from rtdom.transport.session import MsgPublisher, free_tcp_port
from rtdom.transport.testing import wait_until

pytestmark = pytest.mark.slow

#: Start-up of a daemon on a loaded 2-core machine (imports, IK model) [s].
START_WITHIN_S = 30.0
#: MCAP's magic, which ends a finished file (and only a finished one).
MAGIC = b"\x89MCAP0\r\n"


def _cfg(tag: str, chunk_kb: int = 64) -> Config:
    cfg = Config()
    return dataclasses.replace(
        cfg,
        robot=f"{tag}{os.getpid() % 100000}",
        zenoh=cfg.zenoh.replace(hub_port=free_tcp_port()),
        daemon=dataclasses.replace(cfg.daemon, record_chunk_kb=chunk_kb),
    )


@pytest.fixture()
def daemon_only(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Deployment]:
    chunk_kb = 4 if "sigkill" in request.node.name else 64
    dep = Deployment(_cfg("rec", chunk_kb), tmp_path, processes=("daemon",))
    try:
        dep.start()
        assert wait_until(lambda: _answers(dep), START_WITHIN_S), "the daemon did not answer"
        yield dep
    finally:
        dep.close()


def _answers(dep: Deployment) -> bool:
    assert not dep.dead(), (dep.logs / "daemon.log").read_text()
    try:
        return dep.command(Command.STATUS, timeout_s=1.0).ok
    except (RequestTimeout, TransportError):
        return False


def _send_features(dep: Deployment, n: int) -> list[int]:
    """``n`` valid feature messages, one every 50 ms (slower than the ticks, so the daemon
    takes each); their seq numbers."""
    dim = int(dep.status()["feature_dim"])
    session = open_role_session(dep.cfg, Role.PERCEPTION, create=False)
    pub = MsgPublisher(session, keys.features(dep.cfg.perception.name, dep.cfg.robot))
    seqs = list(range(1, n + 1))
    try:
        time.sleep(0.5)  # the daemon's subscriber matches the new publisher
        for seq in seqs:
            values = np.full(dim, 0.01 * seq)
            pub.put(
                FeatureMsg(
                    name=dep.cfg.perception.name,
                    values=values,
                    valid=True,
                    reason="",
                    seq=seq,
                    stamp_ns=time.monotonic_ns(),
                )
            )
            time.sleep(0.05)
    finally:
        pub.close()
        session.close()
    return seqs


def test_a_run_records_every_topic_with_its_schema_and_one_tick_row_per_tick(
    daemon_only: Deployment,
) -> None:
    dep = daemon_only
    sent = _send_features(dep, 20)
    refused = dep.send_goal(np.zeros(3), tolerance=0.01, timeout_s=1.0)  # wrong dimension
    assert not refused.accepted
    dep.command(Command.STATUS)
    daemon = dep.children["daemon"].proc
    daemon.send_signal(signal.SIGTERM)
    assert daemon.wait(timeout=30.0) == 0
    log = (dep.logs / "daemon.log").read_text()
    m = re.search(r"stopped after (\d+) ticks", log)
    assert m, log
    ticks = int(m.group(1))

    with open(dep.run_dir / RECORDING_FILE, "rb") as f:
        reader = make_reader(f)  # the mcap package's own reader, with the summary
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        counts = summary.statistics.channel_message_counts
        by_topic = {}
        for ch in summary.channels.values():
            schema = summary.schemas[ch.schema_id]  # every channel has its schema
            assert schema.encoding == "jsonschema" and ch.message_encoding == "json"
            assert json.loads(schema.data)["type"] == "object"
            by_topic[ch.topic] = counts.get(ch.id, 0)
        for _, _, msg in reader.iter_messages():
            json.loads(msg.data)  # every payload is JSON (no NaN)

    t = topics(dep.cfg.robot, dep.cfg.perception.name)
    assert set(by_topic) == set(t.values())
    assert by_topic[t["tick"]] == ticks > 30
    assert by_topic[t["state"]] == ticks  # one state message per tick
    assert 0 < by_topic[t["features"]] <= len(sent)
    assert by_topic[t["goal"]] == by_topic[t["goal_reply"]] == 1
    assert by_topic[t["cmd"]] == by_topic[t["cmd_reply"]] >= 2  # the fixture's and ours
    assert by_topic[t["events"]] == len(re.findall(r" event \w+: ", log))  # each one logged
    _, rows = read_run(dep.run_dir)
    assert np.array_equal(rows["tick"], np.arange(ticks))


def test_a_daemon_killed_with_sigkill_leaves_a_recording_that_reads_to_its_last_chunk(
    daemon_only: Deployment,
) -> None:
    dep = daemon_only
    assert wait_until(lambda: (s := dep.poll_state()) is not None and s.seq >= 90, 20.0)
    dep.children["daemon"].proc.send_signal(signal.SIGKILL)
    assert dep.children["daemon"].proc.wait(timeout=10.0) == -signal.SIGKILL
    path = dep.run_dir / RECORDING_FILE
    assert not path.read_bytes().endswith(MAGIC)  # no footer: the file was never finished
    header, rows = read_run(dep.run_dir)
    assert header["robot"] == dep.cfg.robot
    # 4 kB chunks hold a few ticks each: after 3 s most of the run is on disk, in order.
    assert rows.size >= 30
    assert np.array_equal(rows["tick"], np.arange(rows.size))
    states = [m for _, ch, m in read_messages(path) if ch.topic.endswith("/state")]
    assert len(states) >= 30
