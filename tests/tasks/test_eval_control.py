"""The online-control suite (``rtdom eval control``): names, success criterion, determinism.

Every episode here is a real lockstep run (MuJoCo world, loop, controller, IK, envelope), kept
to a few simulated seconds so the file runs in CI.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from rtdom.tasks.catalogue import (
    HELD_OUT_FIRST_SEED,
    NOT_BUILT,
    TASKS,
    TUNING_SEEDS,
    UnknownTask,
    get_task,
)
from rtdom.tasks.eval_control import (
    CONTROLLERS,
    UnknownController,
    episode_specs,
    main,
    resolve_controllers,
    run_specs,
)
from rtdom.tasks.study import EPISODE_TOPIC, OBJECTS, GoalRange, read_trace, run_episode

ZERO_RANGE = GoalRange.home()


def test_bad_task_and_controller_names_are_refused_with_the_valid_ones(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    with pytest.raises(
        UnknownTask,
        match="valid tasks: cloth_corners, peg_in_hole, peg_in_hole_drape, peg_in_hole_stretch, "
        "sheet_bend, sheet_occluded, towel_bend, towel_fold",
    ):
        get_task("towl_bend")
    # Every paper task is built now; a named gap would be refused with its reason.
    monkeypatch.setitem(NOT_BUILT, "rope_knot", "needs a rope")
    with pytest.raises(UnknownTask, match="not built yet.*needs a rope"):
        get_task("rope_knot")
    with pytest.raises(UnknownController, match="valid controllers: fogpr, gpr, offline"):
        resolve_controllers("fogpr,gp")
    assert main(["--task", "towl_bend"]) == 2
    assert "valid tasks" in capsys.readouterr().err
    assert main(["--controller", "forest"]) == 2
    assert "valid controllers" in capsys.readouterr().err


def test_the_catalogue_names_real_objects_and_keeps_held_out_seeds_apart() -> None:
    assert set(TASKS).isdisjoint(NOT_BUILT)
    for task in TASKS.values():
        assert task.obj in OBJECTS
    assert max(TUNING_SEEDS) < HELD_OUT_FIRST_SEED


def test_success_criterion_on_a_constructed_success_and_failure() -> None:
    """A goal equal to the home shape is reached (success); a goal the object cannot reach
    within a 1 s limit is not (failure); a goal reached after the limit does not count."""
    task = dataclasses.replace(
        TASKS["towel_bend"], goal_range=ZERO_RANGE, time_limit_s=1.0, min_start_error=0.0
    )
    (ok_spec,) = episode_specs([task], [CONTROLLERS["linear"]], [HELD_OUT_FIRST_SEED])
    ok = run_episode(ok_spec)
    assert ok.reached and task.succeeded(ok)
    assert ok.final_error <= task.tolerance

    far = dataclasses.replace(TASKS["towel_bend"], time_limit_s=0.5)  # 15 ticks: too short
    (far_spec,) = episode_specs([far], [CONTROLLERS["linear"]], [HELD_OUT_FIRST_SEED])
    bad = run_episode(far_spec)
    assert not bad.reached and not far.succeeded(bad)
    assert bad.final_error > far.tolerance
    assert bad.ticks == far.max_ticks()

    late = dataclasses.replace(ok, ticks=task.max_ticks() + 1)
    assert not task.succeeded(late)


def test_the_offline_controller_stops_learning_after_its_exploration() -> None:
    task = dataclasses.replace(TASKS["towel_bend"], time_limit_s=0.5, explore_ticks=20)
    specs = episode_specs([task], [CONTROLLERS["offline"], CONTROLLERS["fogpr"]], [7])
    offline, online = (run_episode(s) for s in specs)
    # The loop offered both models its pairs; the frozen one kept only the exploration's.
    assert offline.learned > 0 and online.learned > 0
    assert 0 < offline.model_pairs <= task.explore_ticks
    assert online.model_pairs == online.learned


@pytest.mark.timeout(600)
def test_smoke_suite_gives_the_same_table_in_a_pool_and_in_one_process(tmp_path: Path) -> None:
    """The CI size of the suite: one task, every controller, one seed, 1 s; run in a local
    pool of two workers, then again in this process: the same episodes, error for error."""
    out, plots = tmp_path / "eval.json", tmp_path / "plots"
    args = ["--task", "towel_bend", "--seeds", "1", "--time-limit", "1", "--explore-ticks", "20"]
    assert main([*args, "--workers", "2", "--json", str(out), "--plots", str(plots)]) == 0
    doc = json.loads(out.read_text())
    assert set(doc["summaries"]) == {f"towel_bend/{c}" for c in CONTROLLERS}
    for s in doc["summaries"].values():
        assert s["episodes"] == 1 and 0.0 <= s["success"] <= 1.0
    assert (plots / "error_towel_bend.png").stat().st_size > 1000
    specs = episode_specs(
        [TASKS["towel_bend"]],
        list(CONTROLLERS.values()),
        [HELD_OUT_FIRST_SEED],
        time_limit_s=1.0,
        explore_ticks=20,
    )
    in_process = [r.to_dict() for r in run_specs(specs, workers=1)]
    pooled = doc["episodes"]
    assert len(pooled) == len(in_process)
    for a, b in zip(pooled, in_process, strict=True):
        assert a["variant"] == b["variant"] and a["seed"] == b["seed"]
        assert a["errors"] == b["errors"]
        assert a["reached"] == b["reached"] and a["ticks"] == b["ticks"]
        assert math.isclose(a["final_error"], b["final_error"], rel_tol=0, abs_tol=0)


@pytest.mark.timeout(600)
def test_episode_traces_are_mcap_files_that_read_back(tmp_path: Path) -> None:
    """``--traces DIR``: one MCAP per episode, written by pool workers; every channel has a
    JSON Schema, one tick row per tick (the goal's ticks and the one before the goal), the
    result at the end equal to the episode in the JSON, the same per-tick errors."""
    out, traces = tmp_path / "eval.json", tmp_path / "traces"
    args = ["--task", "towel_bend", "--controller", "linear,fogpr", "--seeds", "1"]
    args += ["--time-limit", "0.5", "--workers", "2", "--traces", str(traces)]
    assert main([*args, "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert set(doc) >= {"summaries", "episodes"}  # the --json document as before
    names = sorted(p.relative_to(traces).as_posix() for p in traces.rglob("*.mcap"))
    assert names == [f"towel_bend/{c}/seed-{HELD_OUT_FIRST_SEED}.mcap" for c in ("fogpr", "linear")]
    for ep in doc["episodes"]:
        path = traces / ep["variant"] / f"seed-{ep['seed']}.mcap"
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics is not None
        counts = {
            c.topic: summary.statistics.channel_message_counts.get(c.id, 0)
            for c in summary.channels.values()
        }
        assert counts == {"/rtdom/yumi/tick": ep["ticks"] + 1, EPISODE_TOPIC: 1}
        for c in summary.channels.values():
            assert summary.schemas[c.schema_id].encoding == "jsonschema"
        meta, rows, result = read_trace(path)
        assert meta["variant"] == ep["variant"] and meta["spec"]["seed"] == ep["seed"]
        assert result == ep
        errors = rows["feature_error"][np.isfinite(rows["feature_error"])]
        assert np.round(errors, 6).tolist() == ep["errors"]
        assert bool(np.all(np.diff(rows["tick"]) == 1))


def test_a_goal_the_object_already_meets_is_redrawn() -> None:
    """Cloth seed 209 draws a goal 0.0015 from the start shape (inside the 0.003 tolerance:
    'reached' after one tick, measuring nothing); the task redraws it."""
    task = dataclasses.replace(TASKS["cloth_corners"], time_limit_s=0.1)
    (spec,) = episode_specs([task], [CONTROLLERS["linear"]], [209])
    trivial = run_episode(dataclasses.replace(spec, min_start_error=0.0))
    assert trivial.start_error < task.tolerance
    redrawn = run_episode(spec)
    assert redrawn.start_error >= task.min_start_error
    assert redrawn.offsets_m != trivial.offsets_m


def test_gp_analysis_compares_the_three_regressors_on_one_stream(tmp_path: Path) -> None:
    """The analysis figures' data: every model predicted each pair before learning it, and
    the figures are drawn."""
    from rtdom.tasks.gp_analysis import gp_analysis, plot_gp_analysis, summary

    doc = gp_analysis("towel", seed=HELD_OUT_FIRST_SEED, ticks=40, max_size=10)
    n = doc["pairs"]
    assert 30 <= n <= 40
    for name in ("fogpr", "fifo", "standard"):
        assert len(doc["error_mm"][name]) == len(doc["update_us"][name]) == n
        assert all(math.isfinite(e) for e in doc["error_mm"][name])
    # Until the set is full the three are the same exact GP: the same predictions.
    assert doc["error_mm"]["fogpr"][:10] == pytest.approx(doc["error_mm"]["standard"][:10])
    assert doc["error_mm"]["fifo"][:10] == pytest.approx(doc["error_mm"]["standard"][:10])
    # After it, forgetting makes them differ.
    assert doc["error_mm"]["fogpr"][11:] != pytest.approx(doc["error_mm"]["standard"][11:])
    assert set(summary(doc)) == {"fogpr", "fifo", "standard"}
    for path in plot_gp_analysis(doc, tmp_path):
        assert path.stat().st_size > 1000


@pytest.mark.timeout(600)
def test_ray_gives_the_same_episodes_as_one_process() -> None:
    """With Ray installed (the optional extra), a local Ray cluster runs the same specs to
    the same episodes, in spec order."""
    pytest.importorskip("ray")
    import ray

    task = dataclasses.replace(TASKS["towel_bend"], time_limit_s=0.5)
    specs = episode_specs([task], [CONTROLLERS["fogpr"], CONTROLLERS["linear"]], [1000, 1001])
    try:
        on_ray = [r.to_dict() for r in run_specs(specs, ray_address="local")]
    finally:
        ray.shutdown()
    in_process = [r.to_dict() for r in run_specs(specs, workers=1)]
    assert on_ray == in_process
