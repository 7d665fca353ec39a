"""The trained forest in the daemon's loop: how close the robot keeps the cloth task while the
human moves, against holding still (:mod:`rtdom.tasks.tracking`).

    .venv/bin/python tools/forest_tracking.py models/bent.rtdom --json out/tracking.json

Runs the shipped ``configs/forest_bent.toml`` (or ``--config``) with ``model_path`` replaced
by MODEL, twice on the same world seed: policy started, then never started. Prints the mean
and p95 of ``‖r_TCP − r*‖`` [mm] over all ticks and after the first ``--transit`` ticks (the
robot's first move from its home pose to the task's configuration), and the part of it no
policy can remove: the mean distance from r* to the nearest TCP pair the envelope allows
(boxes and separation band, :func:`rtdom.tasks.tracking.nearest_allowed`; nonzero for twisted,
whose r* crosses the arms). Beside each error, ``reachable_*``: the same figures of
``‖r_TCP − r*_allowed‖`` with r*_allowed that nearest allowed pair, the reading a controller
can meet (the same as the plain one wherever r* is allowed). ``--task`` sets both the expert
and the controller's task. ``--expert`` also runs the expert itself as the policy
(:class:`rtdom.tasks.tracking.ExpertPolicy`: the hands' r* through the same gain, envelope,
IK and servo) and prints its figures as ``expert_*``: what the loop leaves of a perfect
policy's error, the yardstick for the model's.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "forest_bent.toml"


def main(argv: list[str] | None = None) -> int:
    from rtdom.config import load
    from rtdom.stats import Report
    from rtdom.tasks.tracking import forest_config, nearest_allowed, track_expert

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("model", help="forest model file (rtdom train forest)")
    p.add_argument("--config", default=str(CONFIG), help="config (default: forest_bent.toml)")
    p.add_argument("--task", default=None, help="task (default: the config's forest task)")
    p.add_argument("--ticks", type=int, default=300, help="control ticks (default 300: 10 s)")
    p.add_argument("--transit", type=int, default=100, help="ticks left out of 'after transit'")
    p.add_argument("--seed", type=int, default=12345, help="world seed (the human's motion)")
    p.add_argument("--json", default=None, help="write the figures as JSON")
    p.add_argument("--expert", action="store_true", help="also run the expert itself as the policy")
    a = p.parse_args(argv)
    if a.ticks < 1 or not 0 <= a.transit < a.ticks:
        p.error("--ticks >= 1 and 0 <= --transit < --ticks")
    cfg = load(a.config)
    task = a.task or cfg.controller.forest.task
    # The controller runs the same task the expert is scored on (a single-task straight or
    # twisted model has no "bent", the shipped config's task).
    cfg = forest_config(cfg, a.model, task)
    rep = Report(
        f"forest tracking ({task})",
        {"model": a.model, "ticks": a.ticks, "seed": a.seed, "transit": a.transit},
    )
    allowed = None
    after = slice(a.transit, None)
    runs = [("forest", True, "model"), ("hold", False, "model")]
    if a.expert:
        runs.append(("expert", True, "expert"))
    for name, start, policy in runs:
        res = track_expert(cfg, task, a.ticks, a.seed, start=start, policy=policy)
        if allowed is None:  # the same seed, the same r* in both runs
            allowed = nearest_allowed(cfg.envelope, res.r_star_m)
        for prefix, e in (
            ("", 1e3 * res.errors_m),
            ("reachable_", 1e3 * np.linalg.norm(res.tcp_m - allowed, axis=1)),
        ):
            rep.value(f"{prefix}{name}_mean_error", float(e.mean()), "mm")
            rep.value(f"{prefix}{name}_mean_error_after_transit", float(e[after].mean()), "mm")
            rep.value(
                f"{prefix}{name}_p95_error_after_transit", float(np.percentile(e[after], 95)), "mm"
            )
        if name == "forest":
            # The part of the error no policy can remove: r* outside what the envelope allows
            # (twisted crosses the arms) is at least this far from any reachable TCP pair.
            out = 1e3 * np.linalg.norm(res.r_star_m - allowed, axis=1)
            rep.value("unreachable_mean_error_after_transit", float(out[after].mean()), "mm")
            rep.value("forest_unheld_ticks", res.unheld_ticks, "count")
            rep.value("forest_ik_failures", res.ik_failures, "count")
            rep.value("forest_act_errors", res.act_errors, "count")
    return rep.finish(a.json)


if __name__ == "__main__":
    raise SystemExit(main())
