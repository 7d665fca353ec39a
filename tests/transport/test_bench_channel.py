"""Smoke run of the transport benchmark: it runs and reports the metrics the issue names."""

from __future__ import annotations

import json
from pathlib import Path

from rtdom.benchmarks.channel import main


def test_channel_benchmark_smoke(tmp_path: Path) -> None:
    out = tmp_path / "channel.json"
    assert main(["--smoke", "--json", str(out)]) == 0
    data = json.loads(out.read_text(encoding="utf-8"))
    metrics = data["metrics"]
    for name, unit in (
        ("shm_write_to_read", "us"),
        ("zenoh_put_to_callback", "ms"),
        ("zenoh_query_roundtrip", "ms"),
    ):
        m = metrics[name]
        assert m["unit"] == unit and m["n"] > 0
        assert 0 < m["p50"] <= m["p99"] <= m["max"]
    assert metrics["zenoh_frame_shm_put_to_callback"]["n"] > 0
    assert metrics["zenoh_frame_tcp_put_to_callback"]["n"] > 0
    assert metrics["feature_payload"]["value"] > 2500  # the ~3 KB message of DESIGN.md
    assert "machine" in data
