"""Adaptive Jacobian servo (Navarro-Alarcon et al., the paper's comparison).

A model-free estimate ``Ĵ`` (``d × p``) of the deformation Jacobian, ``δs ≈ Ĵ·δr``, is
updated online from each measured pair by the normalised (Broyden-type) rule

    Ĵ ← Ĵ + γ · (δs − Ĵ·δr) · δrᵀ / (ε + ‖δr‖²),

a gradient step on ``½‖δs − Ĵ·δr‖²`` scaled by the step length so that ``γ`` in (0, 2) is
stable whatever the units (``γ = 1`` makes the latest pair fit exactly along ``δr``). Pairs with
``‖δr‖`` below ``min_step_m`` carry no information about ``Ĵ`` (only sensor noise) and are
skipped. The law drives the feature error through the damped pseudo-inverse,

    δr = (ĴᵀĴ + λ² I)⁻¹ Ĵᵀ · η·(s* − s),

then saturates ``‖δr‖`` (in :class:`~rtdom.control.base.Controller`). ``Ĵ`` starts at
``init_gain · E`` (``E`` the ``d × p`` matrix with ones on its diagonal) or a given matrix.
"""

from __future__ import annotations

import math

import numpy as np

from rtdom.control.base import ActionSource, Controller, check_positive
from rtdom.control.linear import selection_matrix

__all__ = ["AdaptiveJacobianController"]


class AdaptiveJacobianController(Controller):
    """Adaptive-Jacobian servo; ``act`` and ``learn`` run at the control rate, O(d·p²).

    Args:
        feature_dim, action_dim: ``d`` and ``p``.
        eta: feedback gain ``η`` (> 0).
        max_step_m: saturation of ``‖δr‖`` [m].
        gain: ``γ``, the normalised update gain in (0, 2).
        damping: ``λ`` of the damped pseudo-inverse [feature units per m].
        epsilon: ``ε`` regulariser of the normalisation [m²].
        min_step_m: smallest ``‖δr‖`` that updates ``Ĵ`` [m].
        init_gain: scalar of the initial ``Ĵ = init_gain·E`` [feature units per m].
        initial_jacobian: explicit initial ``Ĵ`` of shape ``(feature_dim, action_dim)``.
    """

    name = "jacobian"

    def __init__(
        self,
        feature_dim: int,
        action_dim: int,
        *,
        eta: float,
        max_step_m: float,
        gain: float = 0.5,
        damping: float = 1e-3,
        epsilon: float = 1e-9,
        min_step_m: float = 1e-6,
        init_gain: float = 1.0,
        initial_jacobian: np.ndarray | None = None,
    ) -> None:
        super().__init__(feature_dim, action_dim, max_step_m=max_step_m)
        check_positive("eta", eta)
        if not 0.0 < gain < 2.0:
            raise ValueError(f"gain: must be in (0, 2) (got {gain})")
        if not (damping >= 0.0 and math.isfinite(damping)):
            raise ValueError(f"damping: must be >= 0 (got {damping})")
        if not (epsilon > 0.0 and math.isfinite(epsilon)):
            raise ValueError(f"epsilon: must be > 0 (got {epsilon})")
        if not (min_step_m >= 0.0 and math.isfinite(min_step_m)):
            raise ValueError(f"min_step_m: must be >= 0 (got {min_step_m})")
        if initial_jacobian is None:
            if not math.isfinite(init_gain):
                raise ValueError(f"init_gain: must be finite (got {init_gain})")
            J0 = init_gain * selection_matrix(feature_dim, action_dim)
        else:
            J0 = np.array(initial_jacobian, dtype=np.float64)
            if J0.shape != (feature_dim, action_dim):
                raise ValueError(
                    f"initial_jacobian: expected shape ({feature_dim}, {action_dim}), "
                    f"got {J0.shape}"
                )
            if not np.all(np.isfinite(J0)):
                raise ValueError("initial_jacobian: must be finite")
        self.eta = float(eta)
        self.gain = float(gain)
        self.damping = float(damping)
        self.epsilon = float(epsilon)
        self.min_step_m = float(min_step_m)
        self._J0 = J0
        self._J = J0.copy()
        self._err = np.zeros(feature_dim)
        self._pred = np.zeros(feature_dim)
        self._normal = np.zeros((action_dim, action_dim))
        self._rhs = np.zeros(action_dim)
        self._damp_eye = (self.damping**2) * np.eye(action_dim)

    @property
    def jacobian(self) -> np.ndarray:
        """The current estimate ``Ĵ`` (a copy), shape ``(feature_dim, action_dim)``."""
        return self._J.copy()

    def clear(self) -> None:
        """Back to the initial Jacobian."""
        self._J[...] = self._J0

    def _act(self, s: np.ndarray, goal: np.ndarray, out: np.ndarray) -> tuple[float, ActionSource]:
        J = self._J
        e = self._err
        np.subtract(goal, s, out=e)
        e *= self.eta
        np.dot(J.T, J, out=self._normal)
        self._normal += self._damp_eye
        np.dot(J.T, e, out=self._rhs)
        try:
            out[:] = np.linalg.solve(self._normal, self._rhs)
        except np.linalg.LinAlgError:
            # Ĵ rank-deficient and no damping: no direction is trustworthy, so hold.
            out.fill(0.0)
            return 0.0, ActionSource.HOLD
        return 0.0, ActionSource.MEAN

    def _learn(self, ds: np.ndarray, dr: np.ndarray) -> None:
        step2 = float(np.dot(dr, dr))
        if step2 < self.min_step_m**2 or step2 == 0.0:
            return
        pred = self._pred
        np.dot(self._J, dr, out=pred)
        np.subtract(ds, pred, out=pred)
        pred *= self.gain / (self.epsilon + step2)
        self._J += np.outer(pred, dr)
