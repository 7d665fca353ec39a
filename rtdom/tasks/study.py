"""Seeded lockstep episodes for controller studies: goals from a stated range of gripper motions.

The study behind issue 12 (why FO-GPR lost to its own baseline, ``tools/fogpr_study.py``):
N seeded episodes per (object, controller variant), each servoing the object from home to a
goal shape made open loop (:func:`rtdom.tasks.shapes.goal_from_offsets`) from gripper offsets
drawn from a :class:`GoalRange`, and the figures a comparison needs (success, time to
converge, final error, IK failures, envelope clamps).

Goal range. The offsets are drawn as motions of the *pair* of grippers, so the range says
what happens to the object rather than to each gripper:

- a common translation of the grippers' midpoint (forward, sideways, up/down);
- a change of the grippers' separation from the home 0.30 m: negative bends the object
  (a 12 cm approach folds the 30 cm towel into a deep sag), positive stretches it toward
  the envelope's 0.34 m limit;
- a rotation of the grippers' line about the vertical (yaw, one gripper forward and the
  other back), and a tilt (one up, the other down).

Each component is drawn uniformly and independently from its interval by a generator
seeded with the episode's seed, so a seed names the same goal for every controller.

Emulated perception faults (:class:`FaultyFeatures`, lockstep only, deterministic): the
features the loop reads can be ``lag_ticks`` control periods old (stamped with their real
capture time, as the perception process stamps them) and carry Gaussian noise of
``noise_std`` [feature units] drawn from a generator seeded with the episode's seed. This is
how the real-time HIL deployment's old frames and noisy features are reproduced in lockstep
without touching the loop.

Exploration draws. Given its goal, an FO-GPR episode is still random: the controller samples
its action around the GP's mean from a generator seeded with ``controller.fogpr.seed``
(``exploration_scale_m`` > 0), and by default that seed is the episode's seed, so one seed
names one goal *and* one exploration draw. :attr:`EpisodeSpec.draw` ``k`` runs the same goal
with another draw: its generator seed is :func:`explore_seed` ``(seed, k)`` = ``seed`` for
``k = 0`` (the episode as before) and ``seed + k·2³²`` for ``k > 0``, the integer whose
:class:`numpy.random.SeedSequence` entropy words are ``[seed, k]``: at least 2³² and so never a
draw-0 seed (seeds are below 2³²), and distinct for distinct ``(seed, k)``. Only the
controller's generator changes with the draw: the goal, the exploration phase's random walk
(:func:`explore_pairs`, part of the task's setup), the emulated feature noise and the world's
own randomness stay the seed's. :func:`random_given_goal` says which configs a draw changes
(the adaptive Jacobian and the linear servo are deterministic given the goal).

Runs in the study tool's process or its worker processes (one episode per call, no shared
state), so the same seeds give the same results whatever the pool.

Traces: :func:`run_episode` with ``trace=PATH`` also writes the episode as an MCAP file
(the run recorder of every daemon run, :class:`~rtdom.runtime.recording.RunRecorder`, in its
offline mode that never drops): the loop's tick row of every tick on ``/rtdom/{robot}/tick``
(feature error, joint targets, commanded TCPs, mode, envelope flags), the
:class:`EpisodeResult` as one message on :data:`EPISODE_TOPIC` at the end, and the spec in
the ``rtdom.run`` metadata (``kind = "eval_episode"``); log times are the wall clock when the
episode started plus sim time. :func:`read_trace` reads it back.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rtdom.config import Config
from rtdom.schema import build

__all__ = [
    "CONFIG_DIR",
    "EPISODE_TOPIC",
    "TRACE_KIND",
    "EpisodeResult",
    "EpisodeSpec",
    "FaultyFeatures",
    "GoalRange",
    "HOME_SEPARATION_M",
    "OBJECTS",
    "explore_pairs",
    "explore_seed",
    "merge_overrides",
    "parse_overrides",
    "random_given_goal",
    "read_trace",
    "run_episode",
    "study_config",
    "summarise",
]

#: The repository's ``configs/`` directory (the study's worlds).
CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"


def _table_overrides(
    x_m: tuple[float, float], y_in_m: float, z_m: tuple[float, float]
) -> dict[str, Any]:
    """Overrides of the table start: envelope boxes ``x_m`` × (``y_in_m`` .. 0.27 m from the
    middle, per arm) × ``z_m`` [m], base frame."""
    lo, hi = (x_m[0], y_in_m, z_m[0]), (x_m[1], 0.27, z_m[1])
    return {
        "world": {"object_start": "table", "human": {"enabled": False}},
        "envelope": {
            "left_box_min_m": list(lo),
            "left_box_max_m": list(hi),
            "right_box_min_m": [lo[0], -hi[1], lo[2]],
            "right_box_max_m": [hi[0], -lo[1], hi[2]],
        },
    }


def _human_overrides(radius_m: float, dwell_s: float) -> dict[str, Any]:
    """Overrides of the human tasks' in-air cloth (:mod:`rtdom.tasks.human_tasks`): the human
    enabled and walking within ``radius_m`` of rest, dwelling ``dwell_s`` [s], hands 0.10-0.30 m
    apart, < 0.08 m/s; the envelope boxes' x from home (0.40 m), so the robot never pulls the
    cloth tighter than the home pose."""
    human = {
        "enabled": True,
        "target_radius_m": radius_m,
        "dwell_s": dwell_s,
        "min_separation_m": 0.10,
        "max_separation_m": 0.30,
        "max_speed_m_s": 0.08,
    }
    return {
        "world": {"human": human},
        "envelope": {"left_box_min_m": [0.40, 0.03, 0.08], "right_box_min_m": [0.40, -0.27, 0.08]},
    }


#: Study objects → (config file, overrides that make the task). "cloth" is the 4-corner
#: cloth: the scripted human holds v2, v3 still (enabled = false), so the cloth is held at
#: all four corners and the robot bends it with v0, v1.
OBJECTS: dict[str, tuple[str, dict[str, Any]]] = {
    "towel": ("towel.toml", {}),
    "cloth": ("cloth.toml", {"world": {"human": {"enabled": False}}}),
    "sheet": ("sheet.toml", {}),
    # Task (c): the sheet with the occluder sliding in and out of the camera's view; a hidden
    # marker makes the features invalid (the loop holds) rather than a centroid of three.
    "sheet_occluded": (
        "sheet.toml",
        {"world": {"occluder": {"enabled": True}}, "perception": {"points": {"require_all": True}}},
    ),
    "fabric": ("fabric.toml", {}),
    # Task (f), towel folding: the 2-D cloth as the towel (the rolled "towel" is a line of
    # points: no surface, no normals), held at its near corners by the grippers and at its far
    # corners by the human's still hands; s = the 135-D extended FPFH of all 195 vertices (the
    # surface a depth camera sees). A 2 s settle: after the default 0.5 s the sag is still
    # forming and the FPFH moves 0.23 in the next second (per tick 0.14); after 2 s, 0.045
    # (per tick 0.040, the feature's jitter at rest).
    "towel_fold": (
        "cloth.toml",
        {
            "world": {"human": {"enabled": False}, "settle_s": 2.0},
            "perception": {"features": ["fpfh(bins=135)"], "points": {"cloud": "object_vertices"}},
        },
    ),
    # The peg-in-hole fabrics (rtdom.tasks.peg_in_hole): the feature is the two hole centres.
    "fabric_unstretchable": (
        "fabric.toml",
        {"world": {"fabric_material": "unstretchable"}, "perception": {"features": ["midpoints"]}},
    ),
    "fabric_stretchable": (
        "fabric.toml",
        {"world": {"fabric_material": "stretchable"}, "perception": {"features": ["midpoints"]}},
    ),
    # The draping fabric of peg_in_hole_drape (rtdom.tasks.catalogue).
    "fabric_drape": (
        "fabric.toml",
        {"world": {"fabric_material": "drape"}, "perception": {"features": ["midpoints"]}},
    ),
    # The paper's benchmarks 6, 4 and 5 (rtdom.tasks.table_tasks, dictionary commands only): the
    # cloth lying on the table, near corners in the grippers; the envelope lets the TCPs down
    # to the table top and bounds them where the arms reach with the tool down.
    "cloth_table_fold": ("cloth.toml", _table_overrides((0.25, 0.52), 0.03, (0.0, 0.12))),
    "cloth_table_flatten": ("cloth.toml", _table_overrides((0.25, 0.52), 0.03, (0.0, 0.12))),
    "cloth_table_place": ("cloth.toml", _table_overrides((0.22, 0.38), 0.0, (0.0, 0.05))),
    # The paper's benchmarks 1-3 (rtdom.tasks.human_tasks, dictionary commands only): the cloth
    # in the air, the scripted human holding v2, v3 and moving.
    "cloth_human_fold": ("cloth.toml", _human_overrides(0.08, 1.0)),
    "cloth_human_multi": ("cloth.toml", _human_overrides(0.04, 2.0)),
    "cloth_human_follow": ("cloth.toml", _human_overrides(0.05, 0.5)),
}

#: Draws of one seed's goal before :func:`run_episode` gives up on ``min_start_error``.
MAX_GOAL_DRAWS = 10

#: The grippers' separation at home [m] (the objects are 0.30 m between the grasps).
HOME_SEPARATION_M = 0.30

#: Episode seeds are below this (the draws' generator seeds start at it: :func:`explore_seed`).
SEED_LIMIT = 2**32


def explore_seed(seed: int, draw: int = 0) -> int:
    """The exploration generator's seed (``controller.fogpr.seed``) of ``seed``'s draw ``draw``:
    ``seed`` for draw 0, ``seed + draw·2³²`` (SeedSequence entropy ``[seed, draw]``) after it
    (module docstring). Raises ValueError for a negative draw or a seed outside [0, 2³²)."""
    if draw < 0:
        raise ValueError(f"draw: must be >= 0 (got {draw})")
    if draw == 0:
        return int(seed)
    if not 0 <= seed < SEED_LIMIT:
        raise ValueError(f"seed: must be in [0, 2**32) for draw > 0 (got {seed})")
    return int(seed) + int(draw) * SEED_LIMIT


def random_given_goal(cfg: Config) -> bool:
    """Whether an episode of ``cfg`` is random given its goal, i.e. whether its exploration
    draw (:func:`explore_seed`) changes it: FO-GPR with ``exploration_scale_m`` > 0 (also the
    standard and the offline GP of the suite, which are FO-GPR configs). The other
    controllers use no generator."""
    return cfg.controller.name == "fogpr" and cfg.controller.fogpr.exploration_scale_m > 0.0


@dataclass(frozen=True)
class GoalRange:
    """Intervals of the gripper-pair motions that make a goal (see the module docstring).

    All [m] except ``yaw_deg`` [deg]. Defaults: wide enough that the objects' response is
    clearly nonlinear (a 12 cm approach is a deep bend; a 30° yaw moves each gripper 8 cm
    along x; +3 cm separation is within 1 cm of the envelope's 0.34 m), and inside the
    envelope's workspace boxes and separation band so every goal is reachable.
    """

    forward_m: tuple[float, float] = (0.0, 0.05)
    lateral_m: tuple[float, float] = (-0.02, 0.02)
    lift_m: tuple[float, float] = (-0.04, 0.05)
    separation_m: tuple[float, float] = (-0.12, 0.03)
    yaw_deg: tuple[float, float] = (-30.0, 30.0)
    tilt_m: tuple[float, float] = (-0.04, 0.04)

    @classmethod
    def home(cls) -> GoalRange:
        """Every interval zero: each goal is the home pose (tests, constructed episodes)."""
        zero = (0.0, 0.0)
        return cls(zero, zero, zero, zero, zero, zero)

    def offsets(self, seed: int, home_m: np.ndarray, redraw: int = 0) -> np.ndarray:
        """The (2, 3) gripper offsets [m] of goal ``seed`` from the home TCPs ``home_m``
        (rows left, right; robot base frame). ``redraw`` > 0 gives the seed's further
        independent draws (for a goal the object already meets)."""
        key = [12, int(seed)] if redraw == 0 else [12, int(seed), int(redraw)]
        rng = np.random.default_rng(key)

        def draw(iv: tuple[float, float]) -> float:
            return float(rng.uniform(iv[0], iv[1]))

        fwd, lat, lift = draw(self.forward_m), draw(self.lateral_m), draw(self.lift_m)
        dsep, yaw, tilt = (
            draw(self.separation_m),
            math.radians(draw(self.yaw_deg)),
            draw(self.tilt_m),
        )
        mid = 0.5 * (home_m[0] + home_m[1]) + np.array([fwd, lat, lift])
        axis = home_m[0] - home_m[1]
        axis[2] = 0.0
        axis /= np.linalg.norm(axis)
        c, s = math.cos(yaw), math.sin(yaw)
        axis = np.array([c * axis[0] - s * axis[1], s * axis[0] + c * axis[1], 0.0])
        sep = HOME_SEPARATION_M + dsep
        horiz = math.sqrt(max(sep**2 - tilt**2, 0.0))  # the 3-D separation is ``sep``
        half = 0.5 * horiz * axis + np.array([0.0, 0.0, 0.5 * tilt])
        targets = np.stack([mid + half, mid - half])
        return targets - home_m

    def describe(self) -> str:
        return (
            f"forward {self.forward_m} m, lateral {self.lateral_m} m, lift {self.lift_m} m, "
            f"separation change {self.separation_m} m, yaw {self.yaw_deg} deg, "
            f"tilt {self.tilt_m} m"
        )


def parse_overrides(text: str) -> dict[str, Any]:
    """``"a.b=1,c=x"`` → nested ``{"a": {"b": 1}, "c": "x"}`` (values parsed as TOML)."""
    out: dict[str, Any] = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        key, sep, raw = item.partition("=")
        if not sep:
            raise ValueError(f"override {item!r}: expected key=value")
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw  # a bare word: a string
        node = out
        *parents, leaf = key.strip().split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return out


def merge_overrides(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    """``extra`` merged into ``base`` (nested dicts merged, other values replaced; new dicts)."""
    out = dict(base)
    for k, v in extra.items():
        out[k] = (
            merge_overrides(out[k], v)
            if isinstance(v, dict) and isinstance(out.get(k), dict)
            else v
        )
    return out


def study_config(obj: str, overrides: dict[str, Any] | None = None) -> Config:
    """The config of study object ``obj`` (:data:`OBJECTS`) with ``overrides`` merged in."""
    if obj not in OBJECTS:
        raise ValueError(f"object: unknown study object {obj!r} (valid: {', '.join(OBJECTS)})")
    fname, extra = OBJECTS[obj]
    path = CONFIG_DIR / fname
    data = tomllib.loads(path.read_text())
    data = merge_overrides(merge_overrides(data, extra), overrides or {})
    return build(Config, data, source=str(path))


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode: object, controller variant (label + config overrides), seed, and setup.

    ``seed`` picks the goal (:meth:`GoalRange.offsets`), with ``draw`` the FO-GPR exploration
    generator (:func:`explore_seed`, unless the overrides set it), the emulated feature noise and the world's own randomness
    (the occluder's path). ``explore_ticks`` > 0 runs
    an open-loop exploration phase (:func:`explore_pairs`) on a separate world first and
    hands its pairs to the controller's ``learn`` before the goal is set (the offline GP's
    training data; an online controller keeps learning after it);
    ``freeze_after_exploration`` then stops an FO-GPR controller learning once those pairs
    are in (the offline GP: fitted once, then frozen). ``min_start_error`` > 0: a goal whose
    error at the start is below it (the object already meets it: nothing to servo) is
    redrawn (:meth:`GoalRange.offsets` ``redraw`` 1, 2, … of the same seed, at most
    :data:`MAX_GOAL_DRAWS`). ``tracked``: the features come from the rendered RGB-D frame
    (markers tracked by the perception pipeline) instead of the world's marker positions, in
    the episode, its goal and its exploration. The world is reset with ``seed`` (the
    occluder's path, when the object has one); the goal is taught on a world without the
    occluder (a user shows the goal shape in full view).
    """

    obj: str
    variant: str
    overrides: dict[str, Any]
    seed: int
    goal_range: GoalRange = field(default_factory=GoalRange)
    tolerance: float = 0.003
    max_ticks: int = 600
    lag_ticks: int = 0
    noise_std: float = 0.0
    explore_ticks: int = 0
    freeze_after_exploration: bool = False
    min_start_error: float = 0.0
    tracked: bool = False
    #: Explicit feature targets (K rows of D), replacing the goal drawn from ``goal_range``:
    #: one row is a single goal, several a sequence taken in row order (costs 0, 1, …).
    goal_targets: tuple[tuple[float, ...], ...] = ()
    #: The exploration draw (module docstring): the FO-GPR generator's seed is
    #: :func:`explore_seed` ``(seed, draw)`` unless ``overrides`` set ``controller.fogpr.seed``;
    #: 0 is the seed's own draw (the episode without draws).
    draw: int = 0

    @property
    def explore_seed(self) -> int:
        """``controller.fogpr.seed`` of this episode when the overrides do not set it."""
        return explore_seed(self.seed, self.draw)


@dataclass
class EpisodeResult:
    """The figures of one episode (JSON-ready)."""

    obj: str
    variant: str
    seed: int
    reached: bool
    ticks: int  # ticks run after the goal was set
    time_s: float | None  # time to converge (reached only) [s]
    start_error: float
    final_error: float
    min_error: float
    max_error: float
    ik_failures: int
    envelope_clamps: int  # ticks whose δr the box or separation band limited
    step_clamps: int  # ticks whose δr the envelope's per-tick step limit shortened
    learned: int
    offsets_m: list[list[float]]
    errors: list[float] = field(default_factory=list)  # feature error per tick after the goal
    #: Pairs FO-GPR's model took in (exploration + episode; a frozen model takes none); −1
    #: for the other controllers.
    model_pairs: int = -1
    #: The feature vector at the episode's last tick (a task's own success test reads it).
    final_features: list[float] = field(default_factory=list)
    #: The exploration draw of the spec (0: the seed's own) and the FO-GPR generator seed the
    #: episode's config had (``controller.fogpr.seed``; unused by a controller that does not
    #: explore, :func:`random_given_goal`).
    draw: int = 0
    explore_seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class FaultyFeatures:
    """A :class:`~rtdom.runtime.loop.FeatureSource` that serves ``lag_ticks``-old, noisy copies.

    Wraps the lockstep's :class:`~rtdom.runtime.lockstep.WorldFeatures`: every call to
    :meth:`latest` (once per tick, after the world step captured the new sample) pushes a copy
    of the newest sample into a ring and returns the one ``lag_ticks`` older, with its own
    capture stamp (so the loop sees its true age and pairs it with the joints of its instant),
    and Gaussian noise of ``noise_std`` added to its values. Deterministic for a seed.
    """

    def __init__(self, inner: Any, lag_ticks: int, noise_std: float, seed: int) -> None:
        from rtdom.runtime.loop import FeatureSample

        if lag_ticks < 0:
            raise ValueError(f"lag_ticks: must be >= 0 (got {lag_ticks})")
        if not noise_std >= 0.0:
            raise ValueError(f"noise_std: must be >= 0 (got {noise_std})")
        self.inner = inner
        self.lag_ticks = int(lag_ticks)
        self.noise_std = float(noise_std)
        self._rng = np.random.default_rng([34, int(seed)])
        dim = len(inner.sample.values)
        self._ring = [FeatureSample(values=np.zeros(dim)) for _ in range(self.lag_ticks + 1)]
        self._n = 0
        self._last_seq = -1

    def latest(self) -> Any:
        s = self.inner.latest()
        if s.seq != self._last_seq:  # a new frame: it enters the ring
            self._last_seq = s.seq
            slot = self._ring[self._n % len(self._ring)]
            slot.values[:] = s.values
            if self.noise_std > 0.0:
                slot.values += self._rng.normal(0.0, self.noise_std, len(slot.values))
            slot.valid, slot.reason = s.valid, s.reason
            slot.seq, slot.stamp_ns, slot.recv_ns = s.seq, s.stamp_ns, s.recv_ns
            self._n += 1
        if self._n <= self.lag_ticks:
            return None  # nothing old enough yet: the loop holds (NO_FEATURES)
        return self._ring[(self._n - 1 - self.lag_ticks) % len(self._ring)]

    def wait_newer(self, seq: int, timeout_ns: int) -> Any:
        return self.latest()


def explore_pairs(
    cfg: Config,
    seed: int,
    ticks: int,
    *,
    radius_m: float = 0.04,
    step_m: float = 0.002,
    tracked: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``(δs, δr)`` of an open-loop exploration phase: a random walk of the grippers.

    From home on a fresh world, each gripper walks in random directions of ``step_m`` per
    tick (a new direction every 15 ticks, turned back toward home beyond ``radius_m``);
    ``δs`` is the measured feature change per tick and ``δr`` the measured TCP displacement
    (FK of the joints), as the loop forms its learning pairs; ticks with invalid features make
    no pair (the next pair spans the gap). ``tracked``: features from the rendered frame; the
    world is reset with ``seed``. Returns arrays (n, d), (n, 6).
    """
    from rtdom.runtime.lockstep import make_lockstep

    rng = np.random.default_rng([56, int(seed)])
    S, R = [], []
    with make_lockstep(cfg, tracked=tracked, seed=seed) as run:
        world, kin = run.world, run.loop.kin
        arms = ("left", "right")
        T0 = {arm: kin.fk(arm, world.joint_state(arm)[0]) for arm in arms}
        home = np.stack([T0[a][:3, 3] for a in arms])
        target = home.copy()
        direction = np.zeros((2, 3))
        s_prev = run.features.latest().values.copy()
        r_prev = home.copy()
        for k in range(ticks):
            if k % 15 == 0:
                direction = rng.normal(size=(2, 3))
                direction /= np.linalg.norm(direction, axis=1, keepdims=True)
            for i in range(2):
                away = target[i] - home[i]
                if np.linalg.norm(away) > radius_m and float(away @ direction[i]) > 0.0:
                    direction[i] -= 2.0 * (away @ direction[i]) / (away @ away) * away
                target[i] += step_m * direction[i]
                r = kin.ik(
                    arms[i], target[i], world.joint_state(arms[i])[0], R_target=T0[arms[i]][:3, :3]
                )
                world.set_joint_targets(arms[i], r.q_rad)
            world.step()
            sample = run.features.capture()
            r_now = np.stack([kin.fk(a, world.joint_state(a)[0])[:3, 3] for a in arms])
            if sample.valid:  # a pair spans the ticks since the last valid sample
                S.append(sample.values - s_prev)
                R.append((r_now - r_prev).reshape(-1))
                s_prev = sample.values.copy()
                r_prev = r_now
    return np.array(S), np.array(R)


def run_episode(spec: EpisodeSpec, trace: Path | str | None = None) -> EpisodeResult:
    """Run one episode (see :class:`EpisodeSpec`); deterministic for the spec. ``trace``:
    also write its MCAP trace to this file (module docstring; the folder must exist)."""
    from rtdom.motion.envelope import EnvelopeFlag
    from rtdom.runtime.goals import Goal, GoalStatus
    from rtdom.runtime.lockstep import SimTime, make_lockstep
    from rtdom.tasks.shapes import goal_from_offsets, gripper_positions
    from rtdom.vocabulary import GoalMode

    overrides = merge_overrides(
        {"controller": {"fogpr": {"seed": spec.explore_seed}}}, spec.overrides
    )
    cfg = study_config(spec.obj, overrides)
    clamp_mask = int(
        EnvelopeFlag.BOX_LEFT
        | EnvelopeFlag.BOX_RIGHT
        | EnvelopeFlag.SEPARATION_MAX
        | EnvelopeFlag.SEPARATION_MIN
    )
    step_mask = int(EnvelopeFlag.STEP_LEFT | EnvelopeFlag.STEP_RIGHT)
    pairs = (
        explore_pairs(cfg, spec.seed, spec.explore_ticks, tracked=spec.tracked)
        if spec.explore_ticks
        else None
    )
    goal_cfg = study_config(
        spec.obj, merge_overrides(overrides, {"world": {"occluder": {"enabled": False}}})
    )
    recorder = _trace_recorder(trace, cfg, spec) if trace is not None else None
    try:  # from here the lockstep run closes the recorder
        run = make_lockstep(cfg, tracked=spec.tracked, seed=spec.seed, telemetry=recorder)
    except BaseException:
        if recorder is not None:
            recorder.close()
        raise
    with run:
        loop = run.loop
        home = gripper_positions(run)
        s_home = run.features.latest().values.copy()
        if spec.goal_targets:
            targets = np.array(spec.goal_targets, dtype=float)
            offsets = np.zeros((2, 3))
            goal = targets[-1]
        for redraw in range(0 if spec.goal_targets else MAX_GOAL_DRAWS):
            offsets = spec.goal_range.offsets(spec.seed, home, redraw)
            goal = goal_from_offsets(goal_cfg, offsets, tracked=spec.tracked)
            if float(np.linalg.norm(goal - s_home)) >= spec.min_start_error:
                break
        if not spec.goal_targets and float(np.linalg.norm(goal - s_home)) < spec.min_start_error:
            raise RuntimeError(
                f"seed {spec.seed}: no goal of {MAX_GOAL_DRAWS} draws is {spec.min_start_error:g} "
                "from the start shape (the goal range is too narrow)"
            )
        if pairs is not None:
            for ds, dr in zip(*pairs, strict=True):
                loop.controller.learn(ds, dr)
            if spec.freeze_after_exploration:
                _freeze(loop.controller)
        if spec.lag_ticks or spec.noise_std:
            loop.features = FaultyFeatures(run.features, spec.lag_ticks, spec.noise_std, spec.seed)
        run.step()
        start_error = float(np.linalg.norm(goal - run.features.latest().values))
        if len(spec.goal_targets) > 1:
            the_goal = Goal(
                GoalMode.SEQUENCE,
                targets,
                spec.tolerance,
                timeout_s=math.inf,
                costs=np.arange(len(targets), dtype=float),
            )
        else:
            the_goal = Goal.single(goal, spec.tolerance, timeout_s=math.inf)
        reason = loop.set_goal(the_goal)
        if reason is not None:
            raise RuntimeError(f"goal refused: {reason}")
        errors: list[float] = []
        clamps = steps = 0
        ticks = 0
        while ticks < spec.max_ticks:
            ticks += 1
            run.step()
            e = loop.out.feature_error
            if math.isfinite(e):
                errors.append(e)
            clamps += bool(loop.out.envelope_flags & clamp_mask)
            steps += bool(loop.out.envelope_flags & step_mask)
            if loop.goals.status is not GoalStatus.ACTIVE:
                break
        reached = loop.goals.status is GoalStatus.REACHED
        period_s = cfg.world.control_period_s
        result = EpisodeResult(
            obj=spec.obj,
            variant=spec.variant,
            seed=spec.seed,
            reached=reached,
            ticks=ticks,
            time_s=ticks * period_s if reached else None,
            start_error=start_error,
            final_error=errors[-1] if errors else math.nan,
            min_error=min(errors) if errors else math.nan,
            max_error=max(errors) if errors else math.nan,
            ik_failures=loop.ik_failures,
            envelope_clamps=clamps,
            step_clamps=steps,
            learned=loop.learned,
            offsets_m=offsets.round(5).tolist(),
            errors=[round(e, 6) for e in errors],
            model_pairs=int(getattr(loop.controller, "pairs", -1)),
            final_features=[round(float(v), 6) for v in run.features.latest().values],
            draw=spec.draw,
            explore_seed=cfg.controller.fogpr.seed,
        )
        if recorder is not None:
            recorder.put("episode", result, SimTime(run.world).now_ns())
    if recorder is not None and recorder.failed:  # closed with the lockstep run
        raise OSError(f"trace: {recorder.failed}")
    return result


#: The topic of a trace's :class:`EpisodeResult` (one message, at the episode's end).
EPISODE_TOPIC = "/rtdom/eval/episode"
#: The ``kind`` of a trace in its ``rtdom.run`` metadata.
TRACE_KIND = "eval_episode"


def _trace_recorder(path: Path | str, cfg: Config, spec: EpisodeSpec) -> Any:
    import time

    from rtdom.runtime.lockstep import SIM_T0_NS
    from rtdom.runtime.record_json import message_dict
    from rtdom.runtime.recording import RunRecorder

    out = Path(path)
    meta = {
        "kind": TRACE_KIND,
        "robot": cfg.robot,
        "feature": cfg.perception.name,
        "rate_hz": cfg.loop.rate_hz,
        "controller": cfg.controller.name,
        "variant": spec.variant,
        "object": spec.obj,
        "seed": spec.seed,
        "draw": spec.draw,
        "spec": message_dict(spec),
    }
    return RunRecorder(
        out.parent,
        meta,
        file_name=out.name,
        block_when_full=True,
        message_topics=False,
        extra_topics={"episode": (EPISODE_TOPIC, EpisodeResult)},
        epoch_offset_ns=time.time_ns() - SIM_T0_NS,
    )


def read_trace(path: Path | str) -> tuple[dict[str, Any], np.ndarray, dict[str, Any] | None]:
    """An episode trace written by :func:`run_episode`: its metadata (``spec`` among it), its
    tick rows (:data:`~rtdom.runtime.record_json.TICK_DTYPE`, in tick order) and the
    :class:`EpisodeResult` as a dict (None if the file was cut short before the end), a
    field the payload left out (a number that was not finite, or None) as None.
    Raises ValueError naming the file when it is not an episode trace."""
    import dataclasses
    import json

    from rtdom.runtime.record_json import from_payload
    from rtdom.runtime.recording import read_messages, read_metadata, read_run

    meta = read_metadata(path)
    if meta.get("kind") != TRACE_KIND:
        raise ValueError(f"{path}: not an episode trace (metadata kind {meta.get('kind')!r})")
    _, rows = read_run(path)
    result = None
    for _, ch, m in read_messages(path):
        if ch.topic == EPISODE_TOPIC:
            result = dict.fromkeys(f.name for f in dataclasses.fields(EpisodeResult))
            result.update(from_payload(json.loads(m.data)))
    return meta, rows, result


def _freeze(controller: Any) -> None:
    """Stop ``controller`` learning from now on (the offline GP after its exploration)."""
    from rtdom.control.fogpr import FOGPRController

    if not isinstance(controller, FOGPRController):
        raise ValueError(
            f"freeze_after_exploration: only FO-GPR can be frozen (got {type(controller).__name__})"
        )
    controller.freeze_after = max(controller.pairs, 1)


def summarise(results: list[EpisodeResult]) -> dict[str, Any]:
    """Success rate, median / p90 time to converge (reached episodes), median final error,
    IK failures and envelope clamps over ``results`` (one object and variant)."""
    n = len(results)
    times = sorted(r.time_s for r in results if r.time_s is not None)
    finals = [r.final_error for r in results]
    return {
        "episodes": n,
        "reached": sum(r.reached for r in results),
        "success": sum(r.reached for r in results) / n if n else math.nan,
        "time_p50_s": float(np.median(times)) if times else math.nan,
        "time_p90_s": float(np.percentile(times, 90)) if times else math.nan,
        "final_error_p50": float(np.median(finals)) if finals else math.nan,
        "final_error_max": float(max(finals)) if finals else math.nan,
        "max_error_max": float(max(r.max_error for r in results)) if results else math.nan,
        "ik_failures": sum(r.ik_failures for r in results),
        "envelope_clamps": sum(r.envelope_clamps for r in results),
        "failed_seeds": [r.seed for r in results if not r.reached],
    }
