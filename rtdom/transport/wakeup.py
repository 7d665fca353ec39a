"""A wake-up signal that a real-time thread can send and wait on without a Python lock.

Why not :class:`threading.Event` or :class:`threading.Condition`: both guard their state
with a Python lock, and the other side of the daemon's hand-overs is a thread at normal
priority (the Zenoh callback thread that stores a feature sample, the put worker that sends
the state). When that thread holds the lock and the scheduler takes its CPU away (the
simulated world and perception run at normal priority on the same two cores), the loop
thread, at SCHED_FIFO, blocks on the lock until the normal-priority thread runs again: a
priority inversion that lasts a CFS time slice, milliseconds, and that SCHED_FIFO cannot
shorten (Python locks do not inherit priority). Traced on the 2-core machine
(``tools/bench_loop.py --seconds 40 --rt-priority 50 --camera markers`` under kernel
tracing, session 8): one deadline miss was the read stage at 4.0 ms (p50 0.34 ms), all of
it the loop thread asleep for 3.3 ms in ``LatestValue.take``'s lock until the callback
thread that held it ran again; no frame wait, no page fault, no steal in that tick.

:class:`Wakeup` is a kernel counter (``eventfd``; a non-blocking pipe where there is none):
:meth:`signal` is one ``write`` that never blocks, :meth:`wait` a ``select`` with a timeout,
:meth:`clear` a non-blocking ``read``. The kernel does the hand-over, and the woken thread
needs no lock the signalling thread may hold. What it does not remove is the GIL: a thread
that holds it when the loop thread wants it must still run to give it up (bounded by the
switch interval once it runs, :mod:`rtdom.runtime.rt`).

So :meth:`signal` and :meth:`clear` keep the GIL. ``os.write`` releases it around the system
call, and the thread it just woke (the put worker, on the other core) takes it in that
moment; the loop thread then waits to get it back, behind a normal-priority thread. Measured
so (traced, four alternated pairs, session 8): with ``os.write`` the loop thread slept past
its frame wait for more than 1 ms in 1-5 ticks per 40 s run, against 0-1 with the lock-based
build before. The two calls go through ``ctypes.PyDLL`` (libc's ``write`` and ``read``,
called with the GIL held: non-blocking, about 1.5 µs).

The data itself goes beside the signal without a lock: one reference assignment
(``LatestValue``'s slot) or a :class:`collections.deque` append / ``popleft``, each atomic in
CPython. The pattern is *clear, check, wait*: the consumer clears the signal, looks for data,
and waits only if there is none, so a signal sent between the check and the wait ends the
wait at once and no hand-over is lost.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import select
import weakref
from collections.abc import Callable
from typing import Any

__all__ = ["Wakeup"]

_ONE = (1).to_bytes(8, "little")  # an eventfd increment of 1 (a pipe takes any bytes)


def _libc_io() -> tuple[Callable[[int, Any, int], int], Callable[[int, Any, int], int]] | None:
    """libc's ``write`` and ``read`` called *with* the GIL held (``ctypes.PyDLL``), or None
    where the process has no such symbols."""
    try:
        libc = ctypes.PyDLL(None, use_errno=True)
        write, read = libc.write, libc.read
    except (OSError, AttributeError):  # pragma: no cover - not a POSIX libc
        return None
    for fn in (write, read):
        fn.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_size_t]
        fn.restype = ctypes.c_ssize_t
    return write, read


_LIBC_IO = _libc_io()


def _close(*fds: int) -> None:
    for fd in fds:
        with contextlib.suppress(OSError):
            os.close(fd)


class Wakeup:
    """A level-triggered wake-up: set by :meth:`signal`, reset by :meth:`clear`.

    Any thread may signal; one consumer thread waits. The file descriptors are closed by
    :meth:`close`, or when the object is collected.
    """

    def __init__(self) -> None:
        self._closed = False
        self._one = ctypes.c_uint64(1)  # the eventfd's increment (a pipe takes its bytes)
        self._buf = ctypes.c_uint64(0)
        self._one_ref = ctypes.byref(self._one)
        self._buf_ref = ctypes.byref(self._buf)
        if hasattr(os, "eventfd"):
            fd = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)
            self._rfd = self._wfd = fd
            self._finalizer = weakref.finalize(self, _close, fd)
        else:  # pragma: no cover - not Linux
            r, w = os.pipe()
            os.set_blocking(r, False)
            os.set_blocking(w, False)
            self._rfd, self._wfd = r, w
            self._finalizer = weakref.finalize(self, _close, r, w)
        # select() takes a timeout in µs, poll() in whole ms (a 6.2 ms wait would become
        # 7 ms); select() only takes descriptors below FD_SETSIZE (1024).
        self._poll: select.poll | None = None
        if self._rfd >= 1024:  # pragma: no cover - a process with over 1000 open files
            self._poll = select.poll()
            self._poll.register(self._rfd, select.POLLIN)

    def signal(self) -> None:
        """Set the signal (any thread; never blocks; does nothing once closed)."""
        if self._closed:  # the descriptor's number may belong to another file by now
            return
        if _LIBC_IO is not None:  # a full pipe is already signalled: its error is ignored
            _LIBC_IO[0](self._wfd, self._one_ref, 8)
            return
        try:  # noqa: SIM105 - the loop's hot path: no context manager per call
            os.write(self._wfd, _ONE)  # pragma: no cover - see _libc_io
        except OSError:  # pragma: no cover
            pass

    def clear(self) -> None:
        """Reset the signal (consumer thread; non-blocking)."""
        if self._closed:
            return
        if _LIBC_IO is not None:  # EAGAIN when not set: nothing to clear
            _LIBC_IO[1](self._rfd, self._buf_ref, 8)
            if self._rfd != self._wfd:  # pragma: no cover - a pipe may hold several bytes
                while _LIBC_IO[1](self._rfd, self._buf_ref, 8) > 0:
                    pass
            return
        try:  # noqa: SIM105 - as in signal()
            os.read(self._rfd, 4096)  # pragma: no cover - see _libc_io
        except OSError:  # pragma: no cover
            pass

    def is_set(self) -> bool:
        """Whether the signal is set (does not clear it)."""
        return self.wait(0.0)

    def wait(self, timeout_s: float | None) -> bool:
        """Block until the signal is set or ``timeout_s`` [s] passes (None: no limit); True
        if it is set. Does not clear it. Consumer thread; releases the GIL while it waits."""
        if self._closed:
            return False
        timeout = None if timeout_s is None else max(0.0, timeout_s)
        try:
            if self._poll is not None:  # pragma: no cover - see __init__
                ms = None if timeout is None else math.ceil(timeout * 1000.0)
                return bool(self._poll.poll(ms))
            return bool(select.select((self._rfd,), (), (), timeout)[0])
        except (OSError, ValueError):  # closed under the waiter
            return False

    def close(self) -> None:
        """Close the descriptors (idempotent); later calls do nothing."""
        self._closed = True
        self._finalizer()
