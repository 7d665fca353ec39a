"""``rtdom eval dictionary``: the visual-feedback-dictionary experiments (which feature, how big).

The paper's third set of results ("Benefits of HOW features", "Benefits of sparse
representation"): the success rate of the dictionary controller with HOG, colour-histogram,
HOW and HOW+HOG features, and the velocity error against the dictionary size for several
sparsity weights α. Everything here runs in the real MuJoCo world with the real extractors.

Data (the paper: "the end-effector configurations are either collected by human
tele-operation or generated randomly"). A *recording* is one lockstep run of random
end-effector motion (:class:`~rtdom.tasks.recorder.RandomMotionController`: targets drawn
uniformly in the safety envelope's boxes, at most ``step_m`` per tick, through the loop, IK
and servo as in the daemon) on a fresh world reset with the recording's seed. Every control
tick (30 Hz) renders the camera frame once and extracts HOW, HOG and the colour histogram
from it through the perception pipeline (no segmentation: ``[perception.segmentation]`` as
the task's file has it); ``r`` is the measured TCP positions [left xyz; right xyz] in the
robot base frame [m]. HOW+HOG is the concatenation of the two blocks, each divided by the RMS
norm of its feature change over the training pairs (without it the larger block alone would
decide the sparse fit; for a single block the scale changes nothing, the coder's λ being
relative to the query).

Tasks. ``--task`` takes the catalogue's tasks (their objects' worlds) and the table tasks of
:mod:`rtdom.tasks.table_tasks` (the paper's benchmarks 4-6 on the cloth lying on the table:
``cloth_flatten``, ``cloth_place``, ``cloth_fold``; each records in its own envelope, and a
flattening recording first runs the seed's crumpling script, frames not kept). The closed
loop (``--episodes``) takes the catalogue's tasks and the table tasks (it also reports the
table task's own success test on the cloth at each episode's end; a flattening episode starts
from its seed's crumpled cloth, made through the loop first). The
human tasks of :mod:`rtdom.tasks.human_tasks` (benchmarks 1-3 with the scripted human moving:
``human_fold``, ``human_multi_fold``, ``human_follow``) record in their own envelope with the
human walking; their closed loop tests the TCPs' configuration relative to the human's hands
and, for multi-goal folding, takes the goals in turn.

Seeds. The dictionary is built from recordings on :data:`TRAIN_SEEDS`; α and ``N_dic`` were
chosen on recordings of :data:`TUNING_SEEDS` (``--seed 400``, and the sparsity figure by
default); the table is measured on recordings of held-out seeds from
:data:`~rtdom.tasks.catalogue.HELD_OUT_FIRST_SEED`, which no choice used.

Per-frame success (the paper's Table "Comparison between deformable object features": "the
success rate of the manipulator in moving towards the goal configuration based on the
velocity computed using those features … the number of goals equals the number of frames").
Each frame ``t`` of a held-out recording gets one goal: the frame ``g = t ± k`` of the same
recording, ``k`` drawn uniformly in :data:`GOAL_LAG_TICKS` (forward when it fits, else
backward), so the goal is a state the object really took, with its features ``s* = s_g`` and
its configuration ``r* = r_g``. The dictionary computes ``δr = H(η·(s* − s_t))``
(:class:`~rtdom.control.dictionary.SparseCoder` on the dictionary's ``Δs``, weights applied to
its ``Δr``; unsaturated). The frame is a *success* when that velocity reduces the distance to
the goal configuration:

    d/dτ ‖r_t + τ·δr − r*‖ at τ = 0  <  0   ⇔   δr · (r* − r_t) > 0

(:func:`moves_toward`). The criterion does not depend on η or the saturation (a positive
scale of δr), and a zero command (no word fits) is a failure. Frames whose goal is closer
than :data:`MIN_GOAL_DISTANCE_M` in configuration are not scored (no direction to move in;
counted as ``skipped``).

Velocity error (the paper's Fig. "Parameter selection …"): ``‖δr − δr*‖`` [m] with the query
at η = 1 (``δr = H(s* − s_t)``) and ``δr* = r* − r_t``, the configuration change that went with
that feature change; the median over the held-out frames, per dictionary size and α. α here is
the coder's relative weight ``ρ`` (``λ = ρ·‖D_s q‖_∞``, see :mod:`rtdom.control.dictionary`).

Closed loop (``--episodes N``, instead of the table): N episodes per feature of the
dictionary controller driving the object through the daemon's loop in lockstep toward the
suite's goals, seeds from ``--seed``; success = the measured configuration within
``--tolerance-mm`` of the goal's for 15 ticks within ``--time-limit-s``
(:mod:`rtdom.tasks.eval_dictionary_loop`).

Recordings of several seeds run in a local pool of spawned worker processes (``--workers``),
as ``rtdom eval control`` does; ``--cache DIR`` keeps them as ``.npz`` so a second run (the
figure after the table) does not record again. Results are deterministic for the arguments.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import platform
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from rtdom.tasks.catalogue import HELD_OUT_FIRST_SEED, TASKS
from rtdom.tasks.eval_dictionary_loop import feature_config, task_object

__all__ = [
    "ALPHAS",
    "BLOCKS",
    "FEATURE_SETS",
    "GOAL_LAG_TICKS",
    "MIN_GOAL_DISTANCE_M",
    "SIZES",
    "TRAIN_SEEDS",
    "TUNING_SEEDS",
    "Recording",
    "block_scales",
    "closed_loop_table",
    "evaluate_frames",
    "feature_matrix",
    "goal_frames",
    "main",
    "moves_toward",
    "record",
    "sparsity_sweep",
    "task_object",
]

_J = TypeVar("_J")
_R = TypeVar("_R")

#: The image features extracted from every frame (one render, one pass).
BLOCKS: tuple[str, ...] = ("how", "hog", "color_hist")
#: The paper's four features, as blocks of :data:`BLOCKS`.
FEATURE_SETS: dict[str, tuple[str, ...]] = {
    "hog": ("hog",),
    "color_hist": ("color_hist",),
    "how": ("how",),
    "how_hog": ("how", "hog"),
}
#: Seeds of the recordings the dictionary is built from.
TRAIN_SEEDS: tuple[int, ...] = (300, 301)
#: Seeds α and N_dic were chosen on (never reported in the README's table).
TUNING_SEEDS: tuple[int, ...] = tuple(range(400, 410))
#: Goal frame ``t ± k`` with ``k`` uniform in this range [ticks at 30 Hz] (0.17–1 s).
GOAL_LAG_TICKS: tuple[int, int] = (5, 30)
#: Goals nearer than this in configuration (6-D TCP positions) are not scored [m].
MIN_GOAL_DISTANCE_M = 0.005
#: Defaults of the table: dictionary size and relative sparsity weight, chosen on the tuning
#: seeds with the sparsity figure (towel, HOW+HOG, seeds 400-401: the lowest median velocity
#: error, 27.19 mm, at N_dic = 200 and α = 0.005; success 95.5 % there, 97.5 % at 999 words
#: for five times the words). The controller's shipped ρ = 0.05 was the value before tuning.
DEFAULT_SIZE = 200
DEFAULT_ALPHA = 0.005
#: The sparsity figure's dictionary sizes and α values.
SIZES: tuple[int, ...] = (10, 20, 50, 100, 200, 500, 1000)
ALPHAS: tuple[float, ...] = (0.005, 0.02, 0.1, 0.3)
#: Active-set iterations per solve in the evaluation (the controller caps at 50 per tick and
#: warm-starts; a held-out frame is solved cold, so allow it to converge).
EVAL_MAX_ITER = 500


@dataclass(frozen=True)
class Recording:
    """Random end-effector motion of one seed: ``blocks[name]`` (N, D_name) features,
    ``R`` (N, 6) TCP positions [m] (robot base frame, [left; right]), ``invalid`` frames
    perception refused (skipped)."""

    task: str
    seed: int
    blocks: dict[str, np.ndarray]
    R: np.ndarray
    invalid: int

    @property
    def frames(self) -> int:
        return int(self.R.shape[0])


def _record_config(task: str) -> Any:
    return feature_config(task, BLOCKS)


def record(task: str, seed: int, frames: int, *, step_m: float = 0.003) -> Recording:
    """Record ``frames`` valid frames of random motion of task ``task``'s object, seed
    ``seed`` (module docstring). Runs in lockstep, one render per tick."""
    from rtdom.perception.spec import build_feature_set
    from rtdom.runtime.lockstep import make_lockstep
    from rtdom.tasks.recorder import FrameTally, random_motion_controller, valid_frames

    if frames < 2:
        raise ValueError(f"frames: must be >= 2 (got {frames})")
    from rtdom.tasks.table_tasks import start_script

    cfg = _record_config(task)
    fs = build_feature_set(cfg.perception, n_points=None)
    script = start_script(task, seed)
    ctrl = random_motion_controller(cfg, fs.dim, step_m=step_m, seed=seed, script=script)
    S: list[np.ndarray] = []
    R: list[np.ndarray] = []
    tally = FrameTally()
    with make_lockstep(cfg, controller=ctrl, seed=seed) as run:
        run.loop.start_command()
        for _ in range(0 if script is None else len(script)):  # the scripted start: not kept
            run.step()
        for sample in valid_frames(run, frames, tally):
            S.append(sample.values.copy())
            R.append(run.world.tcp_positions_base().reshape(6))
        slices = {b: run.features.features.slices[b] for b in BLOCKS}
    if len(S) < 2:
        raise RuntimeError(
            f"task {task} seed {seed}: {len(S)} valid frames ({tally.invalid} invalid)"
        )
    S_a = np.array(S)
    blocks = {b: S_a[:, sl] for b, sl in slices.items()}
    return Recording(task, seed, blocks, np.array(R), tally.invalid)


def _record_job(job: tuple[str, int, int, float, str | None]) -> Recording:
    task, seed, frames, step_m, cache = job
    path = None
    if cache is not None:
        path = Path(cache) / f"{task}_s{seed}_n{frames}_step{step_m * 1e3:g}mm.npz"
        if path.exists():
            with np.load(path) as z:
                blocks = {b: z[b] for b in BLOCKS}
                return Recording(task, seed, blocks, z["R"], int(z["invalid"]))
    rec = record(task, seed, frames, step_m=step_m)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        arrays: dict[str, Any] = {"R": rec.R, "invalid": rec.invalid, **rec.blocks}
        np.savez(tmp, **arrays)
        tmp.replace(path)
    return rec


def _pool_map(fn: Callable[[_J], _R], jobs: Sequence[_J], workers: int) -> list[_R]:
    """``fn`` over ``jobs``, in job order; ``workers`` > 1: a pool of spawned processes
    (MuJoCo and OpenCV are not fork-safe)."""
    if workers <= 1 or len(jobs) <= 1:
        return [fn(j) for j in jobs]
    with multiprocessing.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
        return list(pool.imap(fn, jobs, chunksize=1))


def record_many(
    jobs: Sequence[tuple[str, int, int, float, str | None]], workers: int
) -> list[Recording]:
    """The recordings of ``jobs`` ((task, seed, frames, step_m, cache)), in job order;
    ``workers`` > 1: a pool of spawned processes."""
    return _pool_map(_record_job, jobs, workers)


def block_scales(
    train: Sequence[Recording], seed: int = 0, n_pairs: int = 2000
) -> dict[str, float]:
    """Per block, the RMS norm of the feature change between random frame pairs of the
    training recordings (the unit HOW+HOG's blocks are divided by)."""
    rng = np.random.default_rng([7, seed])
    out = {}
    for b in BLOCKS:
        sq = []
        for rec in train:
            a = rng.integers(0, rec.frames, n_pairs)
            c = rng.integers(0, rec.frames, n_pairs)
            d = rec.blocks[b][a] - rec.blocks[b][c]
            sq.append(np.einsum("ij,ij->i", d, d))
        rms = math.sqrt(float(np.mean(np.concatenate(sq))))
        out[b] = rms if rms > 0.0 else 1.0
    return out


def feature_matrix(rec: Recording, feature: str, scales: dict[str, float]) -> np.ndarray:
    """The (N, D) features of set ``feature`` (:data:`FEATURE_SETS`), blocks scaled."""
    return np.hstack([rec.blocks[b] / scales[b] for b in FEATURE_SETS[feature]])


def goal_frames(R: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray, int]:
    """One goal frame per frame (module docstring): ``(t, g, skipped)`` with the scored
    frames ``t``, their goal frames ``g`` and how many frames were not scored (goal nearer
    than :data:`MIN_GOAL_DISTANCE_M`)."""
    n = R.shape[0]
    rng = np.random.default_rng([17, seed])
    lag = rng.integers(GOAL_LAG_TICKS[0], GOAL_LAG_TICKS[1] + 1, size=n)
    t = np.arange(n)
    g = np.where(t + lag < n, t + lag, t - lag)
    ok = (g >= 0) & (np.linalg.norm(R[g] - R[t], axis=1) >= MIN_GOAL_DISTANCE_M)
    return t[ok], g[ok], int(n - ok.sum())


def moves_toward(dr: np.ndarray, r: np.ndarray, r_goal: np.ndarray) -> np.ndarray:
    """The per-frame success: does velocity ``dr`` reduce the distance from configuration
    ``r`` to ``r_goal``? ``δr · (r* − r) > 0`` row-wise (arrays (n, A) or (A,)) [m]."""
    dr, r, r_goal = np.asarray(dr), np.asarray(r), np.asarray(r_goal)
    return np.sum(dr * (r_goal - r), axis=-1) > 0.0


def _commands(Ds: np.ndarray, Dr: np.ndarray, Q: np.ndarray, alpha: float) -> np.ndarray:
    """``δr`` (n, A) for queries ``Q`` (n, D), each solved cold to convergence."""
    from rtdom.control.dictionary import SparseCoder

    coder = SparseCoder(Ds, sparsity=alpha, max_iter=EVAL_MAX_ITER)
    w = np.zeros(Ds.shape[0])
    out = np.empty((Q.shape[0], Dr.shape[1]))
    for k in range(Q.shape[0]):
        w[:] = 0.0
        coder.code(Q[k], w)
        out[k] = Dr.T @ w
    return out


def evaluate_frames(
    Ds: np.ndarray,
    Dr: np.ndarray,
    S: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    g: np.ndarray,
    alpha: float,
) -> dict[str, Any]:
    """Per-frame success and velocity error of dictionary ``(Ds, Dr)`` on frames ``t`` with
    goals ``g`` of one recording (features ``S``, configurations ``R``)."""
    dR = _commands(Ds, Dr, S[g] - S[t], alpha)  # η = 1: scale does not change the direction
    ok = moves_toward(dR, R[t], R[g])
    err = np.linalg.norm(dR - (R[g] - R[t]), axis=1)
    return {"frames": int(t.size), "successes": int(ok.sum()), "velocity_errors_m": err}


def _build(
    train: Sequence[Recording],
    feature: str,
    scales: dict[str, float],
    size: int,
    seed: int,
    n_pairs: int,
    n_init: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """The dictionary of ``feature`` from the training recordings (pairs within each)."""
    from rtdom.control.dictionary import VisualFeedbackDictionary, sample_pairs

    rng = np.random.default_rng([23, seed])
    dS, dR = [], []
    per = max(1, n_pairs // len(train))
    for rec in train:  # pairs inside one recording: across worlds the states are unrelated
        a, b = sample_pairs(feature_matrix(rec, feature, scales), rec.R, per, rng)
        dS.append(a)
        dR.append(b)
    # The rest of VisualFeedbackDictionary.build (K-means, the nearest real word per
    # centre) on the pooled pairs: build() itself samples pairs of one stream only.
    Sd = np.vstack(dS)
    Rd = np.vstack(dR)
    keep = np.einsum("ij,ij->i", Sd, Sd) > 0.0
    Sd, Rd = Sd[keep], Rd[keep]
    from sklearn.cluster import KMeans

    km = KMeans(n_clusters=size, n_init=n_init, random_state=seed).fit(Sd)
    nearest = np.argmin(km.transform(Sd), axis=0)
    _, first = np.unique(nearest, return_index=True)
    chosen = nearest[np.sort(first)]
    d = VisualFeedbackDictionary(Sd[chosen], Rd[chosen])
    return d.Ds, d.Dr


def feature_table(
    train: Sequence[Recording],
    tests: Sequence[Recording],
    features: Sequence[str],
    *,
    size: int,
    alpha: float,
    seed: int = 0,
    n_pairs: int = 5000,
) -> dict[str, dict[str, Any]]:
    """Per feature: per-frame success over the test recordings and the velocity error."""
    scales = block_scales(train, seed)
    out: dict[str, dict[str, Any]] = {}
    for f in features:
        Ds, Dr = _build(train, f, scales, size, seed, n_pairs)
        frames = succ = skipped = 0
        errs = []
        per_seed = {}
        for rec in tests:
            t, g, sk = goal_frames(rec.R, rec.seed)
            S = feature_matrix(rec, f, scales)
            res = evaluate_frames(Ds, Dr, S, rec.R, t, g, alpha)
            frames += res["frames"]
            succ += res["successes"]
            skipped += sk
            errs.append(res["velocity_errors_m"])
            per_seed[rec.seed] = res["successes"] / max(1, res["frames"])
        e = np.concatenate(errs)
        out[f] = {
            "dim": int(Ds.shape[1]),
            "words": int(Ds.shape[0]),
            "frames": frames,
            "successes": succ,
            "success": succ / frames if frames else math.nan,
            "skipped": skipped,
            "velocity_error_p50_mm": float(np.median(e) * 1e3),
            "per_seed_success": per_seed,
        }
    return out


def sparsity_sweep(
    train: Sequence[Recording],
    tests: Sequence[Recording],
    feature: str,
    sizes: Sequence[int],
    alphas: Sequence[float],
    *,
    seed: int = 0,
    n_pairs: int = 5000,
) -> dict[str, Any]:
    """Median velocity error [mm] and per-frame success per (α, N_dic) on ``tests``."""
    scales = block_scales(train, seed)
    cases = []
    for rec in tests:
        t, g, _ = goal_frames(rec.R, rec.seed)
        cases.append((feature_matrix(rec, feature, scales), rec.R, t, g))
    err: dict[float, list[float]] = {a: [] for a in alphas}
    succ: dict[float, list[float]] = {a: [] for a in alphas}
    words = []
    for n in sizes:
        Ds, Dr = _build(train, feature, scales, n, seed, n_pairs, n_init=1)
        words.append(int(Ds.shape[0]))
        for a in alphas:
            e, ok, tot = [], 0, 0
            for S, R, t, g in cases:
                res = evaluate_frames(Ds, Dr, S, R, t, g, a)
                e.append(res["velocity_errors_m"])
                ok += res["successes"]
                tot += res["frames"]
            err[a].append(float(np.median(np.concatenate(e)) * 1e3))
            succ[a].append(ok / tot if tot else math.nan)
    return {
        "feature": feature,
        "sizes": list(sizes),
        "words": words,
        "alphas": list(alphas),
        "velocity_error_p50_mm": {str(a): v for a, v in err.items()},
        "success": {str(a): v for a, v in succ.items()},
    }


def _goal_job(job: tuple[str, int, float]) -> Any:
    from rtdom.tasks.eval_dictionary_loop import goal_state

    task, seed, tolerance_m = job
    return goal_state(task, seed, tolerance_m, BLOCKS)


def _episode_job(job: tuple[Any, ...]) -> dict[str, Any]:
    from rtdom.tasks.eval_dictionary_loop import run_dictionary_episode

    task, feature, goal, Ds, Dr, scales, alpha, time_limit_s, tolerance_m = job
    return run_dictionary_episode(
        task,
        feature,
        FEATURE_SETS[feature],
        goal,
        Ds,
        Dr,
        scales,
        alpha=alpha,
        time_limit_s=time_limit_s,
        tolerance_m=tolerance_m,
    )


def closed_loop_table(
    task: str,
    train: Sequence[Recording],
    features: Sequence[str],
    seeds: Sequence[int],
    *,
    size: int,
    alpha: float,
    n_pairs: int,
    time_limit_s: float,
    tolerance_m: float,
    workers: int,
    seed: int = 0,
) -> dict[str, Any]:
    """Per feature: the closed-loop summary and episodes (:mod:`rtdom.tasks.eval_dictionary_loop`)
    of the per-frame table's dictionary (built from ``train``) toward the goals of ``seeds``;
    one goal per seed (one render, every block), shared by the features."""
    from rtdom.tasks.eval_dictionary_loop import summarise_episodes

    scales = block_scales(train, seed)
    goals = _pool_map(_goal_job, [(task, s, tolerance_m) for s in seeds], workers)
    jobs: list[tuple[Any, ...]] = []
    words = {}
    for f in features:
        Ds, Dr = _build(train, f, scales, size, seed, n_pairs)
        words[f] = int(Ds.shape[0])
        jobs += [(task, f, g, Ds, Dr, scales, alpha, time_limit_s, tolerance_m) for g in goals]
    episodes = _pool_map(_episode_job, jobs, workers)
    out: dict[str, Any] = {}
    for f in features:
        eps = [e for e in episodes if e["feature"] == f]
        out[f] = {"words": words[f], **summarise_episodes(eps), "per_episode": eps}
    return out


def plot_sweep(sweep: dict[str, Any], title: str, path: Path) -> Path:
    """The sparsity figure: median ‖δr − δr*‖ against the dictionary size, one line per α."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for a in sweep["alphas"]:
        ax.plot(
            sweep["words"], sweep["velocity_error_p50_mm"][str(a)], marker="o", label=f"α = {a:g}"
        )
    ax.set_xscale("log")
    ax.set_xlabel("dictionary size N_dic [words]")
    ax.set_ylabel("median velocity error ‖δr − δr*‖ [mm]")
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rtdom eval dictionary", description=__doc__.splitlines()[0] if __doc__ else None
    )
    p.add_argument(
        "--task",
        default="towel_bend",
        help=f"comma-separated: {', '.join(TASKS)}, the table tasks cloth_flatten, cloth_place, "
        "cloth_fold, or the human tasks human_fold, human_multi_fold, human_follow",
    )
    p.add_argument(
        "--features", default="all", help=f"'all' or comma-separated: {', '.join(FEATURE_SETS)}"
    )
    p.add_argument("--seeds", type=int, default=8, help="held-out recordings per task")
    p.add_argument(
        "--seed",
        type=int,
        default=HELD_OUT_FIRST_SEED,
        help=f"first test seed (default {HELD_OUT_FIRST_SEED}: held out; "
        f"{TUNING_SEEDS[0]}: the tuning seeds)",
    )
    p.add_argument("--train-seeds", type=int, default=len(TRAIN_SEEDS), help="training recordings")
    p.add_argument("--frames", type=int, default=300, help="frames per training recording")
    p.add_argument("--test-frames", type=int, default=150, help="frames per test recording")
    p.add_argument("--step-mm", type=float, default=3.0, help="random motion's step per tick [mm]")
    p.add_argument("--size", type=int, default=DEFAULT_SIZE, help="N_dic (K-means centres)")
    p.add_argument("--alpha", type=float, default=DEFAULT_ALPHA, help="relative sparsity weight")
    p.add_argument("--pairs", type=int, default=5000, help="random index pairs sampled")
    p.add_argument("--json", default=None, help="write the results here")
    p.add_argument("--workers", type=int, default=2, help="recording worker processes")
    p.add_argument("--cache", default=None, help="keep recordings (.npz) in this folder")
    p.add_argument(
        "--sparsity-figure",
        default=None,
        metavar="PNG",
        help="instead of the table: velocity error against N_dic for several α (first "
        "task and feature; test seeds from --seed)",
    )
    p.add_argument(
        "--episodes",
        type=int,
        default=0,
        help="instead of the per-frame table: this many closed-loop episodes per feature "
        "(seeds from --seed; rtdom.tasks.eval_dictionary_loop)",
    )
    p.add_argument(
        "--time-limit-s",
        type=float,
        default=None,
        help="episodes: time limit [s] (default: the tuned one, 10 s)",
    )
    p.add_argument(
        "--tolerance-mm",
        type=float,
        default=None,
        help="episodes: configuration tolerance of success, 6-D [mm] (default: the tuned one, 10)",
    )
    p.add_argument("--sizes", default=",".join(map(str, SIZES)), help="figure: N_dic values")
    p.add_argument("--alphas", default=",".join(map(str, ALPHAS)), help="figure: α values")
    return p


def _fail(msg: str) -> int:
    print(f"rtdom eval dictionary: {msg}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    """Run the table (or the figure); module docstring. Exit 2 with one line on bad input."""
    a = parser().parse_args(argv)
    tasks = [n.strip() for n in a.task.split(",") if n.strip()]
    try:
        for n in tasks:
            task_object(n)
    except ValueError as exc:
        return _fail(str(exc))
    feats = (
        list(FEATURE_SETS) if a.features == "all" else [f.strip() for f in a.features.split(",")]
    )
    bad = [f for f in feats if f not in FEATURE_SETS]
    if bad:
        return _fail(f"unknown feature {bad[0]!r}; valid: {', '.join(FEATURE_SETS)}, all")
    if not tasks or a.seeds < 1 or a.train_seeds < 1 or a.frames < 2 or a.test_frames < 2:
        return _fail("need a task, --seeds >= 1, --train-seeds >= 1, frames >= 2")
    from rtdom.tasks import eval_dictionary_loop as cl

    time_limit_s = cl.DEFAULT_TIME_LIMIT_S if a.time_limit_s is None else a.time_limit_s
    tol_m = cl.DEFAULT_TOLERANCE_M if a.tolerance_mm is None else a.tolerance_mm * 1e-3
    if a.episodes < 0 or not (time_limit_s > 0.0 and math.isfinite(time_limit_s)):
        return _fail("need --episodes >= 0 and a positive, finite --time-limit-s")
    if not (tol_m > 0.0 and math.isfinite(tol_m)):
        return _fail("--tolerance-mm: must be a positive, finite length")
    if a.episodes and a.sparsity_figure:
        return _fail("--episodes and --sparsity-figure are separate runs: give one")
    from rtdom.tasks.human_tasks import HUMAN_TASKS
    from rtdom.tasks.table_tasks import TABLE_TASKS

    train_seeds = [TRAIN_SEEDS[0] + k for k in range(a.train_seeds)]
    test_seeds = list(range(a.seed, a.seed + (a.episodes or a.seeds)))
    if set(train_seeds) & set(test_seeds):
        return _fail("the test seeds overlap the training seeds")
    step_m = a.step_mm * 1e-3
    t0 = time.perf_counter()
    doc: dict[str, Any] = {
        "machine": {"node": platform.node(), "python": platform.python_version()},
        "args": vars(a),
        "train_seeds": train_seeds,
        "test_seeds": test_seeds,
        "tasks": {},
    }
    if a.sparsity_figure:
        tasks = tasks[:1]
    for task in tasks:
        jobs = [(task, s, a.frames, step_m, a.cache) for s in train_seeds]
        if not a.episodes:  # the episodes make their own goals: no test recordings
            jobs += [(task, s, a.test_frames, step_m, a.cache) for s in test_seeds]
        recs = record_many(jobs, a.workers)
        train, tests = recs[: len(train_seeds)], recs[len(train_seeds) :]
        invalid = sum(r.invalid for r in recs)
        print(
            f"{task}: recorded {len(train)} training x {a.frames} and {len(tests)} test x "
            f"{a.test_frames} frames ({invalid} invalid skipped), {time.perf_counter() - t0:.0f} s",
            flush=True,
        )
        if a.episodes:
            cl_table = closed_loop_table(
                task,
                train,
                feats,
                test_seeds,
                size=a.size,
                alpha=a.alpha,
                n_pairs=a.pairs,
                time_limit_s=time_limit_s,
                tolerance_m=tol_m,
                workers=a.workers,
            )
            print(
                f"closed loop: {a.episodes} episodes per feature, seeds {test_seeds[0]}.."
                f"{test_seeds[-1]}, success = within {tol_m * 1e3:g} mm of "
                f"{'the hand-relative goal (each in turn)' if task in HUMAN_TASKS else 'r*'} for "
                f"{cl.HOLD_TICKS} ticks within {time_limit_s:g} s"
            )
            print(
                f"{'feature':11} {'words':>5} {'success':>14} {'time p50 [s]':>12} "
                f"{'final err p50 [mm]':>18} {'start p50 [mm]':>14} {'feat err p50':>12}"
            )
            for f, row in cl_table.items():
                print(
                    f"{f:11} {row['words']:5d} {row['converged']:>5}/{row['episodes']:<3} "
                    f"{100 * row['success']:5.1f}% {row['time_p50_s']:12.2f} "
                    f"{row['final_config_error_p50_mm']:18.2f} "
                    f"{row['start_config_error_p50_mm']:14.2f} {row['final_feature_error_p50']:12.3f}"
                    + (
                        f"   task's own test {row['task_successes']}/{row['episodes']}"
                        if task in TABLE_TASKS
                        else ""
                    )
                    + (
                        f"   goals met {row['stages_met']}/{row['stages']}"
                        if task in HUMAN_TASKS
                        else ""
                    )
                )
            doc["tasks"][task] = {
                "closed_loop": cl_table,
                "tolerance_m": tol_m,
                "time_limit_s": time_limit_s,
                "hold_ticks": cl.HOLD_TICKS,
            }
        elif a.sparsity_figure:
            sizes = [int(x) for x in a.sizes.split(",")]
            alphas = [float(x) for x in a.alphas.split(",")]
            sw = sparsity_sweep(train, tests, feats[0], sizes, alphas, n_pairs=a.pairs)
            print(f"{'alpha':>7} " + " ".join(f"{w:>7}" for w in sw["words"]) + "   (words)")
            for al in alphas:
                row = sw["velocity_error_p50_mm"][str(al)]
                print(f"{al:7g} " + " ".join(f"{v:7.2f}" for v in row) + "   median error [mm]")
                srow = sw["success"][str(al)]
                print(f"{'':7} " + " ".join(f"{100 * v:6.1f}%" for v in srow) + "   success")
            title = (
                f"{task}, {feats[0]}: seeds {test_seeds[0]}..{test_seeds[-1]}, "
                f"{sum(r.frames for r in tests)} frames"
            )
            path = plot_sweep(sw, title, Path(a.sparsity_figure))
            print(f"wrote {path}")
            doc["tasks"][task] = {"sweep": sw}
        else:
            table = feature_table(train, tests, feats, size=a.size, alpha=a.alpha, n_pairs=a.pairs)
            print(f"{'feature':11} {'dim':>5} {'words':>5} {'success':>16} {'err p50 [mm]':>12}")
            for f, row in table.items():
                print(
                    f"{f:11} {row['dim']:5d} {row['words']:5d} "
                    f"{row['successes']:>6}/{row['frames']:<5} {100 * row['success']:5.2f}% "
                    f"{row['velocity_error_p50_mm']:12.2f}"
                )
            doc["tasks"][task] = {"table": table}
    print(f"done in {time.perf_counter() - t0:.0f} s")
    if a.json:
        Path(a.json).write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
        print(f"wrote {a.json}")
    return 0
