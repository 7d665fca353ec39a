"""A shipped test double of :class:`~rtdom.hal.base.ArmBackend`: arms that track the servo
core's references with a first-order lag, on a simulated clock.

The fake is the arm hardware only; targets go through the servo core like on every backend
(:meth:`~rtdom.hal.base.ArmBackend.write` → Ruckig → reference guard), so the fake can stand
in for the robot under the servo process (``run_servo(..., backend=FakeArmBackend(...))``).
Per servo cycle (wall-periodic at ``1 / dt_s``):

- :meth:`FakeArmBackend.cycle` steps the core once per arm; its guarded references become
  the arms' inputs;
- :meth:`FakeArmBackend.read` advances the simulated time by ``dt_s`` and moves every joint
  toward its reference: ``q += (1 - exp(-dt/tau)) · (reference - q)``.

Faults can be injected (:meth:`FakeArmBackend.inject`) to exercise a caller's error handling.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from rtdom.hal.base import ArmBackend, ClockKind, ClockSource, Lifecycle, Status
from rtdom.motion.description import ARMS, N_ARM_JOINTS
from rtdom.motion.smoothing import SmootherConfig

__all__ = ["FakeArmBackend"]

#: Most simulated cycles a deactivation brakes for before it gives up (60 s at 4 ms).
_MAX_BRAKE_CYCLES = 15_000


class FakeArmBackend(ArmBackend):
    """First-order tracking arms. ``q0_rad`` maps arm name → 7 joints [rad] (default zeros).

    ``tau_s`` is the tracking time constant [s] (0 = perfect tracking), ``dt_s`` the servo
    cycle and the simulated time per :meth:`read` [s]. ``smoother`` and ``target_timeout_s``
    configure the servo core (as on every backend). Thread: the caller's (single) thread.
    """

    def __init__(
        self,
        arms: Sequence[str] = ARMS,
        *,
        q0_rad: Mapping[str, Sequence[float] | np.ndarray] | None = None,
        tau_s: float = 0.05,
        dt_s: float = 0.004,
        smoother: SmootherConfig | None = None,
        target_timeout_s: float | None = None,
        event_capacity: int = 256,
    ) -> None:
        if not (math.isfinite(tau_s) and tau_s >= 0.0):
            raise ValueError(f"tau_s: must be >= 0 (got {tau_s!r})")
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s: must be > 0 (got {dt_s!r})")
        self._time_ns = 0
        super().__init__(
            arms,
            clock=ClockSource(ClockKind.WALL_PERIODIC, float(dt_s)),
            smoother=smoother,
            target_timeout_s=target_timeout_s,
            event_capacity=event_capacity,
            now_ns=self._sim_now_ns,
        )
        self.tau_s = float(tau_s)
        self.dt_s = float(dt_s)
        n = len(self.arms)
        self._q0 = np.zeros((n, N_ARM_JOINTS))
        for arm, q in (q0_rad or {}).items():
            row = np.asarray(q, dtype=float)
            if row.shape != (N_ARM_JOINTS,) or not np.all(np.isfinite(row)):
                raise ValueError(f"q0_rad[{arm!r}]: expected 7 finite joint values [rad]")
            self._q0[self.state.index(arm)] = row
        self._q = self._q0.copy()
        self._reference = self._q0.copy()  # the arms' input: the core's newest reference
        self._alpha = 1.0 if self.tau_s == 0.0 else 1.0 - math.exp(-self.dt_s / self.tau_s)
        self._injected: list[Status] = []
        #: Calls and outcomes, for assertions in orchestration tests.
        self.reads = 0
        self.cycles = 0
        self.configured_count = 0
        self.cleaned_up_count = 0

    def _sim_now_ns(self) -> int:
        return self._time_ns

    # ------------------------------------------------------------------ fault injection
    def inject(self, status: Status, count: int = 1) -> None:
        """Make the next ``count`` calls to :meth:`read` return ``status`` (state still updates)."""
        self._injected.extend([status] * count)

    @property
    def time_s(self) -> float:
        """Simulated time since configure [s]."""
        return self._time_ns * 1e-9

    @property
    def target_rad(self) -> np.ndarray:
        """The core's current (clamped) targets, ``(n_arms, 7)`` [rad] (a copy)."""
        return np.stack([sm.target_rad for sm in self.core.smoothers])

    @property
    def reference_rad(self) -> np.ndarray:
        """The reference the arms track now (the core's, after the last cycle) [rad] (a copy)."""
        return self._reference.copy()

    # ------------------------------------------------------------------ what the servo reads
    def arm_status(self, index: int) -> Status:
        return Status.ERROR if self._lifecycle is Lifecycle.UNCONFIGURED else Status.OK

    # ------------------------------------------------------------------ lifecycle hooks
    def _on_configure(self) -> Status:
        self._q[:] = self._q0
        self._reference[:] = self._q0
        self._time_ns = 0
        self.state.q_rad[:] = self._q
        self.state.qd_rad_s[:] = 0.0
        self.state.q_ref_rad[:] = self._q
        self.state.valid[:] = True
        self.state.stamp_ns = 0
        self.configured_count += 1
        return Status.OK

    def _on_activate(self) -> Status:
        for i in range(len(self.arms)):  # hold where the arms are
            self.core.seed(i, self._q[i])
        self._reference[:] = self.core.q_ref_rad
        return Status.OK

    def _on_deactivate(self) -> Status:
        """Brake through the core to rest (simulated cycles, no sleeping), then hold: the
        first-order arms stop the instant their reference is their position."""
        self.stop()
        status = Status.OK
        for _ in range(_MAX_BRAKE_CYCLES):
            if self.at_rest:
                break
            self._step_all()
            self.read()
        else:
            status = Status.ERROR
        self._reference[:] = self._q
        self.state.qd_rad_s[:] = 0.0
        self.state.q_ref_rad[:] = self._q
        return status

    def _on_cleanup(self) -> Status:
        self.cleaned_up_count += 1
        return Status.OK

    # ------------------------------------------------------------------ loop
    def read(self) -> Status:
        if self.lifecycle is Lifecycle.UNCONFIGURED:
            return Status.ERROR
        self.reads += 1
        qd = self.state.qd_rad_s
        qd[:] = self._q  # the previous position, until the difference below
        self._q += self._alpha * (self._reference - self._q)
        np.subtract(self._q, qd, out=qd)
        qd /= self.dt_s
        self.state.q_rad[:] = self._q
        self.state.q_ref_rad[:] = self._reference
        self._time_ns += round(self.dt_s * 1e9)
        self.state.stamp_ns = self._time_ns
        if self._injected:
            return self._injected.pop(0)
        return Status.OK

    def cycle(self) -> Status:
        """Step the core once per arm; its references become the arms' inputs."""
        if self._lifecycle is not Lifecycle.ACTIVE:
            return Status.ERROR
        return self._step_all()

    def _step_all(self) -> Status:
        self.cycles += 1
        status = Status.OK
        now = self._time_ns
        for i in range(len(self.arms)):
            if self._step_arm(i, now):
                status = Status.ERROR
        self._reference[:] = self.core.q_ref_rad
        return status
