"""The paper's benchmarks 1-3 (fold with the human, multi-goal folding, follow the human).

The world: the 13×15 cloth of ``configs/cloth.toml`` in the air, its near corners v0, v1 in
the grippers (TCP home x = 0.40 m, ±0.15 m, 0.20 m up, base frame) and its far corners v2, v3
in the scripted human's hands (:class:`rtdom.world.human.ScriptedHuman`, rest x = 0.75 m),
who is *enabled and moving* in all three tasks: a seeded random walk of both hands within
``target_radius_m`` of the rest pose, never farther than rest along +x (away from the robot,
so the human never pulls the cloth tighter than flat), each hand slower than
``max_speed_m_s`` = 0.08 m/s and the hands 0.10-0.30 m apart (the paper's constraints are
separation ≤ 0.3 m and speed < 0.1 m/s; the 0.10 m lower bound keeps the robot, which mirrors
the hands' separation in these goals, above the envelope's 0.08 m). The human's path depends
on the world seed only (it is kinematic), so a goal made on a fresh world and an episode of the
same seed see the same human at the same time.

Envelope (the recordings' random motion and the loop's clamp): the default boxes
(x 0.28-0.56, z 0.08-0.36 m) with x raised to 0.40 m, home: the robot never carries its edge
back past home, so with the hands never beyond rest the cloth is never pulled tighter than
the home pose does (a box from 0.28 m would stretch the 0.35 m cloth to 0.47 m).

Goals are *relative to the human's hands*: each is an offset ``rel`` (2, 3) [m], base frame,
of each TCP from the hand holding the same side's far corner (left TCP from v2's hand, right
from v3's): TCP_i = hand_i + rel_i. The simulation knows both exactly, so the success test is
on that relative configuration: ``‖(TCP − hand) − rel‖`` (6-D, both arms) at most the
tolerance (:func:`relative_error`, :func:`relative_success`; the closed loop's 10 mm on
:data:`~rtdom.tasks.eval_dictionary_loop.HOLD_TICKS` consecutive ticks). A cloth held at four
points, inextensible and without bending stiffness, takes the shape gravity gives it for those
four points, so the holders' relative configuration is the shape (up to its swing).

- ``human_fold`` (benchmark 1, towel "unfold in the air" → "fold with human"): the robot
  brings its edge toward the human's: rel = (−gap, 0, +lift) per arm, gap uniform in
  [0.20, 0.25] m and lift in [0, 0.06] m per seed (:func:`stage_offsets`); the 0.35 m cloth then
  hangs folded in a loop between the edges. There is no towel in the air distinct from this
  cloth (the rolled "towel" is a line of points), and a fold edge onto edge would need the
  TCPs at the hands (x ≥ 0.67 m), beyond the envelope box (0.56 m) and the arms' reach with
  the tool down (``tools/human_task_probe.py``: the IK converges to x = 0.60 m at z 0.20-0.26 m
  and misses x = 0.67 m by 23-30 mm): the fold is partial.
  Human: target radius 0.08 m, dwell 1 s (the configs' default walk).
- ``human_multi_fold`` (benchmark 2, shirt "shape set by human" → several goal shapes):
  there is no shirt in the world, so the cloth is used with a sequence of three goal shapes
  reached one after another (:data:`MULTI_STAGES`: held with 5 cm of slack; folded 0.24 m
  from the hands and lifted 4 cm; a diagonal fold, left 0.20 m and right 0.28 m from the
  hands), each gap jittered by ±1 cm per seed. The episode advances to the next goal only when
  the current one's test has held for ``hold`` ticks (:class:`StageTracker`); success is the
  last goal met. Human: radius 0.04 m, dwell 2 s (a person holding the garment roughly still).
- ``human_follow`` (benchmark 3, unstretchable cloth "position set by human" → fixed shape):
  the robot keeps the sheet's shape while the human moves it: rel = (−0.30, 0, 0) per arm
  (:data:`FOLLOW_GAP_M`: edges parallel, at the hands' height, 5 cm of slack in the 0.35 m
  cloth) at every instant. The cloth's flex edges are inextensible (equality constraints),
  the world's unstretchable cloth. Human: radius 0.05 m (so the followed TCPs stay inside
  the box, x ≥ 0.40 m) and dwell 0.5 s (more motion to follow).

A goal state for the dictionary's closed loop (``rtdom eval dictionary --task human_fold
--episodes N``) is made as the table tasks' are, on a fresh world reset with the episode's
seed: the grippers track the hand-relative target (:func:`track`: each tick the target
``hand + rel`` clipped to the envelope box, approached at most :data:`TRACK_STEP_M` per arm per
tick, IK with the orientation held) for :data:`GOAL_TICKS` ticks per goal, then one render
gives ``s*`` (every feature), the measured TCPs ``r*`` and the hands. The loop servos on ``s*``
(a fixed image, while the human keeps moving: the dictionary controller has no model of the
human, so it cannot anticipate the human's pace as the paper's does; the test measures how
near it stays). Per-frame table: as for every task (:mod:`rtdom.tasks.eval_dictionary`),
random end-effector motion in the task's envelope with the task's human moving, goals frames
of the same recording.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "FOLD_GAP_M",
    "FOLD_LIFT_M",
    "FOLLOW_GAP_M",
    "GOAL_TICKS",
    "HUMAN_TASKS",
    "MULTI_STAGES",
    "TRACK_STEP_M",
    "HumanTask",
    "StageTracker",
    "get_human_task",
    "hands_base",
    "relative_error",
    "relative_success",
    "stage_offsets",
    "track",
]

ARMS = ("left", "right")
#: Fold goal: the robot's edge this far from the human's along x [m] (uniform per seed).
FOLD_GAP_M: tuple[float, float] = (0.20, 0.25)
#: Fold goal: the robot's edge this much above the human's [m] (uniform per seed).
FOLD_LIFT_M: tuple[float, float] = (0.0, 0.06)
#: Follow goal: the robot's edge this far from the human's along x, same height [m].
FOLLOW_GAP_M = 0.30
#: Multi-goal folding: per goal (left gap, left lift, right gap, right lift) [m].
MULTI_STAGES: tuple[tuple[float, float, float, float], ...] = (
    (0.30, 0.0, 0.30, 0.0),
    (0.24, 0.04, 0.24, 0.04),
    (0.20, 0.04, 0.28, 0.04),
)
#: Multi-goal folding: each gap jittered uniformly by ± this per seed [m].
MULTI_JITTER_M = 0.01
#: The scripted tracker's largest TCP step per arm per tick [m] (0.12 m/s at 30 Hz: faster
#: than the human's 0.08 m/s, under the envelope's 5 mm).
TRACK_STEP_M = 0.004
#: Ticks of tracking per goal when a goal state is made (4 s at 30 Hz).
GOAL_TICKS = 120


@dataclass(frozen=True)
class HumanTask:
    """One human task: ``obj`` is its study object (:data:`rtdom.tasks.study.OBJECTS`)."""

    name: str
    paper: str
    obj: str
    goal: str
    success: str


HUMAN_TASKS: dict[str, HumanTask] = {
    t.name: t
    for t in (
        HumanTask(
            name="human_fold",
            paper="benchmark 1: towel unfolded in the air, folded with the human",
            obj="cloth_human_fold",
            goal="each TCP at the human's hand + (-gap, 0, +lift), gap 0.20-0.25 m, lift 0-6 cm",
            success="|(TCP - hand) - rel| <= tolerance (6-D), held",
        ),
        HumanTask(
            name="human_multi_fold",
            paper="benchmark 2: shirt, shape set by the human, several goal shapes (no shirt: the cloth)",
            obj="cloth_human_multi",
            goal="three hand-relative shapes in turn: slack hold, fold, diagonal fold",
            success="each goal's relative test held, in order; the last one met",
        ),
        HumanTask(
            name="human_follow",
            paper="benchmark 3: unstretchable cloth, position set by the human, fixed shape",
            obj="cloth_human_follow",
            goal=f"each TCP at the human's hand + (-{FOLLOW_GAP_M:g}, 0, 0): the shape kept",
            success="|(TCP - hand) - rel| <= tolerance (6-D), held",
        ),
    )
}


def get_human_task(name: str) -> HumanTask:
    """The human task ``name``; ValueError listing the valid names otherwise."""
    try:
        return HUMAN_TASKS[name]
    except KeyError:
        raise ValueError(
            f"unknown human task {name!r}; valid: {', '.join(sorted(HUMAN_TASKS))}"
        ) from None


def _rel(gap_l: float, lift_l: float, gap_r: float, lift_r: float) -> np.ndarray:
    return np.array([[-gap_l, 0.0, lift_l], [-gap_r, 0.0, lift_r]])


def stage_offsets(task: str, seed: int) -> list[np.ndarray]:
    """The goals of ``task`` and ``seed``: one (2, 3) offset ``rel`` [m] (TCP − hand, base
    frame, rows left, right) per goal, in the order they are to be reached (module docstring)."""
    get_human_task(task)
    if task == "human_fold":
        rng = np.random.default_rng([71, int(seed)])
        gap, lift = float(rng.uniform(*FOLD_GAP_M)), float(rng.uniform(*FOLD_LIFT_M))
        return [_rel(gap, lift, gap, lift)]
    if task == "human_multi_fold":
        rng = np.random.default_rng([72, int(seed)])
        out = []
        for gl, ll, gr, lr in MULTI_STAGES:
            j = rng.uniform(-MULTI_JITTER_M, MULTI_JITTER_M, 2)
            out.append(_rel(gl + float(j[0]), ll, gr + float(j[1]), lr))
        return out
    return [_rel(FOLLOW_GAP_M, 0.0, FOLLOW_GAP_M, 0.0)]


def hands_base(world: Any) -> np.ndarray:
    """The human's hands (rows v2, v3) in the robot base frame [m], (2, 3)."""
    h = world.human_positions()
    if h is None:
        raise ValueError("the world has no human (the human tasks need the in-air cloth)")
    return np.asarray(world.to_base(h))


def relative_error(tcp_m: np.ndarray, hands_m: np.ndarray, rel_m: np.ndarray) -> float:
    """``‖(TCP − hand) − rel‖`` [m] over both arms (6-D): ``tcp_m`` (6,) or (2, 3) and
    ``hands_m`` (2, 3) in the same frame, ``rel_m`` (2, 3)."""
    d = np.asarray(tcp_m).reshape(2, 3) - np.asarray(hands_m) - np.asarray(rel_m)
    return float(np.linalg.norm(d))


def relative_success(
    tcp_m: np.ndarray, hands_m: np.ndarray, rel_m: np.ndarray, tolerance_m: float
) -> bool:
    """The human tasks' test on one instant: :func:`relative_error` ≤ ``tolerance_m``."""
    return relative_error(tcp_m, hands_m, rel_m) <= tolerance_m


class StageTracker:
    """Which goal of a sequence is current: the next one only after the current one's test
    held ``hold`` consecutive ticks (errors ≤ ``tolerance_m``); never skips a goal.

    :meth:`update` is called once per tick with the current goal's error; ``met`` counts
    the goals met, ``met_at`` the tick (index of :meth:`update` calls) at which each hold
    began, ``done`` is True once every goal was met."""

    def __init__(self, n_goals: int, tolerance_m: float, hold: int) -> None:
        if n_goals < 1 or hold < 1 or not tolerance_m > 0.0:
            raise ValueError(
                f"need n_goals >= 1, hold >= 1, tolerance_m > 0 (got {n_goals}, {hold}, {tolerance_m})"
            )
        self.n_goals, self.tolerance_m, self.hold = n_goals, float(tolerance_m), hold
        self.met = 0
        self.met_at: list[int] = []
        self._run = 0
        self._tick = 0

    @property
    def done(self) -> bool:
        return self.met >= self.n_goals

    @property
    def current(self) -> int:
        """The index of the current goal (``n_goals`` once done)."""
        return self.met

    def update(self, error_m: float) -> bool:
        """Take this tick's error of the current goal; True when that goal was just met."""
        tick = self._tick
        self._tick += 1
        if self.done:
            return False
        self._run = self._run + 1 if error_m <= self.tolerance_m else 0
        if self._run < self.hold:
            return False
        self.met_at.append(tick - self.hold + 1)
        self.met += 1
        self._run = 0
        return True


def track(
    world: Any,
    kin: Any,
    rel_m: np.ndarray,
    ticks: int,
    *,
    box: tuple[np.ndarray, np.ndarray] | None = None,
    step_m: float = TRACK_STEP_M,
) -> list[float]:
    """Move ``world``'s grippers toward ``hand + rel_m`` (base frame) for ``ticks`` control
    periods, the target followed as the human moves (module docstring): per tick the target
    is clipped to ``box`` ((2, 3) lo, hi [m]) if given, the commanded TCPs step at most
    ``step_m`` per arm toward it, IK with ``kin`` holds the orientation. Returns the relative
    error [m] after each tick. RuntimeError if the physics diverges."""
    q = {a: world.joint_state(a)[0] for a in ARMS}
    R = {a: kin.fk(a, q[a])[:3, :3] for a in ARMS}
    p = np.stack([kin.fk(a, q[a])[:3, 3] for a in ARMS])
    errors = []
    for _ in range(ticks):
        target = hands_base(world) + rel_m
        if box is not None:
            target = np.clip(target, box[0], box[1])
        d = target - p
        n = np.linalg.norm(d, axis=1, keepdims=True)
        p = p + d * np.minimum(1.0, step_m / np.maximum(n, 1e-12))
        for i, a in enumerate(ARMS):
            res = kin.ik(a, p[i], world.joint_state(a)[0], R_target=R[a])
            world.set_joint_targets(a, res.q_rad)
        world.step()
        errors.append(relative_error(world.tcp_positions_base(), hands_base(world), rel_m))
    if not world.is_finite():
        raise RuntimeError("the scripted tracking motion diverged")
    return errors


def envelope_box(cfg: Any) -> tuple[np.ndarray, np.ndarray]:
    """The envelope's per-arm boxes of config ``cfg`` as (lo, hi) (2, 3) [m], base frame."""
    env = cfg.envelope
    lo = np.array([env.left_box_min_m, env.right_box_min_m], dtype=np.float64)
    hi = np.array([env.left_box_max_m, env.right_box_max_m], dtype=np.float64)
    return lo, hi
