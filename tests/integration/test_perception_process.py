"""End to end: simulated-world frames → the real perception process → feature messages.

Three processes on loopback, multicast scouting off, all users of one throwaway deployment
(a users file in the test's folder): this test's Zenoh session listens on a free port (the
hub) and subscribes to the features; a publisher process (multiprocessing, spawn), the
deployment's ``sim`` user, publishes the simulated world's RGB-D frames at 30 Hz with the
ground truth of each (``gt_markers``, as the sim process does), then a stream of malformed
frames, then good frames again; the perception process (``python -m rtdom.runtime.perception_process``)
connects to the hub. The world frames are rendered once before publishing starts (arms and
human moving), so the 30 Hz stream does not depend on the render time on a loaded machine.

Also: the video source (a file written with ``cv2.VideoWriter``) with image features, and
the benchmark's smoke run.
"""

from __future__ import annotations

import multiprocessing as mp
import threading
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import cv2
import msgpack
import numpy as np
import pytest

from rtdom.benchmarks.features import (
    parse_summary,
    perception_config_toml,
    start_perception_process,
    stop_process,
    world_frames,
)
from rtdom.config import loads
from rtdom.perception.pipeline import Frame
from rtdom.perception.synthetic import SyntheticScene, default_markers, default_wrinkles, render
from rtdom.runtime.perception_process import ZenohFrameSource, run_perception
from rtdom.transport import keys
from rtdom.transport.auth import DeploymentUsers, Role, SessionAuth
from rtdom.transport.config import ZenohConfig
from rtdom.transport.messages import FeatureMsg, RgbdFrameMsg
from rtdom.transport.session import (
    FramePublisher,
    LatestValue,
    MsgPublisher,
    open_session,
)
from rtdom.transport.testing import (
    loopback_auth,
    loopback_sessions,
    make_users,
    open_loopback_hub,
    wait_until,
)

pytestmark = pytest.mark.slow

FEATURE = "shape"
RATE_HZ = 30.0
#: Phases of the publisher [s]: good frames, malformed ones, good ones again.
GOOD_S = 3.0
RECOVER_S = 1.0
#: Each malformed kind is sent once per camera period until the parent has seen perception
#: answer it (an invalid feature that says why), for at most this long [s]: on a slow or
#: loaded machine perception takes only the newest frame, so a fixed number of repeats could
#: all be overwritten before it looked.
BAD_KIND_TIMEOUT_S = 30.0
#: What perception's answer to each malformed kind says.
BAD_REASONS = {
    "garbage": "could not be decoded",
    "wrong_dtype": "could not be decoded",
    "wrong_shape": "(480, 640, 3)",
    "background": "not visible",
    "no_depth": "valid depth",
}
#: Tracked marker centres vs ground truth [m] (the sim test shows ≤ 0.2 mm).
POINT_TOL_M = 0.003
#: Start-up allowance of the child processes (imports, Zenoh discovery) [s].
STARTUP_S = 60.0


def _hub(users: DeploymentUsers) -> tuple[Any, int]:
    """This test's session (the deployment's client user), listening on a free port."""
    return open_loopback_hub(auth=loopback_auth(users=users))


def _malformed_payloads(frame: RgbdFrameMsg) -> dict[str, bytes | RgbdFrameMsg]:
    """Each kind of bad input: decodes but unusable, or does not decode at all."""
    obj = msgpack.unpackb(frame.encode(), raw=False)
    obj["rgb"]["dtype"] = "uint16"  # a known wire dtype, but not the one rgb must have
    wrong_dtype = msgpack.packb(obj, use_bin_type=True)
    h, w = 240, 320
    small = RgbdFrameMsg(
        seq=0,
        stamp_ns=0,
        rgb=np.ascontiguousarray(frame.rgb[:h, :w]),
        depth_m=np.ascontiguousarray(frame.depth_m[:h, :w]),
        intrinsics=frame.intrinsics,
        T_world_camera=frame.T_world_camera,
    )
    background = RgbdFrameMsg(
        seq=0,
        stamp_ns=0,
        rgb=np.full_like(frame.rgb, 70),  # the table only: no marker colour anywhere
        depth_m=frame.depth_m,
        intrinsics=frame.intrinsics,
        T_world_camera=frame.T_world_camera,
    )
    no_depth = RgbdFrameMsg(
        seq=0,
        stamp_ns=0,
        rgb=frame.rgb,
        depth_m=np.zeros_like(frame.depth_m),
        intrinsics=frame.intrinsics,
        T_world_camera=frame.T_world_camera,
    )
    return {
        "garbage": b"\x93\x01\xffnot a frame" * 40,
        "wrong_dtype": wrong_dtype,
        "wrong_shape": small,
        "background": background,
        "no_depth": no_depth,
    }


def _publisher(port: int, users_path: str, conn: Connection) -> None:
    """Child process: world frames at 30 Hz with ground truth, malformed frames, good again."""
    frames = world_frames(20)
    auth = SessionAuth(Role.SIM, DeploymentUsers.load(users_path))  # perception's frame source
    session = open_session(ZenohConfig.connecting_to(port), auth)
    frame_pub = FramePublisher(session, keys.camera_rgbd())
    raw_pub = session.declare_publisher(keys.camera_rgbd())
    gt_pub = MsgPublisher(session, keys.features("gt_markers"))
    period_ns = round(1e9 / RATE_HZ)
    next_ns = 0
    seq = 0

    def tick() -> int:
        nonlocal next_ns
        next_ns += period_ns
        delay = (next_ns - time.monotonic_ns()) * 1e-9
        if delay > 0.0:
            time.sleep(delay)
        return time.monotonic_ns()

    def good(i: int) -> None:
        nonlocal seq
        seq += 1
        stamp = tick()
        k = i % frames.rgb.shape[0]
        gt = FeatureMsg("gt_markers", frames.markers_base_m[k].reshape(-1), True, "", seq, stamp)
        gt_pub.put(gt)
        frame_pub.put(
            RgbdFrameMsg(
                seq,
                stamp,
                frames.rgb[k],
                frames.depth_m[k],
                frames.intrinsics,
                frames.T_world_camera,
            )
        )

    try:
        ok = wait_until(lambda: frame_pub.matching and gt_pub.matching, STARTUP_S)
        conn.send(("ready", ok))
        if not ok:
            return
        template = RgbdFrameMsg(
            0, 0, frames.rgb[0], frames.depth_m[0], frames.intrinsics, frames.T_world_camera
        )
        bad = _malformed_payloads(template)
        next_ns = time.monotonic_ns()
        phases = {"good_start": next_ns}
        for i in range(round(GOOD_S * RATE_HZ)):
            good(i)
        phases["bad_start"] = time.monotonic_ns()
        for kind, payload in bad.items():
            conn.send(("bad", kind, time.monotonic_ns()))
            deadline = time.monotonic() + BAD_KIND_TIMEOUT_S
            while not conn.poll() and time.monotonic() < deadline:
                stamp = tick()
                if isinstance(payload, bytes):
                    raw_pub.put(payload)
                else:
                    seq += 1
                    frame_pub.put(
                        RgbdFrameMsg(
                            seq,
                            stamp,
                            payload.rgb,
                            payload.depth_m,
                            payload.intrinsics,
                            payload.T_world_camera,
                        )
                    )
            if conn.poll():
                conn.recv()  # "next": perception answered this kind
            next_ns = time.monotonic_ns()
            phases[f"{kind}_end"] = next_ns
        phases["recover_start"] = time.monotonic_ns()
        for i in range(round(RECOVER_S * RATE_HZ)):
            good(i)
        phases["end"] = time.monotonic_ns()
        conn.send(("done", phases))
    finally:
        raw_pub.undeclare()
        frame_pub.close()
        gt_pub.close()
        session.close()


class _Collector:
    """Subscriber callbacks that only append (arrival stamp, payload) for decoding later."""

    def __init__(self) -> None:
        self.items: list[tuple[int, bytes]] = []
        self._lock = threading.Lock()

    def __call__(self, sample: Any) -> None:
        now = time.monotonic_ns()
        data = sample.payload.to_bytes()
        with self._lock:
            self.items.append((now, data))

    def messages(self) -> list[tuple[int, FeatureMsg]]:
        with self._lock:
            items = list(self.items)
        return [(t, FeatureMsg.decode(d)) for t, d in items]


def test_world_frames_to_valid_features_and_malformed_frames_survive(
    tmp_path: Path,
) -> None:
    """Every feature perception publishes from a world frame carries that frame's capture
    stamp and matches its ground truth; each kind of malformed frame is answered by an
    invalid feature that says why; the process goes on. (Its rate and latency are measured by
    ``tools/bench_features.py``: they depend on the machine.)"""
    users = make_users(tmp_path / "users")
    hub, port = _hub(users)
    features, truth = _Collector(), _Collector()
    subs = [
        hub.declare_subscriber(keys.features(FEATURE), features),
        hub.declare_subscriber(keys.features("gt_markers"), truth),
    ]
    cfg_path, log_path = tmp_path / "perception.toml", tmp_path / "perception.log"
    cfg_path.write_text(
        perception_config_toml(port, ["positions"], FEATURE, credentials_dir=str(users.path.parent))
    )
    loads(cfg_path.read_text())  # the config the child gets is valid
    ctx = mp.get_context("spawn")  # no fork: this process holds Zenoh runtime threads
    parent, child = ctx.Pipe()
    perception = start_perception_process(cfg_path, log_path)
    publisher = ctx.Process(target=_publisher, args=(port, str(users.path), child), daemon=True)
    publisher.start()
    try:
        assert parent.poll(STARTUP_S), "publisher did not start"
        tag, ok = parent.recv()
        assert tag == "ready" and ok, "perception process never subscribed to the camera key"
        while True:
            assert parent.poll(GOOD_S + RECOVER_S + BAD_KIND_TIMEOUT_S + 30.0), "publisher hung"
            msg = parent.recv()
            if msg[0] == "done":
                phases = msg[1]
                break
            _, kind, t_sent = msg  # the publisher sends this kind until we say "next"
            answered = wait_until(
                lambda k=kind, t=t_sent: any(
                    not m.valid and BAD_REASONS[k] in m.reason
                    for at, m in features.messages()
                    if at >= t
                ),
                BAD_KIND_TIMEOUT_S,
                poll_s=0.05,
            )
            assert answered, f"perception never answered the {kind!r} frames"
            parent.send("next")
        time.sleep(0.3)  # the last feature messages
        assert perception.poll() is None, "the perception process died during the run"
        code = stop_process(perception, timeout_s=5.0)
        t_stopped = time.monotonic_ns()
    finally:
        publisher.join(10)
        if publisher.is_alive():
            publisher.kill()
        stop_process(perception)
        for s in subs:
            s.undeclare()
        hub.close()
    log = log_path.read_text(errors="replace")
    assert code == 0, log
    summary = parse_summary(log)
    assert summary, log

    got = features.messages()
    gt = {m.stamp_ns: m.values.reshape(-1, 3) for _, m in truth.messages()}
    good_a = [(t, m) for t, m in got if phases["good_start"] <= m.stamp_ns < phases["bad_start"]]
    good_c = [(t, m) for t, m in got if phases["recover_start"] <= m.stamp_ns <= phases["end"]]
    bad = [m for _, m in got if phases["bad_start"] <= m.stamp_ns < phases["recover_start"]]

    assert sum(m.valid for _, m in good_a) >= 10, log
    # Every valid message carries a published frame's capture stamp and matches its truth.
    valid = [m for _, m in good_a + good_c if m.valid]
    assert len(valid) >= 0.9 * len(good_a + good_c)
    for m in valid:
        assert m.name == FEATURE and m.values.shape == (12,)
        assert m.stamp_ns in gt, "stamp_ns is not a frame's capture stamp"
        err = np.linalg.norm(m.values.reshape(4, 3) - gt[m.stamp_ns], axis=1)
        assert err.max() < POINT_TOL_M, err
    seqs = [m.seq for _, m in got]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)

    # Malformed input: invalid messages that say why, no valid one, and the process went on.
    assert bad and not any(m.valid for m in bad)
    assert all(m.reason and m.values.size == 0 for m in bad)
    reasons = " | ".join(m.reason for m in bad)
    assert "could not be decoded" in reasons  # garbage bytes, wrong dtype
    assert "(480, 640, 3)" in reasons  # 320×240 frame
    assert "not visible" in reasons  # markers out of view / occluded
    assert "valid depth" in reasons  # depth all zero
    assert sum(m.valid for _, m in good_c) >= 15, "no recovery after the malformed frames"
    assert int(summary["decode_errors"]) >= 2
    assert int(summary["frames"]) >= 20
    assert int(summary["errors"]) == 0
    assert int(summary["valid"]) + int(summary["invalid"]) == int(summary["published"])
    assert t_stopped - phases["end"] < 30_000_000_000  # SIGTERM honoured (exit 0 above)


def test_zenoh_source_takes_the_newest_frame_and_counts_the_dropped_ones() -> None:
    rng = np.random.default_rng(0)
    with loopback_sessions(2) as (hub, peer):
        source = ZenohFrameSource(hub, keys.camera_rgbd())
        pub = FramePublisher(peer, keys.camera_rgbd())
        assert wait_until(lambda: pub.matching, 5.0)
        depth = np.full((48, 64), 1.0, dtype=np.float32)
        for seq in range(1, 6):  # five frames before the loop looks: four are stale
            rgb = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
            assert pub.put(
                RgbdFrameMsg(seq, 1000 + seq, rgb, depth, (60.0, 60.0, 32.0, 24.0), np.eye(4))
            )
        assert wait_until(lambda: source.arrivals == 5, 5.0)
        frame = source.poll(1.0)
        assert isinstance(frame, Frame) and frame.seq == 5 and frame.stamp_ns == 1005
        assert source.dropped == 4
        assert source.poll(0.05) is None  # nothing new
        peer.put(keys.camera_rgbd(), b"not msgpack")
        assert wait_until(lambda: source.arrivals == 6, 5.0)
        why = source.poll(1.0)
        assert isinstance(why, str) and "could not be decoded" in why
        assert source.decode_errors == 1 and source.dropped == 4
        pub.close()
        source.close()


def _write_video(path: Path, n: int) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (640, 480))
    assert writer.isOpened(), "OpenCV cannot write MJPG .avi here"
    markers = default_markers(((255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 0)))
    for k in range(n):
        scene = SyntheticScene(
            wrinkles=default_wrinkles(), markers=markers, shift_px=(2 * k, k), seed=k
        )
        rgb = render(scene)[0]
        writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    writer.release()


def _run_video(tmp_path: Path, features: list[str], n_frames: int) -> tuple[int, list[FeatureMsg]]:
    """run_perception (this process, its own thread) on a recorded file; messages received."""
    video = tmp_path / "cloth.avi"
    if not video.exists():
        _write_video(video, n_frames)
    users = make_users(tmp_path / "users")
    hub, port = _hub(users)
    toml = perception_config_toml(
        port, features, FEATURE, credentials_dir=str(users.path.parent)
    ).replace('kind = "zenoh"', f'kind = "video"\npath = "{video}"\nrate_hz = 60.0')
    cfg = loads(toml)
    out: list[FeatureMsg] = []
    codes: list[int] = []
    with LatestValue(hub, keys.features(FEATURE), FeatureMsg) as sub:
        thread = threading.Thread(target=lambda: codes.append(run_perception(cfg, seconds=20.0)))
        thread.start()
        deadline = time.monotonic() + 20.0
        while thread.is_alive() and time.monotonic() < deadline:
            if sub.wait(0.05):
                r = sub.take()
                if r is not None:
                    out.append(r.msg)
        thread.join(5.0)
    hub.close()
    assert not thread.is_alive()
    return codes[0], out


def test_video_source_gives_image_features_and_says_point_features_need_depth(
    tmp_path: Path,
) -> None:
    code, msgs = _run_video(tmp_path, ["hog"], 24)
    assert code == 0  # the file ended: a normal stop
    assert len(msgs) >= 5 and all(m.valid and m.values.shape == (1260,) for m in msgs)
    assert all(np.all(np.isfinite(m.values)) for m in msgs)
    assert len({m.values.tobytes() for m in msgs}) > 1  # the frames differ, so do the features

    code, msgs = _run_video(tmp_path, ["centroid"], 24)
    assert code == 0 and msgs
    assert not any(m.valid for m in msgs)
    assert all("no depth" in m.reason for m in msgs)


def test_run_perception_fails_cleanly_without_a_camera_device() -> None:
    cfg = loads(
        '[perception]\nfeatures = ["hog"]\n[perception.source]\nkind = "opencv"\ndevice = 97\n'
    )
    assert run_perception(cfg, seconds=1.0) == 1
