"""``tools/plot_dagger.py``: DAgger's per-iteration errors read back from model files."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from rtdom.control.forest import ForestTrainParams, train_forest


def model_file(tmp_path: Path, name: str, precluded: bool, on_policy: list[float]) -> Path:
    rng = np.random.default_rng(0)
    rows = [
        {"iteration": i + 1, "train_relative_action_error": 0.5 / (i + 1), "n_leaves": 10 * i}
        for i in range(len(on_policy) + 1)
    ]
    for row, e in zip(rows[1:], on_policy, strict=True):
        row["on_policy_relative_action_error"] = e
    meta = {"dagger": {"precluded": precluded}, "dagger_iterations": rows}
    X, Y = rng.normal(size=(40, 5)), rng.normal(size=(40, 6))
    m = train_forest(X, Y, params=ForestTrainParams(n_trees=2, policy="forest"), meta=meta)
    return m.save(tmp_path / f"{name}.rtdom")


def test_the_table_and_figure_show_each_models_iterations(
    tmp_path: Path, load_tool: Callable[[str], ModuleType], capsys: pytest.CaptureFixture[str]
) -> None:
    a = model_file(tmp_path, "integrated", False, [5.0, 4.5])
    b = model_file(tmp_path, "precluded", True, [5.0, 6.25])
    png = tmp_path / "fig.png"
    assert load_tool("plot_dagger").main([str(a), str(b), "-o", str(png)]) == 0
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines() if line.startswith(("integrated", "precl"))]
    assert [r[1] for r in rows] == ["(integrated,", "(integrated,", "(integrated,"] + [
        "(precluded,"
    ] * 3
    assert [r[-3] for r in rows] == ["-", "5.000", "4.500", "-", "5.000", "6.250"]
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
