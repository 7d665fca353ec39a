"""Task (f), towel folding: the 135-D FPFH of the towel's surface, its success criterion, and
the initial exploration every controller takes in (real lockstep runs, a few simulated
seconds each)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rtdom.tasks.catalogue import HELD_OUT_FIRST_SEED, TASKS
from rtdom.tasks.eval_control import CONTROLLERS, episode_specs
from rtdom.tasks.study import GoalRange, run_episode, study_config

FOLD = TASKS["towel_fold"]
HOME_GOAL = GoalRange.home()


def test_the_feature_is_the_135_d_fpfh_of_every_vertex_of_the_simulated_towel() -> None:
    from rtdom.runtime.lockstep import make_lockstep

    with make_lockstep(study_config(FOLD.obj)) as run:
        run.run(3)
        s = run.features.latest()
        n_vertices = run.world.layout.object.n_vertices
        assert s.valid, s.reason
        assert s.values.shape == (135,) and np.all(np.isfinite(s.values))
        # Three 45-bin histograms, each a distribution over the towel's points.
        np.testing.assert_allclose(s.values.reshape(3, 45).sum(axis=1), 1.0, atol=1e-9)
        assert np.all(s.values >= 0.0)
        # Fractions of the 195 vertices, not of the four markers.
        assert n_vertices == 195
        counts = s.values * n_vertices
        np.testing.assert_allclose(counts[counts > 0].min() % 1.0, 0.0, atol=0.02)


def test_ground_truth_vertices_are_refused_with_tracked_markers() -> None:
    from rtdom.runtime.lockstep import make_lockstep

    with pytest.raises(ValueError, match="perception.points.cloud"):
        make_lockstep(study_config(FOLD.obj), tracked=True)


def test_every_controller_of_the_fold_explores_first_and_the_bending_tasks_do_not() -> None:
    specs = episode_specs([FOLD], list(CONTROLLERS.values()), [HELD_OUT_FIRST_SEED])
    assert {s.variant: s.explore_ticks for s in specs} == {
        f"towel_fold/{c}": FOLD.explore_ticks for c in CONTROLLERS
    }
    bend = episode_specs([TASKS["towel_bend"]], [CONTROLLERS["fogpr"]], [HELD_OUT_FIRST_SEED])
    assert bend[0].explore_ticks == 0


def test_success_criterion_on_a_constructed_success_and_failure() -> None:
    """The home shape as the goal is met within 1 s (success); a fold goal is not met in
    0.5 s (failure: its error stays above the tolerance); reaching it late does not count."""
    task = dataclasses.replace(
        FOLD, goal_range=HOME_GOAL, time_limit_s=1.0, min_start_error=0.0, explore_ticks=0
    )
    (ok_spec,) = episode_specs([task], [CONTROLLERS["linear"]], [HELD_OUT_FIRST_SEED])
    ok = run_episode(ok_spec)
    assert ok.reached and task.succeeded(ok)
    assert ok.final_error <= FOLD.tolerance

    short = dataclasses.replace(FOLD, time_limit_s=0.5, explore_ticks=0)
    (bad_spec,) = episode_specs([short], [CONTROLLERS["linear"]], [HELD_OUT_FIRST_SEED])
    bad = run_episode(bad_spec)
    assert not bad.reached and not short.succeeded(bad)
    assert bad.start_error >= FOLD.min_start_error and bad.final_error > FOLD.tolerance

    late = dataclasses.replace(ok, ticks=task.max_ticks() + 1)
    assert not task.succeeded(late)


def test_smoke_episode_fogpr_learns_the_exploration_then_the_episode() -> None:
    task = dataclasses.replace(FOLD, time_limit_s=1.0, explore_ticks=20)
    (spec,) = episode_specs([task], [CONTROLLERS["fogpr"]], [HELD_OUT_FIRST_SEED])
    r = run_episode(spec)
    assert r.ticks == 30 and np.isfinite(r.final_error)
    assert len(r.final_features) == 135
    # The model holds the exploration's pairs besides the ones the loop offered it.
    assert r.learned > 0 and r.model_pairs > r.learned
    assert r.model_pairs <= r.learned + task.explore_ticks
