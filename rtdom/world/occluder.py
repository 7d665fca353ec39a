"""The occluder's scripted path: an opaque plate that slides into the camera's view and out.

The paper's task (c) bends the plastic sheet while part of it is hidden from the camera.
In the simulated world a thin plate stands between the camera and the object
(:class:`~rtdom.world.config.OccluderConfig`, ``centre_m`` halfway along the camera's ray by
default) and moves along world y only:

1. out of view at ``side · away_offset_m`` from ``centre_m`` until ``t_enter_s``;
2. slides in at ``speed_m_s`` to ``side · park_offset_m``, where (default geometry) it hides
   the half of the sheet on that side, both marked points of that column included;
3. stays parked for ``dwell_s``;
4. slides out the same way, and stays out.

``side`` (±1: world +y is the robot's left), ``t_enter_s`` and ``dwell_s`` are drawn per seed
from their intervals by a generator of its own (key ``[78, seed]``), so a seed names one
schedule and nothing else in the world draws from it. Pure numpy; the world
(:class:`rtdom.hal.world.World`) places its mocap body at :meth:`OccluderPath.position_m`
after every step. Positions in the world frame [m], time [s] since the world's reset.
"""

from __future__ import annotations

import numpy as np

from rtdom.world.config import OccluderConfig

__all__ = ["OccluderPath"]


class OccluderPath:
    """The plate's path for one seed (see the module docstring)."""

    def __init__(self, cfg: OccluderConfig, seed: int) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed: must be a non-negative integer (got {seed!r})")
        rng = np.random.default_rng([78, int(seed)])
        self.cfg = cfg
        self.side = 1.0 if rng.random() < 0.5 else -1.0
        self.t_enter_s = float(rng.uniform(*cfg.enter_s))
        self.dwell_s = float(rng.uniform(*cfg.dwell_s))
        self.slide_s = (cfg.away_offset_m - cfg.park_offset_m) / cfg.speed_m_s
        #: When the plate is parked: [t_parked_s, t_leave_s) [s].
        self.t_parked_s = self.t_enter_s + self.slide_s
        self.t_leave_s = self.t_parked_s + self.dwell_s
        #: When it is out of view again [s].
        self.t_gone_s = self.t_leave_s + self.slide_s
        self._centre = np.asarray(cfg.centre_m, dtype=float)
        self._pos = self._centre.copy()

    def lateral_m(self, t_s: float) -> float:
        """The plate's offset along world y from ``centre_m`` at time ``t_s`` [m]."""
        c = self.cfg
        if t_s <= self.t_enter_s or t_s >= self.t_gone_s:
            d = c.away_offset_m
        elif t_s < self.t_parked_s:
            d = c.away_offset_m - c.speed_m_s * (t_s - self.t_enter_s)
        elif t_s < self.t_leave_s:
            d = c.park_offset_m
        else:
            d = c.park_offset_m + c.speed_m_s * (t_s - self.t_leave_s)
        return self.side * d

    def position_m(self, t_s: float) -> np.ndarray:
        """The plate's centre at ``t_s`` [s], world frame [m] (an internal buffer: copy it to
        keep it)."""
        self._pos[1] = self._centre[1] + self.lateral_m(t_s)
        return self._pos
