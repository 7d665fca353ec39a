"""SIGTERM and SIGINT as a stop request: the one way every rtdom process handles them.

``systemd`` stops a unit with SIGTERM, the supervisor (``rtdom demo``) with SIGTERM, a person
with Ctrl-C (SIGINT). Every process (daemon, servo, world, perception) turns both into the
same thing: its stop flag is set, and its loop, which checks the flag every cycle, brings
the arms (or the world) to rest and exits 0. The handler only sets the flag: no work, no
logging, nothing that could deadlock inside a signal handler.

Only the main thread of a process may install signal handlers; called from any other thread
(a test running a process function in a thread) this installs nothing, and the caller's stop
flag is the only way to end the loop. The previous handlers come back afterwards.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
from collections.abc import Callable, Iterator
from types import FrameType
from typing import Protocol

__all__ = ["STOP_SIGNALS", "StopFlag", "install_stop_signals", "stop_signals"]

log = logging.getLogger("rtdom.signals")

#: The signals that request a stop.
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class StopFlag(Protocol):
    """What stops a process loop: ``threading.Event``, ``multiprocessing.Event`` or alike."""

    def is_set(self) -> bool: ...

    def set(self) -> None: ...


def install_stop_signals(stop: StopFlag, what: str) -> Callable[[], None]:
    """Make SIGTERM and SIGINT set ``stop``; returns the function that puts the previous
    handlers back (call it once, when the process's loop has ended). ``what`` names the
    process in the debug log. Main thread only; elsewhere installs nothing (module
    docstring) and the returned function does nothing."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum: int, frame: FrameType | None) -> None:
        # Only set a flag: the loop notices it within one cycle and brakes.
        stop.set()

    previous = {sig: signal.signal(sig, handler) for sig in STOP_SIGNALS}
    log.debug("%s: SIGTERM/SIGINT stop the loop", what)

    def restore() -> None:
        for sig, old in previous.items():
            signal.signal(sig, old)

    return restore


@contextlib.contextmanager
def stop_signals(stop: StopFlag, what: str) -> Iterator[None]:
    """Within the block, SIGTERM and SIGINT set ``stop`` (:func:`install_stop_signals`);
    the previous handlers come back after it, however it ends."""
    restore = install_stop_signals(stop, what)
    try:
        yield
    finally:
        restore()
