"""The suite's episodes on the tuning seeds, with controller variants (issue 12's diagnosis).

``rtdom eval control`` takes a contiguous seed range; the tuning seeds
(:data:`rtdom.tasks.catalogue.TUNING_SEEDS`: 0–7, 100–105, 200–209) are three. This runs the
same episodes (:func:`rtdom.tasks.eval_control.episode_specs`, :func:`run_episode`) on all
of them, for variants ``NAME`` (a suite controller) or ``NAME@LABEL:key=value,...`` (with
config overrides, dotted keys, TOML values), and prints each variant's summary and its time
to converge per seed (``-`` = not reached). Never use it on the held-out seeds.

    .venv/bin/python tools/eval_tuning.py --task sheet_bend \\
        --variants 'fogpr;jacobian;fogpr@neutral:controller.fogpr.residual_progress="neutral"'
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing
from typing import Any


def _run(spec: Any) -> Any:
    from rtdom.tasks.study import run_episode

    return run_episode(spec)


def main(argv: list[str] | None = None) -> int:
    from rtdom.tasks.catalogue import TUNING_SEEDS, get_task
    from rtdom.tasks.eval_control import CONTROLLERS, episode_specs
    from rtdom.tasks.study import merge_overrides, parse_overrides, summarise

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--task", default="sheet_bend", help="comma-separated task names")
    p.add_argument("--variants", default="fogpr;jacobian", help="';'-separated variants")
    p.add_argument("--workers", type=int, default=2)
    a = p.parse_args(argv)
    tasks = [get_task(t) for t in a.task.split(",")]
    specs = []
    for text in a.variants.split(";"):
        label, _, rest = text.partition(":")
        name = label.split("@")[0]
        if name not in CONTROLLERS:
            p.error(f"unknown controller {name!r}; valid: {', '.join(CONTROLLERS)}")
        base = CONTROLLERS[name]
        ov = merge_overrides(base.overrides, parse_overrides(rest))
        specs += episode_specs(
            tasks, [dataclasses.replace(base, name=label, overrides=ov)], TUNING_SEEDS
        )
    if a.workers > 1:
        with multiprocessing.get_context("spawn").Pool(a.workers) as pool:
            results = list(pool.imap(_run, specs, chunksize=1))
    else:
        results = [_run(s) for s in specs]
    groups: dict[str, list[Any]] = {}
    for r in results:
        groups.setdefault(r.variant, []).append(r)
    for key, rs in groups.items():
        s = summarise(rs)
        print(
            f"{key}: {s['reached']}/{s['episodes']} t50 {s['time_p50_s']:.2f} s "
            f"t90 {s['time_p90_s']:.2f} s, failed {s['failed_seeds']}"
        )
        print(
            "  "
            + " ".join(f"{r.seed}:{'-' if r.time_s is None else f'{r.time_s:.2f}'}" for r in rs)
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
