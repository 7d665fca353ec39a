"""The visual feedback dictionary (paper, "Manipulation using the visual feedback dictionary").

The dictionary approximates the interaction function ``H: Δs ↦ Δr`` by ``N_dic`` recorded
*visual feedback words*: pairs ``(Δs⁽ⁱ⁾, Δr⁽ⁱ⁾)`` of a feature change and the end-effector
configuration change that went with it.

Building (:meth:`VisualFeedbackDictionary.build`, the paper's Algorithm "Building the visual
feedback dictionary"), from a recorded stream of features ``s⁽ᵗ⁾`` and configurations
``r⁽ᵗ⁾`` (an MCAP recording of ``rtdom record``, :func:`rtdom.tasks.recorder.read_recording`):

1. draw ``2n`` random frame indices ``l``; word ``i`` is ``Δs⁽ⁱ⁾ = s(l_i) − s(l_{i+n})``,
   ``Δr⁽ⁱ⁾ = r(l_i) − r(l_{i+n})`` (pairs with ``l_i = l_{i+n}`` carry nothing and are
   dropped). Breaking the time order gives many more pairs than a fixed time step. The
   paper's text also divides both by the frames' time difference; that scales ``Δs`` and
   ``Δr`` of a word by the same factor, which the sparse weight absorbs, so the algorithm
   box's plain differences are used;
2. K-means (``sklearn.cluster.KMeans``) on the ``Δs`` with ``N_dic`` centres;
3. for each centre, keep the sampled word whose ``Δs`` is nearest to it (a real recorded
   pair, not the centre itself; a word nearest to two centres is kept once).

Runtime (:class:`SparseCoder`, inside ``act`` at 30 Hz): the query ``q = η·(s* − s)`` (the
desired feature change) is represented as a sparse combination of the dictionary's ``Δs``,

    α̂ = argmin_α ½‖q − Σ_i α_i Δs⁽ⁱ⁾‖² + λ‖α‖₁,

and the same weights give the displacement ``Δr̂ = Σ_i α̂_i Δr⁽ⁱ⁾``. ``λ = ρ·‖D_s q‖_∞``
with ``ρ`` the ``sparsity`` (``‖D_s q‖_∞`` is the smallest λ at which α̂ = 0): a relative
weight makes the trade-off independent of the feature units, and since the problem is then
homogeneous, ``α̂(c·q) = c·α̂(q)`` for ``c > 0``: the command shrinks to zero as the features
reach the goal. Solved exactly by an active-set (feature-sign) method on the precomputed Gram
matrix ``D_s D_sᵀ`` (``N_dic × N_dic``), warm-started from the previous tick's weights; it
agrees with scikit-learn's ``Lasso(alpha=λ/D, fit_intercept=False)`` (tested).

Goal modes (paper, "Goal configuration and mapping"; :class:`GoalSet`):

- single: one goal ``s*``;
- set (a hidden state represented by several goal features): the goal whose command is
  smallest, ``i* = argmin_i ‖H(η(s_i − s))‖``, i.e. the nearest of the set in action space;
- sequence: ``i* = argmin_i cost_i + ‖H(η(s_i − s))‖`` over the goals not reached yet; a goal
  is reached (and removed for later ticks) when ``‖s − s_i‖ ≤ tolerance``. With the default
  costs ``cost_i = i`` [m], far above any per-tick command, the goals run in order.

Length: just over 500 lines: the dictionary, its sparse coder, the goal set and the
controller are the paper's one method and are used together only.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.linalg import lapack

from rtdom.control.base import Action, ActionSource, Controller, check_positive, check_vector
from rtdom.control.modelfile import ModelFileError, ShapeSpec, read_model_file, write_model_file
from rtdom.vocabulary import GoalMode

__all__ = [
    "DEFAULT_MAX_ITER",
    "DEFAULT_SPARSITY",
    "DEFAULT_TOL",
    "DictionaryController",
    "GoalSet",
    "SparseCoder",
    "VisualFeedbackDictionary",
    "load_dictionary_controller",
    "sample_pairs",
]

#: ρ of λ = ρ·‖D_s q‖_∞ (the paper balances fit and sparsity without giving its value).
#: Measured on HOW-like synthetic dictionaries (tools/bench_forest.py): at 0.05 a query
#: along a path to the goal uses about 10 of 50-200 words and fits to within a few percent;
#: at 0.01 twice as many words and noticeably slower solves.
DEFAULT_SPARSITY = 0.05
#: Active-set iteration cap per solve: bounds the worst-case act time (one iteration costs
#: about 20-60 µs with 50-200 words). Each step lowers the objective (feature-sign
#: search), so a capped solve returns the best weights found so far, and the next tick's
#: warm start continues from them.
DEFAULT_MAX_ITER = 50
#: Optimality tolerance of the active-set solver, relative to λ.
DEFAULT_TOL = 1e-9

_dposv = lapack.dposv

_DICT_SHAPES: dict[str, ShapeSpec] = {"Ds": ("N", "D"), "Dr": ("N", "A")}


def sample_pairs(
    S: np.ndarray, R: np.ndarray, n_pairs: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's random-index differences: ``(ΔS, ΔR)``, pairs with equal indices dropped.

    Args:
        S: features ``(N_I, D)``; R: configurations ``(N_I, A)`` [m].
        n_pairs: ``n``, the number of index pairs drawn.
        rng: the generator (seeded by the caller).
    """
    l = rng.integers(0, S.shape[0], size=2 * n_pairs)
    a, b = l[:n_pairs], l[n_pairs:]
    keep = a != b
    a, b = a[keep], b[keep]
    return S[a] - S[b], R[a] - R[b]


class VisualFeedbackDictionary:
    """The dictionary's words: ``Ds`` (N_dic × D) feature changes, ``Dr`` (N_dic × A) [m].

    Rows are words. Build with :meth:`build` or read with :meth:`load`.
    """

    def __init__(self, Ds: np.ndarray, Dr: np.ndarray, meta: Mapping[str, Any] | None = None):
        Ds = np.array(Ds, dtype=np.float64)
        Dr = np.array(Dr, dtype=np.float64)
        if Ds.ndim != 2 or Ds.shape[0] < 1 or Ds.shape[1] < 1:
            raise ValueError(f"Ds: expected shape (N_dic, D) with N_dic, D >= 1, got {Ds.shape}")
        if Dr.ndim != 2 or Dr.shape[0] != Ds.shape[0] or Dr.shape[1] < 1:
            raise ValueError(f"Dr: expected shape ({Ds.shape[0]}, A), got {Dr.shape}")
        if not (np.all(np.isfinite(Ds)) and np.all(np.isfinite(Dr))):
            raise ValueError("Ds, Dr: must be finite")
        if np.any(np.einsum("ij,ij->i", Ds, Ds) == 0.0):
            raise ValueError("Ds: a word with a zero feature change cannot be used")
        self.Ds = Ds
        self.Dr = Dr
        self.meta: dict[str, Any] = dict(meta or {})

    @property
    def size(self) -> int:
        """N_dic, the number of words."""
        return int(self.Ds.shape[0])

    @property
    def feature_dim(self) -> int:
        return int(self.Ds.shape[1])

    @property
    def action_dim(self) -> int:
        return int(self.Dr.shape[1])

    @classmethod
    def build(
        cls,
        S: np.ndarray,
        R: np.ndarray,
        n_dic: int,
        n_pairs: int,
        seed: int,
        *,
        n_init: int = 3,
        features: str = "",
        meta: Mapping[str, Any] | None = None,
    ) -> VisualFeedbackDictionary:
        """The paper's Algorithm "Building the visual feedback dictionary".

        Args:
            S: recorded features ``(N_I, D)`` [feature units].
            R: recorded end-effector configurations ``(N_I, A)`` [m].
            n_dic: ``N_dic``, the number of K-means centres (the dictionary size, at most;
                fewer words remain if two centres share their nearest sample).
            n_pairs: ``n``, the number of random index pairs.
            seed: seeds the index draw and K-means.
            n_init: K-means restarts.
            features: the feature spec (stored in the metadata).
            meta: extra metadata (e.g. the recording's path and task).
        """
        from sklearn.cluster import KMeans

        S_a = np.asarray(S, dtype=np.float64)
        R_a = np.asarray(R, dtype=np.float64)
        if S_a.ndim != 2 or S_a.shape[0] < 2:
            raise ValueError(f"S: expected shape (N, D) with N >= 2 frames, got {S_a.shape}")
        if R_a.ndim != 2 or R_a.shape[0] != S_a.shape[0]:
            raise ValueError(f"R: expected shape ({S_a.shape[0]}, A), got {R_a.shape}")
        if not (np.all(np.isfinite(S_a)) and np.all(np.isfinite(R_a))):
            raise ValueError("S, R: must be finite")
        if n_dic < 1:
            raise ValueError(f"n_dic: must be >= 1 (got {n_dic})")
        if n_pairs < n_dic:
            raise ValueError(f"n_pairs: must be >= n_dic = {n_dic} (got {n_pairs})")
        rng = np.random.default_rng(seed)
        dS, dR = sample_pairs(S_a, R_a, n_pairs, rng)
        nonzero = np.einsum("ij,ij->i", dS, dS) > 0.0  # frames with identical features
        dS, dR = dS[nonzero], dR[nonzero]
        if dS.shape[0] < n_dic:
            raise ValueError(
                f"n_pairs: only {dS.shape[0]} usable pairs (non-zero Δs) for n_dic = {n_dic}"
            )
        km = KMeans(n_clusters=n_dic, n_init=n_init, random_state=seed).fit(dS)
        dist = km.transform(dS)  # (n, n_dic) distance of each word to each centre
        nearest = np.argmin(dist, axis=0)
        _, first = np.unique(nearest, return_index=True)
        chosen = nearest[np.sort(first)]  # centre order, duplicates removed
        info = dict(meta or {})
        info.update(
            {
                "features": features,
                "n_dic_requested": int(n_dic),
                "n_pairs": int(n_pairs),
                "n_frames": int(S_a.shape[0]),
                "seed": int(seed),
                "metrics": {
                    "n_words": int(chosen.size),
                    "usable_pairs": int(dS.shape[0]),
                    "kmeans_inertia": float(km.inertia_),
                },
            }
        )
        return cls(dS[chosen], dR[chosen], info)

    def save(self, path: str | Path) -> Path:
        """Write atomically to ``path`` (model file kind ``"dictionary"``)."""
        meta = dict(self.meta)
        meta.update({"feature_dim": self.feature_dim, "action_dim": self.action_dim})
        return write_model_file(path, "dictionary", {"Ds": self.Ds, "Dr": self.Dr}, meta)

    @classmethod
    def load(cls, path: str | Path) -> VisualFeedbackDictionary:
        """Read a dictionary written by :meth:`save`; :class:`ModelFileError` if unusable."""
        mf = read_model_file(path, "dictionary", _DICT_SHAPES)
        try:
            return cls(mf.arrays["Ds"], mf.arrays["Dr"], mf.meta)
        except ValueError as exc:
            raise ModelFileError(str(path), f"unusable dictionary: {exc}") from None


class SparseCoder:
    """Exact L1-regularised representation of a query in the dictionary's ``Δs``.

    Minimises ``F(α) = ½αᵀGα − cᵀα + λ‖α‖₁`` (``G = Ds·Dsᵀ``, ``c = Ds·q``; the same
    minimiser as ``½‖q − Dsᵀα‖² + λ‖α‖₁``) by the feature-sign active-set method (Lee,
    Battle, Raina and Ng, NIPS 2006): guess the signs ``θ`` of the non-zero weights, solve the
    resulting linear system on that active set, line-search back to the first sign change,
    and add the inactive weight whose gradient most violates ``|∇_i| ≤ λ`` until none does.
    ``F`` decreases strictly at every step, so it ends at the exact minimiser (up to the
    linear solves) in finitely many steps, whatever the conditioning of ``G``.

    Why not plain proximal gradient (FISTA): HOW features are non-negative histograms and
    their differences are strongly coherent, so ``G`` is ill-conditioned; measured on such a
    dictionary (768-D, 50 words) FISTA had not converged after 200 iterations (1.4 ms) on
    every tick, while the active-set method converges exactly, and with the previous tick's
    weights as the warm start it usually needs one or two linear solves of the active
    set's size.

    Args:
        Ds: the words' feature changes ``(N_dic, D)``.
        sparsity: ``ρ`` of ``λ = ρ·‖Ds·q‖_∞``, in (0, 1).
        max_iter: cap on active-set iterations per solve (bounds the worst-case time).
        tol: optimality tolerance relative to ``λ`` (``|∇_i + λθ_i| ≤ tol·λ`` on the active
            set, ``|∇_i| ≤ (1 + tol)·λ`` off it).

    :meth:`code` runs at the control rate. It allocates only arrays of the active set's size
    (a few hundred bytes to a few kB); the ``N_dic``-sized buffers are preallocated.
    """

    def __init__(
        self,
        Ds: np.ndarray,
        *,
        sparsity: float = DEFAULT_SPARSITY,
        max_iter: int = DEFAULT_MAX_ITER,
        tol: float = DEFAULT_TOL,
    ) -> None:
        if not 0.0 < sparsity < 1.0:
            raise ValueError(f"sparsity: must lie in (0, 1) (got {sparsity})")
        if max_iter < 1:
            raise ValueError(f"max_iter: must be >= 1 (got {max_iter})")
        check_positive("tol", tol)
        self.Ds = np.ascontiguousarray(Ds, dtype=np.float64)
        self.sparsity = float(sparsity)
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        n = self.Ds.shape[0]
        self.gram = self.Ds @ self.Ds.T
        self._c = np.empty(n)
        self._grad = np.empty(n)
        self._theta = np.zeros(n)
        self._viol = np.empty(n)
        #: Active-set iterations of the last :meth:`code` call.
        self.last_iterations = 0
        #: Whether the last :meth:`code` call met the optimality conditions (False: capped).
        self.last_converged = True

    def objective(self, q: np.ndarray, alpha: np.ndarray) -> float:
        """``½‖q − Dsᵀα‖² + λ(q)‖α‖₁`` (for tests and diagnostics; allocates)."""
        lam = self.sparsity * float(np.abs(self.Ds @ q).max())
        r = q - self.Ds.T @ alpha
        return 0.5 * float(r @ r) + lam * float(np.abs(alpha).sum())

    def code(self, q: np.ndarray, alpha: np.ndarray) -> np.ndarray:
        """Solve for the weights of query ``q`` (D,); ``alpha`` (N_dic,) is the warm start
        on entry and the solution on return (also returned).

        The problem is positively homogeneous (``α̂(c·q) = c·α̂(q)``), so it is solved for
        ``q/‖q‖`` and scaled back: the tolerances then mean the same at any distance from
        the goal, and a query that is only rounding noise (at the goal) stays well scaled.
        """
        G, c, grad, theta, viol = self.gram, self._c, self._grad, self._theta, self._viol
        q_norm = math.sqrt(float(np.dot(q, q)))
        self.last_converged = True
        self.last_iterations = 0
        if q_norm == 0.0:
            alpha[:] = 0.0
            return alpha
        np.dot(self.Ds, q, out=c)
        c /= q_norm
        lam = self.sparsity * float(np.abs(c).max())
        if lam == 0.0:  # q orthogonal to every word
            alpha[:] = 0.0
            return alpha
        alpha /= q_norm
        np.sign(alpha, out=theta)
        tol_act = self.tol * lam
        tol_inact = (1.0 + self.tol) * lam
        it = 0
        solved = False  # the last step solved the active set exactly with consistent signs
        while True:
            np.dot(G, alpha, out=grad)
            grad -= c
            active = np.flatnonzero(theta)
            if solved or not active.size:
                active_optimal = True
            else:
                resid = grad[active] + lam * theta[active]
                active_optimal = float(np.abs(resid).max()) <= tol_act
            if active_optimal:
                np.abs(grad, out=viol)
                viol[active] = 0.0
                i = int(np.argmax(viol))
                if viol[i] <= tol_inact:
                    break  # optimal: the KKT conditions hold everywhere
                theta[i] = -1.0 if grad[i] > 0.0 else 1.0
                active = np.flatnonzero(theta)
            if it >= self.max_iter:
                self.last_converged = False
                break
            it += 1
            solved = self._feature_sign_step(active, alpha, lam)
        self.last_iterations = it
        alpha *= q_norm
        return alpha

    def _feature_sign_step(self, active: np.ndarray, alpha: np.ndarray, lam: float) -> bool:
        """Solve on the active set with the current signs, then line-search to the best of
        the solution and the sign-change points between it and the current weights.

        Returns True when the solution itself was taken and its signs are the assumed ones
        (then the active set is optimal by construction, up to the solve's rounding).
        """
        theta = self._theta
        signs = theta[active]
        G_a = self.gram[np.ix_(active, active)]
        rhs = self._c[active] - lam * signs
        # LAPACK's Cholesky solve directly: numpy's and scipy's wrappers cost more than the
        # factorisation at these sizes. G_a is a Gram matrix, so positive semi-definite; a
        # singular one (two words parallel) falls back to least squares.
        _, x_new, info = _dposv(G_a, rhs)
        if info != 0:
            x_new = np.linalg.lstsq(G_a, rhs, rcond=None)[0]
        x_old = alpha[active]
        d = x_new - x_old
        # Candidates: t = 1 (the solution) and every t in (0, 1) where a coordinate of
        # x_old + t·d crosses zero. Along the segment the smooth part is the quadratic
        # a·t² + b·t (+ const), so only the L1 term is evaluated per candidate.
        with np.errstate(divide="ignore", invalid="ignore"):
            t_cross = -x_old / d
        ts = np.concatenate([[1.0], t_cross[(t_cross > 0.0) & (t_cross < 1.0)]])
        Gd = G_a @ d
        a = 0.5 * float(d @ Gd)
        b = float(d @ (G_a @ x_old)) - float(d @ self._c[active])
        cands = x_old[None, :] + ts[:, None] * d[None, :]
        # Snap the crossing coordinate to exactly zero (rounding leaves ±1e-17).
        cands[np.abs(cands) <= 1e-15 * (np.abs(x_old).max() + np.abs(x_new).max())] = 0.0
        cands[0] = x_new
        f = a * ts * ts + b * ts + lam * np.abs(cands).sum(axis=1)
        k = int(np.argmin(f))
        best = cands[k]
        alpha[active] = best
        theta[active] = np.sign(best)
        return k == 0 and bool(np.array_equal(theta[active], signs))


class GoalSet:
    """Goals ``(n, D)`` of one request and the rule that picks the tick's target.

    Args:
        goals: goal feature vectors, one per row (one row for ``SINGLE``).
        mode: :class:`GoalMode`.
        costs: sequence mode's ``cost_i`` per goal [m]; default ``i`` (strict order).
        tolerance: sequence mode: a goal with ``‖s − s_i‖ ≤ tolerance`` is reached and
            removed [feature units].
    """

    def __init__(
        self,
        goals: np.ndarray,
        mode: GoalMode,
        *,
        costs: Sequence[float] | np.ndarray | None = None,
        tolerance: float = 0.0,
    ) -> None:
        G = np.array(goals, dtype=np.float64)
        if G.ndim == 1:
            G = G[None, :]
        if G.ndim != 2 or G.shape[0] < 1 or G.shape[1] < 1:
            raise ValueError(f"goals: expected shape (n, D) with n >= 1, got {G.shape}")
        if not np.all(np.isfinite(G)):
            raise ValueError("goals: must be finite")
        if not isinstance(mode, GoalMode):
            raise ValueError(f"mode: must be a GoalMode (got {mode!r})")
        if mode is GoalMode.SINGLE and G.shape[0] != 1:
            raise ValueError(f"goals: single mode takes one goal (got {G.shape[0]})")
        c = np.arange(G.shape[0], dtype=np.float64) if costs is None else np.array(costs, float)
        if c.shape != (G.shape[0],) or not np.all(np.isfinite(c)):
            raise ValueError(f"costs: expected {G.shape[0]} finite values, got shape {c.shape}")
        if not (tolerance >= 0.0 and math.isfinite(tolerance)):
            raise ValueError(f"tolerance: must be >= 0 (got {tolerance})")
        self.goals = G
        self.mode = mode
        self.costs = c
        self.tolerance = float(tolerance)
        self.remaining = np.ones(G.shape[0], dtype=bool)
        self._diff = np.empty(G.shape[1])

    @property
    def feature_dim(self) -> int:
        return int(self.goals.shape[1])

    @property
    def done(self) -> bool:
        """Sequence mode: every goal reached. Always False for single and set."""
        return not bool(self.remaining.any())

    def select(self, s: np.ndarray, command_norm: Callable[[int], float]) -> int | None:
        """Index of this tick's target goal given features ``s``; None when all are reached.

        ``command_norm(i)`` is ``‖H(η(s_i − s))‖`` for goal ``i`` [m] (the caller evaluates
        its own interaction function). Sequence mode first removes reached goals.
        """
        if self.mode is GoalMode.SINGLE:
            return 0
        if self.mode is GoalMode.SEQUENCE:
            d = self._diff
            for i in np.flatnonzero(self.remaining):
                np.subtract(s, self.goals[i], out=d)
                if math.sqrt(float(np.dot(d, d))) <= self.tolerance:
                    self.remaining[i] = False
            if self.done:
                return None
        best, best_cost = None, math.inf
        for i in np.flatnonzero(self.remaining):
            cost = command_norm(int(i))
            if self.mode is GoalMode.SEQUENCE:
                cost += float(self.costs[i])
            if cost < best_cost:
                best, best_cost = int(i), cost
        return best


class DictionaryController(Controller):
    """Visual-feedback-dictionary servo: ``δr = D_rᵀ α̂(η·(s* − s))``, saturated; 30 Hz.

    Args:
        dictionary: the words.
        eta: feedback gain ``η`` (> 0).
        max_step_m: saturation of ``‖δr‖`` [m].
        sparsity, max_iter, tol: :class:`SparseCoder` parameters.

    Goals: :meth:`reset` sets a single goal; :meth:`reset_goals` a :class:`GoalSet` (set or
    sequence mode) that :meth:`act` uses when no ``s_goal`` is passed. A finished sequence
    holds. ``learn`` does nothing: the dictionary is built offline.
    """

    name = "dictionary"

    def __init__(
        self,
        dictionary: VisualFeedbackDictionary,
        *,
        eta: float,
        max_step_m: float,
        sparsity: float = DEFAULT_SPARSITY,
        max_iter: int = DEFAULT_MAX_ITER,
        tol: float = DEFAULT_TOL,
    ) -> None:
        super().__init__(dictionary.feature_dim, dictionary.action_dim, max_step_m=max_step_m)
        check_positive("eta", eta)
        self.dictionary = dictionary
        self.eta = float(eta)
        self.coder = SparseCoder(dictionary.Ds, sparsity=sparsity, max_iter=max_iter, tol=tol)
        self._DrT = np.ascontiguousarray(dictionary.Dr.T)
        self._query = np.zeros(self.feature_dim)
        self._alpha = np.zeros(dictionary.size)
        self._goal_set: GoalSet | None = None
        self._goal_alpha = np.zeros((0, dictionary.size))
        self._probe = np.zeros(self.action_dim)
        #: Index in the goal set of the last target (None without a goal set).
        self.last_goal_index: int | None = None

    @property
    def goal_set(self) -> GoalSet | None:
        return self._goal_set

    def reset(self, goal: np.ndarray | None) -> None:
        """Single goal (or None); drops any goal set and the warm start."""
        super().reset(goal)
        self._goal_set = None
        self.last_goal_index = None
        self._alpha[:] = 0.0

    def reset_goals(self, goals: GoalSet) -> None:
        """Start an episode toward a goal set (single, set or sequence mode)."""
        if goals.feature_dim != self.feature_dim:
            raise ValueError(
                f"goals: feature dimension {goals.feature_dim} != controller's {self.feature_dim}"
            )
        super().reset(None)
        self._goal_set = goals
        self._goal_alpha = np.zeros((goals.goals.shape[0], self.dictionary.size))
        self.last_goal_index = None
        self._alpha[:] = 0.0

    def displacement(
        self, s: np.ndarray, goal: np.ndarray, out: np.ndarray, alpha: np.ndarray
    ) -> np.ndarray:
        """``out = D_rᵀ α̂(η·(goal − s))`` (unsaturated) with ``alpha`` as warm start/result."""
        q = self._query
        np.subtract(goal, s, out=q)
        q *= self.eta
        self.coder.code(q, alpha)
        np.dot(self._DrT, alpha, out=out)
        return out

    def act(self, s: np.ndarray, s_goal: np.ndarray | None = None) -> Action:
        """As :meth:`Controller.act`; with a goal set and no ``s_goal``, its target is used."""
        gs = self._goal_set
        if s_goal is not None or gs is None:
            return super().act(s, s_goal)
        s_arr = check_vector("s", s, self.feature_dim)

        def norm(i: int) -> float:
            self.displacement(s_arr, gs.goals[i], self._probe, self._goal_alpha[i])
            return math.sqrt(float(np.dot(self._probe, self._probe)))

        i = gs.select(s_arr, norm)
        self.last_goal_index = i
        if i is None:
            return Action(np.zeros(self.action_dim), 0.0, ActionSource.HOLD)
        np.copyto(self._alpha, self._goal_alpha[i])
        return super().act(s_arr, gs.goals[i])

    def _act(self, s: np.ndarray, goal: np.ndarray, out: np.ndarray) -> tuple[float, ActionSource]:
        self.displacement(s, goal, out, self._alpha)
        return 0.0, ActionSource.MEAN

    def clear(self) -> None:
        """Nothing is learned online; forgets the sparse coder's warm start."""
        self._alpha[:] = 0.0
        self._goal_alpha[:] = 0.0

    def _learn(self, ds: np.ndarray, dr: np.ndarray) -> None:
        """Nothing to learn online: the dictionary is built offline."""


def load_dictionary_controller(
    path: str | Path,
    feature_dim: int,
    action_dim: int,
    *,
    eta: float,
    max_step_m: float,
    sparsity: float = DEFAULT_SPARSITY,
    max_iter: int = DEFAULT_MAX_ITER,
    tol: float = DEFAULT_TOL,
) -> DictionaryController:
    """A :class:`DictionaryController` from a dictionary file, checked against the daemon's
    dimensions (:class:`ModelFileError` for an unusable file, ValueError for a mismatch)."""
    d = VisualFeedbackDictionary.load(path)
    if d.feature_dim != feature_dim:
        raise ValueError(
            f"feature_dim: the dictionary at {path} has {d.feature_dim} features, "
            f"the daemon provides {feature_dim}"
        )
    if d.action_dim != action_dim:
        raise ValueError(
            f"action_dim: the dictionary at {path} has {d.action_dim} action coordinates, "
            f"the daemon expects {action_dim}"
        )
    return DictionaryController(
        d, eta=eta, max_step_m=max_step_m, sparsity=sparsity, max_iter=max_iter, tol=tol
    )
