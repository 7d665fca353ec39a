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

End to end (``--e2e``, on by default; ``--no-e2e`` skips it): ``frame_to_feature_msg`` [ms],
from the moment a 640×480 RGB-D frame of the simulated world is stamped and published
(``FramePublisher``, Zenoh shared memory; message construction and encoding included) to the
arrival of its ``FeatureMsg`` in the benchmark's subscriber callback, through the real
perception process (``python -m rtdom.runtime.perception_process``, features
``["positions"]``: marker tracking with the sphere fit). The frames are rendered from the
MuJoCo world beforehand (arms and human moving) and published at 30 Hz; the latency is
matched by the frame's capture stamp, which the feature message carries. Also reported:
frames published, feature messages received, the valid fraction, the largest marker error
against the ground truth [mm] and the frames the process dropped. Target ≤ 20 ms p99.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rtdom.benchmarks.common import parser
from rtdom.perception.config import PerceptionConfig
from rtdom.perception.markers import CameraIntrinsics, MarkerTracker
from rtdom.perception.segmentation import ColourGmmSegmenter
from rtdom.perception.spec import build_feature_set
from rtdom.perception.synthetic import SyntheticScene, Wrinkle, default_markers, render
from rtdom.stats import Report

__all__ = ["bench_frame_to_feature", "main", "world_frames"]

#: End-to-end run: camera rate [Hz], distinct world frames cycled, warm-up before timing [s],
#: the perception process's start-up allowance [s] (imports, Zenoh discovery).
E2E_RATE_HZ = 30.0
E2E_DISTINCT_FRAMES = 30
E2E_WARMUP_S = 1.0
E2E_STARTUP_TIMEOUT_S = 60.0
E2E_FEATURE_NAME = "bench_positions"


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


@dataclass(frozen=True)
class WorldFrames:
    """RGB-D frames of the simulated world with the ground truth of each.

    ``rgb`` (F, H, W, 3) uint8, ``depth_m`` (F, H, W) float32 [m]; ``markers_base_m``
    (F, M, 3) ground-truth marker centres in the robot base frame [m]; ``intrinsics``
    (fx, fy, cx, cy) [px]; ``T_world_camera`` (4×4); ``robot_base_pos_m`` the world config's.
    """

    rgb: np.ndarray
    depth_m: np.ndarray
    markers_base_m: np.ndarray
    intrinsics: tuple[float, float, float, float]
    T_world_camera: np.ndarray
    robot_base_pos_m: tuple[float, float, float]


def world_frames(
    n: int, *, obj: str = "cloth", steps_per_frame: int = 4, seed: int = 0
) -> WorldFrames:
    """``n`` camera frames of the simulated world while the arms and the human move.

    The arms swing joint_1 (mirrored, ±0.08 rad) and joint_2 (±0.06 rad); the cloth's
    scripted human moves its corners. One frame every ``steps_per_frame`` control periods.
    Used by the end-to-end benchmark and by tests/integration/test_perception_process.py.
    """
    from rtdom.hal.world import World
    from rtdom.world.config import WorldConfig

    wcfg = WorldConfig(object=obj, seed=seed)  # type: ignore[arg-type]  # checked by World
    with World(wcfg) as world:
        T_base_world = np.linalg.inv(world.T_world_base)
        home = {arm: world.home_q(arm) for arm in ("left", "right")}
        rgb, depth, truth = [], [], []
        for _ in range(n):
            for _ in range(steps_per_frame):
                t = world.time_s
                for arm, sign in (("left", 1.0), ("right", -1.0)):
                    q = home[arm].copy()
                    q[0] += sign * 0.08 * math.sin(2.0 * math.pi * 0.5 * t)
                    q[1] += 0.06 * math.sin(2.0 * math.pi * 0.4 * t)
                    world.set_joint_targets(arm, q)
                world.step()
            c, d = world.render_rgbd()
            rgb.append(c)
            depth.append(d)
            truth.append(world.marker_positions() @ T_base_world[:3, :3].T + T_base_world[:3, 3])
        return WorldFrames(
            rgb=np.stack(rgb),
            depth_m=np.stack(depth),
            markers_base_m=np.stack(truth),
            intrinsics=world.camera_intrinsics,
            T_world_camera=world.T_world_camera,
            robot_base_pos_m=wcfg.robot_base_pos_m,
        )


def perception_config_toml(
    port: int,
    features: list[str],
    name: str,
    *,
    obj: str = "cloth",
    robot_base_pos_m: tuple[float, ...] = (0.0, 0.0, 0.0),
    robot: str = "yumi",
    credentials_dir: str = "",
) -> str:
    """A TOML config for a perception process that connects to ``tcp/127.0.0.1:{port}``.

    ``obj`` is the simulated world's object: the marker radius follows it. ``robot`` and
    ``credentials_dir`` (the folder of the Zenoh users file the other sessions use) say
    whose perception it is (rtdom.transport.auth).
    """
    specs = ", ".join(f'"{f}"' for f in features)
    base = ", ".join(repr(float(v)) for v in robot_base_pos_m)
    return (
        f'robot = "{robot}"\n'
        f'[world]\nobject = "{obj}"\nrobot_base_pos_m = [{base}]\n'
        f'[zenoh]\nlisten = ["tcp/127.0.0.1:0"]\nconnect = ["tcp/127.0.0.1:{port}"]\n'
        f"credentials_dir = {str(credentials_dir)!r}\n"
        f'[perception]\nfeatures = [{specs}]\nname = "{name}"\n'
        f'[perception.source]\nkind = "zenoh"\n'
    )


def start_perception_process(config_path: Path, log_path: Path) -> subprocess.Popen[bytes]:
    """``python -m rtdom.runtime.perception_process --config FILE``, stderr to ``log_path``."""
    with open(log_path, "wb") as log:
        return subprocess.Popen(
            [
                sys.executable,
                "-m",
                "rtdom.runtime.perception_process",
                "--config",
                str(config_path),
            ],
            stdout=subprocess.DEVNULL,
            stderr=log,
        )


def stop_process(proc: subprocess.Popen[bytes], timeout_s: float = 10.0) -> int | None:
    """SIGTERM, wait up to ``timeout_s`` [s], then SIGKILL; the exit code (None if killed)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout_s)
            return None
    return proc.returncode


_SUMMARY = re.compile(r"perception summary: (.*)$", re.MULTILINE)


def parse_summary(log_text: str) -> dict[str, str]:
    """The ``key=value`` fields of the perception process's exit summary line ({} if none)."""
    m = _SUMMARY.search(log_text)
    if m is None:
        return {}
    return dict(kv.split("=", 1) for kv in m.group(1).split() if "=" in kv)


def bench_frame_to_feature(seconds: float) -> dict[str, Any]:
    """End-to-end latencies [ms] frame published → feature received (see the module doc)."""
    from rtdom.transport import keys
    from rtdom.transport.auth import Role
    from rtdom.transport.messages import FeatureMsg, RgbdFrameMsg
    from rtdom.transport.session import FramePublisher
    from rtdom.transport.testing import (
        loopback_auth,
        make_users,
        open_loopback_hub,
        open_loopback_peer,
        wait_until,
    )

    frames = world_frames(E2E_DISTINCT_FRAMES)
    robot = f"bench{os.getpid()}"  # its own perception, beside any deployment on this host
    arrivals: list[tuple[int, bytes]] = []
    lock = threading.Lock()

    def on_feature(sample: Any) -> None:
        now = time.monotonic_ns()
        data = sample.payload.to_bytes()
        with lock:
            arrivals.append((now, data))

    with tempfile.TemporaryDirectory(prefix="rtdom_bench_e2e_") as tmp:
        users = make_users(Path(tmp) / "users")
        hub, port = open_loopback_hub(auth=loopback_auth(users=users, robot=robot))
        # The frames come from the sim's Zenoh user, as in a deployment: perception takes
        # camera frames only from that user, on links the others open to it.
        camera = open_loopback_peer(port, auth=loopback_auth(Role.SIM, users=users, robot=robot))
        cfg_path, log_path = Path(tmp) / "perception.toml", Path(tmp) / "perception.log"
        cfg_path.write_text(
            perception_config_toml(
                port,
                ["positions"],
                E2E_FEATURE_NAME,
                robot_base_pos_m=frames.robot_base_pos_m,
                robot=robot,
                credentials_dir=str(users.path.parent),
            )
        )
        proc = start_perception_process(cfg_path, log_path)
        sub = hub.declare_subscriber(keys.features(E2E_FEATURE_NAME, robot), on_feature)
        pub = FramePublisher(camera, keys.camera_rgbd(robot))
        sent: dict[int, int] = {}  # stamp → frame index
        published = 0
        try:
            if not wait_until(
                lambda: pub.matching or proc.poll() is not None, E2E_STARTUP_TIMEOUT_S
            ):
                raise RuntimeError("the perception process did not subscribe to camera frames")
            if proc.poll() is not None:
                raise RuntimeError(f"the perception process exited with {proc.returncode}")
            period_ns = round(1e9 / E2E_RATE_HZ)
            n_warm = round(E2E_WARMUP_S * E2E_RATE_HZ)
            n_total = n_warm + max(1, round(seconds * E2E_RATE_HZ))
            timed_from_ns = 0
            next_ns = time.monotonic_ns()
            for k in range(n_total):
                next_ns += period_ns
                delay = (next_ns - time.monotonic_ns()) * 1e-9
                if delay > 0.0:
                    time.sleep(delay)
                i = k % E2E_DISTINCT_FRAMES
                stamp = time.monotonic_ns()
                if k == n_warm:
                    timed_from_ns = stamp
                msg = RgbdFrameMsg(
                    seq=k,
                    stamp_ns=stamp,
                    rgb=frames.rgb[i],
                    depth_m=frames.depth_m[i],
                    intrinsics=frames.intrinsics,
                    T_world_camera=frames.T_world_camera,
                )
                if pub.put(msg):
                    published += int(k >= n_warm)
                    sent[stamp] = i
            time.sleep(0.3)  # let the last feature messages land
        finally:
            code = stop_process(proc)
            sub.undeclare()
            pub.close()
            camera.close()
            hub.close()
        summary = parse_summary(log_path.read_text(errors="replace"))
    with lock:
        got = list(arrivals)
    latency_ms, errors_mm = [], []
    n_valid = n_received = 0
    for recv_ns, data in got:
        fmsg = FeatureMsg.decode(data)
        if fmsg.stamp_ns < timed_from_ns or fmsg.stamp_ns not in sent:
            continue
        n_received += 1
        latency_ms.append((recv_ns - fmsg.stamp_ns) * 1e-6)
        if fmsg.valid:
            n_valid += 1
            truth = frames.markers_base_m[sent[fmsg.stamp_ns]]
            errors_mm.append(
                1e3 * float(np.linalg.norm(fmsg.values.reshape(-1, 3) - truth, axis=1).max())
            )
    return {
        "latency_ms": np.asarray(latency_ms),
        "published": published,
        "received": n_received,
        "valid_fraction": n_valid / n_received if n_received else 0.0,
        "max_error_mm": max(errors_mm) if errors_mm else float("nan"),
        "dropped": int(summary.get("dropped", -1)),
        "exit_code": code,
    }


def main(argv: list[str] | None = None) -> int:
    p = parser("Per-frame latency of the perception feature extractors at 640x480 on one core.")
    p.add_argument("--frames", type=int, default=300, help="timed frames per extractor")
    p.add_argument("--smoke", action="store_true", help="tiny run for CI (5 frames, 1 s e2e)")
    p.add_argument("--cpu", type=int, default=None, help="pin the process to this CPU")
    p.add_argument(
        "--e2e",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also measure frame_to_feature_msg through the real perception process",
    )
    p.add_argument(
        "--seconds", type=float, default=20.0, help="timed seconds of the end-to-end run"
    )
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
    if args.e2e:
        e2e_s = 1.0 if args.smoke else max(1.0, args.seconds)
        report.params["e2e_seconds"] = e2e_s
        report.params["e2e_rate_hz"] = E2E_RATE_HZ
        e2e = bench_frame_to_feature(e2e_s)
        report.latency("frame_to_feature_msg", e2e["latency_ms"], "ms")
        report.value("e2e_frames_published", e2e["published"], "count")
        report.value("e2e_features_received", e2e["received"], "count")
        report.value("e2e_valid_fraction", round(e2e["valid_fraction"], 4), "fraction")
        report.value("e2e_max_marker_error", round(e2e["max_error_mm"], 3), "mm")
        report.value("e2e_dropped_frames", e2e["dropped"], "count")
        report.value("e2e_exit_code", -1 if e2e["exit_code"] is None else e2e["exit_code"], "code")
    return report.finish(args.json)
