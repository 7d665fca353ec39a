"""A minimal systemd ``sd_notify`` client: READY, WATCHDOG, STOPPING and STATUS datagrams.

systemd passes the notification socket in ``$NOTIFY_SOCKET`` (a filesystem path, or an
abstract-namespace name written with a leading ``@``) and, when the unit sets
``WatchdogSec=``, the interval in ``$WATCHDOG_USEC`` (and optionally the pid it is meant
for in ``$WATCHDOG_PID``). Every call is a no-op when ``$NOTIFY_SOCKET`` is unset, so the
daemon calls these unconditionally. A failing send is logged once and reported by the
return value; it never raises (the watchdog ping runs in the loop).
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

__all__ = ["SdNotify"]

_log = logging.getLogger(__name__)


class SdNotify:
    """Sends state strings to systemd's notification socket (loop or main thread).

    Args:
        environ: where to read ``NOTIFY_SOCKET``, ``WATCHDOG_USEC`` and ``WATCHDOG_PID``
            (default ``os.environ``).
    """

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        path = env.get("NOTIFY_SOCKET", "")
        self._address: str | bytes | None = None
        if path:
            # '@name' is Linux's abstract namespace: the address starts with a NUL byte.
            self._address = b"\0" + path[1:].encode() if path.startswith("@") else path
        self._sock: socket.socket | None = None
        self._warned = False
        self._watchdog_usec = _parse_watchdog(env)
        self._last_ping_ns: int | None = None

    @property
    def enabled(self) -> bool:
        """Whether ``$NOTIFY_SOCKET`` was set."""
        return self._address is not None

    def notify(self, state: str) -> bool:
        """Send one notification (``KEY=value`` lines). True when sent, False when
        disabled or the send failed (logged once)."""
        if self._address is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self._sock.sendto(state.encode(), self._address)
        except OSError as exc:
            if not self._warned:
                _log.warning("sd_notify to %r failed: %s", self._address, exc)
                self._warned = True
            return False
        return True

    def ready(self, status: str | None = None) -> bool:
        """Tell systemd start-up is finished (``READY=1``), optionally with a status line."""
        return self.notify("READY=1" + ("\n" + _status_line(status) if status else ""))

    def watchdog(self) -> bool:
        """Ping the watchdog (``WATCHDOG=1``)."""
        return self.notify("WATCHDOG=1")

    def watchdog_if_due(self, now_ns: int) -> bool:
        """Ping the watchdog when half its interval has passed since the last ping (the
        rate systemd recommends); call every tick with ``time.monotonic_ns()``. True when
        a ping was sent."""
        if self._watchdog_usec is None or self._address is None:
            return False
        if self._last_ping_ns is not None and (
            now_ns - self._last_ping_ns < self._watchdog_usec * 500
        ):
            return False
        self._last_ping_ns = now_ns
        return self.watchdog()

    def stopping(self) -> bool:
        """Tell systemd the daemon is shutting down (``STOPPING=1``)."""
        return self.notify("STOPPING=1")

    def status(self, text: str) -> bool:
        """Set the one-line status shown by ``systemctl status`` (``STATUS=…``)."""
        return self.notify(_status_line(text))

    def watchdog_interval_s(self) -> float | None:
        """The watchdog interval from ``$WATCHDOG_USEC`` [s], or None when not requested
        (unset, invalid, or ``$WATCHDOG_PID`` names another process)."""
        return None if self._watchdog_usec is None else self._watchdog_usec * 1e-6

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _status_line(text: str) -> str:
    # A newline would start a new KEY=value assignment.
    return "STATUS=" + " ".join(text.splitlines())


def _parse_watchdog(env: Mapping[str, str]) -> int | None:
    raw = env.get("WATCHDOG_USEC", "")
    if not raw:
        return None
    try:
        usec = int(raw)
    except ValueError:
        _log.warning("WATCHDOG_USEC=%r is not an integer; watchdog pings off", raw)
        return None
    if usec <= 0:
        return None
    pid = env.get("WATCHDOG_PID", "")
    if pid:
        try:
            if int(pid) != os.getpid():
                return None
        except ValueError:
            _log.warning("WATCHDOG_PID=%r is not an integer; watchdog pings off", pid)
            return None
    return usec
