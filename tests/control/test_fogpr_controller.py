"""The FO-GPR controller: query η·(s* − s), exploration N(μ, (scale·σ)²), learning pairs."""

from __future__ import annotations

import numpy as np
import pytest

from rtdom.control.base import ActionSource, ControllerInputError
from rtdom.control.fogpr import FOGPR, FOGPRController


def trained(exploration: float = 0.0, seed: int = 0) -> FOGPRController:
    c = FOGPRController(
        2,
        2,
        eta=0.5,
        max_step_m=10.0,
        exploration_scale_m=exploration,
        seed=seed,
        gp=FOGPR(2, 2, max_size=50, mean="linear"),
    )
    rng = np.random.default_rng(3)
    for _ in range(40):
        dr = rng.normal(size=2)
        c.learn(np.array([2.0 * dr[0], dr[1] - dr[0]]), dr)
    return c


def test_mean_is_the_gp_at_eta_times_error() -> None:
    c = trained()
    s, goal = np.array([0.3, -0.2]), np.array([1.0, 0.5])
    a = c.act(s, goal)
    mean, var = c.gp.predict(0.5 * (goal - s))
    assert a.source is ActionSource.MEAN
    np.testing.assert_array_equal(a.dr, mean)
    assert a.variance == var
    # with a learned H the step undoes the plant: δs(δr) = (2δr₀, δr₁ − δr₀) ≈ η·(s* − s)
    ds = np.array([2.0 * a.dr[0], a.dr[1] - a.dr[0]])
    np.testing.assert_allclose(ds, 0.5 * (goal - s), atol=0.02)


def test_exploration_is_seeded_and_scaled_by_sigma() -> None:
    s, goal = np.array([0.0, 0.0]), np.array([4.0, -4.0])  # far from the data: σ large
    a1 = trained(exploration=0.5, seed=7).act(s, goal)
    a2 = trained(exploration=0.5, seed=7).act(s, goal)
    a3 = trained(exploration=0.5, seed=8).act(s, goal)
    mean, var = trained().gp.predict(0.5 * (goal - s))
    assert a1.source is ActionSource.SAMPLE
    np.testing.assert_array_equal(a1.dr, a2.dr)  # same seed, same sample
    assert not np.array_equal(a1.dr, a3.dr)
    noise = np.random.default_rng(7).standard_normal(2) * 0.5 * np.sqrt(var)
    np.testing.assert_allclose(a1.dr, mean + noise, rtol=1e-12)


def test_exploration_vanishes_where_the_model_is_certain() -> None:
    c = trained(exploration=0.5)
    S, _ = c.gp.retained()
    s, goal = np.zeros(2), S[0] / 0.5  # query exactly at a training input
    a = c.act(s, goal)
    mean, var = c.gp.predict(S[0])
    assert var < 1e-5
    np.testing.assert_allclose(a.dr, mean, atol=0.5 * np.sqrt(var) * 5)


def test_untrained_explores_around_zero_and_learns() -> None:
    c = FOGPRController(3, 2, eta=1.0, max_step_m=1.0, exploration_scale_m=0.01, seed=1)
    a = c.act(np.zeros(3), np.ones(3))
    assert a.source is ActionSource.SAMPLE and a.variance == 1.0
    assert 0.0 < np.linalg.norm(a.dr) < 0.1
    c.learn(np.ones(3), a.dr)
    assert c.gp.size == 1
    c.clear()
    assert c.gp.size == 0


def test_saturation_keeps_direction() -> None:
    c = FOGPRController(2, 2, eta=1.0, max_step_m=0.1, gp=FOGPR(2, 2, max_size=10))
    c.learn(np.array([1.0, 0.0]), np.array([3.0, 4.0]))
    a = c.act(np.zeros(2), np.array([1.0, 0.0]))
    assert a.source is ActionSource.SATURATED
    np.testing.assert_allclose(a.dr, [0.06, 0.08], rtol=1e-4)


def test_rejected_learn_leaves_the_gp_unchanged() -> None:
    c = trained()
    S0, R0 = c.gp.retained()
    W0 = c.gp.weights
    with pytest.raises(ControllerInputError, match="^dr:"):
        c.learn(np.ones(2), np.array([np.nan, 0.0]))
    with pytest.raises(ControllerInputError, match="^ds:"):
        c.learn(np.ones(3), np.ones(2))
    S1, R1 = c.gp.retained()
    np.testing.assert_array_equal(S0, S1)
    np.testing.assert_array_equal(R0, R1)
    np.testing.assert_array_equal(W0, c.gp.weights)


def test_gp_dimensions_must_match() -> None:
    with pytest.raises(ValueError, match="gp:"):
        FOGPRController(3, 2, eta=1.0, max_step_m=1.0, gp=FOGPR(2, 2))
