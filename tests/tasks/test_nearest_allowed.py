"""The nearest TCP pair the envelope allows (:func:`rtdom.tasks.tracking.nearest_allowed`):
the reachable reading of the forest's tracking target for a task whose r* crosses the arms."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtdom.motion.config import EnvelopeConfig
from rtdom.motion.envelope import SafetyEnvelope
from rtdom.tasks.tracking import nearest_allowed

ENV = EnvelopeConfig()  # boxes y ≥ 0.03 (left), ≤ −0.03 (right); separation 0.08–0.34 m
LO = np.r_[ENV.left_box_min_m, ENV.right_box_min_m]
HI = np.r_[ENV.left_box_max_m, ENV.right_box_max_m]


def _allowed(x: np.ndarray) -> bool:
    sep = np.linalg.norm(x[:3] - x[3:])
    return bool(
        np.all(x >= LO - 1e-9)
        and np.all(x <= HI + 1e-9)
        and ENV.min_separation_m - 1e-9 <= sep <= ENV.max_separation_m + 1e-9
    )


def test_an_allowed_pair_is_its_own_nearest() -> None:
    r = np.array([0.45, 0.10, 0.20, 0.45, -0.10, 0.20])
    np.testing.assert_array_equal(nearest_allowed(ENV, r), r)


def test_crossed_arms_go_back_to_their_sides_and_the_minimum_separation() -> None:
    """Left 5 cm right of centre, right 5 cm left: the box clip leaves them 6 cm apart, under
    the 8 cm band, so the nearest allowed pair is ±4 cm, 9 cm from each target."""
    r = np.array([0.45, -0.05, 0.20, 0.45, 0.05, 0.20])
    x = nearest_allowed(ENV, r)
    np.testing.assert_allclose(x, [0.45, 0.04, 0.20, 0.45, -0.04, 0.20], atol=1e-6)
    assert np.linalg.norm(x - r) == pytest.approx(0.09 * np.sqrt(2), abs=1e-6)
    # Nearer than the box clip would be if that were allowed, farther than the clip itself.
    assert np.linalg.norm(np.clip(r, LO, HI) - r) < np.linalg.norm(x - r)


def test_a_pair_too_far_apart_is_drawn_together_symmetrically() -> None:
    r = np.array([0.45, 0.25, 0.20, 0.45, -0.25, 0.20])  # 50 cm apart, band's top 34 cm
    x = nearest_allowed(ENV, r)
    np.testing.assert_allclose(x, [0.45, 0.17, 0.20, 0.45, -0.17, 0.20], atol=1e-6)


def test_rows_are_handled_alike_and_a_bad_shape_is_refused() -> None:
    rows = np.array([[0.45, -0.05, 0.2, 0.45, 0.05, 0.2], [0.45, 0.1, 0.2, 0.45, -0.1, 0.2]])
    out = nearest_allowed(ENV, rows)
    assert out.shape == (2, 6)
    for k in range(2):
        np.testing.assert_allclose(out[k], nearest_allowed(ENV, rows[k]))
    with pytest.raises(ValueError, match=r"\(6,\) or \(n, 6\)"):
        nearest_allowed(ENV, np.zeros(5))


coord = st.floats(-0.4, 0.4, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(
    r=st.lists(coord, min_size=6, max_size=6),
    q=st.lists(st.floats(0.0, 1.0), min_size=6, max_size=6),
)
def test_the_result_is_allowed_and_no_sampled_allowed_pair_is_nearer(
    r: list[float], q: list[float]
) -> None:
    """For any target: the result is allowed, the envelope passes it unchanged from itself
    (a zero step), and an allowed pair drawn in the boxes is never nearer the target."""
    target = np.array(r) + np.r_[0.42, 0.0, 0.22, 0.42, 0.0, 0.22]
    x = nearest_allowed(ENV, target)
    assert _allowed(x)
    env = SafetyEnvelope(ENV)
    assert not np.any(env.limit(x, np.zeros(6)).dr_m)
    other = LO + np.array(q) * (HI - LO)
    if _allowed(other):
        assert np.linalg.norm(x - target) <= np.linalg.norm(other - target) + 1e-7
