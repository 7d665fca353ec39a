"""tools/forest_oracle.py: the oracle-state ceiling study runs and prints its table."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parents[2] / "tools" / "forest_oracle.py"


def test_oracle_study_prints_errors_for_each_training_size(
    capsys: pytest.CaptureFixture[str],
) -> None:
    spec = importlib.util.spec_from_file_location("forest_oracle", TOOL)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--episodes", "2", "--test-episodes", "1", "--samples", "8"]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()]
    table = [r for r in rows if len(r) == 4 and r[0] == "2"]
    assert {r[1] for r in table} == {"forest", "knn5"}
    for r in table:
        assert 0.0 < float(r[2]) < 1000.0  # mean error [mm], finite and positive
