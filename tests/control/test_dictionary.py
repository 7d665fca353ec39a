"""Visual feedback dictionary: building, exact sparse representation, goal modes, controller."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from sklearn.exceptions import ConvergenceWarning
from sklearn.linear_model import Lasso

from rtdom.control.base import ActionSource
from rtdom.control.config import ControllerConfig
from rtdom.control.dictionary import (
    DEFAULT_SPARSITY,
    DictionaryController,
    GoalSet,
    SparseCoder,
    VisualFeedbackDictionary,
    load_dictionary_controller,
    sample_pairs,
)
from rtdom.control.modelfile import ModelFileError, write_model_file
from rtdom.control.registry import make_controller
from rtdom.control.synthetic import LinearPlant, run_closed_loop
from rtdom.schema import ConfigError, build
from rtdom.vocabulary import GoalMode

D, A = 768, 6


def recorded_stream(n: int, seed: int, dim: int = 12, noise: float = 0.0):
    """Random end-effector motions and the features of a linear plant s = J·r (+ noise)."""
    rng = np.random.default_rng(seed)
    J = np.random.default_rng(100).normal(size=(dim, A))
    R = np.cumsum(0.002 * rng.normal(size=(n, A)), axis=0)
    S = R @ J.T + noise * rng.normal(size=(n, dim))
    return S, R, J


def coherent_dictionary(n: int, seed: int) -> np.ndarray:
    """Differences of non-negative histogram-like vectors: strongly coherent words."""
    rng = np.random.default_rng(seed)
    H = rng.uniform(0.0, 1.0, size=(2 * n, D))
    return H[:n] - 0.5 * H[n:]


# --- building --------------------------------------------------------------------------


def test_build_keeps_recorded_pairs_nearest_to_the_kmeans_centres() -> None:
    S, R, J = recorded_stream(400, seed=1)
    d = VisualFeedbackDictionary.build(S, R, n_dic=20, n_pairs=500, seed=3)
    assert 1 <= d.size <= 20 and (d.feature_dim, d.action_dim) == (12, A)
    # every word is one of the sampled (Δs, Δr) pairs, with its own Δr
    dS, dR = sample_pairs(S, R, 500, np.random.default_rng(3))
    for ws, wr in zip(d.Ds, d.Dr, strict=True):
        i = int(np.argmin(np.linalg.norm(dS - ws, axis=1)))
        np.testing.assert_array_equal(dS[i], ws)
        np.testing.assert_array_equal(dR[i], wr)
    np.testing.assert_allclose(d.Ds, d.Dr @ J.T, atol=1e-12)  # the plant's own pairs
    assert len({tuple(w) for w in d.Ds}) == d.size  # no word twice
    m = d.meta["metrics"]
    assert m["n_words"] == d.size and m["usable_pairs"] <= 500
    assert (d.meta["seed"], d.meta["n_pairs"], d.meta["n_frames"]) == (3, 500, 400)


def test_build_is_deterministic_and_validates() -> None:
    S, R, _ = recorded_stream(100, seed=2)
    a = VisualFeedbackDictionary.build(S, R, 8, 200, seed=5)
    b = VisualFeedbackDictionary.build(S, R, 8, 200, seed=5)
    np.testing.assert_array_equal(a.Ds, b.Ds)
    with pytest.raises(ValueError, match="n_pairs"):
        VisualFeedbackDictionary.build(S, R, 8, 4, seed=5)
    with pytest.raises(ValueError, match="R: expected shape"):
        VisualFeedbackDictionary.build(S, R[:-1], 8, 200, seed=5)
    with pytest.raises(ValueError, match="usable pairs"):
        VisualFeedbackDictionary.build(np.zeros((50, 3)), R[:50], 8, 20, seed=5)


def test_sample_pairs_drop_identical_indices() -> None:
    S = np.arange(3.0)[:, None]
    dS, dR = sample_pairs(S, S, 300, np.random.default_rng(0))
    assert dS.shape[0] < 300 and np.all(dS != 0.0)
    np.testing.assert_array_equal(dS, dR)


# --- sparse representation -------------------------------------------------------------


def test_sparse_weights_reconstruct_a_combination_of_two_entries() -> None:
    rng = np.random.default_rng(4)
    Ds, Dr = rng.normal(size=(100, D)), 0.01 * rng.normal(size=(100, A))
    coder = SparseCoder(Ds, sparsity=1e-3)
    q = 0.7 * Ds[3] - 0.4 * Ds[8]
    alpha = coder.code(q, np.zeros(100))
    assert set(np.flatnonzero(alpha)) == {3, 8}
    np.testing.assert_allclose(alpha[[3, 8]], [0.7, -0.4], rtol=5e-3)
    np.testing.assert_allclose(Ds.T @ alpha, q, atol=5e-3 * np.abs(q).max())
    np.testing.assert_allclose(Dr.T @ alpha, 0.7 * Dr[3] - 0.4 * Dr[8], rtol=5e-3, atol=1e-6)
    assert coder.last_converged


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("sparsity", [0.01, 0.1])
def test_solution_is_the_exact_lasso_minimiser(seed: int, sparsity: float) -> None:
    """Against scikit-learn's coordinate descent on the same problem (λ/D in its scaling),
    on a coherent dictionary where first-order methods converge slowly."""
    Ds = coherent_dictionary(40, seed)
    q = np.random.default_rng(seed + 10).normal(size=D)
    coder = SparseCoder(Ds, sparsity=sparsity)
    alpha = coder.code(q, np.zeros(40))
    assert coder.last_converged
    lam = sparsity * np.abs(Ds @ q).max()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        ref = Lasso(alpha=lam / D, fit_intercept=False, tol=1e-14, max_iter=200_000)
        ref.fit(Ds.T, q)
    assert coder.objective(q, alpha) <= coder.objective(q, ref.coef_) + 1e-9
    np.testing.assert_allclose(alpha, ref.coef_, atol=1e-6 * np.abs(ref.coef_).max())


def test_code_is_homogeneous_and_warm_start_independent() -> None:
    Ds = coherent_dictionary(30, 7)
    rng = np.random.default_rng(8)
    q = rng.normal(size=D)
    coder = SparseCoder(Ds)
    cold = coder.code(q, np.zeros(30)).copy()
    np.testing.assert_allclose(coder.code(3e-4 * q, np.zeros(30)), 3e-4 * cold, rtol=1e-8)
    warm = coder.code(q, rng.normal(size=30)).copy()  # an arbitrary warm start
    np.testing.assert_allclose(warm, cold, atol=1e-9 * np.abs(cold).max())
    nearby = cold.copy()
    coder.code(q + 1e-3 * rng.normal(size=D), nearby)
    assert coder.last_iterations <= 5  # a warm start from the last tick is nearly done
    assert np.all(coder.code(np.zeros(D), cold.copy()) == 0.0)


def test_iteration_cap_returns_a_usable_partial_solution() -> None:
    Ds = coherent_dictionary(60, 9)
    q = np.random.default_rng(9).normal(size=D)
    full = SparseCoder(Ds, sparsity=0.01)
    a_full = full.code(q, np.zeros(60))
    capped = SparseCoder(Ds, sparsity=0.01, max_iter=3)
    a_cap = capped.code(q, np.zeros(60))
    assert not capped.last_converged and capped.last_iterations == 3
    assert np.all(np.isfinite(a_cap)) and np.count_nonzero(a_cap) <= 3
    assert full.objective(q, a_full) < full.objective(q, a_cap) < full.objective(q, 0 * a_cap)


def test_coder_validates_parameters() -> None:
    Ds = np.eye(3)
    with pytest.raises(ValueError, match="sparsity"):
        SparseCoder(Ds, sparsity=0.0)
    with pytest.raises(ValueError, match="max_iter"):
        SparseCoder(Ds, max_iter=0)
    with pytest.raises(ValueError, match="Ds: a word with a zero feature change"):
        VisualFeedbackDictionary(np.zeros((2, 3)), np.ones((2, A)))


# --- goal modes ------------------------------------------------------------------------


def test_set_mode_picks_the_goal_with_the_smallest_command() -> None:
    goals = np.array([[5.0, 0.0], [1.0, 1.0], [-3.0, 0.0]])
    gs = GoalSet(goals, GoalMode.SET)
    s = np.zeros(2)
    norms = {0: 5.0, 1: 1.4, 2: 3.0}
    assert gs.select(s, norms.__getitem__) == 1
    assert gs.select(s, {0: 0.1, 1: 1.4, 2: 3.0}.__getitem__) == 0
    assert not gs.done


def test_sequence_mode_adds_costs_and_removes_reached_goals() -> None:
    goals = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    gs = GoalSet(goals, GoalMode.SEQUENCE, tolerance=0.05)
    near_last = {0: 0.01, 1: 0.01, 2: 0.001}.__getitem__  # commands [m]
    assert gs.select(np.zeros(2), near_last) == 0  # default cost i dominates: in order
    assert gs.select(np.array([1.0, 0.02]), near_last) == 1  # goal 0 reached and removed
    assert list(gs.remaining) == [False, True, True]
    assert gs.select(np.array([0.0, 0.0]), near_last) == 1  # removed goals stay removed
    gs.select(np.array([2.0, 0.0]), near_last)
    assert gs.select(np.array([3.0, 0.01]), near_last) is None and gs.done
    # explicit costs: the lowest cost plus command wins
    gs2 = GoalSet(goals, GoalMode.SEQUENCE, costs=[0.5, 0.0, 0.2])
    assert gs2.select(np.zeros(2), {0: 0.0, 1: 0.3, 2: 0.0}.__getitem__) == 2


def test_goal_set_validates() -> None:
    with pytest.raises(ValueError, match="single mode takes one goal"):
        GoalSet(np.zeros((2, 3)), GoalMode.SINGLE)
    with pytest.raises(ValueError, match="costs"):
        GoalSet(np.zeros((2, 3)), GoalMode.SEQUENCE, costs=[1.0])
    with pytest.raises(ValueError, match="goals: must be finite"):
        GoalSet(np.full((1, 3), np.nan), GoalMode.SET)


# --- the controller --------------------------------------------------------------------


def linear_dictionary(seed: int = 11) -> tuple[VisualFeedbackDictionary, np.ndarray]:
    S, R, J = recorded_stream(600, seed=seed)
    return VisualFeedbackDictionary.build(S, R, n_dic=40, n_pairs=2000, seed=seed), J


def test_controller_servos_a_linear_plant_to_the_goal() -> None:
    d, J = linear_dictionary()
    c = DictionaryController(d, eta=0.5, max_step_m=0.005)
    goal = J @ np.array([0.02, -0.01, 0.0, 0.01, 0.0, -0.02])
    res = run_closed_loop(c, LinearPlant(J), np.zeros(12), goal, steps=80, learn=True)
    assert res.errors[0] > 0.01
    assert res.final_error < 1e-3 * res.errors[0]
    assert ActionSource.SATURATED in res.sources()  # far from the goal the step is capped


def test_controller_output_is_the_dictionary_displacement() -> None:
    d, J = linear_dictionary()
    c = DictionaryController(d, eta=0.2, max_step_m=1.0, sparsity=DEFAULT_SPARSITY)
    s, goal = np.zeros(12), J @ (0.001 * np.ones(A))
    a = c.act(s, goal)
    alpha = SparseCoder(d.Ds).code(0.2 * (goal - s), np.zeros(d.size))
    np.testing.assert_allclose(a.dr, d.Dr.T @ alpha, rtol=1e-9, atol=1e-15)
    assert a.source is ActionSource.MEAN and a.variance == 0.0
    assert c.act(s).source is ActionSource.HOLD  # no goal set


def test_controller_goal_sequence_runs_to_the_end_and_holds() -> None:
    d, J = linear_dictionary()
    c = DictionaryController(d, eta=0.5, max_step_m=0.005)
    targets = [0.004 * np.eye(A)[0], 0.004 * np.eye(A)[1]]
    c.reset_goals(GoalSet(np.stack([J @ t for t in targets]), GoalMode.SEQUENCE, tolerance=1e-4))
    plant = LinearPlant(J)
    s = np.zeros(12)
    visited = []
    for _ in range(200):
        a = c.act(s)
        if c.last_goal_index is not None and (not visited or visited[-1] != c.last_goal_index):
            visited.append(c.last_goal_index)
        s = s + plant.step(a.dr)
        if a.source is ActionSource.HOLD:
            break
    assert visited == [0, 1]
    assert a.source is ActionSource.HOLD and c.goal_set is not None and c.goal_set.done
    np.testing.assert_allclose(s, J @ targets[1], atol=1e-4)
    c.reset(np.zeros(12))  # a single goal replaces the set
    assert c.goal_set is None


def test_save_load_and_registry(tmp_path: Path) -> None:
    d, _ = linear_dictionary()
    p = d.save(tmp_path / "dict.npz")
    back = VisualFeedbackDictionary.load(p)
    np.testing.assert_array_equal(back.Ds, d.Ds)
    np.testing.assert_array_equal(back.Dr, d.Dr)
    assert back.meta["metrics"] == d.meta["metrics"] and back.meta["feature_dim"] == 12
    cfg = build(
        ControllerConfig,
        {"name": "dictionary", "eta": 0.3, "dictionary": {"model_path": str(p), "sparsity": 0.1}},
    )
    c = make_controller(cfg, 12, A)
    assert isinstance(c, DictionaryController)
    assert (c.eta, c.coder.sparsity, c.name) == (0.3, 0.1, "dictionary")
    with pytest.raises(ValueError, match="^action_dim: the dictionary"):
        make_controller(cfg, 12, 3)
    with pytest.raises(ValueError, match="^feature_dim: the dictionary"):
        load_dictionary_controller(p, 11, A, eta=0.1, max_step_m=0.005)
    with pytest.raises(ConfigError) as info:
        build(ControllerConfig, {"name": "dictionary"}, source="x.toml", prefix="controller")
    assert info.value.field == "controller.dictionary.model_path"


def test_load_refuses_bad_dictionaries(tmp_path: Path) -> None:
    p = tmp_path / "d.npz"
    write_model_file(p, "dictionary", {"Ds": np.zeros((2, 3)), "Dr": np.ones((2, A))}, {})
    with pytest.raises(ModelFileError, match="zero feature change"):
        VisualFeedbackDictionary.load(p)
    write_model_file(p, "dictionary", {"Ds": np.ones((2, 3)), "Dr": np.ones((3, A))}, {})
    with pytest.raises(ModelFileError, match="N = 2 elsewhere"):
        VisualFeedbackDictionary.load(p)
    write_model_file(p, "forest", {"Ds": np.ones((2, 3)), "Dr": np.ones((2, A))}, {})
    with pytest.raises(ModelFileError, match="expected 'dictionary'"):
        VisualFeedbackDictionary.load(p)


def test_controller_set_mode_uses_its_own_command_not_the_feature_distance() -> None:
    """SET mode ranks goals by the command the dictionary would give (‖H(η(s_i − s))‖), not
    by how far they are in feature space: on a linear plant, a goal along the plant's weak
    direction is nearer in features but needs the larger motion."""
    d, J = linear_dictionary()
    _, sv, Vt = np.linalg.svd(J, full_matrices=False)
    a, b = 0.02 * Vt[-1], 0.01 * Vt[0]  # a: weakest direction, b: strongest
    goals = np.stack([J @ a, J @ b])
    s = np.zeros(J.shape[0])
    assert np.linalg.norm(goals[0]) < np.linalg.norm(goals[1])  # goal 0 is nearer
    c = DictionaryController(d, eta=0.5, max_step_m=1.0)
    c.reset_goals(GoalSet(goals, GoalMode.SET))
    act = c.act(s)
    assert c.last_goal_index == 1
    # …and the command is the one toward goal 1 (about η·b).
    assert np.linalg.norm(act.dr - 0.5 * b) < 0.5 * np.linalg.norm(0.5 * b)
