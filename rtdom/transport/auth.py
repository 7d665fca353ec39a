"""Who may talk to a deployment over Zenoh: its own users, on every link, with roles.

This module is the reference for rtdom's Zenoh security (the README's security section is
written from it). It uses what Zenoh 1.x has: user-password authentication
(``transport/auth/usrpwd``) and access control by user name (``access_control``). Both were
checked against eclipse-zenoh 1.10 from Python (tests/transport/test_transport_auth.py does
it on every run). Mutual TLS would also name both ends of a link, but needs a certificate
authority on every robot PC and costs a TLS handshake and encryption on loopback; it stays
available for links between hosts through ``[zenoh].config_file``.

What listens where
    The daemon listens on ``tcp/127.0.0.1:{zenoh.hub_port}`` (the hub); every other rtdom
    session (perception, sim, the demo's supervisor, ``rtdom goal``/``status``/``cmd``)
    connects there and listens on an ephemeral loopback port, where the other peers, which
    learn of it by gossip, connect directly. Nothing listens beyond loopback unless
    ``[zenoh].allow_remote`` is set (DESIGN.md, "Beyond one machine").

Users and the users file
    A deployment has four Zenoh users, one per :class:`Role`: ``daemon``, ``perception``,
    ``sim`` and ``client`` (``rtdom goal``/``status``/``cmd``, the demo's supervisor, tools).
    Their passwords are random (256 bits each) and live in one *users file*
    (``zenoh_users``: ``user:password`` lines, the format of Zenoh's ``dictionary_file``),
    mode 0600 in a folder of mode 0700, both owned by the Unix user that runs the
    deployment; rtdom refuses a file or folder that others can read or that someone else
    owns, as ssh does. Every session presents its role's user and password on the links it
    opens and checks, against the file, every link opened to it. A process that cannot read
    the file (another Unix user, another host, a second deployment with its own file) gets
    no Zenoh link at all: its puts reach nobody and its queries find nothing to answer them.

    Where the file is (:func:`users_path`): in ``[zenoh].credentials_dir`` when that is set
    (the robot PC: ``rtdom credentials init --config FILE`` makes it once, and a missing
    file is an error naming the field and that command); otherwise in the private runtime
    folder of the robot name, ``/dev/shm/rtdom-<uid>/<robot>/`` (:func:`runtime_dir`),
    created by the first process of the deployment that starts, so ``make demo`` needs no
    set-up. ``/dev/shm`` because it is where the deployment's shared-memory segments live:
    the same namespace (containers, ``PrivateDevices``) and the same lifetime (until reboot),
    whatever the environment of the process (a systemd service has no ``XDG_RUNTIME_DIR``,
    a login shell has one). Clients never create a users file: without one, ``rtdom status``
    says that no deployment of that robot has started on this host.

Who may command the robot
    Zenoh's user-password authentication is one-way: the side that accepts a link learns the
    user of the side that opened it, the opener learns nothing. So only a session that
    accepts all of its links can tell every sender's role. The two sessions that receive
    what moves the robot are built that way: the daemon (goals, commands, features; it is
    the hub) and perception (camera frames) never open links by gossip
    (``scouting/gossip/autoconnect = []``); the others connect to them. Their access control
    (default deny) allows, besides declaring subscribers and sending anything under
    ``rtdom/{robot}/**``:

    ==========  =============  ===================================================
    receiver    from user      what
    ==========  =============  ===================================================
    daemon      ``perception`` put ``rtdom/{robot}/features/{perception.name}``
    daemon      ``sim``        put ``rtdom/{robot}/features/gt_markers``
    daemon      ``client``     query ``rtdom/{robot}/goal`` and ``rtdom/{robot}/cmd``
    perception  ``sim``        put ``rtdom/{robot}/camera/rgbd``
    perception  ``sim``        put ``rtdom/{robot}/features/gt_markers`` (the
                               ``markers`` source: no camera)
    ==========  =============  ===================================================

    Zenoh drops everything else on arrival, before rtdom sees it: a client's features, a
    sim's goal, a put on a wildcard key. The sim and client sessions authenticate but have
    no access control: they receive nothing that moves the robot. Roles keep the
    deployment's own programs to their jobs (least privilege); they are not a boundary
    between programs of one Unix user, which can all read the users file. The boundary is
    the Unix user (and the host).

Running on the robot network (explicit choices, never defaults)
    Make the users file once (``rtdom credentials init --config robot.toml``, with
    ``credentials_dir`` set) and copy it, mode 0600, to the other host's
    ``credentials_dir`` (``rtdom credentials path`` prints where it is). Set
    ``allow_remote = true`` and TLS listen endpoints (certificates in ``config_file``) on
    the session the remote host connects to, the daemon for a remote ``rtdom goal``; the
    daemon accepts that link, so it authenticates the remote user and applies the roles as
    on loopback. A Zenoh router in between is not covered: the daemon would see the router,
    not the user behind it. For that, set ``access_control = false`` and configure
    authentication and access control yourself in ``config_file`` (rtdom then sets none).

``access_control = false`` turns all of this off (no authentication, no roles: any process
that reaches an endpoint may command the robot), for an isolated host or a hand-written
Zenoh security config.
"""

from __future__ import annotations

import contextlib
import enum
import os
import secrets
import stat
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rtdom.transport import keys
from rtdom.transport.base import TransportError

__all__ = [
    "USERS_FILE",
    "Role",
    "CredentialsError",
    "CredentialsMissing",
    "DeploymentUsers",
    "SessionAuth",
    "runtime_root",
    "runtime_dir",
    "private_dir",
    "users_path",
]

#: Name of the users file in its folder.
USERS_FILE = "zenoh_users"
#: Every message kind Zenoh 1.10's access control knows.
_ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
#: Random bytes per password (256 bits).
_PASSWORD_BYTES = 32


class Role(enum.Enum):
    """A Zenoh user of a deployment: what a session is allowed to send (module docstring)."""

    DAEMON = "daemon"
    PERCEPTION = "perception"
    SIM = "sim"
    CLIENT = "client"

    @property
    def accepts_only(self) -> bool:
        """Whether this role's session never opens links by gossip, so it knows every
        remote user (the receivers of what moves the robot)."""
        return self in (Role.DAEMON, Role.PERCEPTION)


class CredentialsError(TransportError):
    """The users file is unusable (unsafe permissions, malformed); one line for the operator."""


class CredentialsMissing(CredentialsError):
    """There is no users file where the config says (none made yet, or not started)."""


def _check_private(path: Path, *, kind: str) -> os.stat_result:
    """``lstat`` of ``path`` if it is a ``kind`` ("folder"/"file") owned by this user that
    nobody else may read or write; else CredentialsError naming the path and the fix."""
    try:
        st = path.lstat()
    except FileNotFoundError:
        raise CredentialsMissing(f"{path} does not exist") from None
    except OSError as exc:
        raise CredentialsError(f"{path}: {exc.strerror}") from None
    want_dir = kind == "folder"
    if stat.S_ISLNK(st.st_mode):
        raise CredentialsError(f"{path} is a symbolic link; rtdom wants the {kind} itself")
    if want_dir != stat.S_ISDIR(st.st_mode) or not (want_dir or stat.S_ISREG(st.st_mode)):
        raise CredentialsError(f"{path} is not a {kind}")
    if st.st_uid != os.geteuid():
        raise CredentialsError(f"{path} belongs to uid {st.st_uid}, not to this user")
    if st.st_mode & 0o077:
        mode = "700" if want_dir else "600"
        raise CredentialsError(
            f"{path} is open to other users (mode {stat.S_IMODE(st.st_mode):04o}); "
            f"run chmod {mode} {path}"
        )
    return st


def private_dir(path: Path) -> Path:
    """``path`` as a folder of mode 0700 owned by this user, created (with its parents) if
    missing; CredentialsError if it exists but is not private."""
    try:
        path.mkdir(mode=0o700, parents=True)
    except FileExistsError:
        pass
    except OSError as exc:
        raise CredentialsError(f"cannot create {path}: {exc.strerror}") from None
    _check_private(path, kind="folder")
    return path


def runtime_root(*, create: bool = True) -> Path:
    """This user's private runtime folder: ``/dev/shm/rtdom-<uid>`` (beside the
    deployment's shared-memory segments, module docstring), or ``<tmp>/rtdom-<uid>`` where
    there is no ``/dev/shm``. Made on first use (mode 0700) unless ``create`` is False."""
    base = Path("/dev/shm")
    if not base.is_dir():
        base = Path(tempfile.gettempdir())
    root = base / f"rtdom-{os.geteuid()}"
    return private_dir(root) if create else root


def runtime_dir(robot: str, *, create: bool = True) -> Path:
    """The private runtime folder of one robot name (its role locks and, without
    ``credentials_dir``, its users file). Made on first use (mode 0700) unless ``create``
    is False."""
    path = runtime_root(create=create) / keys.check_chunk("robot", robot)
    return private_dir(path) if create else path


def users_path(credentials_dir: str, robot: str) -> Path:
    """Where the users file of ``robot``'s deployment is: ``credentials_dir`` (``~``
    expanded) when given, else the robot's runtime folder (see the module docstring).
    Nothing is created."""
    if credentials_dir:
        return Path(credentials_dir).expanduser() / USERS_FILE
    return runtime_dir(robot, create=False) / USERS_FILE


@dataclass(frozen=True)
class DeploymentUsers:
    """The users file of one deployment: its path and one password per :class:`Role`."""

    path: Path
    passwords: Mapping[Role, str]

    def password(self, role: Role) -> str:
        return self.passwords[role]

    @classmethod
    def load(cls, path: str | Path) -> DeploymentUsers:
        """Read and check the users file at ``path`` (private, every role present).

        Raises :class:`CredentialsMissing` when there is none, :class:`CredentialsError`
        when it is unsafe or malformed; both name the path.
        """
        path = Path(path)
        _check_private(path.parent, kind="folder")
        _check_private(path, kind="file")
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise CredentialsError(f"{path}: cannot read it: {exc}") from None
        found: dict[str, str] = {}
        for n, line in enumerate(text.splitlines(), start=1):
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            user, sep, password = line.partition(":")
            if not sep or not user.strip() or not password.strip():
                raise CredentialsError(f"{path}:{n}: not a 'user:password' line")
            found[user.strip()] = password.strip()
        missing = [r.value for r in Role if r.value not in found]
        if missing:
            raise CredentialsError(
                f"{path}: no password for {', '.join(missing)}; make a new file with "
                "`rtdom credentials init --force`"
            )
        return cls(path, {r: found[r.value] for r in Role})

    @classmethod
    def create(cls, path: str | Path, *, replace: bool = False) -> DeploymentUsers:
        """Write a users file with fresh random passwords at ``path`` (folder made 0700).

        The file appears complete or not at all (written aside, then linked in place), so
        processes that start together never read half a file. Without ``replace`` an
        existing file is kept and returned instead (the first process of a deployment
        creates it, the others read it); with ``replace`` it is overwritten atomically.
        """
        path = Path(path)
        private_dir(path.parent)
        users = {r: secrets.token_urlsafe(_PASSWORD_BYTES) for r in Role}
        text = "".join(f"{r.value}:{pw}\n" for r, pw in users.items())
        fd, tmp = tempfile.mkstemp(prefix=f".{USERS_FILE}.", dir=path.parent)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:  # mkstemp: mode 0600
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            if replace:
                os.replace(tmp, path)
            else:
                try:
                    os.link(tmp, path)  # fails if another process made it first
                except FileExistsError:
                    return cls.load(path)
        except OSError as exc:
            raise CredentialsError(f"cannot write {path}: {exc.strerror}") from None
        finally:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        return cls(path, users)

    @classmethod
    def ensure(cls, path: str | Path) -> DeploymentUsers:
        """The users file at ``path``, created first if there is none (:meth:`create`)."""
        try:
            return cls.load(path)
        except CredentialsMissing:
            return cls.create(path)


@dataclass(frozen=True)
class SessionAuth:
    """Who one session is: its role in the deployment of ``robot``, and that deployment's
    users. ``feature`` is the daemon's feature name (``perception.name``), the one key
    perception may put to the daemon; required for the daemon's role.
    """

    role: Role
    users: DeploymentUsers
    robot: str = keys.DEFAULT_ROBOT
    feature: str = ""

    def __post_init__(self) -> None:
        keys.check_chunk("robot", self.robot)
        if self.role is Role.DAEMON:
            keys.check_chunk("feature", self.feature)

    def usrpwd(self) -> dict[str, str]:
        """``transport/auth/usrpwd``: present this role, check peers against the file."""
        return {
            "user": self.role.value,
            "password": self.users.password(self.role),
            "dictionary_file": str(self.users.path),
        }

    def gossip(self) -> dict[str, Any]:
        """``scouting/gossip``: the receivers never open links by gossip (module docstring);
        of two other peers, only the one with the greater Zenoh id opens it.

        Two peers that both open a link to each other at once ("always") can both lose it:
        Zenoh 1.10 refuses each side's link as a duplicate of the other's and never tries
        again, so a loaded machine left a session without its peer (1 mesh in 8 with two
        cores busy). With "greater-zid" one side opens it. A receiver opens nothing, so every
        other session must be the greater one: :meth:`zid` gives the receivers ids that
        Zenoh orders below every other role's.
        """
        if self.role.accepts_only:
            return {"autoconnect": []}
        return {
            "autoconnect": ["router", "peer"],
            "autoconnect_strategy": {"to_router": "greater-zid", "to_peer": "greater-zid"},
        }

    def zid(self) -> str:
        """``id``: a random Zenoh id (120 random bits) in this role's class.

        Zenoh orders ids by their little-endian bytes from the first (uhlc's ``ID`` derives
        its order on ``u128::to_le_bytes``), so the first byte decides between the classes:
        below 0x80 for the receivers, 0x80 and above for the others. Every other session is
        then greater than a receiver and opens the link to it (:meth:`gossip`);
        ``tests/transport/test_transport_auth.py`` checks that order against Zenoh with the
        closest ids the two classes allow.
        """
        raw = bytearray(secrets.token_bytes(16))
        raw[0] = (raw[0] & 0x7F) | (0x00 if self.role.accepts_only else 0x80)
        raw[15] |= 0x01  # never zero, which Zenoh refuses
        return format(int.from_bytes(raw, "little"), "x")

    def access_control(self) -> dict[str, Any] | None:
        """``access_control`` of this role's session (module docstring's table), or None
        for the roles that only authenticate."""
        if not self.role.accepts_only:
            return None
        robot = self.robot
        rules: list[dict[str, Any]] = [
            {
                "id": "send",
                "permission": "allow",
                "flows": ["egress"],
                "messages": list(_ALL_MESSAGES),
                "key_exprs": [keys.deployment(robot)],
            },
            {
                "id": "subscribe",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["declare_subscriber"],
                "key_exprs": [keys.deployment(robot)],
            },
        ]
        # A subject with no property matches every link, whether its user is known or not.
        subjects: list[dict[str, Any]] = [{"id": "any link"}]
        subjects += [{"id": r.value, "usernames": [r.value]} for r in Role]
        policies: list[dict[str, Any]] = [
            {"id": "everyone", "rules": ["send", "subscribe"], "subjects": ["any link"]}
        ]

        def grant(rule_id: str, user: Role, message: str, key_exprs: list[str]) -> None:
            rules.append(
                {
                    "id": rule_id,
                    "permission": "allow",
                    "flows": ["ingress"],
                    "messages": [message],
                    "key_exprs": key_exprs,
                }
            )
            policies.append({"id": rule_id, "rules": [rule_id], "subjects": [user.value]})

        if self.role is Role.DAEMON:
            grant("features", Role.PERCEPTION, "put", [keys.features(self.feature, robot)])
            grant(
                "ground truth", Role.SIM, "put", [keys.features(keys.GROUND_TRUTH_FEATURE, robot)]
            )
            grant("requests", Role.CLIENT, "query", [keys.goal(robot), keys.cmd(robot)])
        else:
            grant("frames", Role.SIM, "put", [keys.camera_rgbd(robot)])
            grant(  # [perception.source] kind = "markers" (no camera: the world's markers)
                "ground truth", Role.SIM, "put", [keys.features(keys.GROUND_TRUTH_FEATURE, robot)]
            )
        return {
            "enabled": True,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        }

    def settings(self) -> dict[str, Any]:
        """Every Zenoh config path this sets, with its value (``zenoh.Config`` keys)."""
        out: dict[str, Any] = {"id": self.zid(), "transport/auth/usrpwd": self.usrpwd()}
        for k, v in self.gossip().items():
            out[f"scouting/gossip/{k}"] = v
        acl = self.access_control()
        if acl is not None:
            out["access_control"] = acl
        return out

    def describe(self) -> str:
        """One line for logs: role, robot, users file (never a password)."""
        return f"Zenoh user {self.role.value!r} of robot {self.robot!r} ({self.users.path})"
