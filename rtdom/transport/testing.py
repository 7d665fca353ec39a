"""Test and benchmark helpers the transport package ships (no mocks: real sessions).

- :func:`loopback_sessions`: N real Zenoh sessions on loopback that find each other with
  multicast scouting off (the first listens on a free port, the others connect to it).
- :func:`wait_until`: poll a condition with a deadline (Zenoh declarations propagate
  asynchronously, so a test waits for an effect instead of sleeping a fixed time).
- :func:`sample_messages`: one small valid instance of every message type.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator

import numpy as np
import zenoh

from rtdom.transport.base import Message, TransportError
from rtdom.transport.config import ZenohConfig
from rtdom.transport.messages import (
    CmdReply,
    CmdRequest,
    Command,
    DaemonMode,
    EventKind,
    EventMsg,
    FeatureMsg,
    GoalMode,
    GoalReply,
    GoalRequest,
    LoopStats,
    RgbdFrameMsg,
    StateMsg,
)
from rtdom.transport.session import free_tcp_port, open_session

__all__ = [
    "loopback_sessions",
    "open_loopback_hub",
    "wait_until",
    "sample_messages",
    "sample_frame",
]


def open_loopback_hub(attempts: int = 5) -> tuple[zenoh.Session, int]:
    """A session listening on a free loopback port, and the port. Retries with a new port if
    another process grabbed the chosen one first; TransportError after ``attempts``."""
    for _ in range(attempts):
        port = free_tcp_port()
        try:
            return open_session(ZenohConfig.listening_on(port)), port
        except TransportError:
            continue
    raise TransportError(f"no free loopback port after {attempts} attempts")


@contextlib.contextmanager
def loopback_sessions(n: int = 2, *, attempts: int = 5) -> Iterator[list[zenoh.Session]]:
    """``n`` connected sessions: ``[hub, peer, …]``; all are closed on exit.

    The hub listens on a free loopback port and every other session connects to it (and
    listens on its own ephemeral port, so peers mesh through gossip). Retries with a new
    port if another process grabbed the chosen one first.
    """
    if n < 1:
        raise ValueError(f"n: must be >= 1 (got {n})")
    hub, port = open_loopback_hub(attempts)
    sessions = [hub]
    try:
        for _ in range(n - 1):
            sessions.append(open_session(ZenohConfig.connecting_to(port)))
        # Full mesh: every session sees every other one (spokes find each other by gossip).
        if not wait_until(lambda: all(len(s.info.peers_zid()) >= n - 1 for s in sessions), 5.0):
            raise TransportError(f"sessions did not mesh through tcp/127.0.0.1:{port}")
        yield sessions
    finally:
        for s in reversed(sessions):
            s.close()


def wait_until(condition: Callable[[], bool], timeout_s: float, poll_s: float = 0.002) -> bool:
    """Poll ``condition`` until it is true (returns True) or ``timeout_s`` [s] passes (False)."""
    deadline = time.monotonic() + timeout_s
    while True:
        if condition():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)


def sample_frame(rng: np.random.Generator, height_px: int = 6, width_px: int = 8) -> RgbdFrameMsg:
    """A small random RGB-D frame with a valid camera pose."""
    rgb = rng.integers(0, 256, size=(height_px, width_px, 3), dtype=np.uint8)
    depth = rng.uniform(0.2, 2.0, size=(height_px, width_px)).astype(np.float32)
    depth[0, 0] = 0.0  # one invalid pixel
    c, s = np.cos(0.3), np.sin(0.3)
    T = np.array([[c, -s, 0.0, 0.9], [s, c, 0.0, 0.1], [0.0, 0.0, 1.0, 0.8], [0.0, 0.0, 0.0, 1.0]])
    return RgbdFrameMsg(
        seq=7,
        stamp_ns=time.monotonic_ns(),
        rgb=rgb,
        depth_m=depth,
        intrinsics=(600.0, 600.0, width_px / 2, height_px / 2),
        T_world_camera=T,
    )


def sample_messages(rng: np.random.Generator) -> list[Message]:
    """One small valid message of every type, with random contents."""
    stamp = time.monotonic_ns()
    joints = [rng.uniform(-1.0, 1.0, 7) for _ in range(4)]
    return [
        FeatureMsg("centroid", rng.normal(size=3), True, "", 41, stamp),
        FeatureMsg("markers", np.empty(0), False, "markers occluded", 42, stamp),
        GoalRequest(GoalMode.SET, rng.normal(size=(3, 4)), 0.01, 5.0, "positions"),
        GoalReply(True, "", 3),
        GoalReply.rejected("feature 'x' is not published"),
        CmdRequest(Command.HOLD),
        CmdReply(True, "", {"mode": "running", "goal_id": 3, "error": 0.02, "fault": None}),
        StateMsg(
            seq=100,
            stamp_ns=stamp,
            mode=DaemonMode.RUNNING,
            controller="fogpr",
            goal_id=3,
            feature_error=0.05,
            loop=LoopStats(100, 1, {"act": 2, "ik": 0}, 1.5, 3.25),
            left_q_target_rad=joints[0],
            right_q_target_rad=joints[1],
            left_q_rad=joints[2],
            right_q_rad=joints[3],
        ),
        EventMsg(EventKind.DEADLINE_MISS, "act took 7.1 ms", stamp, {"stage": "act", "ms": 7.1}),
        sample_frame(rng),
    ]
