"""Zenoh sessions and the four ways rtdom uses them, with no work in any Zenoh callback.

(About 650 lines, over the project's ~500: the session and its four uses, each class small,
are kept together because they share the one rule that matters here, nothing but a stored
reference in a Zenoh callback, and the request / reply framing.)

- :func:`open_session` opens a session from a :class:`~rtdom.transport.config.ZenohConfig`
  and, with access control on (the default), the session's identity in its deployment
  (:class:`~rtdom.transport.auth.SessionAuth`: role and users file, see
  :mod:`rtdom.transport.auth` for who may send what).
- :class:`LatestValue` subscribes and keeps only the newest raw payload and its receive stamp;
  the consumer thread decodes on :meth:`~LatestValue.take` / :meth:`~LatestValue.peek`.
- :class:`MsgPublisher` encodes and puts; :class:`FramePublisher` does the same for camera
  frames through Zenoh shared memory.
- :class:`RequestServer` queues goal / command queries for the owner thread, which answers
  them in :meth:`~RequestServer.poll`; :func:`request` is the client side (``rtdom goal``,
  ``rtdom status``).

Zenoh runs callbacks on its own threads. A callback here only stores a reference (and, for
queries, appends to a bounded queue under a lock), so the Zenoh threads never wait on rtdom
work and rtdom code never runs on a Zenoh thread.
"""

from __future__ import annotations

import collections
import json
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic, TypeVar, overload

import zenoh

from rtdom.transport.auth import SessionAuth
from rtdom.transport.base import Message, MessageError, RequestTimeout, TransportError
from rtdom.transport.config import ZenohConfig
from rtdom.transport.messages import (
    MAX_TEXT_LEN,
    CmdReply,
    CmdRequest,
    GoalReply,
    GoalRequest,
    RgbdFrameMsg,
)
from rtdom.transport.put_worker import PutWorker
from rtdom.transport.threads import adopt_helper_priority, name_this_thread
from rtdom.transport.wakeup import Wakeup

try:  # the PyPI wheel has it; source builds without the shared-memory feature do not
    import zenoh.shm as _zshm

    HAVE_SHM = hasattr(_zshm, "ShmProvider")
except ImportError:  # pragma: no cover - depends on how zenoh was built
    _zshm = None  # type: ignore[assignment]
    HAVE_SHM = False

__all__ = [
    "HAVE_SHM",
    "zenoh_config",
    "open_session",
    "free_tcp_port",
    "Received",
    "LatestValue",
    "MsgPublisher",
    "FramePublisher",
    "RequestServer",
    "request",
]

M = TypeVar("M", bound=Message)
Req = TypeVar("Req", GoalRequest, CmdRequest)
Rep = TypeVar("Rep", GoalReply, CmdReply)

#: Default wait for a reply in :func:`request` [s].
DEFAULT_REQUEST_TIMEOUT_S = 2.0
#: Queued queries per :class:`RequestServer` before new ones are answered "busy".
DEFAULT_REQUEST_CAPACITY = 8
#: Shared-memory pool of a :class:`FramePublisher` [bytes]: 7 VGA RGB-D frames.
DEFAULT_FRAME_POOL_BYTES = 16 << 20


def zenoh_config(cfg: ZenohConfig, auth: SessionAuth | None = None) -> zenoh.Config:
    """The ``zenoh.Config`` for ``cfg``: its JSON5 file (if any), then rtdom's fields on top.

    rtdom always sets ``mode``, ``listen/endpoints``, ``connect/endpoints``,
    ``scouting/multicast/enabled`` and ``transport/shared_memory/enabled``; everything else
    (TLS certificates, timeouts) comes from ``cfg.config_file``. With ``cfg.access_control``
    (the default) it also sets, from ``auth``, ``transport/auth/usrpwd``, the gossip
    autoconnection and (daemon and perception) ``access_control``
    (:meth:`SessionAuth.settings`); a ``config_file`` that sets its own user-password
    authentication or access control is then refused rather than silently replaced.
    Raises TransportError when the file cannot be read or parsed, when access control is on
    and ``auth`` is None, or on that conflict.
    """
    cfg.validate()
    if cfg.access_control and auth is None:
        raise TransportError(
            "zenoh.access_control is on: this session needs its deployment's Zenoh user "
            "(a SessionAuth, see rtdom.transport.auth)"
        )
    if cfg.config_file:
        path = Path(cfg.config_file)
        if not path.is_file():
            raise TransportError(f"zenoh.config_file: {path} does not exist")
        try:
            conf = zenoh.Config.from_file(path)
        except zenoh.ZError as exc:
            raise TransportError(f"zenoh.config_file: {path}: {exc}") from None
        if cfg.access_control:
            _refuse_own_security(conf, path)
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(cfg.shared_memory))
    if cfg.access_control and auth is not None:
        for key, value in auth.settings().items():
            conf.insert_json5(key, json.dumps(value))
    return conf


def _refuse_own_security(conf: zenoh.Config, path: Path) -> None:
    """TransportError if the JSON5 file sets what rtdom's access control sets itself."""
    usrpwd = json.loads(conf.get_json("transport/auth/usrpwd"))
    acl_on = json.loads(conf.get_json("access_control/enabled"))
    if acl_on or any(v is not None for v in usrpwd.values()):
        what = "access_control" if acl_on else "transport/auth/usrpwd"
        raise TransportError(
            f"zenoh.config_file: {path} sets {what}, which rtdom sets itself while "
            "zenoh.access_control is on; remove it there, or set access_control = false "
            "to use your own"
        )


def open_session(cfg: ZenohConfig | None = None, auth: SessionAuth | None = None) -> zenoh.Session:
    """Open a Zenoh session (default config: loopback only, no multicast, access control).

    ``auth`` is the session's role in its deployment and the deployment's users file
    (required while ``cfg.access_control`` is on, ignored when it is off; see
    :func:`zenoh_config`). Raises TransportError when Zenoh refuses (a listen port already
    taken, a bad config file, no ``auth``). Connecting to an endpoint nobody listens on is
    not an error: Zenoh keeps retrying in the background, so processes may start in any
    order; neither is connecting to a session that refuses this one's credentials (there is
    simply no link, see :mod:`rtdom.transport.auth`). Close with ``session.close()`` or use
    the session as a context manager.
    """
    conf = zenoh_config(cfg or ZenohConfig(), auth)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise TransportError(f"cannot open Zenoh session: {exc}") from None


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` right now (tests, benchmarks, ad-hoc hubs).

    The OS may hand the port to someone else before it is used; on loopback in a test that
    race is negligible.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def free_udp_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """``n`` distinct UDP ports free on ``host`` right now (EGM tests and benchmarks): all
    bound at once, so they differ. Same caveat as :func:`free_tcp_port`."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    try:
        for s in socks:
            s.bind((host, 0))
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


def _is_matching(status: object) -> bool:
    """Whether a matching status says "matching".

    zenoh-python 1.10 returns a ``MatchingStatus`` object (always truthy) although its stub
    declares ``bool``; read its ``matching`` attribute, and accept a plain bool too.
    """
    return bool(getattr(status, "matching", status))


def _clip(text: str) -> str:
    return text if len(text) <= MAX_TEXT_LEN else text[: MAX_TEXT_LEN - 1] + "…"


@dataclass(frozen=True)
class Received(Generic[M]):
    """A decoded message with the local receive stamp and its arrival number."""

    msg: M
    recv_ns: int  # when the Zenoh callback stored it, time.monotonic_ns() [ns]
    count: int  # arrival number of this payload on this subscriber, from 1


class LatestValue(Generic[M]):
    """Latest-value subscriber: the callback keeps the newest payload, the consumer decodes.

    The Zenoh callback stores ``(payload, receive stamp, arrival number)`` and returns; older
    payloads are overwritten (a 30 Hz loop wants the newest feature vector, not a queue).
    The consumer thread (the daemon loop) calls :meth:`take` each tick: it decodes the
    newest payload if it has not been taken yet. A payload that fails to decode is counted
    in ``decode_errors`` (reason in ``last_error``) and reported as no value, unless the
    caller asks for the exception.

    Wake-up: the callback also sets a :class:`~rtdom.transport.wakeup.Wakeup`, so a consumer
    that has nothing to do until the next payload blocks in :meth:`wait` and wakes when it is
    stored, not at the next poll (the daemon waiting for a due frame, the perception process
    waiting for a camera frame). Signalling is one ``write``, not work.

    The consumer takes no lock the callback holds: the slot is one tuple, stored and read by
    a single reference assignment (atomic in CPython), and the wake-up is the kernel's. With
    a lock shared between the two, the daemon's SCHED_FIFO loop thread waited in :meth:`take`
    for the normal-priority callback thread that held it, milliseconds while the scheduler
    ran other work on that core (a traced deadline miss, :mod:`rtdom.transport.wakeup`).
    Callbacks (if Zenoh ran several at once) serialise on a lock of their own. One consumer
    thread per instance.
    """

    def __init__(self, session: zenoh.Session, key: str, msg_type: type[M]) -> None:
        self.key = key
        self.msg_type = msg_type
        self._store_lock = threading.Lock()  # between callbacks only, never the consumer
        self._arrived = Wakeup()
        self._slot: tuple[zenoh.ZBytes, int, int] | None = None
        self._arrivals = 0
        self._taken = 0
        self._cache: tuple[int, Received[M] | None] = (0, None)
        self.decode_errors = 0
        self.last_error = ""
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh thread: keep a reference to the payload (no copy, no decode), wake a waiter."""
        stamp = time.monotonic_ns()
        adopt_helper_priority()
        if not self._arrivals:
            name_this_thread(f"rtdom-cb-{self.key.rsplit('/', 1)[-1]}")
        with self._store_lock:
            self._arrivals += 1
            self._slot = (sample.payload, stamp, self._arrivals)  # one atomic store
        self._arrived.signal()

    @property
    def arrivals(self) -> int:
        """Payloads received so far (including overwritten and undecodable ones)."""
        return self._arrivals

    def take(self, *, raise_errors: bool = False) -> Received[M] | None:
        """The newest message if it arrived since the last ``take``, else None.

        Consumer thread. Decodes at most one payload. With ``raise_errors`` a malformed
        payload raises :class:`MessageError` instead of returning None (it is still counted).
        """
        slot = self._slot
        if slot is None or slot[2] == self._taken:
            return None
        self._taken = slot[2]
        return self._decode(slot, raise_errors)

    def peek(self, *, raise_errors: bool = False) -> Received[M] | None:
        """The newest message whether taken or not (None before the first valid one)."""
        slot = self._slot
        if slot is None:
            return None
        return self._decode(slot, raise_errors)

    def wait(self, timeout_s: float) -> bool:
        """Block until a payload not yet taken is stored, or ``timeout_s`` [s] passes; True
        if there is one (then :meth:`take` returns it, or None if it does not decode).

        Consumer thread. Woken by the callback (class docstring), so it returns as soon as
        the payload is stored, without polling; one that finds a payload returns without
        blocking. Clear, check, wait (:mod:`rtdom.transport.wakeup`): a payload stored
        between the check and the wait ends the wait at once.
        """
        deadline = time.monotonic() + max(timeout_s, 0.0)
        while True:
            self._arrived.clear()
            if self._untaken():
                return True
            left = deadline - time.monotonic()
            if left <= 0.0 or not self._arrived.wait(left):
                return self._untaken()

    def _untaken(self) -> bool:
        """Whether a payload not yet taken is stored."""
        slot = self._slot
        return slot is not None and slot[2] != self._taken

    def _decode(
        self, slot: tuple[zenoh.ZBytes, int, int], raise_errors: bool
    ) -> Received[M] | None:
        payload, stamp, count = slot
        cached_count, cached = self._cache
        if cached_count == count and (cached is not None or not raise_errors):
            return cached
        try:
            msg = self.msg_type.decode(payload.to_bytes())
        except MessageError as exc:
            if cached_count != count:  # count each bad payload once, however often peeked
                self.decode_errors += 1
                self.last_error = str(exc)
                self._cache = (count, None)
            if raise_errors:
                raise
            return None
        received = Received(msg, stamp, count)
        self._cache = (count, received)
        return received

    def close(self) -> None:
        """Undeclare the subscriber (idempotent)."""
        self._sub.undeclare()
        self._arrived.close()

    def __enter__(self) -> LatestValue[M]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class MsgPublisher:
    """Encode-and-put publisher for one key (features, state, events).

    ``put`` never raises: a failed put (session closed, message over its size cap) returns
    False, is counted in ``errors`` and described in ``last_error``, so a control loop can
    count it as telemetry instead of unwinding. Express mode sends each message at once
    instead of batching (lower latency at 30 Hz); congestion drops rather than blocks.
    With a :class:`~rtdom.transport.put_worker.PutWorker` the put itself runs on the
    worker's thread (the daemon's state and events: no network I/O on the loop thread).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        *,
        express: bool = True,
        worker: PutWorker | None = None,
    ) -> None:
        self.key = key
        self._pub = session.declare_publisher(
            key, express=express, congestion_control=zenoh.CongestionControl.DROP
        )
        self._worker = worker
        self.puts = 0
        self.errors = 0
        self.last_error = ""

    @property
    def matching(self) -> bool:
        """Whether any subscriber for this key is known (a put now would reach it)."""
        return _is_matching(self._pub.matching_status)

    def put(self, msg: Message, *, attachment: bytes | None = None) -> bool:
        """Encode ``msg`` and publish it. Caller's thread; returns False on failure.

        With a ``worker`` the caller only encodes, and the put runs on the worker's thread:
        True then means handed over (a failed put is counted by the worker), False that
        the message could not be encoded or the worker's queue was full.
        ``attachment``: optional bytes carried beside the payload (tracing, benchmarks).
        """
        try:
            data = msg.encode()
            if self._worker is None:
                self._pub.put(data, attachment=attachment)
            elif not self._worker.submit(self._pub, data, attachment):
                self.errors += 1
                self.last_error = (
                    f"{self.key}: the put worker is closed or its queue is full; message dropped"
                )
                return False
        except (MessageError, zenoh.ZError) as exc:
            self.errors += 1
            self.last_error = str(exc)
            return False
        self.puts += 1
        return True

    def close(self) -> None:
        """Undeclare the publisher (idempotent)."""
        self._pub.undeclare()

    def __enter__(self) -> MsgPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class FramePublisher:
    """Camera-frame publisher through Zenoh shared memory, with a plain-put fallback.

    Each frame is encoded, copied into a buffer from a POSIX shared-memory pool and put; a
    subscriber in another process on this host receives a reference to that buffer instead of
    the bytes over TCP (Zenoh sends the bytes as usual to peers without shared memory, e.g.
    on another host). Fallback: when shared memory is unavailable (Zenoh built without it, the
    pool cannot be created) or the pool is exhausted (subscribers still hold every buffer),
    the frame goes as a normal put; ``shm_puts`` / ``plain_puts`` count which path was used.
    Allocation never blocks (GarbageCollect policy, not BlockOn): a camera loop must not
    wait for a slow subscriber.

    Measured here (tools/bench_channel.py, 640×480 RGB-D, encode included): p50 0.24 ms
    through shared memory against 1.07 ms as bytes over loopback TCP. With shared memory
    enabled in the sessions, Zenoh 1.10's transport optimisation also moves plain puts
    larger than 3 KB through its own pool, so the fallback path stays fast on one host.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        *,
        pool_bytes: int = DEFAULT_FRAME_POOL_BYTES,
        use_shm: bool = True,
    ) -> None:
        if pool_bytes <= 0:
            raise ValueError(f"pool_bytes: must be > 0 (got {pool_bytes})")
        self.key = key
        self._pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP)
        self._provider: Any = None
        self.shm_error = ""
        if use_shm and HAVE_SHM:
            try:
                self._provider = _zshm.ShmProvider.default_backend(pool_bytes)
            except zenoh.ZError as exc:
                self.shm_error = f"shared-memory pool unavailable: {exc}"
        elif use_shm:
            self.shm_error = "zenoh was built without shared memory"
        self.shm_puts = 0
        self.plain_puts = 0
        self.errors = 0
        self.last_error = ""

    @property
    def matching(self) -> bool:
        """Whether any subscriber for this key is known (a put now would reach it)."""
        return _is_matching(self._pub.matching_status)

    @property
    def shm_enabled(self) -> bool:
        """Whether frames go through the shared-memory pool (when it has room)."""
        return self._provider is not None

    def put(self, frame: RgbdFrameMsg, *, attachment: bytes | None = None) -> bool:
        """Publish ``frame``; camera thread. Returns False (and counts) on failure."""
        try:
            data = frame.encode()
        except MessageError as exc:
            self.errors += 1
            self.last_error = str(exc)
            return False
        if self._provider is not None:
            try:
                buf = self._provider.alloc(len(data), policy=_zshm.GarbageCollect())
            except zenoh.ZError as exc:  # pool exhausted: fall back to a normal put
                self.shm_error = f"shared-memory pool exhausted: {exc}"
            else:
                buf[0 : len(data)] = data
                return self._put(buf, attachment, shm=True)
        return self._put(data, attachment, shm=False)

    def _put(self, payload: Any, attachment: bytes | None, *, shm: bool) -> bool:
        try:
            self._pub.put(payload, attachment=attachment)
        except zenoh.ZError as exc:
            self.errors += 1
            self.last_error = str(exc)
            return False
        if shm:
            self.shm_puts += 1
        else:
            self.plain_puts += 1
        return True

    def close(self) -> None:
        """Undeclare the publisher (idempotent); the pool is freed with the last buffer."""
        self._pub.undeclare()

    def __enter__(self) -> FramePublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RequestServer(Generic[Req, Rep]):
    """Queryable for goals or commands, answered by the owner thread.

    The Zenoh callback appends the query to a bounded FIFO and returns. The owner (the
    daemon loop, once per tick) calls :meth:`poll` with a handler that turns a decoded
    request into a reply; decoding, the handler and the reply all run on the owner's thread.

    Full queue: the new query is answered at once with a precomputed rejection ("busy")
    rather than dropping the oldest. Every query has a client waiting on it; a silent drop
    would leave that client waiting for its whole timeout, and an older goal is no less
    valid than a newer one. Malformed requests get a rejection naming the bad field.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        request_type: type[Req],
        reply_type: type[Rep],
        *,
        capacity: int = DEFAULT_REQUEST_CAPACITY,
    ) -> None:
        if request_type.REPLY is not reply_type:
            raise ValueError(
                f"reply_type: {request_type.__name__} is answered by "
                f"{request_type.REPLY.__name__}, not {reply_type.__name__}"
            )
        if capacity < 1:
            raise ValueError(f"capacity: must be >= 1 (got {capacity})")
        self.key = key
        self.request_type: type[Req] = request_type
        self.reply_type: type[Rep] = reply_type
        self.capacity = capacity
        # The owner thread (the daemon's loop) takes no lock a callback holds: the queue is a
        # deque (append / popleft atomic in CPython) and the wake-up the kernel's
        # (rtdom.transport.wakeup); callbacks serialise on their own lock for the capacity.
        self._store_lock = threading.Lock()
        self._arrived = Wakeup()
        self._queue: collections.deque[tuple[zenoh.Query, int]] = collections.deque()
        self._busy = reply_type.rejected(
            f"busy: {capacity} requests already queued on {key}; retry later"
        ).encode()
        self.received = 0
        self.busy_replies = 0
        self.malformed = 0
        self.reply_errors = 0
        self._queryable = session.declare_queryable(key, self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        """Zenoh thread: queue the query, or answer "busy" with precomputed bytes."""
        adopt_helper_priority()
        if not self.received:
            name_this_thread(f"rtdom-q-{self.key.rsplit('/', 1)[-1]}")
        with self._store_lock:
            self.received += 1
            queued = len(self._queue) < self.capacity
            if queued:
                self._queue.append((query, time.monotonic_ns()))
            else:
                self.busy_replies += 1
        if queued:
            self._arrived.signal()
            return
        try:
            query.reply(self.key, self._busy)
        except zenoh.ZError:
            self.reply_errors += 1
        finally:
            query.drop()

    @property
    def pending(self) -> int:
        """Queries waiting for :meth:`poll`."""
        return len(self._queue)

    def poll(
        self,
        handler: Callable[[Req], Rep],
        *,
        max_requests: int | None = None,
        timeout_s: float = 0.0,
    ) -> int:
        """Answer queued requests with ``handler``; owner thread. Returns how many.

        Waits up to ``timeout_s`` [s] for the first request (0: do not wait, the daemon's
        case). Each request is decoded; a malformed one is rejected with the reason, a valid
        one is passed to ``handler`` and its reply is sent. If ``handler`` raises, the client
        gets an "internal error" rejection and the exception propagates (a handler bug must
        not go unnoticed, nor leave a client waiting).
        """
        handled = 0
        if timeout_s > 0.0:
            self._arrived.clear()
            if not self._queue:
                self._arrived.wait(timeout_s)
        while max_requests is None or handled < max_requests:
            try:
                query, _ = self._queue.popleft()
            except IndexError:
                break
            handled += 1
            try:
                self._answer(query, handler)
            finally:
                query.drop()
        return handled

    def _answer(self, query: zenoh.Query, handler: Callable[[Req], Rep]) -> None:
        payload = query.payload
        if payload is None:
            self.malformed += 1
            self._reply(query, self.reply_type.rejected("request has no payload"))
            return
        try:
            req = self.request_type.decode(payload.to_bytes())
        except MessageError as exc:
            self.malformed += 1
            self._reply(query, self.reply_type.rejected(_clip(f"malformed request: {exc}")))
            return
        try:
            reply = handler(req)
            if not isinstance(reply, self.reply_type):
                raise TypeError(
                    f"handler returned {type(reply).__name__}, expected {self.reply_type.__name__}"
                )
        except Exception as exc:
            self._reply(
                query,
                self.reply_type.rejected(_clip(f"internal error: {type(exc).__name__}: {exc}")),
            )
            raise
        self._reply(query, reply)

    def _reply(self, query: zenoh.Query, reply: Rep) -> None:
        try:
            query.reply(self.key, reply.encode())
        except (zenoh.ZError, MessageError):  # client gone / reply over its cap: count it
            self.reply_errors += 1

    def close(self) -> None:
        """Undeclare the queryable and reject what is still queued (idempotent)."""
        self._queryable.undeclare()
        with self._store_lock:
            queued = list(self._queue)
            self._queue.clear()
        self._arrived.close()
        closing = self.reply_type.rejected("shutting down")
        for query, _ in queued:
            try:
                self._reply(query, closing)
            finally:
                query.drop()

    def __enter__(self) -> RequestServer[Req, Rep]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@overload
def request(
    session: zenoh.Session, key: str, msg: GoalRequest, timeout_s: float = ...
) -> GoalReply: ...
@overload
def request(
    session: zenoh.Session, key: str, msg: CmdRequest, timeout_s: float = ...
) -> CmdReply: ...
def request(
    session: zenoh.Session,
    key: str,
    msg: GoalRequest | CmdRequest,
    timeout_s: float = DEFAULT_REQUEST_TIMEOUT_S,
) -> GoalReply | CmdReply:
    """Send ``msg`` as a query on ``key`` and return the decoded reply; caller's thread.

    Waits up to ``timeout_s`` [s] in total: first for a matching queryable to be known (a
    session that has just connected may not have received the daemon's declarations yet),
    then for the reply. Raises :class:`RequestTimeout` when nothing answers in time,
    :class:`TransportError` for other Zenoh failures and :class:`MessageError` when the
    reply is not a valid reply message.
    """
    if not timeout_s > 0.0:
        raise ValueError(f"timeout_s: must be > 0 (got {timeout_s})")
    reply_type = type(msg).REPLY
    payload = msg.encode()
    deadline = time.monotonic() + timeout_s
    try:  # the querier only tells when a queryable is known; the query itself is session.get
        querier = session.declare_querier(key)
    except zenoh.ZError as exc:
        raise TransportError(f"{key}: cannot query: {exc}") from None
    try:
        while not _is_matching(querier.matching_status):
            if time.monotonic() >= deadline:
                raise RequestTimeout(
                    f"{key}: nothing answers there (is the daemon running and connected, "
                    "and is this session one of its users?)"
                )
            time.sleep(0.001)
        remaining = max(deadline - time.monotonic(), 1e-3)
        try:
            replies = session.get(key, payload=payload, timeout=remaining)
            for reply in replies:
                ok = reply.ok
                if ok is not None:
                    return reply_type.decode(ok.payload.to_bytes())
                err = reply.err
                text = err.payload.to_bytes().decode("utf-8", "replace") if err else "?"
                if text.strip().lower() == "timeout":
                    raise RequestTimeout(f"{key}: no reply within {timeout_s} s")
                raise TransportError(f"{key}: error reply: {text}")
        except zenoh.ZError as exc:
            raise TransportError(f"{key}: query failed: {exc}") from None
        raise RequestTimeout(f"{key}: no reply within {timeout_s} s")
    finally:
        querier.undeclare()
