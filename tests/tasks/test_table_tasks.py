"""The cloth on the table and the paper's benchmarks 4-6 (:mod:`rtdom.tasks.table_tasks`).

Real MuJoCo throughout: the table world is built and stepped, the goals are made by the
tasks' scripted gripper motions on fresh worlds (tuning seeds), and each success test is
checked on a constructed success and a constructed failure.
"""

from __future__ import annotations

import numpy as np
import pytest

from rtdom.hal.scene import (
    HOME_Q_TABLE_RAD,
    HOME_TCP_RPY_BASE_RAD,
    TABLE_TCP_POS_BASE_M,
    home_q_rad,
)
from rtdom.hal.world import World
from rtdom.motion.description import compose_flange_pose, flange_to_tcp
from rtdom.schema import ConfigError
from rtdom.tasks import table_tasks as tt
from rtdom.tasks.catalogue import TASKS
from rtdom.tasks.eval_dictionary import main as eval_dictionary_main
from rtdom.tasks.eval_dictionary_loop import task_object
from rtdom.tasks.recorder import RandomMotionController
from rtdom.tasks.study import study_config


def _rpy_matrix(rpy: tuple[float, float, float]) -> np.ndarray:
    r, p, y = rpy
    Rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    Rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def test_table_home_puts_the_tcps_on_the_table_corners() -> None:
    R_home = _rpy_matrix(HOME_TCP_RPY_BASE_RAD)
    for arm, q in HOME_Q_TABLE_RAD.items():
        T = compose_flange_pose(arm, np.asarray(q)) @ flange_to_tcp()
        assert np.allclose(T[:3, 3], TABLE_TCP_POS_BASE_M[arm], atol=1e-6)
        assert np.allclose(T[:3, :3], R_home, atol=1e-6)


def test_table_start_is_for_the_cloth_only() -> None:
    with pytest.raises((ValueError, ConfigError), match="object_start"):
        study_config("towel", {"world": {"object_start": "table"}})


def test_the_lying_cloth_stays_on_the_table_and_settles() -> None:
    cfg = study_config("cloth_table_fold")
    assert home_q_rad(cfg.world) is HOME_Q_TABLE_RAD
    with World(cfg.world) as w:
        assert w.grasp_names == ("v0", "v1")  # the near corners only: no human
        assert w.human is None
        r = w.layout.object.radius_m
        for _ in range(30):  # 1 s beyond the reset's settling, grippers still
            w.step()
            z = w.vertex_positions()[:, 2]
            assert z.min() > -0.001  # never through the table
        before = w.vertex_positions()
        w.step()
        speed = np.linalg.norm(w.vertex_positions() - before, axis=1).max() / 0.0333
        v = w.vertex_positions()
        assert speed < 0.001  # settled: < 1 mm/s
        assert v[:, 2].max() < 0.006  # lying flat, nothing flew off
        assert v[:, 2].min() > r - 0.0005  # at most 0.5 mm into the table top
        assert v[:, 0].min() > 0.29 and v[:, 0].max() < 0.66  # where the layout put it
        assert w.max_grasp_error_m() < 0.001
        assert np.allclose(
            w.tcp_positions_base().reshape(2, 3),
            [TABLE_TCP_POS_BASE_M["left"], TABLE_TCP_POS_BASE_M["right"]],
            atol=0.001,
        )


def test_fold_success_on_the_goal_and_not_on_the_flat_start() -> None:
    goal = tt.fold_goal(0)
    flat = tt.flat_goal(0)
    assert goal.vertices_m[:, 2].max() > 0.02  # a layer really lies folded over
    rng = np.random.default_rng(0)
    near = goal.vertices_m + rng.normal(0.0, 0.003, goal.vertices_m.shape)
    assert tt.fold_success(near, goal)
    assert not tt.fold_success(flat.vertices_m, goal)
    assert np.linalg.norm(goal.r_m[:3] - [0.44, 0.15, 0.01]) < 0.08  # grippers over the cloth


def test_place_success_inside_the_region_and_not_at_the_start() -> None:
    goal = tt.place_goal(2)  # dx -0.050 m, dy -0.042 m
    start = tt.flat_goal(2)
    assert tt.place_success(goal.vertices_m, goal)
    assert tt.place_success(goal.vertices_m + [0.01, -0.01, 0.0], goal)  # inside the margin
    assert not tt.place_success(start.vertices_m, goal)  # not moved: outside the region
    assert not tt.place_success(goal.vertices_m + [0.03, 0.0, 0.0], goal)


def test_flatten_success_on_a_moved_flat_cloth_and_not_on_the_crumpled_start() -> None:
    goal = tt.flat_goal(0)
    v = goal.vertices_m
    c = v.mean(axis=0)
    a = np.radians(10.0)
    R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    moved = (v - c) @ R.T + c + [0.04, -0.02, 0.0]  # flat, turned 10° and shifted
    assert tt.flatten_success(moved, goal)
    assert not tt.fold_success(moved, goal)  # the fold test is on absolute positions
    start = tt.flatten_start(0)
    assert start.vertices_m[:, 2].max() > 0.02  # crumpled: bunched and folded up
    assert not tt.flatten_success(start.vertices_m, goal)


def test_scripted_start_is_followed_before_the_random_targets() -> None:
    script = np.tile([0.30, 0.15, 0.05, 0.30, -0.15, 0.05], (3, 1))
    lo = np.array([[0.25, 0.03, 0.0], [0.25, -0.27, 0.0]])
    hi = np.array([[0.52, 0.27, 0.12], [0.52, -0.03, 0.12]])
    c = RandomMotionController(6, lo, hi, step_m=0.003, seed=0, script=script)
    r = np.array([0.30, 0.15, 0.005, 0.30, -0.15, 0.005])
    c.set_state(r)
    for _ in range(3):
        a = c.act(np.zeros(6))
        assert np.allclose(
            a.dr / np.linalg.norm(a.dr), (script[0] - r) / np.linalg.norm(script[0] - r)
        )
    a = c.act(np.zeros(6))  # the first random target
    assert not np.allclose(
        a.dr / np.linalg.norm(a.dr), (script[0] - r) / np.linalg.norm(script[0] - r)
    )
    with pytest.raises(ValueError, match="script"):
        RandomMotionController(6, lo, hi, step_m=0.003, seed=0, script=np.zeros((3, 5)))


def test_table_tasks_are_dictionary_tasks_not_catalogue_tasks(
    capsys: pytest.CaptureFixture[str],
) -> None:
    for name, t in tt.TABLE_TASKS.items():
        assert name not in TASKS  # so `rtdom eval control --task all` does not run them
        assert task_object(name) == t.obj
    assert eval_dictionary_main(["--task", "cloth_crumple"]) == 2
    err = capsys.readouterr().err
    assert "unknown task 'cloth_crumple'" in err
    assert "cloth_flatten, cloth_fold, cloth_place" in err and "towel_bend" in err
    assert len(err.strip().splitlines()) == 1
    with pytest.raises(ValueError, match="valid: cloth_flatten, cloth_fold, cloth_place"):
        tt.get_table_task("nope")


def test_closed_loop_reports_the_table_tasks_own_success_test() -> None:
    """Real world, real HOG, the daemon's loop on the folding task: a dictionary that
    commands nothing (zero Δr) keeps the cloth where it lies; against a goal at the start
    state the task's own test passes, against the same goal with the cloth 3 cm higher (RMS
    30 mm) it fails; both converge in configuration (the grippers do not move)."""
    from rtdom.runtime.lockstep import make_lockstep
    from rtdom.tasks.eval_dictionary_loop import (
        GoalState,
        feature_config,
        run_dictionary_episode,
        summarise_episodes,
    )

    with make_lockstep(feature_config("cloth_fold", ("hog",)), seed=3) as run:
        sample = run.features.latest()
        blocks = {"hog": sample.values.copy()}
        r0 = run.world.tcp_positions_base().reshape(6)
        v0 = run.world.vertex_positions()
    rng = np.random.default_rng(0)
    Ds, Dr = rng.normal(size=(8, blocks["hog"].size)), np.zeros((8, 6))
    zero = np.zeros((2, 3))
    here = GoalState("cloth_fold", 3, blocks, r0, zero, v0)
    lifted = GoalState("cloth_fold", 3, blocks, r0, zero, v0 + [0.0, 0.0, 0.03])
    kw = {"alpha": 0.005, "time_limit_s": 0.5, "tolerance_m": 0.01, "hold_ticks": 5}
    ok = run_dictionary_episode("cloth_fold", "hog", ("hog",), here, Ds, Dr, {"hog": 1.0}, **kw)
    bad = run_dictionary_episode("cloth_fold", "hog", ("hog",), lifted, Ds, Dr, {"hog": 1.0}, **kw)
    assert ok["converged"] and bad["converged"]
    assert ok["task_success"] is True and ok["final_vertex_rms_mm"] < 1.0
    assert bad["task_success"] is False and bad["final_vertex_rms_mm"] > 29.0
    assert summarise_episodes([ok, bad])["task_successes"] == 1
    with pytest.raises(ValueError, match="no scripted goal motion"):
        tt.goal_plan("towel_bend", 3)


def test_flattening_episode_starts_from_its_crumpling_made_through_the_loop(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Flattening's goal is the flat cloth of the reset at the table home; its episode first
    follows the seed's scripted start through the loop (here a short stand-in: the near edge
    lifted 2 cm, so the test stays cheap), then the dictionary: the start errors are at the
    end of the script, and a dictionary that commands nothing leaves the edge lifted."""
    from rtdom.tasks.eval_dictionary_loop import goal_state, run_dictionary_episode

    goal = goal_state("cloth_flatten", 3, 0.01, ("hog",))
    home = np.array([TABLE_TCP_POS_BASE_M[a] for a in ("left", "right")]).reshape(6)
    np.testing.assert_allclose(goal.r_m, home, atol=1e-4)
    np.testing.assert_array_equal(goal.vertices_m, tt.flat_goal(3).vertices_m)
    lift = home + np.tile([0.0, 0.0, 0.02], 2)
    script = np.array([home + (k + 1) / 10 * (lift - home) for k in range(10)] + [lift] * 5)
    monkeypatch.setattr(tt, "start_script", lambda task, seed: script)
    rng = np.random.default_rng(0)
    Ds, Dr = rng.normal(size=(8, goal.blocks["hog"].size)), np.zeros((8, 6))
    kw = {"alpha": 0.005, "time_limit_s": 0.2, "tolerance_m": 0.01, "hold_ticks": 3}
    ep = run_dictionary_episode("cloth_flatten", "hog", ("hog",), goal, Ds, Dr, {"hog": 1.0}, **kw)
    # Both TCPs 2 cm up: 28 mm (6-D) from r*, the servo a few ticks behind the script.
    assert 20.0 < ep["start_config_error_mm"] < 30.0
    assert ep["start_feature_error"] > 0.0  # the goal is not the start any more
    assert ep["ticks"] == 6 and not ep["converged"]
    # The lifted edge is still flat by the task's test (a planar fit, RMS over all vertices),
    # but the cloth is not where the reset laid it.
    assert ep["task_success"] is True and ep["final_vertex_rms_mm"] > 2.0
