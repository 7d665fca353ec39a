"""The daemon's servo link on real shared memory: re-attaching to a restarted servo, and
refusing joint state that is not finite or outside the joint limits.

The test plays the servo: it owns a ``joint_state`` writer, stamps its writes with a fake
clock that the link reads too, and "restarts" by creating a new segment under the same name
(as ``rtdom servo`` does with ``replace=True``).
"""

from __future__ import annotations

import contextlib
import os
import uuid
from collections.abc import Iterator

import numpy as np
import pytest

from rtdom.hal.base import Status
from rtdom.hal.scene import HOME_Q_RAD
from rtdom.motion.description import ARMS, YUMI
from rtdom.runtime.clock import FakeTime
from rtdom.runtime.servo_link import (
    SERVO_RETRY_S,
    SERVO_STALE_NS,
    STATE_LIMIT_MARGIN_RAD,
    LinkFault,
    ShmServoLink,
)
from rtdom.transport import channels
from rtdom.transport.shm_channel import ShmChannelWriter

HOME = np.stack([HOME_Q_RAD[a] for a in ARMS])
UPPER = np.stack([YUMI.arm(a).upper_rad for a in ARMS])
#: Longer than the staleness limit and the re-attach interval together [ns].
PAST_STALE_AND_RETRY_NS = SERVO_STALE_NS + round(SERVO_RETRY_S * 1e9) + 1


def state(q: np.ndarray, *, qd: float = 0.0, status: Status = Status.OK) -> np.ndarray:
    out = np.zeros(channels.STATE_LEN)
    out[channels.STATE_Q] = q.reshape(-1)
    out[channels.STATE_QD] = qd
    out[channels.STATE_STATUS] = float(status)
    return out


@pytest.fixture()
def rig() -> Iterator[tuple[str, FakeTime, ShmServoLink]]:
    robot = f"lk{os.getpid()}{uuid.uuid4().hex[:6]}"
    now = FakeTime(start_ns=10**12)
    link = ShmServoLink(robot, now_ns=now.now_ns)
    try:
        yield robot, now, link
    finally:
        link.close()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(f"/dev/shm/{channels.joint_state(robot)}")


def test_the_link_reattaches_to_a_restarted_servo(rig: tuple[str, FakeTime, ShmServoLink]) -> None:
    robot, now, link = rig
    q = np.zeros((2, 7))
    assert not link.read(q) and link.fault is LinkFault.NO_STATE  # servo not started yet
    assert "no joint state" in link.down_reason()
    first = ShmChannelWriter(channels.joint_state(robot), channels.STATE_LEN, replace=True)
    try:
        now.advance(round(SERVO_RETRY_S * 1e9))  # the next attach attempt is due
        first.write(state(HOME), now.now_ns())
        assert link.read(q) and link.fault is LinkFault.NONE
        np.testing.assert_array_equal(q, HOME)
        # kill -9: no more writes, the segment is left behind (or unlinked by its tracker).
        now.advance(SERVO_STALE_NS + 1)
        assert not link.read(q) and link.fault is LinkFault.STALE
        assert "ms old" in link.down_reason()
        # The new servo replaces the segment under the same name and writes another pose.
        second = ShmChannelWriter(channels.joint_state(robot), channels.STATE_LEN, replace=True)
    finally:
        first.close(unlink=False)
    try:
        moved = HOME + 0.1
        deadline_ns = now.t_ns + 10 * PAST_STALE_AND_RETRY_NS
        while not link.read(q):
            assert now.t_ns < deadline_ns, f"never re-attached: {link.down_reason()}"
            now.advance(4_000_000)
            second.write(state(moved), now.now_ns())
        np.testing.assert_array_equal(q, moved)
        assert link.follower.attaches >= 2  # the first segment, then the new one
        assert link.fault is LinkFault.NONE
    finally:
        second.close()


@pytest.mark.parametrize(
    ("what", "make"),
    [
        ("nan", lambda q: q.__setitem__((0, 2), np.nan)),
        ("inf", lambda q: q.__setitem__((1, 0), np.inf)),
        ("-inf", lambda q: q.__setitem__((1, 6), -np.inf)),
        ("1e9 deg", lambda q: q.__setitem__((0, 0), np.radians(1e9))),
        ("beyond", lambda q: q.__setitem__((1, 3), UPPER[1, 3] + 2 * STATE_LIMIT_MARGIN_RAD)),
    ],
)
def test_invalid_joint_state_is_refused_and_never_handed_out(
    rig: tuple[str, FakeTime, ShmServoLink], what: str, make: object
) -> None:
    robot, now, link = rig
    with ShmChannelWriter(channels.joint_state(robot), channels.STATE_LEN, replace=True) as w:
        w.write(state(HOME), now.now_ns())
        q = np.zeros((2, 7))
        assert link.read(q)
        bad = HOME.copy()
        make(bad)  # type: ignore[operator]
        now.advance(4_000_000)
        w.write(state(bad), now.now_ns())
        q[:] = -7.0
        assert not link.read(q), what
        assert np.all(q == -7.0)  # untouched: nothing non-finite reaches the loop
        assert link.fault is LinkFault.STATE_INVALID and link.invalid_reads == 1
        reason = link.down_reason()
        assert reason.startswith("servo state invalid:") and "joint_" in reason, reason
        # Valid again: accepted again.
        now.advance(4_000_000)
        w.write(state(HOME), now.now_ns())
        assert link.read(q) and link.fault is LinkFault.NONE


def test_non_finite_velocities_are_invalid_and_small_overshoot_is_not(
    rig: tuple[str, FakeTime, ShmServoLink],
) -> None:
    robot, now, link = rig
    q = np.zeros((2, 7))
    with ShmChannelWriter(channels.joint_state(robot), channels.STATE_LEN, replace=True) as w:
        w.write(state(HOME, qd=np.nan), now.now_ns())
        assert not link.read(q) and link.fault is LinkFault.STATE_INVALID
        assert "velocity" in link.down_reason()
        at_limit = HOME.copy()
        at_limit[0, 1] = UPPER[0, 1] + 0.5 * STATE_LIMIT_MARGIN_RAD  # within the margin
        now.advance(4_000_000)
        w.write(state(at_limit), now.now_ns())
        assert link.read(q)
        np.testing.assert_array_equal(q, at_limit)


def test_an_arm_status_other_than_ok_is_down_with_the_status_named(
    rig: tuple[str, FakeTime, ShmServoLink],
) -> None:
    robot, now, link = rig
    q = np.zeros((2, 7))
    with ShmChannelWriter(channels.joint_state(robot), channels.STATE_LEN, replace=True) as w:
        w.write(state(HOME, status=Status.COMM_LOSS), now.now_ns())
        assert not link.read(q) and link.fault is LinkFault.ARM_STATUS
        np.testing.assert_array_equal(q, HOME)  # real measurements, still copied
        assert "left comm_loss" in link.down_reason()
