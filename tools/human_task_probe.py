"""Can the human tasks' goals be reached while the human moves? The scripted tracker's figures.

For each human task (:mod:`rtdom.tasks.human_tasks`) and seed, on a fresh world of the task
(the scripted human walking): the grippers track each goal's hand-relative target
(:func:`~rtdom.tasks.human_tasks.track`: the hands read from the simulation every tick, the
target clipped to the envelope box, at most 4 mm per arm per tick) for
:data:`~rtdom.tasks.human_tasks.GOAL_TICKS` ticks per goal, as a goal state is made. Printed
per goal: the relative error at its start, its median and largest over the goal's last 60
ticks (2 s, the human still walking), and how far from their rest pose the hands ended.
Then the reach behind the partial fold: IK (cold, from the in-air home, tool down, as every
task holds it) to the hands' side at x 0.50-0.75 m and z 0.20 / 0.26 m, the position error
[mm] and whether it converged: a fold edge onto edge needs the TCPs at the hands (x ≥ 0.67 m).
This is what a controller that knows where the hands are achieves; the dictionary controller
sees only the camera. Seeds default to tuning seeds (never report a choice made on held-out
seeds)::

    .venv/bin/python tools/human_task_probe.py --seeds 0,1,2,3,4,5,6,7
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def measure(task: str, seed: int) -> tuple[list[tuple[float, float, float]], float]:
    """The figures of one task and seed (module docstring): per goal (start error, median and
    largest error over its last 60 ticks) [m], and how far from rest the hands ended [m]."""
    from rtdom.hal.world import World
    from rtdom.motion.kinematics import YumiKinematics
    from rtdom.tasks import human_tasks as ht
    from rtdom.tasks.study import study_config

    cfg = study_config(ht.get_human_task(task).obj)
    kin = YumiKinematics(cfg.ik)
    box = ht.envelope_box(cfg)
    goals = []
    with World(cfg.world) as w:
        w.reset(seed)
        h0 = ht.hands_base(w)
        for rel in ht.stage_offsets(task, seed):
            e0 = ht.relative_error(w.tcp_positions_base(), ht.hands_base(w), rel)
            e = np.array(ht.track(w, kin, rel, ht.GOAL_TICKS, box=box))
            goals.append((e0, float(np.median(e[-60:])), float(e[-60:].max())))
        moved = float(np.linalg.norm(ht.hands_base(w) - h0, axis=1).max())
    return goals, moved


def reach() -> None:
    """IK reach from the in-air home (module docstring), printed."""
    from table_cloth_probe import print_reach_grid  # tools/ is on sys.path when run

    from rtdom.config import Config
    from rtdom.hal.scene import HOME_Q_RAD
    from rtdom.motion.kinematics import YumiKinematics

    cfg = Config()
    kin = YumiKinematics(cfg.ik)
    zs = (0.20, 0.26)
    print("reach: IK from the in-air home, tool down, position error [mm], 'ok' = converged")
    print_reach_grid(kin, HOME_Q_RAD, (0.50, 0.55, 0.60, 0.65, 0.67, 0.70, 0.75), zs)
    env = cfg.envelope
    print(f"   envelope box x: {env.left_box_min_m[0]:g}..{env.left_box_max_m[0]:g} m (default)")


def main(argv: list[str] | None = None) -> int:
    from rtdom.tasks.human_tasks import HUMAN_TASKS

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--seeds", default="0,1,2,3,4,5,6,7", help="comma-separated world seeds")
    p.add_argument("--tasks", default=",".join(HUMAN_TASKS), help="comma-separated human tasks")
    a = p.parse_args(argv)
    seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    tasks = [t.strip() for t in a.tasks.split(",") if t.strip()]
    bad = [t for t in tasks if t not in HUMAN_TASKS]
    if bad or not seeds:
        p.error(f"unknown task {bad[0]!r}; valid: {', '.join(HUMAN_TASKS)}" if bad else "no seed")
    t0 = time.perf_counter()
    for task in tasks:
        worst = []
        for seed in seeds:
            goals, moved_m = measure(task, seed)
            cells = "; ".join(
                f"goal {k}: start {e0 * 1e3:.0f} mm, last 2 s p50 {p50 * 1e3:.1f} max {mx * 1e3:.1f} mm"
                for k, (e0, p50, mx) in enumerate(goals)
            )
            worst += [mx for _, _, mx in goals]
            print(
                f"{task} seed {seed}: {cells}; hands ended {moved_m * 1e3:.0f} mm from rest",
                flush=True,
            )
        print(f"{task}: worst hold error over the seeds {max(worst) * 1e3:.1f} mm")
    reach()
    print(f"done in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
