"""The servo's MuJoCo backend: Ruckig setpoints to the world process through shared memory.

In simulation the servo and the world are separate processes (DESIGN.md, "Processes and data
flow"). The world process (:mod:`rtdom.runtime.sim_process`) writes the measured joints to the
``sim_feedback`` channel and applies the newest ``sim_reference`` to its position actuators;
:class:`SimShmBackend` is the servo's side of that pair. Payload layouts are in
:mod:`rtdom.transport.channels`.

Per servo cycle (the servo thread, ``rate_hz``, wall-periodic)::

    backend.read()          # newest sim_feedback → state (COMM_LOSS when stale)
    backend.write(q_target) # newest daemon target → the servo core (when one is new)
    backend.cycle()         # the core: one Ruckig step per arm → reference guard → sim_reference

The feedback is read with :class:`~rtdom.transport.follower.ChannelFollower`, which attaches
lazily and attaches again while the channel is stale, so a restarted world process (a new
segment under the same name) is followed without restarting the servo.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from rtdom.hal.base import ArmBackend, BackendEvent, ClockKind, ClockSource, Lifecycle, Status
from rtdom.motion.description import ARMS, FEEDBACK_LIMIT_MARGIN_RAD, N_ARM_JOINTS, YUMI
from rtdom.motion.smoothing import SmootherConfig
from rtdom.transport.base import ChannelError
from rtdom.transport.channels import (
    SIM_FEEDBACK_LEN,
    SIM_FEEDBACK_Q,
    SIM_FEEDBACK_QD,
    SIM_REFERENCE_LEN,
    sim_feedback,
    sim_reference,
)
from rtdom.transport.follower import ChannelFollower, NowNs
from rtdom.transport.shm_channel import ShmChannelWriter

__all__ = ["SimShmBackend"]

log = logging.getLogger(__name__)


class SimShmBackend(ArmBackend):
    """Both YuMi arms of the MuJoCo world process, through ``sim_reference`` / ``sim_feedback``.

    The servo core (:attr:`core`: Ruckig per arm, stepped once per :meth:`cycle` with ``dt``
    = 1 / ``rate_hz``; every reference passes its guard: joint limits, per-cycle velocity
    bound) so no reference outside the joint limits is ever written; ``target_timeout_s`` is
    the core's watchdog (None: none). Until the first fresh feedback the
    smoothers are not seeded and nothing is written (the world holds its pose); at the first
    fresh feedback, and again after a communication loss (the world may have restarted at its
    home pose), they are re-seeded at the measured joints and hold there until a target.

    Configure creates the ``sim_reference`` writer (replacing a stale segment: the servo owns
    the channel) and the ``sim_feedback`` follower; cleanup unlinks the reference channel.
    Thread: the servo thread only. Feedback stamps (:attr:`state` ``.stamp_ns``) are the world
    process's ``time.monotonic_ns()`` [ns].
    """

    def __init__(
        self,
        robot: str = "yumi",
        *,
        smoother: SmootherConfig | None = None,
        rate_hz: float = 250.0,
        feedback_timeout_s: float = 0.05,
        stop_timeout_s: float = 1.0,
        target_timeout_s: float | None = None,
        event_capacity: int = 256,
        now_ns: NowNs = time.monotonic_ns,
    ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ValueError(f"rate_hz: must be > 0 (got {rate_hz!r})")
        if not (math.isfinite(feedback_timeout_s) and feedback_timeout_s > 0.0):
            raise ValueError(f"feedback_timeout_s: must be > 0 (got {feedback_timeout_s!r})")
        if not (math.isfinite(stop_timeout_s) and stop_timeout_s > 0.0):
            raise ValueError(f"stop_timeout_s: must be > 0 (got {stop_timeout_s!r})")
        super().__init__(
            ARMS,
            clock=ClockSource(ClockKind.WALL_PERIODIC, 1.0 / float(rate_hz)),
            smoother=smoother,
            target_timeout_s=target_timeout_s,
            event_capacity=event_capacity,
            now_ns=now_ns,
        )
        self.robot = robot
        self.reference_name = sim_reference(robot)
        self.feedback_name = sim_feedback(robot)
        self.rate_hz = float(rate_hz)
        self.dt_s = 1.0 / self.rate_hz
        self.stop_timeout_s = float(stop_timeout_s)
        self._feedback_timeout_ns = round(feedback_timeout_s * 1e9)
        n = len(self.arms)
        self._writer: ShmChannelWriter | None = None
        self._follower: ChannelFollower | None = None
        self._q_ref = np.zeros((n, N_ARM_JOINTS))  # the reference written last, per arm
        self._reference = np.zeros(SIM_REFERENCE_LEN)
        self._seeded = False
        self._comm_lost = True  # no feedback yet
        self._fault = False
        self._feedback_invalid = False  # the newest world feedback failed the checks
        # Each feedback sample is checked against these (both arms, channel layout) [rad].
        self._fb_lower = np.concatenate(
            [YUMI.arm(a).lower_rad - FEEDBACK_LIMIT_MARGIN_RAD for a in self.arms]
        )
        self._fb_upper = np.concatenate(
            [YUMI.arm(a).upper_rad + FEEDBACK_LIMIT_MARGIN_RAD for a in self.arms]
        )
        self._fb_ok = np.zeros(SIM_FEEDBACK_LEN, dtype=bool)  # scratch of the checks
        self._fb_ok_q = np.zeros(self._fb_lower.shape[0], dtype=bool)
        #: Cycles run, references written, and counts of what went wrong.
        self.cycles = 0
        self.references_written = 0
        self.comm_losses = 0
        self.feedback_rejected = 0

    # ------------------------------------------------------------------ accessors
    @property
    def seeded(self) -> bool:
        """Whether the smoothers start from fresh world feedback (references are written)."""
        return self._seeded

    @property
    def reference_rad(self) -> np.ndarray:
        """The reference written last, ``(2, 7)`` [rad] (a read-only view)."""
        view = self._q_ref.view()
        view.flags.writeable = False
        return view

    def _engaged(self, index: int) -> bool:
        # Before seeding nothing is stepped or written: the world holds its pose.
        return self._seeded

    def _takes_target(self, index: int) -> bool:
        return self._seeded

    # ------------------------------------------------------------------ lifecycle
    def _on_configure(self) -> Status:
        try:
            self._writer = ShmChannelWriter(self.reference_name, SIM_REFERENCE_LEN, replace=True)
        except (ChannelError, OSError) as exc:
            log.error("sim backend: cannot create %s: %s", self.reference_name, exc)
            return Status.ERROR
        self._follower = ChannelFollower(
            self.feedback_name,
            SIM_FEEDBACK_LEN,
            stale_after_s=self._feedback_timeout_ns * 1e-9,
            now_ns=self._now_ns,
        )
        self._seeded = False
        self._comm_lost = True
        return Status.OK

    def _on_activate(self) -> Status:
        self._seeded = False  # seed at the next fresh feedback
        return Status.OK

    def _on_deactivate(self) -> Status:
        """Brake both arms to rest through Ruckig, still cycling at ``rate_hz`` on an absolute
        schedule, for at most ``stop_timeout_s``."""
        self.stop()
        period_ns = round(self.dt_s * 1e9)
        start = self._now_ns()
        deadline = start + round(self.stop_timeout_s * 1e9)
        k = 0
        while not self.at_rest:
            now = self._now_ns()
            if now >= deadline:
                log.warning("sim backend: arms not at rest after %.2f s", self.stop_timeout_s)
                return Status.ERROR
            wake = start + k * period_ns
            if wake > now:
                time.sleep((wake - now) * 1e-9)
            k += 1
            self.read()
            self._cycle_active()
        return Status.OK

    def _on_cleanup(self) -> Status:
        if self._follower is not None:
            self._follower.close()
            self._follower = None
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        self._seeded = False
        return Status.OK

    # ------------------------------------------------------------------ loop
    def read(self) -> Status:
        """Copy the newest world feedback into :attr:`state`; ``COMM_LOSS`` when it is older
        than ``feedback_timeout_s`` (or absent). Servo thread, every cycle; no blocking.

        Feedback whose joints are not finite or lie beyond the joint limits by more than
        :data:`~rtdom.motion.description.FEEDBACK_LIMIT_MARGIN_RAD`, or whose velocities are not finite
        (a diverged simulation), never reaches :attr:`state`: the state keeps the last good
        values with ``valid`` False, the status is ``ERROR`` (also in :meth:`arm_status`)
        until a good sample arrives, nothing is written meanwhile (the world holds its last
        reference), and the smoothers are re-seeded at the next good sample. Each rejected
        sample is counted (:attr:`feedback_rejected`); the first of a run pushes
        ``FEEDBACK_REJECTED``. There is no jump check here, unlike EGM: the world is a local
        process, and its restart at the home pose is a legitimate jump.
        """
        follower = self._follower
        if follower is None:
            return Status.ERROR
        now = self._now_ns()
        new = follower.poll(now)
        st = self.state
        if not follower.has_value or follower.age_ns(now) > self._feedback_timeout_ns:
            if not self._comm_lost:
                self._comm_lost = True
                self.comm_losses += 1
                self.events.push(now, 0, BackendEvent.COMM_LOSS)
                log.warning(
                    "sim backend: no fresh feedback on %s for %.0f ms (world process stopped?)",
                    self.feedback_name,
                    self._feedback_timeout_ns * 1e-6,
                )
            st.valid[:] = False
            return Status.ERROR if self._fault else Status.COMM_LOSS
        fb = follower.values
        q_fb = fb[SIM_FEEDBACK_Q]
        ok_q = self._fb_ok_q
        # Into preallocated scratch: the check allocates no array.
        if not (
            np.isfinite(fb, out=self._fb_ok).all()
            and np.greater_equal(q_fb, self._fb_lower, out=ok_q).all()
            and np.less_equal(q_fb, self._fb_upper, out=ok_q).all()
        ):
            if new:
                self.feedback_rejected += 1
                if not self._feedback_invalid:
                    self.events.push(now, 0, BackendEvent.FEEDBACK_REJECTED)
                    log.error(
                        "sim backend: feedback on %s is not finite or beyond the joint limits; "
                        "holding until a good sample",
                        self.feedback_name,
                    )
            self._feedback_invalid = True
            self._seeded = False  # nothing is written; re-seed at the next good sample
            st.valid[:] = False
            return Status.ERROR
        self._feedback_invalid = False
        st.q_rad.reshape(-1)[:] = fb[SIM_FEEDBACK_Q]
        st.qd_rad_s.reshape(-1)[:] = fb[SIM_FEEDBACK_QD]
        st.q_ref_rad[:] = self._q_ref
        st.valid[:] = True
        st.stamp_ns = follower.stamp_ns
        if self._comm_lost:
            if self.comm_losses > 0:
                self.events.push(now, 0, BackendEvent.COMM_RESTORED)
                log.info("sim backend: feedback on %s restored", self.feedback_name)
            self._comm_lost = False
            # Fresh start, or the world may have restarted elsewhere: start from what it measures.
            self._seeded = False
        if not self._seeded and self._lifecycle is Lifecycle.ACTIVE:
            self._seed()
        return Status.ERROR if self._fault else Status.OK

    def _seed(self) -> None:
        """Re-seed the core at the measured joints (clipped into the limits), holding there
        with the measured velocity braked away. Allocates (not every cycle: only on a (re)start)."""
        st = self.state
        for i in range(len(self.arms)):
            self.core.seed(i, st.q_rad[i], st.qd_rad_s[i])
        self._q_ref[:] = self.core.q_ref_rad
        self._seeded = True
        log.info("sim backend: smoothers seeded at the world's joints")

    # write() and stop() are the base's (the core); targets are taken once seeded.

    def arm_status(self, index: int) -> Status:
        """Status of arm ``index`` now (both arms share the feedback channel)."""
        if self._lifecycle is Lifecycle.UNCONFIGURED:
            return Status.ERROR
        if self._fault or self._feedback_invalid:
            return Status.ERROR
        return Status.COMM_LOSS if self._comm_lost else Status.OK

    def cycle(self) -> Status:
        """One servo cycle: step the core once per arm (``dt`` = 1 / ``rate_hz``: Ruckig, the
        guard) and write both arms' references to ``sim_reference``. Servo thread, at
        ``rate_hz``; allocation-free. Before seeding nothing is written (``COMM_LOSS``)."""
        if self._lifecycle is not Lifecycle.ACTIVE:
            return Status.ERROR
        return self._cycle_active()

    def _cycle_active(self) -> Status:
        self.cycles += 1
        self._fault = False
        if not self._seeded or self._writer is None:
            return Status.COMM_LOSS
        now = self._now_ns()
        for i in range(len(self.arms)):
            if self._step_arm(i, now):
                self._fault = True
        self._q_ref[:] = self.core.q_ref_rad
        self._reference.reshape(len(self.arms), N_ARM_JOINTS)[:] = self._q_ref
        self._writer.write(self._reference, now)
        self.references_written += 1
        if self._fault:
            return Status.ERROR
        return Status.COMM_LOSS if self._comm_lost else Status.OK
