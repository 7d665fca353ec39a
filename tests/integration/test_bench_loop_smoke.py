"""tools/bench_loop.py runs at smoke size (10 s of the real four-process deployment)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rtdom.benchmarks.loop import SMOKE_S, main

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
    # SMOKE_S at 30 Hz, measured after the warm-up: the loop really ran at rate.
    assert m["ticks"]["value"] >= 0.8 * 30 * SMOKE_S
    assert m["feature_rate"]["unit"] == "Hz" and m["feature_rate"]["value"] > 0


def test_markers_camera_renders_nothing_and_reads_the_ground_truth() -> None:
    from rtdom.benchmarks.loop import markers_camera
    from rtdom.config import Config

    cfg = markers_camera(Config())
    assert cfg.perception.source.kind == "markers"
    assert not cfg.sim.publish_frames and cfg.sim.publish_ground_truth
    assert cfg.perception.features == Config().perception.features  # the same features


def test_feature_rate_counts_distinct_frames_per_second() -> None:
    import numpy as np

    from rtdom.benchmarks.loop import feature_rate_hz
    from rtdom.runtime.recording import TICK_DTYPE

    rows = np.zeros(31, dtype=TICK_DTYPE)
    rows["start_ns"] = np.arange(31) * 33_333_333
    # Every other tick reads a new frame captured 10 ms before it: 16 frames in the 1 s span.
    capture = (np.arange(31) // 2) * 66_666_666 - 10_000_000
    rows["feature_age_ns"] = rows["start_ns"] - capture
    assert abs(feature_rate_hz(rows) - 16.0) < 0.1
