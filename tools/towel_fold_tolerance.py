"""Measure the resolution of towel folding's 135-D FPFH: the figures behind its tolerance.

The tolerance of task (f) (:mod:`rtdom.tasks.catalogue`) comes from this tool. Per seed, on
the task's world: the grippers move open loop (IK, orientation held; 1.5 s ramp, 1.5 s settle)
to the seed's goal offsets (the task's goal range, as :func:`rtdom.tasks.study.run_episode`
draws them), and the feature there is the goal. Printed per seed: the goal's distance from the
home shape; the feature's own jitter over the goal's last 30 ticks (median, max: the same
shape measured again); the distance after a random 2 cm detour back to the same offsets (the
cloth's path dependence); and after moving ~1 cm and ~2 cm off the offsets. Seeds default to
tuning seeds (never report on these)::

    .venv/bin/python tools/towel_fold_tolerance.py --seeds 0,1,2,3,4,5,6,7
"""

from __future__ import annotations

import argparse

import numpy as np


def measure(seed: int) -> dict[str, float]:
    """The figures of one seed (module docstring)."""
    from rtdom.runtime.lockstep import make_lockstep
    from rtdom.tasks.catalogue import TASKS
    from rtdom.tasks.study import study_config

    task = TASKS["towel_fold"]
    arms = ("left", "right")
    with make_lockstep(study_config(task.obj)) as run:
        world, kin = run.world, run.loop.kin
        start = {a: kin.fk(a, world.joint_state(a)[0]) for a in arms}
        home = np.stack([start[a][:3, 3] for a in arms])
        s_home = run.features.capture().values.copy()
        goal_off = task.goal_range.offsets(seed, home)

        def move(o_from: np.ndarray, o_to: np.ndarray, ramp: int = 45, settle: int = 45):
            S = []
            for k in range(ramp + settle):
                o = o_from + min(1.0, (k + 1) / ramp) * (o_to - o_from)
                for i, arm in enumerate(arms):
                    T = start[arm]
                    r = kin.ik(arm, T[:3, 3] + o[i], world.joint_state(arm)[0], R_target=T[:3, :3])
                    world.set_joint_targets(arm, r.q_rad)
                world.step()
                S.append(run.features.capture().values.copy())
            return np.array(S)

        A = move(np.zeros((2, 3)), goal_off)
        g = A[-1]
        jitter = np.linalg.norm(A[-30:] - g, axis=1)
        rng = np.random.default_rng(seed)
        detour = goal_off + rng.normal(0.0, 0.02, (2, 3))
        move(goal_off, detour)
        back = move(detour, goal_off)[-1]
        off1 = goal_off + 0.01 * rng.normal(size=(2, 3)) / np.sqrt(3.0)
        e1 = move(goal_off, off1)[-1]
        off2 = goal_off + 0.02 * rng.normal(size=(2, 3)) / np.sqrt(3.0)
        e2 = move(off1, off2)[-1]
    return {
        "home_to_goal": float(np.linalg.norm(g - s_home)),
        "jitter_p50": float(np.median(jitter)),
        "jitter_max": float(jitter.max()),
        "after_detour": float(np.linalg.norm(back - g)),
        "off_1cm": float(np.linalg.norm(e1 - g)),
        "off_2cm": float(np.linalg.norm(e2 - g)),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--seeds", default="0,1,2,3,4,5,6,7", help="comma-separated seeds")
    a = p.parse_args(argv)
    for seed in (int(s) for s in a.seeds.split(",")):
        m = measure(seed)
        print(
            f"seed {seed}: home→goal {m['home_to_goal']:.3f}; goal's jitter p50 "
            f"{m['jitter_p50']:.3f} max {m['jitter_max']:.3f}; same offsets after a 2 cm detour "
            f"{m['after_detour']:.3f}; ~1 cm off {m['off_1cm']:.3f}; ~2 cm off {m['off_2cm']:.3f}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
