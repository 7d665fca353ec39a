"""A background thread that performs Zenoh puts for the daemon's loop thread.

A Zenoh put with a subscriber in another process writes to that subscriber's TCP link
from the calling thread, and zenoh-python releases the GIL around the call (``wait()`` →
``allow_threads``), so the caller must take the GIL back afterwards, behind whatever other
thread took it. On the loop thread that is network I/O and a GIL handover in the publish
stage. Measured on the 2-core machine (session 7, 2026-12-25):

- the put alone, 600 bytes at 30 Hz, loaded: p50 45-48 µs with no remote subscriber,
  108-122 µs with one, p99 0.3-0.4 ms, a few of 3-3.8 ms in 300;
- with SCHED_FIFO (``tools/bench_loop.py --seconds 40 --rt-priority 50 --camera markers``,
  idle, three alternated pairs): no difference; publish stage p50 305-317 µs with the
  worker against 311-330 µs without, 0 misses in all six runs (the stage's time is building
  and encoding the messages);
- without real-time priority, the machine loaded by other work (the same command without
  ``--rt-priority``, five pairs, alternated in both orders): deadline misses per 40 s 231,
  250, 328, 267, 329 with the worker against 387, 273, 479, 374, 297 without; publish stages
  over 2 ms 224, 265, 298, 261, 340 against 418, 279, 423, 396, 288. Fewer in four pairs of
  five; the misses that remain are the loop thread preempted (no SCHED_FIFO), which hits
  the publish stage most because its budget leaves it the least room.

:class:`PutWorker` takes the encoded bytes from the caller (a deque append and a
:class:`~rtdom.transport.wakeup.Wakeup` signal: no I/O, and no lock the worker may hold, so
the loop thread never waits for the normal-priority worker to be scheduled; the woken
worker holds the GIL for a few µs before its put releases it) and puts
them on its own thread, in the order handed over. A full
queue drops the new message and counts it, so a stalled link never blocks or grows the
caller. :meth:`PutWorker.close` puts what is still queued before it returns (bounded by
``drain_s``), so the last events of a run still go out; close it before the publishers it
serves are undeclared.
"""

from __future__ import annotations

import collections
import threading
from typing import Any

from rtdom.transport.threads import adopt_helper_priority, name_this_thread
from rtdom.transport.wakeup import Wakeup

__all__ = ["PutWorker"]


class PutWorker:
    """One thread that puts ``(publisher, payload)`` pairs handed over by :meth:`submit`.

    ``capacity``: messages that may wait (a full queue drops the newest, counted in
    ``dropped``). Errors of the put itself (a closed session) are counted in ``errors`` with
    the last in ``last_error``; the worker never raises into the caller.
    """

    def __init__(self, name: str = "rtdom-put", *, capacity: int = 256) -> None:
        if capacity < 1:
            raise ValueError(f"capacity: must be >= 1 (got {capacity})")
        self.capacity = capacity
        self._queue: collections.deque[tuple[Any, bytes, bytes | None]] = collections.deque()
        self._wake = Wakeup()
        self._stop = False
        self.submitted = 0
        self.put_count = 0
        self.dropped = 0
        self.errors = 0
        self.last_error = ""
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, publisher: Any, payload: bytes, attachment: bytes | None = None) -> bool:
        """Queue one put (caller's thread, never blocks). False: the queue is full or the
        worker is closed, and the message is dropped (counted)."""
        if self._stop or len(self._queue) >= self.capacity:
            self.dropped += 1
            return False
        self._queue.append((publisher, payload, attachment))
        self.submitted += 1
        self._wake.signal()
        return True

    @property
    def pending(self) -> int:
        """Messages handed over and not yet put."""
        return len(self._queue)

    def _run(self) -> None:
        name_this_thread(self._thread.name)
        while True:
            adopt_helper_priority()
            self._wake.wait(None)
            self._wake.clear()  # before draining: a submit after this wakes the next wait
            self._drain()
            if self._stop:
                return

    def _drain(self) -> None:
        queue = self._queue
        while queue:
            publisher, payload, attachment = queue.popleft()
            try:
                publisher.put(payload, attachment=attachment)
            except Exception as exc:  # noqa: BLE001 - a put that fails is counted, never raised
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
            else:
                self.put_count += 1

    def close(self, drain_s: float = 1.0) -> None:
        """Put what is queued (waiting up to ``drain_s`` [s]), then stop the thread
        (idempotent). Call it after the last :meth:`submit`; later submits are dropped."""
        self._stop = True
        self._wake.signal()
        self._thread.join(timeout=drain_s)
        if not self._thread.is_alive():
            self._wake.close()

    def __enter__(self) -> PutWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
