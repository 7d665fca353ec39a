"""The MuJoCo world as the EGM emulator's plant (hardware-in-the-loop: ``rtdom sim --egm``).

:class:`MuJoCoPlant` implements :class:`rtdom.hal.egm_emulator.Plant` over a
:class:`rtdom.hal.world.World`: ``apply`` sets an arm's position actuators, ``read_q`` reads
its measured joints, ``advance(dt_s)`` moves the physics forward by ``dt_s``. The emulator
advances by its EGM cycle (4 ms), which is not a multiple of the physics step (1/480 s), so
the plant keeps the elapsed time in integer nanoseconds and runs the whole physics steps that
are due: 1 or 2 per 4 ms cycle at 480 Hz, exactly 480 per simulated second, with no drift.

Threads: the world's MjData is not safe to step from two threads, nor to step and render
concurrently, so every call must come from one thread (the emulator's loop). ``after_advance``
runs on that thread after each advance: there the world process snapshots the physics state
for its render thread when a camera frame is due (``[sim].render_thread``, the default: the
render itself, ≈ 4 ms, happens off this thread), or renders the frame right there without it
(the GL context then belongs to this thread too, and the frame delays the next EGM message).
The first :meth:`advance` binds the plant to its thread; a call from another thread raises
RuntimeError.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence

import numpy as np

from rtdom.hal.world import World
from rtdom.motion.description import ARMS, N_ARM_JOINTS

__all__ = ["MuJoCoPlant"]


class MuJoCoPlant:
    """Both YuMi arms of ``world`` driven by joint position references [rad], ABB order.

    ``after_advance``: called (no arguments) on the plant's thread after every advance that ran
    at least one physics step. :meth:`read_q` returns a per-arm buffer that the next
    ``read_q`` of that arm overwrites (the emulator copies what it keeps).
    """

    def __init__(
        self,
        world: World,
        *,
        after_advance: Callable[[], None] | None = None,
        arms: Sequence[str] = ARMS,
    ) -> None:
        unknown = [a for a in arms if a not in ARMS]
        if not arms or unknown:
            raise ValueError(f"arms: must be names among {', '.join(ARMS)} (got {list(arms)})")
        self.world = world
        self.arms = tuple(arms)
        self._after_advance = after_advance
        self._rate_hz = float(world.cfg.physics_rate_hz)
        self._q = {arm: np.zeros(N_ARM_JOINTS) for arm in ARMS}
        self._qd = {arm: np.zeros(N_ARM_JOINTS) for arm in ARMS}
        self._elapsed_ns = 0
        #: Physics steps run by :meth:`advance` so far.
        self.steps = 0
        self._thread: int | None = None

    @property
    def time_s(self) -> float:
        """Time advanced so far [s] (the sum of every ``dt_s``)."""
        return self._elapsed_ns * 1e-9

    def read_q(self, arm: str) -> np.ndarray:
        """Measured joint positions of ``arm`` [rad] (7, ABB order); a reused buffer."""
        q = self._q[arm]
        self.world.joint_state_into(arm, q, self._qd[arm])
        return q

    def read_qd(self, arm: str) -> np.ndarray:
        """Measured joint velocities of ``arm`` [rad/s] (7, ABB order); a reused buffer."""
        qd = self._qd[arm]
        self.world.joint_state_into(arm, self._q[arm], qd)
        return qd

    def apply(self, arm: str, q_ref_rad: np.ndarray) -> None:
        """Set ``arm``'s position actuator targets [rad] (clipped to the joint limits by the
        world; ValueError for a wrong shape or a non-finite value)."""
        self.world.set_joint_targets(arm, q_ref_rad)

    def advance(self, dt_s: float) -> None:
        """Advance the physics by ``dt_s`` [s]: run the whole physics steps now due, then the
        ``after_advance`` hook. Emulator thread, once per EGM cycle."""
        ident = threading.get_ident()
        if self._thread is None:
            self._thread = ident
        elif ident != self._thread:
            raise RuntimeError(
                "MuJoCoPlant.advance: called from another thread than before; MuJoCo's GL "
                "context and MjData must stay on one thread"
            )
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s: must be a finite number > 0 (got {dt_s!r})")
        self._elapsed_ns += round(dt_s * 1e9)
        due = int(self._elapsed_ns * self._rate_hz // 1e9) - self.steps
        if due <= 0:
            return
        self.world.step_physics(due)
        self.steps += due
        if self._after_advance is not None:
            self._after_advance()
