"""Benchmark: random-forest controller inference and training, dictionary act latency.

Synthetic data shaped like the paper's random-forest experiments: 768-D HOW-like feature
vectors (non-negative, a smooth function of a 4-D latent "human hands" state plus noise)
and 6-D expert actions (a smooth nonlinear function of the same latent state, [m]), 500
samples (the paper's "training data collected in each IL iteration"). Metrics (DESIGN.md
JSON shape):

- ``forest_inference``: one :meth:`ForestModel.predict` on a 768-D vector with the default
  K (:data:`rtdom.control.forest.DEFAULT_N_TREES`; the paper does not state K) [ms];
  ``forest_inference_K{K}`` for every K measured;
- ``forest_act``: the whole :meth:`ForestController.act` (validation, walk, weighted mean,
  saturation) at the default K [ms];
- ``sklearn_apply_K{K}``: scikit-learn's ``RandomForestClassifier.apply`` on the same single
  vector (what the flat walk replaces) [ms], and ``speedup_vs_sklearn_K{K}`` (p50 ratio);
- ``forest_train_K{K}`` [s], ``forest_leaves_K{K}``, ``forest_depth_K{K}``,
  ``forest_err_K{K}`` (the paper's mean action error [m²]), ``forest_lbfgsb_iterations_K{K}``,
  ``walk_mismatches_K{K}``: leaves where the flat walk and scikit-learn's ``apply`` differ
  on the query frames (0 expected);
- ``dictionary_act_N{N}``: :meth:`DictionaryController.act` along a trajectory toward the
  goal (warm-started sparse solves) with an N-word dictionary of 768-D words [ms], and
  ``dictionary_iterations_N{N}`` (active-set iterations per act).

- ``forest_inference_model`` (``--model FILE``): :meth:`ForestModel.predict` of a trained
  model (e.g. from ``rtdom train forest``) on the synthetic query vectors [ms], with its
  ``model_leaves`` and ``model_depth``; the walk's cost is set by the trees' depth, which is
  the model's own.

Usage: ``python -m rtdom.benchmarks.forest --iterations 5000 --json out.json`` (about
30 s); ``--smoke`` for CI (a few seconds).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from functools import partial

import numpy as np

from rtdom.benchmarks.common import parser
from rtdom.control.dictionary import DictionaryController, VisualFeedbackDictionary
from rtdom.control.forest import (
    DEFAULT_N_TREES,
    ForestController,
    ForestTrainParams,
    flatten_sklearn_trees,
    mean_shift_labels,
    train_forest,
)
from rtdom.stats import Report

FEATURE_DIM = 768  # paper, Table "Meta-parameters": dimension of the HOW feature
ACTION_DIM = 6  # two grasped points × 3 coordinates [m]
N_SAMPLES = 500  # paper: training data collected in each IL iteration
TREE_COUNTS = (DEFAULT_N_TREES, 50, 100)
DICTIONARY_SIZES = (50, 200)
LATENT_DIM = 4
SEED = 7
SMOKE_ITERATIONS = 50


def synthetic_dataset(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(S, R, Z)``: HOW-like features (n × 768), expert actions (n × 6) [m], latents (n × 4).

    The features are non-negative histogram-like responses to the latent state (a fixed
    random map, then softplus) plus noise; the actions are a fixed nonlinear map of the
    same latent state, so the features determine the action only through the latent state,
    as the cloth's image determines the expert's action through the human's hands.
    """
    rng = np.random.default_rng(seed)
    W = np.random.default_rng(1000).normal(size=(FEATURE_DIM, LATENT_DIM))
    V = np.random.default_rng(1001).normal(size=(ACTION_DIM, LATENT_DIM))
    Z = rng.uniform(-1.0, 1.0, size=(n, LATENT_DIM))
    S = np.logaddexp(0.0, Z @ W.T) + 0.05 * rng.normal(size=(n, FEATURE_DIM))
    R = 0.15 * np.tanh(Z @ V.T) + 0.3
    return S, R, Z


def _time(fn: Callable[[int], object], n: int) -> np.ndarray:
    """Per-call durations of ``fn(i)`` for i in range(n) [ms]."""
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter_ns()
        fn(i)
        out[i] = (time.perf_counter_ns() - t0) * 1e-6
    return out


def _time_queries(fn: Callable[[np.ndarray], object], Q: np.ndarray, n: int) -> np.ndarray:
    """Per-call durations of ``fn(Q[i % len(Q)])`` for i in range(n) [ms], after 20 warm-up
    calls."""
    for i in range(20):
        fn(Q[i % len(Q)])
    return _time(lambda i: fn(Q[i % len(Q)]), n)


def _dictionary_path(
    ctrl: DictionaryController, start: np.ndarray, goal: np.ndarray, n: int, iters: np.ndarray
) -> Callable[[int], None]:
    """Tick ``i`` of ``n`` along the straight feature path from ``start`` to ``goal``."""

    def step(i: int) -> None:
        frac = i / max(1, n - 1)
        ctrl.act(start + frac * (goal - start))
        iters[i] = ctrl.coder.last_iterations

    return step


def main(argv: list[str] | None = None) -> int:
    p = parser("Random-forest controller inference/training and dictionary act latency.")
    p.add_argument("--iterations", type=int, default=5000, help="timed calls per metric")
    p.add_argument("--smoke", action="store_true", help="tiny run for CI")
    p.add_argument("--model", default=None, help="also time this trained model file")
    args = p.parse_args(argv)
    n_iter = SMOKE_ITERATIONS if args.smoke else max(1, args.iterations)
    trees = (DEFAULT_N_TREES,) if args.smoke else TREE_COUNTS
    dict_sizes = (DICTIONARY_SIZES[0],) if args.smoke else DICTIONARY_SIZES
    n_samples = 200 if args.smoke else N_SAMPLES

    S, R, _ = synthetic_dataset(n_samples, SEED)
    Sq, _, _ = synthetic_dataset(max(n_iter, 100), SEED + 1)  # unseen query frames
    report = Report(
        "random-forest controller and visual feedback dictionary",
        {
            "feature_dim": FEATURE_DIM,
            "action_dim": ACTION_DIM,
            "samples": n_samples,
            "iterations": n_iter,
            "trees": list(trees),
            "dictionary_sizes": list(dict_sizes),
        },
    )
    from sklearn.ensemble import RandomForestClassifier

    out = np.empty(ACTION_DIM)
    for K in trees:
        params = ForestTrainParams(n_trees=K, seed=SEED)
        t0 = time.perf_counter()
        model = train_forest(S, R, params=params, features="how")
        train_s = time.perf_counter() - t0
        m = model.meta["metrics"]
        lat = _time_queries(partial(model.predict, task=0, out=out), Sq, n_iter)
        report.latency(f"forest_inference_K{K}", lat, "ms")
        if K == DEFAULT_N_TREES:
            report.latency("forest_inference", lat, "ms")
            ctrl = ForestController(model, max_step_m=0.005)
            ctrl.set_state(R[0])
            ctrl.reset(np.zeros(FEATURE_DIM))
            report.latency("forest_act", _time_queries(ctrl.act, Sq, n_iter), "ms")
        # The scikit-learn path the flat walk replaces: the same construction as
        # train_forest (same labels, parameters and seed), hence the same trees.
        labels = mean_shift_labels(R, quantile=params.bandwidth_quantile, seed=SEED)
        rf = RandomForestClassifier(
            n_estimators=K,
            criterion="entropy",
            max_depth=params.max_depth,
            min_impurity_decrease=params.min_impurity_decrease,
            max_features="sqrt",
            bootstrap=True,
            random_state=SEED,
            n_jobs=1,
        ).fit(S, labels)
        _, offsets = flatten_sklearn_trees(rf.estimators_)
        ref = model.node_leaf[rf.apply(Sq) + offsets[None, :]]
        mismatches = int(np.sum(model.apply_batch(Sq) != ref))
        report.value(f"walk_mismatches_K{K}", mismatches, "leaves")
        n_sk = max(10, n_iter // 10)
        sk = _time_queries(rf.apply, Sq[:, None, :], n_sk)  # one (1, D) row per call
        report.latency(f"sklearn_apply_K{K}", sk, "ms")
        report.value(
            f"speedup_vs_sklearn_K{K}", float(np.percentile(sk, 50) / np.percentile(lat, 50)), "x"
        )
        report.value(f"forest_train_K{K}", train_s, "s")
        report.value(f"forest_leaves_K{K}", int(m["n_leaves"]), "leaves")
        report.value(f"forest_depth_K{K}", int(model.depth), "levels")
        report.value(f"forest_err_K{K}", float(m["err"]), "m^2")
        report.value(f"forest_lbfgsb_iterations_K{K}", int(m["lbfgsb_iterations"]), "iterations")

    # Dictionary: a recorded stream along random smooth motions, then act along a path.
    S_rec, R_rec, _ = synthetic_dataset(2000, SEED + 2)
    for n_dic in dict_sizes:
        d = VisualFeedbackDictionary.build(S_rec, R_rec, n_dic, 5 * n_dic, SEED, n_init=1)
        ctrl_d = DictionaryController(d, eta=0.1, max_step_m=0.005)
        goal = Sq[0]
        ctrl_d.reset(goal)
        start = Sq[1]
        iters = np.empty(n_iter)
        step = _dictionary_path(ctrl_d, start, goal, n_iter, iters)
        report.latency(f"dictionary_act_N{n_dic}", _time(step, n_iter), "ms")
        report.latency(f"dictionary_iterations_N{n_dic}", iters, "iterations")
    if args.model is not None:
        from rtdom.control.forest import ForestModel

        trained = ForestModel.load(args.model)
        if trained.feature_dim != FEATURE_DIM:
            p.error(
                f"--model: takes {trained.feature_dim} features, the benchmark has {FEATURE_DIM}"
            )
        out_m = np.empty(trained.action_dim)
        lat = _time_queries(partial(trained.predict, task=0, out=out_m), Sq, n_iter)
        report.latency("forest_inference_model", lat, "ms")
        report.value("model_leaves", int(trained.n_leaves), "count")
        report.value("model_depth", int(trained.depth), "levels")
    return report.finish(args.json)


if __name__ == "__main__":
    raise SystemExit(main())
