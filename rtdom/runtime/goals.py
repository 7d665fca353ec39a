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

One goal mode, one goal type and one set of checks cross the stack. The mode is
:class:`rtdom.vocabulary.GoalMode`. A goal is checked once, when it is built, by the one
function that bounds goals, :func:`rtdom.transport.messages.check_goal`: a goal from the
wire when its :class:`~rtdom.transport.messages.GoalRequest` is decoded (and becomes a
:class:`Goal` through :meth:`Goal.from_request`, trusted, not checked again), a goal built
in process (lockstep runs, tasks, tests) in :class:`Goal`'s constructor, which raises
:class:`~rtdom.transport.base.MessageError` naming the field (``Goal.tolerance: …``).
:func:`validate` then checks only what the constructor cannot know, the feature dimension
and the manager's capacity. Whatever a goal holds, ``set_goal`` and ``active_target`` do
not raise for it: a goal that was built has a deadline that fits in int64 ns and distances
that cannot overflow.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from rtdom.transport.base import MessageError
from rtdom.transport.messages import MAX_FEATURE_ERROR, GoalRequest, check_goal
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
    """A feature-space goal, checked when built (module docstring).

    Attributes:
        mode: single, set or sequence.
        targets: ``K×D`` feature targets (units of the active feature), float64, read-only;
            ``1 ≤ K ≤ MAX_GOAL_TARGETS`` (``K = 1`` for single), finite,
            ``|x| ≤ MAX_FEATURE_ABS``.
        tolerance: reach radius, Euclidean in feature space (same units), in
            ``(0, MAX_GOAL_TOLERANCE]``.
        timeout_s: time allowed to reach the goal from ``set_goal`` [s], in
            ``(0, MAX_GOAL_TIMEOUT_S]``; ``inf`` = none (the wire's 0).
        costs: sequence only, optional: per-target sequential cost (``K``), in
            ``[0, MAX_FEATURE_ERROR]``, added to the distance when choosing the next target;
            None = zeros (closest next). Costs do not travel on the wire.

    Raises:
        MessageError: a field out of its bounds, named (``Goal.targets: …``).
    """

    mode: GoalMode
    targets: np.ndarray
    tolerance: float
    timeout_s: float = math.inf
    costs: np.ndarray | None = None

    def __post_init__(self) -> None:
        to = self.timeout_s
        number = isinstance(to, int | float) and not isinstance(to, bool)
        if number and to == 0:
            # The wire's "none" is 0; in process it is inf, and 0 s is no time at all.
            raise MessageError("Goal.timeout_s", "must be > 0 (inf for none) (got 0)")
        none = number and math.isinf(to) and to > 0
        mode, targets, tolerance, timeout_s = check_goal(
            "Goal", self.mode, self.targets, self.tolerance, 0.0 if none else to
        )
        object.__setattr__(self, "mode", mode)
        object.__setattr__(self, "targets", targets)
        object.__setattr__(self, "tolerance", tolerance)
        object.__setattr__(self, "timeout_s", math.inf if none else timeout_s)
        if self.costs is not None:
            object.__setattr__(self, "costs", _check_costs(mode, self.costs, targets.shape[0]))

    @classmethod
    def single(cls, target: np.ndarray, tolerance: float, timeout_s: float = math.inf) -> Goal:
        """A single-target goal from one ``D`` vector."""
        return cls(GoalMode.SINGLE, np.atleast_2d(np.asarray(target)), tolerance, timeout_s)

    @classmethod
    def from_request(cls, req: GoalRequest) -> Goal:
        """The goal a decoded :class:`GoalRequest` asks for (its timeout 0 = none = ``inf``).

        Trusted: the request ran the same checks when it was decoded, so they do not run
        again. The targets are the request's read-only array; :meth:`GoalManager.set_goal`
        copies them into its own buffers.
        """
        goal = object.__new__(cls)
        object.__setattr__(goal, "mode", req.mode)
        object.__setattr__(goal, "targets", req.targets)
        object.__setattr__(goal, "tolerance", req.tolerance)
        object.__setattr__(goal, "timeout_s", math.inf if req.timeout_s == 0 else req.timeout_s)
        object.__setattr__(goal, "costs", None)
        return goal


def _check_costs(mode: GoalMode, costs: object, k: int) -> np.ndarray:
    """A sequence goal's costs as a read-only float64 ``(k,)`` array, or MessageError."""
    if mode is not GoalMode.SEQUENCE:
        raise MessageError("Goal.costs", "costs are only meaningful for a sequence goal")
    if not isinstance(costs, np.ndarray) or costs.dtype.kind not in "fiu" or costs.shape != (k,):
        raise MessageError("Goal.costs", f"must be a numeric vector of length K={k}")
    c = costs.astype(np.float64)
    if not np.all(np.isfinite(c)) or np.any(c < 0):
        raise MessageError("Goal.costs", "must be finite and >= 0")
    if np.any(c > MAX_FEATURE_ERROR):
        # A cost is added to a distance: beyond the largest distance it means nothing.
        raise MessageError(
            "Goal.costs", f"must be <= {MAX_FEATURE_ERROR:g} (the largest feature distance)"
        )
    c.flags.writeable = False
    return c


def validate(goal: Goal, feature_dim: int, max_targets: int = 64) -> str | None:
    """Why ``goal`` cannot be accepted here, or None: what its constructor cannot know, the
    feature dimension ``feature_dim`` and the manager's capacity ``max_targets``.

    The reason is one readable sentence for the client's reply.
    """
    k, d = goal.targets.shape
    if k > max_targets:
        return f"too many targets: {k} > the limit of {max_targets}"
    if d != feature_dim:
        return f"goal targets have dimension {d}; the active feature has dimension {feature_dim}"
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
