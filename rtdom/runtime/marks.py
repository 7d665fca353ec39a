"""Statistics marks on SIGUSR1, for benchmarks that cut a window out of a running process.

``rtdom servo --stats FILE`` and ``rtdom sim --stats FILE`` (what
:meth:`rtdom.runtime.supervisor.Deployment.mark` signals) share this mechanism: the SIGUSR1
handler only counts a request (:meth:`Marks.request`); the process's own loop thread calls
:meth:`Marks.poll` between cycles and takes one snapshot of its counters per request, so no
counter is read while the loop updates it and nothing is written during the loop; each
process writes its file at exit in its own format, atomically (:func:`write_atomic`).
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from types import FrameType
from typing import Any

__all__ = ["Marks", "mark_signal", "write_atomic"]


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder renamed over
    it, so a reader (or a killed writer) never sees a partial file. On an OS error the
    temporary file is removed, ``path`` is left as it was, and the error propagates."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except OSError:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


class Marks:
    """Mark requests (any thread, the signal handler) and the snapshots taken (loop thread)."""

    def __init__(self) -> None:
        self.marks: list[dict[str, Any]] = []
        self._requested = 0
        self._taken = 0

    def request(self) -> None:
        """Ask for one mark at the loop's next :meth:`poll` (signal handler: only counts)."""
        self._requested += 1

    def poll(self, take: Callable[[], dict[str, Any]]) -> None:
        """Loop thread: take the marks requested since the last call (one ``take()`` each)."""
        while self._taken < self._requested:
            self.marks.append(take())
            self._taken += 1


@contextlib.contextmanager
def mark_signal(marks: Marks | None, logger: logging.Logger) -> Iterator[None]:
    """Within the block SIGUSR1 calls ``marks.request()``; the previous handler comes back
    after. Only the main thread may install handlers: elsewhere this logs that marks are off
    (the process's file then holds its final counters only)."""
    if marks is None:
        yield
        return
    if threading.current_thread() is not threading.main_thread():
        logger.warning("not on the main thread: SIGUSR1 takes no stats marks")
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        marks.request()  # only a count: the loop takes the snapshot

    previous = signal.signal(signal.SIGUSR1, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGUSR1, previous if previous is not None else signal.SIG_DFL)
