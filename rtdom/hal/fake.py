"""A shipped test double of :class:`~rtdom.hal.base.ArmBackend`: arms that track targets
with a first-order lag, on a simulated clock.

Each :meth:`FakeArmBackend.read` advances the simulated time by ``dt_s`` (sim-stepped mode)
and moves every joint toward its target: ``q += (1 - exp(-dt/tau)) · (target - q)``.
Targets are clamped into the YuMi's joint limits exactly like a real backend would.
Faults can be injected (:meth:`inject`) to exercise a caller's error handling.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from rtdom.hal.base import ArmBackend, BackendEvent, Lifecycle, Status
from rtdom.motion.description import ARMS, N_ARM_JOINTS, YUMI

__all__ = ["FakeArmBackend"]


class FakeArmBackend(ArmBackend):
    """First-order tracking arms. ``q0_rad`` maps arm name → 7 joints [rad] (default zeros).

    ``tau_s`` is the tracking time constant [s] (0 = perfect tracking), ``dt_s`` the
    simulated time per :meth:`read` [s]. Thread: the caller's (single) thread.
    """

    def __init__(
        self,
        arms: Sequence[str] = ARMS,
        *,
        q0_rad: Mapping[str, Sequence[float] | np.ndarray] | None = None,
        tau_s: float = 0.05,
        dt_s: float = 0.004,
        event_capacity: int = 256,
    ) -> None:
        super().__init__(arms, event_capacity=event_capacity)
        if not (math.isfinite(tau_s) and tau_s >= 0.0):
            raise ValueError(f"tau_s: must be >= 0 (got {tau_s!r})")
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s: must be > 0 (got {dt_s!r})")
        self.tau_s = float(tau_s)
        self.dt_s = float(dt_s)
        n = len(self.arms)
        self._q0 = np.zeros((n, N_ARM_JOINTS))
        for arm, q in (q0_rad or {}).items():
            row = np.asarray(q, dtype=float)
            if row.shape != (N_ARM_JOINTS,) or not np.all(np.isfinite(row)):
                raise ValueError(f"q0_rad[{arm!r}]: expected 7 finite joint values [rad]")
            self._q0[self.state.index(arm)] = row
        self._lower = np.stack([YUMI.arm(a).lower_rad for a in self.arms])
        self._upper = np.stack([YUMI.arm(a).upper_rad for a in self.arms])
        self._q = self._q0.copy()
        self._target = self._q0.copy()
        self._alpha = 1.0 if self.tau_s == 0.0 else 1.0 - math.exp(-self.dt_s / self.tau_s)
        self._time_ns = 0
        self._injected: list[Status] = []
        #: Calls and outcomes, for assertions in orchestration tests.
        self.reads = 0
        self.writes = 0
        self.targets_clamped = 0
        self.targets_refused = 0
        self.configured_count = 0
        self.cleaned_up_count = 0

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
        """Current (clamped) targets, ``(n_arms, 7)`` [rad] (a copy)."""
        return self._target.copy()

    # ------------------------------------------------------------------ lifecycle hooks
    def _on_configure(self) -> Status:
        self._q[:] = self._q0
        self._target[:] = self._q0
        self._time_ns = 0
        self.state.q_rad[:] = self._q
        self.state.qd_rad_s[:] = 0.0
        self.state.q_ref_rad[:] = self._q
        self.state.valid[:] = True
        self.state.stamp_ns = 0
        self.configured_count += 1
        return Status.OK

    def _on_activate(self) -> Status:
        self._target[:] = self._q  # hold where the arms are
        return Status.OK

    def _on_deactivate(self) -> Status:
        # First-order arms stop the instant their target is their position.
        self._target[:] = self._q
        self.state.qd_rad_s[:] = 0.0
        self.state.q_ref_rad[:] = self._q
        return Status.OK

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
        self._q += self._alpha * (self._target - self._q)
        np.subtract(self._q, qd, out=qd)
        qd /= self.dt_s
        self.state.q_rad[:] = self._q
        self.state.q_ref_rad[:] = self._target
        self._time_ns += round(self.dt_s * 1e9)
        self.state.stamp_ns = self._time_ns
        if self._injected:
            return self._injected.pop(0)
        return Status.OK

    def write(self, q_target_rad: np.ndarray) -> Status:
        if self.lifecycle is not Lifecycle.ACTIVE:
            return Status.ERROR
        self.writes += 1
        shape = (len(self.arms), N_ARM_JOINTS)
        if np.shape(q_target_rad) != shape:
            self.targets_refused += 1
            self.events.push(self._time_ns, 0, BackendEvent.TARGET_REFUSED)
            return Status.ERROR
        status = Status.OK
        for i in range(len(self.arms)):
            row = q_target_rad[i]
            if not np.all(np.isfinite(row)):
                self.targets_refused += 1
                self.events.push(self._time_ns, i, BackendEvent.TARGET_REFUSED)
                status = Status.ERROR
                continue
            np.clip(row, self._lower[i], self._upper[i], out=self._target[i])
            if not np.array_equal(self._target[i], row):
                self.targets_clamped += 1
                self.events.push(self._time_ns, i, BackendEvent.TARGET_CLAMPED)
        return status
