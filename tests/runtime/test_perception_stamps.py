"""The perception process refuses a camera frame stamped in the future.

End to end on loopback: this test's session is the hub, ``run_perception`` runs in a thread
with the Zenoh frame source, a peer publishes RGB-D frames (a synthetic cloth), and the
feature messages are collected raw (msgpack, not through the decoder, so what was sent is
seen as sent). A frame stamped +1 h must give an *invalid* feature that says why, never a
valid feature carrying that stamp; good frames before and after give valid features.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zenoh

from rtdom.benchmarks.features import perception_config_toml
from rtdom.config import loads
from rtdom.perception.synthetic import SyntheticScene, default_wrinkles, render
from rtdom.runtime.perception_process import frame_stamp_reason, run_perception
from rtdom.transport import keys
from rtdom.transport.auth import Role
from rtdom.transport.messages import MAX_STAMP_SKEW_NS, RgbdFrameMsg
from rtdom.transport.testing import loopback_auth, make_users, open_loopback_hub, open_loopback_peer

FEATURE = "shape"
HOUR_NS = 3600 * 10**9
WAIT_S = 60.0  # start-up and discovery on a loaded machine; conditions are polled


def _frame_bytes(rgb: np.ndarray, seq: int, stamp_ns: int) -> bytes:
    """An RGB-D frame's wire bytes with any stamp (the message class would refuse +1 h)."""
    good = RgbdFrameMsg(
        seq=seq,
        stamp_ns=0,
        rgb=rgb,
        depth_m=np.ones(rgb.shape[:2], np.float32),
        intrinsics=(600.0, 600.0, 320.0, 240.0),
        T_world_camera=np.eye(4),
    )
    wire = msgpack.unpackb(good.encode(), raw=False)
    wire["stamp_ns"] = stamp_ns
    data: bytes = msgpack.packb(wire, use_bin_type=True)
    return data


def test_frame_stamp_reason() -> None:
    now = 5 * HOUR_NS
    assert frame_stamp_reason(now, now) is None
    assert frame_stamp_reason(now + MAX_STAMP_SKEW_NS, now) is None
    assert frame_stamp_reason(now - HOUR_NS, now) is None
    why = frame_stamp_reason(now + HOUR_NS, now)
    assert why is not None and "3600000 ms in the future" in why


def test_a_future_stamped_frame_is_refused_not_published_as_a_valid_feature(
    tmp_path: Path,
) -> None:
    rgb = render(SyntheticScene(wrinkles=default_wrinkles()))[0]
    users = make_users(tmp_path / "users")
    hub, port = open_loopback_hub(auth=loopback_auth(users=users))
    got: list[dict[str, Any]] = []
    lock = threading.Lock()

    def on_feature(sample: zenoh.Sample) -> None:
        with lock:
            got.append(msgpack.unpackb(sample.payload.to_bytes(), raw=False))

    sub = hub.declare_subscriber(keys.features(FEATURE), on_feature)
    cfg = loads(
        perception_config_toml(port, ["hog"], FEATURE, credentials_dir=str(users.path.parent))
    )
    stop = threading.Event()
    codes: list[int] = []
    # A daemon thread, stopped in `finally`: a failure must not leave it running the process.
    thread = threading.Thread(
        target=lambda: codes.append(run_perception(cfg, stop_event=stop)), daemon=True
    )
    thread.start()
    peer = None
    try:
        # The frames come from the deployment's sim user: perception takes no one else's.
        peer = open_loopback_peer(port, auth=loopback_auth(Role.SIM, users=users))

        def publish_until(seq: int, stamp_ns: int, done: Any) -> dict[str, Any]:
            deadline = time.monotonic() + WAIT_S
            while time.monotonic() < deadline:
                peer.put(keys.camera_rgbd(), _frame_bytes(rgb, seq, stamp_ns))
                time.sleep(0.1)
                with lock:
                    hit = next((m for m in got if done(m)), None)
                if hit is not None:
                    return hit
            raise AssertionError(f"no feature for frame {seq} within {WAIT_S} s: {got[-3:]}")

        first = publish_until(1, time.monotonic_ns(), lambda m: m["valid"])
        assert len(first["values"]["shape"]) == 1  # a good frame: a valid HOG vector
        with lock:
            got.clear()
        future_ns = time.monotonic_ns() + HOUR_NS
        answer = publish_until(2, future_ns, lambda m: m["valid"] or "in the future" in m["reason"])
        assert not answer["valid"], "a +1 h frame was published as a valid feature"
        assert "in the future" in answer["reason"]
        assert answer["stamp_ns"] <= time.monotonic_ns()  # stamped when it arrived, not +1 h
        with lock:
            assert not any(m["valid"] or m["stamp_ns"] >= future_ns for m in got)
            got.clear()
        again = publish_until(3, time.monotonic_ns(), lambda m: m["valid"])
        assert again["valid"]  # the process carries on with good frames
    finally:
        stop.set()
        thread.join(WAIT_S)
        if peer is not None:
            peer.close()
        sub.undeclare()
        hub.close()
    assert codes == [0]
