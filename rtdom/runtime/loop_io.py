"""The controller loop's interface: what it reads, what it writes, what a tick reports.

:class:`FeatureSource` and :class:`ServoLink` are the two protocols that let one
:class:`~rtdom.runtime.loop.ControllerLoop` run in the daemon (Zenoh features, the
shared-memory servo link) and in lockstep (the world's features, the lockstep servo):
only these differ. :class:`FeatureSample` is what a feature source hands over,
:class:`TickOutput` what a tick did. Loop thread; every instance is preallocated by its
owner and overwritten in place.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from rtdom.runtime.modes import HoldReason
from rtdom.transport.channels import ServoCommand
from rtdom.vocabulary import DaemonMode

__all__ = ["FeatureSample", "FeatureSource", "ServoLink", "TickOutput"]


@dataclass
class FeatureSample:
    """The newest feature vector as the loop sees it (one preallocated instance per source).

    Attributes:
        values: feature vector ``(D,)`` (meaningful only when ``valid``).
        valid: whether the extractor produced a usable vector.
        reason: why not, when invalid.
        seq: the extractor's sequence number (a new sample has a new seq).
        stamp_ns: capture time of the frame it came from (``time.monotonic_ns``).
        recv_ns: when the daemon received it (``time.monotonic_ns``).
    """

    values: np.ndarray
    valid: bool = False
    reason: str = "no features yet"
    seq: int = -1
    stamp_ns: int = 0
    recv_ns: int = 0


class FeatureSource(Protocol):
    """Where the loop gets features: Zenoh in the daemon, the world in lockstep."""

    def latest(self) -> FeatureSample | None:
        """The newest sample, or None if nothing ever arrived. Never blocks, never raises."""

    def wait_newer(self, seq: int, timeout_ns: int) -> FeatureSample | None:
        """Like :meth:`latest`, but wait up to ``timeout_ns`` for a sample newer than ``seq``."""


class ServoLink(Protocol):
    """The loop's side of the servo: measured joints up, joint targets down.

    A link may also offer ``down_reason() -> str``, one line saying why its last
    :meth:`read` failed; the loop calls it once when it latches a fault
    (:mod:`rtdom.runtime.modes`) and shows the text as :attr:`ControllerLoop.fault`.
    Without it the reason is ``"servo down"``.
    """

    #: When the joints returned by the last successful :meth:`read` were measured
    #: (``time.monotonic_ns``, or the sim clock in lockstep) [ns].
    stamp_ns: int

    def read(self, q_out: np.ndarray) -> bool:
        """Fill ``q_out`` (2, 7) [rad] with the newest measured joints; False if unavailable."""

    def write(self, q_target: np.ndarray, command: ServoCommand) -> bool:
        """Send joint targets (2, 7) [rad] and the servo command; False if it failed."""


@dataclass
class TickOutput:
    """What the last tick did (preallocated, overwritten every tick)."""

    mode: DaemonMode = DaemonMode.IDLE
    hold: HoldReason = HoldReason.NO_GOAL
    feature_error: float = math.nan
    feature_age_ns: int = -1
    feature_to_command_ns: int = -1
    variance: float = math.nan
    action_m: float = math.nan  # ‖δr‖ the controller asked for [m]; NaN when it did not act
    envelope_flags: int = 0
    ik_converged: bool = True
    wait_ns: int = 0  # time the read stage waited for a due frame [ns] (not work)
