"""Forest controllers under randomised human motion: closed-loop error over time, as a PNG.

    .venv/bin/python tools/plot_forest_robustness.py bent1.rtdom bent20.rtdom --task bent \\
        --problems 10 --seed 0 -o forest_robustness.png

The paper's figure "Robustness of the imitation learning algorithm": the controller trained
with one DAgger iteration against one trained with 20, in real-time interaction with a human
moving at random. Each model runs in the daemon's loop in lockstep with the simulated world
(:func:`rtdom.tasks.tracking.track_problems`: the shipped ``configs/forest_bent.toml`` or
``--config``, ``model_path`` and the task replaced), the policy started after one tick, for
``--ticks`` control periods on each of ``--problems`` held-out problems. Problem ``k`` of
``--seed S`` is the world seed :func:`rtdom.tasks.tracking.problem_world_seed` draws from the
evaluation's stream (``rtdom eval forest --seed S``), which no training episode uses; the
world seed alone draws the human's motion (targets uniform in a ball around the rest pose,
speed and dwell per move, within the paper's limits), so every model meets the same random
motions. Recorded per tick: ``‖r_TCP − r*‖`` [mm], the measured TCPs against the expert's
configuration for the human's hands (6-D, robot base frame).

Prints per model: the mean and p95 over all problems' ticks after the first ``--transit``
ticks (the move from the home pose), the mean over each half of that window, the mean over
all ticks, the worst problem's mean after
the transit, IK failures and controller exceptions, ticks the policy ran; then each problem's
mean after the transit per model. Plots the median over the problems and the interquartile
band against time, one colour per model. ``--json`` writes every per-tick series;
``--from-json A.json B.json`` runs nothing and shows the series saved by earlier runs together
(same task, problems, seed, ticks and transit), so a model added later need not rerun the
others.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "forest_bent.toml"
PROG = "plot_forest_robustness"


class _Parser(argparse.ArgumentParser):
    """Bad arguments: one line on stderr, exit 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: {message}\n")


def _label(path: Path, meta: dict[str, Any], policy: str) -> tuple[str, int | None]:
    rows = meta.get("dagger_iterations")
    n = len(rows) if isinstance(rows, list) and rows else None
    its = "? iterations" if n is None else f"{n} iteration{'s' if n != 1 else ''}"
    return f"{path.stem} ({its}, {policy})", n


def summary(errors_mm: np.ndarray, transit: int) -> dict[str, float]:
    """Figures of one model's (problems, ticks) error array [mm]."""
    after = errors_mm[:, transit:]
    half = after.shape[1] // 2
    return {
        "mean_after_transit_mm": float(after.mean()),
        # The window after the transit in two halves: does the error grow as the motion goes on?
        "mean_first_half_after_transit_mm": float(after[:, :half].mean()) if half else float("nan"),
        "mean_second_half_after_transit_mm": float(after[:, half:].mean()),
        "p95_after_transit_mm": float(np.percentile(after, 95)),
        "mean_all_ticks_mm": float(errors_mm.mean()),
        "worst_problem_mean_after_transit_mm": float(after.mean(axis=1).max()),
    }


def main(argv: list[str] | None = None) -> int:
    from rtdom.config import load
    from rtdom.control.forest import ForestModel
    from rtdom.tasks.cloth_tasks import get_task
    from rtdom.tasks.pool import check_ray, check_workers
    from rtdom.tasks.tracking import forest_config, problem_world_seed, track_problems

    p = _Parser(prog=PROG, description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("models", nargs="*", type=Path, help="forest model files (rtdom train forest)")
    p.add_argument(
        "--from-json",
        nargs="+",
        type=Path,
        default=None,
        metavar="JSON",
        help="run nothing: table and figure of the series saved by earlier --json runs (their "
        "models in order; the files must share task, problems, seed, ticks and transit)",
    )
    p.add_argument("--task", default=None, help="task (default: the config's forest task)")
    p.add_argument("--problems", type=int, default=10, help="held-out problems (default 10)")
    p.add_argument("--seed", type=int, default=0, help="evaluation seed of the problems (0)")
    p.add_argument("--ticks", type=int, default=300, help="control ticks (default 300: 10 s)")
    p.add_argument("--transit", type=int, default=100, help="ticks left out of 'after transit'")
    p.add_argument("--config", default=str(CONFIG), help="config (default: forest_bent.toml)")
    p.add_argument("--workers", type=int, default=2, help="local worker processes (default 2)")
    p.add_argument("--ray", default=None, metavar="ADDRESS", help="run on this Ray cluster")
    p.add_argument("-o", "--output", type=Path, default=None, help="write the figure (PNG)")
    p.add_argument("--json", type=Path, default=None, help="write every per-tick series")
    a = p.parse_args(argv)
    if a.problems < 1:
        p.error(f"--problems: must be >= 1 (got {a.problems})")
    if a.seed < 0:
        p.error(f"--seed: must be >= 0 (got {a.seed})")
    if a.ticks < 1 or not 0 <= a.transit < a.ticks:
        p.error(f"--ticks >= 1 and 0 <= --transit < --ticks (got {a.ticks}, {a.transit})")
    if a.output is not None and a.output.suffix.lower() != ".png":
        p.error(f"--output: a .png file (got {str(a.output)!r})")
    if bool(a.models) == bool(a.from_json):
        p.error("give either model files or --from-json files")
    t0 = time.perf_counter()
    if a.from_json:
        try:
            head, results = _load_series(a.from_json)
        except ValueError as exc:
            p.error(str(exc))
        return _report(head, results, a.json, a.output, t0)
    try:
        check_workers(a.workers)
        check_ray(a.ray)
        cfg = load(a.config)
        task = get_task(a.task or cfg.controller.forest.task).name
        models = []
        for path in a.models:
            m = ForestModel.load(path)
            if task not in m.tasks:
                raise ValueError(f"{path}: the model has no task {task!r} (it has {m.tasks})")
            models.append((path, *_label(path, m.meta, m.policy)))
    except ValueError as exc:  # ModelFileError is a ValueError
        text = str(exc)
        p.error("--" + text if text.startswith(("workers:", "ray:")) else text)
    period_s = cfg.world.control_period_s
    seeds = [problem_world_seed(a.seed, k) for k in range(a.problems)]
    results: list[dict[str, Any]] = []
    for path, label, iterations in models:
        runs = track_problems(
            forest_config(cfg, str(path), task),
            task,
            a.ticks,
            seeds,
            workers=a.workers,
            ray_address=a.ray,
        )
        e = 1e3 * np.stack([r.errors_m for r in runs])  # (problems, ticks) [mm]
        results.append(
            {
                "model": str(path),
                "label": label,
                "iterations": iterations,
                "errors_mm": e,
                "ik_failures": sum(r.ik_failures for r in runs),
                "act_errors": sum(r.act_errors for r in runs),
                "unheld_ticks": sum(r.unheld_ticks for r in runs),
                **summary(e, a.transit),
            }
        )

    head = {
        "task": task,
        "problems": a.problems,
        "seed": a.seed,
        "ticks": a.ticks,
        "transit": a.transit,
        "control_period_s": period_s,
        "world_seeds": seeds,
    }
    return _report(head, results, a.json, a.output, t0)


#: The keys the series of several --json files must share to be shown together.
_SHARED = ("task", "problems", "seed", "ticks", "transit", "control_period_s", "world_seeds")


def _load_series(paths: list[Path]) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    head: dict[str, Any] | None = None
    results: list[dict[str, Any]] = []
    for path in paths:
        try:
            doc = json.loads(path.read_text())
            this = {k: doc[k] for k in _SHARED}
            models = doc["models"]
        except (OSError, json.JSONDecodeError, KeyError, TypeError) as exc:
            raise ValueError(f"{path}: not a --json file of this tool ({exc})") from None
        if head is None:
            head = this
        elif this != head:
            diff = [k for k in _SHARED if this[k] != head[k]]
            raise ValueError(f"{path}: other problems than {paths[0]} ({', '.join(diff)} differ)")
        for m in models:
            e = np.asarray(m["errors_mm"], dtype=float)
            results.append({**m, "errors_mm": e, **summary(e, int(head["transit"]))})
    assert head is not None  # at least one path (argparse nargs="+")
    return head, results


def _report(
    head: dict[str, Any],
    results: list[dict[str, Any]],
    json_out: Path | None,
    png: Path | None,
    t0: float,
) -> int:
    """Print the table and the per-problem means; write the JSON and the figure."""
    task, problems, seed = head["task"], head["problems"], head["seed"]
    ticks, transit, seeds = head["ticks"], head["transit"], head["world_seeds"]
    print(
        f"{task}: {problems} problems (evaluation seed {seed}), {ticks} ticks "
        f"({ticks * head['control_period_s']:.1f} s), after transit = ticks {transit}..{ticks - 1}"
    )
    w = max(len(r["label"]) for r in results)
    print(
        f"{'model':<{w}} {'mean after':>10} {'1st half':>8} {'2nd half':>8} {'p95 after':>10} "
        f"{'mean all':>9} {'worst pb':>9} {'IK fail':>7} {'act err':>7} {'policy ticks':>12}"
    )
    for r in results:
        print(
            f"{r['label']:<{w}} {r['mean_after_transit_mm']:>7.1f} mm "
            f"{r['mean_first_half_after_transit_mm']:>5.1f} mm "
            f"{r['mean_second_half_after_transit_mm']:>5.1f} mm "
            f"{r['p95_after_transit_mm']:>7.1f} mm {r['mean_all_ticks_mm']:>6.1f} mm "
            f"{r['worst_problem_mean_after_transit_mm']:>6.1f} mm {r['ik_failures']:>7} "
            f"{r['act_errors']:>7} {r['unheld_ticks']:>5}/{problems * ticks}"
        )
    print("mean after transit per problem [mm]: " + " | ".join(r["label"] for r in results))
    for k in range(problems):
        cells = " ".join(f"{r['errors_mm'][k, transit:].mean():8.1f}" for r in results)
        print(f"problem {k} (world seed {seeds[k]}): {cells}")
    if json_out is not None:
        doc = {**head, "models": [{**r, "errors_mm": r["errors_mm"].tolist()} for r in results]}
        json_out.write_text(json.dumps(doc, indent=1))
    if png is not None:
        plot(results, task, problems, seed, transit, head["control_period_s"], png)
        print(f"wrote {png}")
    print(f"wall time {time.perf_counter() - t0:.1f} s")
    return 0


def plot(
    results: list[dict[str, Any]],
    task: str,
    problems: int,
    seed: int,
    transit: int,
    period_s: float,
    out: Path,
) -> None:
    """Median and interquartile band over the problems against time, per model."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    top, start = 0.0, 0.0
    for k, r in enumerate(results):
        e = r["errors_mm"]
        t = period_s * np.arange(1, e.shape[1] + 1)
        q25, q50, q75 = np.percentile(e, [25, 50, 75], axis=0)
        ax.fill_between(t, q25, q75, color=f"C{k}", alpha=0.25, linewidth=0)
        ax.plot(t, q50, color=f"C{k}", label=f"{r['label']}: median, IQR band")
        top = max(top, float(q75[transit:].max()))
        start = max(start, float(q50[0]))
    ax.axvline(period_s * transit, color="0.4", linestyle=":", label="end of the transit")
    ax.set_xlabel("time since the policy started [s]")
    ax.set_ylabel("‖r_TCP − r*‖ [mm]")
    title = f"{task}: {problems} problems, random human motion (seed {seed})"
    # Scaled to the part after the transit; the move from the home pose starts off scale.
    ylim = 1.7 * top
    if start > ylim:
        title += f"\nthe transit from the home pose starts at {start:.0f} mm (off scale)"
    ax.set_title(title, fontsize=9)
    ax.set_ylim(0.0, ylim)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
