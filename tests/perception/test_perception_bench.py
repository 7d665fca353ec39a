"""Smoke run of the features benchmark: it runs and reports every required metric."""

from __future__ import annotations

import json
from pathlib import Path

from rtdom.benchmarks.features import main

REQUIRED = (
    "how_640x480",
    "hog_640x480",
    "color_hist_640x480",
    "how_hog_640x480",
    "marker_tracking_640x480",
    "frame_to_feature_msg",
)


def test_bench_features_smoke(tmp_path: Path) -> None:
    out = tmp_path / "features.json"
    assert main(["--smoke", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    for name in REQUIRED:
        m = data["metrics"][name]
        # Extractors run 5 smoke frames; the end-to-end metric counts the frames it received.
        assert m["unit"] == "ms" and m["n"] >= 5 and m["p99"] >= m["p50"] > 0.0
    assert data["metrics"]["how_dim"]["value"] == 768
    assert data["params"]["cv2_threads"] == 1
