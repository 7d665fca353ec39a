"""Feature-space goals: a single target, a set (hidden state) or a sequence (paper §goal).

A :class:`Goal` carries ``K`` feature targets (a ``K×D`` array in the units of the active
feature), a tolerance and a timeout. Distances are Euclidean in feature space,
``d_i = ‖s − s*_i‖₂``; a target is *reached* when ``d_i ≤ tolerance``.

- :attr:`GoalMode.SINGLE` — one target ``s*`` (``K = 1``); the goal is reached when the
  feature is within tolerance of it.
- :attr:`GoalMode.SET` — a hidden state represented by several feature vectors
  ``{s(I_1), …, s(I_n)}``: the closest target to the current feature is the active one
  (paper Eq. ``f_h1``); reaching any of them reaches the goal.
- :attr:`GoalMode.SEQUENCE` — a sequential set of states with costs: the next target is
  ``i* = argmin_i (cost_i + d_i)`` over the targets not yet reached (paper Eq. ``f_h2``,
  with the distance standing in for the learned ``H(η(s − s_i))``; with zero costs the
  closest remaining target is next). When ``i*`` is reached it is removed and the next is
  chosen at once; the goal is reached when none remain.

A goal that has not been reached ``timeout_s`` after :meth:`GoalManager.set_goal` ends as
``TIMED_OUT``. With no active goal :meth:`GoalManager.active_target` returns None and the
tick holds.

Threading: the manager belongs to the loop thread. ``set_goal`` copies the targets into
buffers allocated at construction; ``active_target`` runs once per tick without allocating.

One goal mode and one set of bounds cross the stack: :class:`GoalMode` *is*
:class:`rtdom.transport.messages.GoalMode`, and a goal from the wire was bounded by the
decoder (:class:`~rtdom.transport.messages.GoalRequest`: targets within
``MAX_FEATURE_ABS``, tolerance within ``MAX_GOAL_TOLERANCE``, timeout within
``MAX_GOAL_TIMEOUT_S``) and becomes a :class:`Goal` through :meth:`Goal.from_request`.
:func:`validate` applies the same bounds, taken from that module, to goals built in
process (lockstep runs, tasks), and checks what depends on the manager: the feature
dimension and the capacity. Whatever a goal holds, ``set_goal`` and ``active_target`` do
not raise for it: a goal that passes :func:`validate` has a deadline that fits in int64 ns
and distances that cannot overflow.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from rtdom.transport.messages import (
    MAX_FEATURE_ABS,
    MAX_FEATURE_ERROR,
    MAX_GOAL_TIMEOUT_S,
    MAX_GOAL_TOLERANCE,
    GoalRequest,
)
from rtdom.vocabulary import GoalMode

__all__ = ["Goal", "GoalManager", "GoalStatus", "validate"]


class GoalStatus(enum.Enum):
    """State of the manager's current goal."""

    NONE = "none"  #: no goal was ever set
    ACTIVE = "active"
    REACHED = "reached"
    TIMED_OUT = "timed_out"
    CANCELLED = "cancelled"


@dataclass(frozen=True, eq=False)
class Goal:
    """A feature-space goal as received from a client (validate with :func:`validate`).

    Attributes:
        mode: single, set or sequence.
        targets: ``K×D`` feature targets (units of the active feature).
        tolerance: reach radius, Euclidean in feature space (same units), in
            ``(0, MAX_GOAL_TOLERANCE]``.
        timeout_s: time allowed to reach the goal from ``set_goal`` [s], in
            ``(0, MAX_GOAL_TIMEOUT_S]``; ``inf`` = none.
        costs: sequence only, optional: per-target sequential cost (``K``), ≥ 0, added to
            the distance when choosing the next target; None = zeros (closest next).
    """

    mode: GoalMode
    targets: np.ndarray
    tolerance: float
    timeout_s: float = math.inf
    costs: np.ndarray | None = None

    @classmethod
    def single(cls, target: np.ndarray, tolerance: float, timeout_s: float = math.inf) -> Goal:
        """A single-target goal from one ``D`` vector."""
        return cls(GoalMode.SINGLE, np.atleast_2d(np.asarray(target)), tolerance, timeout_s)

    @classmethod
    def from_request(cls, req: GoalRequest) -> Goal:
        """The goal a decoded :class:`GoalRequest` asks for (its timeout 0 = none = ``inf``).

        The targets are the request's read-only array; :meth:`GoalManager.set_goal` copies
        them into its own buffers.
        """
        timeout_s = math.inf if req.timeout_s == 0 else float(req.timeout_s)
        return cls(req.mode, req.targets, float(req.tolerance), timeout_s)


def validate(goal: Goal, feature_dim: int, max_targets: int = 64) -> str | None:
    """Why ``goal`` cannot be accepted for a feature of dimension ``feature_dim``, or None.

    The reason is one readable sentence for the client's reply.
    """
    if not isinstance(goal.mode, GoalMode):
        return f"mode must be one of {', '.join(m.value for m in GoalMode)} (got {goal.mode!r})"
    t = goal.targets
    if not isinstance(t, np.ndarray) or t.dtype.kind not in "fiu":
        return "targets must be a numeric array"
    if t.ndim != 2:
        return f"targets must be a K×D array (got {t.ndim} dimension(s))"
    k, d = t.shape
    if k == 0:
        return "targets is empty: a goal needs at least one target"
    if k > max_targets:
        return f"too many targets: {k} > the limit of {max_targets}"
    if goal.mode is GoalMode.SINGLE and k != 1:
        return f"a single goal needs exactly one target (got {k})"
    if d != feature_dim:
        return f"dimension mismatch: targets have D={d} but the active feature has D={feature_dim}"
    if not np.all(np.isfinite(t)):
        row = int(np.flatnonzero(~np.isfinite(t).all(axis=1))[0])
        return f"targets are not finite (NaN or inf in target {row})"
    if np.any(np.abs(t) > MAX_FEATURE_ABS):
        row = int(np.flatnonzero((np.abs(t) > MAX_FEATURE_ABS).any(axis=1))[0])
        return f"targets exceed the feature bound {MAX_FEATURE_ABS:g} in magnitude (target {row})"
    tol = goal.tolerance
    if (
        isinstance(tol, bool)
        or not isinstance(tol, int | float)
        or not math.isfinite(tol)
        or tol <= 0
    ):
        return f"tolerance must be a finite number > 0 (got {tol!r})"
    if tol > MAX_GOAL_TOLERANCE:
        return (
            f"tolerance must be <= {MAX_GOAL_TOLERANCE:g} feature units (a larger reach radius "
            f"would count goals reached at once) (got {tol:g})"
        )
    to = goal.timeout_s
    if isinstance(to, bool) or not isinstance(to, int | float) or math.isnan(to) or to <= 0:
        return f"timeout_s must be > 0 (inf for none) (got {to!r})"
    if not math.isinf(to) and to > MAX_GOAL_TIMEOUT_S:
        return f"timeout_s must be <= {MAX_GOAL_TIMEOUT_S:g} s (24 h; inf for none) (got {to:g})"
    if goal.costs is not None:
        if goal.mode is not GoalMode.SEQUENCE:
            return "costs are only meaningful for a sequence goal"
        c = goal.costs
        if not isinstance(c, np.ndarray) or c.dtype.kind not in "fiu" or c.shape != (k,):
            return f"costs must be a numeric vector of length K={k}"
        if not np.all(np.isfinite(c)) or np.any(c < 0):
            return "costs must be finite and >= 0"
        if np.any(c > MAX_FEATURE_ERROR):
            # A cost is added to a distance: beyond the largest distance it means nothing.
            return f"costs must be <= {MAX_FEATURE_ERROR:g} (the largest feature distance)"
    return None


class GoalManager:
    """Holds the current goal and picks the active target each tick (loop thread).

    Args:
        feature_dim: dimension ``D`` of the active feature.
        max_targets: capacity; goals with more targets are rejected.
    """

    def __init__(self, feature_dim: int, max_targets: int = 64) -> None:
        if feature_dim < 1:
            raise ValueError(f"feature_dim: must be >= 1 (got {feature_dim})")
        if max_targets < 1:
            raise ValueError(f"max_targets: must be >= 1 (got {max_targets})")
        self.max_targets = int(max_targets)
        self._allocate(int(feature_dim))
        self.status = GoalStatus.NONE

    def _allocate(self, feature_dim: int) -> None:
        self.feature_dim = feature_dim
        kmax = self.max_targets
        self._targets = np.zeros((kmax, feature_dim))
        self._costs = np.zeros(kmax)
        # 0 for a target still to reach, inf once reached: added to the score so argmin
        # skips reached targets without a boolean-indexing allocation.
        self._penalty = np.zeros(kmax)
        self._diff = np.zeros((kmax, feature_dim))
        self._dist = np.zeros(kmax)
        self._score = np.zeros(kmax)
        self._k = 0
        self._mode = GoalMode.SINGLE
        self._tolerance = 0.0
        self._deadline_ns: int | None = None
        self._start_ns = 0
        self._active = -1
        #: distance from the feature to the active target at the last tick (nan if none)
        self.distance = math.nan
        #: targets reached so far in the current goal
        self.reached_count = 0

    @property
    def mode(self) -> GoalMode:
        return self._mode

    @property
    def remaining(self) -> int:
        """Targets still to reach (sequence), or K while a single/set goal is active; 0 when
        no goal is active."""
        if self.status is not GoalStatus.ACTIVE:
            return 0
        return self._k - self.reached_count if self._mode is GoalMode.SEQUENCE else self._k

    @property
    def active_index(self) -> int:
        """Index into the goal's targets of the target chosen at the last tick (-1 if none)."""
        return self._active

    def set_goal(self, goal: Goal, now_ns: int) -> str | None:
        """Validate and activate ``goal`` (replacing any current one) at ``now_ns`` [ns].

        Returns None when accepted, or the rejection reason (the current goal is then kept).
        """
        reason = validate(goal, self.feature_dim, self.max_targets)
        if reason is not None:
            return reason
        k = goal.targets.shape[0]
        self._targets[:k] = goal.targets
        self._costs[:k] = 0.0 if goal.costs is None else goal.costs
        self._penalty[:] = np.inf
        self._penalty[:k] = 0.0
        self._k = k
        self._mode = goal.mode
        self._tolerance = float(goal.tolerance)
        self._start_ns = int(now_ns)
        self._deadline_ns = (
            None if math.isinf(goal.timeout_s) else self._start_ns + round(goal.timeout_s * 1e9)
        )
        self._active = -1
        self.distance = math.nan
        self.reached_count = 0
        self.status = GoalStatus.ACTIVE
        return None

    def cancel(self) -> None:
        """End the current goal (status CANCELLED); the tick holds from now on."""
        if self.status is GoalStatus.ACTIVE:
            self.status = GoalStatus.CANCELLED
            self._active = -1

    def set_feature_dim(self, feature_dim: int) -> None:
        """Switch to a feature of another dimension; cancels any active goal. Allocates
        (not for the hot path)."""
        if feature_dim < 1:
            raise ValueError(f"feature_dim: must be >= 1 (got {feature_dim})")
        self.cancel()
        status = self.status
        self._allocate(int(feature_dim))
        self.status = status

    def elapsed_s(self, now_ns: int) -> float:
        """Time since the current goal was set [s]."""
        return (now_ns - self._start_ns) * 1e-9

    def active_target(self, s: np.ndarray, now_ns: int) -> np.ndarray | None:
        """The target to servo toward for feature ``s`` at ``now_ns`` [ns], or None (hold).

        Updates the goal: reached targets are removed (sequence), the status turns REACHED
        when the goal is complete and TIMED_OUT past the timeout (reaching is checked
        first). A non-finite ``s`` returns None without changing the goal (the feature
        watchdog holds the tick). The returned row is a view into the manager's buffer:
        read it, do not keep or modify it past the next ``set_goal``.

        Raises ValueError when ``s`` is not a length-``D`` vector (a wiring error).
        """
        if s.shape != (self.feature_dim,):
            raise ValueError(f"s: expected shape ({self.feature_dim},), got {s.shape}")
        if self.status is not GoalStatus.ACTIVE:
            return None
        k = self._k
        # The sum is non-finite iff an element is (or the sum overflows, which holds too);
        # it avoids allocating an isfinite mask per tick.
        if not math.isfinite(float(np.sum(s))):
            self._active = -1
            self.distance = math.nan
            self._timeout(now_ns)
            return None
        diff = self._diff[:k]
        dist = self._dist[:k]
        np.subtract(self._targets[:k], s, out=diff)
        np.einsum("kd,kd->k", diff, diff, out=dist)
        np.sqrt(dist, out=dist)
        tol = self._tolerance
        if self._mode is GoalMode.SEQUENCE:
            score = self._score[:k]
            penalty = self._penalty[:k]
            np.add(self._costs[:k], dist, out=score)
            np.add(score, penalty, out=score)
            while True:
                if self.reached_count >= k:
                    self._finish(-1, self.distance)
                    return None
                i = int(np.argmin(score))
                # penalty[i] != 0 only if every remaining score overflowed to inf.
                if dist[i] > tol or penalty[i] != 0.0:
                    break
                # Reached: remove it and choose the next target with the same feature.
                penalty[i] = score[i] = math.inf
                self.reached_count += 1
                self.distance = float(dist[i])
        else:
            i = int(np.argmin(dist))
            if dist[i] <= tol:
                self.reached_count = 1
                self._finish(i, float(dist[i]))
                return None
        self._active = i
        self.distance = float(dist[i])
        if self._deadline_ns is not None and now_ns >= self._deadline_ns:
            self._timeout(now_ns)
            return None
        return self._targets[i]

    def _finish(self, i: int, distance: float) -> None:
        self.status = GoalStatus.REACHED
        self._active = i
        self.distance = distance

    def _timeout(self, now_ns: int) -> None:
        if self._deadline_ns is not None and now_ns >= self._deadline_ns:
            self.status = GoalStatus.TIMED_OUT
            self._active = -1
