"""FO-GPR against its baselines: seeded lockstep episodes per (object, controller variant).

Each episode servos one object from home to a goal shape made open loop from gripper
offsets drawn from the stated range (:class:`rtdom.tasks.study.GoalRange`: bends, stretch,
rotation about the vertical, tilt, translation); a seed names the same goal for every
variant. Prints, per object and variant, the success rate, median / p90 time to converge,
final error, IK failures and envelope clamps; ``--json OUT`` writes every episode and the
summaries. ``--workers 2`` runs the episodes in a process pool (same seeds, same results).

A variant is ``LABEL`` (a registry controller name with the shipped defaults) or
``LABEL:key=value,key=value`` with config overrides (dotted keys, TOML values), e.g.
``fogpr_raw:controller.fogpr.standardise=false``; without ``controller.name`` the label's
first ``_``-separated word names the controller.

    .venv/bin/python tools/fogpr_study.py --objects towel,cloth,sheet --seeds 0-7 \
        --variants fogpr,jacobian,linear --workers 2 --json /tmp/study.json
    .venv/bin/python tools/fogpr_study.py --objects towel --seeds 100-131 --lag-ticks 2 \
        --noise 0.0005 --variants fogpr,jacobian
    .venv/bin/python tools/fogpr_study.py --objects towel --seeds 0-7 --explore-ticks 300 \
        --variants fogpr,"fogpr_offline:controller.fogpr.freeze_after=300"
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import multiprocessing
import platform
import sys
import time
from typing import Any


def parse_seeds(text: str) -> list[int]:
    """``"0-7,20"`` → [0, …, 7, 20]."""
    out: list[int] = []
    for part in filter(None, text.split(",")):
        lo, sep, hi = part.partition("-")
        out.extend(range(int(lo), int(hi) + 1) if sep else [int(lo)])
    return out


def parse_variant(text: str) -> tuple[str, dict[str, Any]]:
    from rtdom.tasks.study import parse_overrides

    label, _, rest = text.partition(":")
    overrides = parse_overrides(rest)
    ctl = overrides.setdefault("controller", {})
    ctl.setdefault("name", label.split("_")[0])
    return label, overrides


def _run(spec: Any) -> Any:
    from rtdom.tasks.study import run_episode

    return run_episode(spec)


def main(argv: list[str] | None = None) -> int:
    from rtdom.tasks.study import OBJECTS, EpisodeSpec, GoalRange, summarise

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--objects", default="towel,cloth,sheet", help=f"of {', '.join(OBJECTS)}")
    p.add_argument("--variants", default="fogpr,jacobian,linear", help="';'-separated variants")
    p.add_argument("--seeds", default="0-7", help="episode seeds, e.g. 0-7,20")
    p.add_argument("--ticks", type=int, default=600, help="ticks per episode at most (30 Hz)")
    p.add_argument("--tolerance", type=float, default=0.003, help="goal tolerance [feature units]")
    p.add_argument("--lag-ticks", type=int, default=0, help="features this many ticks old")
    p.add_argument("--noise", type=float, default=0.0, help="feature noise std [feature units]")
    p.add_argument("--explore-ticks", type=int, default=0, help="exploration phase first")
    p.add_argument(
        "--range-scale", type=float, default=1.0, help="scale of every goal-range interval"
    )
    p.add_argument("--workers", type=int, default=1, help="worker processes (1 = in process)")
    p.add_argument("--json", default=None, help="write episodes and summaries here")
    a = p.parse_args(argv)
    sep = ";" if ";" in a.variants else None
    variants = [parse_variant(v) for v in (a.variants.split(sep) if sep else _split(a.variants))]
    gr = GoalRange()
    if a.range_scale != 1.0:
        k = a.range_scale
        gr = GoalRange(**{f: (lo * k, hi * k) for f, (lo, hi) in vars(gr).items()})
    specs = [
        EpisodeSpec(
            obj,
            label,
            ov,
            seed,
            goal_range=gr,
            tolerance=a.tolerance,
            max_ticks=a.ticks,
            lag_ticks=a.lag_ticks,
            noise_std=a.noise,
            explore_ticks=a.explore_ticks,
        )
        for obj in a.objects.split(",")
        for label, ov in variants
        for seed in parse_seeds(a.seeds)
    ]
    t0 = time.perf_counter()
    results = []
    with contextlib.ExitStack() as stack:
        if a.workers > 1:
            pool = stack.enter_context(multiprocessing.get_context("spawn").Pool(a.workers))
            done = pool.imap(_run, specs, chunksize=1)  # in order: same output every run
        else:
            done = map(_run, specs)
        for r in done:
            results.append(r)
            print(
                f"  {r.obj} {r.variant} seed {r.seed}: "
                f"{'reached' if r.reached else 'FAILED'} after {r.ticks} ticks, "
                f"error {r.start_error:.4f} -> {r.final_error:.4f} (max {r.max_error:.4f})",
                file=sys.stderr,
                flush=True,
            )
    wall_s = time.perf_counter() - t0
    print(f"goal range: {gr.describe()}; tolerance {a.tolerance}; {a.ticks} ticks at most")
    print(
        f"lag {a.lag_ticks} ticks, noise {a.noise}, exploration {a.explore_ticks} ticks; "
        f"seeds {a.seeds}"
    )
    header = (
        f"{'object':7} {'variant':28} {'success':>9} {'t50 [s]':>8} {'t90 [s]':>8} "
        f"{'final50':>8} {'maxerr':>7} {'ik':>4} {'clamp':>6}  failed seeds"
    )
    print(header)
    summaries: dict[str, dict[str, Any]] = {}
    for obj in a.objects.split(","):
        for label, _ in variants:
            rs = [r for r in results if r.obj == obj and r.variant == label]
            s = summarise(rs)
            summaries[f"{obj}/{label}"] = s
            print(
                f"{obj:7} {label:28} {s['reached']:>3}/{s['episodes']:<3} {_f(s['time_p50_s']):>8} "
                f"{_f(s['time_p90_s']):>8} {s['final_error_p50']:8.4f} {s['max_error_max']:7.3f} "
                f"{s['ik_failures']:>4} {s['envelope_clamps']:>6}  {s['failed_seeds']}"
            )
    print(f"{len(specs)} episodes in {wall_s:.0f} s")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(
                {
                    "machine": {"node": platform.node(), "python": platform.python_version()},
                    "args": vars(a),
                    "goal_range": vars(gr),
                    "summaries": summaries,
                    "episodes": [r.to_dict() for r in results],
                },
                f,
                indent=1,
            )
    return 0


def _split(text: str) -> list[str]:
    """Split on the commas between variants (not those inside a variant's overrides)."""
    out: list[str] = []
    for part in text.split(","):
        if out and "=" in part and ":" not in part:
            out[-1] += "," + part
        else:
            out.append(part)
    return out


def _f(x: float) -> str:
    return "-" if math.isnan(x) else f"{x:.2f}"


if __name__ == "__main__":
    raise SystemExit(main())
