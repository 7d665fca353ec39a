"""Imitation learning (DAgger) of the random-forest controller on the simulated cloth.

Paper, Algorithm "Training DOM-controller using imitation learning algorithm" and section
"Random forest-based DOM controller": the robot holds cloth corners v0, v1, the scripted
human moves v2, v3, and the expert of :mod:`rtdom.tasks.cloth_tasks` knows the hands; the
robot sees only the rendered camera frame (640 × 480 RGB-D → 768-D HOW feature).

The loop (Ross, Gordon & Bagnell 2011, "DAgger")
------------------------------------------------
For iterations ``i = 1 … N``:

1. **Roll out** the mixed policy ``π_i = β_i π* + (1 − β_i) π̂_{i−1}`` for ``samples``
   samples. Following Ross 2011 (section 3, "β_i = p^{i−1}") the mixing is stochastic and
   per sample: the executed action is the expert's with probability ``β_i = p^{i−1}``,
   ``p = 0.8`` (the paper's "fraction term used in IL algorithm"), else the current forest's.
   So iteration 1 is pure expert (there is no forest yet), iteration 2 executes the expert
   80 % of the time, iteration 3 64 %.
2. **Label** every visited frame with the expert's action ``r*`` (whatever was executed).
3. **Aggregate** the new samples with all earlier ones and **retrain** the forest
   (:func:`rtdom.control.forest.train_forest`: mean-shift labels, trees, L-BFGS-B leaves).

One sample: render the frame and extract HOW through the perception process's pipeline
(:class:`~rtdom.perception.pipeline.FramePipeline`: the state ``s``), read the human's hands and
compute ``r*`` (the label), choose the executed action, then move: clamp the two TCP
targets into the reachable region, IK each arm (orientation held at the home TCP
orientation), interpolate the joint targets linearly over ``move_ticks`` control periods and
hold them for the rest of ``ticks_per_sample`` periods (default 10 periods = 0.33 s at
30 Hz) while the human keeps moving. "Settled enough" is this fixed, bounded budget rather
than a speed threshold: the human never stops for long (dwell ~1 s), so the cloth is never
at rest; the fastest cloth vertex speed at each capture is measured and logged
(``vertex_speed_p50_m_s``) so a reader can see how quasi-static the frames were. Episodes
of ``episode_samples`` samples start from :meth:`World.reset` with a fresh seed (a new human
trajectory), so the data cover many hand paths.

Geometry and what the robot cannot do
-------------------------------------
Actions ``r = [v0; v1]`` are the left and right TCP positions in the **robot base frame**
[m] (world minus ``T_world_base``'s translation; the scene's base is not rotated). Targets
outside :data:`REACH_BOX_M` are clamped into it, and each arm is kept on its own side of the
body (left ``y ≥ +0.02 m``, right ``y ≤ −0.02 m``): the simulated arms are visual only and
would pass through each other, a real YuMi would collide. The **twisted** task asks for
exactly that (v0 at the right hand's side, v1 at the left's): its ``r*`` is recorded as the
label unchanged, but the robot executes the side-clamped configuration, and the count of
clamped samples and IK failures is logged per iteration. (The crossed targets are also out
of reach for the arms with the gripper pointing down: IK misses them by ~18 mm.)

Action error
------------
Three readings of the action error (the norm ratio ``relative_action_error``, the target;
the paper's Eq. ``err`` as written, in both readings of its ``|r*|``; the squared ratio),
each beside two yardsticks on the same problems (the constant predictor: the training set's
mean action; the expert one sample late), all defined in :mod:`rtdom.tasks.action_error`.
During training the error of iteration ``i`` is the *on-policy* error of ``π̂_{i−1}`` on the
frames collected in iteration ``i`` (before retraining; none for iteration 1), plus the fit
on the aggregated data after retraining.

Evaluation (:func:`evaluate`): ``problems`` held-out runs from seeds that training never
uses (a different :class:`numpy.random.SeedSequence` key); in each the forest drives the
robot closed loop (no expert) while the human moves the hands to 10 random targets, and the
error is taken at every sample of the run.

Measured (2-core machine, software GL, seed 0, 640 × 480, 10 held-out problems, 933
frames): 49–54 ms per sample (≈ 35 ms physics for 10 periods, 5 ms render, 4 ms HOW, IK).
"bent": 3 iterations × 500 samples 4.50 % (94 s of training), 5 iterations 4.32 % (36.6 mm,
215 s), 20 iterations 3.86 % (32.7 mm, 58 % of the actions' spread; 41 min, the forest
retraining dominates late iterations). The paper reports 0.4954 %. Over the 20 iterations
the on-policy error falls from 5.04 % to ~4.1 % and flattens while the leaf count grows
linearly (3,321 → 32,156) and the training-frame fit is 0.013 %: the forest memorises the
visited states. What limits it is the forest's piecewise-constant partition, not the
feature: ``tools/forest_oracle.py --task bent --episodes 16 --test-episodes 4 --how`` (pure
expert, 1,600 training and 400 test frames) printed 30.2 mm (3.59 %) for this forest on HOW
and 10.2 mm (1.21 %) for a *linear* least-squares map from the same standardised HOW, so the
feature carries the hands' positions to about a centimetre; a 100-tree regressor given the
hands' exact positions instead of any image is still 22.9 mm off (2.73 %; 21 mm with 36
training episodes). A piecewise-constant predictor of the expert, a smooth function of the
6-D hand state, needs far denser coverage than DAgger's budget gives. For scale, the expert's
own action moves 9.3 mm (1.10 %) from one sample to the next on those test episodes and 9.8 mm
(1.15 %) on the evaluation problems (``expert_lag`` of :class:`EvalResult`): 0.5 % asks for
the configuration to about 4 mm, less than half of that. Nor is the error a matter of
the hands moving: over the samples at rest (``at_rest`` of :class:`EvalResult`, 218 of the 933)
the 20-iteration forest is 3.90 % (33.1 mm) off, as over all. A variant that predicted the
displacement ``r* − r`` (added to the robot's configuration) was tried and not kept: open
loop on expert frames it was 9.9 mm off, but in DAgger its on-policy error grew from 1.56 % to
3.83 % over 5 iterations as it acted more often (an integrator with no absolute anchor
drifts), 8.94 % held out. The leaf count settles only when the mean-shift labels stop
multiplying (``labels`` in the table): with ``--bandwidth 0.03`` the labels hold at 51–64 but
the leaves still grow (688 → 9,787 over 10 iterations, 4.90 % held out); with 0.05 mean shift
merges everything into one class from iteration 4 and the forest is 10 one-leaf trees (7.22 %,
the mean action). 100 trees instead of 10: 28.2 mm instead of 30.2 mm on the frames above.
The 3-task forest (``--task all``, 5
iterations × 1500 samples) is within 0.95–1.05× of the single-task errors.

Since issue 13 the default policy form is a ridge map HOW → r* fitted on the aggregated data
each iteration (:data:`DAGGER_POLICY`, ``ForestTrainParams.policy``): 2.11 % (17.9 mm) on the
same bent problems after 5 iterations, against the paper's forest's 4.22 %; the paper's
forest is ``--policy forest``, and a forest on the map's residual (``ridge+forest``) was
2.95 %. The figures above are the paper's forest.

Parallel runs
-------------
Off-line (not in the control loop). An iteration's episodes are independent jobs, and so
are the evaluation's problems: they run on :class:`rtdom.tasks.pool.WorkerPool`, the pool of
``rtdom eval control`` (``--workers N`` local processes, default 2; ``--ray ADDRESS``).
Each episode depends on its job alone: its world seed, its own generator for the β draws
(keyed by run seed, iteration and episode) and for IK's restarts (the episode's seed), so
the same seed gives the same model file in one process, in a local pool or on Ray (a test
compares the two files' arrays and metadata). The forest is retrained in the main process
between iterations (with local workers its trees grow on that many cores); the wall times
(``sample_ms_p50``, ``train_s``) are printed but kept out of the model file. Before issue 13
one β generator ran through all episodes of a run, so a model trained now differs from one
of the same seed trained before (the figures above are from that code). Each worker keeps
one MuJoCo world and renderer for all its jobs (:func:`close_worker_sampler` ends it).
Entry points :func:`main_train` (``rtdom train forest``) and :func:`main_eval`
(``rtdom eval forest``).

Length: over 500 lines: the DAgger loop, its sampler, the evaluation on held-out problems
and their two command lines (``rtdom train forest``, ``rtdom eval forest``) read the same
parameters and results; the command lines are the seam if it grows.
"""

from __future__ import annotations

import argparse
import math
import pickle
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any, TextIO

import numpy as np

from rtdom.config import Config
from rtdom.config import load as load_config
from rtdom.control.forest import (
    MULTITASK_ROWS,
    POLICY_FORMS,
    ForestModel,
    ForestTrainParams,
    PolicyForm,
    own_row_mask,
    refit_leaves,
    train_forest,
)
from rtdom.hal.world import World
from rtdom.motion.description import ARMS
from rtdom.motion.kinematics import YumiKinematics
from rtdom.perception.pipeline import Frame, FramePipeline
from rtdom.perception.spec import FeatureSet, build_feature_set
from rtdom.schema import param
from rtdom.tasks.action_error import READINGS, action_errors, constant_errors, readings_table
from rtdom.tasks.cloth_tasks import ClothTask, expert_action, get_task, task_names
from rtdom.tasks.pool import WorkerPool, check_ray, check_workers
from rtdom.world.config import WorldConfig

__all__ = [
    "DAGGER_BANDWIDTH_M",
    "DAGGER_POLICY",
    "PAPER_MIXING",
    "PAPER_SAMPLES_PER_ITERATION",
    "REACH_BOX_M",
    "ClothSampler",
    "DaggerParams",
    "DaggerResult",
    "EvalResult",
    "ExecInfo",
    "PerceptionRefused",
    "action_errors",
    "problem_world_seed",
    "check_cloth_config",
    "close_worker_sampler",
    "default_config",
    "evaluate",
    "main_eval",
    "main_train",
    "run_dagger",
]

#: Paper, Table "Meta-parameters used for training": fraction term of the IL algorithm.
PAPER_MIXING = 0.8
#: Paper, same table: training data collected in each IL iteration.
PAPER_SAMPLES_PER_ITERATION = 500
#: Reachable TCP box in the robot base frame, rows x, y, z: (low, high) [m]. The y rows are
#: per arm (left, right) and keep each arm on its own side of the body. Found with
#: :class:`YumiKinematics` holding the home (pointing-down) orientation: (0.575, 0.15, 0.2)
#: converges, (0.65, 0.1, 0.4) and the crossed (0.575, −0.15, 0.2) for the left arm do not.
REACH_BOX_M: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    "left": ((0.25, 0.60), (0.02, 0.40), (0.05, 0.35)),
    "right": ((0.25, 0.60), (-0.40, -0.02), (0.05, 0.35)),
}
#: Mean-shift bandwidth on the 6-D actions [m]. Not in the paper. The data-estimated
#: bandwidth (forest default) collapses to a handful of classes here: on 500 expert samples
#: of "bent" it gave 10 labels and a held-out error of 195 % of the actions' spread (worse
#: than predicting the mean), and after two DAgger iterations only 2 labels; a fixed 1 cm
#: gave 226 labels and 77 % (0.5 cm: 79 %, 2 cm: 92 %, 4 cm: 173 %). Measured on held-out
#: episodes, seed 0.
DAGGER_BANDWIDTH_M = 0.01
#: Policy form DAgger trains by default (``ForestTrainParams.policy``; issue 13). Measured on
#: "bent" (5 iterations, seed 0; 10 held-out problems, evaluation seed 0): the paper's
#: forest 4.22 % (35.7 mm), the ridge map with a forest on its residual 2.95 % (24.9 mm),
#: the ridge map alone 2.11 % (17.9 mm). The forest on the residual adds error: with 1 cm
#: mean-shift bandwidth the residuals give 1-13 labels, and leaves fitted to the map's
#: in-sample residual do not carry over to new frames. ``--policy forest`` trains the
#: paper's controller.
DAGGER_POLICY: PolicyForm = "ridge"
#: Human moves per evaluation problem (paper: "we move the hands to 10 random targets").
EVAL_TARGETS = 10
#: Cap on the samples of one evaluation problem (a human that stalls must not hang it).
_EVAL_MAX_SAMPLES = 600
#: Per-iteration figures that are wall times: printed and returned, not stored in the model
#: (a model file depends only on its seed and parameters).
_TIMING_KEYS = ("sample_ms_p50", "train_s")
#: Samples per DAgger episode (:attr:`DaggerParams.episode_samples`).
DAGGER_EPISODE_SAMPLES = 50

#: SeedSequence keys separating training episodes from evaluation problems.
_TRAIN_KEY = 0
_EVAL_KEY = 1


def default_config() -> Config:
    """The world of the paper's random-forest experiments, every other section the default.

    That world (13 × 15 cloth, the scripted human moving v2, v3 at < 0.1 m/s, ‖v2 − v3‖ ≤
    0.3 m) is what the ``[world]`` section's own defaults are (:class:`WorldConfig`), so they
    are its one source; ``configs/cloth.toml`` and ``configs/forest_bent.toml`` spell the same
    values out for a reader, and tests check that they agree.
    """
    return Config(world=WorldConfig())


def _world_seed(seed: int, key: int, a: int, b: int) -> int:
    """A world seed from (run seed, purpose key, index, index); disjoint streams per key."""
    return int(np.random.SeedSequence([seed, key, a, b]).generate_state(1)[0])


def problem_world_seed(seed: int, problem: int) -> int:
    """World seed of held-out problem ``problem`` of seed ``seed``: the evaluation's stream
    (``rtdom eval forest --seed seed``), disjoint from DAgger's training episodes (another
    :class:`numpy.random.SeedSequence` key)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed: must be an integer >= 0 (got {seed!r})")
    if isinstance(problem, bool) or not isinstance(problem, int) or problem < 0:
        raise ValueError(f"problem: must be an integer >= 0 (got {problem!r})")
    return _world_seed(seed, _EVAL_KEY, problem, 0)


class PerceptionRefused(RuntimeError):
    """Perception refused the frames an episode or problem needed (one line for the user:
    typically a camera too small or a world that hides the cloth's markers)."""


@dataclass(frozen=True)
class DaggerParams:
    """DAgger and sampling parameters (paper values where the paper gives them)."""

    iterations: int = param(3, "IL iterations (outer loop)", ge=1, le=1000)
    samples: int = param(PAPER_SAMPLES_PER_ITERATION, "samples collected per iteration", ge=2)
    mixing: float = param(
        PAPER_MIXING, "p of β_i = p^(i-1): probability of executing the expert", ge=0.0, le=1.0
    )
    ticks_per_sample: int = param(10, "control periods stepped per sample (30 Hz)", ge=1)
    move_ticks: int = param(6, "periods over which the joint targets are interpolated", ge=1)
    #: 50, not 100 (issue 13, session 9): an iteration of the paper's 500 samples is then 10
    #: episodes, which two workers share 5 + 5 (with 100 they ran 3 + 2, at most 1.67x). On
    #: bent (5 iterations, evaluation seed 7, a tuning seed) the two lengths scored 2.28 /
    #: 2.09 % (training seed 0), 2.15 / 2.13 % (seed 1) and, at 10 iterations, 1.99 / 1.96 %:
    #: within the spread between training seeds.
    episode_samples: int = param(
        DAGGER_EPISODE_SAMPLES, "samples per episode (world reset, new seed)", ge=1
    )
    seed: int = param(0, "run seed: episodes, mixing draws and the forest", ge=0)
    precluded: bool = param(
        False,
        "the paper's precluded variant: grow the forest in the first iteration only, then "
        "re-learn just its leaf actions and confidences on the aggregated data (paper's "
        "forest form only)",
    )
    #: The forest's parameters; the mean-shift bandwidth is fixed at 1 cm (:data:`DAGGER_BANDWIDTH_M`)
    #: and the policy form is :data:`DAGGER_POLICY`.
    forest: ForestTrainParams = field(
        default_factory=lambda: ForestTrainParams(
            bandwidth=DAGGER_BANDWIDTH_M, policy=DAGGER_POLICY
        )
    )

    def validate(self) -> None:
        """Raise ``ValueError("field: message")`` for a value outside its documented range
        (direct construction bypasses :func:`rtdom.schema.build`'s range checks)."""
        for name, lo in (
            ("iterations", 1),
            ("samples", 2),
            ("ticks_per_sample", 1),
            ("move_ticks", 1),
            ("episode_samples", 1),
            ("seed", 0),
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"{name}: must be an integer >= {lo} (got {v!r})")
        if not 0.0 <= self.mixing <= 1.0:
            raise ValueError(f"mixing: must be in [0, 1] (got {self.mixing})")
        if self.move_ticks > self.ticks_per_sample:
            raise ValueError("move_ticks: must be <= ticks_per_sample")
        if self.precluded and self.forest.policy != "forest":
            raise ValueError(
                f"precluded: the precluded variant is the paper's forest only (policy "
                f"'forest', got {self.forest.policy!r}; add --policy forest)"
            )


@dataclass
class ExecInfo:
    """What happened to one executed action: clamped (any coordinate moved into
    :data:`REACH_BOX_M`), crossed (an arm asked for the other arm's side), and IK converged
    for both arms."""

    clamped: bool
    crossed: bool
    ik_ok: bool


def check_cloth_config(cfg: Config) -> None:
    """Raise ``ValueError`` unless ``cfg``'s world is the cloth held by the scripted human."""
    if cfg.world.object != "cloth" or not cfg.world.human.enabled:
        raise ValueError(
            "cfg: the cloth tasks need world.object = 'cloth' with world.human.enabled"
        )


class ClothSampler:
    """The cloth world as a DAgger environment: observe (HOW of the rendered frame), the
    expert's label, execute an action (clamp → IK → interpolated joint targets → step).

    ``cfg``: the config (world section: the cloth with the human). Actions and labels are in
    the robot base frame [m], ``[v0 (left TCP); v1 (right TCP)]``. Single-threaded.
    """

    def __init__(
        self, cfg: Config, task: ClothTask, *, ticks_per_sample: int = 10, move_ticks: int = 6
    ) -> None:
        check_cloth_config(cfg)
        if not 1 <= move_ticks <= ticks_per_sample:
            raise ValueError("move_ticks: must be in [1, ticks_per_sample]")
        self.cfg = cfg
        self.task = task
        self.ticks_per_sample = int(ticks_per_sample)
        self.move_ticks = int(move_ticks)
        self.world = World(cfg.world)
        self.kin = YumiKinematics(cfg.ik)
        self.features: FeatureSet = build_feature_set(cfg.perception, specs=["how"])
        # The perception process's pipeline, so the forest learns from the vector the
        # daemon will feed it (HOW only: no markers, so no marker radius).
        self.pipeline = FramePipeline(
            cfg.perception, self.world.T_world_base, features=self.features
        )
        if not np.allclose(self.world.T_world_base[:3, :3], np.eye(3)):
            raise ValueError("cfg: the robot base must not be rotated in the world")
        self._R_home = {arm: self.world.tcp_pose(arm)[:3, :3].copy() for arm in ARMS}
        w, h = self.world.camera_resolution
        self._rgb = np.empty((h, w, 3), dtype=np.uint8)
        self._depth = np.empty((h, w), dtype=np.float32)
        self._intrinsics = self.world.camera_intrinsics
        self._T_world_camera = self.world.T_world_camera
        self._lo = {a: np.array([r[0] for r in REACH_BOX_M[a]]) for a in ARMS}
        self._hi = {a: np.array([r[1] for r in REACH_BOX_M[a]]) for a in ARMS}
        self._prev_vertices = self.world.vertex_positions()
        self._ik_rng = np.random.default_rng(0)

    def close(self) -> None:
        self.world.close()

    def reset(self, seed: int) -> None:
        """New episode: arms home, cloth settled, human at rest with a new trajectory."""
        self.world.reset(seed)
        self._prev_vertices = self.world.vertex_positions()
        # IK's restart draws come from the episode's seed, not from a generator that lives
        # across episodes: an episode then moves the same in any process, after any other.
        self._ik_rng = np.random.default_rng(seed)

    def observe(self) -> np.ndarray | None:
        """The HOW feature of the current frame (D,), or None when perception refused it."""
        rgb, depth = self.world.render_rgbd(self._rgb, self._depth)
        frame = Frame(rgb, depth, self._intrinsics, self._T_world_camera, 0, 0)
        r = self.pipeline.process(frame)
        return r.values if r.valid else None

    def hands_base(self) -> np.ndarray:
        """The human's hands (rows v2, v3), robot base frame [m]."""
        hp = self.world.human_positions()
        if hp is None:
            raise RuntimeError("the world has no human")
        return self.world.to_base(hp)

    def expert(self) -> np.ndarray:
        """The expert's ``r*`` (6,) for the current hands, robot base frame [m]."""
        v = self.hands_base()
        return expert_action(self.task, v[0], v[1])

    def experts(self, tasks: Sequence[ClothTask]) -> np.ndarray:
        """Every task's ``r*`` for the current hands, ``(len(tasks), 6)``, base frame [m]
        (the multi-task labels: the expert depends only on the hands)."""
        v = self.hands_base()
        return np.stack([expert_action(t, v[0], v[1]) for t in tasks])

    def robot_r(self) -> np.ndarray:
        """Current ``r = [left TCP; right TCP]`` (6,), robot base frame [m]."""
        return self.world.tcp_positions_base()

    def vertex_speed_m_s(self) -> float:
        """Fastest cloth vertex over the last sample [m/s] (displacement / sample time)."""
        v = self.world.vertex_positions()
        dt = self.ticks_per_sample / self.cfg.world.control_rate_hz
        speed = float(np.max(np.linalg.norm(v - self._prev_vertices, axis=1))) / dt
        self._prev_vertices = v
        return speed

    def execute(self, r_base: np.ndarray) -> ExecInfo:
        """Move the TCPs toward ``r_base`` (6,) [m] and step ``ticks_per_sample`` periods."""
        r = np.asarray(r_base, dtype=np.float64)
        if r.shape != (6,) or not np.all(np.isfinite(r)):
            raise ValueError(f"r_base: expected 6 finite numbers [m], got {r!r}")
        clamped = crossed = False
        ik_ok = True
        q_from: dict[str, np.ndarray] = {}
        q_to: dict[str, np.ndarray] = {}
        for i, arm in enumerate(ARMS):
            p = r[3 * i : 3 * i + 3]
            side = 1.0 if arm == "left" else -1.0
            crossed |= bool(side * p[1] < 0.0)
            pc = np.clip(p, self._lo[arm], self._hi[arm])
            clamped |= bool(np.any(pc != p))
            q_from[arm] = self.world.joint_targets(arm)
            res = self.kin.ik(
                arm, pc, self.world.joint_state(arm)[0], self._R_home[arm], rng=self._ik_rng
            )
            ik_ok &= res.converged
            q_to[arm] = res.q_rad
        for k in range(self.ticks_per_sample):
            s = min(1.0, (k + 1) / self.move_ticks)
            for arm in ARMS:
                self.world.set_joint_targets(arm, q_from[arm] + s * (q_to[arm] - q_from[arm]))
            self.world.step()
        return ExecInfo(clamped=clamped, crossed=crossed, ik_ok=ik_ok)


class _Progress:
    """One stderr line per iteration, rewritten in place: ``label [####....] k/n t s``."""

    def __init__(self, label: str, total: int, stream: TextIO | None) -> None:
        self.label, self.total, self.stream = label, total, stream
        self.t0 = time.perf_counter()
        self.every = max(1, total // 50)

    def update(self, k: int) -> None:
        if self.stream is None or (k % self.every and k != self.total):
            return
        n = 30
        done = int(n * k / self.total)
        dt = time.perf_counter() - self.t0
        self.stream.write(
            f"\r{self.label} [{'#' * done}{'.' * (n - done)}] {k}/{self.total} {dt:.1f} s"
        )
        if k == self.total:
            self.stream.write("\n")
        self.stream.flush()


@dataclass
class _Batch:
    S: list[np.ndarray] = field(default_factory=list)
    Y: list[np.ndarray] = field(default_factory=list)  # (T, 6): every task's r*
    P: list[np.ndarray] = field(default_factory=list)  # π̂(s) for the episode's task
    Y_exec: list[np.ndarray] = field(default_factory=list)  # r* of the episode's task, with P
    K: list[int] = field(default_factory=list)  # the episode's task index, per sample
    expert_steps: int = 0
    clamped: int = 0
    crossed: int = 0
    ik_failed: int = 0
    invalid: int = 0
    resets: int = 0
    speeds: list[float] = field(default_factory=list)
    sample_s: list[float] = field(default_factory=list)

    def extend(self, other: _Batch) -> None:
        """Append ``other``'s samples and add its counts (batches merge in episode order)."""
        for name in ("S", "Y", "P", "Y_exec", "K", "speeds", "sample_s"):
            getattr(self, name).extend(getattr(other, name))
        for name in ("expert_steps", "clamped", "crossed", "ik_failed", "invalid", "resets"):
            setattr(self, name, getattr(self, name) + getattr(other, name))


@dataclass(frozen=True)
class _EpisodeJob:
    """One DAgger rollout episode, everything it depends on (a pool job: it is pickled to
    the worker). Episode ``episode`` of iteration ``iteration`` of run ``run_seed`` runs task
    ``task_index`` of ``tasks`` for ``samples`` valid samples under the β-mixed policy."""

    cfg: Config
    tasks: tuple[str, ...]
    task_index: int
    model: ForestModel | None
    beta: float
    samples: int
    run_seed: int
    iteration: int
    episode: int
    ticks_per_sample: int
    move_ticks: int


#: The worker process's sampler, built by its first job and reused by the next ones with
#: the same world (building the MuJoCo world and its renderer takes about a second; an
#: episode resets it). One entry: ``(key, sampler)``.
_WORKER_SAMPLER: tuple[bytes, ClothSampler] | None = None


def _sampler_for(
    cfg: Config, task: ClothTask, ticks_per_sample: int, move_ticks: int
) -> ClothSampler:
    """This process's cached :class:`ClothSampler` for the world of ``cfg`` (built on first
    use or when the world differs from the cached one's)."""
    global _WORKER_SAMPLER
    key = pickle.dumps((cfg, ticks_per_sample, move_ticks))
    if _WORKER_SAMPLER is not None and _WORKER_SAMPLER[0] == key:
        _WORKER_SAMPLER[1].task = task
        return _WORKER_SAMPLER[1]
    close_worker_sampler()
    sampler = ClothSampler(cfg, task, ticks_per_sample=ticks_per_sample, move_ticks=move_ticks)
    _WORKER_SAMPLER = (key, sampler)
    return sampler


def close_worker_sampler() -> None:
    """Close this process's cached sampler, if any (the in-process backend's cleanup)."""
    global _WORKER_SAMPLER
    if _WORKER_SAMPLER is not None:
        _WORKER_SAMPLER[1].close()
        _WORKER_SAMPLER = None


def _run_episode(job: _EpisodeJob) -> _Batch:
    """Roll out one episode (:class:`_EpisodeJob`) and return its samples.

    Deterministic in the job alone, whichever process runs it and whatever it ran before:
    the world is reset from the episode's seed, the mixing draws come from the episode's own
    generator, and the sampler carries no state across a reset. A world that blows up
    (non-finite) is reset from the episode's next restart seed and the episode goes on.
    Every sample is labelled with all the job's tasks' experts.
    """
    ts = tuple(get_task(n) for n in job.tasks)
    sampler = _sampler_for(job.cfg, ts[job.task_index], job.ticks_per_sample, job.move_ticks)
    rng = np.random.default_rng(
        np.random.SeedSequence([job.run_seed, _TRAIN_KEY, 99, job.iteration, job.episode])
    )
    b = _Batch()
    restarts = 0
    sampler.reset(_world_seed(job.run_seed, _TRAIN_KEY, job.iteration, job.episode))
    b.resets = 1
    attempts = 0
    while len(b.S) < job.samples:
        attempts += 1
        if attempts > 4 * job.samples + 10:
            raise PerceptionRefused(
                f"perception refused {b.invalid} frames; collected {len(b.S)} of "
                f"{job.samples} samples (is the camera large enough? --width/--height)"
            )
        if not sampler.world.is_finite():
            restarts += 1
            seq = [job.run_seed, _TRAIN_KEY, job.iteration, job.episode, restarts]
            sampler.reset(int(np.random.SeedSequence(seq).generate_state(1)[0]))
            b.resets += 1
        t0 = time.perf_counter()
        s = sampler.observe()
        labels = sampler.experts(ts)
        r_star = labels[job.task_index]
        if s is None:
            # No state to label or to act on: let the expert move (keeps the episode going)
            # and count the frame; it is not a sample.
            b.invalid += 1
            sampler.execute(r_star)
            continue
        pred = job.model.predict(s, task=job.task_index) if job.model is not None else None
        use_expert = pred is None or bool(rng.random() < job.beta)
        action = r_star if use_expert or pred is None else pred
        info = sampler.execute(action)
        b.S.append(s.copy())
        b.Y.append(labels)
        b.K.append(job.task_index)
        if pred is not None:
            b.P.append(pred.copy())
            b.Y_exec.append(r_star)
        b.expert_steps += int(use_expert)
        b.clamped += int(info.clamped)
        b.crossed += int(info.crossed)
        b.ik_failed += int(not info.ik_ok)
        b.speeds.append(sampler.vertex_speed_m_s())
        b.sample_s.append(time.perf_counter() - t0)
    return b


def _episode_jobs(
    cfg: Config, ts: Sequence[ClothTask], params: DaggerParams, i: int, model: ForestModel | None
) -> list[_EpisodeJob]:
    """Iteration ``i``'s episodes: ``E = ⌈samples / episode_samples⌉`` of ``episode_samples``
    samples (the last one the remainder); episode ``e`` runs task ``(e + i·E) mod T``."""
    n_ep = math.ceil(params.samples / params.episode_samples)
    return [
        _EpisodeJob(
            cfg=cfg,
            tasks=tuple(t.name for t in ts),
            task_index=(e + i * n_ep) % len(ts),
            model=model,
            beta=params.mixing**i,
            samples=min(params.episode_samples, params.samples - e * params.episode_samples),
            run_seed=params.seed,
            iteration=i,
            episode=e,
            ticks_per_sample=params.ticks_per_sample,
            move_ticks=params.move_ticks,
        )
        for e in range(n_ep)
    ]


@dataclass
class DaggerResult:
    """The trained model and one metrics dict per iteration (also in ``model.meta``, less the
    wall times :data:`_TIMING_KEYS`)."""

    model: ForestModel
    iterations: list[dict[str, Any]]


def _as_tasks(task: ClothTask | str | Sequence[ClothTask | str]) -> tuple[ClothTask, ...]:
    items = [task] if isinstance(task, str | ClothTask) else list(task)
    ts = tuple(get_task(t) if isinstance(t, str) else t for t in items)
    if not ts or len({t.name for t in ts}) != len(ts):
        raise ValueError(f"task: need one or more distinct tasks (got {[t.name for t in ts]})")
    return ts


def run_dagger(
    cfg: Config,
    task: ClothTask | str | Sequence[ClothTask | str],
    params: DaggerParams,
    *,
    progress: TextIO | None = sys.stderr,
    workers: int = 1,
    ray_address: str | None = None,
) -> DaggerResult:
    """Train the forest for ``task`` by DAgger (module docstring); returns the last model.

    ``workers`` / ``ray_address``: where the rollout episodes run
    (:class:`~rtdom.tasks.pool.WorkerPool`: in this process, ``workers`` local processes, or
    a Ray cluster); with local workers the forest's trees are also grown on ``workers``
    cores. The model is the same for the same ``params`` whatever the backend.

    ``task`` may be several tasks: the paper's joint multi-task controller, one forest with
    an action per task on every leaf. Episodes then rotate through the tasks (episode ``e``
    of iteration ``i`` runs task ``(e + i·E) mod T``, ``E`` episodes per iteration, so
    each task gets about ``1/T`` of the samples), every frame is labelled with all ``T``
    experts (they depend only on the hands), and the per-iteration errors are the mean over
    the tasks (on-policy: of the task each episode ran).

    The model's ``meta`` holds the task(s), the features (``"how"``), the seed, the camera
    resolution, the DAgger parameters and ``dagger_iterations`` (per-iteration metrics).
    """
    ts = _as_tasks(task)
    params.validate()
    check_cloth_config(cfg)
    S_all: list[np.ndarray] = []
    Y_all: list[np.ndarray] = []
    K_all: list[int] = []
    history: list[dict[str, Any]] = []
    model: ForestModel | None = None
    cam = cfg.world.camera
    with WorkerPool(workers, ray_address) as pool:
        try:
            for i in range(params.iterations):
                beta = params.mixing**i
                bar = _Progress(f"iteration {i + 1}/{params.iterations}", params.samples, progress)
                b = _Batch()
                for ep in pool.map(_run_episode, _episode_jobs(cfg, ts, params, i, model)):
                    b.extend(ep)
                    bar.update(len(b.S))
                row: dict[str, Any] = {
                    "iteration": i + 1,
                    "beta": beta,
                    "samples": len(b.S),
                    "expert_fraction": b.expert_steps / len(b.S),
                    "clamped": b.clamped,
                    "crossed": b.crossed,
                    "ik_failed": b.ik_failed,
                    "invalid_frames": b.invalid,
                    "episodes": b.resets,
                    "sample_ms_p50": 1000.0 * float(np.median(b.sample_s)),
                    "vertex_speed_p50_m_s": float(np.median(b.speeds)),
                }
                if model is not None and b.P:
                    on = action_errors(np.array(b.P), np.array(b.Y_exec))
                    row.update({f"on_policy_{k}": v for k, v in on.items()})
                S_all.extend(b.S)
                Y_all.extend(b.Y)
                K_all.extend(b.K)
                S_arr, Y_arr, K_arr = np.array(S_all), np.array(Y_all), np.array(K_all)
                Yt = Y_arr.transpose(1, 0, 2)  # (T, N, 6)
                t0 = time.perf_counter()
                fp = replace(params.forest, seed=params.forest.seed + params.seed)
                if params.precluded and model is not None:
                    model = refit_leaves(model, S_arr, Yt, params=fp)
                else:
                    model = train_forest(
                        S_arr,
                        Yt,
                        params=fp,
                        tasks=tuple(x.name for x in ts),
                        target="absolute",
                        features="how",
                        n_jobs=pool.workers if pool.backend == "local" else 1,
                        row_task=K_arr,
                    )
                row["train_s"] = time.perf_counter() - t0
                # Each task's training error on the rows its map was fitted on: every row, or
                # (multitask_rows "own", several tasks) the samples of its own episodes.
                own = own_row_mask(Yt.shape, params.forest.multitask_rows, K_arr)
                rows = [slice(None) if own is None else own[:, k] for k in range(len(ts))]
                fits = [
                    action_errors(model.predict_batch(S_arr[rows[k]], task=k), Y_arr[rows[k], k])
                    for k in range(len(ts))
                ]
                for key in fits[0]:  # None where undefined (a task's r* constant on its rows)
                    v = float(np.mean([f[key] for f in fits]))
                    row[f"train_{key}"] = v if math.isfinite(v) else None
                row["n_leaves"] = model.n_leaves
                row["n_labels"] = int(model.meta["metrics"]["n_labels"])  # mean-shift classes
                row["dataset"] = len(S_all)
                history.append(row)
        finally:
            close_worker_sampler()  # the in-process backend's world
    assert model is not None  # iterations >= 1
    model.meta.update(
        {
            "task": ",".join(x.name for x in ts),
            "frame": "robot base (yumi_base_link) [m]; action = [left TCP; right TCP]",
            "seed": params.seed,
            "resolution_px": [cam.width_px, cam.height_px],
            "dagger": {k: v for k, v in asdict(params).items() if k != "forest"},
            # Without the wall times: the same seed writes the same model, in one process or
            # in many (the times are in the result and the printed table).
            "dagger_iterations": [
                {k: v for k, v in r.items() if k not in _TIMING_KEYS} for r in history
            ],
            # The constant-predictor yardstick of the evaluation: the mean label of the
            # aggregated training set, per task, (T, 6) [m] base frame.
            "train_action_mean": np.array(Y_all).mean(axis=0).tolist(),
        }
    )
    return DaggerResult(model=model, iterations=history)


@dataclass
class EvalResult:
    """Evaluation figures over all problems, and per problem."""

    metrics: dict[str, float]
    per_problem: list[dict[str, float]]
    samples: int
    clamped: int
    ik_failed: int
    #: The same figures (:func:`action_errors`) for the *one-sample-late expert*: ``r*`` of
    #: the previous sample against ``r*`` now, over the same runs (empty if no run had two
    #: samples). How far the expert's action moves in one sample period, i.e. the score of
    #: a controller that reproduced the expert exactly but one sample late: a yardstick for
    #: the forest's figure, which is taken against ``r*`` at its frame's own instant.
    expert_lag: dict[str, float] = field(default_factory=dict)
    #: The forest's figures over the samples *at rest* only: those whose ``r*`` had not
    #: changed since the previous sample (the hands resting for a whole sample period; the
    #: quasi-static reading of the paper's "move the hands to 10 random targets"). Empty if
    #: there were none; ``at_rest_samples`` counts them.
    at_rest: dict[str, float] = field(default_factory=dict)
    at_rest_samples: int = 0
    #: The same figures for the *constant predictor*: the model's training-set mean action
    #: (``train_action_mean`` in its metadata) predicted at every sample the forest was
    #: scored on. Empty for a model file without that mean (written before it was stored).
    constant: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class _ProblemJob:
    """One held-out evaluation problem (a pool job): problem ``problem`` of evaluation seed
    ``seed``, the forest closed loop until the human reached ``targets`` targets."""

    cfg: Config
    task: str
    model: ForestModel
    seed: int
    problem: int
    ticks_per_sample: int
    move_ticks: int
    targets: int


@dataclass
class _ProblemRun:
    """What one problem returns: the scored samples (forest's prediction, the expert's
    ``r*``, at rest or not), the one-sample-late expert pairs and the counts."""

    P: list[np.ndarray]
    Y: list[np.ndarray]
    rest: list[bool]
    lag_prev: list[np.ndarray]
    lag_now: list[np.ndarray]
    clamped: int
    ik_failed: int
    reached: int


def _run_problem(job: _ProblemJob) -> _ProblemRun:
    """Drive the cloth with the forest alone (no expert) on one problem; deterministic in the
    job (the world is reset from the problem's seed)."""
    t = get_task(job.task)
    ti = job.model.task_index(t.name)
    sampler = _sampler_for(job.cfg, t, job.ticks_per_sample, job.move_ticks)
    if job.model.feature_dim != sampler.features.dim:
        raise ValueError(
            f"model: feature_dim {job.model.feature_dim} != this world's HOW dim "
            f"{sampler.features.dim} (trained at another resolution?)"
        )
    sampler.reset(problem_world_seed(job.seed, job.problem))
    human = sampler.world.human
    assert human is not None
    run = _ProblemRun([], [], [], [], [], 0, 0, 0)
    was_moving = human.moving
    hold = sampler.robot_r()
    prev_star: np.ndarray | None = None
    for _ in range(_EVAL_MAX_SAMPLES):
        s = sampler.observe()
        r_star = sampler.expert()
        at_rest = prev_star is not None and bool(np.array_equal(prev_star, r_star))
        if prev_star is not None:
            run.lag_prev.append(prev_star)
            run.lag_now.append(r_star)
        prev_star = r_star
        if s is not None:
            pred = job.model.predict(s, task=ti).copy()
            run.P.append(pred)
            run.Y.append(r_star)
            run.rest.append(at_rest)
            hold = pred
        info = sampler.execute(hold)
        run.clamped += int(info.clamped)
        run.ik_failed += int(not info.ik_ok)
        if was_moving and not human.moving:
            run.reached += 1
        was_moving = human.moving
        if run.reached >= job.targets:
            break
    if not run.P:
        raise PerceptionRefused(
            f"problem {job.problem}: perception refused every frame "
            "(is the camera large enough? --width/--height)"
        )
    return run


def evaluate(
    cfg: Config,
    model: ForestModel,
    task: ClothTask | str,
    problems: int,
    seed: int,
    *,
    ticks_per_sample: int = 10,
    move_ticks: int = 6,
    targets: int = EVAL_TARGETS,
    progress: TextIO | None = sys.stderr,
    workers: int = 1,
    ray_address: str | None = None,
) -> EvalResult:
    """Run the forest closed loop on ``problems`` held-out problems (module docstring); the
    problems run on a :class:`~rtdom.tasks.pool.WorkerPool` (``workers`` local processes or
    ``ray_address``), the figures are the same whichever."""
    t = get_task(task) if isinstance(task, str) else task
    if problems < 1:
        raise ValueError(f"problems: must be >= 1 (got {problems})")
    if targets < 1:
        raise ValueError(f"targets: must be >= 1 (got {targets})")
    model.task_index(t.name)  # ValueError listing the model's tasks if it lacks it
    check_cloth_config(cfg)
    mean = model.meta.get("train_action_mean")
    mean = None if mean is None else np.asarray(mean, dtype=np.float64)
    if mean is not None and mean.shape != (model.n_tasks, model.action_dim):
        raise ValueError(
            f"model: train_action_mean has shape {mean.shape}, expected "
            f"({model.n_tasks}, {model.action_dim})"
        )
    jobs = [
        _ProblemJob(cfg, t.name, model, seed, k, ticks_per_sample, move_ticks, targets)
        for k in range(problems)
    ]
    P_all: list[np.ndarray] = []
    Y_all: list[np.ndarray] = []
    lag_prev: list[np.ndarray] = []
    lag_now: list[np.ndarray] = []
    rest_all: list[bool] = []
    per: list[dict[str, float]] = []
    clamped = ik_failed = 0
    bar = _Progress("evaluation", problems, progress)
    with WorkerPool(workers, ray_address) as pool:
        try:
            for k, run in enumerate(pool.map(_run_problem, jobs)):
                e = action_errors(np.array(run.P), np.array(run.Y))
                e["samples"] = float(len(run.P))
                e["targets_reached"] = float(run.reached)
                per.append(e)
                P_all.extend(run.P)
                Y_all.extend(run.Y)
                rest_all.extend(run.rest)
                lag_prev.extend(run.lag_prev)
                lag_now.extend(run.lag_now)
                clamped += run.clamped
                ik_failed += run.ik_failed
                bar.update(k + 1)
        finally:
            close_worker_sampler()  # the in-process backend's world
    rest = np.array(rest_all, dtype=bool)
    P_arr, Y_arr = np.array(P_all), np.array(Y_all)
    ti = model.task_index(t.name)
    return EvalResult(
        metrics=action_errors(P_arr, Y_arr),
        per_problem=per,
        samples=len(P_all),
        clamped=clamped,
        ik_failed=ik_failed,
        expert_lag=action_errors(np.array(lag_prev), np.array(lag_now)) if lag_now else {},
        at_rest=action_errors(P_arr[rest], Y_arr[rest]) if rest.any() else {},
        at_rest_samples=int(rest.sum()),
        constant=constant_errors(mean[ti], Y_arr) if mean is not None else {},
    )


# ---------------------------------------------------------------------- command line
def _load_cfg(path: str | None) -> Config:
    return default_config() if path is None else load_config(path)


def _with_resolution(cfg: Config, width: int | None, height: int | None) -> Config:
    if width is None and height is None:
        return cfg
    cam = cfg.world.camera
    cam = replace(
        cam,
        width_px=width if width is not None else cam.width_px,
        height_px=height if height is not None else cam.height_px,
    )
    return replace(cfg, world=replace(cfg.world, camera=cam))


def _print_table(rows: Sequence[dict[str, Any]], file: TextIO) -> None:
    head = (
        f"{'iter':>4} {'beta':>5} {'samples':>7} {'expert':>6} {'clamp':>5} {'ik_fail':>7} "
        f"{'on-policy %':>11} {'on-pol mm':>9} {'train %':>8} {'train mm':>8} {'labels':>6} "
        f"{'leaves':>6} {'ms/sample':>9} {'train s':>7}"
    )
    print(head, file=file)
    for r in rows:
        on = r.get("on_policy_relative_action_error")
        on_mm = r.get("on_policy_mean_action_error_mm")
        print(
            f"{r['iteration']:>4} {r['beta']:>5.3f} {r['samples']:>7} "
            f"{r['expert_fraction']:>6.2f} {r['clamped']:>5} {r['ik_failed']:>7} "
            f"{'-' if on is None else f'{on:.4f}':>11} {'-' if on_mm is None else f'{on_mm:.2f}':>9} "
            f"{r['train_relative_action_error']:>8.4f} {r['train_mean_action_error_mm']:>8.2f} "
            f"{r.get('n_labels', '-'):>6} {r['n_leaves']:>6} {r['sample_ms_p50']:>9.1f} "
            f"{r['train_s']:>7.2f}",
            file=file,
        )


def _flag(exc: ValueError) -> str:
    """The error's message with a ``workers:`` / ``ray:`` field named as its flag."""
    text = str(exc)
    return "--" + text if text.startswith(("workers:", "ray:")) else text


def _common_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--task",
        required=True,
        help="straight, bent or twisted; for training also a comma list or 'all' (one "
        "multi-task forest)",
    )
    p.add_argument("--seed", type=int, default=0, help="run seed (default 0)")
    p.add_argument("--config", default=None, help="TOML config (default: the cloth world)")
    p.add_argument("--width", type=int, default=None, help="camera width [px] (default 640)")
    p.add_argument("--height", type=int, default=None, help="camera height [px] (default 480)")
    p.add_argument(
        "--workers",
        type=int,
        default=2,
        help="local worker processes for the episodes (1: in this process; default 2)",
    )
    p.add_argument("--ray", default=None, metavar="ADDRESS", help="run on this Ray cluster")


def main_train(argv: list[str]) -> int:
    """``rtdom train forest --task T --seed S -o MODEL [--iterations N] [--samples N] [--trees K]
    [--bandwidth M] [--workers N | --ray ADDRESS]``."""
    p = argparse.ArgumentParser(
        prog="rtdom train forest", description="Train the random-forest controller by DAgger."
    )
    _common_args(p)
    p.add_argument("-o", "--output", required=True, help="model file to write")
    p.add_argument("--iterations", type=int, default=3, help="DAgger iterations (default 3)")
    p.add_argument(
        "--samples", type=int, default=PAPER_SAMPLES_PER_ITERATION, help="samples per iteration"
    )
    p.add_argument(
        "--episode-samples",
        type=int,
        default=DaggerParams().episode_samples,
        help="samples per episode; an iteration is ceil(samples / this) episodes, the unit "
        f"the workers share (default {DaggerParams().episode_samples})",
    )
    p.add_argument("--trees", type=int, default=None, help="trees in the forest (default 10)")
    p.add_argument(
        "--bandwidth",
        type=float,
        default=DAGGER_BANDWIDTH_M,
        help=f"mean-shift bandwidth on the actions [m] (default {DAGGER_BANDWIDTH_M})",
    )
    p.add_argument(
        "--policy",
        choices=POLICY_FORMS,
        default=None,
        help="form of the policy: 'forest' (the paper's), 'ridge+forest' (a ridge map HOW → "
        "r* plus a forest on its residual) or 'ridge' (the map alone); default "
        f"{DaggerParams().forest.policy!r}",
    )
    p.add_argument(
        "--multitask-rows",
        choices=MULTITASK_ROWS,
        default=None,
        help="with several tasks: fit task k's ridge map on the samples of task k's own "
        "episodes ('own') or on every sample ('all'); default "
        f"{DaggerParams().forest.multitask_rows!r}",
    )
    p.add_argument(
        "--precluded",
        action="store_true",
        help="the paper's precluded variant: grow the forest in the first iteration only, "
        "then re-learn only its leaf actions (with --policy forest)",
    )
    a = p.parse_args(argv)
    try:
        names = task_names() if a.task == "all" else tuple(a.task.split(","))
        tasks = _as_tasks(names)
        cfg = _with_resolution(_load_cfg(a.config), a.width, a.height)
        if not (math.isfinite(a.bandwidth) and a.bandwidth > 0.0):
            raise ValueError(f"--bandwidth: must be a positive length [m] (got {a.bandwidth})")
        forest = replace(DaggerParams().forest, bandwidth=a.bandwidth)
        if a.trees is not None:
            forest = replace(forest, n_trees=a.trees)
        if a.policy is not None:
            forest = replace(forest, policy=a.policy)
        if a.multitask_rows is not None:
            forest = replace(forest, multitask_rows=a.multitask_rows)
        params = DaggerParams(
            iterations=a.iterations,
            samples=a.samples,
            episode_samples=a.episode_samples,
            seed=a.seed,
            forest=forest,
            precluded=a.precluded,
        )
        params.validate()
        check_workers(a.workers)
        check_ray(a.ray)
    except ValueError as exc:
        print(f"rtdom train forest: {_flag(exc)}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        res = run_dagger(cfg, tasks, params, workers=a.workers, ray_address=a.ray)
    except PerceptionRefused as exc:
        print(f"rtdom train forest: {exc}", file=sys.stderr)
        return 1
    path = res.model.save(a.output)
    _print_table(res.iterations, sys.stdout)
    print(f"wrote {path} ({time.perf_counter() - t0:.1f} s)")
    return 0


def main_eval(argv: list[str]) -> int:
    """``rtdom eval forest MODEL --task T --problems N --seed S --json OUT [--workers N |
    --ray ADDRESS]``."""
    from rtdom.stats import Report

    p = argparse.ArgumentParser(
        prog="rtdom eval forest", description="Evaluate a forest on held-out cloth problems."
    )
    p.add_argument("model", help="model file written by rtdom train forest")
    _common_args(p)
    p.add_argument("--problems", type=int, default=10, help="held-out problems (default 10)")
    p.add_argument("--targets", type=int, default=EVAL_TARGETS, help="hand targets per problem")
    p.add_argument("--json", default=None, help="write the figures as JSON")
    a = p.parse_args(argv)
    try:
        task = get_task(a.task)
        cfg = _with_resolution(_load_cfg(a.config), a.width, a.height)
        check_workers(a.workers)
        check_ray(a.ray)
        model = ForestModel.load(a.model)
        res = evaluate(
            cfg,
            model,
            task,
            a.problems,
            a.seed,
            targets=a.targets,
            workers=a.workers,
            ray_address=a.ray,
        )
    except ValueError as exc:  # ModelFileError is a ValueError
        print(f"rtdom eval forest: {_flag(exc)}", file=sys.stderr)
        return 2
    except PerceptionRefused as exc:
        print(f"rtdom eval forest: {exc}", file=sys.stderr)
        return 1
    rep = Report(
        f"forest evaluation ({task.name})",
        {"model": a.model, "problems": a.problems, "seed": a.seed, "samples": res.samples},
    )
    # The readings side by side (forest, constant predictor, expert one sample late); the
    # JSON holds each under its key, the yardsticks' with a "constant_" / "expert_lag_" prefix.
    for prefix, figures in (
        ("", res.metrics),
        ("constant_", res.constant),
        ("expert_lag_", res.expert_lag),
    ):
        for r in READINGS:
            if r.key in figures:
                rep.value(prefix + r.key, figures[r.key], r.unit)
        if "mean_action_error_mm" in figures:
            rep.value(prefix + "mean_action_error", figures["mean_action_error_mm"], "mm")
    rep.value("task_scale_error", res.metrics["task_scale_error_percent"], "percent")
    if res.at_rest:
        rep.value("relative_action_error_at_rest", res.at_rest["relative_action_error"], "percent")
        rep.value("mean_action_error_at_rest", res.at_rest["mean_action_error_mm"], "mm")
    rep.value("at_rest_samples", res.at_rest_samples, "count")
    rep.value("clamped_samples", res.clamped, "count")
    rep.value("ik_failed_samples", res.ik_failed, "count")
    print(readings_table(res.metrics, res.constant, res.expert_lag))
    if not res.constant:
        print("(no constant predictor: the model file has no train_action_mean)")
    for k, e in enumerate(res.per_problem):
        print(
            f"problem {k}: relative_action_error {e['relative_action_error']:.4f} % "
            f"({e['mean_action_error_mm']:.2f} mm, {int(e['samples'])} samples, "
            f"{int(e['targets_reached'])} targets)"
        )
    return rep.finish(a.json)
