"""The random-forest controller (paper, "Controller design: random forest controller").

Training (offline, :func:`train_forest`), from a dataset of feature vectors ``s`` (HOW
features, 768-D in the paper) and expert actions ``r*``:

1. **Labels.** Mean-shift clustering of the expert actions ``r*`` (all tasks' actions side
   by side for a multi-task forest) gives each sample a discrete class; the bandwidth is
   estimated from the data (``sklearn.cluster.estimate_bandwidth``) unless given.
2. **Topology α.** ``K`` decision trees (``sklearn.ensemble.RandomForestClassifier``) grown
   top-down on those labels, each on a bootstrap sample of the dataset, each split chosen
   among a random subset of the features by the Shannon entropy gain; a node stops splitting
   at the maximum depth or when the (sample-weighted) impurity decrease would be below the
   paper's threshold 1e-4.
3. **Leaf parameters β.** Every leaf ``l`` of every tree ``k`` gets an action ``r*_{l,k}``
   (one per task) and a confidence ``γ_{l,k} ∈ [0.01, 1]``. The forest's action for ``s`` is
   the confidence-weighted mean over the ``K`` leaves ``l_k(s)`` it reaches,

       π(s) = Σ_k γ_{l_k(s),k} r*_{l_k(s),k} / Σ_k γ_{l_k(s),k},

   and the leaf parameters minimise the paper's objective (Eq. "opt_sparse")

       f(r*, γ) = Σ_i ‖r*_i − π(s_i)‖² + θ‖γ‖₁,   γ ∈ [0.01, 1],   θ = 1e-5,

   summed over the training samples as in the paper (not averaged: θ was chosen against the
   sum). Solved by L-BFGS-B (``scipy.optimize.minimize``) with the analytic gradient: with
   ``W_i = Σ_k γ_{j_ik}``, ``p_i = π(s_i)``, ``e_i = p_i − r*_i`` and ``j_ik`` the leaf of
   sample ``i`` in tree ``k`` (a leaf belongs to one tree, so it appears at most once per
   sample),

       ∂f/∂r*_j = Σ_{i: j ∈ leaves(i)} 2 e_i γ_j / W_i,
       ∂f/∂γ_j  = Σ_{i: j ∈ leaves(i)} 2 e_iᵀ (r*_j − p_i) / W_i + θ.

   **Start: the closed-form unweighted solution.** With every ``γ = 1`` the action is the
   plain mean ``(1/K) Σ_k r*_{l_k,k}`` (the paper's first, quadratic energy) and ``f`` is
   linear least squares ``‖Y − B·A‖²`` in the stacked leaf actions ``A`` (``L × C``), with
   ``B`` (``N × L``) holding ``1/K`` at (sample, leaf reached). ``B`` is rank-deficient
   whenever ``K ≥ 2`` (adding ``v`` to every leaf of one tree and subtracting it from every
   leaf of another changes no prediction), so the start is the least-squares solution
   *closest to the per-leaf means* ``M``: ``A₀ = M + Δ`` with ``Δ`` the minimum-norm solution
   of ``min ‖(Y − B·M) − B·Δ‖²`` (LSQR from zero converges to exactly that). When the leaves
   are pure the residual ``Y − B·M`` is zero and ``A₀`` is the leaf means.

   After L-BFGS-B the actions are *polished*: for the final ``γ`` the objective is linear
   least squares in the actions again, and its solution closest to ``A₀`` (LSQR as above)
   replaces the solver's actions when it is at least as good, which it is up to the LSQR
   tolerance. That removes the drift the quasi-Newton steps make along the prediction-free
   directions, so leaves that are pure keep exactly their actions.

   Because ``π`` is invariant to scaling all ``γ`` together, the L1 term mostly shrinks the
   confidences toward the lower bound while keeping their ratios (the bound 0.01 caps a
   ratio at 100:1); the paper fixes θ very small for that reason.

**Policy forms** (``ForestTrainParams.policy``; not in the paper, issue 13). ``"forest"``
is the paper's policy above. ``"ridge+forest"`` first fits a ridge map ``x ↦ x·W + b``
from the features to ``r*`` (:func:`fit_ridge_map`: standardised features, λ by
cross-validation over contiguous blocks of the training rows) and then runs steps 1-3 on the
map's residual ``r* − x·W − b``: mean-shift labels of the residuals, trees grown on them,
leaf actions that are residual means under the paper's γ-weighting; the policy is
``x·W + b + forest(x)``. ``"ridge"`` is the map alone (one single-leaf tree holding the mean
residual). Why: the forest is piecewise constant and generalises slowly to new hand
configurations, while HOW carries the hands' positions linearly to about a centimetre. The
map costs one ``D × A`` dot product per call.

Multi-task (paper, third experiment): one forest, one action per task on each leaf
(``leaf_actions`` has shape ``(T, L, A)``), one confidence per leaf shared by the tasks (the
paper's formula has a single ``γ_{l,k}``). Training labels, fits and the objective use all
tasks' actions side by side.

Inference (:meth:`ForestModel.predict`, inside ``act`` at 30 Hz): scikit-learn's ``apply``
on one 768-D vector costs 0.41 ms p50 for 10 trees and 2.9 ms for 100 (input validation and
per-tree dispatch; measured by ``tools/bench_forest.py``), so the trees are exported to flat arrays (feature, threshold, left, right, leaf
index per node over all trees) and all ``K`` trees are walked together, one vectorised numpy
step per tree level, into preallocated buffers. A leaf points to itself with an always-true
threshold, so ``depth`` steps bring every tree to its leaf. As in scikit-learn the input is
compared in float32 (``x32 <= threshold``), which makes the walk reach exactly the leaves
``apply`` reaches (tested). Measured: 0.06 ms p50 / 0.07 ms p99 for 10 trees of depth 10,
0.07 / 0.08 ms for 100 trees; the cost grows with the depth, barely with K.

Controller (:class:`ForestController`): the policy predicts the expert's action. A model is
trained either on ``target = "absolute"`` actions (the paper's ``r*``: the optimal
end-effector configuration, [m] in the frame handed to IK) or on ``target = "displacement"``
actions (``r* − r``, the displacement to that configuration). The daemon's interface asks
for a per-tick displacement ``δr``, so:

- absolute: ``δr = gain · (π(s) − r)`` with ``r`` the current configuration given by
  :meth:`ForestController.set_state` before ``act`` (without a state the action is ``HOLD``);
- displacement: ``δr = gain · π(s)``;

and the base class saturates ``‖δr‖`` to ``max_step_m``. The controller is *goal-free*
(``goal_free = True``): the task's target is implicit in the trained policy, so ``act`` runs
without a feature-space goal (a goal passed to ``reset``/``act`` is ignored), and the daemon
runs it between its ``start`` and ``stop`` commands (:mod:`rtdom.runtime.loop`), giving it
the commanded TCP positions as ``r`` each tick. ``learn`` does nothing (offline model; DAgger
retrains).

Length: over 500 lines: the model file format, the leaf-action optimisation and the
controller share the flattened-tree arrays and their checks (:func:`_check_structure`); the
seam, if it grows, is training (:func:`train_forest`, :func:`optimise_leaves`) against the
model and its controller.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import scipy.sparse
from scipy.optimize import Bounds, minimize
from scipy.sparse.linalg import lsqr

from rtdom.control.base import ActionSource, Controller, StateCopy, check_positive
from rtdom.control.modelfile import (
    ModelFileError,
    ShapeSpec,
    read_model_file,
    write_model_file,
)
from rtdom.schema import param

__all__ = [
    "DEFAULT_BANDWIDTH_QUANTILE",
    "DEFAULT_MAX_DEPTH",
    "DEFAULT_N_TREES",
    "ForestController",
    "ForestModel",
    "ForestTrainParams",
    "GAMMA_MAX",
    "GAMMA_MIN",
    "LeafFit",
    "PAPER_MIN_IMPURITY_DECREASE",
    "PAPER_THETA",
    "POLICY_FORMS",
    "MULTITASK_ROWS",
    "MultitaskRows",
    "PolicyForm",
    "RidgeMap",
    "TargetKind",
    "closed_form_leaf_actions",
    "fit_ridge_map",
    "flatten_sklearn_trees",
    "load_forest_controller",
    "leaf_objective",
    "mean_shift_labels",
    "optimise_leaves",
    "own_row_mask",
    "train_forest",
]

TargetKind = Literal["absolute", "displacement"]
MaxFeatures = Literal["sqrt", "log2", "all"]
PolicyForm = Literal["forest", "ridge+forest", "ridge"]
MultitaskRows = Literal["own", "all"]
#: The valid :attr:`ForestTrainParams.policy` values, in the order the docs list them.
POLICY_FORMS: tuple[str, ...] = ("forest", "ridge+forest", "ridge")
#: Values of :attr:`ForestTrainParams.multitask_rows`.
MULTITASK_ROWS: tuple[str, ...] = ("own", "all")

#: Paper, Table "Meta-parameters used for training": stop splitting below this impurity decrease.
PAPER_MIN_IMPURITY_DECREASE = 1e-4
#: Paper, same table: L1 weight θ on the leaf confidences.
PAPER_THETA = 1e-5
#: Paper: bounds of the leaf confidence γ (the lower bound avoids a division by zero).
GAMMA_MIN = 0.01
GAMMA_MAX = 1.0
#: The paper does not state K. Ten trees: the leaf fit stays small (|β| ∝ K) for the paper's
#: small-data regime (500 samples per IL iteration) and inference costs ~0.1 ms; the benchmark
#: also measures K = 50 and 100.
DEFAULT_N_TREES = 10
#: The paper does not state the depth limit; 20 is Shotton et al.'s (the construction the
#: paper follows). With min_impurity_decrease = 1e-4 most trees stop earlier.
DEFAULT_MAX_DEPTH = 20

#: Quantile for the mean-shift bandwidth estimate (see ForestTrainParams.bandwidth_quantile).
DEFAULT_BANDWIDTH_QUANTILE = 0.05

#: Folds of the ridge map's cross-validation (:func:`fit_ridge_map`).
RIDGE_CV_FOLDS = 5
#: Candidate ridge penalties λ, relative to the largest squared singular value of the
#: standardised training features (so the grid does not depend on N or the feature scale).
RIDGE_LAMBDA_GRID = tuple(float(x) for x in np.logspace(-7.0, 0.0, 15))

#: Threshold stored on leaf nodes: every finite float32 input compares ``<=`` to it, so a
#: leaf's "left child" (itself) is always taken. Finite so the model file can require finite
#: floats everywhere.
_LEAF_THRESHOLD = float(np.finfo(np.float64).max)
#: The flat trees of a :class:`ForestModel` (what a precluded refit keeps).
NODE_ARRAY_NAMES = (
    "node_feature",
    "node_threshold",
    "node_left",
    "node_right",
    "node_leaf",
    "roots",
)
#: The constructor fields of a :class:`ForestModel`: what it pickles (its buffers are remade).
_MODEL_FIELDS = frozenset(
    (
        *NODE_ARRAY_NAMES,
        "leaf_actions",
        "leaf_gamma",
        "feature_dim",
        "tasks",
        "target",
        "features",
        "meta",
        "base_weight",
        "base_bias",
    )
)

_MODEL_SHAPES: dict[str, ShapeSpec] = {
    "node_feature": ("n_nodes",),
    "node_threshold": ("n_nodes",),
    "node_left": ("n_nodes",),
    "node_right": ("n_nodes",),
    "node_leaf": ("n_nodes",),
    "roots": ("K",),
    "leaf_actions": ("T", "L", "A"),
    "leaf_gamma": ("L",),
}


#: Optional members of a forest model file: the linear base map (``policy`` "ridge+forest"
#: or "ridge"); shapes are checked by :func:`_check_structure`.
_BASE_ARRAYS = ("base_weight", "base_bias")


@dataclass(frozen=True)
class ForestTrainParams:
    """Training parameters of :func:`train_forest` (paper defaults where it gives them)."""

    n_trees: int = param(DEFAULT_N_TREES, "K, the number of decision trees", ge=1, le=1000)
    max_depth: int = param(DEFAULT_MAX_DEPTH, "maximum depth of a tree", ge=1, le=64)
    min_impurity_decrease: float = param(
        PAPER_MIN_IMPURITY_DECREASE,
        "stop splitting when the weighted entropy decrease is below this (paper: 1e-4) [bits]",
        ge=0.0,
    )
    max_features: MaxFeatures = param(
        "sqrt", "features tried per split: 'sqrt' (√D), 'log2' or 'all'"
    )
    max_samples: float = param(
        1.0, "bootstrap sample of each tree as a fraction of the dataset", gt=0.0, le=1.0
    )
    theta: float = param(PAPER_THETA, "θ, L1 weight on the leaf confidences (paper: 1e-5)", ge=0.0)
    bandwidth: float = param(
        0.0, "mean-shift bandwidth on the expert actions; 0 = estimated from the data [m]", ge=0.0
    )
    #: Not in the paper. scikit-learn's default 0.3 gave 2 classes (6 levels, mean action
    #: error 2.1e-3 m²) on the benchmark's continuous 6-D actions; 0.05 gives about 20
    #: classes and 1e-4 m² with trees of depth 10 (measured, tools/bench_forest.py data).
    bandwidth_quantile: float = param(
        DEFAULT_BANDWIDTH_QUANTILE,
        "quantile of the nearest-neighbour distances that sets the mean-shift bandwidth",
        gt=0.0,
        le=1.0,
    )
    max_iter: int = param(200, "L-BFGS-B iteration limit of the leaf fit", ge=0)
    seed: int = param(0, "seed of the bootstrap, the split features and the bandwidth", ge=0)
    #: Not in the paper (issue 13). "forest" is the paper's policy. A piecewise-constant
    #: forest generalises slowly to new hand configurations, while a linear map reads the
    #: hands from HOW to about a centimetre (tools/forest_oracle.py: 10.2 mm against the
    #: forest's 30.2 mm on expert frames), so "ridge+forest" fits a ridge map HOW → r* first
    #: and grows the forest on its residual (mean-shift labels, trees and the paper's
    #: γ-weighted leaves all on r* − ridge(s)); π(s) = ridge(s) + forest(s). "ridge" is the
    #: map alone (one single-leaf tree holding the mean residual): the row that says whether
    #: the forest adds anything.
    policy: PolicyForm = param(
        "forest",
        "form of π(s): 'forest' (paper), 'ridge+forest' (ridge map + forest on its residual) "
        "or 'ridge' (the ridge map alone)",
    )

    #: Not in the paper (issue 13). Which rows fit a multi-task model's ridge map for task
    #: k: "all" labels every DAgger sample with task k's expert, including the states the
    #: *other* tasks' policies led the cloth into; "own" uses only the samples of task k's
    #: own episodes, the distribution task k's policy visits (DAgger's on-policy data). A
    #: linear map fitted on all three tasks' states must compromise between them (measured:
    #: the 3-task map's error on straight was 1.89x the single-task map's with "all").
    #: Ignored for one task and for the trees (leaves stay shared, as in the paper).
    #: Default "own", chosen on tuning evaluation seed 7 (3-task ridge, 5 iterations, 50-sample
    #: episodes): straight 2.04 % against 4.46 % with "all", bent 2.29 % against 2.45 %.
    multitask_rows: MultitaskRows = param(
        "own",
        "rows that fit task k's ridge map in a multi-task model: 'own' (the samples of task "
        "k's episodes) or 'all' (every sample, labelled by task k's expert)",
    )

    def __post_init__(self) -> None:
        if self.multitask_rows not in MULTITASK_ROWS:
            raise ValueError(
                f"multitask_rows: must be one of {', '.join(repr(x) for x in MULTITASK_ROWS)} "
                f"(got {self.multitask_rows!r})"
            )
        if self.policy not in POLICY_FORMS:
            raise ValueError(
                f"policy: must be one of {', '.join(repr(x) for x in POLICY_FORMS)} "
                f"(got {self.policy!r})"
            )


@dataclass(frozen=True)
class LeafFit:
    """Result of :func:`optimise_leaves`.

    Attributes:
        actions: optimised leaf actions, shape ``(L, C)``.
        gamma: optimised confidences, shape ``(L,)``, within ``[GAMMA_MIN, GAMMA_MAX]``.
        closed_form: the unweighted least-squares start ``A₀``, shape ``(L, C)``.
        objective_start: ``f`` at ``(A₀, γ = 1)``.
        objective: ``f`` at the result (never above ``objective_start``).
        iterations: L-BFGS-B iterations.
        converged: L-BFGS-B reported convergence (False also when it hit ``max_iter``).
        message: L-BFGS-B's message.
    """

    actions: np.ndarray
    gamma: np.ndarray
    closed_form: np.ndarray
    objective_start: float
    objective: float
    iterations: int
    converged: bool
    message: str


def mean_shift_labels(
    actions: np.ndarray,
    *,
    bandwidth: float = 0.0,
    quantile: float = DEFAULT_BANDWIDTH_QUANTILE,
    seed: int = 0,
) -> np.ndarray:
    """Class labels of the expert actions (N × C) by mean-shift; shape ``(N,)`` int64.

    Clustering runs on the distinct action rows (identical actions always share a label).
    ``bandwidth = 0`` estimates it from those rows (``estimate_bandwidth`` with ``quantile``);
    when that estimate is (numerically) 0 (few distinct actions: the quantile falls on a
    point's distance to itself) every distinct action is its own class, and a single
    distinct action gives one class.
    """
    from sklearn.cluster import MeanShift, estimate_bandwidth

    Y = np.asarray(actions, dtype=np.float64)
    if Y.ndim != 2 or Y.shape[0] < 1:
        raise ValueError(f"actions: expected shape (N, C) with N >= 1, got {Y.shape}")
    U, inverse = np.unique(Y, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    if U.shape[0] == 1:
        return np.zeros(Y.shape[0], dtype=np.int64)
    bw = float(bandwidth)
    if bw <= 0.0:
        bw = float(
            estimate_bandwidth(
                U, quantile=quantile, n_samples=min(U.shape[0], 1000), random_state=seed
            )
        )
    # estimate_bandwidth returns rounding noise (~1e-9 of the spread) rather than 0 then.
    if not bw > 1e-6 * float(np.ptp(U, axis=0).max()):
        return inverse.astype(np.int64)
    ms = MeanShift(bandwidth=bw, bin_seeding=U.shape[0] > 1000, cluster_all=True)
    unique_labels = np.asarray(ms.fit_predict(U), dtype=np.int64)
    return unique_labels[inverse]


@dataclass(frozen=True)
class RidgeMap:
    """A linear map ``x ↦ x·W + b`` fitted by :func:`fit_ridge_map`.

    Attributes:
        weight: ``(D, C)``, already divided by the features' training scale (so it applies
            to raw features) [target units per feature unit].
        bias: ``(C,)`` [target units].
        lam: the chosen penalty λ on the standardised features.
        lam_relative: λ over the largest squared singular value of those features.
        cv_rms: root-mean-square held-out error of each grid value (same order as
            :data:`RIDGE_LAMBDA_GRID`) [target units].
    """

    weight: np.ndarray
    bias: np.ndarray
    lam: float
    lam_relative: float
    cv_rms: tuple[float, ...]

    def predict(self, X: np.ndarray) -> np.ndarray:
        return np.asarray(X, dtype=np.float64) @ self.weight + self.bias


def _ridge_solutions(Xs: np.ndarray, Yc: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """SVD pieces of ridge on centred ``Xs`` (N, D), ``Yc`` (N, C): returns ``(Vt, s, UtY)``
    so that the coefficients for λ are ``Vtᵀ · diag(s / (s² + λ)) · UtY``."""
    U, sv, Vt = np.linalg.svd(Xs, full_matrices=False)
    return Vt, sv, U.T @ Yc


def fit_ridge_map(X: np.ndarray, Y: np.ndarray, *, folds: int = RIDGE_CV_FOLDS) -> RidgeMap:
    """Ridge regression ``Y ≈ X·W + b`` with λ chosen by contiguous-block cross-validation.

    The features are standardised with the training mean and standard deviation (a scale
    below a tenth of the median scale is floored there: a HOW bin that hardly varied in
    training would otherwise amplify any change on a new frame), the penalty is chosen from
    :data:`RIDGE_LAMBDA_GRID` (relative to the largest squared singular value, so the grid
    is scale-free) by the least squared error over ``folds`` *contiguous* blocks of rows,
    and the map is refitted on all rows. Contiguous, not random, folds: DAgger's samples
    arrive in episode order, 0.33 s apart, so neighbours are near-duplicates and a random
    split would reward an under-regularised map; a block holds out whole episodes (for 500
    samples per iteration and 5 folds, one iteration's worth). Training rows only: nothing
    here sees the evaluation problems.
    """
    X = np.asarray(X, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64)
    if X.ndim != 2 or Y.ndim != 2 or X.shape[0] != Y.shape[0] or X.shape[0] < 2:
        raise ValueError(f"X, Y: expected (N, D) and (N, C) with N >= 2, got {X.shape}, {Y.shape}")
    N = X.shape[0]
    k = max(2, min(int(folds), N))
    mu = X.mean(axis=0)
    sd = X.std(axis=0)
    sd = np.maximum(sd, 0.1 * float(np.median(sd)) + 1e-12)
    Xs = (X - mu) / sd
    y_mu = Y.mean(axis=0)
    Vt, sv, UtY = _ridge_solutions(Xs, Y - y_mu)
    smax2 = float(sv[0] ** 2) if sv.size and sv[0] > 0 else 1.0
    grid = np.asarray(RIDGE_LAMBDA_GRID) * smax2
    sse = np.zeros(grid.size)
    bounds = np.linspace(0, N, k + 1).astype(int)
    for f in range(k):
        test = np.zeros(N, dtype=bool)
        test[bounds[f] : bounds[f + 1]] = True
        if test.all() or not test.any():
            continue
        Xtr, Ytr = Xs[~test], Y[~test]
        xm, ym = Xtr.mean(axis=0), Ytr.mean(axis=0)
        Vf, sf, UYf = _ridge_solutions(Xtr - xm, Ytr - ym)
        Zte = (Xs[test] - xm) @ Vf.T  # (n_test, r)
        for g, lam in enumerate(grid):
            P = Zte @ ((sf / (sf**2 + lam))[:, None] * UYf) + ym
            sse[g] += float(np.sum((P - Y[test]) ** 2))
    best = int(np.argmin(sse))
    lam = float(grid[best])
    coef = Vt.T @ ((sv / (sv**2 + lam))[:, None] * UtY)  # (D, C) on standardised features
    weight = coef / sd[:, None]
    bias = y_mu - mu @ weight
    return RidgeMap(
        weight=weight,
        bias=bias,
        lam=lam,
        lam_relative=float(RIDGE_LAMBDA_GRID[best]),
        cv_rms=tuple(float(np.sqrt(x / Y.size)) for x in sse),
    )


def own_row_mask(
    shape: tuple[int, ...], rows: str, row_task: np.ndarray | None
) -> np.ndarray | None:
    """``(N, T)``: True where row i is one of task k's own rows (a task with fewer than two
    own rows owns them all); None when every row fits every task (``rows == "all"``, one
    task, or no ``row_task``)."""
    T, N, _ = shape
    if rows != "own" or T == 1 or row_task is None:
        return None
    k_of = np.asarray(row_task)
    if k_of.shape != (N,) or not np.all((k_of >= 0) & (k_of < T)):
        raise ValueError(f"row_task: expected ({N},) task indices in [0, {T}), got {k_of.shape}")
    own = k_of[:, None] == np.arange(T)[None, :]
    own[:, own.sum(axis=0) < 2] = True
    return own


def _fit_task_ridge(X: np.ndarray, Yt: np.ndarray, own: np.ndarray | None) -> RidgeMap:
    """The ridge map of :func:`train_forest` for ``Yt`` ``(T, N, A)``, tasks side by side in
    its columns: one fit on every row (``own`` None), or one fit per task on its own rows
    (``own`` from :func:`own_row_mask`). The per-task fits' ``lam``/``lam_relative`` are
    their geometric means, ``cv_rms`` the root of the mean of their squares."""
    if own is None:
        return fit_ridge_map(X, np.concatenate(list(Yt), axis=1))
    fits = [fit_ridge_map(X[own[:, k]], Yt[k][own[:, k]]) for k in range(Yt.shape[0])]
    cv = np.array([f.cv_rms for f in fits])
    return RidgeMap(
        weight=np.concatenate([f.weight for f in fits], axis=1),
        bias=np.concatenate([f.bias for f in fits]),
        lam=float(np.exp(np.mean([np.log(f.lam) for f in fits]))),
        lam_relative=float(np.exp(np.mean([np.log(f.lam_relative) for f in fits]))),
        cv_rms=tuple(float(x) for x in np.sqrt(np.mean(cv**2, axis=0))),
    )


def _indicator(
    leaves: np.ndarray, n_leaves: int, value: float | np.ndarray
) -> scipy.sparse.csr_matrix:
    """CSR ``N × L`` with ``value`` (a scalar, or ``(N, K)`` per entry) at (i, leaves[i, k]);
    one entry per (sample, tree)."""
    N, K = leaves.shape
    data = np.broadcast_to(np.asarray(value, dtype=np.float64), (N, K)).ravel().copy()
    return scipy.sparse.csr_matrix(
        (data, leaves.ravel().copy(), np.arange(0, N * K + 1, K)), shape=(N, n_leaves)
    )


def _check_fit_inputs(leaves: np.ndarray, targets: np.ndarray, n_leaves: int) -> None:
    if leaves.ndim != 2 or leaves.shape[0] < 1 or leaves.shape[1] < 1:
        raise ValueError(f"leaves: expected shape (N, K), got {leaves.shape}")
    if targets.ndim != 2 or targets.shape[0] != leaves.shape[0]:
        raise ValueError(f"targets: expected shape ({leaves.shape[0]}, C), got {targets.shape}")
    if leaves.min() < 0 or leaves.max() >= n_leaves:
        raise ValueError(f"leaves: indices must lie in [0, {n_leaves})")
    if not np.all(np.isfinite(targets)):
        raise ValueError("targets: must be finite")


def closed_form_leaf_actions(leaves: np.ndarray, targets: np.ndarray, n_leaves: int) -> np.ndarray:
    """The unweighted (all γ = 1) least-squares leaf actions closest to the leaf means.

    Args:
        leaves: ``(N, K)`` global leaf index reached by each sample in each tree.
        targets: ``(N, C)`` expert actions.
        n_leaves: ``L``, the number of leaves over all trees.

    Returns ``(L, C)``; see the module docstring for the derivation. A leaf that no sample
    reaches gets the mean action.
    """
    J = np.asarray(leaves, dtype=np.int64)
    Y = np.asarray(targets, dtype=np.float64)
    _check_fit_inputs(J, Y, n_leaves)
    K = J.shape[1]
    ind = _indicator(J, n_leaves, 1.0)
    counts = np.bincount(J.ravel(), minlength=n_leaves).astype(np.float64)
    sums = np.asarray(ind.T @ Y)
    means = np.empty_like(sums)
    hit = counts > 0
    means[hit] = sums[hit] / counts[hit, None]
    means[~hit] = Y.mean(axis=0)
    if K == 1:
        return means  # one tree: the leaf means are the exact least-squares solution
    return _least_squares_closest(J, Y, n_leaves, np.full(J.shape, 1.0 / K), means)


def _least_squares_closest(
    J: np.ndarray, Y: np.ndarray, n_leaves: int, weights: np.ndarray, start: np.ndarray
) -> np.ndarray:
    """The minimiser of ``Σ_i ‖Y_i − Σ_k w_ik A[J_ik]‖²`` closest to ``start`` (L, C).

    ``weights`` (N, K) are the per-sample tree weights (``1/K`` unweighted, ``γ/W`` for
    fixed confidences). Solved as ``start + Δ`` with ``Δ`` the minimum-norm least-squares
    correction, which LSQR from zero converges to.
    """
    B = _indicator(J, n_leaves, weights)
    resid = Y - np.asarray(B @ start)
    scale = float(np.abs(Y).max()) if Y.size else 0.0
    if scale == 0.0 or float(np.abs(resid).max()) <= 1e-14 * scale:
        return start.copy()
    out = start.copy()
    for c in range(Y.shape[1]):
        delta = lsqr(B, resid[:, c], atol=1e-14, btol=1e-14, iter_lim=10 * n_leaves + 2000)[0]
        out[:, c] += delta
    return out


def leaf_objective(
    z: np.ndarray, leaves: np.ndarray, targets: np.ndarray, n_leaves: int, theta: float
) -> tuple[float, np.ndarray]:
    """The paper's objective ``f`` and its gradient at ``z = [A.ravel(), γ]``.

    ``A`` is ``(L, C)`` row-major, ``γ`` is ``(L,)``. Used by :func:`optimise_leaves` and by
    the gradient test. See the module docstring for the formulas.
    """
    J = leaves
    Y = targets
    L = n_leaves
    C = Y.shape[1]
    A = z[: L * C].reshape(L, C)
    gam = z[L * C :]
    G = gam[J]  # (N, K) confidences of the leaves reached
    W = G.sum(axis=1)  # (N,)
    AJ = A[J]  # (N, K, C)
    P = np.einsum("nk,nkc->nc", G, AJ) / W[:, None]
    E = P - Y
    f = float(np.einsum("nc,nc->", E, E)) + theta * float(gam.sum())
    Gw = G / W[:, None]
    gA = np.zeros((L, C))
    flat = J.ravel()
    for c in range(C):
        gA[:, c] = np.bincount(flat, weights=(Gw * E[:, c, None]).ravel(), minlength=L)
    gA *= 2.0
    dots = np.einsum("nkc,nc->nk", AJ, E) - np.einsum("nc,nc->n", E, P)[:, None]
    gg = 2.0 * np.bincount(flat, weights=(dots / W[:, None]).ravel(), minlength=L) + theta
    return f, np.concatenate([gA.ravel(), gg])


def optimise_leaves(
    leaves: np.ndarray,
    targets: np.ndarray,
    n_leaves: int,
    *,
    theta: float = PAPER_THETA,
    max_iter: int = 200,
) -> LeafFit:
    """Leaf actions and confidences minimising the paper's objective by L-BFGS-B.

    Args:
        leaves: ``(N, K)`` global leaf index of each sample in each tree.
        targets: ``(N, C)`` expert actions (all tasks side by side for multi-task).
        n_leaves: ``L``.
        theta: L1 weight θ on the confidences.
        max_iter: L-BFGS-B iteration limit (0: return the closed-form start with γ = 1).

    Starts from :func:`closed_form_leaf_actions` with every ``γ = 1``. The objective is
    divided by its starting value inside the solver (same minimiser), because L-BFGS-B's
    relative stopping test is floored at 1 and the raw sums are often far below 1 in [m²].
    """
    J = np.asarray(leaves, dtype=np.int64)
    Y = np.asarray(targets, dtype=np.float64)
    _check_fit_inputs(J, Y, n_leaves)
    if not (theta >= 0.0 and math.isfinite(theta)):
        raise ValueError(f"theta: must be >= 0 (got {theta})")
    L, C = int(n_leaves), Y.shape[1]
    A0 = closed_form_leaf_actions(J, Y, L)
    z0 = np.concatenate([A0.ravel(), np.full(L, GAMMA_MAX)])
    f0, _ = leaf_objective(z0, J, Y, L, theta)
    if max_iter == 0 or f0 == 0.0:
        return LeafFit(A0.copy(), np.full(L, GAMMA_MAX), A0, f0, f0, 0, True, "not run")
    scale = 1.0 / f0

    def fun(z: np.ndarray) -> tuple[float, np.ndarray]:
        f, g = leaf_objective(z, J, Y, L, theta)
        return f * scale, g * scale

    lb = np.concatenate([np.full(L * C, -np.inf), np.full(L, GAMMA_MIN)])
    ub = np.concatenate([np.full(L * C, np.inf), np.full(L, GAMMA_MAX)])
    res = minimize(
        fun,
        z0,
        jac=True,
        method="L-BFGS-B",
        bounds=Bounds(lb, ub),
        options={"maxiter": int(max_iter), "ftol": 1e-13, "gtol": 1e-10, "maxcor": 20},
    )
    z = np.asarray(res.x, dtype=np.float64)
    gamma = np.clip(z[L * C :], GAMMA_MIN, GAMMA_MAX)
    z[L * C :] = gamma
    f, _ = leaf_objective(z, J, Y, L, theta)
    # Polish: for the final confidences the actions are a linear least-squares problem.
    # Its solution closest to the closed form A₀ fits at least as well as the solver's
    # actions and drops the drift L-BFGS-B makes along the directions that change no
    # prediction (see the module docstring), so pure leaves keep their exact actions.
    G = gamma[J]
    polished = _least_squares_closest(J, Y, L, G / G.sum(axis=1)[:, None], A0)
    zp = np.concatenate([polished.ravel(), gamma])
    fp, _ = leaf_objective(zp, J, Y, L, theta)
    if fp <= f:
        z, f = zp, fp
    if not (f <= f0 and np.all(np.isfinite(z))):
        z, f = z0, f0  # never return something worse than the closed form
    return LeafFit(
        actions=z[: L * C].reshape(L, C).copy(),
        gamma=z[L * C :].copy(),
        closed_form=A0,
        objective_start=float(f0),
        objective=float(f),
        iterations=int(res.nit),
        converged=bool(res.success),
        message=str(res.message),
    )


class ForestModel:
    """A trained random-forest policy: flat trees plus leaf actions and confidences.

    Build with :func:`train_forest` or :meth:`load`. Arrays (also the model file's members):

    - ``node_feature`` (n_nodes,) int32: split feature of each node (0 on leaves);
    - ``node_threshold`` (n_nodes,) float64: go left when ``float32(x[f]) <= threshold``;
    - ``node_left``, ``node_right`` (n_nodes,) int32: global child indices (a leaf: itself);
    - ``node_leaf`` (n_nodes,) int32: global leaf index of a leaf node, −1 for a split;
    - ``roots`` (K,) int32: root node of each tree;
    - ``leaf_actions`` (T, L, A) float64: action of each leaf per task [m];
    - ``leaf_gamma`` (L,) float64: confidence of each leaf in ``[0.01, 1]``;
    - optional ``base_weight`` (T, D, A) and ``base_bias`` (T, A) float64: a linear base map
      per task (``policy = "ridge+forest"`` or ``"ridge"``); the policy is then
      ``x·W_t + b_t`` plus the forest's (residual) action. Absent (None): the paper's
      forest alone. Model files written before the base map existed have neither and load
      as before.

    ``predict`` runs at the control rate and allocates nothing: its buffers are made here.
    Not thread-safe (one set of buffers); one model per controller.
    """

    def __init__(
        self,
        *,
        node_feature: np.ndarray,
        node_threshold: np.ndarray,
        node_left: np.ndarray,
        node_right: np.ndarray,
        node_leaf: np.ndarray,
        roots: np.ndarray,
        leaf_actions: np.ndarray,
        leaf_gamma: np.ndarray,
        feature_dim: int,
        tasks: Sequence[str],
        target: TargetKind,
        features: str = "",
        meta: Mapping[str, Any] | None = None,
        base_weight: np.ndarray | None = None,
        base_bias: np.ndarray | None = None,
    ) -> None:
        if (base_weight is None) != (base_bias is None):
            raise ValueError("base_weight, base_bias: give both or neither")
        self.base_weight = (
            None if base_weight is None else np.ascontiguousarray(base_weight, dtype=np.float64)
        )
        self.base_bias = (
            None if base_bias is None else np.ascontiguousarray(base_bias, dtype=np.float64)
        )
        self.node_feature = np.ascontiguousarray(node_feature, dtype=np.int32)
        self.node_threshold = np.ascontiguousarray(node_threshold, dtype=np.float64)
        self.node_left = np.ascontiguousarray(node_left, dtype=np.int32)
        self.node_right = np.ascontiguousarray(node_right, dtype=np.int32)
        self.node_leaf = np.ascontiguousarray(node_leaf, dtype=np.int32)
        self.roots = np.ascontiguousarray(roots, dtype=np.int32)
        self.leaf_actions = np.ascontiguousarray(leaf_actions, dtype=np.float64)
        self.leaf_gamma = np.ascontiguousarray(leaf_gamma, dtype=np.float64)
        self.feature_dim = int(feature_dim)
        self.tasks = tuple(str(t) for t in tasks)
        self.target: TargetKind = target
        self.features = str(features)
        self.meta: dict[str, Any] = dict(meta or {})
        self.depth = _check_structure(self)
        T, L, A = self.leaf_actions.shape
        self.n_trees = int(self.roots.shape[0])
        self.n_leaves = int(L)
        self.action_dim = int(A)
        # Per-call buffers (preallocated: predict runs in the control loop).
        K = self.n_trees
        self._x32 = np.empty(self.feature_dim, dtype=np.float32)
        self._x64 = np.empty(self.feature_dim, dtype=np.float64)
        self._nodes = np.empty(K, dtype=np.int32)
        self._f = np.empty(K, dtype=np.int32)
        self._xv = np.empty(K, dtype=np.float64)
        self._thr = np.empty(K, dtype=np.float64)
        self._go = np.empty(K, dtype=bool)
        self._child = np.empty(K, dtype=np.int32)
        self._left = np.empty(K, dtype=np.int32)
        self._task_actions = [self.leaf_actions[i] for i in range(T)]
        self._leaves = np.empty(K, dtype=np.int32)
        self._w = np.empty(K, dtype=np.float64)
        self._acts = np.empty((K, A), dtype=np.float64)
        self._base = np.empty(A, dtype=np.float64)

    def __getstate__(self) -> dict[str, Any]:
        """The model without its per-call buffers (pickled to worker processes)."""
        return {k: v for k, v in self.__dict__.items() if k in _MODEL_FIELDS}

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Rebuilt through ``__init__``: fresh, writable buffers. Ray hands a worker
        read-only arrays (zero-copy from its object store), and ``apply`` writes into the
        buffers, so buffers pickled with the model failed there."""
        self.__init__(**state)  # type: ignore[misc]

    @property
    def n_tasks(self) -> int:
        return int(self.leaf_actions.shape[0])

    def task_index(self, task: str | None) -> int:
        """Index of ``task`` (None: the first task); ValueError listing the tasks if unknown."""
        if task is None or task == "":
            return 0
        try:
            return self.tasks.index(task)
        except ValueError:
            raise ValueError(
                f"task: unknown task {task!r} (model tasks: {', '.join(self.tasks)})"
            ) from None

    def apply(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Global leaf index reached in each tree by the feature vector ``x`` (D,); (K,) int32.

        Allocation-free when ``out`` is given. ``x`` must be a finite float vector of the
        model's dimension (:meth:`predict`'s callers validate it with ``check_vector``).
        """
        np.copyto(self._x32, x, casting="same_kind")
        # Compare in float64 against the float32-rounded input, as scikit-learn does.
        np.copyto(self._x64, self._x32)
        nodes, other = self._nodes, self._child
        np.copyto(nodes, self.roots)
        f, xv, thr, go, left = self._f, self._xv, self._thr, self._go, self._left
        # mode="clip": no bounds check and no buffering (indices were validated at load).
        for _ in range(self.depth):
            np.take(self.node_feature, nodes, out=f, mode="clip")
            np.take(self._x64, f, out=xv, mode="clip")
            np.take(self.node_threshold, nodes, out=thr, mode="clip")
            np.less_equal(xv, thr, out=go)
            np.take(self.node_left, nodes, out=left, mode="clip")
            np.take(self.node_right, nodes, out=other, mode="clip")
            np.copyto(other, left, where=go)
            nodes, other = other, nodes
        leaves = self._leaves if out is None else out
        np.take(self.node_leaf, nodes, out=leaves, mode="clip")
        return leaves

    def predict(self, x: np.ndarray, task: int = 0, out: np.ndarray | None = None) -> np.ndarray:
        """The policy's action ``π(x)`` for task index ``task``; (A,) [m].

        Allocation-free when ``out`` (A,) float64 is given. Runs at the control rate.
        """
        leaves = self.apply(x)
        w = self._w
        np.take(self.leaf_gamma, leaves, out=w, mode="clip")
        np.take(self._task_actions[task], leaves, axis=0, out=self._acts, mode="clip")
        res = np.empty(self.action_dim) if out is None else out
        np.dot(w, self._acts, out=res)
        res /= float(w.sum())
        if self.base_weight is not None and self.base_bias is not None:
            # The base map on the same float32-rounded input the trees compared (apply
            # left it in _x64), so predict and predict_batch agree.
            np.dot(self._x64, self.base_weight[task], out=self._base)
            res += self._base
            res += self.base_bias[task]
        return res

    def apply_batch(self, X: np.ndarray) -> np.ndarray:
        """Leaf indices for a batch ``X`` (N, D); (N, K) int64. For training and evaluation."""
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.feature_dim:
            raise ValueError(f"X: expected shape (N, {self.feature_dim}), got {X.shape}")
        X64 = X.astype(np.float32).astype(np.float64)
        nodes = np.broadcast_to(self.roots, (X.shape[0], self.n_trees)).copy()
        rows = np.arange(X.shape[0])[:, None]
        for _ in range(self.depth):
            go = X64[rows, self.node_feature[nodes]] <= self.node_threshold[nodes]
            nodes = np.where(go, self.node_left[nodes], self.node_right[nodes])
        return self.node_leaf[nodes].astype(np.int64)

    def predict_batch(self, X: np.ndarray, task: int = 0) -> np.ndarray:
        """Actions for a batch ``X`` (N, D); (N, A)."""
        J = self.apply_batch(X)
        G = self.leaf_gamma[J]
        P = np.einsum("nk,nka->na", G, self.leaf_actions[task][J]) / G.sum(axis=1)[:, None]
        if self.base_weight is not None and self.base_bias is not None:
            X64 = np.asarray(X, dtype=np.float64).astype(np.float32).astype(np.float64)
            P += X64 @ self.base_weight[task] + self.base_bias[task]
        return P

    @property
    def policy(self) -> str:
        """The form of the policy: ``"forest"`` without a base map, else the training's
        ``"ridge+forest"`` or ``"ridge"``."""
        if self.base_weight is None:
            return "forest"
        p = self.meta.get("params", {})
        form = p.get("policy") if isinstance(p, dict) else None
        return str(form) if form in POLICY_FORMS else "ridge+forest"

    def save(self, path: str | Path) -> Path:
        """Write the model atomically to ``path`` (kind ``"forest"``); return the path."""
        meta = dict(self.meta)
        meta.update(
            {
                "tasks": list(self.tasks),
                "feature_dim": self.feature_dim,
                "action_dim": self.action_dim,
                "target": self.target,
                "features": self.features,
                "depth": self.depth,
            }
        )
        arrays: dict[str, np.ndarray] = {
            "node_feature": self.node_feature,
            "node_threshold": self.node_threshold,
            "node_left": self.node_left,
            "node_right": self.node_right,
            "node_leaf": self.node_leaf,
            "roots": self.roots,
            "leaf_actions": self.leaf_actions,
            "leaf_gamma": self.leaf_gamma,
        }
        if self.base_weight is not None and self.base_bias is not None:
            arrays["base_weight"] = self.base_weight
            arrays["base_bias"] = self.base_bias
        return write_model_file(path, "forest", arrays, meta)

    @classmethod
    def load(cls, path: str | Path) -> ForestModel:
        """Read a model written by :meth:`save`; :class:`ModelFileError` with the reason if not."""
        mf = read_model_file(path, "forest", _MODEL_SHAPES, optional=_BASE_ARRAYS)
        m = mf.meta
        p = str(path)
        for key in ("tasks", "feature_dim", "action_dim", "target"):
            if key not in m:
                raise ModelFileError(p, f"metadata lacks {key!r}")
        tasks = m["tasks"]
        if not (isinstance(tasks, list) and all(isinstance(t, str) for t in tasks)):
            raise ModelFileError(p, "metadata 'tasks' is not a list of names")
        T, _, A = mf.arrays["leaf_actions"].shape
        if len(tasks) != T or len(set(tasks)) != T:
            raise ModelFileError(p, f"metadata names {len(tasks)} tasks, the arrays hold {T}")
        if m["action_dim"] != A:
            raise ModelFileError(p, f"metadata action_dim {m['action_dim']} != arrays' {A}")
        if m["target"] not in ("absolute", "displacement"):
            raise ModelFileError(p, f"metadata target {m['target']!r} is not a target kind")
        fd = m["feature_dim"]
        if not (isinstance(fd, int) and fd >= 1):
            raise ModelFileError(p, f"metadata feature_dim {fd!r} is not a positive integer")
        for key in ("node_feature", "node_left", "node_right", "node_leaf", "roots"):
            if mf.arrays[key].dtype.kind not in "iu":
                raise ModelFileError(p, f"array {key!r} is not an integer array")
        reserved = ("tasks", "feature_dim", "action_dim", "target", "features", "depth")
        base = {k: mf.arrays[k] for k in _BASE_ARRAYS if k in mf.arrays}
        if len(base) == 1:
            raise ModelFileError(p, f"array {next(iter(base))!r} without its pair (base map)")
        try:
            return cls(
                **{k: mf.arrays[k] for k in _MODEL_SHAPES},
                **base,
                feature_dim=fd,
                tasks=tasks,
                target=m["target"],
                features=str(m.get("features", "")),
                meta={k: v for k, v in m.items() if k not in reserved},
            )
        except ValueError as exc:
            raise ModelFileError(p, f"inconsistent forest: {exc}") from None


def flatten_sklearn_trees(estimators: Sequence[Any]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Export fitted scikit-learn trees to the flat node arrays of :class:`ForestModel`.

    Returns the node arrays (``node_feature`` … ``roots``) and ``offsets``: the global index of
    each tree's node 0, so that a tree-local node ``j`` of tree ``k`` is ``offsets[k] + j``.
    Leaves are numbered in tree order, then in node order within a tree.
    """
    feats, thrs, lefts, rights, leafs, roots = [], [], [], [], [], []
    node_off = 0
    leaf_off = 0
    offsets = np.empty(len(estimators), dtype=np.int64)
    for k, est in enumerate(estimators):
        t = est.tree_
        n = int(t.node_count)
        left = np.asarray(t.children_left, dtype=np.int64)
        right = np.asarray(t.children_right, dtype=np.int64)
        is_leaf = left < 0
        idx = np.arange(n)
        n_leaf = int(is_leaf.sum())
        feats.append(np.where(is_leaf, 0, np.asarray(t.feature, dtype=np.int64)))
        thrs.append(np.where(is_leaf, _LEAF_THRESHOLD, np.asarray(t.threshold, dtype=np.float64)))
        lefts.append(np.where(is_leaf, idx, left) + node_off)
        rights.append(np.where(is_leaf, idx, right) + node_off)
        leaf_index = np.full(n, -1, dtype=np.int64)
        leaf_index[is_leaf] = leaf_off + np.arange(n_leaf)
        leafs.append(leaf_index)
        roots.append(node_off)
        offsets[k] = node_off
        node_off += n
        leaf_off += n_leaf
    arrays = {
        "node_feature": np.concatenate(feats).astype(np.int32),
        "node_threshold": np.concatenate(thrs),
        "node_left": np.concatenate(lefts).astype(np.int32),
        "node_right": np.concatenate(rights).astype(np.int32),
        "node_leaf": np.concatenate(leafs).astype(np.int32),
        "roots": np.asarray(roots, dtype=np.int32),
    }
    return arrays, offsets


def _check_structure(m: ForestModel) -> int:
    """Validate the flat trees and return the depth (longest root-to-leaf path).

    Raises ValueError for out-of-range indices, a node reachable twice or unreachable, a
    cycle, leaf bookkeeping that does not match the leaf arrays, or confidences out of bounds.
    """
    n = m.node_feature.shape[0]
    for name in ("node_threshold", "node_left", "node_right", "node_leaf"):
        if getattr(m, name).shape != (n,):
            raise ValueError(f"{name}: expected shape ({n},), got {getattr(m, name).shape}")
    if m.leaf_actions.ndim != 3 or min(m.leaf_actions.shape) < 1:
        raise ValueError(f"leaf_actions: expected shape (T, L, A), got {m.leaf_actions.shape}")
    T, L, _ = m.leaf_actions.shape
    if m.leaf_gamma.shape != (L,):
        raise ValueError(f"leaf_gamma: expected shape ({L},), got {m.leaf_gamma.shape}")
    if len(m.tasks) != T:
        raise ValueError(f"tasks: {len(m.tasks)} names for {T} tasks of leaf actions")
    if m.feature_dim < 1:
        raise ValueError(f"feature_dim: must be >= 1 (got {m.feature_dim})")
    if m.target not in ("absolute", "displacement"):
        raise ValueError(f"target: must be 'absolute' or 'displacement' (got {m.target!r})")
    if m.roots.ndim != 1 or m.roots.size < 1:
        raise ValueError("roots: need at least one tree")
    for name in ("node_left", "node_right", "roots"):
        a = getattr(m, name)
        if a.size and (a.min() < 0 or a.max() >= n):
            raise ValueError(f"{name}: node indices must lie in [0, {n})")
    if n == 0:
        raise ValueError("node arrays are empty")
    is_leaf = m.node_leaf >= 0
    if m.node_leaf.min() < -1 or m.node_leaf.max() >= L:
        raise ValueError(f"node_leaf: must lie in [-1, {L})")
    if not np.array_equal(np.sort(m.node_leaf[is_leaf]), np.arange(L)):
        raise ValueError(f"node_leaf: the leaves must be numbered 0..{L - 1} once each")
    idx = np.arange(n)
    if not (np.array_equal(m.node_left[is_leaf], idx[is_leaf])) or not np.array_equal(
        m.node_right[is_leaf], idx[is_leaf]
    ):
        raise ValueError("a leaf node must be its own left and right child")
    split = ~is_leaf
    f = m.node_feature[split]
    if f.size and (f.min() < 0 or f.max() >= m.feature_dim):
        raise ValueError(f"node_feature: split features must lie in [0, {m.feature_dim})")
    if np.any(m.node_threshold[is_leaf] != _LEAF_THRESHOLD):
        raise ValueError("node_threshold: a leaf must carry the always-true threshold")
    if m.base_weight is not None and m.base_bias is not None:
        A = m.leaf_actions.shape[2]
        if m.base_weight.shape != (T, m.feature_dim, A):
            raise ValueError(
                f"base_weight: expected shape ({T}, {m.feature_dim}, {A}), "
                f"got {m.base_weight.shape}"
            )
        if m.base_bias.shape != (T, A):
            raise ValueError(f"base_bias: expected shape ({T}, {A}), got {m.base_bias.shape}")
    if not np.all((m.leaf_gamma >= GAMMA_MIN) & (m.leaf_gamma <= GAMMA_MAX)):
        raise ValueError(f"leaf_gamma: confidences must lie in [{GAMMA_MIN}, {GAMMA_MAX}]")
    # Breadth-first from the roots: every node exactly once, so the trees are disjoint trees.
    seen = np.zeros(n, dtype=bool)
    frontier = m.roots.astype(np.int64)
    if np.unique(frontier).size != frontier.size:
        raise ValueError("roots: a node is the root of two trees")
    depth = 0
    while True:
        if np.any(seen[frontier]):
            raise ValueError("the node graph is not a set of trees (a node is reached twice)")
        seen[frontier] = True
        inner = frontier[~is_leaf[frontier]]
        if inner.size == 0:
            break
        depth += 1
        frontier = np.concatenate([m.node_left[inner], m.node_right[inner]]).astype(np.int64)
        if np.unique(frontier).size != frontier.size:
            raise ValueError("the node graph is not a set of trees (two parents share a child)")
    if not np.all(seen):
        raise ValueError(f"{int((~seen).sum())} nodes are not reachable from any root")
    return depth


def train_forest(
    S: np.ndarray,
    targets: np.ndarray,
    *,
    params: ForestTrainParams | None = None,
    tasks: Sequence[str] = ("task",),
    target: TargetKind = "absolute",
    features: str = "how",
    meta: Mapping[str, Any] | None = None,
    n_jobs: int = 1,
    row_task: np.ndarray | None = None,
) -> ForestModel:
    """Train the random-forest policy on features ``S`` and expert actions ``targets``.

    Args:
        S: ``(N, D)`` feature vectors (HOW features in the paper) [feature units].
        targets: ``(N, A)`` expert actions for one task, or ``(T, N, A)`` for ``T`` tasks
            [m]; ``target`` says whether they are configurations or displacements.
        params: training parameters (defaults: :class:`ForestTrainParams`).
        tasks: one name per task.
        target: ``"absolute"`` (the paper's ``r*``) or ``"displacement"`` (``r* − r``).
        features: the feature spec the ``S`` came from (stored in the model's metadata).
        meta: extra metadata to store (e.g. the DAgger iteration).
        n_jobs: cores that grow the trees (scikit-learn's ``n_jobs``). An execution choice,
            not a model parameter: each tree's random state is drawn from ``params.seed``
            before the trees are spread over the cores, so the model is the same for any
            ``n_jobs``, and it is not stored.
        row_task: ``(N,)`` index of the task whose episode produced each sample (DAgger's
            rollouts). With ``params.multitask_rows == "own"`` and ``T > 1``, task k's ridge
            map is fitted on the rows of task k only (a task with fewer than two such rows
            falls back to all rows). None: every row fits every task.

    Returns the model; ``model.meta["metrics"]`` holds the training figures: leaf count,
    label count, the paper's mean action error ``err`` (mean over samples and action
    coordinates of the squared error) with the closed-form start and after L-BFGS-B, the
    relative error ``Σ‖e‖²/Σ‖r*‖²``, objective values and solver iterations.
    """
    p = ForestTrainParams() if params is None else params
    X = np.asarray(S, dtype=np.float64)
    Yt = np.asarray(targets, dtype=np.float64)
    if X.ndim != 2 or X.shape[0] < 2 or X.shape[1] < 1:
        raise ValueError(f"S: expected shape (N, D) with N >= 2, got {X.shape}")
    if Yt.ndim == 2:
        Yt = Yt[None]
    if Yt.ndim != 3 or Yt.shape[1] != X.shape[0] or Yt.shape[2] < 1:
        raise ValueError(
            f"targets: expected shape ({X.shape[0]}, A) or (T, {X.shape[0]}, A), got "
            f"{np.shape(targets)}"
        )
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(Yt))):
        raise ValueError("S, targets: must be finite")
    T, N, A = Yt.shape
    if len(tasks) != T or len(set(tasks)) != T:
        raise ValueError(f"tasks: need {T} distinct names (got {list(tasks)})")
    if target not in ("absolute", "displacement"):
        raise ValueError(f"target: must be 'absolute' or 'displacement' (got {target!r})")
    Y = np.concatenate(list(Yt), axis=1)  # (N, T·A): tasks side by side
    ridge: RidgeMap | None = None
    base = np.zeros_like(Y)
    own = own_row_mask(Yt.shape, p.multitask_rows, row_task)
    if p.policy != "forest":
        ridge = _fit_task_ridge(X, Yt, own)
        base = ridge.predict(X)
    R = Y - base  # what the trees learn: r* itself, or the ridge map's residual
    if p.policy == "ridge":
        # The map alone: one tree of one leaf, holding the mean residual (zero up to
        # rounding, the map has an intercept).
        nodes_arrays = {
            "node_feature": np.zeros(1, dtype=np.int32),
            "node_threshold": np.full(1, _LEAF_THRESHOLD),
            "node_left": np.zeros(1, dtype=np.int32),
            "node_right": np.zeros(1, dtype=np.int32),
            "node_leaf": np.zeros(1, dtype=np.int32),
            "roots": np.zeros(1, dtype=np.int32),
        }
        J = np.zeros((N, 1), dtype=np.int64)
        n_leaves = 1
        labels = np.zeros(N, dtype=np.int64)
        # With own rows, task k's residual counts on its own rows only: elsewhere it is the
        # map's extrapolation, which the leaf must not shift the map by.
        R_own = R if own is None else np.where(np.repeat(own, A, axis=1), R, 0.0)
        fit = optimise_leaves(J, R_own, 1, theta=p.theta, max_iter=0)
    else:
        nodes_arrays, J, n_leaves, labels, fit = _grow_forest(X, R, p, n_jobs)

    def err(actions: np.ndarray, gamma: np.ndarray) -> tuple[float, float]:
        G = gamma[J]
        P = base + np.einsum("nk,nkc->nc", G, actions[J]) / G.sum(axis=1)[:, None]
        e2 = float(np.sum((P - Y) ** 2))
        ref = float(np.sum(Y**2))
        return e2 / Y.size, (e2 / ref if ref > 0.0 else 0.0)

    err0, rel0 = err(fit.closed_form, np.ones(n_leaves))
    err1, rel1 = err(fit.actions, fit.gamma)
    metrics: dict[str, Any] = {
        "n_samples": int(N),
        "n_labels": int(np.unique(labels).size),
        "n_trees": int(nodes_arrays["roots"].size),
        "n_leaves": n_leaves,
        "err_closed_form": err0,
        "err": err1,
        "relative_err_closed_form": rel0,
        "relative_err": rel1,
        "objective_start": fit.objective_start,
        "objective": fit.objective,
        "lbfgsb_iterations": fit.iterations,
        "lbfgsb_converged": fit.converged,
        "gamma_min": float(fit.gamma.min()),
        "gamma_max": float(fit.gamma.max()),
    }
    if ridge is not None:
        metrics["ridge_lambda"] = ridge.lam
        metrics["ridge_lambda_relative"] = ridge.lam_relative
        metrics["ridge_cv_rms"] = list(ridge.cv_rms)
        metrics["ridge_err"] = float(np.sum((base - Y) ** 2)) / Y.size
    full_meta = dict(meta or {})
    full_meta.update({"seed": p.seed, "params": asdict(p), "metrics": metrics})
    D = X.shape[1]
    return ForestModel(
        **nodes_arrays,
        leaf_actions=fit.actions.reshape(n_leaves, T, A).transpose(1, 0, 2),
        leaf_gamma=fit.gamma,
        feature_dim=D,
        tasks=tasks,
        target=target,
        features=features,
        meta=full_meta,
        base_weight=None if ridge is None else ridge.weight.reshape(D, T, A).transpose(1, 0, 2),
        base_bias=None if ridge is None else ridge.bias.reshape(T, A),
    )


def refit_leaves(
    model: ForestModel,
    S: np.ndarray,
    targets: np.ndarray,
    *,
    params: ForestTrainParams | None = None,
) -> ForestModel:
    """The paper's *precluded* variant: keep ``model``'s trees, re-learn only the leaf
    actions and confidences on ``S`` and ``targets`` (as :func:`train_forest`'s step 3,
    the same objective and L-BFGS-B). DAgger grows the forest in its first iteration and
    then calls this on the aggregated data (``DaggerParams.precluded``), which is the
    variant the paper sets against the integrated one. Only the paper's form (no base map).

    Args:
        model: a trained forest (``policy == "forest"``).
        S: ``(N, D)`` features; targets: ``(N, A)`` or ``(T, N, A)`` expert actions [m].
        params: ``theta`` and ``max_iter`` of the leaf fit (default: the model's).
    """
    if model.base_weight is not None:
        raise ValueError("model: the precluded refit is for the paper's forest (no base map)")
    p = ForestTrainParams() if params is None else params
    X = np.asarray(S, dtype=np.float64)
    Yt = np.asarray(targets, dtype=np.float64)
    if Yt.ndim == 2:
        Yt = Yt[None]
    T, L, A = model.leaf_actions.shape
    if X.ndim != 2 or Yt.shape != (T, X.shape[0], A):
        raise ValueError(
            f"S, targets: expected (N, {model.feature_dim}) and ({T}, N, {A}), got "
            f"{X.shape} and {np.shape(targets)}"
        )
    J = model.apply_batch(X)
    Y = np.concatenate(list(Yt), axis=1)  # (N, T·A), as train_forest
    fit = optimise_leaves(J, Y, L, theta=p.theta, max_iter=p.max_iter)
    G = fit.gamma[J]
    P = np.einsum("nk,nkc->nc", G, fit.actions[J]) / G.sum(axis=1)[:, None]
    e2, ref = float(np.sum((P - Y) ** 2)), float(np.sum(Y**2))
    meta = dict(model.meta)
    metrics = dict(meta.get("metrics", {}))
    metrics.update(
        {
            "n_samples": int(X.shape[0]),
            "err": e2 / Y.size,
            "relative_err": e2 / ref if ref > 0.0 else 0.0,
            "objective_start": fit.objective_start,
            "objective": fit.objective,
            "lbfgsb_iterations": fit.iterations,
            "lbfgsb_converged": fit.converged,
            "precluded_refit": True,
        }
    )
    meta["metrics"] = metrics
    return ForestModel(
        **{k: getattr(model, k) for k in NODE_ARRAY_NAMES},
        leaf_actions=fit.actions.reshape(L, T, A).transpose(1, 0, 2),
        leaf_gamma=fit.gamma,
        feature_dim=model.feature_dim,
        tasks=model.tasks,
        target=model.target,
        features=model.features,
        meta=meta,
    )


def _grow_forest(
    X: np.ndarray, Y: np.ndarray, p: ForestTrainParams, n_jobs: int
) -> tuple[dict[str, np.ndarray], np.ndarray, int, np.ndarray, LeafFit]:
    """The paper's steps 1-3 on features ``X`` and targets ``Y`` (N, C): returns the flat
    node arrays, the training samples' leaves (N, K), the leaf count, the mean-shift labels
    and the leaf fit."""
    from sklearn.ensemble import RandomForestClassifier

    labels = mean_shift_labels(Y, bandwidth=p.bandwidth, quantile=p.bandwidth_quantile, seed=p.seed)
    max_features: str | None = None if p.max_features == "all" else p.max_features
    rf = RandomForestClassifier(
        n_estimators=p.n_trees,
        criterion="entropy",
        max_depth=p.max_depth,
        min_impurity_decrease=p.min_impurity_decrease,
        max_features=max_features,
        bootstrap=True,
        max_samples=None if p.max_samples >= 1.0 else p.max_samples,
        random_state=p.seed,
        n_jobs=int(n_jobs),
    )
    with warnings.catch_warnings():
        # Mean shift on continuous actions gives many classes by design; scikit-learn warns
        # once per tree that "y could represent a regression problem".
        warnings.filterwarnings("ignore", message="The number of unique classes")
        rf.fit(X, labels)
    nodes_arrays, offsets = flatten_sklearn_trees(rf.estimators_)
    # Leaves of the training samples from scikit-learn's own apply (the reference walk).
    nodes = rf.apply(X).astype(np.int64) + offsets[None, :]
    J = nodes_arrays["node_leaf"][nodes].astype(np.int64)
    n_leaves = int((nodes_arrays["node_leaf"] >= 0).sum())
    fit = optimise_leaves(J, Y, n_leaves, theta=p.theta, max_iter=p.max_iter)
    return nodes_arrays, J, n_leaves, labels, fit


class ForestController(Controller):
    """The random-forest policy as a daemon controller; ``act`` at the control rate.

    Args:
        model: the trained :class:`ForestModel`; ``feature_dim``/``action_dim`` are its own.
        max_step_m: saturation of ``‖δr‖`` [m].
        task: which of the model's tasks to run (None: the first).
        gain: fraction of the predicted displacement commanded per tick (> 0).

    See the module docstring for how the policy's action becomes ``δr``.
    """

    name = "forest"
    goal_free = True

    def __init__(
        self,
        model: ForestModel,
        *,
        max_step_m: float,
        task: str | None = None,
        gain: float = 1.0,
    ) -> None:
        super().__init__(model.feature_dim, model.action_dim, max_step_m=max_step_m)
        check_positive("gain", gain)
        self.model = model
        self.gain = float(gain)
        self._absolute = model.target == "absolute"  # δr = gain·(π(s) − r)
        self._task = model.task_index(task)
        self._r = StateCopy(model.action_dim)

    @property
    def task(self) -> str:
        """Name of the task being run."""
        return self.model.tasks[self._task]

    def select_task(self, task: str) -> None:
        """Run ``task`` from now on (ValueError listing the model's tasks if unknown)."""
        self._task = self.model.task_index(task)

    def set_state(self, r: np.ndarray | None) -> None:
        """The current end-effector configuration ``r`` (A,) [m], in the model's frame.

        Needed before :meth:`act` by models trained on absolute targets; ``None`` forgets
        it (the controller then holds). Called by the daemon's loop each tick before ``act``
        with the commanded TCP positions ``[left xyz; right xyz]``, robot base frame (see
        :mod:`rtdom.runtime.loop` for why commanded rather than measured). Copies ``r``.
        """
        self._r.set(r)

    def _act(self, s: np.ndarray, goal: np.ndarray, out: np.ndarray) -> tuple[float, ActionSource]:
        if self._absolute and not self._r.known:
            out[:] = 0.0
            return 0.0, ActionSource.HOLD
        self.model.predict(s, self._task, out=out)
        if self._absolute:
            out -= self._r.r
        out *= self.gain
        return 0.0, ActionSource.MEAN

    def clear(self) -> None:
        """Nothing is learned online: the forest is an offline model (DAgger retrains it)."""

    def _learn(self, ds: np.ndarray, dr: np.ndarray) -> None:
        """Nothing to learn online: the forest is an offline model."""


def load_forest_controller(
    path: str | Path,
    feature_dim: int,
    action_dim: int,
    *,
    max_step_m: float,
    task: str | None = None,
    gain: float = 1.0,
) -> ForestController:
    """A :class:`ForestController` from a model file, checked against the daemon's dimensions.

    Raises :class:`ModelFileError` for an unusable file and ValueError naming the dimension
    when the model's dimensions differ from ``feature_dim``/``action_dim``.
    """
    model = ForestModel.load(path)
    if model.feature_dim != feature_dim:
        raise ValueError(
            f"feature_dim: the model at {path} takes {model.feature_dim} features, "
            f"the daemon provides {feature_dim}"
        )
    if model.action_dim != action_dim:
        raise ValueError(
            f"action_dim: the model at {path} outputs {model.action_dim} coordinates, "
            f"the daemon expects {action_dim}"
        )
    return ForestController(model, max_step_m=max_step_m, task=task, gain=gain)
