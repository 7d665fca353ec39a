"""How closely the forest in the daemon's loop keeps the cloth task while the human moves.

:func:`track_expert` runs the daemon's control loop in lockstep with the simulated world
(:func:`rtdom.runtime.lockstep.make_lockstep`: the configured controller built from its model
file, the image features rendered from the world, the envelope, leash, IK and the Ruckig
servo as in the daemon), starts the goal-free policy as ``rtdom cmd start`` does (or not:
the robot then holds still, the baseline), and measures each tick the distance
``‖r_TCP − r*‖`` (6-D, [m]) between the measured TCPs and the expert's configuration for the
human's hands, in the robot base frame. The same seed gives the same human motion with and
without the policy, so the two runs compare like for like.

This is the closed-loop figure of the issue's "the closed loop keeps the cloth's shape while
the human moves"; ``tools/forest_tracking.py`` prints it for a trained model. Unlike
``rtdom eval forest`` (one action per 0.33 s DAgger sample, executed directly), it measures
what the robot does under the daemon's 30 Hz loop, gain and motion limits.

:func:`track_problems` runs the same measurement on several *problems* at once on the worker
pool of the offline experiments (:class:`~rtdom.tasks.pool.WorkerPool`), one job per problem:
problem ``k`` of seed ``S`` is the world seed :func:`problem_world_seed` draws, from the
evaluation's key of :mod:`rtdom.tasks.dagger`, the stream ``rtdom eval forest --seed S``
draws its held-out problems from, disjoint from every training episode's. The world seed is
the human's only source of randomness (:class:`~rtdom.world.human.ScriptedHuman`: targets
uniform in a ball around the rest pose, speeds and dwells drawn per move), so the problems
are randomised human motions, the same for every model run on them.
``tools/plot_forest_robustness.py`` plots them for several models.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from rtdom.config import Config
from rtdom.runtime.lockstep import make_lockstep
from rtdom.runtime.modes import HoldReason
from rtdom.tasks.cloth_tasks import ClothTask, expert_action, get_task
from rtdom.tasks.dagger import problem_world_seed
from rtdom.tasks.pool import WorkerPool

__all__ = [
    "Tracking",
    "forest_config",
    "problem_world_seed",
    "track_expert",
    "track_problems",
]


@dataclass
class Tracking:
    """Per-tick results of :func:`track_expert`."""

    errors_m: np.ndarray  #: (ticks,) ‖r_TCP − r*‖ [m]
    r_star_m: np.ndarray  #: (ticks, 6) the expert's configuration, base frame [m]
    unheld_ticks: int  #: ticks the loop ran the controller (no hold reason)
    act_errors: int  #: controller exceptions the loop caught
    ik_failures: int  #: ticks whose IK failed


def track_expert(
    cfg: Config, task: ClothTask | str, ticks: int, seed: int, *, start: bool = True
) -> Tracking:
    """Run ``ticks`` control ticks on world seed ``seed`` (module docstring); ``start``
    false leaves the policy unstarted (the robot holds its pose)."""
    if ticks < 1:
        raise ValueError(f"ticks: must be >= 1 (got {ticks})")
    t = get_task(task) if isinstance(task, str) else task
    errors = np.empty(ticks)
    stars = np.empty((ticks, 6))
    unheld = 0
    with make_lockstep(cfg, seed=seed) as run:
        if run.world.human_positions() is None:
            raise ValueError("cfg: the cloth tasks need world.human.enabled")
        run.step()
        if start:
            run.loop.start_command()
        for k in range(ticks):
            run.step()
            hp = run.world.human_positions()
            assert hp is not None  # checked before the first tick
            hands = run.world.to_base(hp)
            stars[k] = expert_action(t, hands[0], hands[1])
            errors[k] = float(np.linalg.norm(run.world.tcp_positions_base() - stars[k]))
            unheld += int(run.loop.out.hold is HoldReason.NONE)
        return Tracking(
            errors_m=errors,
            r_star_m=stars,
            unheld_ticks=unheld,
            act_errors=run.loop.act_errors,
            ik_failures=run.loop.ik_failures,
        )


def forest_config(cfg: Config, model_path: str, task: str) -> Config:
    """``cfg`` with the forest controller's ``model_path`` and ``task`` replaced: the
    controller runs the task the expert is scored on."""
    forest = dataclasses.replace(cfg.controller.forest, model_path=model_path, task=task)
    return dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, forest=forest))


@dataclass(frozen=True)
class _TrackJob:
    """One problem of :func:`track_problems` (a pool job)."""

    cfg: Config
    task: str
    ticks: int
    world_seed: int
    start: bool


def _run_track_job(job: _TrackJob) -> Tracking:
    return track_expert(job.cfg, job.task, job.ticks, job.world_seed, start=job.start)


def track_problems(
    cfg: Config,
    task: ClothTask | str,
    ticks: int,
    world_seeds: Sequence[int],
    *,
    start: bool = True,
    workers: int = 1,
    ray_address: str | None = None,
) -> list[Tracking]:
    """:func:`track_expert` on each world seed (one problem each), on ``workers`` local
    processes or a Ray cluster (:class:`~rtdom.tasks.pool.WorkerPool`); results in the
    order of ``world_seeds``, the same whatever the backend (each run depends on its seed
    alone: the lockstep loop times its stages on the simulation clock)."""
    if ticks < 1:
        raise ValueError(f"ticks: must be >= 1 (got {ticks})")
    if not world_seeds:
        raise ValueError("world_seeds: at least one problem")
    name = task if isinstance(task, str) else task.name
    get_task(name)  # an unknown task fails here, not in a worker
    jobs = [_TrackJob(cfg, name, ticks, int(s), start) for s in world_seeds]
    with WorkerPool(workers, ray_address) as pool:
        return list(pool.map(_run_track_job, jobs))
