"""The paper's benchmarks 1-3 with the scripted human moving (:mod:`rtdom.tasks.human_tasks`).

Real MuJoCo throughout: the in-air cloth with the human walking is built and stepped, the
goals are made by the scripted tracker on fresh worlds (tuning seeds 0-7), each success test
is checked on a constructed success and a constructed failure, and the multi-goal episode runs
the daemon's loop in lockstep.
"""

from __future__ import annotations

import numpy as np
import pytest

from rtdom.hal.world import World
from rtdom.motion.kinematics import YumiKinematics
from rtdom.tasks import human_tasks as ht
from rtdom.tasks.catalogue import TASKS
from rtdom.tasks.eval_dictionary import main as eval_dictionary_main
from rtdom.tasks.eval_dictionary_loop import task_object
from rtdom.tasks.study import study_config
from rtdom.tasks.table_tasks import TABLE_TASKS

#: The closed loop's default tolerance (6-D) [m]: the tests' success threshold.
TOLERANCE_M = 0.01
PERIOD_S = 1.0 / 30.0


def test_human_tasks_are_dictionary_tasks_refused_by_name_otherwise(
    capsys: pytest.CaptureFixture[str],
) -> None:
    for name, t in ht.HUMAN_TASKS.items():
        assert name not in TASKS and name not in TABLE_TASKS
        assert task_object(name) == t.obj
        cfg = study_config(t.obj)
        assert cfg.world.human.enabled and cfg.world.object == "cloth"
        assert cfg.world.human.max_separation_m <= 0.3 and cfg.world.human.max_speed_m_s < 0.1
    assert eval_dictionary_main(["--task", "human_shirt"]) == 2
    err = capsys.readouterr().err
    assert "unknown task 'human_shirt'" in err
    assert "human tasks: human_fold, human_follow, human_multi_fold" in err
    assert len(err.strip().splitlines()) == 1
    with pytest.raises(ValueError, match="valid: human_fold, human_follow, human_multi_fold"):
        ht.get_human_task("nope")


def test_relative_success_on_constructed_configurations() -> None:
    hands = np.array([[0.72, 0.13, 0.22], [0.74, -0.12, 0.18]])
    rel = ht.stage_offsets("human_fold", 0)[0]
    tcp = hands + rel
    assert ht.relative_error(tcp, hands, rel) == pytest.approx(0.0, abs=1e-12)
    assert ht.relative_success(tcp + 0.004, hands, rel, TOLERANCE_M)  # 6.9 mm (6-D)
    assert not ht.relative_success(tcp + [0.0, 0.0, 0.011], hands, rel, TOLERANCE_M)
    # The test moves with the hands: the same TCPs fail once the human has moved 2 cm.
    assert not ht.relative_success(tcp, hands + [-0.02, 0.0, 0.0], rel, TOLERANCE_M)
    assert ht.relative_success(tcp - [0.02, 0.0, 0.0], hands - [0.02, 0.0, 0.0], rel, TOLERANCE_M)


def test_goal_offsets_follow_the_task() -> None:
    for seed in range(8):
        (fold,) = ht.stage_offsets("human_fold", seed)
        assert ht.FOLD_GAP_M[0] <= -fold[0, 0] <= ht.FOLD_GAP_M[1]
        assert np.allclose(fold[0], fold[1])  # the edge kept parallel to the human's
        multi = ht.stage_offsets("human_multi_fold", seed)
        assert len(multi) == len(ht.MULTI_STAGES) == 3
        assert multi[2][0, 0] > multi[2][1, 0]  # diagonal: the left corner nearer the hand
    assert not np.allclose(ht.stage_offsets("human_fold", 0), ht.stage_offsets("human_fold", 1))
    assert np.allclose(ht.stage_offsets("human_follow", 5)[0], [[-0.30, 0, 0], [-0.30, 0, 0]])


@pytest.mark.parametrize("task", sorted(ht.HUMAN_TASKS))
def test_the_human_moves_and_the_tracked_goal_meets_the_test(task: str) -> None:
    """The human walks (under the paper's constraints) while the scripted tracker reaches
    each goal: at the start (home) no goal's test passes; after tracking it does, though the
    hands have moved; the goals are reachable while the human moves."""
    cfg = study_config(ht.get_human_task(task).obj)
    kin = YumiKinematics(cfg.ik)
    seed = 3
    with World(cfg.world) as w:
        w.reset(seed)
        h_start = ht.hands_base(w)
        tcp_home = w.tcp_positions_base()
        rels = ht.stage_offsets(task, seed)
        for rel in rels:
            assert not ht.relative_success(tcp_home, h_start, rel, TOLERANCE_M)
        prev = h_start
        moved = 0.0
        for rel in rels:
            errors = ht.track(w, kin, rel, ht.GOAL_TICKS, box=ht.envelope_box(cfg))
            assert errors[0] > 0.03  # it starts away from the goal
            assert max(errors[-15:]) <= TOLERANCE_M  # and holds it at the end
            assert ht.relative_success(w.tcp_positions_base(), ht.hands_base(w), rel, TOLERANCE_M)
            h = ht.hands_base(w)
            sep = float(np.linalg.norm(h[0] - h[1]))
            assert 0.10 - 1e-9 <= sep <= 0.30 + 1e-9
            moved = max(moved, float(np.linalg.norm(h - h_start, axis=1).max()))
            prev = h
        assert moved > 0.01  # the human really moved during the episode
        assert not np.allclose(prev, h_start)
        assert w.max_grasp_error_m() < 0.003  # the cloth stayed in both pairs of hands


def test_human_speed_stays_under_the_papers_limit() -> None:
    cfg = study_config(ht.get_human_task("human_fold").obj)
    with World(cfg.world) as w:
        w.reset(1)
        prev = ht.hands_base(w)
        speeds = []
        for _ in range(150):
            w.step()
            h = ht.hands_base(w)
            speeds.append(float(np.abs(h - prev).max()) / PERIOD_S)
            prev = h
    assert 0.01 < max(speeds) < 0.1  # moving, and slower than the paper's 0.1 m/s


def test_stage_tracker_advances_only_after_the_current_goal_held() -> None:
    t = ht.StageTracker(3, 0.01, hold=3)
    # Goal 0: two ticks inside, one out (the run restarts), then three inside.
    for e in (0.005, 0.005, 0.02, 0.005, 0.005):
        assert not t.update(e) and t.current == 0
    assert t.update(0.005) and t.current == 1
    assert t.met_at == [3]
    # Goal 1: never within the tolerance, so goal 2 is never current, however long.
    for _ in range(50):
        assert not t.update(0.5)
    assert t.current == 1 and not t.done
    for _ in range(3):
        t.update(0.0)
    for _ in range(3):
        t.update(0.0)
    assert t.done and t.met == 3 and t.met_at == [3, 56, 59]
    assert not t.update(0.0) and t.met == 3  # nothing after the last goal
    with pytest.raises(ValueError, match="n_goals"):
        ht.StageTracker(0, 0.01, 3)


def test_multi_goal_episode_advances_only_when_the_current_goal_is_met() -> None:
    """Real world, real HOG, the daemon's loop: a dictionary that commands nothing (zero Δr)
    keeps the grippers at home while the human walks. Goals [met, unmet, met] (the second's
    offset 1 m above): the episode meets the first and stays on the second, never reaching
    the third although it would be met; goals [met, met] are both met, in order."""
    from rtdom.runtime.lockstep import make_lockstep
    from rtdom.tasks.eval_dictionary_loop import (
        GoalStage,
        GoalState,
        feature_config,
        run_dictionary_episode,
        summarise_episodes,
    )

    task, seed = "human_multi_fold", 3
    with make_lockstep(feature_config(task, ("hog",)), seed=seed) as run:
        blocks = {"hog": run.features.latest().values.copy()}
        r0 = run.world.tcp_positions_base().reshape(6)
        hands = ht.hands_base(run.world)
    rel0 = r0.reshape(2, 3) - hands
    met = GoalStage(blocks, r0, hands, rel0)
    unmet = GoalStage(blocks, r0, hands, rel0 + [0.0, 0.0, 1.0])
    rng = np.random.default_rng(0)
    Ds, Dr = rng.normal(size=(8, blocks["hog"].size)), np.zeros((8, 6))
    kw = {"alpha": 0.005, "time_limit_s": 0.5, "tolerance_m": 0.2, "hold_ticks": 5}

    def episode(stages: tuple[GoalStage, ...]) -> dict:
        goal = GoalState(task, seed, blocks, r0, np.zeros((2, 3)), stages=stages)
        return run_dictionary_episode(task, "hog", ("hog",), goal, Ds, Dr, {"hog": 1.0}, **kw)

    stuck = episode((met, unmet, met))
    assert stuck["stages_met"] == 1 and not stuck["converged"] and stuck["task_success"] is False
    assert stuck["ticks"] == 45  # the time limit: 0.5 s per goal, three goals
    assert min(stuck["config_errors_mm"][5:]) > 500.0  # scored against the unmet goal since
    done = episode((met, met))
    assert done["stages_met"] == 2 and done["converged"] and done["task_success"] is True
    assert done["stage_met_at_s"] == pytest.approx([PERIOD_S, 6 * PERIOD_S])
    summary = summarise_episodes([stuck, done])
    assert summary["stages_met"] == 3 and summary["stages"] == 5 and summary["converged"] == 1


def test_closed_loop_goal_state_holds_one_render_per_goal_in_turn() -> None:
    from rtdom.tasks.eval_dictionary_loop import goal_state

    g = goal_state("human_multi_fold", 3, TOLERANCE_M, ("hog",))
    assert len(g.stages) == 3 and g.blocks is g.stages[0].blocks
    for st, rel in zip(g.stages, ht.stage_offsets("human_multi_fold", 3), strict=True):
        assert np.allclose(st.rel_m, rel)
        assert ht.relative_success(st.r_m, st.hands_m, st.rel_m, TOLERANCE_M)
    r = [st.r_m for st in g.stages]
    assert np.linalg.norm(r[1] - r[0]) > 0.03 and np.linalg.norm(r[2] - r[1]) > 0.03
    assert not np.allclose(g.stages[0].blocks["hog"], g.stages[2].blocks["hog"])
    assert not np.allclose(g.stages[0].hands_m, g.stages[2].hands_m)  # the human moved
