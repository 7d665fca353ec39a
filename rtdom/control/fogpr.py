"""FO-GPR: the paper's fast online Gaussian process regression, and its controller.

The regressor learns the interaction function ``H: δs ↦ δr`` from streaming pairs
``(δs, δr)`` (feature change, end-effector displacement) with an RBF kernel
``k(a, b) = exp(−‖a − b‖² / (2 σ_RBF²))`` (unit amplitude) and the Gram matrix
``A = K + σ_n² I``. ``σ_RBF`` is a length scale in feature units (a standard deviation of the
kernel, not a variance); ``σ_n`` is the observation-noise *standard deviation* in the units of
``δr`` (the Gram diagonal adds the variance ``σ_n²``). Paper defaults: ``M = 300``,
``σ_RBF = 0.6``, ``σ_n = 0.001``. All output dimensions share one Gram matrix.

Algorithm FO-GPR of the paper, per :meth:`FOGPR.update`:

- while the set holds fewer than ``M`` points, the new pair is appended and the factorisation
  of ``A`` grows by one row/column (the paper's block inversion);
- once full, the point ``i* = argmax_i Σ_j A[i, j]`` (the one most similar to the others) is
  forgotten and the new pair takes its place (the paper's rank-2 replacement).

How the Gram matrix is represented (``method``), and why:

- ``"cholesky"`` (default): an upper Cholesky factor ``R`` with ``A = RᵀR``. Growth appends a
  column by one triangular solve; forgetting deletes column ``i*`` by Givens rotations
  (``scipy.linalg.qr_delete``, compiled, O(M²)) and the new point is appended at the end.
  Prediction is two triangular solves. Every step is backward stable, so the model stays
  equal to an exact GP on the retained set even at condition numbers near 1e8.
- ``"inverse"``: the paper's explicit ``A⁻¹``, grown by the block-inverse formula and
  replaced by ``A⁻¹ ← A⁻¹ − A⁻¹U(I + VᵀA⁻¹U)⁻¹VᵀA⁻¹``, with a drift check after every update
  (the residual ``‖A⁻¹a − e‖∞`` of the changed column and of one rotating column) and a refresh
  from a Cholesky factorisation when the residual exceeds ``inverse_drift_tol``.
  Kept as the paper's reference path and for the benchmark comparison.

Why the factor and not the paper's explicit inverse (``tools/bench_gpr.py``, M = 300, d = 6,
clustered stream, cond(A) ≈ 1e8): with the explicit inverse the drift check fired on every
one of the timed updates (unchecked, the column residual ‖A⁻¹a − e‖∞ is 1e-9 after the
block-inverse growth, 45 after the first rank-2 replacement and 1e8 sixteen updates later),
so each update paid a full refresh (1.6 ms p50), and even a freshly refreshed explicit inverse
gives variances 8% off, because ``1 − kᵀA⁻¹k`` cancels at the 1e-8 level with A⁻¹ entries of
order 1e6. The Cholesky factor costs 31 µs p50 / 87 µs p99 per update, its rows match the
kernel to 2e-15 after thousands of updates, and its predictions match an exact GP to 2e-12
(mean) and 7e-9 (variance, relative). On top of it a cheap drift check (one row of ``RᵀR``
against the kernel every ``check_every`` updates, O(M²)) triggers a refresh from scratch if
that ever changes, and a periodic refresh (``refresh_every``) bounds any slow accumulation.

Mean function: ``"zero"``, or ``"linear"`` ``m(δs) = W·δs`` with ``W`` (``output_dim ×
input_dim``) learned online by a normalised gradient step on ``½‖δr − W·δs‖²`` (the paper's
choice); the GP then models the residual ``δr − W·δs`` with the current ``W``.

``"jacobian"`` (issue 12, round 2): ``W`` is the adaptive Jacobian's law,
``W = (ĴᵀĴ + λ²I)⁻¹Ĵᵀ``, with ``Ĵ`` (``δs ≈ Ĵ·δr``) learned from the same pairs by the same
Broyden rule (:class:`rtdom.control.jacobian.BroydenJacobian`, step ``mean_rate``) and
recomputed after each update (a ``p × p`` Cholesky solve, in the learning slack). Why: the
paper notes that the adaptive Jacobian "can be considered as a special version of our method
using the linear mean function", and far from its data a GP *is* its mean; learning ``W``
directly on the inverse map ``δr ≈ W·δs`` by LMS is badly conditioned (a feature that barely
moves gets a huge column) and undamped, while the forward map ``δs ≈ Ĵ·δr`` is well posed
(each pair's ``δr`` is a few mm) and its damped inverse is bounded. With this mean, where the
GP has no data FO-GPR *is* the Jacobian servo, and where it has data it corrects the
Jacobian's error by the GP on the residual ``δr − W·δs``. The damping is relative,
``λ = mean_damping·‖Ĵ‖_F`` with ``Ĵ`` in the GP's (scaled) input units, so it does not
depend on the features' units or on the input scale; ``Ĵ`` itself is kept in the scaled
units (``diag(1/c)·Ĵ_raw``, re-expressed on every :meth:`FOGPR.set_input_scale`), which is
exactly the raw Broyden estimate because the update is linear in ``δs``.

``residual = False`` keeps no points: the regressor is its mean function alone (the "GP
off" arm of the study; with ``mean = "jacobian"`` the adaptive Jacobian servo exactly).

Residual on the forward map (the controller's ``residual_map = "forward"``, issue 12, round
4; an option, not the default): the inverse GP above regresses ``δr`` on ``δs``, and when
``δs`` carries motion the tick's ``δr`` does not explain (the sheet answers a command over
about three ticks) that fit is attenuated toward no motion (regression dilution). The
forward variant keeps the Jacobian mean's Broyden ``Ĵ`` and fits a second FO-GPR on
``δr ↦ δs`` with ``Ĵ`` (raw units) as its fixed linear mean (``mean = "linear"``,
``learn_mean = False``, :meth:`FOGPR.set_weights` after every pair), so it models
``g(δr) = δs − Ĵ·δr`` with the unexplained motion in its output, where least squares
averages it out. The command is one Newton step on ``Ĵ·δr + g(δr) = q`` from the
Jacobian's ``δr₀ = W·q``: ``δr = δr₀ + W·(q − f(δr₀))`` (``∂g`` not formed). Measured on
the tuning seeds it was not better (README, "What made FO-GPR win where it lost").

Kernel amplitude (``signal_std`` σ_f, issue 12): the kernel is ``σ_f²·k`` and the noise
``σ_n²``, both in δr units², so the regularisation of the fit is the ratio ``(σ_n/σ_f)²``.
The class default σ_f = 1 is the paper's unit amplitude; the daemon's config sets σ_f to the
loop's max step (5 mm), the scale of H's output, so σ_n = 1 mm really is a millimetre of
noise on a pair rather than 1e-3 of a one-metre prior (nugget 1e-6, which made the GP
interpolate every noisy pair). The returned variance is relative to σ_f², in [0, 1].

Input scale (:meth:`FOGPR.set_input_scale`): the kernel and the linear mean see ``δs / c``
with a per-feature scale ``c``; the controller sets ``c`` online from the pairs'
statistics (``input_scaling``), so σ_RBF is in units of each feature's own per-tick change.

Threads and rates: one thread. :meth:`FOGPR.predict` runs inside the controller's ``act`` at
the control rate (30 Hz); :meth:`FOGPR.update` runs after the tick's write. Both are
allocation-free apart from numpy's small fixed iteration buffers: every array they touch is
preallocated at construction.

Length: over 500 lines because the regressor and its controller are one algorithm of the
paper: the controller's options (input scaling, query clip, freeze, progress guard, zero
anchor) work on the regressor's internal state (scaled units, the mean's ``W``, the Jacobian
mean's ``Ĵ``), and the regressor carries two exact Gram representations with their drift
checks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.linalg import blas, lapack, qr_delete
from scipy.spatial.distance import cdist

from rtdom.control.base import (
    ActionSource,
    Controller,
    ControllerInputError,
    check_positive,
    check_vector,
)
from rtdom.control.jacobian import BroydenJacobian

__all__ = [
    "DEFAULT_CHECK_EVERY",
    "DEFAULT_DRIFT_TOL",
    "DEFAULT_INVERSE_DRIFT_TOL",
    "DEFAULT_MEAN_DAMPING",
    "DEFAULT_REFRESH_EVERY",
    "DEFAULT_RESCALE_RATIO",
    "FOGPR",
    "FOGPRController",
    "GPStats",
    "JACOBIAN_MIN_STEP_M",
    "LMS_EPSILON",
    "MIN_SIGMA_N",
    "MeanName",
    "MethodName",
    "ForgettingName",
    "PAPER_MAX_SIZE",
    "PAPER_SIGMA_N",
    "PAPER_SIGMA_RBF",
    "ProgressName",
    "ResidualMapName",
    "SCALE_FLOOR",
    "ScalingName",
    "TargetName",
    "DEFAULT_LAG_TICKS",
    "LAG_RIDGE",
    "rbf_row",
]

MeanName = Literal["zero", "linear", "jacobian"]
MethodName = Literal["cholesky", "inverse"]
ForgettingName = Literal["selective", "fifo"]
ScalingName = Literal["none", "isotropic", "per_feature"]
ProgressName = Literal["limit", "neutral"]
ResidualMapName = Literal["inverse", "forward"]
TargetName = Literal["command", "lag_filtered"]

#: Paper, "Nonlinear DOM controller based on GPR": maximum Gram size M.
PAPER_MAX_SIZE = 300
#: Paper: RBF spread σ_RBF (kernel length scale, a standard deviation) [feature units].
PAPER_SIGMA_RBF = 0.6
#: Paper: observation noise σ_n (a standard deviation; the Gram diagonal adds σ_n²) [δr units].
PAPER_SIGMA_N = 0.001

#: Cholesky path: rebuild the factor from the kernel every this many updates. The measured
#: backward error stays at a few 1e-15 over 20,000 updates, so this is a safety net whose cost
#: (one O(M³) factorisation: 0.6 ms at M = 300, d = 6; 33 ms at M = 1000, d = 135) amortises
#: to well under a microsecond per update.
DEFAULT_REFRESH_EVERY = 5000
#: Cholesky path: compare one row of RᵀR with the kernel every this many updates.
DEFAULT_CHECK_EVERY = 10
#: Cholesky path: refresh when |RᵀR − A| in the checked row exceeds this (A's diagonal is ~1).
#: A fresh factor sits at ~1e-15; 1e-12 is where predictions at cond(A) ≈ 1e8 could start to
#: move at the 1e-6 level.
DEFAULT_DRIFT_TOL = 1e-12
#: Inverse path: refresh when the column residual ‖A⁻¹a − e‖∞ exceeds this.
DEFAULT_INVERSE_DRIFT_TOL = 1e-8

#: scipy's public ``qr_delete`` sits behind a batch-dispatch wrapper that costs ~5-10 µs per
#: call (several times the Givens sweep when the newest point is forgotten, the common case);
#: the compiled function it wraps is the same routine, reached through ``functools.wraps``.
_qr_delete = getattr(qr_delete, "__wrapped__", qr_delete)

#: Smallest σ_n accepted: below it σ_n² no longer dominates the rounding of a Gram matrix of
#: up to a few thousand points (‖A‖·eps ≈ 1e-12), and the factorisation can fail.
MIN_SIGMA_N = 1e-5
#: Normalised-LMS regulariser for the linear mean: W's step divides by (ε + ‖δs‖²). The
#: Jacobian mean's Broyden step uses the same ε on ‖δr‖² [m²] (the Jacobian servo's default).
LMS_EPSILON = 1e-9
#: Jacobian mean: relative damping ``λ = ρ·‖Ĵ‖_F``. The adaptive Jacobian servo's absolute
#: λ = 1e-3 [feature units per m] against its learned ‖Ĵ‖_F ≈ 0.7–1.5 on the study's objects
#: is ρ ≈ 1e-3: the same law, made unit-free.
DEFAULT_MEAN_DAMPING = 1e-3
#: Jacobian mean: pairs with ‖δr‖ below this do not update Ĵ [m] (the Jacobian servo's).
JACOBIAN_MIN_STEP_M = 1e-6
#: Controller: re-standardise the GP's inputs when a feature's running scale has moved by
#: more than this factor since the last rescale (each rescale rebuilds the factor, O(M³)).
DEFAULT_RESCALE_RATIO = 1.25
#: Controller, ``residual_target = "lag_filtered"``: commands in the lag filter (the sheet
#: answers a command over about three ticks: forward R² of one feature 0.39 from the tick's
#: δr, 0.88 from δr of t−2..t; issue 12, round 3). The weights are fitted, so an object that
#: answers within the tick gets weight ≈ 1 on the tick's own command whatever this is.
DEFAULT_LAG_TICKS = 3
#: Controller, lag filter: ridge of the weights' normal equations toward "all on the tick's
#: own command", relative to their mean diagonal (only decides directions the data leave
#: open, as at the first pairs).
LAG_RIDGE = 1e-3
#: Controller: a feature's scale is at least this fraction of the largest one, so a feature
#: that (almost) never moves does not blow up the scaled distances.
SCALE_FLOOR = 1e-6


def rbf_row(
    S: np.ndarray, x: np.ndarray, neg_gamma: float, diff: np.ndarray, out: np.ndarray
) -> None:
    """``out[i] = exp(neg_gamma · ‖S[i] − x‖²)`` for the rows of ``S``, with no allocation.

    ``neg_gamma = −1 / (2 σ_RBF²)``. ``diff`` is scratch of ``S``'s shape. The distance is
    formed from differences rather than ``‖a‖² + ‖b‖² − 2aᵀb``, which cancels catastrophically
    for the close points a clustered stream produces.
    """
    np.subtract(S, x, out=diff)
    np.einsum("ij,ij->i", diff, diff, out=out)  # one pass; faster than multiply + sum here
    np.multiply(out, neg_gamma, out=out)
    np.exp(out, out=out)


@dataclass(frozen=True)
class GPStats:
    """Counters of an :class:`FOGPR` since construction or :meth:`FOGPR.reset`."""

    updates: int
    forgotten: int
    refreshes: int
    drift_checks: int
    last_drift: float
    max_drift: float


class FOGPR:
    """Fast online GP regression with a bounded set and selective forgetting (the paper's FO-GPR).

    Args:
        input_dim: dimension ``d`` of ``δs`` (the GP input).
        output_dim: dimension ``p`` of ``δr`` (the GP outputs, one shared Gram matrix).
        max_size: ``M``, the most points kept.
        sigma_rbf: RBF length scale ``σ_RBF`` (standard deviation) [feature units].
        sigma_n: observation-noise standard deviation ``σ_n`` [δr units].
        signal_std: kernel amplitude ``σ_f`` [δr units]: ``A = σ_f²K + σ_n² I``, held
            internally as ``K + (σ_n/σ_f)² I`` (the predictive mean is the same).
        mean: ``"zero"``, ``"linear"`` (``m(δs) = W·δs``, ``W`` learned online by LMS) or
            ``"jacobian"`` (``W`` the damped inverse of a Broyden ``Ĵ``; module docstring).
        mean_rate: normalised step size in (0, 2) of the mean's update (LMS on ``W``, or
            Broyden's ``γ`` on ``Ĵ``).
        mean_damping: ``"jacobian"``: relative damping ``ρ``, ``λ = ρ·‖Ĵ‖_F`` (dimensionless).
        mean_init_gain: ``"jacobian"``: initial ``Ĵ = mean_init_gain·E`` [feature units per
            δr unit], as the Jacobian servo's ``init_gain``.
        initial_jacobian: ``"jacobian"``: explicit initial ``Ĵ`` (``input_dim × output_dim``)
            [feature units per δr unit], instead of ``mean_init_gain·E``.
        residual: False: keep no points, predict the mean function alone (variance 1).
        method: ``"cholesky"`` (default, exact) or ``"inverse"`` (the paper's explicit
            inverse with drift check and refresh). See the module docstring.
        refresh_every: rebuild the representation from the kernel every this many updates
            (0: never, except when a drift check fires).
        check_every: run the cheap drift check every this many updates (Cholesky path; the
            inverse path checks every update).
        drift_tol: Cholesky drift threshold on ``|RᵀR − A|`` of one row.
        inverse_drift_tol: inverse drift threshold on ``‖A⁻¹a − e‖∞``.
        forgetting: which point a full set forgets: ``"selective"`` (the paper's
            ``argmax_i Σ_j A[i, j]``) or ``"fifo"`` (the oldest; the baseline of the paper's
            selective-forgetting figure). FIFO needs ``method = "cholesky"``, whose rows are
            kept in arrival order.
        learn_mean: False: ``"linear"``'s ``W`` is held as set by :meth:`set_weights`
            instead of learned by LMS.
    """

    def __init__(
        self,
        input_dim: int,
        output_dim: int,
        *,
        max_size: int = PAPER_MAX_SIZE,
        sigma_rbf: float = PAPER_SIGMA_RBF,
        sigma_n: float = PAPER_SIGMA_N,
        signal_std: float = 1.0,
        mean: MeanName = "zero",
        mean_rate: float = 0.5,
        mean_damping: float = DEFAULT_MEAN_DAMPING,
        mean_init_gain: float = 1.0,
        initial_jacobian: np.ndarray | None = None,
        residual: bool = True,
        method: MethodName = "cholesky",
        refresh_every: int = DEFAULT_REFRESH_EVERY,
        check_every: int = DEFAULT_CHECK_EVERY,
        drift_tol: float = DEFAULT_DRIFT_TOL,
        inverse_drift_tol: float = DEFAULT_INVERSE_DRIFT_TOL,
        forgetting: ForgettingName = "selective",
        learn_mean: bool = True,
    ) -> None:
        if forgetting not in ("selective", "fifo"):
            raise ValueError(f"forgetting: must be 'selective' or 'fifo' (got {forgetting!r})")
        if forgetting == "fifo" and method != "cholesky":
            raise ValueError("forgetting: 'fifo' needs method = 'cholesky' (rows in arrival order)")
        if input_dim < 1:
            raise ValueError(f"input_dim: must be >= 1 (got {input_dim})")
        if output_dim < 1:
            raise ValueError(f"output_dim: must be >= 1 (got {output_dim})")
        if max_size < 2:
            raise ValueError(f"max_size: must be >= 2 (got {max_size})")
        check_positive("sigma_rbf", sigma_rbf)
        check_positive("signal_std", signal_std)
        if not (sigma_n > 0.0 and math.isfinite(sigma_n)):
            raise ValueError(f"sigma_n: must be a positive number (got {sigma_n})")
        if not sigma_n / signal_std >= MIN_SIGMA_N:
            raise ValueError(
                f"sigma_n: must be >= {MIN_SIGMA_N}·signal_std (got {sigma_n} with "
                f"signal_std {signal_std})"
            )
        if mean not in ("zero", "linear", "jacobian"):
            raise ValueError(f"mean: must be 'zero', 'linear' or 'jacobian' (got {mean!r})")
        if not 0.0 < mean_rate < 2.0:
            raise ValueError(f"mean_rate: must be in (0, 2) (got {mean_rate})")
        if not (mean_damping >= 0.0 and math.isfinite(mean_damping)):
            raise ValueError(f"mean_damping: must be >= 0 (got {mean_damping})")
        if not math.isfinite(mean_init_gain):
            raise ValueError(f"mean_init_gain: must be finite (got {mean_init_gain})")
        if method not in ("cholesky", "inverse"):
            raise ValueError(f"method: must be 'cholesky' or 'inverse' (got {method!r})")
        if refresh_every < 0:
            raise ValueError(f"refresh_every: must be >= 0 (got {refresh_every})")
        if check_every < 1:
            raise ValueError(f"check_every: must be >= 1 (got {check_every})")
        if not drift_tol > 0.0:
            raise ValueError(f"drift_tol: must be > 0 (got {drift_tol})")
        if not inverse_drift_tol > 0.0:
            raise ValueError(f"inverse_drift_tol: must be > 0 (got {inverse_drift_tol})")
        self.input_dim = int(input_dim)
        self.output_dim = int(output_dim)
        self.max_size = int(max_size)
        self.forgetting: ForgettingName = forgetting
        self.sigma_rbf = float(sigma_rbf)
        self.sigma_n = float(sigma_n)
        self.signal_std = float(signal_std)
        self.mean: MeanName = mean
        self.mean_rate = float(mean_rate)
        self.residual = bool(residual)
        #: False: the ``"linear"`` mean's ``W`` is not learned; the caller sets it
        #: (:meth:`set_weights`; the controller's forward residual map sets it to ``Ĵ``).
        self.learn_mean = bool(learn_mean)
        #: The Jacobian mean's Broyden estimate, in the scaled input units (None otherwise).
        self.jacobian_model: BroydenJacobian | None = None
        if mean == "jacobian":
            self.jacobian_model = BroydenJacobian(
                input_dim,
                output_dim,
                gain=mean_rate,
                epsilon=LMS_EPSILON,
                min_step_m=JACOBIAN_MIN_STEP_M,
                init_gain=mean_init_gain,
                initial_jacobian=initial_jacobian,
                damping=0.0,
                relative_damping=mean_damping,
            )
        self.mean_damping = float(mean_damping)
        self.method: MethodName = method
        self.refresh_every = int(refresh_every)
        self.check_every = int(check_every)
        self.drift_tol = float(drift_tol)
        self.inverse_drift_tol = float(inverse_drift_tol)
        #: (σ_n / σ_f)², added to the diagonal of the unit-amplitude Gram matrix (the kernel
        #: σ_f²·k̂ with noise σ_n², divided through by σ_f²; the mean does not change).
        self.noise_variance = (self.sigma_n / self.signal_std) ** 2
        self._neg_gamma = -1.0 / (2.0 * self.sigma_rbf**2)
        self._diag = 1.0 + self.noise_variance  # A[i, i]: k(x, x) = 1 plus the noise variance

        M, d, p = self.max_size, self.input_dim, self.output_dim
        # Data in the representation's order (factor order for Cholesky, slot order for the
        # inverse). The Cholesky path shifts rows on forgetting, so it double-buffers them.
        self._S = [np.zeros((M, d)), np.zeros((M, d))]
        self._Y = [np.zeros((M, p)), np.zeros((M, p))]
        self._rowsum = [np.zeros(M), np.zeros(M)]  # Σ_j K[i, j] over the retained points
        self._cur = 0
        # Cholesky: upper R (Fortran order, for LAPACK/BLAS without copies), A = RᵀR, padded
        # with the identity beyond the n retained points so that full-size triangular solves
        # on zero-padded right-hand sides give the leading solution. Q only receives the
        # Givens rotations of qr_delete (its API needs one; applying them roughly doubles the
        # sweep's cost, still O(M²) in compiled code); it is never read.
        # Inverse: A⁻¹ in a C-order buffer, zero beyond n.
        if method == "cholesky":
            self._R = np.asfortranarray(np.eye(M))
            self._Q = np.asfortranarray(np.eye(M))
        else:
            self._Ainv = np.zeros((M, M))
        # Scratch.
        self._diff = np.zeros((M, d))
        self._k = np.zeros(M)
        self._k2 = np.zeros(M)
        self._v = np.zeros(M)
        self._w = np.zeros(M)
        self._au0 = np.zeros(M)
        self._xp = np.zeros(d)
        self._sd = np.zeros(d)
        self._mp = np.zeros(p)
        self._resid = np.zeros(p)
        self._g = np.zeros(p)
        self._W = np.zeros((p, d))  # in scaled input units: m(δs) = W·(δs / c)
        self._xs = np.zeros(d)  # the scaled input of the current call
        self._scale = np.ones(d)  # c, the per-feature input scale [feature units]
        self._ratio = np.zeros(d)
        self.reset()

    # ------------------------------------------------------------------ public API

    @property
    def size(self) -> int:
        """Number of retained points ``n ≤ M``."""
        return self._n

    @property
    def weights(self) -> np.ndarray:
        """The linear mean's ``W`` in raw units, ``m(δs) = W·δs`` (``output_dim × input_dim``,
        a copy; zero for mean="zero")."""
        return self._W / self._scale

    @property
    def jacobian(self) -> np.ndarray | None:
        """The Jacobian mean's ``Ĵ`` in raw units, ``δs ≈ Ĵ·δr`` (``input_dim × output_dim``,
        a copy), or None unless mean="jacobian"."""
        if self.jacobian_model is None:
            return None
        return self.jacobian_model.J * self._scale[:, None]

    @property
    def input_scale(self) -> np.ndarray:
        """The per-feature input scale ``c`` (a copy): the kernel and the linear mean see
        ``δs / c`` [feature units]. Ones unless :meth:`set_input_scale` changed it."""
        return self._scale.copy()

    def set_input_scale(self, scale: np.ndarray) -> None:
        """Measure inputs in units of ``scale`` (``input_dim``,) > 0 from now on.

        The kernel becomes ``exp(−‖(a − b)/c‖² / (2σ_RBF²))`` (``σ_RBF`` then in units of
        ``c``). The retained inputs and the linear mean's ``W`` are re-expressed in the new
        units (the mean function is the same function of the raw ``δs``) and the Gram
        representation is rebuilt: O(n²d + n³), about 0.6 ms at M = 300; called from the
        learning slack, not from ``act``. Raises ValueError (state unchanged) unless every
        entry is finite and > 0.
        """
        c = np.asarray(scale, dtype=np.float64)
        if c.shape != (self.input_dim,):
            raise ValueError(f"scale: expected shape ({self.input_dim},), got {c.shape}")
        if not (np.all(np.isfinite(c)) and np.all(c > 0.0)):
            raise ValueError("scale: every entry must be a finite number > 0")
        r = self._ratio
        np.divide(self._scale, c, out=r)  # old / new
        n = self._n
        self._S[self._cur][:n] *= r
        if self.jacobian_model is not None:
            # Ĵ in the new units; W is recomputed there, so the relative damping is the
            # new units' (the law's tiny λ is the only part that depends on the scale).
            self.jacobian_model.scale_rows(r)
            self.jacobian_model.solve(self._W)
        else:
            self._W *= 1.0 / r
        self._scale[:] = c
        self.refresh()

    def set_weights(self, weights: np.ndarray) -> None:
        """Set the linear mean's ``W`` in raw units, ``m(δs) = W·δs`` (``output_dim ×
        input_dim``); held internally in the scaled units. Allocation-free (the controller's
        forward residual map calls it after every pair). No check: a caller's own array."""
        W = self._W
        W[...] = weights
        W *= self._scale  # m = W_raw·x_raw = (W_raw·diag(c))·(x_raw / c)

    @property
    def stats(self) -> GPStats:
        """Update, forgetting, refresh and drift-check counters, and the drift seen."""
        return GPStats(
            self._updates,
            self._forgotten,
            self._refreshes,
            self._checks,
            self._last_drift,
            self._max_drift,
        )

    def reset(self) -> None:
        """Forget everything: no retained points, ``W = 0``, counters at zero."""
        self._n = 0
        self._cur = 0
        for a in (*self._S, *self._Y, *self._rowsum):
            a.fill(0.0)
        self._W.fill(0.0)
        self._scale.fill(1.0)
        if self.jacobian_model is not None:
            self.jacobian_model.reset()  # its initial Ĵ is in raw units, the scale's again
            self.jacobian_model.solve(self._W)
        if self.method == "cholesky":
            for a in (self._R, self._Q):
                a.fill(0.0)
                np.fill_diagonal(a, 1.0)
        else:
            self._Ainv.fill(0.0)
        self._updates = 0
        self._forgotten = 0
        self._refreshes = 0
        self._checks = 0
        self._since_refresh = 0
        self._check_row = 0
        self._last_drift = 0.0
        self._max_drift = 0.0

    def retained(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the retained raw inputs ``S`` (n × d) and raw targets ``R`` (n × p)."""
        n = self._n
        return self._S[self._cur][:n] * self._scale, self._Y[self._cur][:n].copy()

    def next_forget(self) -> int | None:
        """Row of :meth:`retained` that the next update would forget, or None while not full.

        The paper's criterion ``i* = argmax_i Σ_j A[i, j]`` (ties: the lowest row).
        """
        if self._n < self.max_size:
            return None
        if self.forgetting == "fifo":
            return 0
        return int(np.argmax(self._rowsum[self._cur][: self._n]))

    def update(self, ds: np.ndarray, dr: np.ndarray, mean_dr: np.ndarray | None = None) -> None:
        """Add the pair (``ds`` [feature units], ``dr`` [δr units]); forget one point if full.

        ``mean_dr``: the target of the mean's update (LMS or Broyden) when it differs from the
        GP's ``dr`` (the controller's ``residual_target = "lag_filtered"`` fits the residual
        on a lag-filtered command and keeps the mean on the tick's own); default ``dr``.
        Runs after the control tick's write. Raises :class:`ControllerInputError` (state
        unchanged) on a wrong shape or a non-finite value.
        """
        x = check_vector("ds", ds, self.input_dim)
        y = check_vector("dr", dr, self.output_dim)
        ym = y if mean_dr is None else check_vector("mean_dr", mean_dr, self.output_dim)
        x = np.divide(x, self._scale, out=self._xs)
        if self.mean == "linear":
            if self.learn_mean:
                self._update_mean(x, ym)
        elif self.jacobian_model is not None and self.jacobian_model.update(x, ym):
            self.jacobian_model.solve(self._W)  # zero W if singular: the GP alone then
        if not self.residual:
            self._updates += 1
            return
        if self.method == "cholesky":
            needs_refresh = self._chol_insert(x, y)
        else:
            needs_refresh = self._inv_insert(x, y)
        self._updates += 1
        self._since_refresh += 1
        if (
            not needs_refresh
            and self.method == "cholesky"
            and self._updates % self.check_every == 0
        ):
            needs_refresh = self._chol_drift() > self.drift_tol
        if needs_refresh or (self.refresh_every and self._since_refresh >= self.refresh_every):
            self.refresh()

    def predict(self, ds: np.ndarray, out: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """Predictive mean (shape ``(output_dim,)``) and latent variance at ``ds``.

        The variance ``k(x, x) − kᵀA⁻¹k`` is the same for every output dimension (shared Gram
        matrix); it is returned relative to the prior's ``σ_f²``, so dimensionless in [0, 1],
        and excludes the observation noise, as in the paper. With ``out`` the mean is written there (no
        allocation); otherwise a new array is returned. Runs inside ``act`` at 30 Hz.
        """
        x = check_vector("ds", ds, self.input_dim)
        x = np.divide(x, self._scale, out=self._xs)
        if out is None:
            out = np.empty(self.output_dim)
        elif out.shape != (self.output_dim,) or out.dtype != np.float64:
            raise ControllerInputError(
                f"out: expected a float64 array of shape ({self.output_dim},), "
                f"got {out.dtype} {out.shape}"
            )
        n = self._n
        if n == 0:
            out.fill(0.0)
            if self.mean != "zero":
                np.dot(self._W, x, out=out)
            return out, 1.0
        S, Y = self._S[self._cur], self._Y[self._cur]
        k = self._k
        rbf_row(S[:n], x, self._neg_gamma, self._diff[:n], k[:n])
        k[n:] = 0.0
        if self.method == "cholesky":
            # v = R⁻ᵀk, var = 1 − vᵀv (the stable form), u = R⁻¹v = A⁻¹k.
            blas.dtrsv(self._R, k, lower=0, trans=1, overwrite_x=1)
            var = 1.0 - float(np.dot(k, k))
            u = blas.dtrsv(self._R, k, lower=0, trans=0, overwrite_x=1)
        else:
            u = self._w
            np.dot(self._Ainv, k, out=u)
            var = 1.0 - float(np.dot(k, u))
        np.dot(u, Y, out=out)
        if self.mean != "zero":
            # μ = Wx + uᵀ(Y − SWᵀ) = uᵀY + W(x − Sᵀu)
            sd = self._sd
            np.dot(u, S, out=sd)
            np.subtract(x, sd, out=sd)
            np.dot(self._W, sd, out=self._mp)
            out += self._mp
        return out, max(var, 0.0)

    def _mean_progress(self, ds: np.ndarray) -> float:
        """The Jacobian mean's command ``m = W·ds`` into ``_mp`` and the progress gradient
        ``g = Ĵ_sᵀ(ds/c)`` into ``_g`` (``P(δr) = g·δr``); returns ``P(m)``, or 0 for other
        means (then neither is written). Shared by :meth:`limit_residual` and
        :meth:`neutralise_residual`; allocation-free."""
        J = self.jacobian_model
        if J is None:
            return 0.0
        x = np.divide(ds, self._scale, out=self._xs)
        np.dot(self._W, x, out=self._mp)
        np.dot(J.JT, x, out=self._g)
        return float(np.dot(self._g, self._mp))

    def limit_residual(self, ds: np.ndarray, mu: np.ndarray, min_progress: float) -> bool:
        """Jacobian mean: keep the residual part of ``mu`` from undoing the mean's progress.

        ``mu`` (``output_dim``,) is a command for the desired feature change ``ds`` whose
        mean part is ``m = W·ds`` (the Jacobian's law) and whose rest ``ρ = mu − m`` is the
        GP's correction. Progress is measured by the Jacobian's own first-order prediction
        in the scaled units, ``P(δr) = (ds/c)ᵀ·Ĵ_s·δr`` (unit-free; ``P(m) ≥ 0`` always,
        since ``Ĵ_sW`` is positive semi-definite). If ``P(mu) < min_progress·P(m)``, ``mu`` is
        replaced by ``m + α·ρ`` with the largest ``α`` in [0, 1) that meets the bound, and
        True is returned; otherwise ``mu`` is unchanged (False). No-op for other means.
        Allocation-free; runs in ``act``.
        """
        p0 = self._mean_progress(ds)
        if not p0 > 0.0:
            return False
        m, g, r = self._mp, self._g, self._resid
        np.subtract(mu, m, out=r)
        p1 = float(np.dot(g, r))
        if p0 + p1 >= min_progress * p0:
            return False
        r *= (min_progress - 1.0) * p0 / p1  # p1 < (min_progress − 1)·p0 ≤ 0
        np.add(m, r, out=mu)
        return True

    def neutralise_residual(self, ds: np.ndarray, mu: np.ndarray) -> bool:
        """Jacobian mean: take the step's progress from the mean, its redirection from the GP.

        With ``m = W·ds`` the mean's command, ``ρ = mu − m`` the GP's residual and
        ``P(δr) = g·δr``, ``g = Ĵ_sᵀ(ds/c)``, the Jacobian's first-order prediction of the
        progress toward ``ds`` (as :meth:`limit_residual`), ``mu`` is replaced by
        ``m + ρ − (g·ρ / g·g)·g``: the residual keeps every component that leaves ``P``
        unchanged and loses the one that would raise or lower it, so ``P(mu) = P(m)``.
        Why (issue 12, ``tools/fogpr_attenuation.py``): the GP fits the *inverse* map
        ``δs ↦ δr`` from per-tick pairs whose ``δs`` also holds the object's delayed response
        to earlier ticks; regressed on a noisy input, the fit is attenuated toward zero
        motion (regression dilution), so the residual's progress component is a bias, not
        information. The Broyden ``Ĵ`` regresses ``δs`` on the commanded ``δr`` (the forward
        map, not attenuated by noise in ``δs``), so its prediction of progress is the one to
        keep. True when the residual had a progress component (``mu`` changed); no-op
        (False) for other means or when ``P(m) ≤ 0``. Allocation-free; runs in ``act``.
        """
        if not self._mean_progress(ds) > 0.0:
            return False
        m, g, r = self._mp, self._g, self._resid
        np.subtract(mu, m, out=r)
        p1 = float(np.dot(g, r))
        if p1 == 0.0:
            return False
        np.multiply(g, p1 / float(np.dot(g, g)), out=r)
        mu -= r  # mu = m + ρ − (g·ρ / g·g)·g
        return True

    def refresh(self) -> None:
        """Rebuild the Gram representation (and the row sums) from the retained points.

        O(n²d + n³): about 0.6 ms at M = 300, d = 6 and 33 ms at M = 1000, d = 135 on the
        project's 2-core machine. Called automatically when a drift check fires and every
        ``refresh_every`` updates; the daemon may also call it when it has slack. The Cholesky
        path allocates nothing (the pairwise distances go into the rotation scratch ``Q``);
        the inverse path allocates O(M²) temporaries.
        """
        n, M = self._n, self.max_size
        S = self._S[self._cur]
        rs = self._rowsum[self._cur]
        if self.method == "cholesky":
            R, Q = self._R, self._Q
            if n:
                K = Q.reshape(-1, order="F")[: n * n].reshape(n, n)  # C-contiguous scratch view
                cdist(S[:n], S[:n], "sqeuclidean", out=K)
                K *= self._neg_gamma
                np.exp(K, out=K)
                np.sum(K, axis=1, out=rs[:n])
            R.fill(0.0)
            if n:
                R[:n, :n] = K  # symmetric: orientation does not matter
            diag = R.reshape(-1, order="F")[:: M + 1]
            diag[:n] = self._diag
            diag[n:] = 1.0
            _, info = lapack.dpotrf(R, lower=0, clean=1, overwrite_a=1)
            Q.fill(0.0)
            np.fill_diagonal(Q, 1.0)
        else:
            K = np.eye(M)
            if n:
                K[:n, :n] = np.exp(self._neg_gamma * cdist(S[:n], S[:n], "sqeuclidean"))
                rs[:n] = K[:n, :n].sum(axis=1)
                K[np.arange(n), np.arange(n)] = self._diag
            c, info = lapack.dpotrf(K, lower=1, clean=1, overwrite_a=1)
            if info == 0:
                c, info = lapack.dpotri(c, lower=1, overwrite_c=1)
            if info == 0:
                lower = np.tril(c)
                self._Ainv[...] = lower + lower.T - np.diag(np.diag(lower))
                self._Ainv[n:, :] = 0.0
                self._Ainv[:, n:] = 0.0
        if info != 0:
            # Cannot happen for K + σ_n²I with σ_n >= MIN_SIGMA_N and finite inputs; it would
            # mean corrupted state, which must not be servoed on.
            raise RuntimeError(f"FO-GPR refresh: Gram matrix not positive definite (info={info})")
        self._refreshes += 1
        self._since_refresh = 0

    # ------------------------------------------------------------------ internals

    def _update_mean(self, x: np.ndarray, y: np.ndarray) -> None:
        """Normalised LMS step on ½‖δr − W·δs‖²: W += rate·(δr − Wδs)δsᵀ / (ε + ‖δs‖²)."""
        r = self._resid
        np.dot(self._W, x, out=r)
        np.subtract(y, r, out=r)
        scale = self.mean_rate / (LMS_EPSILON + float(np.dot(x, x)))
        r *= scale
        blas.dger(1.0, x, r, a=self._W.T, overwrite_a=1)  # Wᵀ += x rᵀ  (W += r xᵀ)

    def _chol_insert(self, x: np.ndarray, y: np.ndarray) -> bool:
        """Cholesky path of one update; True when the representation needs a refresh."""
        n, M = self._n, self.max_size
        neg_gamma = self._neg_gamma
        src = self._cur
        S, Y, rs = self._S[src], self._Y[src], self._rowsum[src]
        b = self._k2
        if n < M:
            S[n] = x
            Y[n] = y
            rbf_row(S[:n], x, neg_gamma, self._diff[:n], b[:n])
            b[n:] = 0.0
            rs[:n] += b[:n]
            rs[n] = float(b[:n].sum()) + 1.0
            ok = self._chol_append(n, b)
            self._n = n + 1
            return not ok
        # Full: forget i* (position p), shift the later points down one, append x at the end
        # (so the rows stay in arrival order and FIFO forgets row 0).
        p = 0 if self.forgetting == "fifo" else int(np.argmax(rs[:n]))
        dst = 1 - src
        Sd, Yd, rd = self._S[dst], self._Y[dst], self._rowsum[dst]
        self._xp[:] = S[p]
        Sd[:p] = S[:p]
        Sd[p : n - 1] = S[p + 1 : n]
        Sd[n - 1] = x
        Yd[:p] = Y[:p]
        Yd[p : n - 1] = Y[p + 1 : n]
        Yd[n - 1] = y
        rd[:p] = rs[:p]
        rd[p : n - 1] = rs[p + 1 : n]
        kold = self._v
        rbf_row(Sd[: n - 1], self._xp, neg_gamma, self._diff[: n - 1], kold[: n - 1])
        rbf_row(Sd[: n - 1], x, neg_gamma, self._diff[: n - 1], b[: n - 1])
        rd[: n - 1] -= kold[: n - 1]
        rd[: n - 1] += b[: n - 1]
        rd[n - 1] = float(b[: n - 1].sum()) + 1.0
        b[n - 1] = 0.0
        # Givens deletion of column p of R: R[:, :M-1] becomes the factor of A without p.
        _qr_delete(self._Q, self._R, p, 1, which="col", overwrite_qr=True, check_finite=False)
        self._cur = dst
        self._forgotten += 1
        return not self._chol_append(n - 1, b)

    def _chol_append(self, q: int, rhs: np.ndarray) -> bool:
        """Append the point with kernel column ``rhs[:q]`` at factor position ``q``.

        ``rhs`` must be zero from ``q`` on; it is overwritten. False when the new pivot came
        out below half the noise variance (it is ≥ σ_n² in exact arithmetic), which means the
        factor has drifted; the pivot is then clamped and a refresh is requested.
        """
        R = self._R
        R[q, q] = 1.0  # row/column q act as the identity for the solve below
        blas.dtrsv(R, rhs, lower=0, trans=1, overwrite_x=1)  # rhs[:q] = R11⁻ᵀ b
        l = rhs[:q]
        pivot = self._diag - float(np.dot(l, l))
        R[:q, q] = l
        ok = pivot >= 0.5 * self.noise_variance
        R[q, q] = math.sqrt(pivot if ok else self.noise_variance)
        return ok

    def _chol_drift(self) -> float:
        """max_i |(RᵀR)[j, i] − A[j, i]| for one rotating row j; O(M² + Md)."""
        n = self._n
        j = self._check_row % n
        self._check_row += 1
        R = self._R
        S = self._S[self._cur]
        col = self._w
        col[:] = R[:, j]  # zero below j
        row = blas.dgemv(1.0, R, col, trans=1, y=self._v, overwrite_y=1)  # Rᵀ R[:, j]
        a = self._k2
        rbf_row(S[:n], S[j], self._neg_gamma, self._diff[:n], a[:n])
        a[j] += self.noise_variance
        np.subtract(row[:n], a[:n], out=a[:n])
        drift = float(np.abs(a[:n], out=a[:n]).max())
        self._checks += 1
        self._last_drift = drift
        self._max_drift = max(self._max_drift, drift)
        return drift

    def _inv_insert(self, x: np.ndarray, y: np.ndarray) -> bool:
        """Paper's explicit-inverse update (block inverse, then rank-2); True to refresh."""
        n, M = self._n, self.max_size
        S, Y, rs = self._S[0], self._Y[0], self._rowsum[0]
        Ainv = self._Ainv
        neg_gamma = self._neg_gamma
        k, Ak = self._k2, self._v
        if n < M:
            rbf_row(S[:n], x, neg_gamma, self._diff[:n], k[:n])
            k[n:] = 0.0
            np.dot(Ainv, k, out=Ak)
            r = self._diag - float(np.dot(k, Ak))
            if not r > 0.0:
                S[n], Y[n] = x, y
                self._n = n + 1
                return True
            # A⁻¹_t = [[A⁻¹ + A⁻¹bbᵀA⁻¹/r, −A⁻¹b/r], [−bᵀA⁻¹/r, 1/r]]
            blas.dger(1.0 / r, Ak, Ak, a=Ainv.T, overwrite_a=1)
            Ainv[:n, n] = Ak[:n]
            Ainv[:n, n] *= -1.0 / r
            Ainv[n, :n] = Ainv[:n, n]
            Ainv[n, n] = 1.0 / r
            rs[:n] += k[:n]
            rs[n] = float(k[:n].sum()) + 1.0
            S[n], Y[n] = x, y
            self._n = n + 1
            k[n] = self._diag
            return self._inv_check(n, k)
        i = int(np.argmax(rs))
        kold = self._w
        rbf_row(S, S[i], neg_gamma, self._diff, kold)
        S[i] = x
        Y[i] = y
        rbf_row(S, x, neg_gamma, self._diff, k)
        rs -= kold
        rs += k
        rs[i] = float(k.sum())
        # U = [e_i, d], V = [d, e_i], d = k_new − k_old with d[i] = 0 (the diagonal is fixed).
        dvec = kold
        np.subtract(k, kold, out=dvec)
        dvec[i] = 0.0
        au0 = self._au0
        au0[:] = Ainv[:, i]
        au1 = Ak
        np.dot(Ainv, dvec, out=au1)
        m00 = 1.0 + float(np.dot(dvec, au0))
        m01 = float(np.dot(dvec, au1))
        m10 = float(au0[i])
        m11 = 1.0 + float(au1[i])
        det = m00 * m11 - m01 * m10
        self._forgotten += 1
        if det == 0.0 or not math.isfinite(det):
            return True
        i00, i01, i10, i11 = m11 / det, -m01 / det, -m10 / det, m00 / det
        # A⁻¹ −= [au0 au1]·Minv·[au1 au0]ᵀ = t0 au1ᵀ + t1 au0ᵀ
        t0 = dvec
        np.multiply(au0, i00, out=t0)
        blas.daxpy(au1, t0, a=i10)  # t0 += i10·au1
        t1 = self._k
        np.multiply(au0, i01, out=t1)
        blas.daxpy(au1, t1, a=i11)
        blas.dger(-1.0, au1, t0, a=Ainv.T, overwrite_a=1)  # Ainv −= t0 au1ᵀ
        blas.dger(-1.0, au0, t1, a=Ainv.T, overwrite_a=1)  # Ainv −= t1 au0ᵀ
        k[i] = self._diag
        return self._inv_check(i, k)

    def _inv_check(self, i: int, a_i: np.ndarray) -> bool:
        """Drift check of the inverse: residual of the changed column i and a rotating one."""
        n = self._n
        r = self._w
        worst = 0.0
        j = self._check_row % n
        self._check_row += 1
        for col_index, col in ((i, a_i), (j, None)):
            if col is None:
                col = self._k
                rbf_row(self._S[0][:n], self._S[0][j], self._neg_gamma, self._diff[:n], col[:n])
                col[n:] = 0.0
                col[j] = self._diag
            np.dot(self._Ainv, col, out=r)
            r[col_index] -= 1.0
            worst = max(worst, float(np.abs(r[:n]).max()))
        self._checks += 1
        self._last_drift = worst
        self._max_drift = max(self._max_drift, worst)
        return not worst <= self.inverse_drift_tol


class FOGPRController(Controller):
    """The paper's FO-GPR servo: ``δr ~ N(μ, σ²)`` of ``H`` at the query ``η·(s* − s)``.

    The GP is queried with the desired feature change ``η·(s* − s)`` (Eq. "predic" of the
    paper) and learns from measured pairs: ``learn(ds, dr)`` with ``ds = s_t − s_{t−1}`` and
    ``dr`` the displacement commanded in between. Exploration (the paper's sampling from
    ``N(μ_t, σ_t²)``): with ``exploration_scale_m > 0`` the action is
    ``μ + exploration_scale_m · σ · ξ``, ``ξ ~ N(0, I)`` from a generator seeded with ``seed``;
    ``σ`` is the dimensionless predictive standard deviation (unit kernel amplitude), so the
    scale says how many metres one prior standard deviation is worth. With scale 0 the action
    is the deterministic mean.

    Issue 12 (``tools/fogpr_study.py``; each option off by default here, on in the shipped
    config, :class:`rtdom.control.config.FOGPRConfig`):

    - ``input_scaling``: the GP's inputs are standardised online. The controller keeps the
      running mean of ``δs²`` per feature over about the last ``M`` pairs and, when a
      feature's RMS has moved by more than ``rescale_ratio`` since the GP's scale was set
      (and at the first pair), calls :meth:`FOGPR.set_input_scale` (a refresh, O(M³), in
      the learning slack; a few times per episode). ``"per_feature"``: each feature's RMS,
      so the law does not depend on the features' units (m, m², dimensionless);
      ``"isotropic"``: one scale, the RMS of ``‖δs‖`` (the raw metric, σ_RBF set from the
      data). A feature's scale is floored at :data:`SCALE_FLOOR` of the largest.
    - ``query_clip`` κ: the query ``q = η·(s* − s)`` is a *desired* change and at the start
      of a large goal is far beyond every per-tick ``δs`` in the data, where the GP knows
      nothing but its prior; ``q`` is scaled down (direction kept) so that
      ``‖q / c‖ ≤ κ · RMS‖δs / c‖`` of the learned pairs. Allocation-free, in ``act``.
    - ``freeze_after`` N > 0: learn the first N pairs after construction or :meth:`clear`,
      then ignore pairs (the offline GP of the paper's online-vs-offline comparison: fitted
      on an exploration phase, then frozen).

    - ``residual_progress``: what keeps the GP's residual from undoing the Jacobian mean's
      progress. ``"limit"``: :meth:`FOGPR.limit_residual` with ``min_progress``;
      ``"neutral"``: :meth:`FOGPR.neutralise_residual`, the step's predicted
      progress is the mean's and the residual only redirects it (``min_progress`` unused).

    - ``residual_map``: ``"inverse"`` (the paper's ``H``: the GP's residual is
      ``δr − W·δs``) or ``"forward"``: a second FO-GPR (:attr:`forward_gp`, its inputs
      scaled per action by the same ``input_scaling`` rule) models ``δs − Ĵ·δr`` and the
      command is one Newton step on the forward model (module docstring); needs the
      Jacobian mean and a ``gp`` built with ``residual = False`` (the registry does that).

    - ``residual_target`` (issue 12, round 5): the output the residual GP is paired with.
      ``"command"``: the tick's commanded ``δr`` (the paper's pair). ``"lag_filtered"``: the
      lag-filtered command ``δr̄_t = Σ_k a_k δr_{t−k}`` (``k < lag_ticks``), the effective
      motion that produced ``δs_t``. Why: an object that answers a command over several ticks
      makes ``δs_t`` carry motion that ``δr_t`` does not explain, and the inverse regression
      of ``δr`` on ``δs`` is attenuated toward no motion (regression dilution; the sheet's
      residual shrank the command to ~0.55 of the mean's). The weights ``a`` are the least
      squares fit of ``δs_t ≈ Σ_k a_k Ĵ·δr_{t−k}`` (Broyden's ``Ĵ`` before the pair's update,
      scaled units; normal equations with forgetting over about ``M`` pairs, a
      :data:`LAG_RIDGE` toward ``a = e₀``), clipped at 0 and normalised to sum 1, so ``δr̄`` is
      a weighted average of recent commands, equal to the command in a steady motion (the
      GP's answer is then still the command to give), and an object that answers within the
      tick gets ``a ≈ e₀``, the paper's pair. The ``Ĵ`` of the fit is the one from before
      pair ``t − K + 1`` (a ring of ``K − 1`` copies): Broyden's step fits each new pair by
      half, so a ``Ĵ`` that has seen ``δr_{t−k}`` carries ``δs_{t−k}`` into ``Ĵ·δr_{t−k}``
      and, through a lagged object's autocorrelation, gives lag ``k`` a spurious weight
      (white commands, response (0.2, 0.5, 0.3): fitted (0.14, 0.86, 0) with the current
      ``Ĵ``, (0.26, 0.49, 0.25) with the delayed one). The Jacobian mean keeps learning from
      the tick's own pair (it is the Jacobian servo's law; fitted on ``δr̄`` too it made the
      sheet's tuning seeds 22/24, t50 7.75 s). Needs ``residual_map = "inverse"``. Not the
      default: in closed loop the commands are nearly collinear from tick to tick (cosine
      0.82–0.99), so only the weights' sum is well identified; the fit lands on corners
      (all weight on lag 1 or 2 on the sheet, and drifted to 0.64 on lag 2 late in a towel
      episode that answers within the tick), and the sheet's tuning seeds were not faster
      (README, "What made FO-GPR win where it lost", round 5).

    ``zero_anchor``: command ``μ(q) − μ(0)`` instead of ``μ(q)``. For a quasi-static object
    no feature change needs no motion, H(0) = 0; the GP's mean at 0 is not exactly zero once
    it has data (a residual of the fit), and without the anchor that bias is commanded every
    tick at the goal, where the query vanishes: measured on the towel in the real-time
    deployment, the grippers crept away from a reached goal at ~1 mm/s. The variance (and so
    the exploration) is the one at ``q``. μ(0) changes only when the GP does, so it is
    computed when the GP changes (construction, :meth:`learn`, :meth:`clear`), not in ``act``;
    update the GP through :meth:`learn`, not by calling ``gp.update`` directly.
    """

    name = "fogpr"

    def __init__(
        self,
        feature_dim: int,
        action_dim: int,
        *,
        eta: float,
        max_step_m: float,
        exploration_scale_m: float = 0.0,
        seed: int = 0,
        gp: FOGPR | None = None,
        zero_anchor: bool = False,
        input_scaling: ScalingName = "none",
        query_clip: float = 0.0,
        freeze_after: int = 0,
        rescale_ratio: float = DEFAULT_RESCALE_RATIO,
        min_progress: float = 0.0,
        residual_progress: ProgressName = "limit",
        residual_map: ResidualMapName = "inverse",
        residual_target: TargetName = "command",
        lag_ticks: int = DEFAULT_LAG_TICKS,
    ) -> None:
        super().__init__(feature_dim, action_dim, max_step_m=max_step_m)
        if residual_target not in ("command", "lag_filtered"):
            raise ValueError(
                f"residual_target: must be 'command' or 'lag_filtered' (got {residual_target!r})"
            )
        if not 1 <= lag_ticks <= 30:
            raise ValueError(f"lag_ticks: must be in [1, 30] (got {lag_ticks})")
        if residual_target == "lag_filtered" and residual_map != "inverse":
            raise ValueError("residual_target: 'lag_filtered' needs residual_map = 'inverse'")
        if residual_map not in ("inverse", "forward"):
            raise ValueError(f"residual_map: must be 'inverse' or 'forward' (got {residual_map!r})")
        check_positive("eta", eta)
        if not (exploration_scale_m >= 0.0 and math.isfinite(exploration_scale_m)):
            raise ValueError(f"exploration_scale_m: must be >= 0 (got {exploration_scale_m})")
        if input_scaling not in ("none", "isotropic", "per_feature"):
            raise ValueError(
                f"input_scaling: must be 'none', 'isotropic' or 'per_feature' (got {input_scaling!r})"
            )
        if not (query_clip >= 0.0 and math.isfinite(query_clip)):
            raise ValueError(f"query_clip: must be >= 0 (got {query_clip})")
        if freeze_after < 0:
            raise ValueError(f"freeze_after: must be >= 0 (got {freeze_after})")
        if not (rescale_ratio > 1.0 and math.isfinite(rescale_ratio)):
            raise ValueError(f"rescale_ratio: must be > 1 (got {rescale_ratio})")
        if not 0.0 <= min_progress <= 1.0:
            raise ValueError(f"min_progress: must be in [0, 1] (got {min_progress})")
        if residual_progress not in ("limit", "neutral"):
            raise ValueError(
                f"residual_progress: must be 'limit' or 'neutral' (got {residual_progress!r})"
            )
        if gp is None:
            gp = FOGPR(feature_dim, action_dim)
        if (gp.input_dim, gp.output_dim) != (feature_dim, action_dim):
            raise ValueError(
                f"gp: dimensions ({gp.input_dim}, {gp.output_dim}) do not match "
                f"(feature_dim, action_dim) = ({feature_dim}, {action_dim})"
            )
        self.residual_map: ResidualMapName = residual_map
        self.residual_target: TargetName = residual_target
        self.lag_ticks = int(lag_ticks)
        if residual_target == "lag_filtered" and gp.jacobian_model is None:
            raise ValueError("residual_target: 'lag_filtered' needs a gp with mean = 'jacobian'")
        K = self.lag_ticks
        self._hist = np.zeros((K, action_dim))  # ring of the last K commands [m]
        self._hist_at = 0  # row of the newest command
        self._lag_u = np.zeros((K, feature_dim))  # Ĵ·δr_{t−k}, scaled units
        # Ĵ (scaled) before each of the last K − 1 pairs: the weights are fitted through the
        # oldest, which has seen none of the pairs in the filter (module docstring).
        self._lag_J = np.zeros((max(K - 1, 1), feature_dim, action_dim))
        self._lag_J_at = 0
        self._lag_J_n = 0
        self._lag_G = np.zeros((K, K))  # normal equations of the weights, with forgetting
        self._lag_h = np.zeros(K)
        self._lag_gg = np.zeros((K, K))
        self._lag_hh = np.zeros(K)
        self._lag_L = np.zeros((K, K), order="F")  # dposv's matrix and right side, in place
        self._lag_b = np.zeros((K, 1), order="F")
        self._lag_L_diag = self._lag_L.reshape(-1, order="F")[:: K + 1]  # a view
        self._lag_a = np.zeros(K)  # the weights a_k
        self._lag_a[0] = 1.0
        self._ys = np.zeros(feature_dim)
        self._drbar = np.zeros(action_dim)
        #: ``residual_map = "forward"``: the GP of the forward map ``δr ↦ δs`` with the
        #: Broyden ``Ĵ`` (raw units) as its fixed linear mean, so it models ``δs − Ĵ·δr``.
        self.forward_gp: FOGPR | None = None
        if residual_map == "forward":
            if gp.jacobian_model is None:
                raise ValueError("residual_map: 'forward' needs a gp with mean = 'jacobian'")
            if gp.residual:
                raise ValueError(
                    "residual_map: 'forward' needs a gp built with residual=False (its Broyden "
                    "Ĵ is the mean; the forward GP holds the points)"
                )
            self.forward_gp = FOGPR(
                action_dim,
                feature_dim,
                max_size=gp.max_size,
                sigma_rbf=gp.sigma_rbf,
                sigma_n=gp.sigma_n,
                signal_std=gp.signal_std,
                mean="linear",
                learn_mean=False,
                method=gp.method,
                refresh_every=gp.refresh_every,
                check_every=gp.check_every,
                drift_tol=gp.drift_tol,
                inverse_drift_tol=gp.inverse_drift_tol,
                forgetting=gp.forgetting,
            )
        self._jraw = np.zeros((feature_dim, action_dim))  # Ĵ in raw units (forward map)
        self._scale_col = gp._scale[:, None]  # live view of the inverse GP's input scale
        self._f = np.zeros(feature_dim)  # forward prediction f(δr₀) [feature units]
        self._dr1 = np.zeros(action_dim)
        self._m2r = np.zeros(action_dim)  # running mean of δr² per action [m²]
        self._cr = np.zeros(action_dim)
        self._zr = np.zeros(action_dim)
        self.gp = gp
        self.eta = float(eta)
        self.exploration_scale_m = float(exploration_scale_m)
        self.seed = int(seed)
        self._rng = np.random.default_rng(self.seed)
        self._query = np.zeros(feature_dim)
        self._noise = np.zeros(action_dim)
        self.zero_anchor = bool(zero_anchor)
        self.input_scaling: ScalingName = input_scaling
        self.query_clip = float(query_clip)
        self.freeze_after = int(freeze_after)
        self.rescale_ratio = float(rescale_ratio)
        self.min_progress = float(min_progress)
        self.residual_progress: ProgressName = residual_progress
        #: Ticks on which ``min_progress`` limited the GP's residual, or (``"neutral"``) on
        #: which its progress component was removed (since construction).
        self.limited = 0
        self._zero = np.zeros(feature_dim)
        self._mu0 = np.zeros(action_dim)
        self._m2 = np.zeros(feature_dim)  # running mean of δs² per feature [feature units²]
        self._c = np.zeros(feature_dim)  # scale scratch
        self._z = np.zeros(feature_dim)  # scaled query scratch
        self._pairs = 0
        self._data_radius = 0.0  # RMS ‖δs / c‖ of the learned pairs (scaled units)
        self._refresh_anchor()

    def _refresh_anchor(self) -> None:
        """μ(0) of the current GP, for the zero anchor (kept at 0 without it)."""
        if self.zero_anchor:
            self._mean_command(self._zero, self._mu0)

    def _mean_command(self, q: np.ndarray, out: np.ndarray) -> float:
        """The GP's command for the desired change ``q`` into ``out``; returns the variance.

        ``"inverse"``: the inverse GP's mean at ``q``. ``"forward"``: one Newton step on the
        forward model ``f(δr) = Ĵ·δr + g(δr)`` from the Jacobian's command ``δr₀ = W·q``,
        ``δr = δr₀ + W·(q − f(δr₀))`` (``W`` the same damped inverse of ``Ĵ``, the model's
        derivative without ``∂g``); the variance is the forward GP's at ``δr₀``.
        """
        fwd = self.forward_gp
        if fwd is None:
            return self.gp.predict(q, out=out)[1]
        self.gp.predict(q, out=out)  # δr₀ = W·q (the inverse GP keeps no points)
        f = self._f
        _, var = fwd.predict(out, out=f)
        np.subtract(q, f, out=f)
        self.gp.predict(f, out=self._dr1)
        out += self._dr1
        return var

    @property
    def pairs(self) -> int:
        """Pairs learned since construction or :meth:`clear` (frozen pairs not counted)."""
        return self._pairs

    @property
    def frozen(self) -> bool:
        """True once ``freeze_after`` pairs were learned: :meth:`learn` then ignores pairs."""
        return self.freeze_after > 0 and self._pairs >= self.freeze_after

    def clear(self) -> None:
        """Discard the GP's data, the input statistics and the freeze, and restart the
        exploration generator from ``seed``."""
        self.gp.reset()
        self._m2.fill(0.0)
        self._m2r.fill(0.0)
        if self.forward_gp is not None:
            self.forward_gp.reset()
        self._hist.fill(0.0)
        self._hist_at = 0
        self._lag_J_n = 0
        self._lag_G.fill(0.0)
        self._lag_h.fill(0.0)
        self._lag_a.fill(0.0)
        self._lag_a[0] = 1.0
        self._pairs = 0
        self._data_radius = 0.0
        self._refresh_anchor()
        self._rng = np.random.default_rng(self.seed)

    def _act(self, s: np.ndarray, goal: np.ndarray, out: np.ndarray) -> tuple[float, ActionSource]:
        q = self._query
        np.subtract(goal, s, out=q)
        q *= self.eta
        if self.query_clip > 0.0 and self._data_radius > 0.0:
            z = self._z
            np.divide(q, self.gp._scale, out=z)
            nz = math.sqrt(float(np.dot(z, z)))
            limit = self.query_clip * self._data_radius
            if nz > limit:
                q *= limit / nz
        var = self._mean_command(q, out)
        if self.zero_anchor:
            out -= self._mu0
        if self.residual_progress == "neutral":
            if self.gp.neutralise_residual(q, out):
                self.limited += 1
        elif self.min_progress > 0.0 and self.gp.limit_residual(q, out, self.min_progress):
            self.limited += 1
        if self.exploration_scale_m == 0.0:
            return var, ActionSource.MEAN
        self._rng.standard_normal(out=self._noise)
        self._noise *= self.exploration_scale_m * math.sqrt(var)
        out += self._noise
        return var, ActionSource.SAMPLE

    def _learn(self, ds: np.ndarray, dr: np.ndarray) -> None:
        if self.frozen:
            return
        self._pairs += 1
        # Running mean of δs² over about the last M pairs (the horizon of the GP's set).
        w = 1.0 / min(self._pairs, self.gp.max_size)
        c = self._c
        np.multiply(ds, ds, out=c)
        c -= self._m2
        c *= w
        self._m2 += c
        if self.input_scaling != "none":
            self._rescale_if_moved(self._m2, self.gp, c, self._z)
        np.divide(self._m2, self.gp._scale, out=c)
        c /= self.gp._scale
        self._data_radius = math.sqrt(float(c.sum()))
        if self.residual_target == "lag_filtered":
            self.gp.update(ds, self._lag_filter(ds, dr), mean_dr=dr)
        else:
            self.gp.update(ds, dr)
        fwd = self.forward_gp
        if fwd is not None:
            cr = self._cr
            np.multiply(dr, dr, out=cr)
            cr -= self._m2r
            cr *= w
            self._m2r += cr
            if self.input_scaling != "none":
                self._rescale_if_moved(self._m2r, fwd, cr, self._zr)
            J = self.gp.jacobian_model
            assert J is not None  # checked at construction
            np.multiply(J.J, self._scale_col, out=self._jraw)  # Ĵ in raw feature units
            fwd.set_weights(self._jraw)
            fwd.update(dr, ds)
        self._refresh_anchor()

    @property
    def lag_weights(self) -> np.ndarray:
        """The lag filter's weights ``a_k`` (a copy; ``a₀`` on the tick's own command; ``e₀``
        unless ``residual_target = "lag_filtered"`` has learned pairs)."""
        return self._lag_a.copy()

    def _lag_filter(self, ds: np.ndarray, dr: np.ndarray) -> np.ndarray:
        """Push ``dr``, refit the weights on the pair and return ``δr̄ = Σ a_k δr_{t−k}``.

        Allocation-free (the K × K solve is LAPACK's ``dposv`` on preallocated Fortran
        arrays). Runs in :meth:`_learn` before the GP's update (so with Ĵ before this pair).
        """
        K = self.lag_ticks
        H, U = self._hist, self._lag_u
        self._hist_at = at = (self._hist_at - 1) % K
        H[at] = dr
        J = self.gp.jacobian_model
        assert J is not None  # checked at construction
        a = self._lag_a
        if K == 1:
            return dr
        # Ĵ before pair t−K+1: Broyden's normalised step fits each new pair by half, so a Ĵ
        # that has seen δr_{t−k} would carry that pair's own δs_{t−k} into Ĵ·δr_{t−k}, and
        # through the lagged plant's autocorrelation give lag k a spurious weight.
        ring = self._lag_J
        slots = ring.shape[0]
        oldest = ring[self._lag_J_at] if self._lag_J_n >= slots else J.J
        for k in range(K):
            np.dot(oldest, H[(at + k) % K], out=U[k])
        ring[self._lag_J_at] = J.J  # J.J: Ĵ before this pair's update
        self._lag_J_at = (self._lag_J_at + 1) % slots
        self._lag_J_n += 1
        y = np.divide(ds, self.gp._scale, out=self._ys)
        beta = 1.0 - 1.0 / self.gp.max_size  # forget over about M pairs, as the scale
        G, h = self._lag_G, self._lag_h
        G *= beta
        np.dot(U, U.T, out=self._lag_gg)
        G += self._lag_gg
        h *= beta
        np.dot(U, y, out=self._lag_hh)
        h += self._lag_hh
        ridge = LAG_RIDGE * float(np.trace(G)) / K
        if ridge > 0.0:
            # (G + ridge·I) a = h + ridge·e₀, LAPACK's Cholesky solve in place (as Broyden's)
            L, b = self._lag_L, self._lag_b
            L[...] = G
            self._lag_L_diag[:] += ridge
            b[:, 0] = h
            b[0, 0] += ridge
            _, _, info = lapack.dposv(L, b, lower=0, overwrite_a=1, overwrite_b=1)
            if info == 0:
                a[:] = b[:, 0]
            np.maximum(a, 0.0, out=a)
            total = float(a.sum())
            if total > 0.0:
                a *= 1.0 / total
            else:
                a.fill(0.0)
                a[0] = 1.0
        out = self._drbar
        out.fill(0.0)
        for k in range(K):
            blas.daxpy(H[(at + k) % K], out, a=float(a[k]))
        return out

    def _rescale_if_moved(
        self, m2: np.ndarray, gp: FOGPR, c: np.ndarray, scratch: np.ndarray
    ) -> None:
        """Set ``gp``'s input scale from the running mean square ``m2`` of its inputs when it
        has moved by more than ``rescale_ratio`` in any entry (or for the first pair)."""
        if self.input_scaling == "isotropic":
            c.fill(math.sqrt(float(m2.sum())))
        else:
            np.sqrt(m2, out=c)
        top = float(c.max())
        if not top > 0.0:
            return  # no input has moved yet: nothing to scale by
        np.maximum(c, SCALE_FLOOR * top, out=c)
        cur = gp._scale
        if self._pairs > 1:
            ratio = np.divide(c, cur, out=scratch)
            hi, lo = float(ratio.max()), float(ratio.min())
            if hi <= self.rescale_ratio and lo >= 1.0 / self.rescale_ratio:
                return
        gp.set_input_scale(c)
