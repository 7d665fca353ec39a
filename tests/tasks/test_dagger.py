"""DAgger on the simulated cloth: a tiny run, the model file, the evaluation JSON, the CLI."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rtdom.config import Config, load
from rtdom.control.forest import POLICY_FORMS, ForestModel, ForestTrainParams, train_forest
from rtdom.control.modelfile import read_model_file
from rtdom.perception.pipeline import Frame, FramePipeline
from rtdom.runtime.perception_process import T_world_base_from_config
from rtdom.tasks.action_error import READINGS
from rtdom.tasks.cloth_tasks import get_task
from rtdom.tasks.dagger import (
    DAGGER_BANDWIDTH_M,
    ClothSampler,
    DaggerParams,
    DaggerResult,
    _episode_jobs,
    _run_episode,
    close_worker_sampler,
    default_config,
    evaluate,
    main_eval,
    main_train,
    run_dagger,
)
from rtdom.world.config import WorldConfig

ROOT = Path(__file__).resolve().parents[2]


def test_default_config_is_the_shipped_cloth_world() -> None:
    """DAgger trains in the [world] section's defaults, which configs/cloth.toml spells out."""
    cfg = default_config()
    assert cfg == Config(world=WorldConfig())
    assert cfg.world == load(ROOT / "configs" / "cloth.toml").world
    assert cfg.world.object == "cloth" and cfg.world.human.enabled


# Tiny sizes: 2 iterations x 20 samples, 4 trees (full 640x480 frames: the physics, not the
# render, dominates a sample).
TINY = DaggerParams(
    iterations=2,
    samples=20,
    episode_samples=10,
    seed=3,
    forest=ForestTrainParams(n_trees=4, max_depth=8, bandwidth=0.01),
)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[DaggerResult, Path]:
    res = run_dagger(default_config(), "bent", TINY, progress=None)
    path = tmp_path_factory.mktemp("dagger") / "bent.rtdom"
    res.model.save(path)
    return res, path


def test_tiny_dagger_run_writes_a_model_with_per_iteration_metrics(
    tiny_run: tuple[DaggerResult, Path],
) -> None:
    res, path = tiny_run
    m = ForestModel.load(path)
    assert m.tasks == ("bent",) and m.target == "absolute" and m.features == "how"
    assert m.feature_dim == 768  # HOW at 640x480
    assert m.action_dim == 6
    assert m.meta["task"] == "bent" and m.meta["seed"] == 3
    assert m.meta["resolution_px"] == [640, 480]
    rows = m.meta["dagger_iterations"]
    assert [r["iteration"] for r in rows] == [1, 2]
    assert [r["beta"] for r in rows] == [1.0, pytest.approx(0.8)]
    assert rows[0]["expert_fraction"] == 1.0  # no forest yet: pure expert
    assert 0.0 < rows[1]["expert_fraction"] < 1.0  # β = 0.8: mostly, not only, the expert
    assert [r["dataset"] for r in rows] == [20, 40]  # aggregated
    assert "on_policy_relative_action_error" not in rows[0]
    assert math.isfinite(rows[1]["on_policy_relative_action_error"])
    assert rows[-1]["n_leaves"] == m.n_leaves
    for r in rows:
        assert r["samples"] == 20 and r["n_leaves"] > 0
        assert 1 <= r["n_labels"] <= r["dataset"]  # mean-shift classes of the aggregate
        assert r["train_relative_action_error"] >= 0.0
    # The saved model predicts what the in-memory one does.
    x = np.random.default_rng(0).random(768)
    np.testing.assert_array_equal(m.predict(x), res.model.predict(x))


def test_bent_expert_is_executed_without_clamping(tiny_run: tuple[DaggerResult, Path]) -> None:
    rows = tiny_run[0].iterations
    assert rows[0]["crossed"] == 0 and rows[0]["clamped"] == 0


def test_twisted_targets_are_clamped_to_each_arms_side() -> None:
    sampler = ClothSampler(default_config(), get_task("twisted"), ticks_per_sample=6)
    try:
        r_star = sampler.expert()
        assert r_star[1] < 0.0 < r_star[4]  # the expert crosses the arms
        info = sampler.execute(r_star)
        assert info.crossed and info.clamped
        r = sampler.robot_r()
        assert r[1] > 0.0 > r[4]  # the left TCP stays left, the right stays right
    finally:
        sampler.close()


def test_eval_writes_the_relative_action_error_json(
    tiny_run: tuple[DaggerResult, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "eval.json"
    argv = [
        str(tiny_run[1]),
        "--task",
        "bent",
        "--problems",
        "1",
        "--targets",
        "1",
        "--workers",
        "1",
    ]
    assert main_eval([*argv, "--seed", "5", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert "machine" in data
    metric = data["metrics"]["relative_action_error"]
    assert metric["unit"] == "percent"
    assert math.isfinite(metric["value"]) and metric["value"] > 0.0
    # The one-sample-late expert is reported beside it (the human moves, so it is > 0).
    lag = data["metrics"]["expert_lag_relative_action_error"]
    assert lag["unit"] == "percent" and lag["value"] > 0.0
    assert data["metrics"]["expert_lag_mean_action_error"]["unit"] == "mm"
    assert data["metrics"]["at_rest_samples"]["unit"] == "count"
    # Every reading for the forest and both yardsticks, each with its own unit.
    units = {r.key: r.unit for r in READINGS}
    for prefix in ("", "constant_", "expert_lag_"):
        for key, unit in units.items():
            got = data["metrics"][prefix + key]
            assert got["unit"] == unit and math.isfinite(got["value"]), prefix + key
    # The yardsticks are other predictors than the forest (the closed forms are checked in
    # tests/tasks/test_action_error.py).
    m = data["metrics"]
    for prefix in ("constant_", "expert_lag_"):
        assert m[prefix + "paper_err"]["value"] != m["paper_err"]["value"]
    out_text = capsys.readouterr().out
    assert "problem 0: relative_action_error" in out_text
    for r in READINGS:
        assert r.label in out_text


def test_the_model_stores_its_training_mean_action(tiny_run: tuple[DaggerResult, Path]) -> None:
    """The constant yardstick's prediction: the mean label of the aggregated training set,
    one 6-vector per task, inside the reachable region of the bent task's actions."""
    mean = np.array(ForestModel.load(tiny_run[1]).meta["train_action_mean"])
    assert mean.shape == (1, 6)
    assert mean[0, 1] > 0.0 > mean[0, 4]  # left TCP on the left, right on the right
    assert np.all((mean[0, [0, 3]] > 0.2) & (mean[0, [0, 3]] < 0.7))


def test_train_cli_writes_a_loadable_model(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "m.rtdom"
    argv = [
        "--task",
        "straight",
        "--seed",
        "1",
        "-o",
        str(out),
        "--iterations",
        "1",
        "--workers",
        "1",
    ]
    assert main_train([*argv, "--samples", "8", "--trees", "2"]) == 0
    m = ForestModel.load(out)
    assert m.meta["task"] == "straight" and len(m.meta["dagger_iterations"]) == 1
    assert m.meta["params"]["n_trees"] == 2
    assert m.meta["params"]["bandwidth"] == DAGGER_BANDWIDTH_M  # the DAgger default kept
    printed = capsys.readouterr().out
    assert "leaves" in printed and f"wrote {out}" in printed


def test_train_cli_takes_the_bandwidth_and_refuses_a_bad_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "m.rtdom"
    argv = [
        "--task",
        "bent",
        "-o",
        str(out),
        "--iterations",
        "1",
        "--samples",
        "8",
        "--workers",
        "1",
    ]
    assert main_train([*argv, "--trees", "2", "--bandwidth", "0.03"]) == 0
    assert ForestModel.load(out).meta["params"]["bandwidth"] == 0.03
    out.unlink()
    assert main_train([*argv, "--bandwidth", "0"]) == 2
    assert "--bandwidth: must be a positive length" in capsys.readouterr().err
    assert not out.exists()


def test_train_cli_takes_the_policy_form_and_refuses_an_unknown_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "m.rtdom"
    argv = ["--task", "bent", "-o", str(out), "--iterations", "1", "--samples", "8"]
    assert main_train([*argv, "--workers", "1", "--policy", "ridge"]) == 0
    m = ForestModel.load(out)
    assert m.policy == "ridge" and m.meta["params"]["policy"] == "ridge"
    assert m.base_weight is not None and m.base_weight.shape == (1, m.feature_dim, 6)
    out.unlink()
    with pytest.raises(SystemExit) as info:
        main_train([*argv, "--policy", "linear"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'linear'" in err and all(f in err for f in POLICY_FORMS)
    assert not out.exists()


def test_the_precluded_variant_is_the_papers_forest_only(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "m.rtdom"
    argv = ["--task", "bent", "-o", str(out), "--iterations", "1", "--samples", "8"]
    assert main_train([*argv, "--precluded", "--policy", "ridge"]) == 2
    assert "precluded" in capsys.readouterr().err and not out.exists()
    with pytest.raises(ValueError, match="precluded"):
        DaggerParams(precluded=True).validate()  # the default policy is the ridge map
    DaggerParams(precluded=True, forest=ForestTrainParams(policy="forest")).validate()


def test_a_camera_too_small_for_perception_ends_training_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """At 160 × 120 px perception refuses every frame: one line naming the flags, exit 1,
    no model file (it was a traceback)."""
    out = tmp_path / "m.rtdom"
    argv = ["--task", "bent", "-o", str(out), "--iterations", "1", "--samples", "4"]
    assert main_train([*argv, "--width", "160", "--height", "120", "--workers", "1"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("rtdom train forest: perception refused") and "--width" in err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


def test_cli_refuses_a_bad_task_listing_the_valid_names(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main_train(["--task", "folded", "-o", str(tmp_path / "m.rtdom")]) == 2
    assert "straight, bent, twisted" in capsys.readouterr().err
    assert not (tmp_path / "m.rtdom").exists()
    assert main_eval([str(tmp_path / "m.rtdom"), "--task", "nope"]) == 2
    assert "straight, bent, twisted" in capsys.readouterr().err


def test_dagger_params_are_validated() -> None:
    with pytest.raises(ValueError, match="move_ticks"):
        DaggerParams(ticks_per_sample=4, move_ticks=6).validate()
    with pytest.raises(ValueError, match="mixing"):
        DaggerParams(mixing=1.5).validate()
    with pytest.raises(ValueError, match="samples"):
        DaggerParams(samples=1).validate()


def test_eval_refuses_a_model_trained_for_another_task(
    tiny_run: tuple[DaggerResult, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    assert (
        main_eval([str(tiny_run[1]), "--task", "straight", "--problems", "1", "--workers", "1"])
        == 2
    )
    assert "model tasks: bent" in capsys.readouterr().err


def test_multi_task_dagger_trains_one_forest_with_an_action_per_task() -> None:
    """The paper's joint controller: one forest, every leaf an action per task; each task's
    predictions fit that task's expert (labels of all tasks on every frame)."""
    params = DaggerParams(
        iterations=1,
        samples=24,
        episode_samples=8,
        seed=4,
        forest=ForestTrainParams(n_trees=3, max_depth=8, bandwidth=0.01),
    )
    res = run_dagger(default_config(), ["straight", "bent", "twisted"], params, progress=None)
    m = res.model
    assert m.tasks == ("straight", "bent", "twisted")
    assert m.meta["task"] == "straight,bent,twisted"
    sampler = ClothSampler(default_config(), get_task("straight"))
    try:
        sampler.reset(11)
        s = sampler.observe()
        assert s is not None
        labels = sampler.experts([get_task(n) for n in m.tasks])
    finally:
        sampler.close()
    preds = np.stack([m.predict(s, task=k) for k in range(3)])
    # The three tasks' actions differ by tens of centimetres (0.35 m vs 0.175 m offsets, the
    # twisted corners swapped); a forest that ignored the per-task leaf actions could not
    # land each prediction nearest its own task's expert.
    for k in range(3):
        d = np.linalg.norm(labels - preds[k], axis=1)
        assert int(np.argmin(d)) == k, (k, d)
    assert res.iterations[0]["train_relative_action_error"] < 5.0


@pytest.mark.parametrize("rows", [None, "all"])
def test_train_cli_accepts_all_tasks(tmp_path: Path, rows: str | None) -> None:
    """``--task all`` trains one 3-task model; its ridge maps fit on each task's own rows
    unless ``--multitask-rows all`` says otherwise (and the model file records which)."""
    out = tmp_path / "all.rtdom"
    argv = ["--task", "all", "--seed", "2", "-o", str(out), "--iterations", "1", "--workers", "1"]
    extra = ["--samples", "9", "--episode-samples", "3", "--trees", "2", "--policy", "ridge"]
    assert main_train([*argv, *extra, *(["--multitask-rows", rows] if rows else [])]) == 0
    m = ForestModel.load(out)
    assert m.tasks == ("straight", "bent", "twisted")
    assert m.meta["params"]["multitask_rows"] == (rows or "own")
    assert m.meta["dagger"]["episode_samples"] == 3


def test_each_sample_carries_its_episodes_task() -> None:
    """The rows a task's own map is fitted on (``multitask_rows = "own"``) are the samples of
    the episodes that ran that task: episode e of iteration i runs task (e + i·E) mod T."""
    params = DaggerParams(iterations=2, samples=6, episode_samples=2, seed=3)
    ts = [get_task(n) for n in ("straight", "bent", "twisted")]
    jobs = _episode_jobs(default_config(), ts, params, 1, None)
    assert [j.task_index for j in jobs] == [0, 1, 2]  # E = 3: iteration 1 starts at 3 mod 3
    try:
        b = _run_episode(jobs[2])
    finally:
        close_worker_sampler()
    assert b.K == [2, 2] and len(b.S) == 2


def test_expert_lag_is_a_property_of_the_problems_not_of_the_model(
    tiny_run: tuple[DaggerResult, Path],
) -> None:
    """The yardstick moves with the human only: a forest that predicts nonsense (random
    features → random actions) drives the robot elsewhere, yet the one-sample-late expert of
    the same problems scores the same; and it is the mean per-sample motion of r*."""
    rng = np.random.default_rng(7)
    junk = train_forest(
        rng.random((40, 768)),
        np.array([0.45, 0.15, 0.2, 0.45, -0.15, 0.2]) + 0.05 * rng.standard_normal((40, 6)),
        params=ForestTrainParams(n_trees=2, max_depth=4, bandwidth=0.01),
        tasks=("bent",),
    )
    a = evaluate(default_config(), tiny_run[0].model, "bent", 1, 9, targets=2, progress=None)
    b = evaluate(default_config(), junk, "bent", 1, 9, targets=2, progress=None)
    assert a.metrics["mean_action_error_mm"] != b.metrics["mean_action_error_mm"]
    assert a.expert_lag == b.expert_lag
    assert 0.0 < a.expert_lag["mean_action_error_mm"] < 50.0  # ≤ 0.08 m/s per hand, 0.33 s
    # The human rests between its two targets: some samples, not all, are at rest, the same
    # ones whatever the model; their figures differ with the model.
    assert 0 < a.at_rest_samples < a.samples and a.at_rest_samples == b.at_rest_samples
    assert a.at_rest["mean_action_error_mm"] != b.at_rest["mean_action_error_mm"]


def test_the_sampler_observes_what_the_perception_process_computes() -> None:
    """The state s the forest learns from is the HOW vector the perception process would
    publish for the same frame (the one pipeline)."""
    cfg = default_config()
    sampler = ClothSampler(cfg, get_task("bent"), ticks_per_sample=3, move_ticks=2)
    try:
        sampler.reset(3)
        sampler.execute(sampler.expert())  # the cloth and the human moved
        s = sampler.observe()
        w = sampler.world
        rgb, depth = w.render_rgbd()
        frame = Frame(rgb, depth, w.camera_intrinsics, w.T_world_camera, 0, 0)
    finally:
        sampler.close()
    how_only = dataclasses.replace(cfg.perception, features=("how",))
    r = FramePipeline(how_only, T_world_base_from_config(cfg)).process(frame)
    assert s is not None and r.valid and r.values is not None
    assert s.shape == (768,)
    np.testing.assert_array_equal(s, r.values)


# Two episodes per iteration, so two workers each run one and then the serial and parallel
# runs merge episodes from different processes.
PAIR = DaggerParams(
    iterations=2,
    samples=8,
    episode_samples=4,
    mixing=0.5,  # iteration 2 executes the forest on about half the samples
    seed=5,
    forest=ForestTrainParams(n_trees=3, max_depth=6, bandwidth=0.01),
)


def _model_content(path: Path) -> tuple[dict[str, bytes], dict[str, Any]]:
    """A model file's arrays (as bytes) and metadata; the file's write time is left out (it
    is the only thing two writes of the same model differ in)."""
    mf = read_model_file(path, "forest")
    return {k: v.tobytes() for k, v in mf.arrays.items()}, mf.meta


def test_parallel_and_serial_dagger_write_the_same_model(tmp_path: Path) -> None:
    """Same seed, episodes in two spawned worker processes (and the trees grown on two
    cores) or all in this process: the same model file, array for array, byte for byte."""
    serial = run_dagger(default_config(), "bent", PAIR, progress=None, workers=1)
    parallel = run_dagger(default_config(), "bent", PAIR, progress=None, workers=2)
    a = serial.model.save(tmp_path / "serial.rtdom")
    b = parallel.model.save(tmp_path / "parallel.rtdom")
    arrays_a, meta_a = _model_content(a)
    arrays_b, meta_b = _model_content(b)
    assert arrays_a == arrays_b
    assert meta_a == meta_b
    # Not a trivially equal pair: the second iteration executed the forest on some samples,
    # and the model saw both iterations' frames.
    rows = meta_a["dagger_iterations"]
    assert rows[1]["expert_fraction"] < 1.0 and rows[1]["dataset"] == 16
    assert "train_s" not in rows[0] and "train_s" in serial.iterations[0]  # times: not stored


def test_parallel_evaluation_gives_the_same_figures(tiny_run: tuple[DaggerResult, Path]) -> None:
    model = tiny_run[0].model
    kw: dict[str, Any] = {"targets": 1, "progress": None}
    one = evaluate(default_config(), model, "bent", 2, 6, workers=1, **kw)
    two = evaluate(default_config(), model, "bent", 2, 6, workers=2, **kw)
    assert one == two
    assert len(one.per_problem) == 2 and one.per_problem[0] != one.per_problem[1]


def test_a_bad_worker_count_is_refused_naming_the_choices(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "m.rtdom"
    assert main_train(["--task", "bent", "-o", str(out), "--workers", "0"]) == 2
    err = capsys.readouterr().err
    assert "--workers: must be an integer >= 1" in err and "--ray ADDRESS" in err
    assert not out.exists()
    assert main_eval([str(out), "--task", "bent", "--workers", "-1"]) == 2
    assert "--workers: must be an integer >= 1" in capsys.readouterr().err
    with pytest.raises(ValueError, match="workers: must be an integer >= 1"):
        run_dagger(default_config(), "bent", PAIR, progress=None, workers=0)
