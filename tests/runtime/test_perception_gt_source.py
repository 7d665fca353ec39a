"""The perception process's ``markers`` source: features from the world's ground truth.

End to end on loopback, as :mod:`tests.runtime.test_perception_stamps`: this test's session
is the hub, ``run_perception`` runs in a thread with ``[perception.source] kind =
"markers"``, and a peer with the deployment's sim user publishes ground-truth marker
positions (``gt_markers``, robot base frame). The point features must be those of the
published points, stamped with their capture stamp; image features have no image and are
invalid with the reason.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh

from rtdom.benchmarks.features import perception_config_toml
from rtdom.config import loads
from rtdom.runtime.perception_process import run_perception
from rtdom.transport import keys
from rtdom.transport.auth import Role
from rtdom.transport.messages import FeatureMsg
from rtdom.transport.testing import loopback_auth, make_users, open_loopback_hub, open_loopback_peer

FEATURE = "shape"
WAIT_S = 60.0  # start-up and discovery on a loaded machine; conditions are polled
#: The cloth's four feedback points [m], robot base frame.
POINTS = np.array([[0.40, 0.15, 0.20], [0.40, -0.15, 0.22], [0.75, 0.15, 0.18], [0.75, -0.15, 0.2]])


def _run(tmp_path: Path, features: list[str]) -> dict[str, Any]:
    """Publish POINTS as the sim until perception answers; its first answer (raw msgpack)."""
    users = make_users(tmp_path / "users")
    hub, port = open_loopback_hub(auth=loopback_auth(users=users))
    got: list[dict[str, Any]] = []
    lock = threading.Lock()

    def on_feature(sample: zenoh.Sample) -> None:
        with lock:
            raw = sample.payload.to_bytes()
            got.append({**msgpack.unpackb(raw, raw=False), "raw": raw})

    sub = hub.declare_subscriber(keys.features(FEATURE), on_feature)
    toml = perception_config_toml(port, features, FEATURE, credentials_dir=str(users.path.parent))
    cfg = loads(toml.replace('kind = "zenoh"', 'kind = "markers"'))
    stop = threading.Event()
    codes: list[int] = []
    thread = threading.Thread(
        target=lambda: codes.append(run_perception(cfg, stop_event=stop)), daemon=True
    )
    thread.start()
    peer = None
    try:
        peer = open_loopback_peer(port, auth=loopback_auth(Role.SIM, users=users))
        deadline = time.monotonic() + WAIT_S
        seq = 0
        while time.monotonic() < deadline:
            seq += 1
            stamp = time.monotonic_ns()
            msg = FeatureMsg(keys.GROUND_TRUTH_FEATURE, POINTS.reshape(-1), True, "", seq, stamp)
            peer.put(keys.features(keys.GROUND_TRUTH_FEATURE), msg.encode())
            time.sleep(0.1)
            with lock:
                if got:
                    answer = got[0]
                    break
        else:
            raise AssertionError(f"perception published nothing within {WAIT_S} s")
    finally:
        stop.set()
        thread.join(WAIT_S)
        if peer is not None:
            peer.close()
        sub.undeclare()
        hub.close()
    assert codes == [0]
    return answer


def test_point_features_are_those_of_the_ground_truth_markers(tmp_path: Path) -> None:
    answer = _run(tmp_path, ["centroid", "distance(0,1)"])
    assert answer["valid"], answer["reason"]
    values = FeatureMsg.decode(answer["raw"]).values
    expected = np.r_[POINTS.mean(axis=0), np.sum((POINTS[0] - POINTS[1]) ** 2)]
    np.testing.assert_allclose(values, expected, atol=1e-12)
    assert 0 < answer["stamp_ns"] <= time.monotonic_ns()


def test_image_features_on_the_markers_source_are_refused_before_start(tmp_path: Path) -> None:
    toml = perception_config_toml(1, ["centroid", "hog"], FEATURE)
    cfg = loads(toml.replace('kind = "zenoh"', 'kind = "markers"'))
    with pytest.raises(ValueError, match="need camera images, which the 'markers' source"):
        run_perception(cfg, seconds=1.0)
