"""Smoke run of the EGM benchmark (tiny size): it runs and reports the required metrics."""

from __future__ import annotations

import json
from pathlib import Path

from rtdom.benchmarks.egm import main


def test_bench_egm_smoke_writes_the_required_metrics(tmp_path: Path) -> None:
    out = tmp_path / "egm.json"
    assert main(["--smoke", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    metrics = data["metrics"]
    for name in ("egm_reply", "egm_missed_replies", "egm_lost_packets"):
        assert name in metrics
    assert metrics["egm_reply"]["unit"] == "ms" and metrics["egm_reply"]["n"] > 100
    assert metrics["egm_missed_replies"]["unit"] == "count"
    assert metrics["egm_lost_packets"]["unit"] == "count"
    assert "machine" in data
