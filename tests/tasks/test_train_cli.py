"""`rtdom train forest` and `rtdom eval forest` reach the DAgger entry points."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rtdom.cli import main


def test_train_and_eval_through_the_cli(tmp_path: Path) -> None:
    model = tmp_path / "bent.rtdom"
    rc = main(
        ["train", "forest", "--task", "bent", "--seed", "1", "-o", str(model), "--iterations", "2",
         "--samples", "12", "--trees", "3", "--workers", "1"]
    )  # fmt: skip
    assert rc == 0 and model.stat().st_size > 0
    out = tmp_path / "eval.json"
    rc = main(
        ["eval", "forest", str(model), "--task", "bent", "--problems", "1", "--seed", "5",
         "--json", str(out), "--targets", "2", "--workers", "1"]
    )  # fmt: skip
    assert rc == 0
    metric = json.loads(out.read_text())["metrics"]["relative_action_error"]
    assert metric["unit"] == "percent" and metric["value"] > 0.0


def test_unknown_task_exits_2(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["train", "forest", "--task", "folded", "-o", str(tmp_path / "m")]) == 2
    assert "valid tasks: straight, bent, twisted" in capsys.readouterr().err
