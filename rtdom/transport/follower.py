"""A latest-value reader of one shared-memory channel whose writer may start late or restart.

Every rtdom process that reads a channel written by another process uses
:class:`ChannelFollower`: the servo for the daemon's ``joint_targets`` and the world's
``sim_feedback``, the world for the servo's ``sim_reference``, the daemon for the servo's
``joint_state``. A writer that restarts (a crash and a systemd restart, ``kill -9`` and a
new process) creates a *new* segment under the same name (``replace=True``): a reader that
stays on the old mapping sees its last value forever, so the follower attaches again while
its value is stale, until the new writer's values arrive.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable

import numpy as np

from rtdom.transport.base import ChannelError
from rtdom.transport.shm_channel import ShmChannelReader

__all__ = ["ChannelFollower", "NowNs"]

log = logging.getLogger(__name__)

#: A monotonic clock [ns] (``time.monotonic_ns`` or a test's fake).
NowNs = Callable[[], int]


class ChannelFollower:
    """Latest-value reader of one shm channel that survives its writer starting late or restarting.

    :meth:`poll` copies the newest complete value into :attr:`values` (with the writer's
    stamp in :attr:`stamp_ns`, ``time.monotonic_ns()`` [ns]). Without a segment it tries to
    attach at most every ``retry_s``; while the value is older than ``stale_after_s`` it also
    re-attaches every ``retry_s``, because a restarted writer creates a new segment under the
    same name and the old mapping would never change again. Attach failures are kept in
    :attr:`last_error` (a new reason is logged once). Thread: the one loop thread that polls.
    """

    def __init__(
        self,
        name: str,
        n: int,
        *,
        stale_after_s: float,
        retry_s: float = 0.25,
        now_ns: NowNs = time.monotonic_ns,
    ) -> None:
        if not (math.isfinite(stale_after_s) and stale_after_s > 0.0):
            raise ValueError(f"stale_after_s: must be > 0 (got {stale_after_s!r})")
        if not (math.isfinite(retry_s) and retry_s > 0.0):
            raise ValueError(f"retry_s: must be > 0 (got {retry_s!r})")
        self.name = name
        self.n = n
        self._stale_ns = round(stale_after_s * 1e9)
        self._retry_ns = round(retry_s * 1e9)
        self._now_ns = now_ns
        self._reader: ShmChannelReader | None = None
        self._next_attach_ns = 0
        self._scratch = np.zeros(n)
        #: The newest value read (zeros until :attr:`has_value`); one array for the follower's
        #: lifetime, updated in place, so callers may keep views into it.
        self.values = np.zeros(n)
        #: The writer's stamp of :attr:`values` [ns] (0 until :attr:`has_value`).
        self.stamp_ns = 0
        #: Seq of :attr:`values` in its segment (restarts when the writer restarts).
        self.seq = 0
        #: Values read so far (each new seq once), and successful attaches.
        self.updates = 0
        self.attaches = 0
        self.has_value = False
        self.last_error = ""

    @property
    def attached(self) -> bool:
        return self._reader is not None

    def age_ns(self, now_ns: int) -> int:
        """How old :attr:`values` is at ``now_ns`` [ns] (a huge number before the first value)."""
        return now_ns - self.stamp_ns if self.has_value else 1 << 62

    def try_attach(self) -> bool:
        """Attach (or re-attach) to the channel now; False if it does not exist (yet)."""
        try:
            reader = ShmChannelReader(self.name, self.n)
        except ChannelError as exc:
            text = str(exc)
            if text != self.last_error:
                self.last_error = text
                log.debug("shm channel %s: %s", self.name, text)
            return False
        if self._reader is not None:
            self._reader.close()
        self._reader = reader
        self.attaches += 1
        self.last_error = ""
        return True

    def poll(self, now_ns: int | None = None) -> bool:
        """Read the newest value; True when :attr:`values` changed (a new write). No blocking;
        allocates only when (re-)attaching."""
        now = self._now_ns() if now_ns is None else now_ns
        if (self._reader is None or self.age_ns(now) > self._stale_ns) and (
            now >= self._next_attach_ns
        ):
            self._next_attach_ns = now + self._retry_ns
            self.try_attach()
        reader = self._reader
        if reader is None:
            return False
        seq = reader.read(self._scratch)
        if seq <= 0:  # NEVER_WRITTEN or BUSY (a writer that died mid-write): keep the old value
            return False
        # (seq, stamp) names one write, also across a re-attach to a restarted writer's segment.
        if seq == self.seq and reader.stamp_ns == self.stamp_ns:
            return False
        np.copyto(self.values, self._scratch)
        self.stamp_ns = reader.stamp_ns
        self.seq = seq
        self.updates += 1
        self.has_value = True
        return True

    def close(self) -> None:
        """Unmap the segment (idempotent); :meth:`poll` attaches again if called later."""
        if self._reader is not None:
            self._reader.close()
            self._reader = None
