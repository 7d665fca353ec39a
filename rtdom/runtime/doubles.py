"""Test doubles of the controller loop's input protocols, shipped with the package.

:class:`ScriptedFeatures` (a :class:`~rtdom.runtime.loop_io.FeatureSource`) and
:class:`ScriptedServoLink` (a :class:`~rtdom.runtime.loop_io.ServoLink`) hand the loop exactly
what a test sets, unchecked: any values, validity, sequence number and stamps, any joint
vector (NaN, inf, huge, beyond the limits), a link that is down or whose ``read`` raises.
They stand in for the perception process and the servo (the robot), which cannot run in
a unit test; the loop's own checks are what the tests exercise. Both read time from a
callable (``FakeTime.now_ns`` in tests), and both belong to the loop thread.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from rtdom.hal.scene import HOME_Q_RAD
from rtdom.motion.description import ARMS
from rtdom.runtime.loop_io import FeatureSample
from rtdom.transport.channels import ServoCommand

__all__ = ["ScriptedFeatures", "ScriptedServoLink", "home_q_rad"]


def home_q_rad() -> np.ndarray:
    """The simulated world's home pose, (2, 7) [rad], left then right, ABB order."""
    return np.stack([np.asarray(HOME_Q_RAD[arm], dtype=np.float64) for arm in ARMS])


class ScriptedFeatures:
    """A feature source that returns :attr:`sample` as the test left it.

    With ``auto`` (the default) every :meth:`latest` is a new frame: ``seq`` + 1 and both
    stamps at ``now_ns()``, as a live camera would deliver. :meth:`push` sets the next
    sample's fields verbatim (and turns ``auto`` off), whatever they are.
    """

    def __init__(self, dim: int, now_ns: Callable[[], int]) -> None:
        self.now_ns = now_ns
        self.sample = FeatureSample(values=np.zeros(dim), valid=True, reason="", seq=0)
        self.auto = True
        self.calls = 0

    def push(
        self,
        values: object,
        *,
        valid: bool = True,
        reason: str = "",
        seq: int | None = None,
        stamp_ns: int | None = None,
        recv_ns: int | None = None,
    ) -> None:
        """The next sample, unchecked; ``seq`` defaults to the previous + 1 and both stamps
        to ``now_ns()``."""
        self.auto = False
        s = self.sample
        now = self.now_ns()
        s.values = values  # type: ignore[assignment]  # deliberately anything
        s.valid, s.reason = valid, reason
        s.seq = s.seq + 1 if seq is None else seq
        s.stamp_ns = now if stamp_ns is None else stamp_ns
        s.recv_ns = now if recv_ns is None else recv_ns

    def latest(self) -> FeatureSample:
        self.calls += 1
        if self.auto:
            s = self.sample
            s.seq += 1
            s.stamp_ns = s.recv_ns = self.now_ns()
        return self.sample

    def wait_newer(self, seq: int, timeout_ns: int) -> FeatureSample:
        return self.latest()


class ScriptedServoLink:
    """A servo link that reports :attr:`q_rad` (any values) and records every write.

    ``up = False``: :meth:`read` returns False (no joint state). ``raise_on_read``: an
    exception :meth:`read` raises (a driver bug, for the daemon's last-resort guard).
    ``stamp_ns``: set to ``now_ns()`` on each read unless ``fixed_stamp_ns`` is given.
    ``writes`` keeps each written (targets, command), copies.
    """

    def __init__(self, now_ns: Callable[[], int], q_rad: np.ndarray | None = None) -> None:
        self.now_ns = now_ns
        self.q_rad = home_q_rad() if q_rad is None else np.array(q_rad, dtype=np.float64)
        self.up = True
        self.raise_on_read: BaseException | None = None
        self.fixed_stamp_ns: int | None = None
        self.stamp_ns = 0
        self.writes: list[tuple[np.ndarray, ServoCommand]] = []

    def read(self, q_out: np.ndarray) -> bool:
        if self.raise_on_read is not None:
            raise self.raise_on_read
        if not self.up:
            return False
        q_out[:] = self.q_rad
        self.stamp_ns = self.now_ns() if self.fixed_stamp_ns is None else self.fixed_stamp_ns
        return True

    def write(self, q_target: np.ndarray, command: ServoCommand) -> bool:
        self.writes.append((np.array(q_target, dtype=np.float64), command))
        return True
