"""The scripted "human" who holds cloth corners v2, v3 (paper, random-forest experiments).

The paper lets a person move v2 and v3 anywhere subject to

    0 m < ‖v2 − v3‖ ≤ 0.3 m                   (do not tear the cloth)
    ‖[v2; v3]_{i+1} − [v2; v3]_i‖_∞ < 0.1 m/s  (move slowly)

:class:`ScriptedHuman` replaces the person with a seeded random walk over targets near the
rest pose: both hands travel together from their current positions to a new pair of targets
along straight lines with a smooth (half-cosine) time profile, rest there for a while, then
pick the next pair. Guarantees, at every instant, not only at the targets:

- ``min_separation_m ≤ ‖v2 − v3‖ ≤ max_separation_m`` (> 0). Along a synchronised straight
  move, v2 − v3 is a linear interpolation between its end values, so its norm is at most the
  larger end value (convexity); its minimum is computed in closed form and a target pair is
  rejected if it would dip below ``min_separation_m``.
- each hand's speed (Euclidean, hence also the ∞-norm the paper uses) stays below a speed
  drawn in [0.5, 0.95] × ``max_speed_m_s``: the half-cosine profile peaks at π/2 times the
  mean speed and the move's duration is chosen for that peak.

Optionally (``away_dir``) targets never lie farther than the rest pose along a direction —
the world passes "away from the robot", so the human never pulls an inextensible cloth
tighter than flat (that would tear a real cloth, the spirit of the first constraint).

Frames and units: positions in the world frame [m], time [s]. Runs in the simulation thread,
once per physics step (``step``); no allocation per step.
"""

from __future__ import annotations

import math

import numpy as np

from rtdom.world.config import HumanConfig

__all__ = ["ScriptedHuman"]

#: Speed drawn per move, as fractions of ``max_speed_m_s`` (strictly below the limit).
_SPEED_FRACTION = (0.5, 0.95)
#: Dwell time drawn per rest, as fractions of ``dwell_s``.
_DWELL_FRACTION = (0.5, 1.5)
#: Target pairs tried before the human stays where it is for another dwell.
_MAX_TRIES = 200
#: Slack on the rest pose's separation check [m] (the rest pair is usually exactly 0.3 m).
_REST_TOLERANCE_M = 1e-9


def _min_norm_on_segment(u: np.ndarray, w: np.ndarray) -> float:
    """min over s ∈ [0, 1] of ‖(1 − s) u + s w‖."""
    d = w - u
    dd = float(d @ d)
    s = 0.0 if dd < 1e-18 else min(max(-float(u @ d) / dd, 0.0), 1.0)
    return float(np.linalg.norm(u + s * d))


class ScriptedHuman:
    """Two hands moving v2 and v3 under the paper's constraints (see the module docstring).

    ``rest_v2``, ``rest_v3``: rest positions of the hands (world frame [m]); the rest pair must
    itself satisfy the separation bounds. ``seed``: the only source of randomness; the same
    seed gives the same trajectory, bit for bit. ``away_dir``: optional unit vector (world
    frame) along which targets never go beyond the rest pose.
    """

    def __init__(
        self,
        cfg: HumanConfig,
        rest_v2: np.ndarray | tuple[float, float, float],
        rest_v3: np.ndarray | tuple[float, float, float],
        seed: int,
        *,
        away_dir: np.ndarray | tuple[float, float, float] | None = None,
    ) -> None:
        self._cfg = cfg
        self._rest = np.zeros((2, 3))
        for i, (name, p) in enumerate((("rest_v2", rest_v2), ("rest_v3", rest_v3))):
            a = np.asarray(p, dtype=float)
            if a.shape != (3,) or not np.all(np.isfinite(a)):
                raise ValueError(f"{name}: must be 3 finite numbers [m] (got {p!r})")
            self._rest[i] = a
        sep = float(np.linalg.norm(self._rest[0] - self._rest[1]))
        if not (
            cfg.min_separation_m - _REST_TOLERANCE_M
            <= sep
            <= cfg.max_separation_m + _REST_TOLERANCE_M
        ):
            raise ValueError(
                f"rest_v2: rest separation {sep:.4f} m is outside "
                f"[{cfg.min_separation_m}, {cfg.max_separation_m}] m"
            )
        self._away: np.ndarray | None = None
        if away_dir is not None:
            a = np.asarray(away_dir, dtype=float)
            n = float(np.linalg.norm(a)) if a.shape == (3,) else 0.0
            if not (n > 0.0 and math.isfinite(n)):
                raise ValueError(f"away_dir: must be a non-zero 3-vector (got {away_dir!r})")
            self._away = a / n
        # Preallocated state: current positions, move start and goal (2, 3) [m].
        self._pos = np.zeros((2, 3))
        self._start = np.zeros((2, 3))
        self._goal = np.zeros((2, 3))
        self._delta = np.zeros((2, 3))
        self.reset(seed)

    # ------------------------------------------------------------------ state
    def reset(self, seed: int) -> None:
        """Back to the rest pose at t = 0, dwelling, with a new random stream from ``seed``."""
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed: must be a non-negative integer (got {seed!r})")
        self._rng = np.random.default_rng(int(seed))
        self._pos[:] = self._rest
        self._start[:] = self._rest
        self._goal[:] = self._rest
        self._delta[:] = 0.0
        self._time_s = 0.0
        self._moving = False
        self._phase_s = 0.0  # time spent in the current move or dwell [s]
        self._phase_len_s = self._draw_dwell()

    @property
    def positions(self) -> np.ndarray:
        """Current hand positions, rows (v2, v3), world frame [m] (a copy)."""
        return self._pos.copy()

    @property
    def rest(self) -> np.ndarray:
        """Rest positions, rows (v2, v3), world frame [m] (a copy)."""
        return self._rest.copy()

    @property
    def time_s(self) -> float:
        """Time since the last reset [s]."""
        return self._time_s

    @property
    def moving(self) -> bool:
        """True while the hands travel between targets (False while they rest)."""
        return self._moving

    # ------------------------------------------------------------------ stepping
    def step(self, dt_s: float) -> np.ndarray:
        """Advance by ``dt_s`` [s] and return the hand positions (rows v2, v3) [m].

        The returned array is the human's internal buffer: read it (or copy it) before the
        next call. With ``cfg.enabled`` false the hands stay at rest.
        """
        if not (dt_s > 0.0):
            raise ValueError(f"dt_s: must be > 0 (got {dt_s})")
        self._time_s += dt_s
        if not self._cfg.enabled:
            return self._pos
        remaining = dt_s
        while remaining > 0.0:
            left = self._phase_len_s - self._phase_s
            if remaining < left:
                self._phase_s += remaining
                remaining = 0.0
            else:
                remaining -= left
                self._phase_s = self._phase_len_s
                self._end_phase()
        if self._moving:
            u = self._phase_s / self._phase_len_s
            s = 0.5 * (1.0 - math.cos(math.pi * u))
            np.multiply(self._delta, s, out=self._pos)
            self._pos += self._start
        return self._pos

    def _end_phase(self) -> None:
        """Finish the current move or dwell and start the next one."""
        if self._moving:
            self._pos[:] = self._goal
            self._moving = False
            self._phase_s = 0.0
            self._phase_len_s = self._draw_dwell()
            return
        self._phase_s = 0.0
        if self._plan_move():
            self._moving = True
        else:
            self._phase_len_s = self._draw_dwell()

    def _draw_dwell(self) -> float:
        lo, hi = _DWELL_FRACTION
        # A zero dwell still needs a positive phase length to make progress in step().
        return max(self._cfg.dwell_s * float(self._rng.uniform(lo, hi)), 1e-3)

    def _sample_offset(self) -> np.ndarray:
        r = self._cfg.target_radius_m
        while True:  # uniform in the ball by rejection (acceptance π/6)
            v = self._rng.uniform(-1.0, 1.0, 3)
            if float(v @ v) <= 1.0:
                break
        v *= r
        if self._away is not None:
            along = float(v @ self._away)
            if along > 0.0:
                v -= 2.0 * along * self._away  # mirror into the robot-side half ball
        return v

    def _plan_move(self) -> bool:
        """Draw a valid target pair and set up the move; False if none was found."""
        cfg = self._cfg
        u = self._pos[0] - self._pos[1]
        for _ in range(_MAX_TRIES):
            g2 = self._rest[0] + self._sample_offset()
            g3 = self._rest[1] + self._sample_offset()
            w = g2 - g3
            sep = float(np.linalg.norm(w))
            if not (cfg.min_separation_m <= sep <= cfg.max_separation_m):
                continue
            if _min_norm_on_segment(u, w) < cfg.min_separation_m:
                continue
            longest = max(
                float(np.linalg.norm(g2 - self._pos[0])), float(np.linalg.norm(g3 - self._pos[1]))
            )
            if longest < 1e-6:
                continue
            lo, hi = _SPEED_FRACTION
            v_peak = cfg.max_speed_m_s * float(self._rng.uniform(lo, hi))
            self._start[:] = self._pos
            self._goal[0] = g2
            self._goal[1] = g3
            np.subtract(self._goal, self._start, out=self._delta)
            # Half-cosine profile: peak speed = (π/2) · length / duration.
            self._phase_len_s = 0.5 * math.pi * longest / v_peak
            return True
        return False
