"""The servo core: per-arm Ruckig, the final reference guard and the target watchdog, once.

Every arm backend owns one :class:`ServoCore` (created by
:meth:`rtdom.hal.base.ArmBackend.configure`), and lockstep's servo uses one directly, so there
is one place where a joint target becomes a reference::

    set_target(i, q_target)   # the controller's newest target, clamped or refused (30 Hz)
    step(i, t_ns)             # once per servo cycle of arm i: watchdog → Ruckig → guard
    q_ref_rad[i]              # the guarded reference to send, qd_ref_rad_s[i] its speed

The core does no I/O and knows no clock of its own: the backend calls :meth:`step` when its
cycle comes. A wall-periodic backend (the MuJoCo world, the fake) steps every engaged arm in
its ``cycle()``; a hardware-clocked one (EGM) steps an arm inside its blocking read, for each
robot message of that arm, and replies at once with :attr:`q_ref_rad` of that arm (so each arm
is clocked by its own robot, and the reply carries the setpoint computed for that message, not
one from an earlier cycle).

Why the core sits below the backends (``motion``, layer 1) and not in ``runtime``: the EGM
reply must carry the newest Ruckig setpoint within the same call that received the robot's
message (the reply latency is the figure the README reports), so the backend must step the
core between its receive and its send. The core is pure computation on arrays with the time
given by the caller, so it needs nothing from ``hal``; ``runtime/servo.py`` (the process) and
``runtime/lockstep.py`` drive it through a backend or directly.

Counting: each arm has :class:`CoreCounters` (a backend may pass its own subclass, e.g. EGM's
per-arm counters, so the figures live in one place). The core reports what happened in a
step as :class:`StepEvents` flags; the backend turns them into its events. Thread: the servo
thread only; :meth:`~ServoCore.set_target`, :meth:`~ServoCore.step`, :meth:`~ServoCore.stop`
and :meth:`~ServoCore.hold` do not allocate.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from rtdom.motion.description import N_ARM_JOINTS, YUMI
from rtdom.motion.smoothing import JointSmoother, ReferenceGuard, SmootherConfig, TargetStatus

__all__ = ["CoreCounters", "ServoCore", "StepEvents"]

#: Relative slack on the guard's per-cycle step bound: Ruckig's own rounding must not count
#: as a clamp.
_GUARD_SLACK = 1e-6


class StepEvents(enum.IntFlag):
    """What happened in one :meth:`ServoCore.step` (flags; ``NONE`` when nothing did)."""

    NONE = 0
    TARGET_STALE = 1  # the watchdog stopped the arm
    SMOOTHER_ERROR = 2  # Ruckig returned an error; the smoother fell back to a stop
    GUARD_CLAMP = 4  # the final guard clamped the reference


# Plain ints in the hot path: enum flag arithmetic costs microseconds per operation.
_STALE = int(StepEvents.TARGET_STALE)
_ERROR = int(StepEvents.SMOOTHER_ERROR)
_CLAMP = int(StepEvents.GUARD_CLAMP)


@dataclass
class CoreCounters:
    """Per-arm counts of the core since configure (plain ints; :meth:`as_dict` for telemetry)."""

    steps: int = 0  # Ruckig steps
    targets_clamped: int = 0  # targets outside the limits (minus the margin), clamped
    targets_refused: int = 0  # non-finite (or misshaped, counted on the first arm) targets
    guard_clamps: int = 0  # references the final guard had to clamp
    smoother_errors: int = 0  # Ruckig errors (each one fell back to a stop)
    stale_stops: int = 0  # watchdog stops: no target within target_timeout_s

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class ServoCore:
    """One Ruckig :class:`~rtdom.motion.smoothing.JointSmoother` and one
    :class:`~rtdom.motion.smoothing.ReferenceGuard` per arm, and the target watchdog.

    Args:
        arms: arm names, in the order of the backend's arrays.
        smoother: the Ruckig limits.
        dt_s: the servo cycle [s] (one :meth:`step` per arm per cycle).
        target_timeout_s: watchdog [s]: an arm whose newest target is older than this when it
            is stepped brakes to rest through Ruckig (event ``TARGET_STALE``) until the next
            target; None: no watchdog (the caller writes every cycle, or watches itself).
        counters: per-arm counters to update (fresh :class:`CoreCounters` if None).

    The smoothers start at the middle of the joint ranges, holding; a backend seeds them at
    the measured joints (:meth:`seed`) before it steps them.
    """

    def __init__(
        self,
        arms: Sequence[str],
        smoother: SmootherConfig,
        dt_s: float,
        *,
        target_timeout_s: float | None = None,
        counters: Sequence[CoreCounters] | None = None,
    ) -> None:
        self.arms = tuple(arms)
        n = len(self.arms)
        self.dt_s = float(dt_s)
        self.counters: list[CoreCounters] = (
            [CoreCounters() for _ in range(n)] if counters is None else list(counters)
        )
        if len(self.counters) != n:
            raise ValueError(f"counters: expected one per arm ({n}), got {len(self.counters)}")
        if target_timeout_s is not None and not (target_timeout_s > 0.0):
            raise ValueError(f"target_timeout_s: must be > 0 or None (got {target_timeout_s!r})")
        self._timeout_ns = None if target_timeout_s is None else round(target_timeout_s * 1e9)
        v_max = smoother.scaled_limits()[0]  # the guard follows the bring-up speed scale
        self.smoothers: list[JointSmoother] = []
        self.guards: list[ReferenceGuard] = []
        for arm in self.arms:
            spec = YUMI.arm(arm)
            q_mid = 0.5 * (spec.lower_rad + spec.upper_rad)
            self.smoothers.append(JointSmoother.from_config(smoother, arm, dt_s=dt_s, q0=q_mid))
            self.guards.append(
                ReferenceGuard(spec.lower_rad, spec.upper_rad, v_max * dt_s * (1 + _GUARD_SLACK))
            )
        #: The guarded reference of each arm [rad] (sent last, or to send), ``(n_arms, 7)``.
        self.q_ref_rad = np.zeros((n, N_ARM_JOINTS))
        #: The Ruckig setpoint velocity behind each reference [rad/s], ``(n_arms, 7)``.
        self.qd_ref_rad_s = np.zeros((n, N_ARM_JOINTS))
        self._last_target_ns = np.zeros(n, dtype=np.int64)
        self._has_target = np.zeros(n, dtype=bool)

    # ------------------------------------------------------------------ state
    def at_rest(self, i: int) -> bool:
        """Arm ``i``'s setpoint has finished at zero velocity and acceleration."""
        return self.smoothers[i].at_rest

    def stopping(self, i: int) -> bool:
        """Arm ``i``'s smoother is braking to rest (after :meth:`stop`, the watchdog or an
        error), until the next target."""
        return self.smoothers[i].stopping

    def has_target(self, i: int) -> bool:
        """Arm ``i`` tracks a target taken since its last seed or stop."""
        return bool(self._has_target[i])

    # ------------------------------------------------------------------ commands
    def seed(self, i: int, q_rad: np.ndarray, qd_rad_s: np.ndarray | None = None) -> None:
        """Start arm ``i`` afresh from measured joints (clipped into the limits) and hold there;
        a measured velocity (clipped to the Ruckig limit) is braked away. The reference becomes
        the held position. Allocates (a session start or a restart, not every cycle)."""
        sm = self.smoothers[i]
        g = self.guards[i]
        q = np.clip(q_rad, g.lower, g.upper)
        qd = None if qd_rad_s is None else np.clip(qd_rad_s, -sm.v_max, sm.v_max)
        sm.reset(q, qd)
        self.q_ref_rad[i] = q
        self.qd_ref_rad_s[i] = 0.0
        self._has_target[i] = False

    def hold(self, i: int, q_rad: np.ndarray) -> None:
        """Set arm ``i``'s reference to ``q_rad`` clipped into the limits, at zero speed, without
        stepping (an arm that is not commanded holds where it is measured)."""
        g = self.guards[i]
        np.clip(q_rad, g.lower, g.upper, out=self.q_ref_rad[i])
        self.qd_ref_rad_s[i] = 0.0

    def set_target(self, i: int, q_target_rad: np.ndarray, t_ns: int) -> TargetStatus:
        """Arm ``i``'s newest target, 7 joints [rad]: clamped into the limits minus the margin
        (``CLAMPED``) or, if not finite, refused (``REFUSED``, the previous target kept); both
        counted. ``t_ns`` feeds the watchdog. A target ends a stop."""
        result = self.smoothers[i].set_target(q_target_rad)
        counters = self.counters[i]
        if result is TargetStatus.REFUSED:
            counters.targets_refused += 1
            return result
        if result is TargetStatus.CLAMPED:
            counters.targets_clamped += 1
        self._last_target_ns[i] = t_ns
        self._has_target[i] = True
        return result

    def refuse_misshaped(self) -> None:
        """Count a target array of the wrong shape or type (once, on the first arm)."""
        self.counters[0].targets_refused += 1

    def stop(self, i: int) -> None:
        """Brake arm ``i`` to rest through Ruckig (velocity interface, zero target); the next
        target resumes tracking."""
        self.smoothers[i].stop()
        self._has_target[i] = False

    def stop_all(self) -> None:
        for i in range(len(self.smoothers)):
            self.stop(i)

    def step(self, i: int, t_ns: int) -> int:
        """One servo cycle of arm ``i`` at ``t_ns`` [ns]: the watchdog (a target older than
        ``target_timeout_s`` → stop), one Ruckig step (an error falls back to a stop), the
        guard into :attr:`q_ref_rad` ``[i]`` and :attr:`qd_ref_rad_s` ``[i]``. Returns what
        happened, counted: :class:`StepEvents` bits (0 when nothing did)."""
        sm = self.smoothers[i]
        counters = self.counters[i]
        happened = 0
        timeout = self._timeout_ns
        if (
            timeout is not None
            and self._has_target[i]
            and t_ns - int(self._last_target_ns[i]) > timeout
        ):
            sm.stop()  # the controller's targets went stale
            self._has_target[i] = False
            counters.stale_stops += 1
            happened |= _STALE
        result = sm.step()
        counters.steps += 1
        if result.is_error:
            counters.smoother_errors += 1
            happened |= _ERROR
        if self.guards[i].apply(sm.q_rad, self.q_ref_rad[i]):
            counters.guard_clamps += 1
            happened |= _CLAMP
        self.qd_ref_rad_s[i] = sm.qd_rad_s
        return happened
