"""What the controller loop accepts from its sources: joints from the servo, feature samples.

Nothing a source hands the loop can raise out of its tick or reach the joint targets
unchecked; the tick holds with a reason instead. Loop thread; the accept paths allocate
nothing, the reasons are formatted only when asked (reports, events).

- Joints (:class:`JointGate`): a vector that is not finite, or beyond a joint limit by more
  than :data:`MEASURED_LIMIT_MARGIN_RAD`, is refused (counted in ``refused``, the reason in
  :attr:`JointGate.reason`); the loop then holds as for a servo that is down
  (``SERVO_DOWN``) and keeps the last accepted joints.
- Feature samples (:class:`FeatureGate`): the stamp is not trusted. A sample stamped more
  than ``MAX_STAMP_SKEW_NS`` in the future of the loop's clock is invalid
  (``INVALID_FEATURES``): were it accepted, its negative age would keep it "fresh" until the
  clock caught up with the stamp, and the staleness watchdog would be off for that long. A
  valid sample whose values are not a length-``D`` vector of finite numbers within
  ``MAX_FEATURE_ABS`` is invalid too; one older than the staleness limit is stale.
"""

from __future__ import annotations

import enum

import numpy as np

from rtdom.motion.description import ARMS, FEEDBACK_LIMIT_MARGIN_RAD
from rtdom.runtime.loop_io import FeatureSample
from rtdom.runtime.modes import HoldReason
from rtdom.transport.messages import MAX_FEATURE_ABS, MAX_STAMP_SKEW_NS

__all__ = ["MEASURED_LIMIT_MARGIN_RAD", "FeatureGate", "JointGate", "clamp_i64"]

#: Measured joints may read this far beyond a joint limit and still be accepted [rad]
#: (the robot description's one margin; the servo refuses the same readings).
MEASURED_LIMIT_MARGIN_RAD = FEEDBACK_LIMIT_MARGIN_RAD
_INT64_MIN, _INT64_MAX = -(1 << 63), (1 << 63) - 1


def clamp_i64(v: int) -> int:
    """``v`` limited to int64 (telemetry columns), for differences of untrusted stamps."""
    return _INT64_MIN if v < _INT64_MIN else _INT64_MAX if v > _INT64_MAX else v


class _FeatureFault(enum.IntEnum):
    """Why the loop refused the newest feature sample (formatted only when reported)."""

    NONE = 0
    INVALID = 1  # the source said so (its reason)
    FUTURE_STAMP = 2
    BAD_VALUES = 3  # not finite or beyond MAX_FEATURE_ABS
    BAD_SHAPE = 4  # not a numeric length-D vector


class _ServoFault(enum.IntEnum):
    """Why the loop refused the servo's joints (formatted only when reported)."""

    NONE = 0
    UNAVAILABLE = 1  # the link said no
    NON_FINITE = 2
    BEYOND_LIMITS = 3


class JointGate:
    """Accepts measured joints (2, 7) [rad] within the limits plus the margin.

    Args:
        q_lower_rad, q_upper_rad: joint limits (2, 7) [rad], ABB order per arm.
    """

    def __init__(self, q_lower_rad: np.ndarray, q_upper_rad: np.ndarray) -> None:
        self.q_lower_rad = q_lower_rad
        self.q_upper_rad = q_upper_rad
        self._lower = q_lower_rad - MEASURED_LIMIT_MARGIN_RAD
        self._upper = q_upper_rad + MEASURED_LIMIT_MARGIN_RAD
        self._excess = np.zeros_like(q_lower_rad)
        self._fault = _ServoFault.NONE
        self._at = (0, 0, 0.0)  # arm, joint index, value of the first bad joint
        #: Joint vectors refused (non-finite, beyond the limits).
        self.refused = 0

    def unavailable(self) -> None:
        """The link had no joints this tick."""
        self._fault = _ServoFault.UNAVAILABLE

    def accept(self, q: np.ndarray, q_meas: np.ndarray) -> bool:
        """Copy ``q`` into ``q_meas`` if usable; False (reason kept) if refused. No
        allocation on the accept path: two reductions decide (NaN fails both)."""
        np.subtract(q, self._upper, out=self._excess)
        above = float(self._excess.max())
        np.subtract(self._lower, q, out=self._excess)
        below = float(self._excess.max())
        if above <= 0.0 and below <= 0.0:
            self._fault = _ServoFault.NONE
            q_meas[:] = q
            return True
        # The fault path (the tick holds): small temporaries are fine here.
        self.refused += 1
        finite = np.isfinite(q)
        if not finite.all():
            self._fault = _ServoFault.NON_FINITE
            arm, j = (int(x) for x in np.argwhere(~finite)[0])
        else:
            self._fault = _ServoFault.BEYOND_LIMITS
            beyond = (q > self._upper) | (q < self._lower)
            arm, j = (int(x) for x in np.argwhere(beyond)[0])
        self._at = (arm, j, float(q[arm, j]))
        return False

    @property
    def reason(self) -> str:
        """Why the joints were last refused ("" if they were accepted or the link had none).
        Formats a string: for reports, not the hot path."""
        f = self._fault
        if f is _ServoFault.NONE:
            return ""
        if f is _ServoFault.UNAVAILABLE:
            return "servo link has no joint state"
        arm, j, v = self._at
        name = f"{ARMS[arm]}/joint_{j + 1}"
        if f is _ServoFault.NON_FINITE:
            return f"{name} = {v} rad is not finite; holding (fault)"
        lo, hi = self.q_lower_rad[arm, j], self.q_upper_rad[arm, j]
        return (
            f"{name} = {v:.6g} rad is beyond its limits [{lo:.4f}, {hi:.4f}] rad by more than "
            f"{MEASURED_LIMIT_MARGIN_RAD} rad; holding (fault)"
        )


class FeatureGate:
    """Decides whether a feature sample may enter the controller (module docstring).

    Args:
        feature_dim: ``D``.
        max_age_ns: the staleness limit [ns].
    """

    def __init__(self, feature_dim: int, max_age_ns: int) -> None:
        self.feature_dim = feature_dim
        self.max_age_ns = max_age_ns
        self._fault = _FeatureFault.NONE
        self._future_ns = 0  # how far in the future (FUTURE_STAMP) [ns]
        self._invalid_reason = ""  # the source's reason (INVALID), a reference
        #: The age of the last sample checked, clamped to int64 [ns]; -1 if none.
        self.age_ns = -1
        #: Valid samples refused (future stamp, bad values or shape).
        self.refused = 0

    def clear(self) -> None:
        """No sample was checked this tick."""
        self._fault = _FeatureFault.NONE
        self.age_ns = -1

    def check(self, sample: FeatureSample, now_ns: int) -> HoldReason:
        """The hold ``sample`` imposes at ``now_ns`` [ns] (NONE: its values may be used)."""
        # The stamp comes from outside: its age may be anything (clamped for telemetry).
        age_ns = now_ns - sample.stamp_ns
        self.age_ns = clamp_i64(age_ns)
        if not sample.valid:
            self._fault = _FeatureFault.INVALID
            self._invalid_reason = sample.reason
            return HoldReason.INVALID_FEATURES
        if age_ns < -MAX_STAMP_SKEW_NS:
            # A future stamp would read as fresh until the clock reached it: not trusted.
            self._fault = _FeatureFault.FUTURE_STAMP
            self._future_ns = -self.age_ns
            self.refused += 1
            return HoldReason.INVALID_FEATURES
        if age_ns > self.max_age_ns:
            return HoldReason.STALE_FEATURES
        if not self._usable(sample.values):
            self.refused += 1
            return HoldReason.INVALID_FEATURES
        return HoldReason.NONE

    def _usable(self, values: object) -> bool:
        """Whether a valid sample's ``values`` may enter the controller (no allocation)."""
        if (
            not isinstance(values, np.ndarray)
            or values.shape != (self.feature_dim,)
            or values.dtype.kind not in "fiu"
        ):
            self._fault = _FeatureFault.BAD_SHAPE
            return False
        if not (float(values.min()) >= -MAX_FEATURE_ABS and float(values.max()) <= MAX_FEATURE_ABS):
            self._fault = _FeatureFault.BAD_VALUES
            return False
        return True

    @property
    def reason(self) -> str:
        """Why the newest feature sample was not used ("" if it was). Formats a string."""
        f = self._fault
        if f is _FeatureFault.NONE:
            return ""
        if f is _FeatureFault.INVALID:
            return self._invalid_reason or "invalid"
        if f is _FeatureFault.FUTURE_STAMP:
            return (
                f"feature stamp {self._future_ns / 1e6:.0f} ms in the future of the "
                f"loop's clock (at most {MAX_STAMP_SKEW_NS / 1e6:g} ms): not trusted as fresh"
            )
        if f is _FeatureFault.BAD_VALUES:
            return f"feature values not finite or beyond the bound {MAX_FEATURE_ABS:g}"
        return f"feature values are not a numeric vector of {self.feature_dim} values"
