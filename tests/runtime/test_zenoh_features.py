"""The daemon's feature source over real Zenoh sessions: newest sample, bounded wait."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from rtdom.runtime.daemon_messages import ZenohFeatures
from rtdom.transport import keys
from rtdom.transport.messages import FeatureMsg
from rtdom.transport.session import LatestValue, MsgPublisher
from rtdom.transport.testing import loopback_sessions, wait_until

TIMEOUT_S = 5.0  # generous for a loaded machine; the test passes long before it


def _feature(seq: int) -> FeatureMsg:
    return FeatureMsg("centroid", np.full(3, float(seq)), True, "", seq, time.monotonic_ns())


def test_wait_newer_wakes_on_arrival_without_polling(monkeypatch: pytest.MonkeyPatch) -> None:
    with (
        loopback_sessions(2) as (hub, peer),
        LatestValue(hub, keys.features("centroid"), FeatureMsg) as sub,
        MsgPublisher(peer, keys.features("centroid")) as pub,
    ):
        assert wait_until(lambda: pub.matching, TIMEOUT_S)
        features = ZenohFeatures(sub, 3)
        assert features.wait_newer(-1, 20_000_000) is None  # nothing ever arrived
        assert pub.put(_feature(1))
        first = features.wait_newer(-1, round(TIMEOUT_S * 1e9))
        assert first is not None and first.seq == 1 and first.valid

        me, sleeps = threading.get_ident(), []
        real_sleep = time.sleep

        def counting_sleep(s: float) -> None:
            if threading.get_ident() == me:
                sleeps.append(s)
            real_sleep(s)

        monkeypatch.setattr(time, "sleep", counting_sleep)
        same = features.wait_newer(1, 30_000_000)  # nothing newer: the old sample
        assert same is not None and same.seq == 1
        putter = threading.Timer(0.05, lambda: pub.put(_feature(2)))
        putter.start()
        try:
            newer = features.wait_newer(1, round(TIMEOUT_S * 1e9))
        finally:
            putter.join()
        assert newer is not None and newer.seq == 2 and newer.values.tolist() == [2.0] * 3
        assert sleeps == [], "wait_newer polled with sleeps instead of the wake-up"
