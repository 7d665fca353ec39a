"""Synthetic plants and a closed-loop runner: the test double of the control package.

A plant maps a commanded end-effector displacement ``δr`` [m] to a feature change ``δs``
(quasi-static, as in the paper's formulation ``δs = H⁻¹(δr)``), optionally with seeded
Gaussian measurement noise on the features. Used by the tests (FO-GPR against the linear and
Jacobian baselines) and by anyone who wants to exercise a controller without the simulator.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from rtdom.control.base import Action, ActionSource, Controller

__all__ = [
    "ClosedLoopResult",
    "GainScheduledPlant",
    "LinearPlant",
    "Plant",
    "explore",
    "rotation_2d",
    "clustered_stream",
    "run_closed_loop",
]


def rotation_2d(angle_rad: float) -> np.ndarray:
    """The 2 × 2 rotation by ``angle_rad`` [rad]."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s], [s, c]])


class Plant(ABC):
    """``δs = f(δr) + noise``; subclasses implement :meth:`response`."""

    def __init__(
        self, feature_dim: int, action_dim: int, *, noise_std: float = 0.0, seed: int = 0
    ) -> None:
        self.feature_dim = feature_dim
        self.action_dim = action_dim
        self.noise_std = float(noise_std)
        self._rng = np.random.default_rng(seed)

    @abstractmethod
    def response(self, dr: np.ndarray) -> np.ndarray:
        """Noise-free feature change for the displacement ``dr`` [m]."""

    def step(self, dr: np.ndarray) -> np.ndarray:
        """Measured feature change: the response plus seeded Gaussian noise."""
        ds = self.response(dr)
        if self.noise_std > 0.0:
            ds = ds + self._rng.normal(0.0, self.noise_std, self.feature_dim)
        return ds


class LinearPlant(Plant):
    """``δs = J·δr``: the model the adaptive Jacobian assumes."""

    def __init__(self, jacobian: np.ndarray, *, noise_std: float = 0.0, seed: int = 0) -> None:
        J = np.asarray(jacobian, dtype=float)
        super().__init__(J.shape[0], J.shape[1], noise_std=noise_std, seed=seed)
        self.jacobian = J

    def response(self, dr: np.ndarray) -> np.ndarray:
        return self.jacobian @ dr


class GainScheduledPlant(Plant):
    """Smooth nonlinear plant ``δs = J·δr·h(‖δr‖)``, ``h(r) = 1 + (g₀ − 1)·exp(−r²/r₀²)``.

    Small steps see ``g₀`` times the gain of large ones (a stiff object that yields once
    pushed far enough). For ``1 ≤ g₀ < 3.2`` the map is smooth, odd and strictly monotone
    along every direction, hence invertible: the interaction function ``H`` exists and is
    nonlinear. A linear servo calibrated on large steps (``G = −J⁻¹``) with gain ``η`` sees a
    loop factor ``1 − η·g₀`` near the goal; for ``η·g₀ > 2`` it cannot settle and ends in a
    limit cycle, while a controller that has learned ``H`` contracts the error by ``1 − η``.
    """

    def __init__(
        self,
        jacobian: np.ndarray,
        *,
        small_step_gain: float = 3.0,
        knee_m: float = 0.002,
        noise_std: float = 0.0,
        seed: int = 0,
    ) -> None:
        J = np.asarray(jacobian, dtype=float)
        super().__init__(J.shape[0], J.shape[1], noise_std=noise_std, seed=seed)
        if not 1.0 <= small_step_gain < 3.2:
            raise ValueError(f"small_step_gain: must be in [1, 3.2) (got {small_step_gain})")
        if not knee_m > 0.0:
            raise ValueError(f"knee_m: must be > 0 (got {knee_m})")
        self.jacobian = J
        self.small_step_gain = float(small_step_gain)
        self.knee_m = float(knee_m)

    def gain(self, step_m: float) -> float:
        """``h(r)`` for a step of length ``r`` [m]."""
        return 1.0 + (self.small_step_gain - 1.0) * math.exp(-((step_m / self.knee_m) ** 2))

    def response(self, dr: np.ndarray) -> np.ndarray:
        return (self.jacobian @ dr) * self.gain(float(np.linalg.norm(dr)))


def explore(
    controller: Controller,
    plant: Plant,
    steps: int,
    max_step: float,
    *,
    min_step: float | None = None,
    seed: int = 0,
) -> None:
    """Feed ``steps`` random pairs to ``controller.learn`` (the paper's random-controller phase).

    Each ``δr`` has a uniformly random direction and a length log-uniform in
    ``[min_step, max_step]`` (default ``min_step = max_step / 100``), so that small steps —
    where the local gain of a nonlinear plant differs most — are as well represented as
    large ones.
    """
    lo = max_step / 100.0 if min_step is None else min_step
    if not 0.0 < lo <= max_step:
        raise ValueError(f"min_step: must be in (0, max_step] (got {lo})")
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        direction = rng.normal(size=plant.action_dim)
        direction /= np.linalg.norm(direction)
        dr = direction * math.exp(rng.uniform(math.log(lo), math.log(max_step)))
        controller.learn(plant.step(dr), dr)


@dataclass(frozen=True)
class ClosedLoopResult:
    """Trajectory of a closed-loop run: ``errors[t] = ‖s_t − s*‖`` (t = 0 … steps)."""

    errors: np.ndarray
    features: np.ndarray
    actions: list[Action]

    @property
    def final_error(self) -> float:
        return float(self.errors[-1])

    def sources(self) -> set[ActionSource]:
        return {a.source for a in self.actions}


def run_closed_loop(
    controller: Controller,
    plant: Plant,
    s0: np.ndarray,
    goal: np.ndarray,
    steps: int,
    *,
    learn: bool = True,
) -> ClosedLoopResult:
    """Servo ``steps`` ticks: act, apply to the plant, learn from the measured pair."""
    s = np.array(s0, dtype=float)
    goal = np.asarray(goal, dtype=float)
    controller.reset(goal)
    features = [s.copy()]
    actions: list[Action] = []
    for _ in range(steps):
        a = controller.act(s)
        ds = plant.step(a.dr)
        s = s + ds
        if learn:
            controller.learn(ds, a.dr)
        features.append(s.copy())
        actions.append(a)
    F = np.array(features)
    return ClosedLoopResult(np.linalg.norm(F - goal, axis=1), F, actions)


def clustered_stream(
    n: int,
    input_dim: int,
    output_dim: int,
    *,
    clusters: int = 3,
    intrinsic_dim: int = 3,
    spread: float = 0.05,
    separation: float = 1.5,
    noise_std: float = 1e-4,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """A stream of ``n`` GP training pairs ``(δs, δr)`` whose inputs crowd into clusters.

    Feature velocities of a manipulation task do this: they revisit a few motions, and even
    high-dimensional features (a 135-bin histogram) vary along a few directions. Each input is
    a cluster centre (``‖c‖ ≈ separation``) plus an offset of typical length ``spread`` in a
    random ``intrinsic_dim``-dimensional subspace; the target is the smooth map
    ``tanh(δs·A)`` plus Gaussian noise. With the paper's ``σ_RBF = 0.6, σ_n = 0.001`` the Gram
    matrix of a few hundred such points has a condition number of order 1e7 to 1e8.
    """
    rng = np.random.default_rng(seed)
    k = min(intrinsic_dim, input_dim)
    centres = rng.normal(size=(clusters, input_dim)) * (separation / math.sqrt(input_dim))
    basis, _ = np.linalg.qr(rng.normal(size=(input_dim, k)))
    offsets = rng.normal(size=(n, k)) * (spread / math.sqrt(k))
    X = centres[rng.integers(clusters, size=n)] + offsets @ basis.T
    A = rng.normal(size=(input_dim, output_dim)) * (1.5 / math.sqrt(input_dim))
    Y = np.tanh(X @ A) + rng.normal(0.0, noise_std, (n, output_dim))
    return X, Y
