"""tools/forest_oracle.py: the oracle-state ceiling study runs and prints its table."""

from __future__ import annotations

from collections.abc import Callable
from types import ModuleType

import pytest


def _table(out: str) -> list[list[str]]:
    return [r for r in (line.split() for line in out.splitlines()) if len(r) == 5]


def test_oracle_study_prints_errors_for_each_training_size(
    capsys: pytest.CaptureFixture[str], load_tool: Callable[[str], ModuleType]
) -> None:
    assert (
        load_tool("forest_oracle").main(
            ["--episodes", "2", "--test-episodes", "1", "--samples", "8"]
        )
        == 0
    )
    table = _table(capsys.readouterr().out)
    fitted = [r for r in table if r[0] == "2"]
    assert {(r[1], r[2]) for r in fitted} == {("forest", "hands"), ("knn5", "hands")}
    for r in fitted:
        assert 0.0 < float(r[3]) < 1000.0  # mean error [mm], finite and positive
    lag = [r for r in table if r[1] == "lag"]
    assert len(lag) == 1 and float(lag[0][3]) > 0.0  # the human moves between samples


def test_how_study_adds_the_paper_forest_and_the_linear_fit_on_the_feature(
    capsys: pytest.CaptureFixture[str], load_tool: Callable[[str], ModuleType]
) -> None:
    argv = ["--episodes", "2", "--test-episodes", "1", "--samples", "6", "--how"]
    assert load_tool("forest_oracle").main(argv) == 0
    fitted = {(r[1], r[2]): float(r[3]) for r in _table(capsys.readouterr().out) if r[0] == "2"}
    assert set(fitted) == {
        ("forest", "hands"),
        ("knn5", "hands"),
        ("rtdom", "how"),
        ("ridge", "how"),
        ("rd-cv", "how"),  # the controller's ridge policy (cross-validated λ)
        ("rd+f", "how"),  # and with the forest on its residual
    }
    assert all(0.0 < v < 1000.0 for v in fitted.values())
