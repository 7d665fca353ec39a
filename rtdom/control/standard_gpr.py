"""BASELINE: the "standard GPR" the paper compares FO-GPR against. Not for the daemon.

It keeps every pair it is given and refits the exact GP (Cholesky of the full Gram matrix)
on every update, so an update costs O(N³) and memory grows without bound — the behaviour the
paper's Figure "time cost of FO-GPR and standard GPR" shows. Same kernel, noise and mean
conventions as :class:`rtdom.control.fogpr.FOGPR` (RBF length scale ``σ_RBF``, noise standard
deviation ``σ_n``, Gram ``K + σ_n² I``, optional linear mean learned by normalised LMS or the
adaptive Jacobian's damped inverse of a Broyden ``Ĵ``, in raw input units), so the two agree
exactly until FO-GPR's set fills. Used by ``tools/bench_gpr.py`` and as a reference
in tests.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import cho_factor, solve_triangular
from scipy.spatial.distance import cdist

from rtdom.control.base import check_vector
from rtdom.control.fogpr import (
    DEFAULT_MEAN_DAMPING,
    JACOBIAN_MIN_STEP_M,
    LMS_EPSILON,
    PAPER_SIGMA_N,
    PAPER_SIGMA_RBF,
    MeanName,
)
from rtdom.control.jacobian import BroydenJacobian

__all__ = ["StandardGPR"]


class StandardGPR:
    """BASELINE exact GP that grows without bound and refits on every update.

    Args mirror :class:`~rtdom.control.fogpr.FOGPR` without the size limit. ``update`` and
    ``predict`` allocate freely; this class measures the cost FO-GPR avoids.
    """

    def __init__(
        self,
        input_dim: int,
        output_dim: int,
        *,
        sigma_rbf: float = PAPER_SIGMA_RBF,
        sigma_n: float = PAPER_SIGMA_N,
        mean: MeanName = "zero",
        mean_rate: float = 0.5,
        mean_damping: float = DEFAULT_MEAN_DAMPING,
        initial_capacity: int = 256,
    ) -> None:
        if input_dim < 1 or output_dim < 1:
            raise ValueError(f"input_dim, output_dim: must be >= 1 (got {input_dim}, {output_dim})")
        if not sigma_rbf > 0.0:
            raise ValueError(f"sigma_rbf: must be > 0 (got {sigma_rbf})")
        if not sigma_n > 0.0:
            raise ValueError(f"sigma_n: must be > 0 (got {sigma_n})")
        if mean not in ("zero", "linear", "jacobian"):
            raise ValueError(f"mean: must be 'zero', 'linear' or 'jacobian' (got {mean!r})")
        self.input_dim = int(input_dim)
        self.output_dim = int(output_dim)
        self.sigma_rbf = float(sigma_rbf)
        self.sigma_n = float(sigma_n)
        self.noise_variance = self.sigma_n**2
        self.mean: MeanName = mean
        self.mean_rate = float(mean_rate)
        self.mean_damping = float(mean_damping)
        self._neg_gamma = -1.0 / (2.0 * self.sigma_rbf**2)
        self._capacity = max(int(initial_capacity), 1)
        self.reset()

    @property
    def size(self) -> int:
        return self._n

    @property
    def weights(self) -> np.ndarray:
        return self._W.copy()

    def reset(self) -> None:
        self._S = np.zeros((self._capacity, self.input_dim))
        self._Y = np.zeros((self._capacity, self.output_dim))
        self._W = np.zeros((self.output_dim, self.input_dim))
        self._jac: BroydenJacobian | None = None
        if self.mean == "jacobian":
            self._jac = BroydenJacobian(
                self.input_dim,
                self.output_dim,
                gain=self.mean_rate,
                epsilon=LMS_EPSILON,
                min_step_m=JACOBIAN_MIN_STEP_M,
                damping=0.0,
                relative_damping=self.mean_damping,
            )
            self._jac.solve(self._W)
        self._n = 0
        self._L: np.ndarray | None = None

    def retained(self) -> tuple[np.ndarray, np.ndarray]:
        return self._S[: self._n].copy(), self._Y[: self._n].copy()

    def update(self, ds: np.ndarray, dr: np.ndarray) -> None:
        """Append the pair and refit the full GP (O(N³))."""
        x = check_vector("ds", ds, self.input_dim)
        y = check_vector("dr", dr, self.output_dim)
        if self.mean == "linear":
            r = y - self._W @ x
            self._W += (self.mean_rate / (LMS_EPSILON + float(x @ x))) * np.outer(r, x)
        elif self._jac is not None and self._jac.update(x, y):
            self._jac.solve(self._W)
        self._append(x[None, :], y[None, :])
        self._refit()

    def extend(self, S: np.ndarray, Y: np.ndarray) -> None:
        """Append many pairs (rows of ``S``, ``Y``) and refit once; the mean's W is unchanged.

        For loading a data set (or a benchmark's starting size) without N refits.
        """
        S = np.asarray(S, dtype=float)
        Y = np.asarray(Y, dtype=float)
        if S.ndim != 2 or S.shape[1] != self.input_dim:
            raise ValueError(f"S: expected shape (n, {self.input_dim}), got {S.shape}")
        if Y.shape != (len(S), self.output_dim):
            raise ValueError(f"Y: expected shape ({len(S)}, {self.output_dim}), got {Y.shape}")
        if not (np.all(np.isfinite(S)) and np.all(np.isfinite(Y))):
            raise ValueError("S, Y: must be finite")
        self._append(S, Y)
        self._refit()

    def _append(self, S: np.ndarray, Y: np.ndarray) -> None:
        need = self._n + len(S)
        if need > len(self._S):
            cap = max(need, 2 * len(self._S))
            self._S = np.concatenate([self._S, np.zeros((cap - len(self._S), self.input_dim))])
            self._Y = np.concatenate([self._Y, np.zeros((cap - len(self._Y), self.output_dim))])
        self._S[self._n : need] = S
        self._Y[self._n : need] = Y
        self._n = need

    def _refit(self) -> None:
        S = self._S[: self._n]
        K = np.exp(self._neg_gamma * cdist(S, S, "sqeuclidean"))
        K[np.diag_indices_from(K)] += self.noise_variance
        self._L = cho_factor(K, lower=True, overwrite_a=True, check_finite=False)[0]

    def predict(self, ds: np.ndarray) -> tuple[np.ndarray, float]:
        """Predictive mean ``(output_dim,)`` and latent variance at ``ds`` (as FO-GPR)."""
        x = check_vector("ds", ds, self.input_dim)
        if self._L is None:
            mean0 = self._W @ x if self.mean != "zero" else np.zeros(self.output_dim)
            return mean0, 1.0
        S, Y = self._S[: self._n], self._Y[: self._n]
        k = np.exp(self._neg_gamma * cdist(x[None, :], S, "sqeuclidean")[0])
        v = solve_triangular(self._L, k, lower=True, check_finite=False)
        var = max(1.0 - float(v @ v), 0.0)
        u = solve_triangular(self._L, v, lower=True, trans="T", check_finite=False)
        mean = u @ Y
        if self.mean != "zero":
            mean += self._W @ (x - S.T @ u)
        return mean, var
