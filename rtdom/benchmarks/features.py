"""Benchmark: per-frame cost of the feature extractors at 640×480, on one core.

Frames are synthetic (:mod:`rtdom.perception.synthetic`): a wrinkled cloth on a table with
four coloured markers, wrinkles moving from frame to frame. Image features run with the
paper's pipeline including Gaussian-mixture segmentation (``colour_gmm``, fitted once on
the first frame's cloth mask), so each figure includes resize, grey and segmentation.
OpenCV runs with ``cv2.setNumThreads(1)``; numpy's FFT is single-threaded; ``--cpu N``
also pins the process to one CPU.

Metrics [ms]: ``how_640x480``, ``hog_640x480``, ``color_hist_640x480``,
``how_hog_640x480``, ``marker_tracking_640x480``, plus ``prepare_640x480`` (the shared
resize/grey/segmentation stage alone), ``centroid_distance_4pts`` (the rolled towel's point
feature on the tracked markers), ``fpfh135_1000pts`` (the towel's FPFH on a 1000-point
cloud) and the dimension of each feature.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable

import cv2
import numpy as np

from rtdom.benchmarks.common import Report, parser
from rtdom.perception.config import PerceptionConfig
from rtdom.perception.markers import CameraIntrinsics, MarkerTracker
from rtdom.perception.segmentation import ColourGmmSegmenter
from rtdom.perception.spec import build_feature_set
from rtdom.perception.synthetic import SyntheticScene, Wrinkle, default_markers, render

__all__ = ["main"]


def _frames(n: int, cfg: PerceptionConfig) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``n`` distinct frames (cycled by the benchmark): wrinkles drift and rotate."""
    out = []
    markers = default_markers(cfg.markers.colours_rgb)
    for k in range(n):
        a = 2.0 * math.pi * k / max(n, 1)
        wrinkles = (
            Wrinkle(250 + 20 * math.sin(a), 200, math.radians(70 + 10 * math.cos(a)), 5.0, 0.45),
            Wrinkle(330, 260 + 15 * math.cos(a), math.radians(100), 7.0, 0.4),
            Wrinkle(400, 180, math.radians(20 + 15 * math.sin(a)), 4.0, 0.35),
        )
        scene = SyntheticScene(wrinkles=wrinkles, markers=markers, shift_px=(k % 5, k % 3), seed=k)
        out.append(render(scene))
    return out


def _time(fn: Callable[[int], object], frames: int, warmup: int = 3) -> np.ndarray:
    for i in range(warmup):
        fn(i)
    t = np.empty(frames)
    for i in range(frames):
        t0 = time.perf_counter_ns()
        fn(i)
        t[i] = (time.perf_counter_ns() - t0) * 1e-6
    return t


def main(argv: list[str] | None = None) -> int:
    p = parser("Per-frame latency of the perception feature extractors at 640x480 on one core.")
    p.add_argument("--frames", type=int, default=300, help="timed frames per extractor")
    p.add_argument("--smoke", action="store_true", help="tiny run for CI (5 frames)")
    p.add_argument("--cpu", type=int, default=None, help="pin the process to this CPU")
    args = p.parse_args(argv)
    frames = 5 if args.smoke else max(1, args.frames)
    cv2.setNumThreads(1)
    if args.cpu is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {args.cpu})

    cfg = PerceptionConfig()
    data = _frames(8 if args.smoke else 32, cfg)
    seg = ColourGmmSegmenter(cfg.segmentation.gmm_components, cfg.segmentation.colour_levels)
    seg.fit(data[0][0], data[0][2])
    sets = {
        name: build_feature_set(cfg, specs, segmenter=seg)
        for name, specs in (
            ("how", ["how"]),
            ("hog", ["hog"]),
            ("color_hist", ["color_hist"]),
            ("how_hog", ["how", "hog"]),
        )
    }
    report = Report(
        "perception feature extraction, 640x480 frames",
        {
            "frames": frames,
            "cv2_threads": cv2.getNumThreads(),
            "pinned_cpu": args.cpu,
            "working_scale": cfg.working_scale,
            "segmentation": "colour_gmm",
        },
    )
    n = len(data)
    preparer = sets["how"].preparer
    assert preparer is not None
    report.latency(
        "prepare_640x480", _time(lambda i: preparer.prepare(data[i % n][0]), frames), "ms"
    )
    for name, fs in sets.items():
        r = fs.extract(rgb=data[0][0])
        if not r.valid:
            raise SystemExit(f"{name}: invalid on the benchmark frame: {r.reason}")
        report.latency(
            f"{name}_640x480",
            _time(lambda i, fs=fs: fs.extract(rgb=data[i % n][0]), frames),  # type: ignore[misc]
            "ms",
        )
    h, w = cfg.height_px, cfg.width_px
    intr = CameraIntrinsics(
        fx=600.0, fy=600.0, cx=(w - 1) / 2.0, cy=(h - 1) / 2.0, width_px=w, height_px=h
    )
    m = cfg.markers
    tracker = MarkerTracker(
        m.colours_rgb,
        intr,
        np.eye(4),
        tolerance=m.tolerance,
        min_pixels=m.min_pixels,
        search_scale=m.search_scale,
        depth_min_m=m.depth_min_m,
        depth_max_m=m.depth_max_m,
        min_depth_fraction=m.min_depth_fraction,
    )
    obs = tracker.track(data[0][0], data[0][1])
    if not obs.all_valid:
        raise SystemExit(f"marker tracking failed on the benchmark frame: {obs.reasons}")
    report.latency(
        "marker_tracking_640x480",
        _time(lambda i: tracker.track(data[i % n][0], data[i % n][1]), frames),
        "ms",
    )
    # Point features: the rolled towel's [centroid, distance(0,1)] on the tracked markers,
    # and the towel's 135-bin FPFH on a dense 1000-point cloud (a wavy sheet).
    towel = build_feature_set(cfg, ["centroid", "distance(0,1)"])
    report.latency(
        "centroid_distance_4pts",
        _time(lambda i: towel.extract(points=obs.points_base_m, valid=obs.valid), frames),
        "ms",
    )
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.15, 0.15, (1000, 2))
    sheet = np.column_stack([xy, 0.02 * np.sin(20.0 * xy[:, 0])])
    fpfh = build_feature_set(cfg, ["fpfh(bins=135)"], n_points=None)
    report.latency("fpfh135_1000pts", _time(lambda i: fpfh.extract(points=sheet), frames), "ms")
    report.value("markers", tracker.n_markers, "count")
    for name, fs in sets.items():
        report.value(f"{name}_dim", fs.dim, "values")
    return report.finish(args.json)
