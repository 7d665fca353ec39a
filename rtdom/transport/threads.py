"""The daemon's helper threads: their OS names, and their scheduling beside the loop thread.

Names. Python does not name its threads for the OS, so ``top -H``, ``ps -L`` and a kernel
trace show every thread of the daemon as ``python``. :func:`name_this_thread` sets the name
the kernel shows (``prctl(PR_SET_NAME)``, 15 bytes) from the thread itself: the recorder's
writer (``rtdom-recorder``), the put worker (``rtdom-put``) and, at their first call, the
threads zenoh-python runs the subscriber and queryable callbacks on (``rtdom-cb-…``).

Priority. Those threads take the GIL, briefly, while the loop thread works. At normal
priority a helper can lose its core while it holds the GIL (or Python's own GIL mutex), to
the simulated world or perception, and the SCHED_FIFO loop thread then waits until the
scheduler runs the helper again: a priority inversion through the GIL that SCHED_FIFO on the
loop thread alone cannot remove. :func:`set_helper_priority` gives every helper thread a
SCHED_FIFO priority below the loop's; each helper applies it to itself when it next runs
(:func:`adopt_helper_priority`, one comparison per call when nothing changed), so the
threads that zenoh-python starts, which rtdom cannot reach by reference, are covered too.
A refusal (no ``CAP_SYS_NICE`` / ``LimitRTPRIO``) is logged once and the thread keeps its
normal scheduling.
"""

from __future__ import annotations

import ctypes
import logging
import os
import threading

__all__ = ["adopt_helper_priority", "helper_priority", "name_this_thread", "set_helper_priority"]

_log = logging.getLogger(__name__)

_PR_SET_NAME = 15
_libc: ctypes.CDLL | None
try:
    _libc = ctypes.CDLL(None, use_errno=True)
    _libc.prctl.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_ulong, ctypes.c_ulong]
except (OSError, AttributeError):  # pragma: no cover - not Linux
    _libc = None

#: The SCHED_FIFO priority helper threads should run at (0: normal scheduling); each thread
#: keeps the one it applied in ``_local.applied``.
_wanted = 0
_local = threading.local()
_refused = False


def name_this_thread(name: str) -> None:
    """Name the calling thread for the OS (the first 15 bytes of ``name``; no-op elsewhere)."""
    if _libc is not None:
        _libc.prctl(_PR_SET_NAME, name.encode("ascii", "replace")[:15], 0, 0)


def helper_priority() -> int:
    """The SCHED_FIFO priority asked of helper threads (0: normal scheduling)."""
    return _wanted


def set_helper_priority(priority: int) -> None:
    """Ask every helper thread to run at SCHED_FIFO ``priority`` (0: back to normal); each
    applies it at its next :func:`adopt_helper_priority`. Call it from the thread that set
    the loop's own priority, with a lower value."""
    global _wanted
    if priority < 0:
        raise ValueError(f"priority: must be >= 0 (got {priority})")
    _wanted = int(priority)


def adopt_helper_priority() -> None:
    """Apply the wanted helper priority to the calling thread if it has not yet (cheap when
    nothing changed: a thread-local lookup). Never raises; a refusal is logged once."""
    global _refused
    wanted = _wanted
    if getattr(_local, "applied", 0) == wanted:
        return
    _local.applied = wanted
    try:
        if wanted > 0:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(wanted))
        else:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError) as exc:
        if not _refused:
            _refused = True
            _log.warning(
                "helper threads keep normal scheduling: SCHED_FIFO %d refused (%s)", wanted, exc
            )
