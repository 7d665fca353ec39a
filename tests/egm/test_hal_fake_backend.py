"""The arm-backend interface (lifecycle, context manager, rings) through the shipped fake."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from rtdom.hal.base import (
    BackendError,
    BackendEvent,
    ClockKind,
    ClockSource,
    EventRing,
    LatencyRing,
    Lifecycle,
    Status,
    worst,
)
from rtdom.hal.fake import FakeArmBackend
from rtdom.motion.description import YUMI
from rtdom.motion.smoothing import SmootherConfig

Q0 = {
    "left": [0.1, -0.5, 0.2, 0.3, 0.4, 0.5, 0.6],
    "right": [-0.1, -0.5, 0.2, -0.3, 0.4, 0.5, -0.6],
}


def test_lifecycle_transitions_are_enforced() -> None:
    fake = FakeArmBackend(q0_rad=Q0)
    assert fake.lifecycle is Lifecycle.UNCONFIGURED
    assert fake.read() is Status.ERROR
    assert fake.activate() is Status.ERROR  # not configured
    assert fake.configure() is Status.OK and fake.lifecycle is Lifecycle.INACTIVE
    assert fake.configure() is Status.ERROR  # twice
    assert fake.write(np.zeros((2, 7))) is Status.ERROR  # not active
    assert fake.activate() is Status.OK and fake.lifecycle is Lifecycle.ACTIVE
    assert fake.cleanup() is Status.ERROR  # must deactivate first
    assert fake.deactivate() is Status.OK and fake.lifecycle is Lifecycle.INACTIVE
    assert fake.cleanup() is Status.OK and fake.lifecycle is Lifecycle.UNCONFIGURED


def test_first_order_tracking_of_the_cores_references() -> None:
    tau, dt = 0.05, 0.004
    fake = FakeArmBackend(q0_rad=Q0, tau_s=tau, dt_s=dt)
    with fake:
        q0 = np.array([Q0["left"], Q0["right"]])
        target = q0 + 0.2
        assert fake.write(target) is Status.OK
        alpha = 1.0 - math.exp(-dt / tau)
        expected = q0.copy()
        n = 50
        previous_ref = q0.copy()
        for _ in range(n):
            assert fake.cycle() is Status.OK  # the servo core: one Ruckig step per arm
            ref = fake.reference_rad
            np.testing.assert_array_equal(ref, fake.core.q_ref_rad)
            assert np.all(ref >= previous_ref) and np.all(ref <= target)  # smoothed, no jump
            previous_ref = ref
            assert fake.read() is Status.OK
            expected += alpha * (ref - expected)
        np.testing.assert_allclose(fake.state.q_rad, expected, atol=1e-12)
        assert np.all(fake.state.qd_rad_s > 0.0)
        assert fake.state.stamp_ns == round(n * dt * 1e9)
        assert fake.cycles == fake.reads == n
        for _ in range(1000):  # 4 s: Ruckig arrives, the lag follows
            fake.cycle()
            fake.read()
        np.testing.assert_allclose(fake.reference_rad, target, atol=1e-9)
        np.testing.assert_allclose(fake.state.q_rad, target, atol=1e-6)


def test_out_of_range_targets_are_clamped_and_bad_ones_refused() -> None:
    with FakeArmBackend(q0_rad=Q0) as fake:
        margin = SmootherConfig().limit_margin_rad
        far = np.full((2, 7), 50.0)
        assert fake.write(far) is Status.OK
        np.testing.assert_allclose(fake.target_rad[0], YUMI.arm("left").upper_rad - margin)
        assert fake.targets_clamped == 2
        bad = np.array([Q0["left"], [math.nan] * 7])
        assert fake.write(bad) is Status.ERROR
        np.testing.assert_allclose(fake.target_rad[0], Q0["left"])  # the good row was taken
        np.testing.assert_allclose(fake.target_rad[1], YUMI.arm("right").upper_rad - margin)
        assert fake.write(np.zeros((2, 6))) is Status.ERROR
        assert fake.targets_refused == 2
        kinds = [kind for _, _, kind in fake.events.drain()]
        assert kinds.count(BackendEvent.TARGET_CLAMPED) == 2
        assert kinds.count(BackendEvent.TARGET_REFUSED) == 2


def test_context_exit_stops_the_arms_without_masking_the_exception() -> None:
    fake = FakeArmBackend(q0_rad=Q0, tau_s=0.05)
    with pytest.raises(ZeroDivisionError), fake:
        fake.write(np.array([Q0["left"], Q0["right"]]) + 0.3)
        for _ in range(10):
            fake.cycle()
            fake.read()
        assert np.any(fake.state.qd_rad_s != 0.0)
        _ = 1 / 0
    assert fake.lifecycle is Lifecycle.UNCONFIGURED
    np.testing.assert_array_equal(fake.state.qd_rad_s, 0.0)
    np.testing.assert_array_equal(fake.state.q_ref_rad, fake.state.q_rad)  # holding: at rest
    assert fake.cleaned_up_count == 1


class _BrokenStop(FakeArmBackend):
    def _on_deactivate(self) -> Status:
        raise RuntimeError("stop failed")


def test_a_failing_stop_does_not_replace_the_exception_already_unwinding(
    caplog: pytest.LogCaptureFixture,
) -> None:
    fake = _BrokenStop(q0_rad=Q0)
    with caplog.at_level(logging.ERROR), pytest.raises(KeyError), fake:
        raise KeyError("the original")
    assert "error while stopping" in caplog.text
    assert fake.lifecycle is Lifecycle.UNCONFIGURED  # cleanup still ran
    # Without an exception unwinding, the stop's failure is not hidden.
    fake2 = _BrokenStop(q0_rad=Q0)
    with pytest.raises(RuntimeError, match="stop failed"), fake2:
        pass


class _NoConfigure(FakeArmBackend):
    def _on_configure(self) -> Status:
        return Status.ERROR


def test_entering_raises_when_configure_fails() -> None:
    with pytest.raises(BackendError, match="configure"), _NoConfigure():
        pass


def test_injected_status_is_returned_once() -> None:
    with FakeArmBackend() as fake:
        fake.inject(Status.COMM_LOSS)
        assert fake.read() is Status.COMM_LOSS
        assert fake.read() is Status.OK


def test_worst_orders_statuses_by_severity() -> None:
    assert worst(Status.OK, Status.TIMEOUT) is Status.TIMEOUT
    assert worst(Status.ERROR, Status.COMM_LOSS) is Status.ERROR
    assert worst(Status.DEACTIVATE, Status.COMM_LOSS) is Status.COMM_LOSS


def test_event_ring_overwrites_oldest_and_counts() -> None:
    ring = EventRing(3, ("left", "right"))
    for k in range(5):
        ring.push(k, k % 2, BackendEvent.GUARD_CLAMP)
    assert ring.overwritten == 2 and ring.total == 5
    events = ring.drain()
    assert [e[0] for e in events] == [2, 3, 4]
    assert [e[1] for e in events] == ["left", "right", "left"]
    assert len(ring) == 0 and ring.drain() == []


def test_latency_ring_keeps_the_newest_in_order() -> None:
    ring = LatencyRing(4)
    for k in range(6):
        ring.push(k)
    np.testing.assert_array_equal(ring.samples_ns(), [2, 3, 4, 5])
    assert ring.count == 6
    ring.clear()
    assert ring.samples_ns().size == 0


def test_a_clock_source_says_how_the_backend_is_clocked() -> None:
    assert FakeArmBackend(dt_s=0.002).clock == ClockSource(ClockKind.WALL_PERIODIC, 0.002)
    with pytest.raises(ValueError, match="wait"):
        ClockSource(ClockKind.HARDWARE_CLOCKED, 0.004)  # a hardware clock needs its read
    with pytest.raises(ValueError, match="wait"):
        ClockSource(ClockKind.WALL_PERIODIC, 0.004, wait=lambda timeout_s: Status.OK)
    with pytest.raises(ValueError, match="period_s"):
        ClockSource(ClockKind.WALL_PERIODIC, 0.0)


def test_stop_brakes_through_the_core_and_at_rest_follows() -> None:
    with FakeArmBackend(q0_rad=Q0, tau_s=0.0) as fake:
        fake.write(np.array([Q0["left"], Q0["right"]]) + 1.0)
        for _ in range(50):
            fake.cycle()
            fake.read()
        assert not fake.at_rest and not fake.stopping
        fake.stop()
        assert fake.stopping
        for _ in range(500):
            fake.cycle()
            fake.read()
        assert fake.at_rest and fake.stopping  # resting after the stop, until a target
        assert np.all(fake.state.q_rad < np.array([Q0["left"], Q0["right"]]) + 0.9)
        fake.write(np.array([Q0["left"], Q0["right"]]))
        assert not fake.stopping
