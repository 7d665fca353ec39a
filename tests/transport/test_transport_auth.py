"""Zenoh access control with real sessions on loopback: users files, authentication, roles.

The receivers (a daemon-user hub, a perception-user peer) run the access control rtdom
builds (rtdom.transport.auth); the senders are sessions with no credentials, with another
deployment's, and with each role of the right deployment. A negative ("not delivered") is
shown beside a positive sent at the same time on the same key, so a message that was let
through would be among the ones that arrive.
"""

from __future__ import annotations

import json
import os
import stat
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from rtdom.transport import keys
from rtdom.transport.auth import (
    USERS_FILE,
    CredentialsError,
    CredentialsMissing,
    DeploymentUsers,
    Role,
    SessionAuth,
    private_dir,
)
from rtdom.transport.base import RequestTimeout, TransportError
from rtdom.transport.config import ZenohConfig
from rtdom.transport.messages import (
    CmdReply,
    CmdRequest,
    Command,
    FeatureMsg,
    GoalReply,
    GoalRequest,
)
from rtdom.transport.session import RequestServer, request, zenoh_config
from rtdom.transport.testing import (
    DEFAULT_FEATURE,
    loopback_auth,
    loopback_sessions,
    make_users,
    open_loopback_hub,
    open_loopback_peer,
    wait_until,
)
from rtdom.vocabulary import GoalMode

TIMEOUT_S = 5.0  # generous: CI machines are slow and shared
#: How long each sender publishes beside the positive control [s].
SEND_S = 1.0
#: A query that must not be answered: given this long [s].
UNANSWERED_S = 1.0
GOAL = GoalRequest(GoalMode.SINGLE, np.array([[0.1, 0.2, 0.3]]), 0.01, 10.0, DEFAULT_FEATURE)


# ------------------------------------------------------------------------ the users file


def test_users_file_is_private_and_complete(tmp_path: Path) -> None:
    folder = tmp_path / "creds"
    users = DeploymentUsers.create(folder / USERS_FILE)
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    assert stat.S_IMODE(users.path.stat().st_mode) == 0o600
    again = DeploymentUsers.load(users.path)
    assert again.passwords == users.passwords and set(users.passwords) == set(Role)
    assert len(set(users.passwords.values())) == len(Role)  # one password per role
    assert all(len(pw) >= 40 for pw in users.passwords.values())  # 256 random bits
    lines = users.path.read_text().splitlines()
    assert sorted(line.split(":")[0] for line in lines) == sorted(r.value for r in Role)


def test_users_file_open_to_others_or_incomplete_is_refused(tmp_path: Path) -> None:
    users = DeploymentUsers.create(tmp_path / "c" / USERS_FILE)
    os.chmod(users.path, 0o640)
    with pytest.raises(CredentialsError, match=r"open to other users \(mode 0640\); run chmod 600"):
        DeploymentUsers.load(users.path)
    os.chmod(users.path, 0o600)
    os.chmod(users.path.parent, 0o755)
    with pytest.raises(CredentialsError, match=r"open to other users \(mode 0755\); run chmod 700"):
        DeploymentUsers.load(users.path)
    os.chmod(users.path.parent, 0o700)
    users.path.write_text("daemon:x\nclient:y\n")
    with pytest.raises(CredentialsError, match=r"no password for perception, sim"):
        DeploymentUsers.load(users.path)
    users.path.write_text("daemon x\n")
    with pytest.raises(CredentialsError, match=r":1: not a 'user:password' line"):
        DeploymentUsers.load(users.path)
    with pytest.raises(CredentialsMissing, match=r"does not exist"):
        DeploymentUsers.load(tmp_path / "nowhere" / USERS_FILE)
    link = tmp_path / "link"
    link.symlink_to(tmp_path / "c", target_is_directory=True)
    with pytest.raises(CredentialsError, match=r"symbolic link"):
        private_dir(link)


def test_processes_that_start_together_share_one_users_file(tmp_path: Path) -> None:
    path = tmp_path / "robot" / USERS_FILE
    with ThreadPoolExecutor(8) as pool:
        got = list(pool.map(lambda _: DeploymentUsers.ensure(path), range(16)))
    assert all(u.passwords == got[0].passwords for u in got)
    assert sorted(p.name for p in path.parent.iterdir()) == [USERS_FILE]  # no leftovers


def test_access_control_needs_an_identity_and_owns_its_settings(tmp_path: Path) -> None:
    with pytest.raises(TransportError, match=r"needs its deployment's Zenoh user"):
        zenoh_config(ZenohConfig())
    own = tmp_path / "own.json5"
    own.write_text("{ access_control: { enabled: true, default_permission: 'allow' } }")
    with pytest.raises(TransportError, match=r"sets access_control, which rtdom sets itself"):
        zenoh_config(ZenohConfig(config_file=str(own)), loopback_auth())
    own.write_text("{ transport: { auth: { usrpwd: { user: 'me', password: 'pw' } } } }")
    with pytest.raises(TransportError, match=r"sets transport/auth/usrpwd"):
        zenoh_config(ZenohConfig(config_file=str(own)), loopback_auth())
    # Off: the file's own security is used as written, and no identity is needed.
    conf = zenoh_config(ZenohConfig(config_file=str(own), access_control=False))
    assert '"me"' in conf.get_json("transport/auth/usrpwd/user")


def test_the_daemon_and_perception_deny_by_default_and_never_connect_by_gossip() -> None:
    daemon = loopback_auth(Role.DAEMON, robot="lab-1", feature="shape")
    acl = daemon.access_control()
    assert acl is not None and acl["default_permission"] == "deny"
    granted = {
        (p["subjects"][0], r["messages"][0], k)
        for p in acl["policies"]
        for r in acl["rules"]
        if r["id"] in p["rules"] and r["flows"] == ["ingress"] and p["subjects"] != ["any link"]
        for k in r["key_exprs"]
    }
    assert granted == {
        ("perception", "put", "rtdom/lab-1/features/shape"),
        ("sim", "put", "rtdom/lab-1/features/gt_markers"),
        ("client", "query", "rtdom/lab-1/goal"),
        ("client", "query", "rtdom/lab-1/cmd"),
    }
    assert daemon.gossip() == {"autoconnect": []}
    assert loopback_auth(Role.PERCEPTION).gossip() == {"autoconnect": []}
    for role in (Role.SIM, Role.CLIENT):  # they connect to the receivers; no access control
        auth = loopback_auth(role)
        assert auth.access_control() is None and auth.gossip()["autoconnect"]
    with pytest.raises(ValueError, match="feature"):
        SessionAuth(Role.DAEMON, daemon.users, "lab-1", "")


def _zid(first: int, fill: int) -> str:
    """A Zenoh id whose little-endian bytes are ``first`` then fifteen ``fill`` bytes."""
    return format(int.from_bytes(bytes([first] + [fill] * 15), "little"), "x")


def test_zids_put_every_receiver_below_every_other_role() -> None:
    for role in Role:
        for _ in range(50):
            first = int(loopback_auth(role).zid(), 16) & 0xFF  # the byte Zenoh compares first
            assert (first < 0x80) == role.accepts_only


def test_a_sim_with_the_least_id_of_its_class_opens_the_link_to_the_greatest_perception(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The order :meth:`SessionAuth.zid` relies on, checked against Zenoh: the closest ids
    the classes allow. Were Zenoh to order ids by value (most significant byte first), the
    perception id here would be the greater and the sim would never open the link, which
    perception never opens (it only accepts)."""
    ids = {Role.DAEMON: _zid(0x01, 0x00), Role.PERCEPTION: _zid(0x7F, 0xFF)}
    ids[Role.SIM] = _zid(0x80, 0x00)
    monkeypatch.setattr(SessionAuth, "zid", lambda self: ids[self.role])
    with loopback_sessions(3, roles=(Role.DAEMON, Role.PERCEPTION, Role.SIM)) as sessions:
        perception, sim = sessions[1], sessions[2]
        assert str(perception.info.zid()) == ids[Role.PERCEPTION]
        assert str(sim.info.zid()) in {str(z) for z in perception.info.peers_zid()}


# ------------------------------------------------------------- who gets what through


class _Daemon:
    """A daemon-user hub: goal and cmd servers answered by an owner thread, the feature
    subscriber (raw callback: every arrival is kept, with its sender's name)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.goals: RequestServer[GoalRequest, GoalReply] = RequestServer(
            session, keys.goal(), GoalRequest, GoalReply
        )
        self.cmds: RequestServer[CmdRequest, CmdReply] = RequestServer(
            session, keys.cmd(), CmdRequest, CmdReply
        )
        self.features: list[str] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(keys.features(DEFAULT_FEATURE), self._on_feature)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _on_feature(self, sample: zenoh.Sample) -> None:
        name = FeatureMsg.decode(sample.payload.to_bytes()).name
        with self._lock:
            self.features.append(name)

    def senders(self) -> set[str]:
        with self._lock:
            return set(self.features)

    def _serve(self) -> None:
        while not self._stop.is_set():
            self.goals.poll(lambda req: GoalReply(True, "", 1), timeout_s=0.01)
            self.cmds.poll(lambda req: CmdReply(True, "", {"mode": "idle"}))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self._sub.undeclare()
        self.goals.close()
        self.cmds.close()


@pytest.fixture()
def daemon() -> Iterator[tuple[_Daemon, int]]:
    hub, port = open_loopback_hub(auth=loopback_auth(Role.DAEMON))
    d = _Daemon(hub)
    try:
        yield d, port
    finally:
        d.close()
        hub.close()


def _publish_beside(
    senders: dict[str, zenoh.Session], key: str, control: zenoh.Session, make: Callable[[str], Any]
) -> None:
    """Every sender and the control put on ``key`` in turn for :data:`SEND_S` [s]."""
    pubs = {name: s.declare_publisher(key) for name, s in senders.items()}
    control_pub = control.declare_publisher(key)
    try:
        end = time.monotonic() + SEND_S
        while time.monotonic() < end:
            for name, pub in pubs.items():
                pub.put(make(name))
            control_pub.put(make("control"))
            time.sleep(0.02)
    finally:
        for pub in (*pubs.values(), control_pub):
            pub.undeclare()


def _feature(name: str) -> bytes:
    return FeatureMsg(name, np.zeros(3), True, "", 1, time.monotonic_ns()).encode()


def _raw_session(port: int, usrpwd: dict[str, str] | None) -> zenoh.Session:
    """A plain Zenoh session pointed at the hub, as a foreign program would open it."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    if usrpwd is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
    return zenoh.open(conf)


def test_without_the_deployments_users_nothing_gets_through(daemon: tuple[_Daemon, int]) -> None:
    d, port = daemon
    other = make_users()  # another deployment's users file: right user names, wrong passwords
    strangers = {
        "nobody": _raw_session(port, None),
        "wrong-password": open_loopback_peer(
            port, auth=loopback_auth(Role.PERCEPTION, users=other)
        ),
        "no-dictionary": _raw_session(
            port, {"user": "perception", "password": other.password(Role.PERCEPTION)}
        ),
    }
    control = open_loopback_peer(port, auth=loopback_auth(Role.PERCEPTION))
    try:
        assert wait_until(lambda: len(control.info.peers_zid()) >= 1, TIMEOUT_S)
        _publish_beside(strangers, keys.features(DEFAULT_FEATURE), control, _feature)
        assert wait_until(lambda: "control" in d.senders(), TIMEOUT_S)
        assert d.senders() == {"control"}  # not one of theirs reached the subscriber
        for name, s in strangers.items():
            assert not list(s.info.peers_zid()), f"{name} got a Zenoh link"
            for msg in (GOAL, CmdRequest(Command.STOP)):
                with pytest.raises(RequestTimeout, match="nothing answers there"):
                    request(s, keys.goal() if msg is GOAL else keys.cmd(), msg, UNANSWERED_S)
        assert d.goals.received == 0 and d.cmds.received == 0
    finally:
        for s in (*strangers.values(), control):
            s.close()


def test_each_user_gets_only_its_role_through(daemon: tuple[_Daemon, int]) -> None:
    d, port = daemon
    users = {
        r: open_loopback_peer(port, auth=loopback_auth(r)) for r in Role if r is not Role.DAEMON
    }
    try:
        assert wait_until(lambda: all(s.info.peers_zid() for s in users.values()), TIMEOUT_S)
        client = users[Role.CLIENT]
        # Only the client user's goals and commands are answered...
        reply = request(client, keys.goal(), GOAL, TIMEOUT_S)
        assert reply.accepted and reply.goal_id == 1
        assert request(client, keys.cmd(), CmdRequest(Command.STATUS), TIMEOUT_S).ok
        for role in (Role.PERCEPTION, Role.SIM):
            with pytest.raises(RequestTimeout):
                request(users[role], keys.goal(), GOAL, UNANSWERED_S)
            with pytest.raises(RequestTimeout):
                request(users[role], keys.cmd(), CmdRequest(Command.STOP), UNANSWERED_S)
        assert d.goals.received == 1 and d.cmds.received == 1  # theirs never arrived
        # ...and only the perception user's features reach the daemon's subscriber.
        senders = {r.value: users[r] for r in (Role.CLIENT, Role.SIM)}
        _publish_beside(senders, keys.features(DEFAULT_FEATURE), users[Role.PERCEPTION], _feature)
        assert wait_until(lambda: "control" in d.senders(), TIMEOUT_S)
        assert d.senders() == {"control"}
        # A put on a wildcard key would reach the subscriber too: refused as well.
        users[Role.CLIENT].put(keys.all_features(), _feature("wildcard"))
        users[Role.PERCEPTION].put(keys.features(DEFAULT_FEATURE), _feature("last"))
        assert wait_until(lambda: "last" in d.senders(), TIMEOUT_S)
        assert "wildcard" not in d.senders()
    finally:
        for s in users.values():
            s.close()


def test_perception_takes_camera_frames_only_from_the_sim_user() -> None:
    roles = [Role.DAEMON, Role.PERCEPTION, Role.SIM, Role.CLIENT]
    with loopback_sessions(4, roles=roles) as (_hub, perception, sim, client):
        got: list[bytes] = []
        lock = threading.Lock()

        def on_frame(sample: zenoh.Sample) -> None:
            with lock:
                got.append(sample.payload.to_bytes())

        sub = perception.declare_subscriber(keys.camera_rgbd(), on_frame)
        try:
            _publish_beside({"client": client}, keys.camera_rgbd(), sim, str.encode)
            assert wait_until(lambda: b"control" in got, TIMEOUT_S)
            with lock:
                assert set(got) == {b"control"}
        finally:
            sub.undeclare()
