"""The forest's action-error readings and yardsticks on constructed data (pure math)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rtdom.tasks.action_error import (
    READINGS,
    action_errors,
    constant_closed_form,
    constant_errors,
    readings_table,
)

# Two expert actions with norms 5 m and 10 m, predicted 5 cm and 30 cm off: every reading
# has a different value, so a reading computed by another's formula cannot pass.
Y = np.array([[3.0, 4.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 10.0]])
P = Y.copy()
P[0, 0] += 0.05
P[1, 5] -= 0.3
# By hand: ‖e‖ = (0.05, 0.3) m, ‖e‖² = (0.0025, 0.09) m², ‖r*‖ = (5, 10) m, A = 6.
BY_HAND = {
    "relative_action_error": 100 * (0.05 / 5 + 0.3 / 10) / 2,  # 2.0 %
    "paper_err": 100 * (0.0025 + 0.09) / 2 / 6,  # 0.7708… (100·m²)
    "paper_err_norm": 100 * (0.0025 / 5 + 0.09 / 10) / 2,  # 0.475 (100·m)
    "squared_relative_action_error": 100 * (0.0025 + 0.09) / (25 + 100),  # 0.074 %
    "mean_action_error_mm": 1000 * (0.05 + 0.3) / 2,  # 175 mm
}


def test_each_reading_has_its_hand_computed_value() -> None:
    e = action_errors(P, Y)
    for key, value in BY_HAND.items():
        assert e[key] == pytest.approx(value, rel=1e-12), key
    spread = math.sqrt(np.mean(np.sum((Y - Y.mean(axis=0)) ** 2, axis=1)))
    assert e["task_scale_error_percent"] == pytest.approx(
        100 * math.sqrt((0.0025 + 0.09) / 2) / spread
    )


def test_the_readings_differ_so_a_swap_is_caught() -> None:
    """The constructed values are pairwise far apart: swapping any two readings' formulas
    (or their keys) moves each by more than the test's tolerance."""
    vals = [BY_HAND[r.key] for r in READINGS]
    assert len(READINGS) == 4
    for i in range(len(vals)):
        for j in range(i + 1, len(vals)):
            assert abs(vals[i] - vals[j]) > 0.1 * max(vals[i], vals[j])


def test_paper_err_scales_with_the_unit_and_the_ratios_do_not() -> None:
    """Eq. err is a squared error over |r*|: in mm it grows 10⁶× (|r*| = dim) and 10³×
    (|r*| = ‖r*‖), while the norm and squared ratios are dimensionless."""
    m, mm = action_errors(P, Y), action_errors(1000 * P, 1000 * Y)
    assert mm["paper_err"] == pytest.approx(1e6 * m["paper_err"])
    assert mm["paper_err_norm"] == pytest.approx(1e3 * m["paper_err_norm"])
    for key in ("relative_action_error", "squared_relative_action_error"):
        assert mm[key] == pytest.approx(m[key])


def test_constant_predictor_equals_its_closed_form() -> None:
    """Training actions c ± δu, c ± δw with u, w unit vectors orthogonal to c: their mean is
    c, every ‖r*‖ is √(‖c‖² + δ²) and every error is δ, so the constant predictor scores
    100 δ/√(‖c‖²+δ²) in the norm ratio and 100 δ²/(‖c‖²+δ²) in the squared ratio."""
    c = np.array([0.45, 0.15, 0.2, 0.45, -0.15, 0.2])  # a two-arm TCP pair [m]
    u = np.array([0.0, 0.0, 0.0, 0.0, 0.8, 0.6])
    u = u - (u @ c) / (c @ c) * c
    u /= np.linalg.norm(u)
    w = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    w = w - (w @ c) / (c @ c) * c - (w @ u) * u
    w /= np.linalg.norm(w)
    d = 0.04  # 4 cm spread
    train = np.stack([c + d * u, c - d * u, c + d * w, c - d * w])
    np.testing.assert_allclose(train.mean(axis=0), c, atol=1e-15)
    e = constant_errors(train.mean(axis=0), train)
    n2 = float(c @ c) + d**2
    assert e["relative_action_error"] == pytest.approx(100 * d / math.sqrt(n2))
    assert e["squared_relative_action_error"] == pytest.approx(100 * d**2 / n2)
    assert e["paper_err"] == pytest.approx(100 * d**2 / 6)
    assert e["paper_err_norm"] == pytest.approx(100 * d**2 / math.sqrt(n2))
    assert e["mean_action_error_mm"] == pytest.approx(1000 * d)


def test_constant_predictor_closed_form_on_random_training_data() -> None:
    rng = np.random.default_rng(3)
    train = np.array([0.4, 0.2, 0.2, 0.4, -0.2, 0.2]) + 0.05 * rng.standard_normal((200, 6))
    e = constant_errors(train.mean(axis=0), train)
    for key, value in constant_closed_form(train).items():
        assert e[key] == pytest.approx(value, rel=1e-12), key
    # Why the squared ratio is weak: a 5 cm-per-coordinate spread around a 0.6 m offset is
    # "0.5 %" for a predictor that ignores its input.
    assert e["squared_relative_action_error"] < 5.0 < e["relative_action_error"]


def test_bad_shapes_are_refused_naming_the_arguments() -> None:
    with pytest.raises(ValueError, match="pred, expert"):
        action_errors(P[:, :3], Y)
    with pytest.raises(ValueError, match="mean_action"):
        constant_errors(np.zeros(3), Y)


def test_the_table_puts_each_reading_in_its_row_and_column() -> None:
    """Forest, constant and late-expert figures land in their own column of the row of
    their own reading; a missing yardstick prints '-'."""
    forest = {r.key: 1.0 + i for i, r in enumerate(READINGS)}
    forest["mean_action_error_mm"] = 30.0
    constant = {k: 10.0 * v for k, v in forest.items()}
    text = readings_table(forest, constant, None)
    lines = text.splitlines()
    assert lines[0].split()[:2] == ["reading", "unit"]
    for i, r in enumerate(READINGS):
        (row,) = [ln for ln in lines if ln.startswith(r.label)]
        cells = row[len(r.label) :].split()
        assert cells[:4] == [r.unit, f"{1.0 + i:.4f}", f"{10.0 * (1.0 + i):.4f}", "-"]
        assert ("0.4954" in cells) == r.key.startswith("paper_err")
