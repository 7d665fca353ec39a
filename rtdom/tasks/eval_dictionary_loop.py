"""Closed-loop episodes of the visual-feedback-dictionary controller (``rtdom eval dictionary --episodes N``).

Issue 17's second measure, beside the per-frame table of :mod:`rtdom.tasks.eval_dictionary`:
does the dictionary controller, built per feature from the training recordings, drive the
object from its start to a goal through the daemon's own loop?

Goal (the suite's goal maker). Per episode seed, on a fresh world reset with the seed, the
grippers move open loop from home by offsets drawn from the task's
:class:`~rtdom.tasks.study.GoalRange` (:meth:`~rtdom.tasks.study.GoalRange.offsets`, the same
draw ``rtdom eval control`` makes for that seed; a draw whose offsets are shorter than twice
the tolerance is redrawn), the object settles (:func:`~rtdom.tasks.shapes.move_by_offsets`),
and that state gives both the goal features ``s*`` (HOW, HOG and the colour histogram of the
rendered frame, one render) and the goal configuration ``r*`` (the measured TCPs, robot base
frame [m]). The episode then starts again from home on a fresh world.

Episode. :func:`~rtdom.runtime.lockstep.make_lockstep` with a
:class:`~rtdom.control.dictionary.DictionaryController` on the dictionary of one feature
(:func:`~rtdom.tasks.eval_dictionary._build`, the per-frame table's dictionary: same
training recordings, N_dic, α), the task's η and saturation; the world renders the frame
every tick and the perception pipeline computes that feature's blocks only, each divided by
its RMS change over the training pairs (:class:`ScaledFeatures`, so the loop sees the units the
dictionary was built in); the loop runs the goal ``s*`` with the envelope, IK and the servo
as ``rtdom eval control`` does. The goal's feature tolerance is set so small that the goal
manager never declares it reached: image features at the goal shape do not come back to
``s*`` exactly, and the command shrinks with the feature error by itself (the sparse code is
homogeneous), so the loop keeps servoing and the success test is on the configuration.

Table tasks (:mod:`rtdom.tasks.table_tasks`): the goal is the task's scripted goal motion
on a fresh world (:func:`~rtdom.tasks.table_tasks.goal_plan`), whose settled state gives
``s*``, ``r*`` and the cloth's vertices; besides the configuration test below each episode
reports the task's own success test on the cloth at its end (``task_success``). Folding and
placement start from the flat cloth of the reset. Flattening's goal is that flat cloth itself
(no motion: ``r*`` the table home), and its episode starts from the seed's crumpled cloth,
made through the loop as its recordings make it: the seed's crumpling script
(:func:`~rtdom.tasks.table_tasks.start_script`) is followed one TCP target per tick at the
recordings' step (:data:`SCRIPT_STEP_M`) by :class:`ScriptedStart` in front of the dictionary
controller, with the loop's goal s* shifted by one unit meanwhile (the start is the flat goal
itself, which the goal manager would find reached on the first tick); then the goal is s*, and
the episode's ticks, time limit and start errors count from there.

Human tasks (:mod:`rtdom.tasks.human_tasks`, benchmarks 1-3, the scripted human moving):
the goals are made on a fresh world of the episode's seed by the scripted tracker, which
follows each goal's target relative to the human's hands for
:data:`~rtdom.tasks.human_tasks.GOAL_TICKS` ticks; one render at the end of each gives its
``s*`` (:class:`GoalStage`). The human's path is the seed's, so the episode sees the same
human at the same times. The configuration error is to the current goal's TCP − hand offset
with the hands where they are at that tick (not to a fixed ``r*``), and a goal sequence
(multi-goal folding) is taken in turn: the loop's goal switches to the next ``s*`` only when
the current goal's test has held :data:`HOLD_TICKS` ticks
(:class:`~rtdom.tasks.human_tasks.StageTracker`); the time limit is per goal (the episode
runs at most ``len(stages) × time_limit_s``), success is the last goal met, and
``stages_met`` counts the goals met.

Success (:func:`converged_tick`): the measured configuration is within ``tolerance_m`` of
``r*`` (6-D Euclidean, both TCPs) on :data:`HOLD_TICKS` consecutive ticks within the time limit
(the episode then stops); the time to converge is the first of those ticks. The final
configuration error is the one at the episode's last tick; the final feature error is in the
scaled units (1 = a typical random-pair change of the training data). The tolerance and the
time limit were chosen on the tuning seeds (:data:`~rtdom.tasks.eval_dictionary.TUNING_SEEDS`,
see :data:`DEFAULT_TOLERANCE_M`), never on the held-out seeds.

:func:`rtdom.tasks.eval_dictionary.closed_loop_table` builds the dictionaries and runs the
episodes in a local pool of spawned processes (``--workers``); same seeds, same table.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rtdom.config import Config
from rtdom.control.base import (
    Action,
    ActionSource,
    Controller,
    StateCopy,
    check_vector,
    saturate,
)
from rtdom.tasks.catalogue import TASKS, get_task
from rtdom.tasks.study import MAX_GOAL_DRAWS, GoalRange, study_config

__all__ = [
    "DEFAULT_TIME_LIMIT_S",
    "DEFAULT_TOLERANCE_M",
    "HOLD_TICKS",
    "GoalStage",
    "GoalState",
    "SCRIPT_STEP_M",
    "ScaledFeatures",
    "ScriptedStart",
    "converged_tick",
    "feature_config",
    "goal_state",
    "run_dictionary_episode",
    "summarise_episodes",
]

#: Configuration tolerance of success [m], 6-D (both TCPs): chosen on the tuning seeds.
DEFAULT_TOLERANCE_M = 0.01
#: Time limit of an episode [s] (simulated, 30 Hz ticks): chosen on the tuning seeds.
DEFAULT_TIME_LIMIT_S = 10.0
#: Consecutive ticks within the tolerance that count as converged (0.5 s at 30 Hz): a pass
#: through the tolerance on the way elsewhere is not a success.
HOLD_TICKS = 15
#: The goal manager's feature tolerance: never met (module docstring) [scaled units].
NEVER_REACHED = 1e-12
#: Step per tick (norm over both TCPs) of a scripted start, the recordings' default
#: (``rtdom eval dictionary --step-mm 3``), so an episode starts where its recordings do [m].
SCRIPT_STEP_M = 0.003


@dataclass(frozen=True)
class GoalState:
    """The goal of one episode: ``blocks[name]`` the raw features of each image feature at
    the goal shape, ``r_m`` (6,) the measured
    TCPs there [m] (base frame), ``offsets_m`` the gripper offsets that made it (2, 3) [m]."""

    task: str
    seed: int
    blocks: dict[str, np.ndarray]
    r_m: np.ndarray
    offsets_m: np.ndarray
    #: The cloth's vertices at the goal [m] (world frame): table tasks only (their success
    #: test, :func:`rtdom.tasks.table_tasks.success`).
    vertices_m: np.ndarray | None = None
    #: Human tasks only: the goals to reach in turn (``blocks``, ``r_m`` above are the first's).
    stages: tuple[GoalStage, ...] = ()


@dataclass(frozen=True)
class GoalStage:
    """One goal of a human task (:mod:`rtdom.tasks.human_tasks`): ``blocks`` the raw features
    of one render at the goal state, ``r_m`` (6,) the TCPs there and ``hands_m`` (2, 3) the
    human's hands [m] (base frame), ``rel_m`` (2, 3) the TCP − hand offset its test is on."""

    blocks: dict[str, np.ndarray]
    r_m: np.ndarray
    hands_m: np.ndarray
    rel_m: np.ndarray


def task_object(task: str) -> str:
    """The study object of ``task``: a catalogue task (:data:`~rtdom.tasks.catalogue.TASKS`),
    a table task (:data:`~rtdom.tasks.table_tasks.TABLE_TASKS`, the paper's benchmarks 4-6) or
    a human task (:data:`~rtdom.tasks.human_tasks.HUMAN_TASKS`, benchmarks 1-3); only the
    dictionary commands run the last two. ValueError listing all three otherwise."""
    from rtdom.tasks.human_tasks import HUMAN_TASKS
    from rtdom.tasks.table_tasks import TABLE_TASKS

    if task in TABLE_TASKS:
        return TABLE_TASKS[task].obj
    if task in HUMAN_TASKS:
        return HUMAN_TASKS[task].obj
    if task in TASKS:
        return get_task(task).obj
    raise ValueError(
        f"unknown task {task!r}; valid tasks: {', '.join(sorted(TASKS))}; "
        f"table tasks: {', '.join(sorted(TABLE_TASKS))}; "
        f"human tasks: {', '.join(sorted(HUMAN_TASKS))}"
    )


def feature_config(task: str, blocks: Sequence[str]) -> Config:
    """The config of ``task``'s world with the image features ``blocks`` (in this order)."""
    return study_config(task_object(task), {"perception": {"features": list(blocks)}})


def _table_goal_state(task: str, seed: int, blocks: Sequence[str]) -> GoalState:
    """A table task's goal (:func:`rtdom.tasks.table_tasks.goal_plan`, the scripted motion on
    a fresh world reset with ``seed``) with the features ``blocks`` of one render."""
    from rtdom.runtime.lockstep import make_lockstep
    from rtdom.tasks.table_tasks import drive, goal_plan

    waypoints, hold = goal_plan(task, seed)
    with make_lockstep(feature_config(task, blocks), seed=seed) as run:
        r0 = run.world.tcp_positions_base().reshape(6)
        drive(run.world, run.loop.kin, waypoints, hold)
        sample = run.features.capture()
        if not sample.valid:
            raise RuntimeError(f"{task} seed {seed}: goal has no valid features: {sample.reason}")
        r = run.world.tcp_positions_base().reshape(6)
        slices = run.features.features.slices
        values = {b: sample.values[slices[b]].copy() for b in blocks}
        vertices = run.world.vertex_positions()
    return GoalState(task, seed, values, r, (r - r0).reshape(2, 3), vertices)


def _human_goal_state(task: str, seed: int, blocks: Sequence[str]) -> GoalState:
    """A human task's goals on a fresh world reset with ``seed``: the grippers track each
    goal's hand-relative target for :data:`~rtdom.tasks.human_tasks.GOAL_TICKS` ticks in
    turn (:func:`~rtdom.tasks.human_tasks.track`, clipped to the envelope box), one render
    at the end of each giving its features ``blocks``."""
    from rtdom.runtime.lockstep import make_lockstep
    from rtdom.tasks import human_tasks as ht

    cfg = feature_config(task, blocks)
    box = ht.envelope_box(cfg)
    stages = []
    with make_lockstep(cfg, seed=seed) as run:
        r0 = run.world.tcp_positions_base().reshape(6)
        slices = run.features.features.slices
        for rel in ht.stage_offsets(task, seed):
            ht.track(run.world, run.loop.kin, rel, ht.GOAL_TICKS, box=box)
            sample = run.features.capture()
            if not sample.valid:
                raise RuntimeError(
                    f"{task} seed {seed}: goal has no valid features: {sample.reason}"
                )
            values = {b: sample.values[slices[b]].copy() for b in blocks}
            r = run.world.tcp_positions_base().reshape(6)
            stages.append(GoalStage(values, r, ht.hands_base(run.world), rel))
    first = stages[0]
    return GoalState(
        task, seed, first.blocks, first.r_m, (first.r_m - r0).reshape(2, 3), stages=tuple(stages)
    )


def goal_state(
    task: str,
    seed: int,
    tolerance_m: float,
    blocks: Sequence[str],
    goal_range: GoalRange | None = None,
) -> GoalState:
    """The goal of episode ``seed`` of ``task`` (module docstring) with the features
    ``blocks`` of one render; ``goal_range`` defaults to the task's. Offsets shorter than
    ``2·tolerance_m`` (6-D) are redrawn."""
    from rtdom.runtime.lockstep import make_lockstep
    from rtdom.tasks.human_tasks import HUMAN_TASKS
    from rtdom.tasks.shapes import gripper_positions, move_by_offsets
    from rtdom.tasks.table_tasks import TABLE_TASKS

    if task in TABLE_TASKS:
        return _table_goal_state(task, seed, blocks)
    if task in HUMAN_TASKS:
        return _human_goal_state(task, seed, blocks)
    gr = get_task(task).goal_range if goal_range is None else goal_range
    cfg = feature_config(task, blocks)
    with make_lockstep(cfg, seed=seed) as run:
        world, home = run.world, gripper_positions(run)
        offsets = gr.offsets(seed, home)
        for redraw in range(1, MAX_GOAL_DRAWS):
            if float(np.linalg.norm(offsets)) >= 2.0 * tolerance_m:
                break
            offsets = gr.offsets(seed, home, redraw)
        s = move_by_offsets(run, offsets)
        r = world.tcp_positions_base().reshape(6)
        slices = run.features.features.slices
        values = {b: s[slices[b]].copy() for b in blocks}
    return GoalState(task, seed, values, r, offsets)


class ScaledFeatures:
    """A :class:`~rtdom.runtime.loop_io.FeatureSource` that serves the wrapped source's
    samples with every value divided by ``scale`` (D,): the dictionary's units."""

    def __init__(self, inner: Any, scale: np.ndarray) -> None:
        from rtdom.runtime.loop_io import FeatureSample

        self.inner = inner
        self.scale = np.asarray(scale, dtype=np.float64)
        self.sample = FeatureSample(values=np.zeros(self.scale.size))
        self._seq = -2

    def latest(self) -> Any:
        s = self.inner.latest()
        if s is None:
            return None
        out = self.sample
        if s.seq != self._seq:
            self._seq = s.seq
            np.divide(s.values, self.scale, out=out.values)
            out.valid, out.reason = s.valid, s.reason
            out.seq, out.stamp_ns, out.recv_ns = s.seq, s.stamp_ns, s.recv_ns
        return out

    def wait_newer(self, seq: int, timeout_ns: int) -> Any:
        return self.latest()


class ScriptedStart(Controller):
    """``inner`` after a scripted start: for the first ``len(script)`` acting ticks the
    command is ``script[k] − r`` (``r`` the commanded TCPs the loop hands
    :meth:`set_state`, saturated to ``max_step_m``), whatever the goal; then every call is
    ``inner``'s. Goal-driven like ``inner`` (the loop's goal is set before the script runs).
    A tick without a state holds and does not advance the script."""

    name = "scripted_start"

    def __init__(self, inner: Controller, script: np.ndarray, *, max_step_m: float) -> None:
        super().__init__(inner.feature_dim, inner.action_dim, max_step_m=max_step_m)
        sc = np.asarray(script, dtype=np.float64)
        if sc.ndim != 2 or sc.shape[1] != inner.action_dim or not np.all(np.isfinite(sc)):
            raise ValueError(
                f"script: expected finite (K, {inner.action_dim}) targets, got {sc.shape}"
            )
        self.inner = inner
        self.script = sc
        self.script_ticks = 0  #: script ticks done
        self._r = StateCopy(inner.action_dim)

    @property
    def scripting(self) -> bool:
        """Whether the script still runs (the next acting tick is a script tick)."""
        return self.script_ticks < len(self.script)

    def reset(self, goal: np.ndarray | None) -> None:
        super().reset(goal)
        self.inner.reset(goal)

    def set_state(self, r: np.ndarray | None) -> None:
        self.inner.set_state(r)
        self._r.set(r)

    def act(self, s: np.ndarray, s_goal: np.ndarray | None = None) -> Action:
        if not self.scripting:
            return self.inner.act(s, s_goal)
        check_vector("s", s, self.feature_dim)
        if not self._r.known:
            return Action(np.zeros(self.action_dim), 0.0, ActionSource.HOLD)
        dr = self.script[self.script_ticks] - self._r.r
        self.script_ticks += 1
        source = ActionSource.SATURATED if saturate(dr, self.max_step_m) else ActionSource.MEAN
        return Action(dr, 0.0, source)

    def _act(self, s: np.ndarray, goal: np.ndarray, out: np.ndarray) -> tuple[float, ActionSource]:
        # Not reached (act is overridden); the inner law, for completeness of the interface.
        return self.inner._act(s, goal, out)

    def clear(self) -> None:
        self.inner.clear()

    def _learn(self, ds: np.ndarray, dr: np.ndarray) -> None:
        self.inner.learn(ds, dr)


def converged_tick(errors_m: Sequence[float], tolerance_m: float, hold: int) -> int | None:
    """The index of the first tick of the first ``hold`` consecutive errors at or below
    ``tolerance_m`` (the success test), or None."""
    run = 0
    for k, e in enumerate(errors_m):
        run = run + 1 if e <= tolerance_m else 0
        if run >= hold:
            return k - hold + 1
    return None


def run_dictionary_episode(
    task: str,
    feature: str,
    blocks: Sequence[str],
    goal: GoalState,
    Ds: np.ndarray,
    Dr: np.ndarray,
    scales: dict[str, float],
    *,
    alpha: float,
    time_limit_s: float = DEFAULT_TIME_LIMIT_S,
    tolerance_m: float = DEFAULT_TOLERANCE_M,
    hold_ticks: int = HOLD_TICKS,
) -> dict[str, Any]:
    """One closed-loop episode of the dictionary ``(Ds, Dr)`` of ``feature`` (the image
    features ``blocks``, each divided by ``scales[block]``, as the dictionary was built)
    toward ``goal`` (module docstring); a JSON-ready dict. Deterministic for its arguments."""
    from rtdom.control.dictionary import DictionaryController, VisualFeedbackDictionary
    from rtdom.runtime.goals import Goal
    from rtdom.runtime.lockstep import make_lockstep
    from rtdom.tasks.human_tasks import StageTracker, hands_base, relative_error
    from rtdom.tasks.table_tasks import start_script

    cfg = feature_config(task, blocks)
    ctrl: Controller = DictionaryController(
        VisualFeedbackDictionary(Ds, Dr),
        eta=cfg.controller.eta,
        max_step_m=cfg.controller.max_step_m,
        sparsity=alpha,
    )
    script = start_script(task, goal.seed)
    if script is not None:  # flattening: the crumpled start, made through the loop
        ctrl = ScriptedStart(ctrl, script, max_step_m=SCRIPT_STEP_M)

    def scaled(b_values: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([b_values[b] / scales[b] for b in blocks])

    stages = goal.stages
    s_goals = [scaled(st.blocks) for st in stages] if stages else [scaled(goal.blocks)]
    tracker = StageTracker(len(stages), tolerance_m, hold_ticks) if stages else None
    period_s = cfg.world.control_period_s
    max_ticks = round(time_limit_s / period_s) * max(1, len(stages))
    with make_lockstep(cfg, controller=ctrl, seed=goal.seed) as run:
        loop, world = run.loop, run.world

        def config_error() -> float:
            """The configuration error: to ``r*``, or (a human task) to the current goal's
            TCP − hand offset, the hands where they are now."""
            if tracker is None:
                return float(np.linalg.norm(world.tcp_positions_base() - goal.r_m))
            st = stages[min(tracker.current, len(stages) - 1)]
            return relative_error(world.tcp_positions_base(), hands_base(world), st.rel_m)

        scale = np.empty(run.features.features.dim)
        for b in blocks:
            scale[run.features.features.slices[b]] = scales[b]
        loop.features = ScaledFeatures(run.features, scale)
        if isinstance(ctrl, ScriptedStart):
            # The script ignores the goal, but the loop acts only toward one; flattening's
            # s* is the reset's own flat cloth, which the goal manager would find reached on
            # the first tick, so the script runs toward s* shifted by one unit.
            reason = loop.set_goal(Goal.single(s_goals[0] + 1.0, NEVER_REACHED, math.inf))
            if reason is not None:
                raise RuntimeError(f"goal refused: {reason}")
            for _ in range(len(ctrl.script)):
                run.step()
            if ctrl.scripting:
                raise RuntimeError(
                    f"{task} seed {goal.seed}: the scripted start did not run "
                    f"({ctrl.script_ticks} of {len(ctrl.script)} ticks)"
                )
        reason = loop.set_goal(Goal.single(s_goals[0], NEVER_REACHED, timeout_s=math.inf))
        if reason is not None:
            raise RuntimeError(f"goal refused: {reason}")
        start_config_error = config_error()
        s0 = loop.features.latest()
        start_feature_error = float(np.linalg.norm(s0.values - s_goals[0]))
        errors: list[float] = []
        feat_err = math.nan
        at = None
        for _ in range(max_ticks):
            run.step()
            errors.append(config_error())
            feat_err = float(loop.out.feature_error)
            if tracker is not None:  # a goal sequence: the next goal once this one held
                if tracker.update(errors[-1]):
                    if tracker.done:
                        at = tracker.met_at[-1]
                        break
                    g = Goal.single(s_goals[tracker.current], NEVER_REACHED, timeout_s=math.inf)
                    reason = loop.set_goal(g)
                    if reason is not None:
                        raise RuntimeError(f"goal refused: {reason}")
                continue
            last = errors[-hold_ticks:]
            if len(last) == hold_ticks and converged_tick(last, tolerance_m, hold_ticks) == 0:
                at = len(errors) - hold_ticks  # the first tick of the run that held
                break
        ik_failures = loop.ik_failures
        task_success = None if tracker is None else tracker.done
        vertex_rms = math.nan
        if goal.vertices_m is not None:  # a table task: its own test on the cloth at the end
            from rtdom.tasks.table_tasks import ClothGoal, success

            cloth_goal = ClothGoal(task, goal.seed, goal.vertices_m, goal.r_m, [])
            task_success = success(task, run.world.vertex_positions(), cloth_goal)
            vertex_rms = float(
                np.sqrt(np.mean(np.sum((run.world.vertex_positions() - goal.vertices_m) ** 2, 1)))
            )
    return {
        "task": task,
        "feature": feature,
        "seed": goal.seed,
        "converged": at is not None,
        "time_s": (at + 1) * period_s if at is not None else None,
        "ticks": len(errors),
        "start_config_error_mm": start_config_error * 1e3,
        "final_config_error_mm": errors[-1] * 1e3 if errors else math.nan,
        "min_config_error_mm": min(errors) * 1e3 if errors else math.nan,
        "start_feature_error": start_feature_error,
        "final_feature_error": feat_err,
        "ik_failures": ik_failures,
        "task_success": task_success,
        "final_vertex_rms_mm": vertex_rms * 1e3 if goal.vertices_m is not None else None,
        # Human tasks: goals of the sequence met, and when each hold began [s].
        "stages": len(stages),
        "stages_met": tracker.met if tracker is not None else None,
        "stage_met_at_s": [(k + 1) * period_s for k in tracker.met_at] if tracker else None,
        "offsets_m": np.round(goal.offsets_m, 5).tolist(),
        "config_errors_mm": [round(e * 1e3, 2) for e in errors],
    }


def summarise_episodes(episodes: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Success rate, median time to converge (converged episodes), median final
    configuration and feature errors, and the seeds that failed, over one feature's episodes."""
    n = len(episodes)
    ok = [e for e in episodes if e["converged"]]
    times = [e["time_s"] for e in ok]
    finals = [e["final_config_error_mm"] for e in episodes]
    return {
        "episodes": n,
        "converged": len(ok),
        "success": len(ok) / n if n else math.nan,
        "time_p50_s": float(np.median(times)) if times else math.nan,
        "final_config_error_p50_mm": float(np.median(finals)) if finals else math.nan,
        "final_config_error_max_mm": float(max(finals)) if finals else math.nan,
        "start_config_error_p50_mm": float(
            np.median([e["start_config_error_mm"] for e in episodes])
        )
        if episodes
        else math.nan,
        "final_feature_error_p50": float(np.median([e["final_feature_error"] for e in episodes]))
        if episodes
        else math.nan,
        "ik_failures": sum(e["ik_failures"] for e in episodes),
        "failed_seeds": [e["seed"] for e in episodes if not e["converged"]],
        # Table tasks: episodes whose cloth passed the task's own success test at the end;
        # human tasks: episodes that met every goal of the sequence (= converged).
        "task_successes": sum(bool(e.get("task_success")) for e in episodes),
        # Human tasks: goals met over all episodes (a sequence's partial progress).
        "stages_met": sum(e.get("stages_met") or 0 for e in episodes),
        "stages": sum(e.get("stages") or 0 for e in episodes),
    }
