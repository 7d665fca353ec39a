"""The controller interface: feature error in, end-effector displacement out.

A controller maps the current feature vector ``s`` and the goal ``s*`` (both in feature
space, the units of whatever the perception extractor produces) to ``δr``, the commanded
displacement of the grasped points for one control tick, stacked over the end effectors
(``action_dim`` entries, [m] in the frame the daemon hands to IK). The paper's control law is
``δr = H(η·(s* − s))`` with ``H`` the interaction function and ``η`` the feedback gain.

Lifecycle and threads (all calls from the daemon's control thread, never concurrently):

- :meth:`Controller.reset` starts an episode toward a goal. Learned models persist across
  episodes (online learning continues); :meth:`Controller.clear` discards them.
- :meth:`Controller.act` runs every tick (30 Hz) inside the act budget (default 5 ms).
- :meth:`Controller.learn` runs after the write, in the slack of the same tick, with the pair
  ``(δs, δr)``: ``δs = s_t − s_{t−1}`` the measured feature change and ``δr`` the displacement
  that was commanded between the two measurements.
- :meth:`Controller.set_state` runs every tick just before ``act`` with the end-effector
  configuration ``r`` (``action_dim`` entries, [m], same frame as ``δr``): the daemon's
  commanded TCP positions. Controllers whose law does not depend on ``r`` ignore it (the
  base class); the forest's absolute-target policy needs it (``δr = gain·(r* − r)``).

Goal-free controllers (:attr:`Controller.goal_free`, the random-forest policy): the trained
policy carries the task's target itself, so ``act`` runs without a feature-space goal; the
daemon runs such a controller between its ``start`` and ``stop`` commands and refuses goals
for it. Every other controller holds without a goal.

Inputs are validated at this boundary (shape, finiteness); a rejected call raises
:class:`ControllerInputError` naming the argument and leaves the controller unchanged.
Implementations: :mod:`rtdom.control.linear`, :mod:`rtdom.control.jacobian`,
:mod:`rtdom.control.fogpr` (online), :mod:`rtdom.control.forest` and
:mod:`rtdom.control.dictionary` (offline models loaded from a file,
:mod:`rtdom.control.modelfile`); they are chosen by name in :mod:`rtdom.control.registry`.
"""

from __future__ import annotations

import enum
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

__all__ = [
    "Action",
    "ActionSource",
    "Controller",
    "ControllerInputError",
    "MAX_ABS_INPUT",
    "StateCopy",
    "check_vector",
    "saturate",
]


class ControllerInputError(ValueError):
    """A controller input that cannot be used; the message starts with the argument name."""


class ActionSource(enum.Enum):
    """Which path of a controller produced an action.

    - ``HOLD``: no goal is set (or a goal-free policy lacks what it needs, such as the
      state ``r``); ``δr`` is zero.
    - ``MEAN``: the deterministic law (the GP predictive mean, the Jacobian or linear law).
    - ``SAMPLE``: an exploration sample drawn around the GP mean, ``N(μ, (scale·σ)²)``.
    - ``SATURATED``: the law's output was longer than the step limit and was scaled back
      along its own direction to the limit.
    """

    HOLD = "hold"
    MEAN = "mean"
    SAMPLE = "sample"
    SATURATED = "saturated"


@dataclass(frozen=True)
class Action:
    """One tick's command.

    Attributes:
        dr: end-effector displacement for this tick, shape ``(action_dim,)`` [m]. A fresh
            array owned by the caller.
        variance: predictive variance of the interaction function at the query (the GP's
            latent variance, dimensionless, in [0, 1] with the unit-amplitude RBF kernel);
            0.0 for controllers without an uncertainty model.
        source: the path that produced ``dr``.
    """

    dr: np.ndarray
    variance: float
    source: ActionSource


#: Largest magnitude accepted in any controller input. Nothing physical comes close; beyond
#: it the squares that every controller forms would overflow to inf.
MAX_ABS_INPUT = 1e150


def check_positive(name: str, value: float) -> None:
    """Raise ``ValueError("name: must be a positive number (got …)")`` unless ``value`` is a
    finite number > 0 (constructor parameters: gains, rates, step limits)."""
    if not (value > 0.0 and math.isfinite(value)):
        raise ValueError(f"{name}: must be a positive number (got {value})")


def check_vector(name: str, x: object, dim: int) -> np.ndarray:
    """``x`` as a float64 vector of shape ``(dim,)``, or :class:`ControllerInputError`.

    Returns ``x`` itself when it already is a float64 array (no copy), so callers must not
    keep it. NaN, inf and magnitudes above :data:`MAX_ABS_INPUT` are rejected; the test is two
    reductions (NaN propagates through min and max), which allocate nothing.
    """
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ControllerInputError(f"{name}: not a numeric vector ({exc})") from None
    if a.shape != (dim,):
        raise ControllerInputError(f"{name}: expected shape ({dim},), got {a.shape}")
    lo, hi = float(a.min()), float(a.max())
    if not (lo >= -MAX_ABS_INPUT and hi <= MAX_ABS_INPUT):
        if math.isfinite(lo) and math.isfinite(hi):
            raise ControllerInputError(f"{name}: magnitude above {MAX_ABS_INPUT:g}")
        raise ControllerInputError(f"{name}: must be finite (contains NaN or inf)")
    return a


class StateCopy:
    """The configuration ``r`` a controller was last handed by :meth:`Controller.set_state`,
    copied into a preallocated array, for the laws that use it (absolute-target policies,
    scripted motions); ``known`` is False before the first state and after ``None``.
    ``set`` validates ``r`` (:func:`check_vector`) and allocates nothing."""

    __slots__ = ("known", "r")

    def __init__(self, dim: int) -> None:
        self.r = np.zeros(dim)
        self.known = False

    def set(self, r: np.ndarray | None) -> None:
        if r is None:
            self.known = False
            return
        np.copyto(self.r, check_vector("r", r, self.r.shape[0]))
        self.known = True


def saturate(dr: np.ndarray, max_norm: float) -> bool:
    """Scale ``dr`` in place so that ``‖dr‖₂ ≤ max_norm``; True if it was scaled.

    Scaling the whole vector (rather than clipping each entry) keeps the commanded direction,
    which is what the learned and Jacobian laws got right even when their magnitude is off.
    """
    norm = math.sqrt(float(np.dot(dr, dr)))
    if norm <= max_norm:
        return False
    dr *= max_norm / norm
    return True


class Controller(ABC):
    """A feature-space servo controller. See the module docstring for the contract.

    Subclasses implement :meth:`_act`, :meth:`_learn` and :meth:`clear`. The public methods validate inputs
    before any state changes, so a rejected call leaves the controller as it was.
    """

    #: Registry name of the controller (``ControllerConfig.name``).
    name: str = ""
    #: True for a policy that needs no feature-space goal (:class:`ForestController`): its
    #: ``act`` runs without one, and the daemon drives it by ``start`` / ``stop`` commands
    #: and refuses goals for it. False (every feature-servo law): no goal → ``HOLD``.
    goal_free: ClassVar[bool] = False

    def __init__(self, feature_dim: int, action_dim: int, *, max_step_m: float) -> None:
        if feature_dim < 1:
            raise ValueError(f"feature_dim: must be >= 1 (got {feature_dim})")
        if action_dim < 1:
            raise ValueError(f"action_dim: must be >= 1 (got {action_dim})")
        check_positive("max_step_m", max_step_m)
        self.feature_dim = int(feature_dim)
        self.action_dim = int(action_dim)
        self.max_step_m = float(max_step_m)
        self._goal: np.ndarray | None = None

    @property
    def goal(self) -> np.ndarray | None:
        """The episode's goal ``s*`` set by :meth:`reset` (a copy), or None."""
        return None if self._goal is None else self._goal.copy()

    def reset(self, goal: np.ndarray | None) -> None:
        """Start an episode toward ``goal``, the feature-space target ``s*`` (or None).

        With ``goal=None``, :meth:`act` holds (zero ``δr``) unless a goal is passed to it or
        the controller is :attr:`goal_free`. Learned models are kept; call :meth:`clear` to
        discard them.
        """
        g = None if goal is None else check_vector("goal", goal, self.feature_dim).copy()
        self._goal = g

    def set_state(self, r: np.ndarray | None) -> None:
        """The current end-effector configuration ``r`` (``action_dim``,) [m] (or None).

        Called by the daemon's loop every tick just before :meth:`act`. The base class
        ignores it: the feature-servo laws map a feature error to ``δr`` without it.
        Subclasses that use it validate it (:func:`check_vector`) and copy it.
        """
        del r  # deliberately unused here (a concrete no-op, not an abstract hook)

    def act(self, s: np.ndarray, s_goal: np.ndarray | None = None) -> Action:
        """The displacement for this tick from features ``s`` toward ``s_goal``.

        ``s_goal`` defaults to the goal given to :meth:`reset`; with neither, the action is
        ``HOLD`` (zero), except for a :attr:`goal_free` controller, which acts on ``s``
        alone (its :meth:`_act` is then handed ``s`` in place of the goal and must not read
        it). Runs at the control rate inside the act budget.
        """
        s_arr = check_vector("s", s, self.feature_dim)
        goal = self._goal if s_goal is None else check_vector("s_goal", s_goal, self.feature_dim)
        if goal is None:
            if not self.goal_free:
                return Action(np.zeros(self.action_dim), 0.0, ActionSource.HOLD)
            goal = s_arr
        dr = np.empty(self.action_dim)
        variance, source = self._act(s_arr, goal, dr)
        if saturate(dr, self.max_step_m):
            source = ActionSource.SATURATED
        return Action(dr, variance, source)

    def learn(self, ds: np.ndarray, dr: np.ndarray) -> None:
        """Learn from one observed pair: feature change ``ds`` after commanding ``dr`` [m].

        Runs in the slack after the tick's write. Controllers without a model ignore it.
        """
        ds_arr = check_vector("ds", ds, self.feature_dim)
        dr_arr = check_vector("dr", dr, self.action_dim)
        self._learn(ds_arr, dr_arr)

    @abstractmethod
    def clear(self) -> None:
        """Discard everything learned: the model returns to its initial state."""

    @abstractmethod
    def _act(self, s: np.ndarray, goal: np.ndarray, out: np.ndarray) -> tuple[float, ActionSource]:
        """Write the unsaturated ``δr`` into ``out``; return (variance, source)."""

    @abstractmethod
    def _learn(self, ds: np.ndarray, dr: np.ndarray) -> None:
        """Update the model with a validated pair."""
