"""The daemon's side of the servo: joint targets down, joint state up (shared memory).

:class:`ShmServoLink` is the daemon's :class:`~rtdom.runtime.loop_io.ServoLink`: it owns the
``joint_targets`` channel and follows the servo's ``joint_state`` channel
(:mod:`rtdom.transport.channels`), and hands the loop only joint state it can use. Loop
thread (30 Hz) only.
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Callable

import numpy as np

from rtdom.hal.base import Status
from rtdom.motion.description import ARMS, FEEDBACK_LIMIT_MARGIN_RAD, N_ARM_JOINTS, YUMI
from rtdom.transport import channels
from rtdom.transport.channels import ServoCommand
from rtdom.transport.follower import ChannelFollower
from rtdom.transport.shm_channel import ShmChannelWriter

__all__ = [
    "SERVO_RETRY_S",
    "SERVO_STALE_NS",
    "STATE_LIMIT_MARGIN_RAD",
    "LinkFault",
    "ShmServoLink",
]

#: The servo's joint state is stale after this long [ns] (it writes at 250 Hz).
SERVO_STALE_NS = 100_000_000
#: While the servo's joint state is stale (or absent), attach to ``joint_state`` again this
#: often [s]: a restarted servo creates a new segment under the same name.
SERVO_RETRY_S = 0.25
#: Measured joints may lie this far outside the joint limits before the state is invalid
#: [rad] (the robot description's one margin, as at the EGM wire and in the loop).
STATE_LIMIT_MARGIN_RAD = FEEDBACK_LIMIT_MARGIN_RAD


class LinkFault(enum.IntEnum):
    """Why :meth:`ShmServoLink.read` returned False (:attr:`ShmServoLink.fault`)."""

    NONE = 0
    NO_STATE = 1  # no joint_state segment yet, or the servo has not written to it
    STALE = 2  # the newest joint state is older than the staleness limit
    STATE_INVALID = 3  # non-finite joints or velocities, or joints outside the limits
    ARM_STATUS = 4  # the servo reports an arm that is not OK (world or robot not answering)


class ShmServoLink:
    """The daemon's side of the servo: joint targets down, joint state up (shared memory).

    Loop thread (30 Hz) only. The daemon owns ``joint_targets`` (created with ``replace``);
    ``joint_state`` is the servo's and is read through a
    :class:`~rtdom.transport.follower.ChannelFollower`: the servo may start after the daemon
    (the link attaches when the segment appears) and may restart (``kill -9`` and a new
    process creates a new segment under the same name; while the state is stale the link
    attaches again every ``retry_s``), so a restarted servo is picked up without restarting
    the daemon. Re-attaching allocates; the steady state does not.

    :meth:`read` hands the loop only joint state it can use: fresh (newer than
    ``stale_after_s``), finite (joints and velocities) and inside the joint limits of
    :data:`~rtdom.motion.description.YUMI` widened by :data:`STATE_LIMIT_MARGIN_RAD` (the
    measured joint of a position-controlled arm may overshoot its limit a little; a value
    beyond that is a broken servo or wire, not a pose). Invalid state leaves ``q_out``
    untouched and is reported as "servo state invalid" (:attr:`fault`,
    :meth:`down_reason`); the loop then holds with ``SERVO_DOWN`` and latches its fault.
    """

    def __init__(
        self,
        robot: str,
        *,
        stale_after_s: float = SERVO_STALE_NS * 1e-9,
        retry_s: float = SERVO_RETRY_S,
        now_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.robot = robot
        self.writer = ShmChannelWriter(
            channels.joint_targets(robot), channels.TARGETS_LEN, replace=True
        )
        self.follower = ChannelFollower(
            channels.joint_state(robot),
            channels.STATE_LEN,
            stale_after_s=stale_after_s,
            retry_s=retry_s,
            now_ns=now_ns,
        )
        self._now_ns = now_ns
        self._stale_ns = round(stale_after_s * 1e9)
        # Views into the follower's value buffer, which it fills in place (made once here).
        values = self.follower.values
        self._q_in = values[channels.STATE_Q]
        self._q_in_2x7 = self._q_in.reshape(len(ARMS), N_ARM_JOINTS)
        self._qd_in = values[channels.STATE_QD]
        self._status_in = values[channels.STATE_STATUS]
        self._buf = np.zeros(channels.TARGETS_LEN)
        margin = STATE_LIMIT_MARGIN_RAD
        self._lower = np.stack([YUMI.arm(a).lower_rad for a in ARMS]).reshape(-1) - margin
        self._upper = np.stack([YUMI.arm(a).upper_rad for a in ARMS]).reshape(-1) + margin
        self._ok = np.zeros(channels.NQ, dtype=bool)  # scratch for the checks (no allocation)
        self._ok2 = np.zeros(channels.NQ, dtype=bool)
        self.stopping = False
        #: Per-arm servo status of the newest valid state (0 = OK, see rtdom.hal.base.Status).
        self.status = np.zeros(len(ARMS))
        self._qd = np.zeros(channels.NQ)  # velocities of the newest valid state [rad/s]
        self.stamp_ns = 0
        #: Why the last :meth:`read` failed (NONE after a good read).
        self.fault = LinkFault.NO_STATE
        self._age_ns = 0
        self.invalid_reads = 0  # reads refused as invalid state (telemetry, tests)

    @property
    def attached(self) -> bool:
        """Whether the link maps a ``joint_state`` segment (the servo has started once)."""
        return self.follower.attached

    def read(self, q_out: np.ndarray) -> bool:
        """Fill ``q_out`` (2, 7) [rad] with the servo's newest joints; True if they are fresh,
        valid and both arms report OK. Never raises, allocates only when (re-)attaching.

        Joints that are fresh and valid but come with an arm status other than OK are copied
        (they are real measurements) and the read returns False (:attr:`fault` ARM_STATUS).
        """
        now = self._now_ns()
        f = self.follower
        f.poll(now)
        if not f.has_value:
            self.fault = LinkFault.NO_STATE
            return False
        self._age_ns = f.age_ns(now)
        if self._age_ns > self._stale_ns:
            self.fault = LinkFault.STALE
            return False
        q = self._q_in
        ok, ok2 = self._ok, self._ok2
        # NaN fails both comparisons and ±inf fails one: the limit test checks finiteness too.
        np.less_equal(self._lower, q, out=ok)
        np.less_equal(q, self._upper, out=ok2)
        np.logical_and(ok, ok2, out=ok)
        np.isfinite(self._qd_in, out=ok2)
        np.logical_and(ok, ok2, out=ok)
        stopping = f.values[channels.STATE_STOPPING]
        if not ok.all() or not math.isfinite(stopping):
            self.fault = LinkFault.STATE_INVALID
            self.invalid_reads += 1
            return False
        q_out[:] = self._q_in_2x7
        self._qd[:] = self._qd_in
        self.stamp_ns = f.stamp_ns
        self.status[:] = self._status_in
        self.stopping = bool(stopping)
        if self.status.any():  # any arm not OK (Status.OK is 0)
            self.fault = LinkFault.ARM_STATUS
            return False
        self.fault = LinkFault.NONE
        return True

    def down_reason(self) -> str:
        """Why the last :meth:`read` failed, one line for the operator ("" after a good read).

        Builds the text (allocates): call it on a change of state, not every tick.
        """
        fault = self.fault
        name = self.follower.name
        if fault is LinkFault.NONE:
            return ""
        if fault is LinkFault.NO_STATE:
            why = self.follower.last_error or f"the servo has not written {name!r} yet"
            return f"servo down: no joint state ({why})"
        if fault is LinkFault.STALE:
            return (
                f"servo down: joint state is {self._age_ns / 1e6:.0f} ms old (limit "
                f"{self._stale_ns / 1e6:.0f} ms; servo stopped, hung or restarting?)"
            )
        if fault is LinkFault.STATE_INVALID:
            return f"servo state invalid: {self._describe_invalid()}"
        arms = []
        for i, arm in enumerate(ARMS):
            code = self.status[i]
            if code != 0:
                try:
                    arms.append(f"{arm} {Status(int(code)).name.lower()}")
                except (ValueError, OverflowError):  # not a Status code (NaN, inf, 7.5)
                    arms.append(f"{arm} status {code!r}")
        return f"servo down: arm status {', '.join(arms)} (world or robot not answering?)"

    def _describe_invalid(self) -> str:
        values = self.follower.values
        q = values[channels.STATE_Q]
        names = [n for a in ARMS for n in YUMI.arm(a).joint_names()]
        for k in range(channels.NQ):
            if not (self._lower[k] <= q[k] <= self._upper[k]):
                return (
                    f"{names[k]} = {q[k]!r} rad, outside the joint limits "
                    f"[{self._lower[k] + STATE_LIMIT_MARGIN_RAD:.3f}, "
                    f"{self._upper[k] - STATE_LIMIT_MARGIN_RAD:.3f}] rad "
                    f"(+{STATE_LIMIT_MARGIN_RAD} rad margin)"
                )
        qd = values[channels.STATE_QD]
        for k in range(channels.NQ):
            if not math.isfinite(qd[k]):
                return f"{names[k]} velocity = {qd[k]!r} rad/s (not finite)"
        return f"stopping flag = {values[channels.STATE_STOPPING]!r} (not finite)"

    def at_rest(self, tol_rad_s: float = 1e-3) -> bool:
        """Whether every joint of the newest valid state moves slower than ``tol_rad_s``."""
        return bool(np.max(np.abs(self._qd)) < tol_rad_s)

    def write(self, q_target: np.ndarray, command: ServoCommand) -> bool:
        self._buf[: channels.NQ] = q_target.reshape(-1)
        self._buf[channels.TARGETS_COMMAND] = float(command)
        # The host's monotonic clock, whatever now_ns is: the servo ages targets with it.
        self.writer.write(self._buf, time.monotonic_ns())
        return True

    def close(self) -> None:
        self.follower.close()
        self.writer.close()
