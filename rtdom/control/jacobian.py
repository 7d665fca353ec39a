"""Adaptive Jacobian servo (Navarro-Alarcon et al., the paper's comparison), and its model.

A model-free estimate ``Ĵ`` (``d × p``) of the deformation Jacobian, ``δs ≈ Ĵ·δr``, is
updated online from each measured pair by the normalised (Broyden-type) rule

    Ĵ ← Ĵ + γ · (δs − Ĵ·δr) · δrᵀ / (ε + ‖δr‖²),

a gradient step on ``½‖δs − Ĵ·δr‖²`` scaled by the step length so that ``γ`` in (0, 2) is
stable whatever the units (``γ = 1`` makes the latest pair fit exactly along ``δr``). Pairs with
``‖δr‖`` below ``min_step_m`` carry no information about ``Ĵ`` (only sensor noise) and are
skipped. The law drives the feature error through the damped pseudo-inverse,

    δr = W · η·(s* − s),   W = (ĴᵀĴ + λ² I)⁻¹ Ĵᵀ,

then saturates ``‖δr‖`` (in :class:`~rtdom.control.base.Controller`). ``Ĵ`` starts at
``init_gain · E`` (``E`` the ``d × p`` matrix with ones on its diagonal) or a given matrix.

The damping is ``λ² = damping² + (relative_damping · ‖Ĵ‖_F)²``: ``damping`` is absolute
[feature units per m] (the controller's historical default, 1e-3), ``relative_damping`` is
dimensionless, so it means the same thing whatever the features' units (FO-GPR's Jacobian
mean uses it on standardised features, :mod:`rtdom.control.fogpr`). The Frobenius norm is
used rather than the largest singular value because it is exact, cheap and allocation-free
(one dot product), and it is within a factor ``√min(d, p)`` of ``σ_max``.

The estimate and its inverse live in :class:`BroydenJacobian`, which FO-GPR's ``"jacobian"``
mean function shares (one formula, one place). ``W`` is recomputed when ``Ĵ`` changes (in
``learn``, the slack after the tick's write), so ``act`` is one ``p × d`` product.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import blas, lapack

from rtdom.control.base import ActionSource, Controller, check_positive
from rtdom.control.linear import selection_matrix

__all__ = ["AdaptiveJacobianController", "BroydenJacobian"]


class BroydenJacobian:
    """The Broyden estimate ``Ĵ`` of ``δs ≈ Ĵ·δr`` and its damped inverse ``W``.

    Pure computation on preallocated arrays: :meth:`update` and :meth:`solve` allocate nothing
    beyond LAPACK's small return tuple. One thread (the controller's).

    Args:
        feature_dim, action_dim: ``d`` and ``p``.
        gain: ``γ`` in (0, 2).
        epsilon: ``ε`` of the normalisation [δr units²].
        min_step_m: pairs with ``‖δr‖`` below this do not update ``Ĵ`` [m].
        init_gain: the initial ``Ĵ = init_gain·E`` [feature units per m].
        initial_jacobian: explicit initial ``Ĵ`` (``d × p``), instead of ``init_gain·E``.
        damping: absolute ``λ`` part [feature units per m].
        relative_damping: dimensionless ``λ`` part, times ``‖Ĵ‖_F``.
    """

    def __init__(
        self,
        feature_dim: int,
        action_dim: int,
        *,
        gain: float = 0.5,
        epsilon: float = 1e-9,
        min_step_m: float = 1e-6,
        init_gain: float = 1.0,
        initial_jacobian: np.ndarray | None = None,
        damping: float = 1e-3,
        relative_damping: float = 0.0,
    ) -> None:
        if not 0.0 < gain < 2.0:
            raise ValueError(f"gain: must be in (0, 2) (got {gain})")
        if not (damping >= 0.0 and math.isfinite(damping)):
            raise ValueError(f"damping: must be >= 0 (got {damping})")
        if not (relative_damping >= 0.0 and math.isfinite(relative_damping)):
            raise ValueError(f"relative_damping: must be >= 0 (got {relative_damping})")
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
        self.feature_dim = int(feature_dim)
        self.action_dim = int(action_dim)
        self.gain = float(gain)
        self.epsilon = float(epsilon)
        self.min_step_m = float(min_step_m)
        self.damping = float(damping)
        self.relative_damping = float(relative_damping)
        self.initial = J0
        self._J = J0.copy()
        self._pred = np.zeros(feature_dim)
        self._normal = np.zeros((action_dim, action_dim))
        self._rhs = np.zeros((action_dim, feature_dim), order="F")
        # Views made once (each view is a Python object; the hot path creates none): Ĵᵀ is
        # Fortran-ordered for BLAS; N is symmetric, so its transpose (a Fortran view) is N
        # itself and LAPACK can work in place; the diagonal of N as a strided view.
        self._JT = self._J.T
        self._normal_f = self._normal.T
        self._normal_diag = self._normal.reshape(-1)[:: action_dim + 1]
        self._flat = self._J.reshape(-1)

    @property
    def J(self) -> np.ndarray:
        """``Ĵ`` (d × p) in the caller's feature units: the live array (no copy), so it can
        only be written in place (views of it are held for BLAS)."""
        return self._J

    @property
    def JT(self) -> np.ndarray:
        """``Ĵᵀ`` (p × d) as a live view (no copy, no new view object per call)."""
        return self._JT

    def reset(self) -> None:
        """Back to the initial ``Ĵ``."""
        self._J[...] = self.initial

    def update(self, ds: np.ndarray, dr: np.ndarray) -> bool:
        """One Broyden step on the validated pair; False (``Ĵ`` unchanged) for a short ``dr``."""
        step2 = float(np.dot(dr, dr))
        if step2 < self.min_step_m**2 or step2 == 0.0:
            return False
        pred = self._pred
        np.dot(self._J, dr, out=pred)
        np.subtract(ds, pred, out=pred)
        # Ĵ += (γ/(ε + ‖δr‖²))·(δs − Ĵδr)·δrᵀ, as Ĵᵀ += … δr·(…)ᵀ on the Fortran view.
        blas.dger(self.gain / (self.epsilon + step2), dr, pred, a=self._JT, overwrite_a=1)
        return True

    def scale_rows(self, ratio: np.ndarray) -> None:
        """``Ĵ ← diag(ratio)·Ĵ``: the features re-expressed in units ``1/ratio`` times the old
        ones (``δs_new = ratio·δs_old``). The initial ``Ĵ`` keeps the constructor's units
        (:meth:`reset` returns to it; a caller that rescaled resets its scale too)."""
        self._J *= ratio[:, None]

    def damping_squared(self) -> float:
        """``λ² = damping² + (relative_damping·‖Ĵ‖_F)²`` [(feature units per m)²]."""
        return self.damping**2 + self.relative_damping**2 * float(np.dot(self._flat, self._flat))

    def solve(self, out: np.ndarray) -> bool:
        """``out = (ĴᵀĴ + λ²I)⁻¹Ĵᵀ`` (``p × d``, C order). False when the normal matrix is
        singular (``Ĵ`` rank-deficient and no damping): ``out`` is then zero, the law holds."""
        np.dot(self._JT, self._J, out=self._normal)
        self._normal_diag += self.damping_squared()
        B = self._rhs
        B[...] = self._JT
        _, _, info = lapack.dposv(self._normal_f, B, lower=0, overwrite_a=1, overwrite_b=1)
        if info != 0:
            out.fill(0.0)
            return False
        out[...] = B
        return True


class AdaptiveJacobianController(Controller):
    """Adaptive-Jacobian servo; ``act`` O(d·p), ``learn`` O(d·p² + p³), both at the control rate.

    Args:
        feature_dim, action_dim: ``d`` and ``p``.
        eta: feedback gain ``η`` (> 0).
        max_step_m: saturation of ``‖δr‖`` [m].
        gain: ``γ``, the normalised update gain in (0, 2).
        damping: absolute ``λ`` of the damped pseudo-inverse [feature units per m].
        relative_damping: dimensionless ``λ`` part, times ``‖Ĵ‖_F`` (module docstring).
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
        relative_damping: float = 0.0,
        epsilon: float = 1e-9,
        min_step_m: float = 1e-6,
        init_gain: float = 1.0,
        initial_jacobian: np.ndarray | None = None,
    ) -> None:
        super().__init__(feature_dim, action_dim, max_step_m=max_step_m)
        check_positive("eta", eta)
        self.model = BroydenJacobian(
            feature_dim,
            action_dim,
            gain=gain,
            epsilon=epsilon,
            min_step_m=min_step_m,
            init_gain=init_gain,
            initial_jacobian=initial_jacobian,
            damping=damping,
            relative_damping=relative_damping,
        )
        self.eta = float(eta)
        self.gain = self.model.gain
        self.damping = self.model.damping
        self.epsilon = self.model.epsilon
        self.min_step_m = self.model.min_step_m
        self._W = np.zeros((action_dim, feature_dim))
        self._err = np.zeros(feature_dim)
        self._solvable = self.model.solve(self._W)

    @property
    def jacobian(self) -> np.ndarray:
        """The current estimate ``Ĵ`` (a copy), shape ``(feature_dim, action_dim)``."""
        return self.model.J.copy()

    @property
    def inverse(self) -> np.ndarray:
        """The law's ``W = (ĴᵀĴ + λ²I)⁻¹Ĵᵀ`` (a copy), shape ``(action_dim, feature_dim)``."""
        return self._W.copy()

    def clear(self) -> None:
        """Back to the initial Jacobian."""
        self.model.reset()
        self._solvable = self.model.solve(self._W)

    def _act(self, s: np.ndarray, goal: np.ndarray, out: np.ndarray) -> tuple[float, ActionSource]:
        if not self._solvable:
            # Ĵ rank-deficient and no damping: no direction is trustworthy, so hold.
            out.fill(0.0)
            return 0.0, ActionSource.HOLD
        e = self._err
        np.subtract(goal, s, out=e)
        e *= self.eta
        np.dot(self._W, e, out=out)
        return 0.0, ActionSource.MEAN

    def _learn(self, ds: np.ndarray, dr: np.ndarray) -> None:
        if self.model.update(ds, dr):
            self._solvable = self.model.solve(self._W)
