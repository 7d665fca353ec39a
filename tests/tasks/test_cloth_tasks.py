"""The paper's three cloth tasks: expert formula on known hand positions, and the registry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rtdom.tasks.cloth_tasks import TASKS, expert_action, get_task, hand_normal, task_names

EXACT = 1e-12  # m: pure arithmetic

# The world's rest hands (rtdom.hal.scene): the robot's corners rest at x = 0.40 m.
V2_REST = np.array([0.75, 0.15, 0.2])
V3_REST = np.array([0.75, -0.15, 0.2])


def test_registry_lists_the_papers_tasks() -> None:
    assert task_names() == ("straight", "bent", "twisted")
    assert TASKS["straight"].distance_m == 0.35
    assert TASKS["bent"].distance_m == 0.175
    assert TASKS["twisted"].swap and not TASKS["bent"].swap


def test_bad_task_name_is_refused_with_the_valid_names() -> None:
    with pytest.raises(ValueError, match="straight, bent, twisted") as e:
        get_task("folded")
    assert "'folded'" in str(e.value)
    with pytest.raises(ValueError, match="valid tasks"):
        expert_action("Straight", V2_REST, V3_REST)


def test_straight_on_the_papers_layout_gives_back_the_rest_corners() -> None:
    # Paper: v0=(0,0,0), v1=(0.3,0,0), v2=(0,0.35,0), v3=(0.3,0.35,0).
    r = expert_action("straight", np.array([0.0, 0.35, 0.0]), np.array([0.3, 0.35, 0.0]))
    np.testing.assert_allclose(r, [0.0, 0.0, 0.0, 0.3, 0.0, 0.0], atol=EXACT)


@pytest.mark.parametrize(
    ("task", "v0", "v1"),
    [
        ("straight", (0.40, 0.15, 0.2), (0.40, -0.15, 0.2)),
        ("bent", (0.575, 0.15, 0.2), (0.575, -0.15, 0.2)),
        ("twisted", (0.575, -0.15, 0.2), (0.575, 0.15, 0.2)),
    ],
)
def test_expert_at_the_worlds_rest_hands(task: str, v0: tuple, v1: tuple) -> None:
    r = expert_action(task, V2_REST, V3_REST)
    np.testing.assert_allclose(r[:3], v0, atol=EXACT)
    np.testing.assert_allclose(r[3:], v1, atol=EXACT)


def test_expert_on_tilted_hands_exact_numbers() -> None:
    v2 = np.array([0.7, 0.1, 0.25])
    v3 = np.array([0.8, -0.1, 0.15])
    # (v3 - v2) x z = (0.1, -0.2, -0.1) x (0, 0, 1) = (-0.2, -0.1, 0) -> n = (-2, -1, 0)/sqrt(5)
    n = np.array([-2.0, -1.0, 0.0]) / math.sqrt(5.0)
    np.testing.assert_allclose(hand_normal(v2, v3), n, atol=EXACT)
    straight = expert_action("straight", v2, v3)
    np.testing.assert_allclose(
        straight,
        [0.7 - 0.7 / math.sqrt(5), 0.1 - 0.35 / math.sqrt(5), 0.25]
        + [0.8 - 0.7 / math.sqrt(5), -0.1 - 0.35 / math.sqrt(5), 0.15],
        atol=EXACT,
    )
    bent = expert_action("bent", v2, v3)
    np.testing.assert_allclose(bent[:3], v2 + 0.175 * n, atol=EXACT)
    np.testing.assert_allclose(bent[3:], v3 + 0.175 * n, atol=EXACT)
    twisted = expert_action("twisted", v2, v3)
    np.testing.assert_allclose(twisted[:3], v3 + 0.175 * n, atol=EXACT)
    np.testing.assert_allclose(twisted[3:], v2 + 0.175 * n, atol=EXACT)
    # Straight keeps the 0.35 m side, whatever the hands' heights.
    assert np.linalg.norm(straight[:2] - v2[:2]) == pytest.approx(0.35, abs=EXACT)


def test_expert_commutes_with_translation_and_rotation_about_z() -> None:
    v2 = np.array([0.7, 0.1, 0.25])
    v3 = np.array([0.8, -0.1, 0.15])
    c, s = math.cos(0.7), math.sin(0.7)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    t = np.array([0.1, -0.3, 0.05])
    for name in task_names():
        r = expert_action(name, v2, v3)
        r2 = expert_action(name, R @ v2 + t, R @ v3 + t)
        np.testing.assert_allclose(r2[:3], R @ r[:3] + t, atol=1e-12)
        np.testing.assert_allclose(r2[3:], R @ r[3:] + t, atol=1e-12)


def test_bad_hands_are_refused_naming_the_argument() -> None:
    with pytest.raises(ValueError, match="v2_m, v3_m"):
        expert_action("bent", np.array([0.5, 0.0, 0.1]), np.array([0.5, 0.0, 0.3]))
    with pytest.raises(ValueError, match="v3_m"):
        expert_action("bent", V2_REST, np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="v2_m"):
        expert_action("bent", np.zeros(2), V3_REST)
