"""Smoke run of the simulation benchmark: it runs, exits 0 and writes the required metrics."""

from __future__ import annotations

import json
from pathlib import Path

from rtdom.benchmarks.sim import main

VALUES = {"sim_rtf_physics": "x", "sim_rtf_with_render": "x", "render_speedup_vs_renderer": "x"}
LATENCIES = {
    "render_rgbd_640x480": "ms",
    "physics_tick": "ms",
    "render_rgbd_640x480_renderer_two_pass": "ms",
}


def test_sim_benchmark_smoke(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    assert main(["--smoke", "--json", str(out)]) == 0
    data = json.loads(out.read_text(encoding="utf-8"))
    assert "machine" in data
    metrics = data["metrics"]
    for name, unit in VALUES.items():
        assert metrics[name]["unit"] == unit
        assert metrics[name]["value"] > 0.0
    for name, unit in LATENCIES.items():
        m = metrics[name]
        assert m["unit"] == unit
        assert m["n"] == 15  # 0.5 s at 30 Hz
        assert 0.0 < m["p50"] <= m["p99"] <= m["max"]
