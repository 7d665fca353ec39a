"""The lock-free wake-up the loop thread shares with normal-priority threads."""

from __future__ import annotations

import threading
import time

from rtdom.transport.wakeup import Wakeup


def test_a_signal_is_kept_until_cleared_and_wakes_a_waiter_in_another_thread() -> None:
    w = Wakeup()
    try:
        assert not w.is_set()
        t0 = time.monotonic()
        assert w.wait(0.02) is False  # nothing signalled: the timeout ends it
        assert time.monotonic() - t0 >= 0.015
        w.signal()
        w.signal()
        assert w.wait(0.0) and w.is_set()  # level, not edge: still set after a wait
        w.clear()
        assert not w.is_set()  # one clear resets however many signals
        timer = threading.Timer(0.05, w.signal)
        timer.start()
        assert w.wait(5.0)  # woken by the other thread, long before the timeout
        timer.join()
    finally:
        w.close()


def test_clear_check_wait_loses_no_hand_over() -> None:
    # The consumers' pattern: a value stored and signalled between the check and the wait
    # must end the wait at once.
    w = Wakeup()
    box: list[int] = []
    try:
        w.clear()
        assert not box  # the check: nothing yet
        box.append(1)  # ... a producer stores and signals right here ...
        w.signal()
        assert w.wait(0.0)  # already set: the wait ends without blocking
    finally:
        w.close()


def test_a_closed_wakeup_ignores_signals_and_never_blocks() -> None:
    w = Wakeup()
    w.close()
    w.close()  # idempotent
    w.signal()  # no write to a descriptor number another file may have by now
    w.clear()
    assert w.wait(None) is False
