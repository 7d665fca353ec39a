"""The paper's benchmarks 4-6 (flattening, placement, folding): the cloth on the table, no human.

The world (:mod:`rtdom.hal.scene`, ``[world] object_start = "table"``): the 13×15 cloth of
``configs/cloth.toml`` lies flat on the table, x ∈ [0.30, 0.65] m, its near corners v0, v1
in the grippers 5 mm above the table top from the start (welded for the whole episode, as
every grasp of the world: no grasp is made or released), the far corners free, flex
self-collision on. ``tools/table_cloth_probe.py`` measured what this world can and cannot do:
the cloth settles (< 0.1 mm/s, 0.1 mm into the table), the arms reach the table with the tool
pointing down only to x ≈ 0.50 m (so a fold lays the near edge at most there: a fifth to a
quarter of the cloth is folded over), and without flex self-collision a layer laid over sinks through the
one below.

Grasps. Switching a grasp at run time (``MjData.eq_active``) works when the TCP is on the
corner (the probe: released, lifted, lowered back to 3 mm and grasped again, a 2.9 mm jump at
0.09 m/s, 0.03 N) but snaps the corner across the whole distance otherwise (49 mm at 1.5 m/s
from 5 cm above). None of the three tasks needs a grasp change when the near corners stay
held (the crumpled start is made with them held), so no task releases or makes a grasp; the
robot is visual only, so nothing pushes the cloth with a free gripper either.

Tasks (:data:`TABLE_TASKS`; the dictionary commands accept them, ``rtdom eval dictionary
--task cloth_fold``; they are not in :data:`rtdom.tasks.catalogue.TASKS`, so ``rtdom eval
control --task all`` does not run them):

- ``cloth_flatten`` (benchmark 4, "random initial state, flattening"): the start is made per
  seed by a scripted motion of the held corners from the flat cloth (:func:`crumple_script`:
  lift the near edge 6 cm, bring the grippers together to a separation in [0.14, 0.22] m,
  carry them over the cloth to x in [0.38, 0.46] m with the line between them turned by up
  to ±20°, lower them to 1 cm, hold 1 s), which folds and bunches it; the goal is the flat
  cloth as the reset lays it, grippers at the table home (:func:`flat_goal`).
- ``cloth_fold`` (benchmark 6, "unfolded shape on desk → folded shape"): the goal is the
  state the cloth takes when the grippers, on a fresh world, lift the near edge 8 cm, carry
  it over the cloth to x* and lower it to 1 cm (x* uniform in [0.44, 0.50] m and a common
  sideways shift in ±2 cm per seed), then hold 2 s (:func:`fold_goal`).
- ``cloth_place`` (benchmark 5, "placement"): the goal region is where the cloth lies when
  the grippers, on a fresh world, lift the near edge 2 cm, drag the cloth by (dx, dy)
  (dx uniform in [−0.06, −0.02] m, toward the robot, and dy in ±0.06 m per seed), lower it
  and hold 1.5 s (:func:`place_goal`); the region is that footprint's axis-aligned
  rectangle grown by :data:`PLACE_MARGIN_M`.

Success tests (on the cloth's vertex positions, which the simulation knows exactly; the
paper gives none):

- flatten: after the best planar rigid fit (rotation about z, translation in x, y) of the
  vertices onto the flat goal's, the RMS distance is at most :data:`FLAT_TOLERANCE_M`
  (:func:`flatten_success`): a flat cloth that lies shifted or turned is flat. The probe's
  section 5 undid a fold by carrying the grippers back home: the cloth ended 46 mm (RMS) from
  where it started, 12.3 mm after the fit, rippled up to 10.6 mm: by this test not yet flat;
- fold: the RMS distance between the cloth's vertices and the goal state's is at most
  :data:`FOLD_TOLERANCE_M` (:func:`fold_success`): 10 mm, under half the grid's 25 mm
  spacing, far below the 70-90 mm RMS between a fold goal and the flat cloth;
- place: every vertex lies inside the region and the vertex centroid is within
  :data:`PLACE_TOLERANCE_M` of the goal state's (:func:`place_success`).

Per-frame table (``rtdom eval dictionary``): the recordings are random end-effector motion in
each task's envelope (:data:`rtdom.tasks.study.OBJECTS` ``cloth_table_fold`` and
``cloth_table_flatten``: x 0.25-0.52 m, z up to 0.12 m, lifting and carrying the near edge
over the cloth; ``cloth_table_place``: x 0.22-0.38 m, z up to 5 cm, dragging it about the
table), so the frames are of the task's world; a flattening recording first runs the seed's
crumpling script through the loop (:func:`start_script`, frames not kept), so its frames start
from the crumpled cloth; goals are frames of the same recording as for the other objects.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "FLAT_TOLERANCE_M",
    "FOLD_TOLERANCE_M",
    "PLACE_MARGIN_M",
    "PLACE_TOLERANCE_M",
    "TABLE_TASKS",
    "ClothGoal",
    "TableTask",
    "crumple_script",
    "drive",
    "flat_goal",
    "flatten_start",
    "flatten_success",
    "fold_goal",
    "fold_success",
    "get_table_task",
    "goal_plan",
    "place_goal",
    "place_region",
    "place_success",
    "planar_fit_rms",
    "scripted_goal",
    "start_script",
    "success",
]

ARMS = ("left", "right")
#: Flattening success: RMS vertex distance after the planar rigid fit [m].
FLAT_TOLERANCE_M = 0.010
#: Fold success: RMS vertex distance to the goal state [m].
FOLD_TOLERANCE_M = 0.010
#: Placement: the goal footprint's rectangle grown by this [m] is the target region.
PLACE_MARGIN_M = 0.015
#: Placement success: vertex centroid within this of the goal state's [m].
PLACE_TOLERANCE_M = 0.015


@dataclass(frozen=True)
class TableTask:
    """One table task: ``obj`` is its study object (:data:`rtdom.tasks.study.OBJECTS`)."""

    name: str
    paper: str
    obj: str
    goal: str
    success: str


TABLE_TASKS: dict[str, TableTask] = {
    t.name: t
    for t in (
        TableTask(
            name="cloth_flatten",
            paper="benchmark 4: flattening a cloth from a random (crumpled, folded) start",
            obj="cloth_table_flatten",
            goal="the flat cloth as the reset lays it, grippers at the table home",
            success=f"RMS vertex distance after a planar rigid fit <= {FLAT_TOLERANCE_M * 1e3:g} mm",
        ),
        TableTask(
            name="cloth_fold",
            paper="benchmark 6: folding, unfolded cloth on the desk to a folded shape",
            obj="cloth_table_fold",
            goal="near edge lifted, carried over the cloth to x* in [0.44, 0.50] m, lowered",
            success=f"RMS vertex distance to the goal state <= {FOLD_TOLERANCE_M * 1e3:g} mm",
        ),
        TableTask(
            name="cloth_place",
            paper="benchmark 5: placement of the cloth onto a target region",
            obj="cloth_table_place",
            goal="cloth dragged by dx in [-0.06, -0.02] m, dy in [-0.06, 0.06] m and laid down",
            success=f"all vertices in the region (goal footprint + {PLACE_MARGIN_M * 1e3:g} mm), "
            f"centroid within {PLACE_TOLERANCE_M * 1e3:g} mm",
        ),
    )
}


def get_table_task(name: str) -> TableTask:
    """The table task ``name``; ValueError listing the valid names otherwise."""
    try:
        return TABLE_TASKS[name]
    except KeyError:
        raise ValueError(
            f"unknown table task {name!r}; valid: {', '.join(sorted(TABLE_TASKS))}"
        ) from None


@dataclass(frozen=True)
class ClothGoal:
    """A goal state the cloth really took: ``vertices_m`` (195, 3) world frame, ``r_m`` (6,)
    the measured TCPs (robot base frame), ``waypoints_m`` the scripted TCP targets."""

    task: str
    seed: int
    vertices_m: np.ndarray
    r_m: np.ndarray
    waypoints_m: list[list[list[float]]]


def drive(world: Any, kin: Any, waypoints: list[tuple[np.ndarray, int]], hold_ticks: int) -> None:
    """Move ``world``'s grippers through ``waypoints`` ((2, 3) TCP targets [m], base frame;
    each reached linearly in its ticks; per tick IK with ``kin``, orientation held), then
    hold ``hold_ticks``. RuntimeError if the physics diverges."""
    q = {a: world.joint_state(a)[0] for a in ARMS}
    R = {a: kin.fk(a, q[a])[:3, :3] for a in ARMS}
    p = np.stack([kin.fk(a, q[a])[:3, 3] for a in ARMS])

    def tick(target: np.ndarray) -> None:
        for i, a in enumerate(ARMS):
            res = kin.ik(a, target[i], world.joint_state(a)[0], R_target=R[a])
            world.set_joint_targets(a, res.q_rad)
        world.step()

    for target, ticks in waypoints:
        start = p.copy()
        for k in range(ticks):
            p = start + (k + 1) / ticks * (np.asarray(target) - start)
            tick(p)
    for _ in range(hold_ticks):
        tick(p)
    if not world.is_finite():
        raise RuntimeError("the scripted gripper motion diverged")


def scripted_goal(
    task: str, seed: int, waypoints: list[tuple[np.ndarray, int]], hold_ticks: int
) -> ClothGoal:
    """Move the grippers of a fresh world of ``task`` (reset with ``seed``) through
    ``waypoints`` (:func:`drive`), hold ``hold_ticks`` and return the settled state."""
    from rtdom.hal.world import World
    from rtdom.motion.kinematics import YumiKinematics
    from rtdom.tasks.study import study_config

    cfg = study_config(get_table_task(task).obj)
    kin = YumiKinematics(cfg.ik)
    with World(cfg.world) as w:
        w.reset(seed)
        drive(w, kin, waypoints, hold_ticks)
        return ClothGoal(
            task,
            seed,
            w.vertex_positions(),
            w.tcp_positions_base().reshape(6),
            [np.asarray(t).round(5).tolist() for t, _ in waypoints],
        )


def _home(task: str) -> np.ndarray:
    from rtdom.hal.scene import TABLE_TCP_POS_BASE_M

    return np.array([TABLE_TCP_POS_BASE_M[a] for a in ARMS])


def goal_plan(task: str, seed: int) -> tuple[list[tuple[np.ndarray, int]], int]:
    """The scripted goal motion of ``task`` and ``seed``: (waypoints, hold ticks) for
    :func:`drive` (module docstring); for flattening none, ``([], 0)``: its goal is the flat
    cloth of the reset (:func:`flat_goal`). ValueError for a task that is not a table task."""
    if task == "cloth_flatten":
        return [], 0
    home = _home(task)
    if task == "cloth_fold":
        rng = np.random.default_rng([61, int(seed)])
        x_star, dy = float(rng.uniform(0.44, 0.50)), float(rng.uniform(-0.02, 0.02))
        lifted = home + [0.0, 0.0, 0.08]
        over = lifted.copy()
        over[:, 0] = x_star
        over[:, 1] += dy
        down = over.copy()
        down[:, 2] = 0.01
        return [(lifted, 30), (over, 45), (down, 45)], 60
    if task == "cloth_place":
        rng = np.random.default_rng([62, int(seed)])
        dx, dy = float(rng.uniform(-0.06, -0.02)), float(rng.uniform(-0.06, 0.06))
        lifted = home + [0.0, 0.0, 0.02]
        moved = lifted + [dx, dy, 0.0]
        down = moved - [0.0, 0.0, 0.02]
        return [(lifted, 15), (moved, 60), (down, 15)], 45
    raise ValueError(
        f"task {task!r} has no scripted goal motion (cloth_flatten, cloth_fold, cloth_place)"
    )


def fold_goal(seed: int) -> ClothGoal:
    """Benchmark 6's goal of ``seed`` (module docstring)."""
    return scripted_goal("cloth_fold", seed, *goal_plan("cloth_fold", seed))


def place_goal(seed: int) -> ClothGoal:
    """Benchmark 5's goal of ``seed`` (module docstring)."""
    return scripted_goal("cloth_place", seed, *goal_plan("cloth_place", seed))


def success(task: str, vertices_m: np.ndarray, goal: ClothGoal) -> bool:
    """The success test of ``task`` (:func:`flatten_success`, :func:`place_success`,
    :func:`fold_success`) on the cloth's vertices against ``goal``."""
    tests = {
        "cloth_flatten": flatten_success,
        "cloth_place": place_success,
        "cloth_fold": fold_success,
    }
    get_table_task(task)
    return tests[task](vertices_m, goal)


def crumple_script(seed: int) -> np.ndarray:
    """The crumpling start of ``seed`` (module docstring) as per-tick TCP targets (K, 6) [m],
    base frame: at most 2 mm per arm per tick, ending with a 1 s hold."""
    rng = np.random.default_rng([63, int(seed)])
    sep = float(rng.uniform(0.14, 0.22))
    mid_x = float(rng.uniform(0.38, 0.46))
    yaw = float(np.radians(rng.uniform(-20.0, 20.0)))
    home = _home("cloth_flatten")
    lifted = home + [0.0, 0.0, 0.06]
    half = 0.5 * sep * np.array([np.sin(yaw), np.cos(yaw), 0.0])
    mid = np.array([mid_x, 0.5 * (home[0, 1] + home[1, 1]), 0.06])
    over = np.stack([mid + half, mid - half])
    down = over.copy()
    down[:, 2] = 0.01
    ticks: list[np.ndarray] = []
    p = home
    for target, n in ((lifted, 30), (over, 100), (down, 30), (down, 30)):
        ticks += [p + (k + 1) / n * (target - p) for k in range(n)]
        p = target
    return np.array([t.reshape(6) for t in ticks])


def start_script(task: str, seed: int) -> np.ndarray | None:
    """The scripted start a recording of ``task`` runs before its frames are kept: the
    crumpling of :func:`crumple_script` for ``cloth_flatten``, else None."""
    return crumple_script(seed) if task == "cloth_flatten" else None


def flatten_start(seed: int) -> ClothGoal:
    """The crumpled start state of ``seed`` (open loop on a fresh world, as a goal is made)."""
    script = crumple_script(seed)
    return scripted_goal("cloth_flatten", seed, [(t.reshape(2, 3), 1) for t in script], 0)


def flat_goal(seed: int = 0) -> ClothGoal:
    """Benchmark 4's goal: the flat cloth as a reset with ``seed`` lays it."""
    return scripted_goal("cloth_flatten", seed, [], 0)


def planar_fit_rms(v: np.ndarray, ref: np.ndarray) -> float:
    """RMS distance [m] between ``v`` and ``ref`` (N, 3) after the best rotation about z and
    translation in x, y of ``v`` (2-D Kabsch)."""
    a, b = v[:, :2] - v[:, :2].mean(axis=0), ref[:, :2] - ref[:, :2].mean(axis=0)
    u, _, vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(u @ vt))
    R = u @ np.diag([1.0, d]) @ vt
    xy = a @ R - b
    dz = v[:, 2] - ref[:, 2]
    return float(np.sqrt(np.mean(np.sum(xy**2, axis=1) + dz**2)))


def flatten_success(vertices_m: np.ndarray, goal: ClothGoal) -> bool:
    """Flattening success: RMS after the planar rigid fit <= :data:`FLAT_TOLERANCE_M`."""
    return planar_fit_rms(np.asarray(vertices_m), goal.vertices_m) <= FLAT_TOLERANCE_M


def fold_success(vertices_m: np.ndarray, goal: ClothGoal) -> bool:
    """Fold success: RMS vertex distance to the goal state <= :data:`FOLD_TOLERANCE_M`."""
    d = np.linalg.norm(np.asarray(vertices_m) - goal.vertices_m, axis=1)
    return bool(np.sqrt(np.mean(d**2)) <= FOLD_TOLERANCE_M)


def place_region(goal: ClothGoal) -> tuple[np.ndarray, np.ndarray]:
    """The target region: (lo, hi) x, y [m] of the goal footprint grown by the margin."""
    xy = goal.vertices_m[:, :2]
    return xy.min(axis=0) - PLACE_MARGIN_M, xy.max(axis=0) + PLACE_MARGIN_M


def place_success(vertices_m: np.ndarray, goal: ClothGoal) -> bool:
    """Placement success: every vertex in :func:`place_region` and the centroid within
    :data:`PLACE_TOLERANCE_M` of the goal state's (x, y)."""
    xy = np.asarray(vertices_m)[:, :2]
    lo, hi = place_region(goal)
    inside = bool(np.all((xy >= lo) & (xy <= hi)))
    c = np.linalg.norm(xy.mean(axis=0) - goal.vertices_m[:, :2].mean(axis=0))
    return inside and bool(c <= PLACE_TOLERANCE_M)


def describe() -> list[dict[str, Any]]:
    """The table tasks as plain rows (for listings)."""
    return [dict(t.__dict__) for t in TABLE_TASKS.values()]
