"""The paper's online-control tasks, each named with its object, features, goals and success.

The paper evaluates its GPR-based controller on six tasks ("The set of tasks used to evaluate
the performance of the GPR-based nonlinear DOM controller") and its random forest on a
4-corner cloth. Each :class:`Task` here says what one of them is in rtdom's simulated world:
the object and its configuration file, the feature vector, how goals are made (a
:class:`~rtdom.tasks.study.GoalRange` of gripper-pair motions, drawn per seed), the success
criterion, the time limit, and which seeds were used for tuning.

Success (the bending tasks): the loop's goal manager reports the goal *reached* — the
feature error ``‖s* − s‖`` at or below the task's tolerance — within the time limit
(:meth:`Task.succeeded`). The time to converge is the time of the tick that reached it. The
peg-in-hole tasks (d, e) have their own test, on the episode's last feature vector: both holes
on their pegs (:class:`PegInHoleTask`, :mod:`rtdom.tasks.peg_in_hole`), and their goal is a
sequence (over the pegs, then lowered) made from the seed's peg placement.

Seeds. Seeds 0–7 and 100–105 (and 200–209, the check of the shipped FO-GPR settings) were
used while tuning FO-GPR (issue 12's study, ``tools/fogpr_study.py``); the README's table is
measured on :data:`HELD_OUT_FIRST_SEED` onwards, which no tuning run ever used.

The occluded sheet (c) is the sheet of (b) with an opaque plate that slides between the
camera and the sheet for part of the episode (:mod:`rtdom.world.occluder`: in after 0.3–1.5 s,
parked over one half of the sheet, both marked points of that side included, for 1–3 s, then
out; drawn per seed), and its features come from the rendered RGB-D frame through the
perception pipeline (``tracked``), not from the world's marker positions. A marker hidden
from the camera makes the features invalid (``[perception.points] require_all``) and the loop
holds until it is seen again; a partly hidden marker is still placed by the sphere fit. The
goal is taught in full view. The time to converge includes the time held.

Towel folding (f) is the 2-D cloth as the towel (rtdom's rolled "towel" is a line of
points, with no surface for normals), held at its near corners by the grippers and at its far
corners by the scripted human's still hands, and s is the 135-D extended FPFH of all its
vertices (``[perception.points] cloud = "object_vertices"``: the surface a depth camera sees,
ground truth). Its goals move the grippers toward the far edge (4–12 cm) and together (0–8 cm),
so the towel's slack gathers into a deep fold hanging between the two held edges (8 cm
forward, 6 cm together and 2 cm up put its lowest point at z = 0.092 m against the flat sag's
0.154 m). The tolerance, 0.15, is the FPFH's own resolution, measured on
tuning seeds 0–7 (``tools/towel_fold_tolerance.py``): at the goal shape itself the feature
jitters by 0.067–0.109 (median over its last 30 ticks; up to 0.185), back at the same gripper
offsets after a 2 cm detour it is 0.045–0.109 away, ~1 cm from the offsets 0.077–0.186, and
~2 cm from them 0.109–0.238 (median 0.17); the start is 0.855–0.902 away. So 0.15 admits the
goal shape on most ticks and about half of the shapes 2 cm off: the feature resolves the
fold to 1–2 cm of gripper placement, and no tighter tolerance is meaningful. As in the paper
("we need to manually move the robot in the beginning to explore sufficient data"), every
controller first takes in the pairs of a scripted exploration (``explore_online``: :attr:`Task.explore_ticks` ticks of a
random walk of the grippers, :func:`~rtdom.tasks.study.explore_pairs`) before it servos.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rtdom.config import Config
from rtdom.tasks import peg_in_hole
from rtdom.tasks.study import EpisodeResult, GoalRange, study_config

__all__ = [
    "HELD_OUT_FIRST_SEED",
    "NOT_BUILT",
    "PegInHoleTask",
    "TASKS",
    "TOWEL_FOLD_TIME_LIMIT_S",
    "TUNING_SEEDS",
    "Task",
    "UnknownTask",
    "get_task",
]

#: Seeds the FO-GPR study tuned on (never report on these).
TUNING_SEEDS: tuple[int, ...] = (*range(0, 8), *range(100, 106), *range(200, 210))
#: The held-out seeds start here (the README's table: 20 seeds from it).
HELD_OUT_FIRST_SEED = 1000
#: Towel folding's time limit [s]: longer than the bending tasks' 20 s because the 135-D
#: feature is learned from the exploration and the episode (tuning seeds: FO-GPR's error had
#: fallen from 0.90 to 0.30 at 20 s, still falling).
TOWEL_FOLD_TIME_LIMIT_S = 30.0


class UnknownTask(ValueError):
    """A task name that is not in the catalogue (the message lists the valid ones)."""


@dataclass(frozen=True)
class Task:
    """One task of the suite (see the module docstring).

    ``obj`` is a key of :data:`rtdom.tasks.study.OBJECTS` (its configuration file and the
    overrides that make the task); ``tolerance`` is in the features' units; ``time_limit_s``
    is simulated time at the control rate (30 Hz). ``explore_ticks`` is the exploration phase
    the offline GP is fitted on before it is frozen. A goal closer than ``min_start_error``
    to the start shape is redrawn (twice the tolerance: a goal the object nearly meets
    already measures nothing). ``tracked``: the features come from the rendered frame
    (:class:`~rtdom.tasks.study.EpisodeSpec`), not the world's marker positions.
    ``explore_online``: the online controllers (FO-GPR, the standard GPR, the Jacobian; the
    linear servo learns nothing) also take in the ``explore_ticks`` exploration pairs before
    the goal, and then keep learning (the paper's initial exploration of towel folding).
    """

    name: str
    paper: str
    obj: str
    features: str
    success: str
    goal_range: GoalRange = field(default_factory=GoalRange)
    tolerance: float = 0.003
    time_limit_s: float = 20.0
    explore_ticks: int = 150
    min_start_error: float = 0.006
    tracked: bool = False
    explore_online: bool = False

    def max_ticks(self, control_rate_hz: float = 30.0) -> int:
        """The time limit in control ticks."""
        return round(self.time_limit_s * control_rate_hz)

    def episode_overrides(self, seed: int) -> dict[str, Any]:
        """Config overrides of episode ``seed`` on top of the object's (none for a task whose
        world is the same for every seed)."""
        return {}

    def goal_targets(self, seed: int) -> tuple[tuple[float, ...], ...]:
        """Explicit feature targets of episode ``seed`` (empty: the goal is drawn from
        ``goal_range``; see :attr:`~rtdom.tasks.study.EpisodeSpec.goal_targets`)."""
        return ()

    def succeeded(self, result: EpisodeResult, control_rate_hz: float = 30.0) -> bool:
        """The task's success criterion on one episode: the goal reached (error ≤
        ``tolerance``) within the time limit."""
        return bool(
            result.reached
            and result.time_s is not None
            and result.ticks <= self.max_ticks(control_rate_hz)
            and result.final_error <= self.tolerance
        )


@dataclass(frozen=True)
class PegInHoleTask(Task):
    """A peg-in-hole task (:mod:`rtdom.tasks.peg_in_hole`): per seed a placement of the pegs,
    the goal over them then lowered, and success when both holes are on their pegs."""

    def config(self, seed: int) -> Config:
        """The world of episode ``seed``: the task's object with the seed's peg placement."""
        return study_config(self.obj, self.episode_overrides(seed))

    def episode_overrides(self, seed: int) -> dict[str, Any]:
        return {"world": {"peg_offset": list(peg_in_hole.peg_offset(seed))}}

    def goal_targets(self, seed: int) -> tuple[tuple[float, ...], ...]:
        targets = peg_in_hole.goal_targets(self.config(seed))
        return tuple(tuple(float(v) for v in row) for row in targets)

    def succeeded(self, result: EpisodeResult, control_rate_hz: float = 30.0) -> bool:
        """Both hole centres within the pegs' clearance and lowered onto them at the episode's
        last tick, within the time limit (:func:`rtdom.tasks.peg_in_hole.inserted`)."""
        return bool(
            result.ticks <= self.max_ticks(control_rate_hz)
            and peg_in_hole.inserted(np.array(result.final_features), self.config(result.seed))
        )


_PEG = (
    "both hole centres within the pegs' clearance (4.5 mm horizontally) and lowered onto them "
    "(≥ 4 mm below the peg tops, ≥ 2 cm above the table) at the episode's end"
)
_PEG_FEATURES = (
    "s = ρ: the two hole centres' positions (midpoints of the holes' marked corners), 6-D, m"
)

_BEND = "goal reached: the feature error ‖s* − s‖ at or below the tolerance within the time limit"

TASKS: dict[str, Task] = {
    t.name: t
    for t in (
        Task(
            name="towel_bend",
            paper="(a) rolled towel bending",
            obj="towel",
            features="s = [c, d]: centroid of the marked points (3) and squared distance of the "
            "first two (1), metres",
            success=_BEND,
        ),
        Task(
            name="sheet_bend",
            paper="(b) plastic sheet bending",
            obj="sheet",
            features="s = [c, σ]: centroid of the marked points (3) and their surface "
            "variation (1)",
            success=_BEND,
        ),
        Task(
            name="sheet_occluded",
            paper="(c) plastic sheet bending with occlusion",
            obj="sheet_occluded",
            features="s = [c, σ] as (b), from the rendered RGB-D frame (tracked markers); "
            "invalid while a marker is hidden by the occluder (the loop holds)",
            success=_BEND,
            tracked=True,
        ),
        Task(
            name="cloth_corners",
            paper="4-corner cloth (the random forest's object)",
            obj="cloth",
            features="s = [c, d]: centroid (3) and squared distance of the first two marked "
            "points (1); v2, v3 held still by the scripted human",
            success=_BEND,
        ),
        Task(
            name="towel_fold",
            paper="(f) towel folding",
            obj="towel_fold",
            features="s = the extended FPFH of the towel's 195 vertices: three 45-bin angle "
            "histograms, each summing to 1 (135-D)",
            success=_BEND,
            # Toward the far edge and together: the slack folds down between the held edges.
            # Inside the workspace boxes (x <= 0.56 m: 0.40 + 0.12 + a 10° yaw's 2.6 cm).
            goal_range=GoalRange(
                forward_m=(0.04, 0.12),
                lateral_m=(-0.01, 0.01),
                lift_m=(-0.02, 0.06),
                separation_m=(-0.08, 0.0),
                yaw_deg=(-10.0, 10.0),
                tilt_m=(-0.02, 0.02),
            ),
            tolerance=0.15,  # the FPFH's resolution (module docstring)
            min_start_error=0.3,
            time_limit_s=TOWEL_FOLD_TIME_LIMIT_S,
            explore_online=True,
        ),
        PegInHoleTask(
            name="peg_in_hole",
            paper="(d) peg-in-hole, unstretchable fabric",
            obj="fabric_unstretchable",
            features=_PEG_FEATURES,
            success=_PEG,
        ),
        PegInHoleTask(
            name="peg_in_hole_stretch",
            paper="(e) peg-in-hole, stretchable fabric",
            obj="fabric_stretchable",
            features=_PEG_FEATURES,
            success=_PEG,
        ),
        # (d) with a draping fabric: the same stretch, 8x less bending (peg_in_hole docstring).
        PegInHoleTask(
            name="peg_in_hole_drape",
            paper="(d) peg-in-hole, unstretchable fabric that drapes (hole sag 70 mm)",
            obj="fabric_drape",
            features=_PEG_FEATURES,
            success=_PEG,
        ),
    )
}

#: The paper's tasks rtdom does not build yet, with what each needs.
NOT_BUILT: dict[str, str] = {}


def get_task(name: str) -> Task:
    """The task ``name``; :class:`UnknownTask` (listing the valid names, and saying why a
    paper task that is not built is missing) otherwise."""
    try:
        return TASKS[name]
    except KeyError:
        pass
    valid = ", ".join(sorted(TASKS))
    if name in NOT_BUILT:
        raise UnknownTask(f"task {name!r} is not built yet ({NOT_BUILT[name]}); built: {valid}")
    raise UnknownTask(f"unknown task {name!r}; valid tasks: {valid}")
