"""Zenoh clients of the daemon: ``rtdom goal``, ``rtdom status``, ``rtdom cmd``.

Each opens a short-lived Zenoh session connected to the daemon's hub port as the
deployment's ``client`` user (the only user whose goal and command queries the daemon
answers, :mod:`rtdom.transport.auth`), sends one query and prints the reply. The users file
comes from the config (``[zenoh].credentials_dir``, or the robot's runtime folder); a client
never creates one. Exit status: 0 accepted / ok (and, with ``--wait``, reached), 1 rejected
or not reached, 2 the users file is unusable (unsafe permissions, malformed), 3 no daemon
answered: none runs (no users file for that robot on this host, nothing on the hub port, the
hub port held by another robot's daemon) or it did not take this session's credentials.
Every failure is one line on stderr.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence

import numpy as np
import zenoh

from rtdom.config import Config
from rtdom.runtime.identity import hub_owner, open_role_session
from rtdom.transport import keys
from rtdom.transport.auth import CredentialsError, CredentialsMissing, Role
from rtdom.transport.base import MessageError, RequestTimeout, TransportError
from rtdom.transport.messages import CmdReply, CmdRequest, Command, GoalRequest
from rtdom.transport.session import request
from rtdom.vocabulary import GoalMode

EXIT_OK = 0
EXIT_REJECTED = 1
EXIT_BAD_CREDENTIALS = 2
EXIT_NO_DAEMON = 3


def _open(cfg: Config, what: str) -> zenoh.Session | int:
    """The client session of ``cfg``'s deployment, or the exit status (reason printed)."""
    port = cfg.zenoh.hub_port
    owner = hub_owner(port)
    if owner is not None and owner.robot not in (None, cfg.robot):
        print(
            f"{what}: hub port {port} is the hub of robot {owner.robot!r} "
            f"({owner.describe()}), not of robot {cfg.robot!r}",
            file=sys.stderr,
        )
        return EXIT_NO_DAEMON
    try:
        return open_role_session(cfg, Role.CLIENT, create=False)
    except CredentialsMissing as exc:
        print(f"{what}: {exc}", file=sys.stderr)
        return EXIT_NO_DAEMON
    except CredentialsError as exc:
        print(f"{what}: {exc}", file=sys.stderr)
        return EXIT_BAD_CREDENTIALS
    except TransportError as exc:
        print(f"{what}: {exc}", file=sys.stderr)
        return EXIT_NO_DAEMON


def _unanswered(session: zenoh.Session, cfg: Config, exc: Exception) -> str:
    """Why a request got no answer: no link at all says more than a timeout."""
    if not list(session.info.peers_zid()):
        port = cfg.zenoh.hub_port
        return (
            f"{exc}; this session has no Zenoh link: nothing listens on the hub port "
            f"{port}, or it refused this deployment's credentials"
        )
    return str(exc)


def send_goal(
    cfg: Config,
    *,
    targets: Sequence[Sequence[float]],
    mode: str | None,
    tolerance: float,
    timeout_s: float,
    feature: str | None,
    wait: bool = False,
    request_timeout_s: float = 3.0,
) -> int:
    """Send one goal; print the reply (and, with ``wait``, the outcome)."""
    mode_name = mode or ("single" if len(targets) == 1 else "set")
    dims = {len(t) for t in targets}
    if len(dims) != 1:
        print(
            f"rtdom goal: all targets must have the same dimension (got {sorted(dims)})",
            file=sys.stderr,
        )
        return EXIT_REJECTED
    try:
        msg = GoalRequest(
            mode=GoalMode(mode_name),
            targets=np.array(targets, dtype=np.float64),
            tolerance=tolerance,
            timeout_s=timeout_s,
            feature=feature or cfg.perception.name,
        )
    except MessageError as exc:
        print(f"rtdom goal: rejected before sending: {exc}", file=sys.stderr)
        return EXIT_REJECTED
    session = _open(cfg, "rtdom goal")
    if isinstance(session, int):
        return session
    try:
        try:
            reply = request(session, keys.goal(cfg.robot), msg, timeout_s=request_timeout_s)
        except (RequestTimeout, TransportError) as exc:
            print(f"rtdom goal: {_unanswered(session, cfg, exc)}", file=sys.stderr)
            return EXIT_NO_DAEMON
        if not reply.accepted:
            print(f"rejected: {reply.reason}")
            return EXIT_REJECTED
        print(f"accepted: goal {reply.goal_id}")
        if not wait:
            return EXIT_OK
        return _wait_for_goal(cfg, session, reply.goal_id, timeout_s, request_timeout_s)
    finally:
        session.close()


def _wait_for_goal(
    cfg: Config, session: zenoh.Session, goal_id: int, timeout_s: float, request_timeout_s: float
) -> int:
    deadline = time.monotonic() + (timeout_s if timeout_s > 0 else 3600.0) + 1.0
    last = ""
    while time.monotonic() < deadline:
        try:
            rep = request(
                session,
                keys.cmd(cfg.robot),
                CmdRequest(command=Command.STATUS),
                timeout_s=request_timeout_s,
            )
        except (RequestTimeout, TransportError) as exc:
            print(f"rtdom goal: lost the daemon: {exc}", file=sys.stderr)
            return EXIT_NO_DAEMON
        st = rep.status
        if st.get("goal_id") != goal_id:
            print("superseded by another goal")
            return EXIT_REJECTED
        line = f"  {st.get('goal_status')}  error {_num(st.get('feature_error')):.5f}  mode {st.get('mode')}"
        if line != last and sys.stdout.isatty():
            sys.stdout.write("\r" + line)
            sys.stdout.flush()
        last = line
        status = st.get("goal_status")
        if status == "reached":
            print(f"\nreached: goal {goal_id} (error {_num(st.get('feature_error')):.5f})")
            return EXIT_OK
        if status in ("timed_out", "cancelled"):
            print(f"\n{status}: goal {goal_id}")
            return EXIT_REJECTED
        time.sleep(0.1)
    print(f"\nnot reached: goal {goal_id}")
    return EXIT_REJECTED


def _num(v: object) -> float:
    return float(v) if isinstance(v, int | float) else float("nan")


def send_command(cfg: Config, name: str, *, request_timeout_s: float = 3.0) -> int:
    """Send one command (``status`` included) and print the reply's status map."""
    session = _open(cfg, f"rtdom {name}")
    if isinstance(session, int):
        return session
    try:
        try:
            reply: CmdReply = request(
                session,
                keys.cmd(cfg.robot),
                CmdRequest(command=Command(name)),
                timeout_s=request_timeout_s,
            )
        except (RequestTimeout, TransportError) as exc:
            print(f"rtdom {name}: {_unanswered(session, cfg, exc)}", file=sys.stderr)
            return EXIT_NO_DAEMON
    finally:
        session.close()
    if not reply.ok:
        print(f"refused: {reply.reason}")
        return EXIT_REJECTED
    width = max((len(k) for k in reply.status), default=0)
    for k, v in reply.status.items():
        print(f"{k:<{width}}  {v}")
    return EXIT_OK


def view(
    cfg: Config,
    *,
    host: str | None = None,
    port: int | None = None,
    record: str | None = None,
    seconds: float | None = None,
) -> int:
    """``rtdom view``: serve the deployment to Foxglove until SIGINT/SIGTERM (or ``seconds``).

    Connects as the deployment's client user, as ``rtdom status`` does, and only subscribes
    (:mod:`rtdom.runtime.viewer`). ``host`` / ``port`` default to ``[view]``; ``record``: an
    MCAP file for what is served (camera images included). Exit status as for the other
    clients.
    """
    import threading

    from rtdom.runtime.signals import stop_signals
    from rtdom.runtime.viewer import Viewer, describe

    host = cfg.view.host if host is None else host
    port = cfg.view.port if port is None else port
    session = _open(cfg, "rtdom view")
    if isinstance(session, int):
        return session
    try:
        try:
            viewer = Viewer(cfg, session, host=host, port=port, record=record)
        except RuntimeError as exc:  # foxglove: the address is taken or cannot be bound
            print(f"rtdom view: cannot serve on {host}:{port}: {exc}", file=sys.stderr)
            return EXIT_NO_DAEMON
        with viewer, stop_signals(viewer.stop_requested, "view"):
            print(describe(viewer, host), flush=True)
            if seconds is not None:
                timer = threading.Timer(seconds, viewer.stop_requested.set)
                timer.daemon = True  # a signal that stops the view earlier ends the process
                timer.start()
            viewer.run()
            print(f"rtdom view: served {viewer.served} messages", flush=True)
    finally:
        session.close()
    return EXIT_OK
