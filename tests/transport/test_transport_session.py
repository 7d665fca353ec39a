"""Real Zenoh sessions on loopback (multicast off): latest-value subscribers, publishers,
queryables answered by the owner thread, the client request, and shared-memory frames."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import threading
import time
from typing import Any

import numpy as np
import pytest
import zenoh

from rtdom.transport import keys
from rtdom.transport.auth import Role
from rtdom.transport.base import MessageError, RequestTimeout, TransportError
from rtdom.transport.config import ZenohConfig
from rtdom.transport.messages import (
    CmdReply,
    CmdRequest,
    Command,
    FeatureMsg,
    GoalReply,
    GoalRequest,
    RgbdFrameMsg,
    StateMsg,
)
from rtdom.transport.session import (
    HAVE_SHM,
    FramePublisher,
    LatestValue,
    MsgPublisher,
    Received,
    RequestServer,
    free_tcp_port,
    open_session,
    request,
)
from rtdom.transport.testing import (
    loopback_auth,
    loopback_sessions,
    sample_frame,
    sample_messages,
    wait_until,
)
from rtdom.vocabulary import GoalMode

TIMEOUT_S = 5.0  # generous: CI machines are slow and shared; tests pass long before it
GOAL = GoalRequest(GoalMode.SINGLE, np.array([[0.1, 0.2, 0.3]]), 0.01, 10.0, "centroid")


def _feature(seq: int) -> FeatureMsg:
    return FeatureMsg("centroid", np.full(3, float(seq)), True, "", seq, time.monotonic_ns())


def _put_once(pub: MsgPublisher | FramePublisher, msg: Any, sub: LatestValue[Any]) -> None:
    """Put ``msg`` exactly once, after the route to ``sub`` is known, and wait for it."""
    assert wait_until(lambda: pub.matching, TIMEOUT_S)
    before = sub.arrivals
    assert pub.put(msg)
    assert wait_until(lambda: sub.arrivals == before + 1, TIMEOUT_S)


class CountingFeature(FeatureMsg):
    """FeatureMsg whose decode calls are counted (to show the callback does not decode)."""

    decodes = 0

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview) -> CountingFeature:
        cls.decodes += 1
        return super().decode(data)


def test_two_sessions_find_each_other_with_multicast_off() -> None:
    with loopback_sessions(2) as (hub, peer):
        assert hub.info.peers_zid() and peer.info.peers_zid()
        with (
            LatestValue(hub, keys.features("centroid"), FeatureMsg) as sub,
            MsgPublisher(peer, keys.features("centroid")) as pub,
        ):
            _put_once(pub, _feature(5), sub)
            got = sub.take()
            assert got is not None and got.msg.seq == 5 and got.msg.values.tolist() == [5.0] * 3


def test_unconnected_default_sessions_do_not_see_each_other() -> None:
    a, b = (
        open_session(ZenohConfig(), loopback_auth()),
        open_session(ZenohConfig(), loopback_auth()),
    )
    try:
        sub = LatestValue(a, keys.state(), StateMsg)
        for _ in range(20):
            b.put(keys.state(), b"x")
            time.sleep(0.005)
        assert sub.arrivals == 0 and not a.info.peers_zid()
    finally:
        a.close()
        b.close()


def test_peers_of_one_hub_reach_each_other_through_gossip() -> None:
    with (
        loopback_sessions(3) as (_hub, perception, daemon),
        LatestValue(daemon, keys.features("centroid"), FeatureMsg) as sub,
        MsgPublisher(perception, keys.features("centroid")) as pub,
    ):
        _put_once(pub, _feature(1), sub)  # perception → daemon without passing the hub
        assert sub.take() is not None


def test_latest_value_keeps_only_the_newest_and_decodes_in_the_consumer() -> None:
    with loopback_sessions(2) as (hub, peer):
        CountingFeature.decodes = 0
        sub = LatestValue(hub, keys.features("centroid"), CountingFeature)
        pub = MsgPublisher(peer, keys.features("centroid"))
        assert wait_until(lambda: pub.matching, TIMEOUT_S)  # route known: no put is lost
        # One put at a time: the publisher drops under congestion (by design), so a burst of
        # twenty on a loaded machine may lose some; paced, every one arrives.
        for seq in range(1, 21):
            assert pub.put(_feature(seq))
            assert wait_until(lambda n=seq: sub.arrivals == n, TIMEOUT_S)
        assert CountingFeature.decodes == 0  # twenty arrivals, nothing decoded yet
        got = sub.take()
        assert got is not None and got.msg.seq == 20 and got.count == sub.arrivals
        assert CountingFeature.decodes == 1
        assert got.recv_ns <= time.monotonic_ns()
        assert sub.take() is None  # nothing new since
        peeked = sub.peek()
        assert peeked is not None and peeked.msg.seq == 20
        assert CountingFeature.decodes == 1  # peek reuses the decoded value
        sub.close()
        pub.close()


def test_undecodable_payloads_are_counted_not_raised() -> None:
    with loopback_sessions(2) as (hub, peer):
        key = keys.features("centroid")
        sub = LatestValue(hub, key, FeatureMsg)
        raw = peer.declare_publisher(key)
        assert wait_until(lambda: raw.matching_status.matching, TIMEOUT_S)  # type: ignore[attr-defined]
        raw.put(b"\x93garbage")
        assert wait_until(lambda: sub.arrivals == 1, TIMEOUT_S)
        assert sub.take() is None
        assert sub.decode_errors == 1 and sub.last_error.startswith("message:")
        assert sub.peek() is None and sub.decode_errors == 1  # counted once per payload
        with pytest.raises(MessageError):
            sub.peek(raise_errors=True)
        raw.put(_feature(9).encode())
        assert wait_until(lambda: sub.arrivals == 2, TIMEOUT_S)
        got = sub.take(raise_errors=True)
        assert got is not None and got.msg.seq == 9 and sub.decode_errors == 1
        raw.undeclare()
        sub.close()


def test_subscriber_in_another_process_receives_state(tmp_path: Any) -> None:
    state = next(m for m in sample_messages(np.random.default_rng(3)) if isinstance(m, StateMsg))
    script = textwrap.dedent(
        """
        import json, sys
        from rtdom.transport import keys
        from rtdom.transport.auth import DeploymentUsers, Role, SessionAuth
        from rtdom.transport.config import ZenohConfig
        from rtdom.transport.messages import StateMsg
        from rtdom.transport.session import LatestValue, open_session
        auth = SessionAuth(Role.CLIENT, DeploymentUsers.load(sys.argv[2]))
        session = open_session(ZenohConfig.connecting_to(int(sys.argv[1])), auth)
        sub = LatestValue(session, keys.state(), StateMsg)
        print("ready", flush=True)
        if not sub.wait(20.0):
            sys.exit(3)
        got = sub.take(raise_errors=True)
        print(json.dumps({"seq": got.msg.seq, "mode": got.msg.mode.value,
                          "left_q_rad": got.msg.left_q_rad.tolist(),
                          "misses": dict(got.msg.loop.deadline_misses)}), flush=True)
        session.close()
        """
    )
    port = free_tcp_port()
    auth = loopback_auth(Role.DAEMON)  # the daemon's user, as the state's publisher
    hub = open_session(ZenohConfig.listening_on(port), auth)
    proc = subprocess.Popen(
        [sys.executable, "-c", script, str(port), str(auth.users.path)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        pub = MsgPublisher(hub, keys.state())
        assert wait_until(lambda: pub.put(state) and proc.poll() is not None, 20.0)
        out = json.loads(proc.stdout.read())
        assert proc.returncode == 0
        assert out["seq"] == state.seq and out["mode"] == "running"
        assert out["left_q_rad"] == state.left_q_rad.tolist()
        assert out["misses"] == {"act": 2, "ik": 0}
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(5)
        hub.close()


# ------------------------------------------------------------------- queries (goal / cmd)


def _serve(
    server: RequestServer[Any, Any], handler: Any, stop: threading.Event
) -> threading.Thread:
    def run() -> None:
        while not stop.is_set():
            server.poll(handler, timeout_s=0.02)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def test_goal_request_is_answered_by_the_owner_thread() -> None:
    seen: list[tuple[GoalRequest, str]] = []

    def handler(req: GoalRequest) -> GoalReply:
        seen.append((req, threading.current_thread().name))
        return GoalReply(True, "", 7)

    with loopback_sessions(2) as (daemon, client):
        server = RequestServer(daemon, keys.goal(), GoalRequest, GoalReply)
        stop = threading.Event()
        thread = _serve(server, handler, stop)
        thread.name = "owner"
        try:
            reply = request(client, keys.goal(), GOAL, timeout_s=TIMEOUT_S)
        finally:
            stop.set()
            thread.join(5)
            server.close()
        assert isinstance(reply, GoalReply) and reply.accepted and reply.goal_id == 7
        assert len(seen) == 1 and seen[0][1] == "owner"
        assert seen[0][0].targets.tolist() == [[0.1, 0.2, 0.3]]


def test_cmd_request_round_trip_with_status() -> None:
    def handler(req: CmdRequest) -> CmdReply:
        return CmdReply(True, "", {"mode": "idle", "command": req.command.value})

    with loopback_sessions(2) as (daemon, client):
        server = RequestServer(daemon, keys.cmd(), CmdRequest, CmdReply)
        stop = threading.Event()
        thread = _serve(server, handler, stop)
        try:
            reply = request(client, keys.cmd(), CmdRequest(Command.STATUS), timeout_s=TIMEOUT_S)
        finally:
            stop.set()
            thread.join(5)
            server.close()
        assert reply.ok and dict(reply.status) == {"mode": "idle", "command": "status"}


def _raw_query(session: zenoh.Session, key: str, payload: bytes | None) -> bytes:
    """Send raw bytes as a query (what a broken or foreign client would do)."""
    for reply in session.get(key, payload=payload, timeout=TIMEOUT_S):
        assert reply.ok is not None
        return reply.ok.payload.to_bytes()
    raise AssertionError("no reply")


def test_malformed_requests_are_rejected_with_the_reason() -> None:
    with loopback_sessions(2) as (daemon, client):
        server = RequestServer(daemon, keys.goal(), GoalRequest, GoalReply)
        stop = threading.Event()
        thread = _serve(server, lambda req: GoalReply(True, "", 1), stop)
        try:
            querier = client.declare_querier(keys.goal())
            assert wait_until(lambda: querier.matching_status.matching, TIMEOUT_S)  # type: ignore[attr-defined]
            garbage = GoalReply.decode(_raw_query(client, keys.goal(), b"\xc1\xc1"))
            wrong = GoalReply.decode(
                _raw_query(client, keys.goal(), CmdRequest(Command.STOP).encode())
            )
            empty = GoalReply.decode(_raw_query(client, keys.goal(), None))
        finally:
            stop.set()
            thread.join(5)
            server.close()
        assert not garbage.accepted and garbage.reason.startswith("malformed request: message:")
        assert not wrong.accepted and "GoalRequest.type" in wrong.reason
        assert not empty.accepted and "no payload" in empty.reason
        assert server.malformed == 3


def test_full_queue_answers_busy_without_waiting_for_the_owner() -> None:
    with loopback_sessions(2) as (daemon, client):
        server = RequestServer(daemon, keys.goal(), GoalRequest, GoalReply, capacity=2)
        replies: list[GoalReply] = []
        waiting = [
            threading.Thread(
                target=lambda: replies.append(request(client, keys.goal(), GOAL, TIMEOUT_S))
            )
            for _ in range(2)
        ]
        for t in waiting:
            t.start()
        assert wait_until(lambda: server.pending == 2, TIMEOUT_S)
        busy = request(
            client, keys.goal(), GOAL, timeout_s=TIMEOUT_S
        )  # nobody polls: still answered
        assert not busy.accepted and busy.reason.startswith("busy:")
        assert server.busy_replies == 1
        ids = iter(range(1, 10))
        assert server.poll(lambda req: GoalReply(True, "", next(ids))) == 2
        for t in waiting:
            t.join(TIMEOUT_S)
        assert sorted(r.goal_id for r in replies) == [1, 2]
        server.close()


def test_handler_exception_is_reported_to_the_client_and_raised_in_the_owner() -> None:
    def broken(req: GoalRequest) -> GoalReply:
        raise RuntimeError("controller not ready")

    with loopback_sessions(2) as (daemon, client):
        server = RequestServer(daemon, keys.goal(), GoalRequest, GoalReply)
        replies: list[GoalReply] = []
        t = threading.Thread(
            target=lambda: replies.append(request(client, keys.goal(), GOAL, TIMEOUT_S))
        )
        t.start()
        assert wait_until(lambda: server.pending == 1, TIMEOUT_S)
        with pytest.raises(RuntimeError, match="controller not ready"):
            server.poll(broken)
        t.join(TIMEOUT_S)
        assert replies and not replies[0].accepted
        assert replies[0].reason == "internal error: RuntimeError: controller not ready"
        server.close()


def test_request_without_a_queryable_times_out_with_a_hint() -> None:
    with loopback_sessions(2) as (_daemon, client):
        t0 = time.monotonic()
        with pytest.raises(RequestTimeout, match=r"nothing answers there"):
            request(client, keys.goal(), GOAL, timeout_s=0.2)
        assert time.monotonic() - t0 < TIMEOUT_S


def test_request_to_an_owner_that_never_polls_times_out_and_close_rejects_the_rest() -> None:
    with loopback_sessions(2) as (daemon, client):
        server = RequestServer(daemon, keys.cmd(), CmdRequest, CmdReply)
        with pytest.raises(RequestTimeout, match=r"no reply within 0.3 s"):
            request(client, keys.cmd(), CmdRequest(Command.START), timeout_s=0.3)
        assert server.pending == 1
        server.close()
        assert server.pending == 0


def test_request_server_checks_its_types() -> None:
    with loopback_sessions(1) as (session,):
        with pytest.raises(ValueError, match=r"GoalRequest is answered by GoalReply"):
            RequestServer(session, keys.goal(), GoalRequest, CmdReply)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match=r"capacity"):
            RequestServer(session, keys.goal(), GoalRequest, GoalReply, capacity=0)


def test_listen_port_already_taken_is_a_transport_error() -> None:
    port = free_tcp_port()
    first = open_session(ZenohConfig.listening_on(port), loopback_auth())
    try:
        with pytest.raises(TransportError, match=r"cannot open Zenoh session"):
            open_session(ZenohConfig.listening_on(port), loopback_auth())
    finally:
        first.close()


# ------------------------------------------------------------------------ camera frames


@pytest.mark.skipif(not HAVE_SHM, reason="zenoh built without shared memory")
def test_frame_round_trips_through_shared_memory() -> None:
    frame = sample_frame(np.random.default_rng(5), height_px=48, width_px=64)
    with loopback_sessions(2) as (camera_side, perception_side):
        key = keys.camera_rgbd()
        is_shm: list[bool] = []
        raw = perception_side.declare_subscriber(
            key, lambda s: is_shm.append(s.payload.as_shm() is not None)
        )
        sub = LatestValue(perception_side, key, RgbdFrameMsg)
        pub = FramePublisher(camera_side, key, pool_bytes=1 << 20)
        assert pub.shm_enabled
        _put_once(pub, frame, sub)
        got = sub.take(raise_errors=True)
        assert got is not None
        assert np.array_equal(got.msg.rgb, frame.rgb) and np.array_equal(
            got.msg.depth_m, frame.depth_m
        )
        assert np.array_equal(got.msg.T_world_camera, frame.T_world_camera)
        assert got.msg.intrinsics == frame.intrinsics and got.msg.seq == frame.seq
        assert pub.shm_puts == 1 and pub.plain_puts == 0
        assert wait_until(lambda: bool(is_shm), TIMEOUT_S) and all(is_shm)
        raw.undeclare()
        sub.close()
        pub.close()


def test_frame_falls_back_to_a_plain_put() -> None:
    frame = sample_frame(np.random.default_rng(6), height_px=240, width_px=320)  # ~0.5 MB
    with loopback_sessions(2) as (camera_side, perception_side):
        key = keys.camera_rgbd()
        sub = LatestValue(perception_side, key, RgbdFrameMsg)
        no_shm = FramePublisher(camera_side, key, use_shm=False)
        assert not no_shm.shm_enabled
        _put_once(no_shm, frame, sub)
        assert no_shm.plain_puts == 1 and no_shm.shm_puts == 0
        got = sub.take(raise_errors=True)
        assert got is not None and np.array_equal(got.msg.rgb, frame.rgb)
        no_shm.close()
        if HAVE_SHM:  # a pool too small for one frame: every put falls back, none is lost
            tiny = FramePublisher(camera_side, key, pool_bytes=64 << 10)
            _put_once(tiny, frame, sub)
            assert tiny.plain_puts == 1 and tiny.shm_puts == 0
            assert "exhausted" in tiny.shm_error
            tiny.close()
        sub.close()


def test_publisher_put_reports_failure_instead_of_raising() -> None:
    session = open_session(ZenohConfig(), loopback_auth())
    pub = MsgPublisher(session, keys.state())
    session.close()
    assert pub.put(_feature(1)) is False
    assert pub.errors == 1 and pub.last_error


class _SleepCounter:
    """Counts ``time.sleep`` calls made by the thread that created it (a probe for polling;
    the sleep itself still happens)."""

    def __init__(self, real: Any) -> None:
        self.real = real
        self.thread = threading.get_ident()
        self.calls = 0

    def __call__(self, s: float) -> None:
        if threading.get_ident() == self.thread:
            self.calls += 1
        self.real(s)


def test_wait_is_woken_by_the_callback_not_by_polling(monkeypatch: pytest.MonkeyPatch) -> None:
    with (
        loopback_sessions(2) as (hub, peer),
        LatestValue(hub, keys.features("centroid"), FeatureMsg) as sub,
        MsgPublisher(peer, keys.features("centroid")) as pub,
    ):
        assert wait_until(lambda: pub.matching, TIMEOUT_S)
        sleeps = _SleepCounter(time.sleep)
        monkeypatch.setattr(time, "sleep", sleeps)
        assert not sub.wait(0.05)  # nothing stored: the timeout ends the wait
        putter = threading.Timer(0.05, lambda: pub.put(_feature(3)))
        putter.start()
        try:
            assert sub.wait(TIMEOUT_S)  # the callback's notify ends it
        finally:
            putter.join()
        got = sub.take()
        assert got is not None and got.msg.seq == 3
        assert sub.wait(0.0) is False  # taken: nothing new
        assert sleeps.calls == 0, "wait polled with sleeps instead of blocking on a wake-up"


class _StalledSample:
    """A Zenoh sample whose payload read blocks until released: the stand-in for a callback
    thread that the scheduler stopped in the middle of storing a payload (a normal-priority
    thread losing its core to other work while the loop thread, at SCHED_FIFO, wants the
    newest value)."""

    def __init__(self, payload: zenoh.ZBytes) -> None:
        self._payload = payload
        self.entered = threading.Event()
        self.release = threading.Event()

    @property
    def payload(self) -> zenoh.ZBytes:
        self.entered.set()
        self.release.wait(TIMEOUT_S)
        return self._payload


def test_the_consumer_never_waits_for_a_callback_stalled_mid_store() -> None:
    # The daemon's loop thread reads the newest feature every tick; with a lock shared with the
    # callback it waited as long as the stalled callback held it (a traced deadline miss).
    with loopback_sessions(1) as (hub,), LatestValue(hub, keys.features("c"), FeatureMsg) as sub:
        sub._on_sample(_StalledSample(zenoh.ZBytes(_feature(1).encode())))  # type: ignore[arg-type]
        first = sub.take()
        assert first is not None and first.msg.seq == 1
        stalled = _StalledSample(zenoh.ZBytes(_feature(2).encode()))
        storing = threading.Thread(target=sub._on_sample, args=(stalled,))  # type: ignore[arg-type]
        stalled.release.clear()
        storing.start()
        try:
            assert stalled.entered.wait(TIMEOUT_S)
            done: list[object] = []

            def consume() -> None:
                done.append(sub.take())
                done.append(sub.peek())
                done.append(sub.wait(0.01))

            consumer = threading.Thread(target=consume)
            consumer.start()
            consumer.join(2.0)
            # The consumer returned while the callback is still stalled: nothing new yet.
            assert not consumer.is_alive(), "the consumer waited for the stalled callback"
            assert done[0] is None and done[2] is False
            assert isinstance(done[1], Received) and done[1].msg.seq == 1
        finally:
            stalled.release.set()
            storing.join(TIMEOUT_S)
        assert sub.wait(TIMEOUT_S)  # the store, once done, wakes the consumer
        got = sub.take()
        assert got is not None and got.msg.seq == 2
