"""``rtdom eval dictionary``: the per-frame success criterion, the goal frames, the closed-loop
episodes' success test, and a smoke run.

The criterion and the frame evaluation are pure math (constructed velocities and a linear
"object"); the closed-loop test and the smoke test run in the real MuJoCo world with the real
extractors, at sizes that keep them to a few tens of seconds.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rtdom.cli import main as cli_main
from rtdom.control.base import ActionSource
from rtdom.control.dictionary import DictionaryController, VisualFeedbackDictionary
from rtdom.tasks.eval_dictionary import (
    GOAL_LAG_TICKS,
    MIN_GOAL_DISTANCE_M,
    _build,
    _record_config,
    block_scales,
    evaluate_frames,
    goal_frames,
    main,
    moves_toward,
    record,
)
from rtdom.tasks.eval_dictionary_loop import (
    GoalState,
    ScriptedStart,
    converged_tick,
    run_dictionary_episode,
    summarise_episodes,
)


def test_criterion_counts_a_constructed_good_and_bad_velocity() -> None:
    r = np.array([0.4, 0.15, 0.2, 0.4, -0.15, 0.2])
    r_goal = r + np.array([0.02, 0.0, 0.01, 0.0, -0.01, 0.0])
    good = 0.3 * (r_goal - r) + np.array([0.0, 0.001, 0.0, 0.0, 0.0, 0.0])  # toward, a bit off
    bad = -good  # away from the goal
    orthogonal = np.array([0.0, 0.01, 0.0, 0.0, 0.0, 0.01])  # keeps the distance to first order
    zero = np.zeros(6)  # no command: not a move toward the goal
    assert moves_toward(good, r, r_goal)
    assert not moves_toward(bad, r, r_goal)
    assert not moves_toward(orthogonal, r, r_goal)
    assert not moves_toward(zero, r, r_goal)
    # Row-wise, as the evaluation counts: 2 good of 4.
    dR = np.stack([good, bad, 5.0 * good, zero])
    ok = moves_toward(dR, np.tile(r, (4, 1)), np.tile(r_goal, (4, 1)))
    assert ok.tolist() == [True, False, True, False]
    # The criterion is the sign of the distance's derivative: a small step along a counted
    # velocity does shorten the distance, one along an uncounted one does not.
    d0 = np.linalg.norm(r_goal - r)
    assert np.linalg.norm(r + 1e-3 * good - r_goal) < d0
    assert np.linalg.norm(r + 1e-3 * bad - r_goal) > d0


def test_goal_frames_are_one_per_frame_within_the_lag() -> None:
    n = 200
    R = np.zeros((n, 6))
    R[:, 0] = 0.003 * np.arange(n)  # 3 mm per tick
    R[100:110] = R[100]  # a pause: goals of these frames may be too close
    t, g, skipped = goal_frames(R, seed=3)
    assert t.size + skipped == n
    lag = np.abs(g - t)
    assert np.all((lag >= GOAL_LAG_TICKS[0]) & (lag <= GOAL_LAG_TICKS[1]))
    assert np.all(np.linalg.norm(R[g] - R[t], axis=1) >= MIN_GOAL_DISTANCE_M)
    # Deterministic per seed.
    t2, g2, _ = goal_frames(R, seed=3)
    assert np.array_equal(g, g2)


def test_evaluate_frames_on_a_linear_object() -> None:
    # Features linear in the configuration, s = A r: a dictionary of exact words recovers the
    # direction of every goal; the same words with Δr negated point away from every goal.
    rng = np.random.default_rng(0)
    A = rng.normal(size=(40, 6))
    R = np.cumsum(rng.normal(scale=0.003, size=(120, 6)), axis=0)
    S = R @ A.T
    Dr = rng.normal(scale=0.01, size=(30, 6))
    Ds = Dr @ A.T
    t, g, _ = goal_frames(R, seed=1)
    res = evaluate_frames(Ds, Dr, S, R, t, g, alpha=0.001)
    assert res["frames"] == t.size > 50
    assert res["successes"] == res["frames"]
    assert float(np.median(res["velocity_errors_m"])) < 1e-3  # near exact at a small α
    res_bad = evaluate_frames(Ds, -Dr, S, R, t, g, alpha=0.001)
    assert res_bad["successes"] == 0


def test_bad_arguments_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--features", "sift"]) == 2
    assert "unknown feature 'sift'" in capsys.readouterr().err
    assert main(["--task", "no_such_task"]) == 2
    assert "no_such_task" in capsys.readouterr().err
    assert main(["--seed", "300", "--seeds", "1"]) == 2  # a test seed that trains the dictionary
    assert main(["--seed", "301", "--episodes", "1"]) == 2  # an episode seed that trains it
    assert main(["--episodes", "-1"]) == 2
    assert main(["--episodes", "1", "--time-limit-s", "0"]) == 2
    assert main(["--episodes", "1", "--tolerance-mm", "0"]) == 2
    assert "--tolerance-mm" in capsys.readouterr().err
    assert main(["--episodes", "1", "--sparsity-figure", "x.png"]) == 2


def test_converged_tick_needs_the_tolerance_held() -> None:
    tol = 0.01
    assert converged_tick([0.05, 0.02, 0.009, 0.008, 0.007], tol, 3) == 2
    assert converged_tick([0.05, 0.009, 0.02, 0.009, 0.009], tol, 3) is None  # a pass through
    assert converged_tick([0.01, 0.01], tol, 2) == 0  # at the tolerance counts
    assert converged_tick([], tol, 1) is None


def test_scripted_start_follows_its_targets_then_hands_over() -> None:
    """The scripted start commands ``script[k] − r`` (saturated), holds without a state
    (the script does not advance), then every call is the inner controller's."""
    Ds = np.eye(4)
    Dr = np.array([[0.001 * (k + 1)] * 6 for k in range(4)])
    inner = DictionaryController(VisualFeedbackDictionary(Ds, Dr), eta=1.0, max_step_m=0.01)
    script = np.array([[0.3, 0.15, 0.01, 0.3, -0.15, 0.01], [0.3, 0.15, 0.02, 0.3, -0.15, 0.02]])
    c = ScriptedStart(inner, script, max_step_m=0.003)
    goal = np.array([1.0, 0.0, 0.0, 0.0])
    c.reset(goal)
    assert inner.goal is not None and np.array_equal(inner.goal, goal)
    assert c.act(np.zeros(4)).source is ActionSource.HOLD and c.script_ticks == 0
    r = np.array([0.3, 0.15, 0.0, 0.3, -0.15, 0.0])
    c.set_state(r)
    a = c.act(np.zeros(4))  # 1 cm up per arm, saturated to 3 mm over both
    assert a.source is ActionSource.SATURATED
    np.testing.assert_allclose(a.dr, 0.003 * (script[0] - r) / np.linalg.norm(script[0] - r))
    c.set_state(script[1] - [0, 0, 0.001, 0, 0, 0.001])
    np.testing.assert_allclose(c.act(np.zeros(4)).dr, [0, 0, 0.001, 0, 0, 0.001], atol=1e-12)
    assert not c.scripting
    np.testing.assert_allclose(c.act(np.zeros(4)).dr, inner.act(np.zeros(4)).dr)
    assert np.linalg.norm(c.act(np.zeros(4)).dr) > 0.0  # the dictionary's own step
    with pytest.raises(ValueError, match="script"):
        ScriptedStart(inner, np.zeros((2, 5)), max_step_m=0.003)


def test_closed_loop_counts_a_constructed_success_and_failure() -> None:
    """Real world, real HOG, the daemon's loop: a goal at the start state is a success on the
    first tick; a goal configuration 10 cm away whose features are the start's (nothing to
    servo on: the dictionary commands nothing) is a failure at the time limit."""
    from rtdom.runtime.lockstep import make_lockstep

    train = [record("towel_bend", 300, 40)]
    scales = block_scales(train)
    Ds, Dr = _build(train, "hog", scales, 8, 0, 300, n_init=1)
    with make_lockstep(_record_config("towel_bend"), seed=1000) as run:
        sample = run.features.latest()
        blocks = {b: sample.values[sl].copy() for b, sl in run.features.features.slices.items()}
        r0 = run.world.tcp_positions_base().reshape(6)
    zero = np.zeros((2, 3))
    at_start = GoalState("towel_bend", 1000, blocks, r0, zero)
    far = GoalState("towel_bend", 1000, blocks, r0 + np.array([0.05, 0, 0.05, 0.05, 0, 0.05]), zero)
    kw = {"alpha": 0.005, "time_limit_s": 1.0, "tolerance_m": 0.01, "hold_ticks": 5}
    ok = run_dictionary_episode("towel_bend", "hog", ("hog",), at_start, Ds, Dr, scales, **kw)
    bad = run_dictionary_episode("towel_bend", "hog", ("hog",), far, Ds, Dr, scales, **kw)
    assert ok["converged"] and ok["time_s"] == pytest.approx(1 / 30) and ok["ticks"] == 5
    assert ok["final_config_error_mm"] <= 10.0 and ok["start_config_error_mm"] < 1e-6
    assert not bad["converged"] and bad["time_s"] is None and bad["ticks"] == 30
    assert bad["start_config_error_mm"] == pytest.approx(100.0)
    assert bad["final_config_error_mm"] > 90.0  # no feature error: the loop did not move
    summary = summarise_episodes([ok, bad])
    assert summary["converged"] == 1 and summary["success"] == 0.5
    assert summary["failed_seeds"] == [1000] and summary["time_p50_s"] == pytest.approx(1 / 30)


def test_eval_dictionary_smoke(tmp_path: Path) -> None:
    """Real world, real HOW: one short training and one test recording, the table and the
    figure (the second call reuses the cached recordings)."""
    out = tmp_path / "table.json"
    common = ["--task", "towel_bend", "--seeds", "1", "--train-seeds", "1", "--frames", "40"]
    common += ["--test-frames", "40", "--workers", "1", "--cache", str(tmp_path / "cache")]
    rc = cli_main(
        ["eval", "dictionary", *common, "--features", "how", "--size", "8"]
        + ["--pairs", "300", "--json", str(out)]
    )
    assert rc == 0
    doc = json.loads(out.read_text())
    row = doc["tasks"]["towel_bend"]["table"]["how"]
    assert row["dim"] == 768 and row["words"] <= 8
    assert row["frames"] + row["skipped"] == 40 and row["frames"] > 0
    assert 0.0 <= row["success"] <= 1.0
    # Closed loop: one short episode from the same cached training recording.
    out2 = tmp_path / "loop.json"
    rc = main(
        [*common, "--features", "hog", "--size", "8", "--pairs", "300", "--episodes", "1"]
        + ["--time-limit-s", "0.5", "--json", str(out2)]
    )
    assert rc == 0
    loop = json.loads(out2.read_text())["tasks"]["towel_bend"]["closed_loop"]
    row = loop["hog"]
    ep = row["per_episode"][0]
    assert set(loop) == {"hog"} and row["episodes"] == 1
    assert ep["seed"] == 1000 and ep["ticks"] == 15  # 0.5 s at 30 Hz, not converged
    assert ep["start_config_error_mm"] > 20.0  # the suite's goal is not the start
    png = tmp_path / "fig.png"
    rc = main(
        [*common, "--features", "how", "--pairs", "300", "--sizes", "4,8"]
        + ["--alphas", "0.02,0.2", "--sparsity-figure", str(png)]
    )
    assert rc == 0
    assert png.stat().st_size > 1000
