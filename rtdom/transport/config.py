"""Config section of a Zenoh session (``[zenoh]``): mode, endpoints, scouting, security.

The default keeps everything on this host: peer mode, listening on a loopback port chosen
by the OS, connecting nowhere, multicast scouting off. A deployment picks one process (the
controller daemon) to listen on a fixed loopback port and points the others at it::

    daemon:       listen = ["tcp/127.0.0.1:7447"]
    perception:   connect = ["tcp/127.0.0.1:7447"]

Peers that connect to the same peer learn about each other through Zenoh's gossip over
those links (no multicast) and connect to each other directly, which is why every peer keeps
a loopback listen endpoint (port 0 is fine): peers do not route traffic for other peers, so
a peer that listens nowhere only ever talks to the peer it connected to.

Security (on by default, ``access_control = true``; :mod:`rtdom.transport.auth` says what
listens where and who may command the robot): every session authenticates every link with
the deployment's own Zenoh users (user-password, one password per role, in a users file of
mode 0600 under ``credentials_dir``, or in a private runtime folder of the robot when that
is empty), and the daemon and perception sessions drop what a role may not send. Listening
beyond loopback is refused unless ``allow_remote = true``; reaching the daemon from another
host is meant to go through TLS endpoints, configured in a Zenoh JSON5 file named by
``config_file``, with a copy of the users file on that host.
"""

from __future__ import annotations

import dataclasses
import ipaddress
from dataclasses import dataclass
from typing import Literal

from rtdom.schema import param

__all__ = ["ZenohConfig", "ENDPOINT_PROTOCOLS", "endpoint_is_loopback"]

#: Zenoh link protocols accepted in endpoints (``proto/address``).
ENDPOINT_PROTOCOLS = frozenset(
    ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "vsock", "serial")
)
#: Protocols that never leave the host.
_LOCAL_PROTOCOLS = frozenset(("unixsock-stream", "unixpipe"))


def _split_endpoint(endpoint: str) -> tuple[str, str]:
    """(protocol, address) of ``proto/address[?metadata][#config]``; ValueError if malformed."""
    proto, sep, rest = endpoint.partition("/")
    address = rest.split("?", 1)[0].split("#", 1)[0]
    if not sep or proto not in ENDPOINT_PROTOCOLS or not address:
        valid = ", ".join(sorted(ENDPOINT_PROTOCOLS))
        raise ValueError(f"{endpoint!r} is not 'protocol/address' with protocol one of {valid}")
    return proto, address


def endpoint_is_loopback(endpoint: str) -> bool:
    """Whether a (valid) endpoint only reaches this host: 127.0.0.0/8, ::1, localhost, sockets."""
    proto, address = _split_endpoint(endpoint)
    if proto in _LOCAL_PROTOCOLS:
        return True
    host = address
    if host.startswith("["):  # [v6]:port
        host = host[1 : host.find("]")] if "]" in host else host[1:]
    elif host.count(":") == 1:  # v4:port or name:port
        host = host.rsplit(":", 1)[0]
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name other than localhost may resolve anywhere


@dataclass(frozen=True)
class ZenohConfig:
    """How a process opens its Zenoh session (see the module docstring for deployments)."""

    mode: Literal["peer", "client"] = param(
        "peer", "Zenoh node mode: peer (mesh on loopback) or client (through a router)"
    )
    listen: tuple[str, ...] = param(
        ("tcp/127.0.0.1:0",),
        "endpoints to listen on, e.g. tcp/127.0.0.1:7447 (port 0: any free port)",
    )
    connect: tuple[str, ...] = param(
        (), "endpoints to connect to (a peer's or router's listen endpoint)"
    )
    multicast_scouting: bool = param(
        False, "discover peers by UDP multicast (off: only listen/connect endpoints are used)"
    )
    shared_memory: bool = param(
        True, "Zenoh shared-memory transport between processes on this host"
    )
    allow_remote: bool = param(
        False, "allow listen endpoints beyond loopback (use TLS endpoints; rtdom.transport.auth)"
    )
    config_file: str = param(
        "",
        "Zenoh JSON5 file loaded first (TLS certificates, timeouts; its own authentication and "
        "access control only with access_control = false); the fields above override it",
    )
    access_control: bool = param(
        True,
        "authenticate every link with the deployment's Zenoh users and drop what a role may "
        "not send (rtdom.transport.auth); false: any process that reaches an endpoint may "
        "command the robot",
    )
    credentials_dir: str = param(
        "",
        "folder of the deployment's users file zenoh_users (folder 0700, file 0600; made by "
        "`rtdom credentials init`); empty: a private runtime folder of the robot name, made "
        "by the first process of the deployment",
    )
    hub_port: int = param(
        7447,
        "the deployment's hub: the daemon listens on tcp/127.0.0.1:<port> and every other "
        "rtdom process connects there (0: no hub, only the listen/connect endpoints)",
        ge=0,
        le=65535,
    )

    def as_hub(self) -> ZenohConfig:
        """The daemon's session: also listen on the hub port (replacing a port-0 listener)."""
        if self.hub_port == 0:
            return self
        hub = f"tcp/127.0.0.1:{self.hub_port}"
        listen = tuple(ep for ep in self.listen if not ep.endswith(":0") and ep != hub)
        return self.replace(listen=(*listen, hub))

    def as_client(self) -> ZenohConfig:
        """Every other process's session: also connect to the hub port."""
        if self.hub_port == 0:
            return self
        hub = f"tcp/127.0.0.1:{self.hub_port}"
        connect = tuple(ep for ep in self.connect if ep != hub)
        return self.replace(connect=(*connect, hub))

    def validate(self) -> None:
        for name in ("listen", "connect"):
            for i, endpoint in enumerate(getattr(self, name)):
                try:
                    _split_endpoint(endpoint)
                except ValueError as exc:
                    raise ValueError(f"{name}[{i}]: {exc}") from None
        if self.mode == "client":
            if self.listen:
                raise ValueError("listen: a client does not listen; leave it empty")
            if not self.connect:
                raise ValueError("connect: a client needs at least one endpoint to connect to")
        if not self.allow_remote:
            for i, endpoint in enumerate(self.listen):
                if not endpoint_is_loopback(endpoint):
                    raise ValueError(
                        f"listen[{i}]: {endpoint!r} is reachable from other hosts; set "
                        "allow_remote = true (with TLS endpoints in config_file) "
                        "or listen on 127.0.0.1"
                    )

    @classmethod
    def listening_on(cls, port: int, host: str = "127.0.0.1") -> ZenohConfig:
        """A peer that listens on ``tcp/{host}:{port}`` and connects nowhere (the hub)."""
        cfg = cls(listen=(f"tcp/{host}:{port}",), connect=(), hub_port=0)
        cfg.validate()
        return cfg

    @classmethod
    def connecting_to(cls, port: int, host: str = "127.0.0.1") -> ZenohConfig:
        """A peer that connects to ``tcp/{host}:{port}`` and listens on a free loopback port.

        It must listen somewhere: other peers of the same hub learn its endpoint by gossip
        and connect to it directly (peers do not route for each other), so a peer that
        listens nowhere can only talk to the hub itself.
        """
        cfg = cls(listen=("tcp/127.0.0.1:0",), connect=(f"tcp/{host}:{port}",), hub_port=0)
        cfg.validate()
        return cfg

    def replace(self, **changes: object) -> ZenohConfig:
        """A validated copy with ``changes`` applied (``dataclasses.replace`` + validate)."""
        cfg = dataclasses.replace(self, **changes)  # type: ignore[arg-type]
        cfg.validate()
        return cfg
