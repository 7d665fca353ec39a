"""How well can a forest learn the cloth expert at all? The random-forest ceiling with the
hands' exact positions as its input (an oracle state) instead of the camera frame.

Runs pure-expert episodes of a cloth task in the simulated world (no rendering), records the
human's hands (v2, v3, robot base frame [m]) and the expert's action r*, and fits a 100-tree
``RandomForestRegressor`` and a 5-nearest-neighbour regressor on the first N episodes for
growing N, evaluating on the last ``--test-episodes`` episodes. Prints the mean error [mm]
and the ``relative_action_error`` of :mod:`rtdom.tasks.dagger` [%]. This is the study behind
the README's random-forest section (issue 7): with the exact state the forest still needs far
more episodes than DAgger's budget to approach the paper's 0.4954 %.

    .venv/bin/python tools/forest_oracle.py --task bent --episodes 36 --test-episodes 4
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np


def main(argv: list[str] | None = None) -> int:
    from sklearn.ensemble import RandomForestRegressor
    from sklearn.neighbors import KNeighborsRegressor

    from rtdom.tasks.cloth_tasks import get_task
    from rtdom.tasks.dagger import ClothSampler, _world_seed, action_errors, default_config

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--task", default="bent", help="straight, bent or twisted")
    p.add_argument("--episodes", type=int, default=36, help="training episodes (largest N)")
    p.add_argument("--test-episodes", type=int, default=4, help="held-out episodes")
    p.add_argument("--samples", type=int, default=100, help="samples per episode")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    if a.episodes < 1 or a.test_episodes < 1 or a.samples < 2:
        p.error("--episodes, --test-episodes >= 1 and --samples >= 2")
    sampler = ClothSampler(default_config(), get_task(a.task))
    H: list[np.ndarray] = []
    Y: list[np.ndarray] = []
    E: list[int] = []
    t0 = time.perf_counter()
    try:
        for ep in range(a.episodes + a.test_episodes):
            sampler.reset(_world_seed(a.seed, 6, ep, 0))
            for _ in range(a.samples):
                H.append(sampler.hands_base().ravel())
                r_star = sampler.expert()
                Y.append(r_star)
                E.append(ep)
                sampler.execute(r_star)
    finally:
        sampler.close()
    Ha, Ya, Ea = np.array(H), np.array(Y), np.array(E)
    print(f"{len(H)} samples in {time.perf_counter() - t0:.0f} s ({a.task}, seed {a.seed})")
    test = Ea >= a.episodes
    sizes = sorted({n for n in (4, 8, 16, a.episodes) if n <= a.episodes})
    print(f"{'episodes':>8} {'model':>6} {'mean mm':>8} {'relative %':>10}")
    for n in sizes:
        train = Ea < n
        for name, model in (
            ("forest", RandomForestRegressor(100, random_state=0, n_jobs=1)),
            ("knn5", KNeighborsRegressor(min(5, int(train.sum())))),
        ):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                P = model.fit(Ha[train], Ya[train]).predict(Ha[test])
            e = action_errors(P, Ya[test])
            print(
                f"{n:>8} {name:>6} {e['mean_action_error_mm']:>8.1f} "
                f"{e['relative_action_error']:>10.2f}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
