"""``rtdom eval control``: the paper's online-control experiments as one reproducible suite.

Each (task, controller, seed) is one lockstep episode (:func:`rtdom.tasks.study.run_episode`:
the real loop, controllers, IK and envelope against the MuJoCo world, stepped in simulated
time, so an episode is deterministic for its spec). The tasks are the catalogue's
(:mod:`rtdom.tasks.catalogue`); the controllers (:data:`CONTROLLERS`) are

- ``fogpr``: FO-GPR as the object's configuration file ships it (the settings the README's
  table is measured with);
- ``gpr``: standard GPR, unbounded: the same GP with no forgetting within an episode (its
  ``max_size`` set to more pairs than the episode can make: one per tick);
- ``offline``: the same GP fitted once on the task's open-loop exploration phase, then frozen
  (the paper's online-versus-offline comparison); on a task with ``explore_online`` (towel
  folding) every controller takes in that exploration first, and the online ones keep
  learning;
- ``jacobian``: the adaptive-Jacobian baseline (Broyden update, damped inverse);
- ``linear``: the fixed linear servo.

Runs are independent, so they go to a pool (:class:`rtdom.tasks.pool.WorkerPool`, shared with
``rtdom train forest`` and ``rtdom eval forest``): local worker processes by default
(``--workers``, one per core), or an existing Ray cluster with ``--ray ADDRESS`` (Ray is an optional extra:
``pip install rtdom[ray]``). Results come back in the order of the specs whatever the backend,
so the same seeds give the same table in one process, in a local pool or on Ray.

Printed and written (``--json``) per task and controller: success rate (the task's criterion,
:meth:`~rtdom.tasks.catalogue.Task.succeeded`), median and p90 time to converge over the
successful episodes, median final feature error, IK failures and envelope clamps; the JSON
also holds every episode with its per-tick error. ``--plots DIR`` draws per task the feature
error against time (median and interquartile band per controller; an episode that ended keeps
its last error), and the paper's two analysis figures on a stream of ``--analysis-ticks``
pairs of the first task's object (:mod:`rtdom.tasks.gp_analysis`: update time of FO-GPR
against standard GPR; one-step prediction error under selective forgetting, no forgetting and
FIFO forgetting).

Exploration draws (``--draws K``, default 1). Given its goal an FO-GPR episode is still random
(its action is sampled around the GP's mean from a generator seeded with
``controller.fogpr.seed``, which is the episode's seed), so one 20-seed run is one draw of
that noise. With ``--draws K`` each (task, controller, seed) of a controller that is random
given the goal (:func:`~rtdom.tasks.study.random_given_goal`: ``fogpr``, ``gpr``,
``offline``) runs K times, draw ``k`` with the generator seed
:func:`~rtdom.tasks.study.explore_seed` ``(seed, k)`` (``seed`` itself for draw 0, so draw 0
is the episode without ``--draws``; ``seed + k·2³²``, SeedSequence entropy ``[seed, k]``,
after it: never another seed's draw 0). The goal, the exploration phase's walk, the world's
randomness stay the seed's. ``jacobian`` and ``linear`` are deterministic given the goal and
run once (the table's ``draws`` column says 1). The summary is over all seeds × draws
(success = reached / runs, t50 / t90 over the reached runs), with the spread over draws
beside it: the per-draw success counts and per-draw t50s, min–max. Whenever both ``fogpr``
and ``jacobian`` run, a paired line per task compares them seed by seed (:func:`paired`:
FO-GPR's median time over its draws against the Jacobian's, on the seeds both reached).

Traces (``--traces DIR``): every episode as an MCAP file of its own,
``DIR/<task>/<controller>/seed-<seed>.mcap`` (``seed-<seed>-draw-<k>.mcap`` for a draw
``k`` > 0; :func:`trace_name`; written by
:func:`rtdom.tasks.study.run_episode`, read by :func:`rtdom.tasks.study.read_trace`): the
loop's tick row of every tick (feature error, joint targets, commanded TCPs, mode, envelope
flags) as in a daemon run's ``recording.mcap``, the episode's result as one message at the
end, its spec in the metadata. One file per episode rather than one per suite run: an episode
is one run of the loop with its own clock from sim time 0, so each file is a run that
Foxglove (with ``configs/foxglove/rtdom.json``), ``tools/plot_run.py`` and
:func:`~rtdom.runtime.recording.read_run` open as they open a daemon run, and one episode can
be looked at without reading the suite. A worker writes its trace to a temporary file and
hands the bytes back with the result, so the traces land in ``DIR`` on the machine that runs
the suite, also on a Ray cluster. The ``--json`` document is unchanged (its per-tick errors
stay).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import platform
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rtdom.tasks.catalogue import HELD_OUT_FIRST_SEED, NOT_BUILT, TASKS, Task, get_task
from rtdom.tasks.pool import WorkerPool, check_ray, check_workers
from rtdom.tasks.study import (
    SEED_LIMIT,
    EpisodeResult,
    EpisodeSpec,
    merge_overrides,
    random_given_goal,
    study_config,
    summarise,
)

__all__ = [
    "CONTROLLERS",
    "ControllerVariant",
    "UnknownController",
    "episode_specs",
    "explores",
    "main",
    "paired",
    "run_specs",
    "summary_table",
    "trace_name",
]


class UnknownController(ValueError):
    """A controller name that is not in :data:`CONTROLLERS` (the message lists them)."""


@dataclass(frozen=True)
class ControllerVariant:
    """A controller of the suite: config overrides on the task's file, whether it is fitted
    on the exploration phase and frozen (``offline``), and whether the GP keeps every pair of
    the episode (``unbounded``: ``max_size`` = the episode's ticks + exploration + 1)."""

    name: str
    description: str
    overrides: dict[str, Any]
    offline: bool = False
    unbounded: bool = False


CONTROLLERS: dict[str, ControllerVariant] = {
    v.name: v
    for v in (
        ControllerVariant("fogpr", "FO-GPR, as shipped", {"controller": {"name": "fogpr"}}),
        ControllerVariant(
            "gpr",
            "standard GPR, no forgetting (M > the episode's pairs)",
            {"controller": {"name": "fogpr"}},
            unbounded=True,
        ),
        ControllerVariant(
            "offline",
            "FO-GPR fitted on the exploration phase, then frozen",
            {"controller": {"name": "fogpr"}},
            offline=True,
        ),
        ControllerVariant(
            "jacobian", "adaptive Jacobian (baseline)", {"controller": {"name": "jacobian"}}
        ),
        ControllerVariant("linear", "linear servo", {"controller": {"name": "linear"}}),
    )
}


def _names(text: str, valid: Iterable[str]) -> list[str]:
    if text == "all":
        return list(valid)
    return [n.strip() for n in text.split(",") if n.strip()]


def resolve_tasks(text: str) -> list[Task]:
    """``all`` or comma-separated task names → tasks (``UnknownTask`` names the valid ones)."""
    return [get_task(n) for n in _names(text, TASKS)]


def resolve_controllers(text: str) -> list[ControllerVariant]:
    """``all`` or comma-separated controller names → variants (:class:`UnknownController`)."""
    out = []
    for n in _names(text, CONTROLLERS):
        if n not in CONTROLLERS:
            raise UnknownController(
                f"unknown controller {n!r}; valid controllers: {', '.join(CONTROLLERS)}"
            )
        out.append(CONTROLLERS[n])
    return out


def explores(task: Task, ctl: ControllerVariant, seed: int = HELD_OUT_FIRST_SEED) -> bool:
    """Whether ``ctl``'s episodes of ``task`` are random given the goal, so that
    ``--draws`` runs them more than once (:func:`~rtdom.tasks.study.random_given_goal` of
    the episode's config)."""
    overrides = merge_overrides(task.episode_overrides(int(seed)), ctl.overrides)
    return random_given_goal(study_config(task.obj, overrides))


def episode_specs(
    tasks: Sequence[Task],
    controllers: Sequence[ControllerVariant],
    seeds: Sequence[int],
    *,
    time_limit_s: float | None = None,
    explore_ticks: int | None = None,
    draws: int = 1,
) -> list[EpisodeSpec]:
    """One spec per (task, controller, seed), in that nesting order (the table's order).
    ``time_limit_s`` / ``explore_ticks`` replace the tasks' own (smoke sizes). ``draws`` > 1:
    a controller that :func:`explores` gets that many specs per seed (draws 0..K−1, after
    each other); the others one (draw 0)."""
    if draws < 1:
        raise ValueError(f"draws: must be >= 1 (got {draws})")
    specs = []
    for task in tasks:
        limit = task.time_limit_s if time_limit_s is None else time_limit_s
        explore = task.explore_ticks if explore_ticks is None else explore_ticks
        max_ticks = round(limit * 30.0)
        for ctl in controllers:
            overrides = ctl.overrides
            # The offline GP's training data; with the task's ``explore_online`` also the
            # online controllers' initial exploration (the paper's towel folding).
            ctl_explore = explore if (ctl.offline or task.explore_online) else 0
            if ctl.unbounded:
                size = max_ticks + ctl_explore + 1
                overrides = {"controller": {**overrides["controller"], "fogpr": {"max_size": size}}}
            k = draws if draws > 1 and explores(task, ctl, int(seeds[0])) else 1
            for seed, draw in ((s, d) for s in seeds for d in range(k)):
                specs.append(
                    EpisodeSpec(
                        task.obj,
                        f"{task.name}/{ctl.name}",
                        merge_overrides(task.episode_overrides(int(seed)), overrides),
                        int(seed),
                        goal_range=task.goal_range,
                        tolerance=task.tolerance,
                        max_ticks=max_ticks,
                        explore_ticks=ctl_explore,
                        freeze_after_exploration=ctl.offline,
                        min_start_error=task.min_start_error,
                        tracked=task.tracked,
                        goal_targets=task.goal_targets(int(seed)),
                        draw=draw,
                    )
                )
    return specs


def _run_one(spec: EpisodeSpec) -> EpisodeResult:
    from rtdom.tasks.study import run_episode

    return run_episode(spec)


def _run_traced(spec: EpisodeSpec) -> tuple[EpisodeResult, bytes]:
    """The episode and its MCAP trace's bytes (written to a temporary file by the worker)."""
    from rtdom.tasks.study import run_episode

    with tempfile.TemporaryDirectory(prefix="rtdom-trace-") as d:
        path = Path(d) / "trace.mcap"
        result = run_episode(spec, trace=path)
        return result, path.read_bytes()


def trace_name(spec: EpisodeSpec) -> str:
    """The trace of ``spec`` under ``--traces DIR``: ``<task>/<controller>/seed-<seed>.mcap``,
    ``seed-<seed>-draw-<k>.mcap`` for an exploration draw ``k`` > 0."""
    draw = f"-draw-{spec.draw}" if spec.draw else ""
    return f"{spec.variant}/seed-{spec.seed}{draw}.mcap"


def run_specs(
    specs: Sequence[EpisodeSpec],
    *,
    workers: int = 1,
    ray_address: str | None = None,
    trace_dir: Path | None = None,
) -> Iterator[EpisodeResult]:
    """The episodes of ``specs``, yielded in the order of ``specs`` as they complete.

    ``workers`` > 1: a local pool of that many spawned processes (a fresh interpreter each:
    MuJoCo and OpenCV are not fork-safe once used). ``ray_address``: remote tasks on that
    Ray cluster (``"auto"``, ``"local"`` or ``host:port``); Ray must be installed.
    ``trace_dir``: write each episode's MCAP trace there (:func:`trace_name`) before
    yielding it."""
    if trace_dir is None:
        yield from _backend(_run_one, specs, workers, ray_address)
        return
    for spec, (result, data) in zip(
        specs, _backend(_run_traced, specs, workers, ray_address), strict=True
    ):
        path = trace_dir / trace_name(spec)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
        yield result


def _backend(
    fn: Callable[[EpisodeSpec], Any],
    specs: Sequence[EpisodeSpec],
    workers: int,
    ray_address: str | None,
) -> Iterator[Any]:
    with WorkerPool(workers, ray_address) as pool:
        yield from pool.map(fn, specs)


def summary_table(
    results: Sequence[EpisodeResult],
    tasks: Sequence[Task],
    controllers: Sequence[ControllerVariant],
) -> dict[str, dict[str, Any]]:
    """Per ``task/controller``: :func:`~rtdom.tasks.study.summarise` over all its runs (seeds
    × draws), with ``success`` and ``reached`` by the task's own criterion (``failed_seeds``:
    the seed of every failed run, a seed once per failed draw); and the spread over the
    exploration draws: ``draws`` (how many ran per seed), ``draw_reached`` (successes per
    draw), ``draw_time_p50_s`` (t50 of each draw's reached runs), ``failed_runs`` ([seed,
    draw] of each failed run)."""
    out: dict[str, dict[str, Any]] = {}
    for task in tasks:
        for ctl in controllers:
            key = f"{task.name}/{ctl.name}"
            rs = [r for r in results if r.variant == key]
            s = summarise(rs)
            ok = [task.succeeded(r) for r in rs]
            s["reached"] = sum(ok)
            s["success"] = sum(ok) / len(rs) if rs else math.nan
            s["failed_seeds"] = [r.seed for r, k in zip(rs, ok, strict=True) if not k]
            s["failed_runs"] = [[r.seed, r.draw] for r, k in zip(rs, ok, strict=True) if not k]
            draws = sorted({r.draw for r in rs})
            s["draws"] = len(draws)
            s["draw_reached"] = [
                sum(k for r, k in zip(rs, ok, strict=True) if r.draw == d) for d in draws
            ]
            s["draw_time_p50_s"] = [
                summarise([r for r in rs if r.draw == d])["time_p50_s"] for d in draws
            ]
            out[key] = s
    return out


def paired(
    results: Sequence[EpisodeResult], task: Task, a: str = "fogpr", b: str = "jacobian"
) -> dict[str, Any]:
    """Controller ``a`` against ``b`` on ``task``, seed by seed: each one's time on a seed is
    its median time to converge over its draws, a failed draw counting as slower than any
    time (so a seed counts as reached when more than half its draws reached); on the seeds
    both reached, how often ``a`` was faster / slower / equal and the median of ``a``'s time
    minus ``b``'s [s] (NaN when no seed was reached by both)."""

    def times(name: str) -> dict[int, float]:
        by_seed: dict[int, list[float]] = {}
        for r in results:
            if r.variant == f"{task.name}/{name}":
                t = r.time_s if task.succeeded(r) and r.time_s is not None else math.inf
                by_seed.setdefault(r.seed, []).append(t)
        return {seed: float(np.median(ts)) for seed, ts in by_seed.items()}

    ta, tb = times(a), times(b)
    both = sorted(s for s in ta.keys() & tb.keys() if math.isfinite(ta[s] + tb[s]))
    diff = [ta[s] - tb[s] for s in both]
    return {
        "a": a,
        "b": b,
        "seeds": len(ta.keys() & tb.keys()),
        "both_reached": len(both),
        "faster": sum(d < 0 for d in diff),
        "slower": sum(d > 0 for d in diff),
        "equal": sum(d == 0 for d in diff),
        "median_diff_s": float(np.median(diff)) if diff else math.nan,
        "diff_s": {str(s): round(d, 4) for s, d in zip(both, diff, strict=True)},
    }


def format_paired(task: str, p: dict[str, Any], draws: int) -> str:
    """One printed line of :func:`paired`."""
    over = f"{p['a']} median over {draws} draws" if draws > 1 else "one run each"
    diff = "-" if math.isnan(p["median_diff_s"]) else f"{p['median_diff_s']:+.2f} s"
    return (
        f"{task} paired {p['a']} - {p['b']} per seed ({over}): both reached "
        f"{p['both_reached']}/{p['seeds']} seeds; {p['a']} faster on {p['faster']}, slower on "
        f"{p['slower']}, equal on {p['equal']}; median paired difference {diff}"
    )


def format_table(summaries: dict[str, dict[str, Any]]) -> str:
    """The printed table (one row per task and controller)."""

    def f(x: float) -> str:
        return "-" if math.isnan(x) else f"{x:.2f}"

    def spread(xs: Sequence[Any], fmt: Callable[[Any], str]) -> str:
        real = [x for x in xs if not (isinstance(x, float) and math.isnan(x))]
        if not real:
            return "-"
        lo, hi = fmt(min(real)), fmt(max(real))
        return lo if lo == hi else f"{lo}-{hi}"

    names = [key.split("/") for key in summaries]
    tw = max([len("task"), *(len(t) for t, _ in names)])  # the longest name sets the column
    cw = max([len("controller"), *(len(c) for _, c in names)])
    # The spread over exploration draws: only when some row ran more than one (else the
    # table is the one without --draws).
    drawn = any(s.get("draws", 1) > 1 for s in summaries.values())
    extra = f" {'draws':>5} {'succ/draw':>9} {'t50/draw':>11}" if drawn else ""
    lines = [
        f"{'task':{tw}} {'controller':{cw}} {'success':>12} {'t50 [s]':>8} {'t90 [s]':>8} "
        f"{'final50':>8} {'ik':>4} {'clamps':>6}{extra}  failed seeds"
    ]
    for key, s in summaries.items():
        task, ctl = key.split("/")
        rate = f"{s['reached']}/{s['episodes']} {100 * s['success']:3.0f}%"
        failed = f"{s['failed_seeds']}"
        if drawn:
            per_seed = s["episodes"] // max(s["draws"], 1)
            succ = spread(s["draw_reached"], str) + f"/{per_seed}"
            extra = f" {s['draws']:>5} {succ:>9} {spread(s['draw_time_p50_s'], f):>11}"
            if s["draws"] > 1:  # each failed seed once, with how many of its draws failed
                seeds = sorted(set(s["failed_seeds"]))
                failed = ", ".join(
                    f"{x} ({s['failed_seeds'].count(x)}/{s['draws']})" for x in seeds
                )
        lines.append(
            f"{task:{tw}} {ctl:{cw}} {rate:>12} {f(s['time_p50_s']):>8} {f(s['time_p90_s']):>8} "
            f"{s['final_error_p50']:8.4f} {s['ik_failures']:>4} {s['envelope_clamps']:>6}"
            f"{extra}  {failed}"
        )
    return "\n".join(lines)


def write_plots(
    results: Sequence[EpisodeResult],
    tasks: Sequence[Task],
    controllers: Sequence[ControllerVariant],
    out_dir: Path,
    control_rate_hz: float = 30.0,
) -> list[Path]:
    """Per task, ``error_<task>.png``: feature error against time, the median and the
    interquartile band per controller (an episode that ended keeps its last error)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for task in tasks:
        fig, ax = plt.subplots(figsize=(7, 4))
        for ctl in controllers:
            rs = [r for r in results if r.variant == f"{task.name}/{ctl.name}" and r.errors]
            if not rs:
                continue
            n = max(len(r.errors) for r in rs)
            E = np.array([r.errors + [r.errors[-1]] * (n - len(r.errors)) for r in rs])
            t = np.arange(1, n + 1) / control_rate_hz
            q25, q50, q75 = np.percentile(E, [25, 50, 75], axis=0)
            (line,) = ax.plot(t, q50, label=f"{ctl.name} ({len(rs)})")
            ax.fill_between(t, q25, q75, color=line.get_color(), alpha=0.2)
        ax.axhline(task.tolerance, color="k", lw=0.8, ls="--", label="tolerance")
        ax.set_yscale("log")
        ax.set_xlabel("time after the goal [s]")
        ax.set_ylabel("feature error ‖s* − s‖")
        ax.set_title(f"{task.name}: {task.paper}")
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out_dir / f"error_{task.name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def _progress(k: int, n: int, r: EpisodeResult, t0: float) -> None:
    width = 24
    done = round(width * k / n)
    outcome = f"reached in {r.time_s:.2f} s" if r.time_s is not None else "failed"
    draw = f" draw {r.draw}" if r.draw else ""
    print(
        f"\r[{'#' * done}{'.' * (width - done)}] {k}/{n} {time.perf_counter() - t0:6.0f} s  "
        f"{r.variant} seed {r.seed}{draw}: {outcome}".ljust(100),
        end="" if k < n else "\n",
        file=sys.stderr,
        flush=True,
    )


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rtdom eval control", description=__doc__.splitlines()[0] if __doc__ else None
    )
    p.add_argument("--task", default="all", help=f"'all' or comma-separated: {', '.join(TASKS)}")
    p.add_argument(
        "--controller", default="all", help=f"'all' or comma-separated: {', '.join(CONTROLLERS)}"
    )
    p.add_argument("--seeds", type=int, default=20, help="number of seeds per task")
    p.add_argument(
        "--seed",
        type=int,
        default=HELD_OUT_FIRST_SEED,
        help=f"first seed (default {HELD_OUT_FIRST_SEED}: the held-out seeds)",
    )
    p.add_argument("--json", default=None, help="write summaries and episodes here")
    p.add_argument("--plots", default=None, help="write the PNG plots into this folder")
    p.add_argument(
        "--traces",
        default=None,
        metavar="DIR",
        help="write each episode's MCAP trace to DIR/<task>/<controller>/seed-<seed>.mcap "
        "(seed-<seed>-draw-<k>.mcap for a draw k > 0)",
    )
    p.add_argument(
        "--draws",
        type=int,
        default=1,
        metavar="K",
        help="exploration draws per seed for the controllers that are random given the goal "
        "(fogpr, gpr, offline); jacobian and linear run once (default 1)",
    )
    p.add_argument("--workers", type=int, default=2, help="local worker processes (1: in process)")
    p.add_argument("--ray", default=None, metavar="ADDRESS", help="run on this Ray cluster")
    p.add_argument(
        "--time-limit", type=float, default=None, help="replace the tasks' time limit [s]"
    )
    p.add_argument(
        "--explore-ticks",
        type=int,
        default=None,
        help="replace the tasks' exploration (the offline GP's; every controller's on towel_fold)",
    )
    p.add_argument(
        "--analysis-ticks",
        type=int,
        default=600,
        help="with --plots: length of the stream of the two GP analysis figures (0: skip)",
    )
    return p


def main(argv: list[str] | None = None, *, progress: Callable[..., None] | None = _progress) -> int:
    """Run the suite (module docstring). Exit 2 with one line on a bad task or controller."""
    a = parser().parse_args(argv)
    try:
        tasks = resolve_tasks(a.task)
        controllers = resolve_controllers(a.controller)
    except ValueError as exc:
        print(f"rtdom eval control: {exc}", file=sys.stderr)
        return 2
    if a.seeds < 1:
        print("rtdom eval control: --seeds must be >= 1", file=sys.stderr)
        return 2
    if a.draws < 1:
        print(f"rtdom eval control: --draws must be >= 1 (got {a.draws})", file=sys.stderr)
        return 2
    if a.draws > 1 and not (a.seed >= 0 and a.seed + a.seeds <= SEED_LIMIT):
        print("rtdom eval control: --draws > 1 needs seeds in [0, 2**32)", file=sys.stderr)
        return 2
    try:
        check_workers(a.workers)
        check_ray(a.ray)
    except ValueError as exc:
        print(f"rtdom eval control: --{exc}", file=sys.stderr)
        return 2
    seeds = list(range(a.seed, a.seed + a.seeds))
    specs = episode_specs(
        tasks,
        controllers,
        seeds,
        time_limit_s=a.time_limit,
        explore_ticks=a.explore_ticks,
        draws=a.draws,
    )
    t0 = time.perf_counter()
    results: list[EpisodeResult] = []
    with contextlib.suppress(KeyboardInterrupt):
        traces = Path(a.traces) if a.traces else None
        for r in run_specs(specs, workers=a.workers, ray_address=a.ray, trace_dir=traces):
            results.append(r)
            if progress is not None:
                progress(len(results), len(specs), r, t0)
    if len(results) < len(specs):
        print(f"interrupted after {len(results)} of {len(specs)} runs", file=sys.stderr)
        return 130
    wall_s = time.perf_counter() - t0
    summaries = summary_table(results, tasks, controllers)
    print(
        f"seeds {seeds[0]}..{seeds[-1]} ({len(seeds)} per task); {len(specs)} runs in {wall_s:.0f} s"
    )
    if a.draws > 1:
        many = sorted({k.split("/")[1] for k, s in summaries.items() if s["draws"] > 1})
        once = sorted({k.split("/")[1] for k, s in summaries.items() if s["draws"] == 1})
        print(
            f"{a.draws} exploration draws per seed for {', '.join(many) or '-'}; "
            f"once for {', '.join(once) or '-'} (deterministic given the goal)"
        )
    print(format_table(summaries))
    names = {c.name for c in controllers}
    pairs: dict[str, dict[str, Any]] = {}
    if {"fogpr", "jacobian"} <= names:
        for task in tasks:
            pairs[task.name] = paired(results, task)
            k = summaries[f"{task.name}/fogpr"]["draws"]
            print(format_paired(task.name, pairs[task.name], k))
    if NOT_BUILT and a.task == "all":
        print("not built: " + "; ".join(NOT_BUILT.values()))
    if a.traces:
        print(f"wrote {len(results)} episode traces under {a.traces}")
    analysis: dict[str, Any] | None = None  # the paper's two GP figures, on one stream
    if a.plots and a.analysis_ticks > 0:
        from rtdom.tasks import gp_analysis

        an = gp_analysis.gp_analysis(tasks[0].obj, seeds[0], a.analysis_ticks)
        analysis = {**an, "summary": gp_analysis.summary(an)}
        print(f"GP analysis ({an['object']}, {an['pairs']} pairs, M = {an['max_size']}):")
        for name, row in analysis["summary"].items():
            print(
                f"  {name:9} update p50 (last 100 steps) {row['update_us_last100_p50']:9.1f} us"
                f"   one-step error after M {row['error_mm_after_M']:.3f} mm"
            )
    if a.json:  # once, before any plot is drawn: a failed plot loses no run
        doc: dict[str, Any] = {
            "machine": {"node": platform.node(), "python": platform.python_version()},
            "args": vars(a),
            "seeds": seeds,
            "draws": a.draws,
            "tasks": {t.name: {"paper": t.paper, "features": t.features} for t in tasks},
            "controllers": {c.name: c.description for c in controllers},
            # Which controllers --draws runs more than once (random given the goal).
            "random_given_goal": {
                f"{t.name}/{c.name}": explores(t, c, seeds[0]) for t in tasks for c in controllers
            },
            "summaries": summaries,
            "paired": pairs,
            "episodes": [r.to_dict() for r in results],
        }
        if analysis is not None:
            doc["gp_analysis"] = analysis
        Path(a.json).write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
        print(f"wrote {a.json}")
    if a.plots:
        for path in write_plots(results, tasks, controllers, Path(a.plots)):
            print(f"wrote {path}")
    if analysis is not None:
        from rtdom.tasks import gp_analysis

        for path in gp_analysis.plot_gp_analysis(analysis, Path(a.plots)):
            print(f"wrote {path}")
    return 0
