"""PutWorker: puts leave the caller's thread, in order; a stalled put never blocks the caller."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import zenoh

from rtdom.transport import keys
from rtdom.transport.messages import FeatureMsg
from rtdom.transport.put_worker import PutWorker
from rtdom.transport.session import MsgPublisher
from rtdom.transport.testing import loopback_sessions, wait_until

TIMEOUT_S = 5.0  # generous: CI machines are slow and shared; tests pass long before it


class ThreadNoting:
    """Forwards puts to a real Zenoh publisher and notes the thread each put ran on."""

    def __init__(self, pub: zenoh.Publisher) -> None:
        self.pub = pub
        self.threads: list[str] = []

    def put(self, payload: bytes, attachment: bytes | None = None) -> None:
        self.threads.append(threading.current_thread().name)
        self.pub.put(payload, attachment=attachment)


class StalledLink:
    """Stands for a link whose put stalls (a full TCP send buffer, a VM stall) until
    released; records the payloads in the order they were put."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.entered = threading.Event()
        self.payloads: list[bytes] = []

    def put(self, payload: bytes, attachment: bytes | None = None) -> None:
        self.entered.set()
        self.release.wait(TIMEOUT_S)
        self.payloads.append(payload)


def _feature(seq: int) -> FeatureMsg:
    return FeatureMsg("centroid", np.full(3, float(seq)), True, "", seq, time.monotonic_ns())


def test_puts_run_on_the_worker_thread_in_order_and_close_puts_what_is_queued() -> None:
    got: list[int] = []
    with loopback_sessions(2) as (hub, peer):
        key = keys.features("centroid")
        sub = hub.declare_subscriber(
            key, lambda s: got.append(FeatureMsg.decode(s.payload.to_bytes()).seq)
        )
        zpub = peer.declare_publisher(key)
        assert wait_until(lambda: zpub.matching_status.matching, TIMEOUT_S)
        noting = ThreadNoting(zpub)
        worker = PutWorker("test-put")
        for seq in range(50):
            assert worker.submit(noting, _feature(seq).encode())
        worker.close()
        assert worker.put_count == 50 and worker.pending == 0
        assert set(noting.threads) == {"test-put"}
        assert wait_until(lambda: len(got) == 50, TIMEOUT_S)
        assert got == list(range(50))
        sub.undeclare()
        zpub.undeclare()


def test_a_stalled_put_never_blocks_the_caller_and_a_full_queue_drops_the_newest() -> None:
    link = StalledLink()
    worker = PutWorker("test-put", capacity=4)
    assert worker.submit(link, b"0")
    assert link.entered.wait(TIMEOUT_S)  # the worker is now stuck in that put
    accepted = [worker.submit(link, str(i).encode()) for i in range(1, 8)]
    assert accepted == [True] * 4 + [False] * 3
    assert worker.dropped == 3 and worker.pending == 4
    link.release.set()
    worker.close()
    assert link.payloads == [b"0", b"1", b"2", b"3", b"4"]
    assert worker.put_count == 5 and worker.errors == 0


def test_a_failed_put_is_counted_by_the_worker_and_a_closed_worker_by_the_publisher() -> None:
    with loopback_sessions(1) as (hub,):
        worker = PutWorker("test-put")
        pub = MsgPublisher(hub, keys.features("centroid"), worker=worker)
        undeclared: Any = hub.declare_publisher(keys.features("other"))
        undeclared.undeclare()
        assert worker.submit(undeclared, b"x")  # handed over; the put itself fails
        assert pub.put(_feature(1))
        worker.close()
        assert worker.errors == 1 and worker.put_count == 1 and worker.last_error
        assert not pub.put(_feature(2))  # the worker is closed: refused, counted
        assert pub.errors == 1 and "closed or its queue is full" in pub.last_error
        pub.close()
