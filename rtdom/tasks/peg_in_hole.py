"""The paper's peg-in-hole tasks (d, e): put a fabric's two holes over two pegs and lower it.

The paper: "moving cloth pieces so that the pins can be inserted into the corresponding holes
in the fabric", with an unstretchable (d) and a stretchable (e) fabric, and "the 6-dimension
feature vector s = ρ is the position of feedback points". Here the feedback points are the two
hole centres (each the midpoint of the markers on two diagonal corners of its hole, the
``midpoints`` feature), in the robot base frame [m]: s = [c_left, c_right], 6-D.

The world
---------
The fabric (:mod:`rtdom.world.objects`, 0.30 × 0.20 m, 13×9 vertices, 25 mm square holes at
cells (3, 5) and (8, 5), their centres 0.125 m apart) is clamped at its two near corners by
the grippers. Two pegs (cylinders, radius 6 mm, 0.10 m tall) stand on the table; per seed the
pair is moved from its nominal place (under the home holes) by a forward shift, a lateral
shift and a yaw about its midpoint drawn from :data:`PEG_OFFSET_RANGE` — every seed is a
different placement of the same fixture, as a worker meets it. The grippers' home is 0.20 m
above the table, the hole centres about 0.18 m, so the holes must come 8–9 cm down.

The goal: a sequence of two targets (the loop's sequence goal, taken in order): the hole
centres :data:`APPROACH_HEIGHT_M` above the peg tops, over the peg axes, then lowered to
:data:`INSERTION_DEPTH_M` below the tops. The approach target is there because the fabric
collides with the pegs: a hole that meets a peg's height before it is over the peg lands on
the peg's top and stays there.

Success (:func:`inserted`, on the episode's last feature vector): for both holes, the
horizontal distance of the hole centre from its peg's axis within :data:`CLEARANCE_M`
(hole half-width 12.5 mm − peg radius 6 mm − the flex's 2 mm collision radius), and its
height between :data:`MIN_HEIGHT_ABOVE_BASE_M` above the peg's base and
:data:`MIN_DEPTH_BELOW_TOP_M` below its top (the peg is through the hole, the fabric not
pressed onto the table).

The materials (what MuJoCo can make, measured)
----------------------------------------------
MuJoCo 4.0.1, 480 Hz, ``integrator="discrete"``, 13×9 fabric, clamped corners, settled 3 s at
home; then both grippers commanded 10 mm outward each (+20 mm separation) over 1 s and held
1 s (``tools/fabric_materials.py --materials …``; every run finite):

===========================================  =========  =========  ===========  ==========
setting                                      hole sag   far-edge   separation   hole
                                             [mm]       sag [mm]   reached [mm] distance
===========================================  =========  =========  ===========  ==========
limp (edge equality, no elasticity; today)   105        153        n/m          125.6→125.1
edge equality + bending E 5e6, t 1 mm         104        149        n/m          125.7→125.5
edge equality + bending E 1e8, t 1 mm          57         84        317.8        124.9→125.7
edge equality + bending E 1e9, t 1 mm          22         34        317.8        125.0→126.6
edge equality + bending E 3e9, t 1 mm          10         16        317.3        125.0→127.7
shell both, E 1e8, t 1 mm                      68        104        302.8        124.8→125.0
shell both, E 1e9, t 0.5 mm                    60         90        302.1        124.8→125.0
shell both, E 3e8, t 1 mm                      37         54        302.3        124.9→125.0
shell both, E 3.5e7, t 2.85 mm (**d**)         23         34        302.8        125.0→125.0
shell both, E 1e6, t 10 mm                     21         32        306.5        125.0→125.0
shell both, E 1e5, t 20 mm                     26         40        312.4        124.9→125.2
shell both, E 3e4, t 30 mm (**e**)             27         41        315.1        125.0→125.4
===========================================  =========  =========  ===========  ==========

("separation reached": of the commanded 320 mm, home 300 mm; n/m: not measured, the first
run read the separation wrongly.) What this says:

- The limp fabric of today (inextensible edges, no bending) hangs nearly vertical from the
  grasp line: its holes are 105 mm below the grippers, not over anything; a peg-in-hole
  fabric needs bending stiffness.
- Edge equality constraints are not unstretchable against the arms: the position-servoed
  arms stretched the near edge by 17–18 of the commanded 20 mm (edge strain up to 7–9 %),
  more than any elastic shell allowed. So neither fabric uses them.
- MuJoCo's shell takes one Young's modulus for stretch (E·t) and bending (E·t³/12); the
  thickness is a stiffness parameter, not the collision radius (2 mm here). Holding the
  bending at ≈ 0.068 N·m (hole sag 23–27 mm, a canvas-like fabric that stays out level),
  the unstretchable fabric (d) has E·t = 1e5 N/m (the arms reach 2.8 of 20 mm; largest
  edge strain 0.5 %), the stretchable one (e) E·t = 900 N/m (15.1 of 20 mm; 6.1 %).
  These are the closest stable settings found to the paper's two fabrics; the paper gives
  no numbers for its materials.

How nonlinear the tasks are, and the draping fabric (``peg_in_hole_drape``)
---------------------------------------------------------------------------
On (d, e) the fixed linear servo (``G = −I``: each hole follows its own gripper) reached every
held-out goal fastest. ``tools/peg_nonlinearity.py`` measures, per fabric variant over the
goal motions of tuning seeds 500–502 (pegs moved away: the fabric's own response), the start
Jacobian's error predicting the rigid goal motion's response (``lin_err``), the change of
∂s/∂r from start to goal (``dJ``, relative), the holes' miss after that rigid motion, and the
smallest real part of an eigenvalue of ∂s/∂r (the identity-gain servo converges while > 0):

==============================  =======  ===========  ===========  ===========  ============
variant                         sag mm   lin_err      dJ           miss mm      eig min
                                         p50/max      p50/max      p50/max      J0/Jg
==============================  =======  ===========  ===========  ===========  ============
(d) unstretchable               22.8     0.326/0.333  0.538/0.553  3.6/11.9     0.050/0.044
(e) stretchable                 26.9     0.130/0.150  0.221/0.231  4.8/5.0      0.031/0.032
(d), holes in the far row (7)   30.0     0.313/0.357  0.826/0.843  4.0/15.4     0.037/0.042
(d), peg yaw ±30°               22.8     0.267/0.273  0.855/0.877  4.9/23.5     0.050/0.027
drape: E 1e8 Pa, t 1 mm         69.9     0.264/0.343  1.212/1.240  18.4/25.0    0.008/0.059
drape, holes in the far row     97.8     0.527/0.882  1.538/1.575  24.7/50.2    0.026/−0.087
drape, far holes, yaw ±30°      97.8     0.994/1.131  0.921/1.009  121.6/138.9  0.026/−0.560
==============================  =======  ===========  ===========  ===========  ============

The drape keeps (d)'s stretch (E·t 1e5 N/m) with 8× less bending: its holes hang 70 mm below
the grasps and ∂s/∂r changes by more than its own size between start and goal. On tuning
seeds (``rtdom eval control --task peg_in_hole_drape --controller fogpr,jacobian,linear``,
FO-GPR as shipped) FO-GPR reached 8/8 goals of seeds 500–507 (t50 9.78 s) and 12/12 of
300–311 (5.50 s), the adaptive Jacobian 6/8 (6.95 s) and 11/12 (5.83 s), the linear servo
8/8 (3.05 s) and 12/12 (3.33 s). So it is built as its own task, beside (d) rather than instead of it (the README's held-out
table of (d) stays reproducible). On held-out seeds 1000–1019 (the README) FO-GPR and the
Jacobian both reached 18/20, FO-GPR faster on 11 of the 16 seeds both reached, the linear
servo 20/20 and fastest: the paper's "strictly better" is not reproduced here either. Tried
on tuning seeds 500–507 and not built: the drape with the holes in the far row (FO-GPR 5/8,
Jacobian 5/8, linear 7/8) and with peg yaw ±30° as well (FO-GPR 2/8, Jacobian 0 of the 5 runs
that finished); (d) with yaw ±30° (8/8 each; the Jacobian fastest).
"""

from __future__ import annotations

import numpy as np

from rtdom.config import Config

__all__ = [
    "APPROACH_HEIGHT_M",
    "CLEARANCE_M",
    "INSERTION_DEPTH_M",
    "MIN_DEPTH_BELOW_TOP_M",
    "MIN_HEIGHT_ABOVE_BASE_M",
    "PEG_OFFSET_RANGE",
    "goal_targets",
    "hole_errors",
    "inserted",
    "peg_offset",
    "pegs_base",
]

#: Per-seed placement of the peg pair: forward [m], lateral [m], yaw [deg] intervals. Inside
#: the envelope's boxes with the fabric's holes over the pegs (grippers ≥ 0.4 m forward).
PEG_OFFSET_RANGE: tuple[tuple[float, float], ...] = ((0.0, 0.04), (-0.03, 0.03), (-15.0, 15.0))
#: Largest horizontal distance of a hole centre from its peg's axis for the peg to pass [m].
CLEARANCE_M = 0.0045
#: The approach target: hole centres this far above the peg tops [m].
APPROACH_HEIGHT_M = 0.03
#: The lowered target: hole centres this far below the peg tops [m].
INSERTION_DEPTH_M = 0.01
#: Success: a hole centre at least this far below its peg's top [m] (the peg through it) …
MIN_DEPTH_BELOW_TOP_M = 0.004
#: … and at least this far above the peg's base, the table [m].
MIN_HEIGHT_ABOVE_BASE_M = 0.02


def peg_offset(seed: int) -> tuple[float, float, float]:
    """The peg pair's placement of seed ``seed`` (``WorldConfig.peg_offset``: dx, dy [m],
    yaw [deg]), drawn uniformly from :data:`PEG_OFFSET_RANGE`."""
    rng = np.random.default_rng([78, int(seed)])
    return tuple(round(float(rng.uniform(a, b)), 6) for a, b in PEG_OFFSET_RANGE)  # type: ignore[return-value]


def pegs_base(cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """The pegs of ``cfg``'s world in the robot base frame [m]: bases (2, 3) and tops (2, 3),
    rows in hole order (left, right)."""
    from rtdom.hal.scene import TABLE_TOP_Z_M, scene_layout
    from rtdom.world.objects import peg_positions_world

    layout = scene_layout(cfg.world)
    obj = layout.object
    xy = peg_positions_world(obj, layout.T_world_object, cfg.world.peg_offset)
    base_w = np.column_stack([xy, np.full(len(xy), TABLE_TOP_Z_M)])
    top_w = base_w + np.array([[0.0, 0.0, p.height_m] for p in obj.pegs])
    T = layout.T_world_base

    def to_base(p: np.ndarray) -> np.ndarray:
        return (p - T[:3, 3]) @ T[:3, :3]

    return to_base(base_w), to_base(top_w)


def goal_targets(cfg: Config) -> np.ndarray:
    """The goal's two 6-D targets (2, 6) [m]: hole centres over the peg axes
    :data:`APPROACH_HEIGHT_M` above the tops, then :data:`INSERTION_DEPTH_M` below them."""
    _, tops = pegs_base(cfg)
    over = tops + np.array([0.0, 0.0, APPROACH_HEIGHT_M])
    down = tops - np.array([0.0, 0.0, INSERTION_DEPTH_M])
    return np.stack([over.reshape(-1), down.reshape(-1)])


def hole_errors(s: np.ndarray, cfg: Config) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per hole (left, right), from the 6-D feature ``s`` [m]: horizontal distance from the
    peg axis [m], depth below the peg top [m] (positive: below), height above the base [m]."""
    bases, tops = pegs_base(cfg)
    c = np.asarray(s, dtype=float).reshape(2, 3)
    horizontal = np.linalg.norm(c[:, :2] - tops[:, :2], axis=1)
    return horizontal, tops[:, 2] - c[:, 2], c[:, 2] - bases[:, 2]


def inserted(s: np.ndarray, cfg: Config) -> bool:
    """The success test (module docstring) on the 6-D feature ``s`` [m] in ``cfg``'s world."""
    s = np.asarray(s, dtype=float)
    if s.shape != (6,) or not np.all(np.isfinite(s)):
        return False
    horizontal, depth, height = hole_errors(s, cfg)
    return bool(
        np.all(horizontal <= CLEARANCE_M)
        and np.all(depth >= MIN_DEPTH_BELOW_TOP_M)
        and np.all(height >= MIN_HEIGHT_ABOVE_BASE_M)
    )
