"""The controller loop closes on the simulated world in lockstep (FO-GPR, baselines)."""

from __future__ import annotations

import numpy as np
import pytest

from rtdom.config import Config, loads
from rtdom.runtime.goals import Goal, GoalStatus
from rtdom.runtime.lockstep import LockstepRun, make_lockstep
from rtdom.tasks.shapes import DEFAULT_OFFSETS_M, goal_from_offsets
from rtdom.vocabulary import EventKind

#: Feature-space tolerance of the goals [m] (centroid in m, distance in m²).
GOAL_TOL = 0.002


def task_config(obj: str, controller: str = "fogpr") -> Config:
    return loads(
        f"""
[world]
object = "{obj}"
[world.human]
enabled = false
[perception]
features = ["centroid", "distance(0,1)"]
[controller]
name = "{controller}"
"""
    )


def goal_features(cfg: Config) -> np.ndarray:
    return goal_from_offsets(cfg, DEFAULT_OFFSETS_M)


def servo_to(run: LockstepRun, goal: np.ndarray, max_ticks: int) -> list[float]:
    run.step()
    assert run.loop.set_goal(Goal.single(goal, GOAL_TOL, timeout_s=60.0)) is None
    errors = []
    for _ in range(max_ticks):
        run.step()
        errors.append(run.loop.out.feature_error)
        if run.loop.goals.status is not GoalStatus.ACTIVE:
            break
    return errors


def random_offsets(seed: int) -> np.ndarray:
    """Gripper offsets [m] for a goal shape: forward, sideways and up/down, seeded."""
    rng = np.random.default_rng(seed)
    offsets = rng.uniform(-1.0, 1.0, (2, 3)) * np.array([0.05, 0.01, 0.05])
    offsets[:, 0] = np.abs(offsets[:, 0])
    return offsets


def check_reaches(cfg: Config, offsets: np.ndarray) -> None:
    goal = goal_from_offsets(cfg, offsets)
    with make_lockstep(cfg) as run:
        start_error = float(np.linalg.norm(goal - run.features.latest().values))
        assert start_error > 2 * GOAL_TOL  # a real task, not already solved
        errors = servo_to(run, goal, max_ticks=600)
        assert run.loop.goals.status is GoalStatus.REACHED, f"error stayed at {errors[-1]:.4f}"
        assert run.loop.ik_failures == 0
        # The grippers stayed inside the envelope the whole time.
        sep = np.linalg.norm(run.loop.r_cmd[0] - run.loop.r_cmd[1])
        assert cfg.envelope.min_separation_m <= sep <= cfg.envelope.max_separation_m
        if run.loop.controller.name == "fogpr":
            assert run.loop.learned > 10  # it learned online from its own motion


@pytest.mark.parametrize("seed", [None, 1, 2, 3])
def test_fogpr_drives_the_towel_feature_error_below_tolerance(seed: int | None) -> None:
    """The paper's FO-GPR task: rolled towel, [centroid, distance(p0, p1)]."""
    offsets = DEFAULT_OFFSETS_M if seed is None else random_offsets(seed)
    check_reaches(task_config("towel"), offsets)


def test_same_seed_same_trajectory() -> None:
    cfg = task_config("towel")
    goal = goal_features(cfg)
    trajectories = []
    for _ in range(2):
        with make_lockstep(cfg) as run:
            servo_to(run, goal, max_ticks=40)
            trajectories.append((run.loop.q_target.copy(), run.world.marker_positions().copy()))
    assert np.array_equal(trajectories[0][0], trajectories[1][0])
    assert np.array_equal(trajectories[0][1], trajectories[1][1])


def test_stale_features_hold_the_arms() -> None:
    """With the feature source frozen (old stamps), the loop commands nothing new."""
    cfg = task_config("towel")
    goal = goal_features(cfg)
    with make_lockstep(cfg) as run:
        servo_to(run, goal, max_ticks=5)
        frozen = run.features.latest()
        run.features.capture = lambda: frozen  # type: ignore[method-assign]  # camera stops
        q_before = run.loop.q_target.copy()
        for _ in range(10):  # 10 ticks = 333 ms > feature_max_age_s (100 ms)
            run.step()
        assert run.loop.out.hold.name == "STALE_FEATURES"
        assert run.loop.out.mode.name == "HOLDING"
        q_after = run.loop.q_target.copy()
        run.step()
        assert np.array_equal(run.loop.q_target, q_after)
        assert not np.array_equal(q_before, q_after)  # it moved before the features froze
        kinds = [e.kind for e in run.loop.events]
        assert EventKind.STALE_FEATURES in kinds
