"""Jerk-limited joint smoothing with Ruckig: one arm (7 joints) stepping toward the newest target.

The servo (HAL) owns one :class:`JointSmoother` per arm and steps it once per servo cycle
(4 ms, clocked by the robot on EGM). The controller writes a joint target at 30 Hz; Ruckig
turns the jumps between those targets into a trajectory that respects per-joint velocity,
acceleration and jerk limits, time-synchronised across the arm's joints.

Conventions: joint vectors in ABB order (joint_1 … joint_7) [rad], velocities [rad/s],
accelerations [rad/s²], jerks [rad/s³], the cycle ``dt_s`` [s].

Every :class:`ruckig.Result` code is mapped to :class:`StepResult`. Ruckig's Python binding
raises :class:`ruckig.RuckigError` instead of returning most error codes; the smoother
catches it and maps the message to the code the C++ library would have returned. On any
error the smoother falls back to Ruckig's documented stop (velocity interface, zero target
velocity) from the current state and reports the error code for that step. The community
build of Ruckig (0.19.4, checked) ignores ``min_position``/``max_position``, so the smoother
checks each new trajectory's position extrema against the hard joint limits itself and
reports :attr:`StepResult.ERROR_POSITIONAL_LIMITS`, the code Ruckig uses for it.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Literal

import numpy as np
import ruckig
from numpy.typing import ArrayLike

from rtdom.motion.description import N_ARM_JOINTS, YUMI
from rtdom.schema import param

__all__ = [
    "SmootherConfig",
    "JointSmoother",
    "ReferenceGuard",
    "StepResult",
    "TargetStatus",
    "classify_ruckig_error",
    "stopping_time_s",
]

#: Joint velocity limits of the YuMi in ABB order [rad/s] (the robot description's table;
#: identical for both arms): 180 deg/s for joints 1, 2, 3, 7 and 400 deg/s for 4, 5, 6.
YUMI_VELOCITY_RAD_S: tuple[float, ...] = tuple(float(v) for v in YUMI.arm("left").velocity_rad_s)

#: Velocity [rad/s] and acceleration [rad/s²] below which a finished trajectory is at rest.
_REST_TOL = 1e-9

SynchronizationName = Literal["time", "phase", "none"]
_SYNCHRONIZATION = {
    "time": ruckig.Synchronization.Time,
    "phase": ruckig.Synchronization.Phase,
    "none": ruckig.Synchronization.No,
}


@dataclass(frozen=True)
class SmootherConfig:
    """Ruckig limits per joint, ABB order (joint_1 … joint_7).

    Defaults: velocities are half the YuMi's joint limits (cloth manipulation does not need
    more, and it leaves headroom for the controller's own tracking). Acceleration and jerk
    are not in the robot description (ABB does not publish them per joint); the defaults are
    chosen so a joint reaches its velocity limit in about 0.4 s (v/a + a/j = 0.31 s + 0.1 s),
    which is gentle for the YuMi's light arms and for a held cloth. The upper bounds on
    acceleration and jerk are sanity caps against typing errors, not hardware figures.
    """

    max_velocity_rad_s: tuple[float, ...] = param(
        tuple(round(v / 2.0, 4) for v in YUMI_VELOCITY_RAD_S),
        "velocity limit per joint [rad/s], at most the YuMi's (pi for 1,2,3,7; 6.98 for 4,5,6)",
        gt=0.0,
        length=N_ARM_JOINTS,
    )
    max_acceleration_rad_s2: tuple[float, ...] = param(
        (5.0, 5.0, 5.0, 10.0, 10.0, 10.0, 5.0),
        "acceleration limit per joint [rad/s^2]",
        gt=0.0,
        le=50.0,
        length=N_ARM_JOINTS,
    )
    max_jerk_rad_s3: tuple[float, ...] = param(
        (50.0, 50.0, 50.0, 100.0, 100.0, 100.0, 50.0),
        "jerk limit per joint [rad/s^3]",
        gt=0.0,
        le=5000.0,
        length=N_ARM_JOINTS,
    )
    limit_margin_rad: float = param(
        0.01, "targets are clamped this far inside the joint limits [rad]", ge=0.0, le=0.2
    )
    synchronization: SynchronizationName = param(
        "time", "Ruckig synchronisation of the joints: time, phase (straight line) or none"
    )
    speed_scale: float = param(
        1.0,
        "bring-up speed scale in (0, 1]: every velocity, acceleration and jerk limit above is "
        "multiplied by it, and the daemon's envelope max_step_m too (first motions on a new "
        "cell at 0.1-0.25; README 'On the robot')",
        gt=0.0,
        le=1.0,
    )

    def scaled_limits(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The velocity [rad/s], acceleration [rad/s²] and jerk [rad/s³] limits the smoother
        and the servo's reference guard use: the configured ones times ``speed_scale``."""
        k = self.speed_scale
        return (
            k * np.asarray(self.max_velocity_rad_s, dtype=np.float64),
            k * np.asarray(self.max_acceleration_rad_s2, dtype=np.float64),
            k * np.asarray(self.max_jerk_rad_s3, dtype=np.float64),
        )

    def validate(self) -> None:
        for i, (v, v_max) in enumerate(
            zip(self.max_velocity_rad_s, YUMI_VELOCITY_RAD_S, strict=True)
        ):
            if v > v_max + 1e-9:
                raise ValueError(
                    f"max_velocity_rad_s[{i}]: {v} exceeds the YuMi's joint_{i + 1} limit "
                    f"{v_max:.4f} rad/s"
                )


class StepResult(enum.IntEnum):
    """Outcome of one :meth:`JointSmoother.step`; values are Ruckig's ``Result`` codes.

    Ruckig name → member: Working → WORKING, Finished → FINISHED, Paused → PAUSED,
    Error → ERROR, ErrorInvalidInput → ERROR_INVALID_INPUT, ErrorTrajectoryDuration →
    ERROR_TRAJECTORY_DURATION, ErrorPositionalLimits → ERROR_POSITIONAL_LIMITS,
    ErrorZeroLimits → ERROR_ZERO_LIMITS, ErrorExecutionTimeCalculation →
    ERROR_EXECUTION_TIME_CALCULATION, ErrorSynchronizationCalculation →
    ERROR_SYNCHRONIZATION_CALCULATION. (ruckig 0.19.4's Python enum exposes seven of these;
    Paused, ErrorTrajectoryDuration and ErrorZeroLimits exist in the C++ library and are
    reached through the exception messages or future bindings.)
    """

    WORKING = 0
    FINISHED = 1
    PAUSED = 2
    ERROR = -1
    ERROR_INVALID_INPUT = -100
    ERROR_TRAJECTORY_DURATION = -101
    ERROR_POSITIONAL_LIMITS = -102
    ERROR_ZERO_LIMITS = -104
    ERROR_EXECUTION_TIME_CALCULATION = -110
    ERROR_SYNCHRONIZATION_CALCULATION = -111

    @property
    def is_error(self) -> bool:
        return self.value < 0

    @classmethod
    def from_ruckig(cls, result: ruckig.Result | int) -> StepResult:
        """Map a Ruckig ``Result`` (or its integer) to a member; unknown codes → ERROR."""
        try:
            return cls(int(result))
        except ValueError:
            return cls.ERROR


def classify_ruckig_error(message: str) -> StepResult:
    """The Result code C++ Ruckig returns for the condition a ``RuckigError`` message names.

    The Python binding throws instead of returning error codes; the messages are stable
    prefixes of ruckig's ``calculator_target.hpp`` and ``input_parameter.hpp``.
    """
    m = message.lower()
    if "zero limits conflict" in m:
        return StepResult.ERROR_ZERO_LIMITS
    if "error in step 1" in m:
        return StepResult.ERROR_EXECUTION_TIME_CALCULATION
    if "error in step 2" in m or "time synchronization" in m:
        return StepResult.ERROR_SYNCHRONIZATION_CALCULATION
    if "position" in m and "limit" in m and "exceed" not in m:
        return StepResult.ERROR_POSITIONAL_LIMITS
    if "duration" in m and "trajectory" in m:
        return StepResult.ERROR_TRAJECTORY_DURATION
    for marker in (
        "should be",
        "valid number",
        "exceeds",
        "undercuts",
        "infinite jerk",
        "can only be used",
        "can not be used",
        "waypoints",
    ):
        if marker in m:
            return StepResult.ERROR_INVALID_INPUT
    return StepResult.ERROR


class TargetStatus(enum.Enum):
    """What :meth:`JointSmoother.set_target` did with a target."""

    ACCEPTED = "accepted"
    CLAMPED = "clamped"  # some joint was outside the limits (minus the margin) and was clamped
    REFUSED = "refused"  # non-finite values: the previous target is kept


def stopping_time_s(v_rad_s: float, a_max: float, j_max: float) -> float:
    """Shortest time [s] to bring one joint moving at ``v_rad_s`` with zero acceleration to
    rest under the acceleration and jerk limits: a triangular acceleration profile when
    ``|v| <= a_max²/j_max`` (``2·sqrt(|v|/j)``), a trapezoidal one otherwise (``|v|/a + a/j``).
    """
    v = abs(v_rad_s)
    if v <= a_max * a_max / j_max:
        return 2.0 * float(np.sqrt(v / j_max))
    return v / a_max + a_max / j_max


def _vector(name: str, value: ArrayLike, dof: int, *, positive: bool = False) -> np.ndarray:
    arr = np.array(value, dtype=float).reshape(-1)
    if arr.shape != (dof,):
        raise ValueError(f"{name}: expected {dof} values, got shape {np.shape(value)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: must be finite (got {arr.tolist()})")
    if positive and not np.all(arr > 0.0):
        raise ValueError(f"{name}: must be > 0 (got {arr.tolist()})")
    return arr


class JointSmoother:
    """One Ruckig instance for one arm, with preallocated input and output parameters.

    Thread: the servo thread only (not thread-safe). Rate: :meth:`step` once per servo cycle
    of ``dt_s``; :meth:`set_target` whenever a new controller target arrives (30 Hz).
    ``q_min``/``q_max`` are the hard joint limits [rad]; targets are clamped to
    ``[q_min + margin, q_max - margin]``. The current setpoint is in :attr:`q_rad`,
    :attr:`qd_rad_s`, :attr:`qdd_rad_s2` (read-only views, updated in place by :meth:`step`).
    """

    def __init__(
        self,
        dof: int = N_ARM_JOINTS,
        *,
        dt_s: float,
        v_max: ArrayLike,
        a_max: ArrayLike,
        j_max: ArrayLike,
        q0: ArrayLike,
        q_min: ArrayLike | None = None,
        q_max: ArrayLike | None = None,
        margin_rad: float = 0.0,
        synchronization: SynchronizationName = "time",
    ) -> None:
        if not isinstance(dof, int) or dof < 1:
            raise ValueError(f"dof: must be a positive integer (got {dof!r})")
        if not (np.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s: must be a positive number of seconds (got {dt_s!r})")
        if synchronization not in _SYNCHRONIZATION:
            raise ValueError(
                f"synchronization: must be one of {', '.join(_SYNCHRONIZATION)} "
                f"(got {synchronization!r})"
            )
        self.dof = dof
        self.dt_s = float(dt_s)
        self.v_max = _vector("v_max", v_max, dof, positive=True)
        self.a_max = _vector("a_max", a_max, dof, positive=True)
        self.j_max = _vector("j_max", j_max, dof, positive=True)
        inf = np.full(dof, np.inf)
        self.q_min = inf * -1.0 if q_min is None else _vector("q_min", q_min, dof)
        self.q_max = inf.copy() if q_max is None else _vector("q_max", q_max, dof)
        if not np.all(self.q_min < self.q_max):
            raise ValueError("q_min: must be below q_max for every joint")
        if not (np.isfinite(margin_rad) and margin_rad >= 0.0):
            raise ValueError(f"margin_rad: must be >= 0 (got {margin_rad!r})")
        self._lo = self.q_min + margin_rad
        self._hi = self.q_max - margin_rad
        if not np.all(self._lo <= self._hi):
            raise ValueError("margin_rad: leaves no room between the joint limits")

        self._ruckig = ruckig.Ruckig(dof, self.dt_s)
        self._inp = ruckig.InputParameter(dof)
        self._out = ruckig.OutputParameter(dof)
        self._inp.max_velocity = self.v_max.tolist()
        self._inp.max_acceleration = self.a_max.tolist()
        self._inp.max_jerk = self.j_max.tolist()
        self._inp.synchronization = _SYNCHRONIZATION[synchronization]
        self._zeros = [0.0] * dof

        self._q = np.zeros(dof)
        self._qd = np.zeros(dof)
        self._qdd = np.zeros(dof)
        self._target = np.zeros(dof)
        self._views = []
        for arr in (self._q, self._qd, self._qdd, self._target):
            view = arr.view()
            view.flags.writeable = False
            self._views.append(view)
        self._stopping = False
        self._last = StepResult.FINISHED
        #: Number of steps that ended in a Ruckig error (each one fell back to a stop).
        self.error_count = 0
        #: The most recent error code (``None`` until one happens).
        self.last_error: StepResult | None = None
        #: Targets clamped into the limits / refused as non-finite.
        self.clamped_count = 0
        self.refused_count = 0
        self.reset(_vector("q0", q0, dof))

    @classmethod
    def from_config(
        cls, cfg: SmootherConfig, arm: str, *, dt_s: float, q0: ArrayLike
    ) -> JointSmoother:
        """A smoother for one YuMi arm (``"left"``/``"right"``) with the table's joint limits
        and ``cfg``'s Ruckig limits times its ``speed_scale``."""
        spec = YUMI.arm(arm)
        v_max, a_max, j_max = cfg.scaled_limits()
        return cls(
            N_ARM_JOINTS,
            dt_s=dt_s,
            v_max=v_max,
            a_max=a_max,
            j_max=j_max,
            q0=q0,
            q_min=spec.lower_rad,
            q_max=spec.upper_rad,
            margin_rad=cfg.limit_margin_rad,
            synchronization=cfg.synchronization,
        )

    # ------------------------------------------------------------------ state
    @property
    def q_rad(self) -> np.ndarray:
        """Current setpoint position [rad] (read-only view)."""
        return self._views[0]

    @property
    def qd_rad_s(self) -> np.ndarray:
        """Current setpoint velocity [rad/s] (read-only view)."""
        return self._views[1]

    @property
    def qdd_rad_s2(self) -> np.ndarray:
        """Current setpoint acceleration [rad/s²] (read-only view)."""
        return self._views[2]

    @property
    def target_rad(self) -> np.ndarray:
        """The (clamped) position target [rad] (read-only view)."""
        return self._views[3]

    @property
    def stopping(self) -> bool:
        """True while in the velocity interface braking to rest (after :meth:`stop` or an error)."""
        return self._stopping

    @property
    def last_result(self) -> StepResult:
        return self._last

    @property
    def at_rest(self) -> bool:
        """The trajectory has finished with zero velocity and acceleration (to 1e-9)."""
        return (
            self._last is StepResult.FINISHED
            and float(np.max(np.abs(self._qd))) < _REST_TOL
            and float(np.max(np.abs(self._qdd))) < _REST_TOL
        )

    # ------------------------------------------------------------------ commands
    def reset(
        self,
        q_rad: ArrayLike,
        qd_rad_s: ArrayLike | None = None,
        qdd_rad_s2: ArrayLike | None = None,
    ) -> None:
        """Re-seed the state (e.g. from robot feedback at a session start) and hold there.

        With a velocity given, the smoother holds the *position* ``q_rad`` as its target, so it
        brakes and returns there within the limits. Not for the hot path (validates, allocates).
        """
        q = _vector("q_rad", q_rad, self.dof)
        qd = np.zeros(self.dof) if qd_rad_s is None else _vector("qd_rad_s", qd_rad_s, self.dof)
        qdd = (
            np.zeros(self.dof)
            if qdd_rad_s2 is None
            else _vector("qdd_rad_s2", qdd_rad_s2, self.dof)
        )
        self._q[:] = q
        self._qd[:] = qd
        self._qdd[:] = qdd
        self._target[:] = q
        self._inp.current_position = q.tolist()
        self._inp.current_velocity = qd.tolist()
        self._inp.current_acceleration = qdd.tolist()
        self._inp.target_position = q.tolist()
        self._inp.target_velocity = self._zeros
        self._inp.target_acceleration = self._zeros
        self._inp.control_interface = ruckig.ControlInterface.Position
        self._stopping = False
        self._ruckig.reset()
        self._last = StepResult.FINISHED if not (np.any(qd) or np.any(qdd)) else StepResult.WORKING

    def set_target(self, q_rad: np.ndarray) -> TargetStatus:
        """Set the newest joint target [rad], clamped into the limits minus the margin.

        Non-finite targets are refused (the previous target is kept). A target also ends a
        stop: the smoother returns to the position interface. Raises ``ValueError`` only for a
        wrongly shaped array (a programming error at the boundary).
        """
        if q_rad.shape != (self.dof,):
            raise ValueError(f"q_rad: expected shape ({self.dof},), got {q_rad.shape}")
        if not np.all(np.isfinite(q_rad)):
            self.refused_count += 1
            return TargetStatus.REFUSED
        np.clip(q_rad, self._lo, self._hi, out=self._target)
        status = TargetStatus.ACCEPTED
        if not np.array_equal(self._target, q_rad):
            self.clamped_count += 1
            status = TargetStatus.CLAMPED
        self._inp.target_position = self._target.tolist()
        if self._stopping:
            self._inp.control_interface = ruckig.ControlInterface.Position
            self._inp.target_velocity = self._zeros
            self._inp.target_acceleration = self._zeros
            self._stopping = False
        return status

    def stop(self) -> None:
        """Brake to rest as fast as the limits allow: Ruckig's documented stop (velocity
        interface, zero target velocity and acceleration). Ends at the next :meth:`set_target`."""
        self._inp.control_interface = ruckig.ControlInterface.Velocity
        self._inp.target_velocity = self._zeros
        self._inp.target_acceleration = self._zeros
        self._stopping = True

    def step(self) -> StepResult:
        """Advance one cycle of ``dt_s``; the new setpoint is in :attr:`q_rad` and friends.

        Returns the Ruckig result for this cycle. On an error code the smoother has already
        switched to a stop from the current state and stepped that instead (or, if even the stop
        fails, holds the position with zero velocity); the error is counted in
        :attr:`error_count` and :attr:`last_error`.
        """
        result = self._update()
        if result is StepResult.WORKING or result is StepResult.FINISHED:
            if self._out.new_calculation and not self._stopping and self._exceeds_limits():
                result = StepResult.ERROR_POSITIONAL_LIMITS
            else:
                self._accept()
                self._last = result
                return result
        self.error_count += 1
        self.last_error = result
        self.stop()
        fallback = self._update()
        if fallback is StepResult.WORKING or fallback is StepResult.FINISHED:
            self._accept()
            self._last = fallback
        else:
            # The stop itself failed (limits corrupted): hold still rather than extrapolate.
            self._qd[:] = 0.0
            self._qdd[:] = 0.0
            self._inp.current_position = self._q.tolist()
            self._inp.current_velocity = self._zeros
            self._inp.current_acceleration = self._zeros
            self._last = StepResult.FINISHED
        return result

    # ------------------------------------------------------------------ internals
    def _update(self) -> StepResult:
        try:
            return StepResult.from_ruckig(self._ruckig.update(self._inp, self._out))
        except ruckig.RuckigError as exc:
            return classify_ruckig_error(str(exc))

    def _accept(self) -> None:
        out = self._out
        self._q[:] = out.new_position
        self._qd[:] = out.new_velocity
        self._qdd[:] = out.new_acceleration
        out.pass_to_input(self._inp)

    def _exceeds_limits(self) -> bool:
        # Only on a new calculation (a new target, ~30 Hz): the trajectory's extrema per joint.
        tol = 1e-9
        for i, bound in enumerate(self._out.trajectory.position_extrema):
            if bound.min < self.q_min[i] - tol or bound.max > self.q_max[i] + tol:
                return True
        return False


class ReferenceGuard:
    """The last check on every reference before it is sent: finite, inside the joint limits,
    and no step beyond ``max_step_rad`` (the Ruckig velocity limit times the cycle) from the
    reference sent before. Position limits take precedence over the step bound.
    Allocation-free; thread: the servo thread."""

    def __init__(self, lower_rad: np.ndarray, upper_rad: np.ndarray, max_step_rad: np.ndarray):
        self.lower = np.array(lower_rad, dtype=float)
        self.upper = np.array(upper_rad, dtype=float)
        self.max_step = np.array(max_step_rad, dtype=float)
        if not (self.lower.shape == self.upper.shape == self.max_step.shape):
            raise ValueError("lower_rad, upper_rad, max_step_rad: must have the same shape")
        if not np.all(self.max_step > 0.0):
            raise ValueError("max_step_rad: must be > 0")
        self._lo = np.empty_like(self.lower)
        self._hi = np.empty_like(self.lower)

    def apply(self, q_rad: np.ndarray, q_last_rad: np.ndarray) -> bool:
        """Move ``q_last_rad`` (in place) to the guarded version of ``q_rad``; True if clamped."""
        if not np.all(np.isfinite(q_rad)):
            return True  # hold the last reference
        lo = np.subtract(q_last_rad, self.max_step, out=self._lo)
        hi = np.add(q_last_rad, self.max_step, out=self._hi)
        np.maximum(lo, self.lower, out=lo)
        np.minimum(hi, self.upper, out=hi)
        np.minimum(np.maximum(q_rad, lo, out=lo), hi, out=q_last_rad)
        return not np.array_equal(q_last_rad, q_rad)
