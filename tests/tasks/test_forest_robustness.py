"""``tools/plot_forest_robustness.py`` and :func:`rtdom.tasks.tracking.track_problems`: forest
models in the daemon's loop on held-out problems of randomised human motion."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from rtdom.config import load
from rtdom.tasks.dagger import _EVAL_KEY, _TRAIN_KEY, DaggerParams, _world_seed, run_dagger
from rtdom.tasks.tracking import problem_world_seed

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "forest_bent.toml"
TICKS, TRANSIT, PROBLEMS = 12, 4, 2


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Two small bent forests of the paper's form at the daemon's 640x480 (768-D HOW): 1 and
    2 DAgger iterations of 20 samples."""
    cfg = load(CONFIG)
    out = tmp_path_factory.mktemp("robust")
    paths = []
    for n in (1, 2):
        forest = dataclasses.replace(DaggerParams().forest, policy="forest")
        params = DaggerParams(iterations=n, samples=20, episode_samples=10, forest=forest)
        res = run_dagger(cfg, "bent", params, progress=None)
        paths.append(res.model.save(out / f"it{n}.rtdom"))
    return paths[0], paths[1]


def test_problem_seeds_are_the_evaluations_and_no_training_episodes() -> None:
    seeds = [problem_world_seed(0, k) for k in range(20)]
    assert seeds == [_world_seed(0, _EVAL_KEY, k, 0) for k in range(20)]  # rtdom eval forest's
    assert len(set(seeds)) == 20
    training = {_world_seed(0, _TRAIN_KEY, i, e) for i in range(20) for e in range(15)}
    assert training.isdisjoint(seeds)
    with pytest.raises(ValueError, match="problem"):
        problem_world_seed(0, -1)


def test_the_figure_and_series_of_each_model(
    models: tuple[Path, Path],
    tmp_path: Path,
    load_tool: Callable[[str], ModuleType],
    capsys: pytest.CaptureFixture[str],
) -> None:
    tool = load_tool("plot_forest_robustness")
    png, out = tmp_path / "fig.png", tmp_path / "series.json"
    common = ["--task", "bent", "--problems", str(PROBLEMS), "--seed", "3"]
    common += ["--ticks", str(TICKS), "--transit", str(TRANSIT)]
    argv = [str(models[0]), str(models[1]), *common, "--workers", "1"]
    assert tool.main([*argv, "-o", str(png), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "it1 (1 iteration, forest)" in text and "it2 (2 iterations, forest)" in text
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc = json.loads(out.read_text())
    assert doc["world_seeds"] == [problem_world_seed(3, k) for k in range(PROBLEMS)]
    first = [np.array(m["errors_mm"]) for m in doc["models"]]
    for m, e in zip(doc["models"], first, strict=True):
        assert e.shape == (PROBLEMS, TICKS)  # one value per tick of each problem
        assert np.all(np.isfinite(e)) and np.all(e > 0.0)
        assert m["mean_after_transit_mm"] == pytest.approx(e[:, TRANSIT:].mean())
        assert m["unheld_ticks"] == PROBLEMS * TICKS and m["act_errors"] == 0
    # Different models on the same human motion: different errors.
    assert not np.array_equal(first[0], first[1])
    # The same seed again, now on two worker processes: the same series.
    again = tmp_path / "again.json"
    assert tool.main([str(models[1]), *common, "--workers", "2", "--json", str(again)]) == 0
    np.testing.assert_array_equal(
        np.array(json.loads(again.read_text())["models"][0]["errors_mm"]), first[1]
    )
    # Saved series shown together without running anything; other problems are refused.
    png2 = tmp_path / "both.png"
    capsys.readouterr()
    assert tool.main(["--from-json", str(out), str(again), "-o", str(png2)]) == 0
    text = capsys.readouterr().out
    assert text.count("it2 (2 iterations, forest)") == 4  # 2 table rows, 2 in the per-problem head
    assert png2.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    other = json.loads(again.read_text())
    other["seed"] = 4
    (tmp_path / "other.json").write_text(json.dumps(other))
    with pytest.raises(SystemExit) as info:
        tool.main(["--from-json", str(out), str(tmp_path / "other.json")])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "other problems" in err and "seed" in err


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--problems", "0"], "--problems: must be >= 1"),
        (["--ticks", "10", "--transit", "10"], "--transit < --ticks"),
        (["--task", "folded"], "unknown task 'folded'"),
        (["--workers", "0"], "--workers: must be an integer >= 1"),
        (["-o", "fig.jpg"], "--output: a .png file"),
        (["--seed", "x"], "invalid int value"),
    ],
)
def test_bad_arguments_are_refused_with_one_line(
    tmp_path: Path,
    extra: list[str],
    message: str,
    load_tool: Callable[[str], ModuleType],
    capsys: pytest.CaptureFixture[str],
) -> None:
    tool = load_tool("plot_forest_robustness")
    with pytest.raises(SystemExit) as info:
        tool.main([str(tmp_path / "m.rtdom"), *extra])  # refused before the file is read
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err


def test_models_and_saved_series_are_exclusive(
    tmp_path: Path, load_tool: Callable[[str], ModuleType], capsys: pytest.CaptureFixture[str]
) -> None:
    tool = load_tool("plot_forest_robustness")
    for argv in ([], [str(tmp_path / "m.rtdom"), "--from-json", str(tmp_path / "s.json")]):
        with pytest.raises(SystemExit) as info:
            tool.main(argv)
        assert info.value.code == 2
        assert "either model files or --from-json" in capsys.readouterr().err


def test_a_missing_model_file_is_refused(
    tmp_path: Path, load_tool: Callable[[str], ModuleType], capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as info:
        load_tool("plot_forest_robustness").main([str(tmp_path / "none.rtdom")])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "none.rtdom" in err
