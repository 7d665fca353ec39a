"""Shared-memory latest-value channel: one writer, many readers, a seqlock, no allocation.

Used on the robot PC for the 250 Hz paths that must not wait on anything: joint targets
daemon → servo and measured joints servo → daemon (names in :mod:`rtdom.transport.keys`).
A channel carries one fixed-size float64 vector plus a stamp; a reader always gets the
newest complete value, never a mix of two writes, and never blocks the writer.

Layout of the POSIX shared-memory segment (created by name with
``multiprocessing.shared_memory``), all little-endian int64 unless noted::

    offset   0  magic "RTDMSHM1", layout version, payload length n, 0   (written once)
    offset  64  seq, stamp_ns                                          (own cache line)
    offset 128  payload: n float64

Seqlock protocol. ``seq`` is even when the payload is stable and odd while the writer is
changing it. Writer: ``seq += 1`` (odd); write stamp and payload; ``seq += 1`` (even).
Reader: load ``seq`` (s1); if odd, retry; copy stamp and payload into its own buffers; load
``seq`` again (s2); accept only if s1 == s2. A reader whose copy overlapped a write sees
s1 != s2 (or an odd s1) and retries, so a torn copy is never returned.

Why this is correct from Python with numpy:

- Each ``seq`` load and store is one aligned 8-byte access (memoryview item of format
  ``q`` on an 8-byte aligned offset), which x86-64 performs atomically.
- Each step is a separate call into C code (memoryview item access, ``np.copyto``); neither
  the C compiler nor the interpreter can move memory accesses of one call into another, so
  the accesses are issued in program order.
- On x86-64 (TSO) stores become visible to other cores in program order and loads are not
  reordered with older loads. So a reader that sees the final even ``seq`` also sees every
  payload store before it, and its payload loads happen after its s1 load and before its
  s2 load, which is exactly what the s1 == s2 test relies on. Python offers no portable
  memory fence, so on weakly ordered CPUs (aarch64) this argument does not hold;
  :class:`ShmChannelWriter` warns there.
- ``seq`` only grows (int64; 2^62 writes at 250 Hz is 10^8 years), so an ABA mix-up of
  two writes with the same even ``seq`` cannot happen; the writer validates its input
  before making ``seq`` odd, so a failed write cannot leave it odd.

Lifetime. The writer creates the segment and unlinks it on :meth:`ShmChannelWriter.close`
(the creator's multiprocessing resource tracker also unlinks it if the writer process dies).
Readers map it read-only without registering it with a resource tracker (so a reader's exit
never unlinks the writer's segment). A reader attaching to a name that does not exist gets
:class:`~rtdom.transport.base.ChannelNotFoundError`. A writer that dies mid-write leaves
``seq`` odd: readers then get :data:`BUSY` and their staleness checks take over.
"""

from __future__ import annotations

import contextlib
import mmap
import os
import platform
import time
import warnings
from multiprocessing import shared_memory
from typing import Any

import numpy as np

from rtdom.transport.base import ChannelError, ChannelNotFoundError

try:
    import _posixshmem  # CPython's own binding, used by multiprocessing.shared_memory
except ImportError:  # pragma: no cover - non-POSIX platforms
    _posixshmem = None

__all__ = ["ShmChannelWriter", "ShmChannelReader", "NEVER_WRITTEN", "BUSY", "MAX_PAYLOAD_LEN"]

#: ``read`` result: the writer has not written yet (``out`` untouched).
NEVER_WRITTEN = 0
#: ``read`` result: every attempt overlapped a write (or the writer died mid-write).
BUSY = -1
#: Largest payload [float64 elements] (1 MiB).
MAX_PAYLOAD_LEN = 1 << 17

_MAGIC = int.from_bytes(b"RTDMSHM1", "little")
_LAYOUT_VERSION = 1
# Indices into the int64 view of the first 128 bytes.
_I_MAGIC, _I_VERSION, _I_LEN = 0, 1, 2
_I_SEQ, _I_STAMP = 8, 9  # offset 64: the hot cache line, apart from the static header
_HEADER_BYTES = 128
_INT64_MAX = (1 << 63) - 1
#: Reader retries before yielding the CPU to a (possibly preempted) writer.
_SPINS_BEFORE_YIELD = 64
_TSO_MACHINES = frozenset(("x86_64", "amd64", "i386", "i686", "x86"))


def _check_name(name: str) -> str:
    if not isinstance(name, str) or not name or "/" in name or len(name) > 200:
        raise ValueError(f"name: must be a non-empty string without '/' (got {name!r})")
    return name


def _check_len(n: int) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_PAYLOAD_LEN:
        raise ValueError(f"n: payload length must be an int in [1, {MAX_PAYLOAD_LEN}] (got {n!r})")
    return n


class ShmChannelWriter:
    """The single writer of a channel: creates the segment, writes, unlinks on close.

    ``name`` is the shared-memory name (``rtdom.transport.channels.joint_targets(robot)`` …),
    ``n`` the payload length [float64 elements]. ``replace=True`` unlinks a leftover segment
    of the same name first (a previous writer that crashed); only the process that owns the
    channel by construction (the daemon, the servo) may do that, since readers attached to
    the old segment stop seeing updates. Without it an existing name raises ChannelError.
    """

    def __init__(self, name: str, n: int, *, replace: bool = False) -> None:
        self.name = _check_name(name)
        self.n = _check_len(n)
        if platform.machine().lower() not in _TSO_MACHINES:
            warnings.warn(
                f"shm channel {name!r}: the seqlock relies on x86-64 store ordering; on "
                f"{platform.machine()} torn reads are not ruled out",
                RuntimeWarning,
                stacklevel=2,
            )
        size = _HEADER_BYTES + 8 * self.n
        try:
            self._shm = shared_memory.SharedMemory(name=name, create=True, size=size)
        except FileExistsError:
            if not replace:
                raise ChannelError(
                    f"shm channel {name!r} already exists (another writer, or a stale segment "
                    "from a crashed one: pass replace=True from the owning process, or remove "
                    f"/dev/shm/{name})"
                ) from None
            _unlink(name)
            self._shm = shared_memory.SharedMemory(name=name, create=True, size=size)
        buf = self._shm.buf
        assert buf is not None  # set for an open segment; mypy: Optional in typeshed
        self._header = buf[:_HEADER_BYTES].cast("q")
        self._payload: np.ndarray = np.ndarray(
            (self.n,), dtype="<f8", buffer=buf, offset=_HEADER_BYTES
        )
        self._shape = (self.n,)
        self._payload[:] = 0.0
        self._header[_I_SEQ] = 0
        self._header[_I_STAMP] = 0
        self._header[_I_LEN] = self.n
        self._header[_I_VERSION] = _LAYOUT_VERSION
        self._header[_I_MAGIC] = _MAGIC  # last: a reader validates the header by the magic
        self._seq = 0
        self._closed = False

    @property
    def seq(self) -> int:
        """Sequence number of the last completed write (0 before the first, then 2, 4, …)."""
        return self._seq

    def write(self, values: np.ndarray, stamp_ns: int) -> int:
        """Publish ``values`` (shape (n,), real) with ``stamp_ns`` [ns]; returns the new seq.

        Writer thread, any rate; copies n float64 into shared memory, allocates nothing, never
        waits for readers. Raises ValueError for a wrong shape or dtype and for a stamp outside
        [0, 2^63), before touching the segment.
        """
        if values.shape != self._shape:
            raise ValueError(f"values: must have shape ({self.n},) (got {values.shape})")
        if values.dtype.kind not in "fiu":
            raise ValueError(f"values: must be real numbers (got dtype {values.dtype})")
        if (
            isinstance(stamp_ns, bool)
            or not isinstance(stamp_ns, int)
            or not 0 <= stamp_ns <= _INT64_MAX
        ):
            raise ValueError(f"stamp_ns: must be an int in [0, 2^63) (got {stamp_ns!r})")
        if self._closed:
            raise ChannelError(f"shm channel {self.name!r}: writer is closed")
        odd = self._seq + 1
        header = self._header
        header[_I_SEQ] = odd
        header[_I_STAMP] = stamp_ns
        np.copyto(self._payload, values, casting="unsafe")
        header[_I_SEQ] = odd + 1
        self._seq = odd + 1
        return self._seq

    def close(self, *, unlink: bool = True) -> None:
        """Unmap the segment and (by default) unlink it so the name can be reused. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._header.release()
        del self._payload
        self._shm.close()
        if unlink:
            # FileNotFoundError: another writer replaced (and unlinked) the segment meanwhile
            with contextlib.suppress(FileNotFoundError):
                self._shm.unlink()

    def __enter__(self) -> ShmChannelWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ShmChannelReader:
    """A reader of a channel: maps it read-only, copies the newest value into your buffer.

    ``n`` must match the writer's payload length. ``timeout_s`` > 0 waits for the writer to
    create the channel (processes may start in any order); otherwise a missing channel
    raises :class:`ChannelNotFoundError` at once.
    """

    def __init__(self, name: str, n: int, *, timeout_s: float = 0.0) -> None:
        self.name = _check_name(name)
        self.n = _check_len(n)
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self._mmap = _map_read_only(name)
                self._header = memoryview(self._mmap)[:_HEADER_BYTES].cast("q")
                if self._header[_I_MAGIC] != _MAGIC:
                    raise ChannelError(
                        f"shm channel {name!r} is not an rtdom channel (or is being created)"
                    )
                break
            except ChannelError:
                self._release()
                if time.monotonic() >= deadline:
                    raise
                time.sleep(0.01)
        if self._header[_I_VERSION] != _LAYOUT_VERSION:
            version = self._header[_I_VERSION]
            self._release()
            raise ChannelError(
                f"shm channel {name!r}: layout version {version}, expected {_LAYOUT_VERSION}"
            )
        if self._header[_I_LEN] != self.n:
            length = self._header[_I_LEN]
            self._release()
            raise ChannelError(
                f"shm channel {name!r} carries {length} values, reader expects {self.n}"
            )
        self._payload: np.ndarray | None = np.ndarray(
            (self.n,), dtype="<f8", buffer=self._mmap, offset=_HEADER_BYTES
        )
        self._shape = (self.n,)
        #: Stamp [ns] and seq of the value last returned by :meth:`read`.
        self.stamp_ns = 0
        self.seq = 0
        self.retries = 0  # reads that had to retry (overlapped a write), for telemetry

    def read(self, out: np.ndarray, *, max_spins: int = 10_000) -> int:
        """Copy the newest complete value into ``out`` ((n,) float64); returns its seq.

        Reader thread, any rate; allocates nothing. Returns the (even, > 0) seq on success and
        sets ``self.stamp_ns`` / ``self.seq``; :data:`NEVER_WRITTEN` if the writer has not
        written yet; :data:`BUSY` if ``max_spins`` attempts all overlapped a write. ``out``
        may hold a torn copy after BUSY and is untouched after NEVER_WRITTEN. A seq equal to
        the previous read's means no new value.
        """
        if out.shape != self._shape or out.dtype != np.float64:
            raise ValueError(f"out: must be a float64 array of shape ({self.n},)")
        payload = self._payload
        if payload is None:
            raise ChannelError(f"shm channel {self.name!r}: reader is closed")
        header = self._header
        for spin in range(max_spins):
            s1 = header[_I_SEQ]
            if s1 == 0:
                return NEVER_WRITTEN
            if not s1 & 1:
                stamp = header[_I_STAMP]
                np.copyto(out, payload)
                if header[_I_SEQ] == s1:
                    self.stamp_ns = stamp
                    self.seq = s1
                    return int(s1)
            self.retries += 1
            if spin >= _SPINS_BEFORE_YIELD:
                os.sched_yield()  # the writer may be preempted mid-write: let it finish
        return BUSY

    def peek_seq(self) -> int:
        """The channel's current seq (odd while a write is in progress), without copying."""
        return int(self._header[_I_SEQ])

    def _release(self) -> None:
        header = getattr(self, "_header", None)
        if header is not None:
            header.release()
            self._header = None  # type: ignore[assignment]
        mm = getattr(self, "_mmap", None)
        if mm is not None:
            mm.close()
            self._mmap = None  # type: ignore[assignment]

    def close(self) -> None:
        """Unmap the segment (the writer owns and unlinks it). Idempotent."""
        self._payload = None
        self._release()

    def __enter__(self) -> ShmChannelReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _map_read_only(name: str) -> mmap.mmap:
    """Map an existing segment read-only, bypassing multiprocessing's resource tracker.

    ``SharedMemory(name)`` on Python < 3.13 registers the segment with the resource tracker,
    which then unlinks it when the *reader* exits (bpo-39959), and in a multiprocessing
    child it would share (and corrupt) the writer's tracker. Opening it with the same
    ``shm_open`` call but without registering avoids both.
    """
    if _posixshmem is None:  # pragma: no cover - non-POSIX platforms
        raise ChannelError("shm channels need POSIX shared memory")
    try:
        fd = _posixshmem.shm_open("/" + name, os.O_RDONLY, mode=0o600)
    except FileNotFoundError:
        raise ChannelNotFoundError(
            f"shm channel {name!r} does not exist (has its writer started?)"
        ) from None
    try:
        size = os.fstat(fd).st_size
        if size < _HEADER_BYTES:
            raise ChannelError(
                f"shm channel {name!r} is not an rtdom channel (or is being created)"
            )
        return mmap.mmap(fd, size, prot=mmap.PROT_READ)
    finally:
        os.close(fd)


def _unlink(name: str) -> None:
    """Unlink a stale segment without touching this process's resource tracker state."""
    if _posixshmem is not None:
        with contextlib.suppress(FileNotFoundError):  # gone already: nothing to remove
            _posixshmem.shm_unlink("/" + name)


def _segment_exists(name: str) -> bool:
    """Whether a segment of that name exists (tests, diagnostics)."""
    try:
        mm: Any = _map_read_only(name)
    except ChannelError:
        return False
    mm.close()
    return True
