"""The controller daemon's side of the ``joint_targets`` channel, played by a test.

Shared by the servo tests (the MuJoCo deployment and the fake backend): a thread writes the
newest targets and command word at the daemon's rate until paused, as the daemon's loop would.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from rtdom.transport import channels
from rtdom.transport.channels import NQ, TARGETS_COMMAND, TARGETS_LEN, ServoCommand
from rtdom.transport.shm_channel import ShmChannelWriter

DAEMON_RATE_HZ = 30.0


class FakeDaemon:
    """Plays the controller daemon's side of ``joint_targets``: writes at 30 Hz from a thread."""

    def __init__(self, robot: str, q0_rad: np.ndarray) -> None:
        self.writer = ShmChannelWriter(channels.joint_targets(robot), TARGETS_LEN, replace=True)
        self._payload = np.zeros(TARGETS_LEN)
        self._payload[:NQ] = q0_rad.reshape(-1)
        self._payload[TARGETS_COMMAND] = float(ServoCommand.TRACK)
        self._lock = threading.Lock()
        self._writing = threading.Event()
        self._writing.set()
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fake-daemon", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        period_ns = round(1e9 / DAEMON_RATE_HZ)
        next_ns = time.monotonic_ns()
        while not self._closed.is_set():
            if self._writing.is_set():
                self._write()
            next_ns += period_ns
            time.sleep(max(0.0, (next_ns - time.monotonic_ns()) * 1e-9))

    def _write(self) -> None:
        with self._lock:
            self.writer.write(self._payload, time.monotonic_ns())

    def track(self, q_rad: np.ndarray, command: ServoCommand = ServoCommand.TRACK) -> None:
        """Write ``q_rad`` (2, 7) with ``command`` from now on, at 30 Hz."""
        with self._lock:
            self._payload[:NQ] = q_rad.reshape(-1)
            self._payload[TARGETS_COMMAND] = float(command)
        self._writing.set()

    def pause(self) -> None:
        """Stop writing (the daemon hangs): the newest targets go stale."""
        self._writing.clear()
        time.sleep(2.0 / DAEMON_RATE_HZ)  # let a write in flight finish

    def write_once(self, q_rad: np.ndarray) -> None:
        with self._lock:
            self._payload[:NQ] = q_rad.reshape(-1)
            self._payload[TARGETS_COMMAND] = float(ServoCommand.TRACK)
        self._write()

    def close(self) -> None:
        self._closed.set()
        self._thread.join(1.0)
        self.writer.close()
