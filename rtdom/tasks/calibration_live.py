"""``rtdom calibrate camera --live``: the calibration's rig on a running deployment.

:class:`LiveRig` is the :class:`~rtdom.tasks.calibration.Rig` of the real cell: the servo
process (EGM to the YuMi, or the simulated world's servo) moves the arm, the camera process
(or ``rtdom sim``) gives the images. It stands where the daemon stands, so the daemon must
be stopped (``systemctl stop rtdom``; the servo and the camera keep running):

- it takes the daemon's place (:func:`~rtdom.runtime.identity.claim`, role ``daemon``), so it
  refuses with one line beside a running daemon, and a daemon started meanwhile refuses;
- it owns the ``joint_targets`` channel (:class:`~rtdom.runtime.servo_link.ShmServoLink`)
  and writes both arms' targets at the loop rate (30 Hz) for as long as it runs, the arm
  that holds the board toward the pose, the other one where it was: the servo's target
  watchdog, Ruckig limits (``[servo.smoother]``, with its bring-up ``speed_scale``) and
  reference guard apply exactly as under the daemon; between poses the targets are
  the same, so nothing moves;
- it opens the deployment's hub session (the daemon's user) so the other processes find one
  another, and reads the camera's frames on a ``client`` session, which the frames reach by
  a direct link (the hub's access control admits no frames; :mod:`rtdom.transport.auth`).

A pose is reached when the measured joints are within ``reach_tol_rad`` of the target and
every joint is slower than 1 mrad/s; then the rig waits ``[calibration].settle_s`` and takes
the first frame captured after that. On exit it sends ``STOP`` (the servo brakes to rest)
and releases the channel and the claim.

Tested on the simulated cell: ``rtdom sim --board left`` plus ``rtdom servo`` in processes,
the calibration over this rig within 3 mm and 0.3° of the simulated camera
(tests/integration/test_calibration_live.py).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from rtdom.config import Config
from rtdom.motion.description import ARMS
from rtdom.runtime.identity import Claim, ProcessRole, claim, open_role_session
from rtdom.runtime.servo_link import ShmServoLink
from rtdom.tasks.calibration import CalibrationRefused
from rtdom.transport import keys
from rtdom.transport.auth import Role
from rtdom.transport.channels import ServoCommand
from rtdom.transport.messages import RgbdFrameMsg
from rtdom.transport.session import LatestValue

__all__ = ["LiveRig"]

#: How long to wait for the servo's first joint state and the camera's first frame [s]: the
#: other processes connect to the hub this rig opens, retrying every few seconds.
ATTACH_TIMEOUT_S = 30.0
#: Joints slower than this count as at rest [rad/s].
REST_RAD_S = 1e-3


class LiveRig:
    """The arm ``arm`` of the running servo, and the running camera (module docstring).

    Args:
        cfg: the deployment's config (robot name, Zenoh, loop rate).
        arm: the arm that holds the board.
        settle_s: wait this long at rest before an image [s].
        move_timeout_s: a pose not reached in this long is given up [s].
        reach_tol_rad: largest joint error of a reached pose [rad].

    Raises :class:`CalibrationRefused` (one line) when the daemon runs, the servo reports no
    joints or the camera sends no frames within :data:`ATTACH_TIMEOUT_S`.
    """

    def __init__(
        self,
        cfg: Config,
        arm: str,
        *,
        settle_s: float = 0.3,
        move_timeout_s: float = 20.0,
        reach_tol_rad: float = 2e-3,
    ) -> None:
        if arm not in ARMS:
            raise ValueError(f"arm: unknown arm {arm!r}; valid arms: {', '.join(ARMS)}")
        self.arm = arm
        self._i = ARMS.index(arm)
        self.period_s = 1.0 / cfg.loop.rate_hz
        self.settle_s = float(settle_s)
        self.move_timeout_s = float(move_timeout_s)
        self.reach_tol_rad = float(reach_tol_rad)
        self._claim: Claim | None = None
        self._link: ShmServoLink | None = None
        self._sessions: list[object] = []
        try:
            self._claim = claim(cfg, ProcessRole.DAEMON)
        except RuntimeError as exc:  # DeploymentConflict, IdentityError: one line each
            raise CalibrationRefused(f"{exc} (stop the daemon before calibrating)") from None
        try:
            hub = open_role_session(cfg, Role.DAEMON)
            self._sessions.append(hub)
            client = open_role_session(cfg, Role.CLIENT)
            self._sessions.append(client)
            self._frames = LatestValue(client, keys.camera_rgbd(cfg.robot), RgbdFrameMsg)
            self._link = ShmServoLink(cfg.robot)
            self._q = np.zeros((len(ARMS), 7))
            link = self._link
            # No targets before the joints are known: the servo holds until the first one.
            if not self._wait_for(lambda: link.read(self._q), hold=False):
                raise CalibrationRefused(
                    f"the servo of robot {cfg.robot!r} reports no joints "
                    f"({self._link.down_reason()}); start it (rtdom servo, rtdom-servo.service)"
                )
            self._target = self._q.copy()  # both arms where they are
            if not self._wait_for(lambda: self._frames.peek() is not None):
                raise CalibrationRefused(
                    f"no camera frames on {keys.camera_rgbd(cfg.robot)} in "
                    f"{ATTACH_TIMEOUT_S:g} s; start the camera (rtdom camera, or rtdom sim)"
                )
        except BaseException:
            self.close()
            raise

    def _wait_for(self, ready: Callable[[], bool], *, hold: bool = True) -> bool:
        """Poll ``ready()`` at the loop rate until it is true or the timeout; with ``hold``,
        write the present targets meanwhile (the servo's targets must stay fresh)."""
        end = time.monotonic() + ATTACH_TIMEOUT_S
        while time.monotonic() < end:
            if ready():
                return True
            if hold and self._link is not None:
                self._link.write(self._target, ServoCommand.TRACK)
            time.sleep(self.period_s)
        return False

    def _tick(self) -> bool:
        """One loop period: write the targets, sleep, read the joints (True if read)."""
        assert self._link is not None
        self._link.write(self._target, ServoCommand.TRACK)
        time.sleep(self.period_s)
        return self._link.read(self._q)

    def joints(self) -> np.ndarray:
        """The board arm's measured joints [rad] (ABB order)."""
        self._tick()
        return self._q[self._i].copy()

    def move_joints(self, q_rad: np.ndarray) -> np.ndarray | None:
        """Move the board arm to ``q_rad`` through the servo, wait until at rest and settled;
        the measured joints [rad], or None if the pose was not reached in time."""
        assert self._link is not None
        self._target[self._i] = np.asarray(q_rad, dtype=float)
        end = time.monotonic() + self.move_timeout_s
        while time.monotonic() < end:
            if (
                self._tick()
                and float(np.max(np.abs(self._q[self._i] - self._target[self._i])))
                <= self.reach_tol_rad
                and self._link.at_rest(REST_RAD_S)
            ):
                break
        else:
            self._target[self._i] = self._q[self._i]  # stay where it stopped
            return None
        settle_end = time.monotonic() + self.settle_s
        while time.monotonic() < settle_end:
            self._tick()
        return self._q[self._i].copy()

    def capture(self) -> tuple[np.ndarray, tuple[float, float, float, float]]:
        """The first camera frame captured after this call: (rgb, (fx, fy, cx, cy))."""
        after_ns = time.monotonic_ns()
        end = time.monotonic() + ATTACH_TIMEOUT_S
        while time.monotonic() < end:
            rec = self._frames.take()
            if rec is not None and rec.msg.stamp_ns > after_ns:
                return rec.msg.rgb, rec.msg.intrinsics
            self._tick()  # keep the servo's targets fresh while waiting
        raise CalibrationRefused(f"no camera frame for {ATTACH_TIMEOUT_S:g} s")

    def close(self) -> None:
        """Brake both arms to rest through the servo, release the channel and the claim."""
        if self._link is not None:
            for _ in range(3):
                self._link.write(self._target, ServoCommand.STOP)
                time.sleep(self.period_s)
            self._link.close()
            self._link = None
        for session in reversed(self._sessions):
            session.close()  # type: ignore[attr-defined]
        self._sessions.clear()
        if self._claim is not None:
            self._claim.release()
            self._claim = None
