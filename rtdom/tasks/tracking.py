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
the human moves"; ``tools/forest_tracking.py`` prints it for a trained model. With
``policy="expert"`` the loop runs :class:`ExpertPolicy` instead of the model: the expert's own
r* of the hands as they are at that tick, through the same gain, envelope, IK and servo. Its
error is the part the loop itself leaves (the lag of the first-order command filter and of
the servo behind a moving human, the step limit), the yardstick for a learned policy's. Unlike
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

:func:`nearest_allowed` is the TCP pair the envelope allows that lies nearest a target pair:
both workspace boxes and the separation band. For the twisted task, whose r* crosses the arms
(a real YuMi's arms would collide, so the envelope forbids it), ``‖r* − nearest_allowed(r*)‖``
is the part of the error no policy can remove and ``‖r_TCP − nearest_allowed(r*)‖`` is the
reading of the tracking target that a controller can meet; for the other tasks r* is allowed
and the two readings are the same.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from rtdom.config import Config
from rtdom.control.base import ActionSource, Controller, StateCopy, check_positive
from rtdom.hal.world import World
from rtdom.motion.config import EnvelopeConfig
from rtdom.runtime.lockstep import make_lockstep
from rtdom.runtime.modes import HoldReason
from rtdom.tasks.cloth_tasks import ClothTask, expert_action, get_task
from rtdom.tasks.dagger import problem_world_seed
from rtdom.tasks.pool import WorkerPool

__all__ = [
    "ExpertPolicy",
    "Tracking",
    "forest_config",
    "nearest_allowed",
    "problem_world_seed",
    "track_expert",
    "track_problems",
]


@dataclass
class Tracking:
    """Per-tick results of :func:`track_expert`."""

    r_star_m: np.ndarray  #: (ticks, 6) the expert's configuration, base frame [m]
    tcp_m: np.ndarray  #: (ticks, 6) the measured TCPs, left xyz then right xyz, base frame [m]
    unheld_ticks: int  #: ticks the loop ran the controller (no hold reason)
    act_errors: int  #: controller exceptions the loop caught
    ik_failures: int  #: ticks whose IK failed

    @property
    def errors_m(self) -> np.ndarray:
        """(ticks,) ``‖r_TCP − r*‖`` [m]."""
        return np.linalg.norm(self.tcp_m - self.r_star_m, axis=1)


class ExpertPolicy(Controller):
    """The expert as a goal-free policy in the loop: ``δr = gain·(r*(hands) − r)``, with r*
    the task's expert configuration (:func:`~rtdom.tasks.cloth_tasks.expert_action`) for the
    human's hands read from ``world`` at the tick, and ``r`` the commanded TCPs, as the
    forest's absolute-target law (:class:`~rtdom.control.forest.ForestController`). A
    yardstick in simulation only: it reads the world's ground truth, not the features.
    Holds until ``world`` is set and the loop hands it a state."""

    name = "expert"
    goal_free = True

    def __init__(
        self, task: ClothTask | str, feature_dim: int, *, max_step_m: float, gain: float
    ) -> None:
        super().__init__(feature_dim, 6, max_step_m=max_step_m)
        check_positive("gain", gain)
        self.task = get_task(task) if isinstance(task, str) else task
        self.gain = float(gain)
        self.world: World | None = None  #: the lockstep world (set after it is built)
        self._r = StateCopy(6)

    def set_state(self, r: np.ndarray | None) -> None:
        self._r.set(r)

    def _act(self, s: np.ndarray, goal: np.ndarray, out: np.ndarray) -> tuple[float, ActionSource]:
        world = self.world
        hp = None if world is None else world.human_positions()
        if world is None or hp is None or not self._r.known:
            out[:] = 0.0
            return 0.0, ActionSource.HOLD
        hands = world.to_base(hp)
        np.subtract(expert_action(self.task, hands[0], hands[1]), self._r.r, out=out)
        out *= self.gain
        return 0.0, ActionSource.MEAN

    def clear(self) -> None:
        """Nothing learned."""

    def _learn(self, ds: np.ndarray, dr: np.ndarray) -> None:
        """Nothing to learn."""


def track_expert(
    cfg: Config,
    task: ClothTask | str,
    ticks: int,
    seed: int,
    *,
    start: bool = True,
    policy: str = "model",
) -> Tracking:
    """Run ``ticks`` control ticks on world seed ``seed`` (module docstring); ``start``
    false leaves the policy unstarted (the robot holds its pose). ``policy`` is
    ``"model"`` (the configured controller, the forest of the model file) or ``"expert"``
    (:class:`ExpertPolicy` with the forest section's gain)."""
    if ticks < 1:
        raise ValueError(f"ticks: must be >= 1 (got {ticks})")
    if policy not in ("model", "expert"):
        raise ValueError(f"policy: must be 'model' or 'expert' (got {policy!r})")
    t = get_task(task) if isinstance(task, str) else task
    stars = np.empty((ticks, 6))
    tcps = np.empty((ticks, 6))
    unheld = 0
    expert = None
    if policy == "expert":
        from rtdom.perception.spec import build_feature_set

        dim = build_feature_set(cfg.perception, n_points=None).dim
        expert = ExpertPolicy(
            t, dim, max_step_m=cfg.controller.max_step_m, gain=cfg.controller.forest.gain
        )
    with make_lockstep(cfg, controller=expert, seed=seed) as run:
        if expert is not None:
            expert.world = run.world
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
            tcps[k] = run.world.tcp_positions_base().reshape(6)
            unheld += int(run.loop.out.hold is HoldReason.NONE)
        return Tracking(
            r_star_m=stars,
            tcp_m=tcps,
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


def nearest_allowed(env: EnvelopeConfig, r_m: np.ndarray) -> np.ndarray:
    """The TCP pair nearest ``r_m`` (6-D, or (n, 6) row by row, [m]) that the envelope
    allows: each TCP in its workspace box and their distance in ``[min_separation_m,
    max_separation_m]`` (:mod:`rtdom.motion.envelope`; the step limit is not a place).

    A pair already allowed is returned as it is. Otherwise the nearest allowed pair is
    found by SLSQP from three starts, the box clip moved apart (or together) along the
    pair's difference and along the base y axis, and the boxes' centres (the minimum
    separation makes the allowed set non-convex, so one start can end in the worse of two
    local minima, or fail), keeping the nearest allowed result. Offline analysis only
    (scipy, tens of ms a row), not for the loop.
    """
    r = np.asarray(r_m, dtype=np.float64)
    if r.shape[-1] != 6 or r.ndim not in (1, 2):
        raise ValueError(f"r_m: expected shape (6,) or (n, 6) (got {r.shape})")
    rows = np.atleast_2d(r)
    lo = np.r_[env.left_box_min_m, env.right_box_min_m].astype(np.float64)
    hi = np.r_[env.left_box_max_m, env.right_box_max_m].astype(np.float64)
    out = np.empty_like(rows)
    for k, row in enumerate(rows):
        out[k] = _nearest_allowed_row(env, lo, hi, row)
    return out.reshape(r.shape)


def _allowed(env: EnvelopeConfig, lo: np.ndarray, hi: np.ndarray, x: np.ndarray) -> bool:
    sep = float(np.linalg.norm(x[:3] - x[3:]))
    tol = 1e-9
    return bool(
        np.all(x >= lo - tol)
        and np.all(x <= hi + tol)
        and env.min_separation_m - tol <= sep <= env.max_separation_m + tol
    )


def _nearest_allowed_row(
    env: EnvelopeConfig, lo: np.ndarray, hi: np.ndarray, r: np.ndarray
) -> np.ndarray:
    if _allowed(env, lo, hi, r):
        return r.copy()
    clip = np.clip(r, lo, hi)
    mid = 0.5 * (clip[:3] + clip[3:])
    d = clip[:3] - clip[3:]
    target_sep = float(np.clip(np.linalg.norm(d), env.min_separation_m, env.max_separation_m))
    starts = []
    for direction in (d, np.array([0.0, 1.0, 0.0])):
        n = float(np.linalg.norm(direction))
        u = direction / n if n > 1e-12 else np.array([0.0, 1.0, 0.0])
        half = 0.5 * target_sep * u
        starts.append(np.clip(np.r_[mid + half, mid - half], lo, hi))
    starts.append(0.5 * (lo + hi))  # the boxes' centres: allowed for any sane envelope

    def sep2(x: np.ndarray) -> float:
        return float(np.sum((x[:3] - x[3:]) ** 2))

    cons = (
        {"type": "ineq", "fun": lambda x: sep2(x) - env.min_separation_m**2},
        {"type": "ineq", "fun": lambda x: env.max_separation_m**2 - sep2(x)},
    )
    best, best_d = clip, np.inf
    for x0 in starts:
        if _allowed(env, lo, hi, x0) and float(np.linalg.norm(x0 - r)) < best_d:
            best, best_d = x0, float(np.linalg.norm(x0 - r))
        res = minimize(
            lambda x: float(np.sum((x - r) ** 2)),
            x0,
            jac=lambda x: 2.0 * (x - r),
            bounds=list(zip(lo, hi, strict=True)),
            constraints=cons,
            method="SLSQP",
            options={"ftol": 1e-12, "maxiter": 200},
        )
        x = np.clip(res.x, lo, hi)
        dist = float(np.linalg.norm(x - r))
        if _allowed(env, lo, hi, x) and dist < best_d:
            best, best_d = x, dist
    if not np.isfinite(best_d):
        raise RuntimeError(f"nearest_allowed: no allowed pair found near {r.tolist()}")
    return best
