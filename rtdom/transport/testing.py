"""Test and benchmark helpers the transport package ships (no mocks: real sessions).

Every session these helpers open is a user of a deployment, as rtdom's own processes are
(:mod:`rtdom.transport.auth`): by default the ``client`` user of a throwaway users file made
once per process in a private temporary folder (:func:`shared_users`, removed at exit).
Pass ``roles`` (or an explicit :class:`~rtdom.transport.auth.SessionAuth`) to get the
daemon's or perception's access control, or the users file of a real deployment.

- :func:`loopback_sessions`: N real Zenoh sessions on loopback that find each other with
  multicast scouting off (the first listens on a free port, the others connect to it).
- :func:`open_loopback_hub` / :func:`open_loopback_peer`: one such session.
- :func:`shared_users` / :func:`loopback_auth`: the throwaway users file, a role in it.
- :func:`wait_until`: poll a condition with a deadline (Zenoh declarations propagate
  asynchronously, so a test waits for an effect instead of sleeping a fixed time).
- :func:`sample_messages`: one small valid instance of every message type.
"""

from __future__ import annotations

import atexit
import contextlib
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np
import zenoh

from rtdom.transport import keys
from rtdom.transport.auth import USERS_FILE, DeploymentUsers, Role, SessionAuth
from rtdom.transport.base import Message, TransportError
from rtdom.transport.config import ZenohConfig
from rtdom.transport.messages import (
    CmdReply,
    CmdRequest,
    Command,
    EventMsg,
    FeatureMsg,
    GoalReply,
    GoalRequest,
    LoopStats,
    RgbdFrameMsg,
    StateMsg,
)
from rtdom.transport.session import free_tcp_port, open_session
from rtdom.vocabulary import DaemonMode, EventKind, GoalMode

__all__ = [
    "loopback_sessions",
    "loopback_auth",
    "shared_users",
    "make_users",
    "open_loopback_hub",
    "open_loopback_peer",
    "wait_until",
    "sample_messages",
    "sample_frame",
]


#: Feature name the daemon role's access control lets perception put (PerceptionConfig's).
DEFAULT_FEATURE = "shape"

_shared: DeploymentUsers | None = None


def make_users(directory: str | Path | None = None) -> DeploymentUsers:
    """A users file with fresh passwords in ``directory`` (made private, mode 0700), or in
    a new private temporary folder that is removed when the process exits."""
    if directory is None:
        directory = tempfile.mkdtemp(prefix="rtdom_users_")
        atexit.register(shutil.rmtree, directory, True)
    return DeploymentUsers.create(Path(directory) / USERS_FILE, replace=True)


def shared_users() -> DeploymentUsers:
    """This process's throwaway users file (made on first use, removed at exit)."""
    global _shared
    if _shared is None:
        _shared = make_users()
    return _shared


def loopback_auth(
    role: Role = Role.CLIENT,
    *,
    users: DeploymentUsers | None = None,
    robot: str = keys.DEFAULT_ROBOT,
    feature: str = DEFAULT_FEATURE,
) -> SessionAuth:
    """``role`` of ``users`` (default: :func:`shared_users`) for robot ``robot``."""
    return SessionAuth(role, users or shared_users(), robot, feature)


def open_loopback_hub(
    attempts: int = 5, *, auth: SessionAuth | None = None
) -> tuple[zenoh.Session, int]:
    """A session listening on a free loopback port, and the port. ``auth``: who it is
    (default :func:`loopback_auth`, the client user). Retries with a new port if another
    process grabbed the chosen one first; TransportError after ``attempts``."""
    auth = auth or loopback_auth()
    for _ in range(attempts):
        port = free_tcp_port()
        try:
            return open_session(ZenohConfig.listening_on(port), auth), port
        except TransportError:
            continue
    raise TransportError(f"no free loopback port after {attempts} attempts")


def open_loopback_peer(port: int, *, auth: SessionAuth | None = None) -> zenoh.Session:
    """A session connecting to ``tcp/127.0.0.1:{port}`` (listening on a free loopback port
    for the peers that learn of it by gossip). ``auth`` as for :func:`open_loopback_hub`."""
    return open_session(ZenohConfig.connecting_to(port), auth or loopback_auth())


@contextlib.contextmanager
def loopback_sessions(
    n: int = 2,
    *,
    roles: Sequence[Role] | None = None,
    users: DeploymentUsers | None = None,
    robot: str = keys.DEFAULT_ROBOT,
    feature: str = DEFAULT_FEATURE,
    attempts: int = 5,
) -> Iterator[list[zenoh.Session]]:
    """``n`` connected sessions: ``[hub, peer, …]``; all are closed on exit.

    The hub listens on a free loopback port and every other session connects to it (and
    listens on its own ephemeral port, so peers mesh through gossip). ``roles`` gives each
    session's user (default: all ``client``), of ``users`` (default :func:`shared_users`)
    for robot ``robot``; the daemon and perception users never connect by gossip, so two of
    them need a third session between them. Retries with a new port if another process
    grabbed the chosen one first.
    """
    if n < 1:
        raise ValueError(f"n: must be >= 1 (got {n})")
    roles = tuple(roles) if roles is not None else (Role.CLIENT,) * n
    if len(roles) != n:
        raise ValueError(f"roles: {len(roles)} given for {n} sessions")
    auths = [loopback_auth(r, users=users, robot=robot, feature=feature) for r in roles]
    hub, port = open_loopback_hub(attempts, auth=auths[0])
    sessions = [hub]
    try:
        for auth in auths[1:]:
            sessions.append(open_loopback_peer(port, auth=auth))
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
