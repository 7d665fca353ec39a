"""The controller loop's learning pairs: measured TCP history and pairing at capture stamps.

The loop learns from the pair ``(δs, δr)`` with ``δs`` the measured feature change between
two fresh samples and ``δr`` the *measured* TCP displacement over the same interval (FK of
the servo's joint state), so the model learns what the object did under what the grippers
really did, not under what was asked. The interval is the one between the two frames'
capture stamps: the TCP positions at those instants are interpolated from a short history of
stamped joint measurements (:class:`TcpHistory`), because a frame is 10-40 ms old when its
features arrive and pairing it with the newest joints would credit the object's motion to
the wrong gripper motion. Pairs with almost no gripper motion (< :data:`MIN_LEARN_STEP_M`)
carry no information about H and are skipped (:class:`LearningPairs`).

Positions: two TCPs (left, right) xyz in the robot base frame [m]. Loop thread only; every
buffer is allocated at construction.
"""

from __future__ import annotations

import numpy as np

from rtdom.motion.description import ARMS
from rtdom.motion.kinematics import YumiKinematics
from rtdom.transport.messages import MAX_STAMP_SKEW_NS

__all__ = ["MIN_LEARN_STEP_M", "TCP_HISTORY_LEN", "LearningPairs", "TcpHistory"]

#: Measured TCP positions kept to pair feature changes with gripper motion (≈ 1 s at 30 Hz).
TCP_HISTORY_LEN = 32
#: Gripper motion below this between two samples is not learned from [m].
MIN_LEARN_STEP_M = 1e-4


class TcpHistory:
    """A ring of measured TCP positions (2, 3) [m] at the servo's stamps [ns]."""

    def __init__(self, kin: YumiKinematics) -> None:
        self.kin = kin
        self._t = np.zeros(TCP_HISTORY_LEN, dtype=np.int64)
        self._r = np.zeros((TCP_HISTORY_LEN, 2, 3))
        #: Entries written so far (the ring index is count % TCP_HISTORY_LEN).
        self.count = 0

    @property
    def newest(self) -> np.ndarray:
        """The newest entry (2, 3) [m], a view (meaningful once :attr:`count` > 0)."""
        return self._r[(self.count - 1) % TCP_HISTORY_LEN]

    def record(self, stamp_ns: object, now_ns: int, q_meas: np.ndarray) -> bool:
        """Append the TCPs of joints ``q_meas`` (2, 7) [rad] measured at ``stamp_ns``.

        ``stamp_ns`` comes from the servo link: one that is not an integer time on the
        loop's clock up to ``now_ns`` + MAX_STAMP_SKEW_NS is not recorded and False is
        returned (the caller counts it), since a future stamp would also block every later,
        true one (the ring only moves forward). A stamp not newer than the newest entry (the
        servo has not written since) is skipped and True returned.
        """
        if (
            isinstance(stamp_ns, bool)
            or not isinstance(stamp_ns, int | np.integer)
            or not 0 <= stamp_ns <= now_ns + MAX_STAMP_SKEW_NS
        ):
            return False
        n = self.count
        if n and stamp_ns <= self._t[(n - 1) % TCP_HISTORY_LEN]:
            return True  # the servo has not written since the last read
        i = n % TCP_HISTORY_LEN
        self._t[i] = stamp_ns
        for a, arm in enumerate(ARMS):
            self._r[i, a] = self.kin.fk(arm, q_meas[a])[:3, 3]
        self.count = n + 1
        return True

    def at(self, stamp_ns: int, out: np.ndarray) -> bool:
        """Measured TCPs (2, 3) at ``stamp_ns`` into ``out``, interpolated; False if outside
        the history."""
        n = min(self.count, TCP_HISTORY_LEN)
        if n < 2:
            return False
        newest = (self.count - 1) % TCP_HISTORY_LEN
        oldest = (self.count - n) % TCP_HISTORY_LEN
        if stamp_ns < self._t[oldest]:
            return False
        if stamp_ns >= self._t[newest]:
            out[:] = self._r[newest]  # newer than any measurement: the newest is closest
            return True
        for k in range(1, n):
            j = (self.count - 1 - k) % TCP_HISTORY_LEN
            if self._t[j] <= stamp_ns:
                j1 = (j + 1) % TCP_HISTORY_LEN
                t0, t1 = int(self._t[j]), int(self._t[j1])
                w = (stamp_ns - t0) / max(t1 - t0, 1)
                np.multiply(self._r[j], 1.0 - w, out=out)
                out += w * self._r[j1]
                return True
        return False


class LearningPairs:
    """Pairs consecutive fresh samples into ``(ds, dr)`` (module docstring).

    Args:
        feature_dim: ``D``.
    """

    def __init__(self, feature_dim: int) -> None:
        self._s_prev = np.zeros(feature_dim)
        self._r = np.zeros((2, 3))
        self._r_prev = np.zeros((2, 3))
        #: The last pair's feature change ``(D,)`` and measured TCP displacement ``(6,)``
        #: [m] (left xyz, right xyz), valid after :meth:`pair` returned True.
        self.ds = np.zeros(feature_dim)
        self.dr = np.zeros(6)
        self._have_prev = False
        #: The seq of the last sample paired (or skipped); -1 before any.
        self.last_seq = -1

    def restart(self) -> None:
        """Forget the previous sample: the next one starts a new pair (after an anchor, a
        fault, a gap in the TCP history)."""
        self._have_prev = False

    def pair(self, s: np.ndarray, seq: int, stamp_ns: int, history: TcpHistory) -> bool:
        """Pair the fresh sample ``s`` (seq ``seq``, captured at ``stamp_ns``) with the
        previous one; True if :attr:`ds` / :attr:`dr` hold a pair worth learning from
        (gripper motion ≥ MIN_LEARN_STEP_M). No allocation."""
        self.last_seq = seq
        if not history.at(stamp_ns, self._r):
            self._have_prev = False  # no gripper position for this frame: restart the pair
            return False
        ready = False
        if self._have_prev:
            np.subtract(s, self._s_prev, out=self.ds)
            np.subtract(self._r, self._r_prev, out=self.dr.reshape(2, 3))
            ready = float(np.linalg.norm(self.dr)) >= MIN_LEARN_STEP_M
        self._s_prev[:] = s
        self._r_prev[:] = self._r
        self._have_prev = True
        return ready
