"""Deployment identity: one process per (robot, role) on a host, and each process's Zenoh user.

A deployment is one robot name on one host: its shared-memory channels are named after the
robot (:mod:`rtdom.transport.channels`), its Zenoh keys too, and its daemon's hub listens on
``[zenoh].hub_port``. Two deployments on one host must differ in both, and a second copy of
a process must not join, or take over, a deployment that runs. So every process claims its
place before it creates anything another process could see (a Zenoh session, a
shared-memory segment):

- a *role lock* per robot and role: ``daemon``, ``servo``, ``sim``, ``perception`` and
  ``supervisor`` (``rtdom demo``), the file ``<role>.lock`` in the robot's private runtime
  folder (:func:`rtdom.transport.auth.runtime_dir`, beside its users file);
- the *hub lock* ``hub-<port>.lock`` in the runtime root, held by the daemon.

A second daemon, servo, sim or perception of a robot that has one, or a daemon on a hub port
that another robot's daemon holds, stops before it opens anything and exits with
:data:`EXIT_CONFLICT` (2) and one line naming the one that runs; it never replaces or
unlinks that one's shared-memory segments (the segment writers of the daemon, servo and sim
are created after the claim). ``rtdom demo`` (the supervisor) refuses to start beside a
deployment with the same robot name or the same hub port (:func:`running`).

Why ``flock``: the kernel releases the lock when the process ends, however it ends (SIGKILL,
a crash), so a dead deployment never blocks a restart and a stale lock file means nothing.
A process that stops normally removes its lock files while it still holds them; a claim
checks, once it has the lock, that the file it locked is still the one of that name (else it
starts over), so a removal never lets two processes in. The holder writes its pid, robot,
role, hub port and start time into the file for the refusal message; a look that finds the
lock held (:func:`running`, :func:`hub_owner`) takes it shared for a moment, and a claim
retries for :data:`CLAIM_RETRY_S` so that such a look never makes a starting process fail.

Limits: locks and users files are per Unix user (the runtime folder is). A deployment of
another user on this host is kept apart by the OS instead, with less friendly messages: it
cannot unlink this user's segments (``/dev/shm`` is sticky), bind a hub port that is taken,
or read this user's users file (so it gets no Zenoh link). The runtime folder must outlive
the deployment: with systemd-logind's ``RemoveIPC=yes`` (which also removes the segments),
run the robot PC's processes as a system user or with lingering enabled.

Zenoh users: :func:`session_auth` and :func:`open_role_session` give a process the session of
its role (:mod:`rtdom.transport.auth`), finding the users file from the config. The
deployment's own processes (daemon, sim, perception, the demo's supervisor) create the file
in the robot's runtime folder when ``[zenoh].credentials_dir`` is empty and it does not exist
yet; clients (``rtdom goal``/``status``/``cmd``) never do, and a missing file is one line.
"""

from __future__ import annotations

import enum
import errno
import fcntl
import json
import logging
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from rtdom.transport.auth import (
    CredentialsError,
    CredentialsMissing,
    DeploymentUsers,
    Role,
    SessionAuth,
    runtime_dir,
    runtime_root,
    users_path,
)

if TYPE_CHECKING:
    import zenoh

    from rtdom.config import Config

__all__ = [
    "EXIT_CONFLICT",
    "CLAIM_RETRY_S",
    "ProcessRole",
    "IdentityError",
    "DeploymentConflict",
    "Holder",
    "Claim",
    "claim",
    "running",
    "hub_owner",
    "robot_processes",
    "session_auth",
    "open_role_session",
]

log = logging.getLogger("rtdom.identity")

#: Exit status of a process that refuses to join or replace a running deployment.
EXIT_CONFLICT = 2
#: A claim retries this long [s] before it calls a lock held (a look holds it for µs).
CLAIM_RETRY_S = 0.2
_CLAIM_POLL_S = 0.01


class ProcessRole(enum.Enum):
    """A process of which a robot has at most one on a host."""

    DAEMON = "daemon"
    SERVO = "servo"
    SIM = "sim"
    PERCEPTION = "perception"
    SUPERVISOR = "supervisor"
    CAMERA = "camera"


class IdentityError(RuntimeError):
    """A process cannot claim its place (the message is one line for the operator)."""


class DeploymentConflict(IdentityError):
    """This process would join or replace a running one; the message names that one."""


@dataclass(frozen=True)
class Holder:
    """What a lock's holder wrote into it (fields None when it was unreadable)."""

    pid: int | None = None
    robot: str | None = None
    role: str | None = None
    hub_port: int | None = None
    since: str | None = None

    def describe(self) -> str:
        """``pid 1234, hub port 7447, since 2026-01-05 15:40:02`` (what is known of it)."""
        parts = [f"pid {self.pid}" if self.pid is not None else "pid unknown"]
        if self.hub_port:
            parts.append(f"hub port {self.hub_port}")
        if self.since:
            parts.append(f"since {self.since}")
        return ", ".join(parts)


def _read_holder(path: Path) -> Holder:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return Holder()
    if not isinstance(data, dict):
        return Holder()

    def get(name: str, kind: type) -> object:
        value = data.get(name)
        return value if isinstance(value, kind) and not isinstance(value, bool) else None

    return Holder(
        pid=get("pid", int),  # type: ignore[arg-type]
        robot=get("robot", str),  # type: ignore[arg-type]
        role=get("role", str),  # type: ignore[arg-type]
        hub_port=get("hub_port", int),  # type: ignore[arg-type]
        since=get("since", str),  # type: ignore[arg-type]
    )


def _open_lock(path: Path) -> int:
    return os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)


def _lock_exclusive(path: Path, holder: Holder) -> int | None:
    """The fd of ``path`` locked exclusively and stamped with ``holder``; None if another
    process holds it for longer than :data:`CLAIM_RETRY_S`."""
    deadline = time.monotonic() + CLAIM_RETRY_S
    while True:
        fd = _open_lock(path)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            if time.monotonic() >= deadline:
                return None
            time.sleep(_CLAIM_POLL_S)
            continue
        # Locked; make sure it is still the file of that name (its last holder may have
        # removed it on release, and another claimant made a new one).
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if not same:
            os.close(fd)
            continue
        text = json.dumps(
            {
                "pid": holder.pid,
                "robot": holder.robot,
                "role": holder.role,
                "hub_port": holder.hub_port,
                "since": holder.since,
            }
        ).encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, text, 0)
        return fd


def _look(path: Path) -> Holder | None:
    """Who holds the lock ``path`` (None if nobody); never blocks a claim for long."""
    if not path.exists():
        return None
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError:  # gone, or not ours to open: nothing this user runs holds it
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return _read_holder(path)
    finally:
        os.close(fd)  # also drops the shared lock
    return None


class Claim:
    """Locks held by this process (released by :meth:`release`, or when it exits)."""

    def __init__(self, what: str, locks: list[tuple[Path, int]]) -> None:
        self.what = what
        self._locks = locks

    @property
    def held(self) -> bool:
        return bool(self._locks)

    def release(self) -> None:
        """Remove the lock files, then drop the locks (idempotent; module docstring)."""
        while self._locks:
            path, fd = self._locks.pop()
            try:
                if os.fstat(fd).st_ino == os.stat(path).st_ino:
                    os.unlink(path)  # still ours: nobody else can hold it now
            except OSError:
                pass  # already gone: the lock is dropped all the same
            os.close(fd)  # closing the only fd of the lock releases it

    def __enter__(self) -> Claim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _role_lock(robot: str, role: ProcessRole, *, create: bool = True) -> Path:
    return runtime_dir(robot, create=create) / f"{role.value}.lock"


def _hub_lock(port: int, *, create: bool = True) -> Path:
    return runtime_root(create=create) / f"hub-{port}.lock"


def _conflict_line(robot: str, role: ProcessRole, holder: Holder) -> str:
    running_one = f"robot {robot!r} already has a {role.value} on this host ({holder.describe()})"
    if role in (ProcessRole.SERVO, ProcessRole.SIM):
        return f"{running_one}; this one leaves it and its shared-memory channels alone"
    if role is ProcessRole.DAEMON:
        return (
            f"{running_one}; stop it first, or give this deployment another robot name and hub port"
        )
    return f"{running_one}; stop it first, or give this deployment another robot name"


def claim(cfg: Config, role: ProcessRole) -> Claim:
    """Take ``role``'s lock for ``cfg.robot`` (and, for the daemon, the hub port's) before
    the process creates any session or segment. Raises :class:`DeploymentConflict` (one
    line naming the running process) when another process holds one, :class:`IdentityError`
    when the runtime folder is unusable; nothing is held then.
    """
    try:
        return _claim(cfg, role)
    except (CredentialsError, OSError) as exc:  # the runtime folder (not private, no space)
        raise IdentityError(
            f"cannot take the {role.value} lock of robot {cfg.robot!r}: {exc}"
        ) from None


def _claim(cfg: Config, role: ProcessRole) -> Claim:
    robot = cfg.robot
    hub_port = cfg.zenoh.hub_port
    holder = Holder(
        pid=os.getpid(),
        robot=robot,
        role=role.value,
        hub_port=hub_port or None,
        since=time.strftime("%Y-%m-%d %H:%M:%S"),
    )
    path = _role_lock(robot, role)
    fd = _lock_exclusive(path, holder)
    if fd is None:
        raise DeploymentConflict(_conflict_line(robot, role, _read_holder(path)))
    locks = [(path, fd)]
    if role is ProcessRole.DAEMON and hub_port:
        hub = _hub_lock(hub_port)
        try:
            hub_fd = _lock_exclusive(hub, holder)
        except OSError:
            Claim("", locks).release()
            raise
        if hub_fd is None:
            Claim("", locks).release()
            other = _read_holder(hub)
            raise DeploymentConflict(
                f"hub port {hub_port} is already the hub of robot {other.robot or '?'!r} "
                f"({other.describe()}); set [zenoh].hub_port to a free port"
            )
        locks.append((hub, hub_fd))
    return Claim(f"{role.value} of robot {robot!r}", locks)


def hub_owner(port: int) -> Holder | None:
    """The daemon that holds hub port ``port`` on this host for this user (None if none)."""
    if not port:
        return None
    return _look(_hub_lock(port, create=False))


def _port_in_use(port: int) -> bool:
    """Whether something listens on ``127.0.0.1:port`` (SO_REUSEADDR, as Zenoh binds, so a
    port that a stopped deployment left in TIME_WAIT counts as free)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            return exc.errno == errno.EADDRINUSE
    return False


def robot_processes(robot: str) -> list[tuple[ProcessRole, Holder]]:
    """The processes of ``robot`` that run on this host for this user (their locks)."""
    found = [(r, _look(_role_lock(robot, r, create=False))) for r in ProcessRole]
    return [(r, h) for r, h in found if h is not None]


def running(cfg: Config) -> str | None:
    """Why a new deployment of ``cfg`` must not start here (one line), or None.

    A deployment of the same robot name (any of its processes, or a supervisor) runs, or
    another robot's daemon holds the hub port, or another program listens on it.
    """
    robot = cfg.robot
    held = robot_processes(robot)
    if held:
        who = ", ".join(f"{r.value} {h.describe()}" for r, h in held)
        return f"a deployment of robot {robot!r} is already running on this host ({who})"
    port = cfg.zenoh.hub_port
    owner = hub_owner(port)
    if owner is not None:
        return (
            f"hub port {port} is the hub of the running deployment of robot "
            f"{owner.robot or '?'!r} ({owner.describe()})"
        )
    if port and _port_in_use(port):
        return f"hub port {port} (tcp/127.0.0.1:{port}) is in use by another program"
    return None


def session_auth(cfg: Config, role: Role, *, create: bool) -> SessionAuth | None:
    """The Zenoh user ``role`` of ``cfg``'s deployment (None when access control is off).

    ``create``: make the users file if there is none and ``credentials_dir`` is empty (the
    deployment's own processes); clients pass False. Raises
    :class:`~rtdom.transport.auth.CredentialsMissing` / ``CredentialsError`` with one line.
    """
    z = cfg.zenoh
    if not z.access_control:
        return None
    path = users_path(z.credentials_dir, cfg.robot)
    try:
        if create and not z.credentials_dir:
            runtime_dir(cfg.robot)  # the private folders first (a parent made by mkdir is not)
            users = DeploymentUsers.ensure(path)
        else:
            users = DeploymentUsers.load(path)
    except CredentialsMissing:
        if z.credentials_dir:
            raise CredentialsMissing(
                f"zenoh.credentials_dir: {path} does not exist; make it with `rtdom "
                "credentials init --config FILE` (and copy it to every host of the deployment)"
            ) from None
        raise CredentialsMissing(
            f"no Zenoh users for robot {cfg.robot!r} on this host ({path} does not exist): "
            "no deployment of this robot has started here; start it (rtdom run), or set "
            "[zenoh].credentials_dir"
        ) from None
    return SessionAuth(role, users, cfg.robot, cfg.perception.name)


def open_role_session(cfg: Config, role: Role, *, create: bool = True) -> zenoh.Session:
    """The session of ``role`` in ``cfg``'s deployment: the hub for the daemon, connected to
    the hub for the others, as that Zenoh user (:func:`session_auth`).

    A non-daemon whose hub port is held by another robot's daemon gets a warning (it will
    not reach its own daemon). Raises ``TransportError`` (``CredentialsError`` included)
    with one line.
    """
    from rtdom.transport.session import open_session  # not at import: the servo has no Zenoh

    zcfg = cfg.zenoh.as_hub() if role is Role.DAEMON else cfg.zenoh.as_client()
    auth = session_auth(cfg, role, create=create)
    if role is not Role.DAEMON:
        owner = hub_owner(cfg.zenoh.hub_port)
        if owner is not None and owner.robot not in (None, cfg.robot):
            log.warning(
                "hub port %d is the hub of robot %r (%s), not of robot %r: this %s session "
                "will not reach its daemon",
                cfg.zenoh.hub_port,
                owner.robot,
                owner.describe(),
                cfg.robot,
                role.value,
            )
    return open_session(zcfg, auth)
