"""Linear visual servo, the paper's baseline: ``δr = η · G · (s − s*)``.

The paper writes the law as ``δr = η·(s − s*)``, which presumes that the feature error and
the end-effector displacement live in the same space. With ``d`` features and ``p`` action
coordinates the map needs a matrix: ``G`` (``p × d``) is a fixed estimate of the inverse
interaction (``G ≈ −J⁺`` for a plant ``δs ≈ J·δr``), and the sign convention is the paper's:
the law is written on ``s − s*``, so ``G`` carries the minus sign. The default
``G = gain · E`` with ``E`` the ``p × d`` matrix with ones on its main diagonal and ``gain =
−1`` fits features that move one-for-one with the end effector (centroid-like features), for
which the law becomes ``δr = η·(s* − s)`` on the matched coordinates. Nothing is learned.
"""

from __future__ import annotations

import math

import numpy as np

from rtdom.control.base import ActionSource, Controller, check_positive

__all__ = ["LinearServoController", "selection_matrix"]


def selection_matrix(rows: int, cols: int) -> np.ndarray:
    """The ``rows × cols`` matrix with ones on the main diagonal (identity when square)."""
    return np.eye(rows, cols)


class LinearServoController(Controller):
    """Fixed-gain linear servo ``δr = η·G·(s − s*)`` [m]; runs at the control rate.

    Args:
        feature_dim, action_dim: ``d`` and ``p``.
        eta: feedback gain ``η`` (> 0).
        max_step_m: saturation of ``‖δr‖`` [m].
        gain: scalar of the default ``G = gain·E`` (ignored when ``gain_matrix`` is given)
            [m per feature unit].
        gain_matrix: explicit ``G`` of shape ``(action_dim, feature_dim)``.
    """

    name = "linear"

    def __init__(
        self,
        feature_dim: int,
        action_dim: int,
        *,
        eta: float,
        max_step_m: float,
        gain: float = -1.0,
        gain_matrix: np.ndarray | None = None,
    ) -> None:
        super().__init__(feature_dim, action_dim, max_step_m=max_step_m)
        check_positive("eta", eta)
        if gain_matrix is None:
            if not math.isfinite(gain):
                raise ValueError(f"gain: must be finite (got {gain})")
            G = gain * selection_matrix(action_dim, feature_dim)
        else:
            G = np.array(gain_matrix, dtype=np.float64)
            if G.shape != (action_dim, feature_dim):
                raise ValueError(
                    f"gain_matrix: expected shape ({action_dim}, {feature_dim}), got {G.shape}"
                )
            if not np.all(np.isfinite(G)):
                raise ValueError("gain_matrix: must be finite")
        self.eta = float(eta)
        self.gain_matrix = G
        self._err = np.zeros(feature_dim)

    def _act(self, s: np.ndarray, goal: np.ndarray, out: np.ndarray) -> tuple[float, ActionSource]:
        e = self._err
        np.subtract(s, goal, out=e)
        np.dot(self.gain_matrix, e, out=out)
        out *= self.eta
        return 0.0, ActionSource.MEAN

    def clear(self) -> None:
        """Nothing is learned: the gain is fixed."""

    def _learn(self, ds: np.ndarray, dr: np.ndarray) -> None:
        """Nothing to learn: the gain is fixed."""
