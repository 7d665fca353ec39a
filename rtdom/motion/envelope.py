"""The safety envelope: limits every TCP displacement δr before IK, whatever the controller says.

Input: the current TCP positions of both arms and the requested δr (6-vector: left xyz
then right xyz), robot base frame [m]. Output: the δr to command, plus
:class:`EnvelopeFlag` bits saying what was limited. Guarantees, for any input (NaN, inf,
1e30 included), with the current TCPs inside their boxes and inside the separation band:
the output is finite, each TCP target ``p + δr`` is inside its workspace box, each arm's
step is ≤ ``max_step_m``, and the TCP separation stays within
``[min_separation_m, max_separation_m]`` at the target *and along the straight segment*
that leads there (both arms moving together over the tick).

Order of operations, and why:

1. **Non-finite → hold.** NaN/inf in δr (or non-finite or absurd current TCPs) zero the
   whole δr: a partly-NaN action carries no trustworthy direction, and zero is the hold
   fallback everywhere else in the loop.
2. **Workspace box** (per arm, per axis clip of ``p + δr``). Clipping first also bounds
   the step by the box size, so a 1e30 request becomes an ordinary finite number before
   any norm is taken (no overflow).
3. **Maximum step** (per arm, scale the step down to ``max_step_m`` keeping its
   direction). The box is convex and contains both ``p`` and the clipped target, so the
   shortened step stays inside it.
4. **Separation band** last, because it couples the arms: both arms' steps are scaled by
   one factor ``α ∈ [0, 1]``, the largest for which the separation stays in the band for
   every point of the segment (the squared separation is a convex quadratic in ``α``, so
   the bound is a root in closed form). Scaling both steps by ``α`` preserves 2 and 3
   (convexity again), so no later step can undo an earlier one. Moving the pair together
   (equal steps) never changes the separation and is never limited by it.

Starting outside a limit (e.g. the human pulled the object, or a box was tightened) the
envelope never *creates* motion: the current position widens that limit for this tick, so
a zero request stays zero and any request that does not make the violation worse passes.

Runs on the loop thread once per tick; scalar Python arithmetic on six numbers (cheaper
than numpy at this size), output written into one preallocated array.

Two more pieces of envelope geometry the controller loop applies around the envelope:

- :func:`leash`: each commanded TCP stays within a distance of the measured one (the
  command integrates δr every tick while the arm follows a few ticks later).
- :func:`slide_along_band`: when the separation band stopped most of a step, remove from
  the request the relative motion that leaves the band, so the grippers can still move
  along it; the envelope then checks the new request in full like any other.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from rtdom.motion.config import EnvelopeConfig

__all__ = ["EnvelopeFlag", "EnvelopeResult", "SafetyEnvelope", "leash", "slide_along_band"]

#: Current TCP coordinates beyond this are treated as invalid (the YuMi reaches < 1 m) [m].
TCP_SANE_LIMIT_M = 10.0


class EnvelopeFlag(enum.IntFlag):
    """What the envelope limited in one call (bits combine)."""

    NONE = 0
    NONFINITE_DR = 1  #: δr had NaN/inf: held (zero)
    INVALID_TCP = 2  #: current TCP positions non-finite or absurd: held (zero)
    BOX_LEFT = 4  #: left target clipped to its workspace box
    BOX_RIGHT = 8
    STEP_LEFT = 16  #: left step shortened to max_step_m
    STEP_RIGHT = 32
    SEPARATION_MAX = 64  #: both steps scaled so the TCPs stay within max_separation_m
    SEPARATION_MIN = 128  #: both steps scaled so the TCPs stay beyond min_separation_m

    @property
    def held(self) -> bool:
        """Whether the output is a forced hold (zero δr) because the input was unusable."""
        return bool(self & (EnvelopeFlag.NONFINITE_DR | EnvelopeFlag.INVALID_TCP))


@dataclass(slots=True)
class EnvelopeResult:
    """Output of :meth:`SafetyEnvelope.limit` (one instance per envelope, reused per call).

    Attributes:
        dr_m: the δr to command, left xyz then right xyz, base frame [m] (6,).
        flags: what was limited.
        separation_scale: the common factor α applied to both steps by the separation band.
    """

    dr_m: np.ndarray
    flags: EnvelopeFlag = EnvelopeFlag.NONE
    separation_scale: float = 1.0

    @property
    def limited(self) -> bool:
        """Whether the output differs from the request for any reason."""
        return self.flags != EnvelopeFlag.NONE


class SafetyEnvelope:
    """Workspace boxes, per-tick step limit and separation band on δr (loop thread)."""

    def __init__(self, cfg: EnvelopeConfig) -> None:
        cfg.validate()
        self.cfg = cfg
        self._lo = (tuple(cfg.left_box_min_m), tuple(cfg.right_box_min_m))
        self._hi = (tuple(cfg.left_box_max_m), tuple(cfg.right_box_max_m))
        self._max_step = float(cfg.max_step_m)
        # Shrink the scale factors by a few ulps so rounding never lands just past a bound.
        self._shrink = 1.0 - 1e-12
        self._result = EnvelopeResult(dr_m=np.zeros(6))

    def limit(self, tcp_m: np.ndarray, dr_m: np.ndarray) -> EnvelopeResult:
        """Clamp the requested ``dr_m`` given the current ``tcp_m``.

        Args:
            tcp_m: current TCP positions, base frame [m]: shape (2, 3) rows left, right,
                or (6,) left xyz then right xyz.
            dr_m: requested displacement, same layout [m].

        Returns the envelope's single :class:`EnvelopeResult`, updated in place. Never
        raises for bad values; raises ValueError for a wrong shape (a wiring error).
        """
        p = _flat6(tcp_m, "tcp_m")
        d = _flat6(dr_m, "dr_m")
        res = self._result
        out = res.dr_m
        res.separation_scale = 1.0
        if not all(math.isfinite(v) and abs(v) <= TCP_SANE_LIMIT_M for v in p):
            out[:] = 0.0
            res.flags = EnvelopeFlag.INVALID_TCP
            return res
        if not all(math.isfinite(v) for v in d):
            out[:] = 0.0
            res.flags = EnvelopeFlag.NONFINITE_DR
            return res

        flags = EnvelopeFlag.NONE
        steps: list[list[float]] = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
        box_flag = (EnvelopeFlag.BOX_LEFT, EnvelopeFlag.BOX_RIGHT)
        step_flag = (EnvelopeFlag.STEP_LEFT, EnvelopeFlag.STEP_RIGHT)
        for arm in (0, 1):
            lo, hi = self._lo[arm], self._hi[arm]
            step = steps[arm]
            # 2. Workspace box, widened to include p so the envelope never creates motion.
            for j in range(3):
                pj = p[3 * arm + j]
                lo_j = min(lo[j], pj)
                hi_j = max(hi[j], pj)
                want = pj + d[3 * arm + j]
                t = min(max(want, lo_j), hi_j)
                if t != want:
                    flags |= box_flag[arm]
                step[j] = t - pj
            # 3. Maximum step.
            n = math.sqrt(step[0] * step[0] + step[1] * step[1] + step[2] * step[2])
            if n > self._max_step:
                s = self._max_step / n * self._shrink
                step[0] *= s
                step[1] *= s
                step[2] *= s
                flags |= step_flag[arm]

        # 4. Separation band on the common segment.
        alpha, sep_flag = self._separation_scale(p, steps)
        if alpha < 1.0:
            flags |= sep_flag
            res.separation_scale = alpha
        for arm in (0, 1):
            lo, hi = self._lo[arm], self._hi[arm]
            for j in range(3):
                pj = p[3 * arm + j]
                # Final clip against rounding: p + α·step lies in the (widened) box.
                t = min(max(pj + alpha * steps[arm][j], min(lo[j], pj)), max(hi[j], pj))
                out[3 * arm + j] = t - pj
        res.flags = flags
        return res

    def _separation_scale(
        self, p: list[float], steps: list[list[float]]
    ) -> tuple[float, EnvelopeFlag]:
        """Largest α ∈ [0, 1] keeping ‖a + α·b‖ in the band for all of [0, α], where
        a = p_left − p_right and b = step_left − step_right; and which bound limited it."""
        a = [p[j] - p[3 + j] for j in range(3)]
        b = [steps[0][j] - steps[1][j] for j in range(3)]
        aa = a[0] * a[0] + a[1] * a[1] + a[2] * a[2]
        ab = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
        bb = b[0] * b[0] + b[1] * b[1] + b[2] * b[2]
        if bb == 0.0:
            return 1.0, EnvelopeFlag.NONE
        sep0 = math.sqrt(aa)
        hi = max(self.cfg.max_separation_m, sep0)
        lo = min(self.cfg.min_separation_m, sep0)
        hi2, lo2 = hi * hi, lo * lo

        def f(x: float) -> float:
            return aa + 2.0 * x * ab + x * x * bb

        # Upper bound: f convex and f(0) ≤ hi², so {f ≤ hi²} ∩ [0, ∞) = [0, r₊].
        alpha_hi = 1.0
        if f(1.0) > hi2:
            disc = math.sqrt(max(ab * ab - bb * (aa - hi2), 0.0))
            # Larger root, in the form without cancellation for each sign of ab.
            if ab >= 0.0:
                den = ab + disc
                alpha_hi = (hi2 - aa) / den if den > 0.0 else 0.0
            else:
                alpha_hi = (-ab + disc) / bb
            alpha_hi = min(max(alpha_hi * self._shrink, 0.0), 1.0)
        # Lower bound: f dips below lo² only when moving closer (ab < 0); the first
        # crossing r₋ ends the admissible interval.
        alpha_lo = 1.0
        if ab < 0.0 and lo2 > 0.0:
            disc2 = ab * ab - bb * (aa - lo2)
            if disc2 > 0.0:
                r = (aa - lo2) / (-ab + math.sqrt(disc2))
                if r < 1.0:
                    alpha_lo = max(r * self._shrink, 0.0)
        alpha = min(alpha_hi, alpha_lo)
        # Guard against rounding at the end point; fall back to hold if it persists.
        for _ in range(4):
            fa = f(alpha)
            if lo2 <= fa <= hi2 or alpha == 0.0:
                break
            alpha *= 0.999
        else:
            alpha = 0.0
        if alpha >= 1.0:
            return 1.0, EnvelopeFlag.NONE
        which = EnvelopeFlag.SEPARATION_MAX if alpha_hi <= alpha_lo else EnvelopeFlag.SEPARATION_MIN
        return alpha, which


def _flat6(x: np.ndarray, name: str) -> list[float]:
    a = np.asarray(x)
    if a.shape not in ((6,), (2, 3)):
        raise ValueError(f"{name}: expected shape (6,) or (2, 3), got {a.shape}")
    if a.dtype.kind not in "fiu":
        raise ValueError(f"{name}: expected a numeric array, got dtype {a.dtype}")
    return [float(v) for v in a.reshape(6).tolist()]


def leash(r_cmd_m: np.ndarray, r_meas_m: np.ndarray, max_lead_m: float) -> None:
    """Keep each commanded TCP (rows of ``r_cmd_m``, (2, 3), base frame [m], changed in
    place) within ``max_lead_m`` of the measured one (``r_meas_m``, (2, 3) [m]).

    The command integrates δr every tick while the arm follows through Ruckig a few ticks
    later; without a bound the command would run ahead of the object's response (and wind
    up against anything that holds the arm back), and the loop would act on an error the
    arm has not had time to reduce. Loop thread, no allocation beyond numpy temporaries of
    three elements.
    """
    for i in range(2):
        d = r_cmd_m[i] - r_meas_m[i]
        n = float(np.linalg.norm(d))
        if n > max_lead_m:
            r_cmd_m[i] = r_meas_m[i] + d * (max_lead_m / n)


def slide_along_band(r_m: np.ndarray, dr_m: np.ndarray, flags: EnvelopeFlag) -> bool:
    """Remove from ``dr_m`` (6, left xyz then right xyz [m], changed in place) the relative
    motion that leaves the separation band at the TCPs ``r_m`` (2, 3) [m]; ``flags`` are the
    envelope's for the request. True if ``dr_m`` changed (ask the envelope again).

    Only the radial part of the relative motion that pushes past the bound the envelope hit
    is removed; at the upper bound the pair is also pulled in by the second-order growth
    ``|rel⊥|²/(2n)`` (with 10 % margin), so turning the pair does not lengthen it.
    """
    sep = r_m[0] - r_m[1]
    n = float(np.linalg.norm(sep))
    if n < 1e-9:
        return False
    u = sep / n
    dr = dr_m.reshape(2, 3)
    rate = float(u @ (dr[0] - dr[1]))
    if (flags & EnvelopeFlag.SEPARATION_MAX and rate > 0.0) or (
        flags & EnvelopeFlag.SEPARATION_MIN and rate < 0.0
    ):
        dr[0] -= 0.5 * rate * u
        dr[1] += 0.5 * rate * u
        if flags & EnvelopeFlag.SEPARATION_MAX:
            rel = dr[0] - dr[1]
            pull = 1.1 * float(rel @ rel) / (2.0 * n)
            dr[0] -= 0.5 * pull * u
            dr[1] += 0.5 * pull * u
        return True
    return False
