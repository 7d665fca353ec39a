"""``rtdom eval dictionary``: the per-frame success criterion, the goal frames, and a smoke run.

The criterion and the frame evaluation are pure math (constructed velocities and a linear
"object"); the smoke test records in the real MuJoCo world with the real HOW extractor, at a
size that keeps it to a few tens of seconds.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rtdom.cli import main as cli_main
from rtdom.tasks.eval_dictionary import (
    GOAL_LAG_TICKS,
    MIN_GOAL_DISTANCE_M,
    evaluate_frames,
    goal_frames,
    main,
    moves_toward,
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
    png = tmp_path / "fig.png"
    rc = main(
        [*common, "--features", "how", "--pairs", "300", "--sizes", "4,8"]
        + ["--alphas", "0.02,0.2", "--sparsity-figure", str(png)]
    )
    assert rc == 0
    assert png.stat().st_size > 1000
