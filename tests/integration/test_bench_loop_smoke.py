"""tools/bench_loop.py runs at smoke size (20 s of the real four-process deployment)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rtdom.benchmarks.loop import main

pytestmark = pytest.mark.slow


def test_bench_loop_smoke_reports_the_issue_metrics(tmp_path: Path) -> None:
    out = tmp_path / "loop.json"
    assert main(["--smoke", "--json", str(out)]) == 0
    m = json.loads(out.read_text())["metrics"]
    for name in ("tick_jitter", "tick_compute", "feature_to_command"):
        assert m[name]["unit"] == "ms" and m[name]["n"] > 0 and m[name]["p99"] >= m[name]["p50"]
    for name in ("deadline_misses", "overruns"):
        assert m[name]["unit"] == "count"
    assert m["goal_accepted"]["value"] == 1
    assert m["processes_exit_nonzero"]["value"] == 0
    # 20 s at 30 Hz, measured after the warm-up: the loop really ran at rate.
    assert m["ticks"]["value"] >= 500
