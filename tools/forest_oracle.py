"""How well can a forest learn the cloth expert at all? The random-forest ceiling with the
hands' exact positions as its input (an oracle state) instead of the camera frame, and, with
``--how``, the same data seen through the camera's HOW feature.

Runs pure-expert episodes of a cloth task in the simulated world, records the human's hands
(v2, v3, robot base frame [m]) and the expert's action r*, and fits, on the first N episodes
for growing N, a 100-tree ``RandomForestRegressor`` and a 5-nearest-neighbour regressor on
the hands, evaluating on the last ``--test-episodes`` episodes. With ``--how`` every sample
also renders the 640 × 480 frame and extracts the 768-D HOW feature, and two more models are
fitted on it: ``rtdom`` (:func:`rtdom.control.forest.train_forest` with DAgger's parameters:
the paper's forest; ``--trees`` sets K) and ``ridge`` (linear least squares on the
standardised feature, α = 10: how much of r* the feature carries linearly), then the
controller's own ridge forms (``ForestTrainParams.policy``): ``rd-cv`` the map with its
cross-validated λ, ``rd+f`` with the forest on its residual. ``lag`` is the
one-sample-late expert on the test episodes (r* of the previous sample against r* now; see
:class:`rtdom.tasks.dagger.EvalResult`). Prints the mean error [mm] and the
``relative_action_error`` of :mod:`rtdom.tasks.dagger` [%]. This is the study behind the
README's random-forest section (issue 7).

    .venv/bin/python tools/forest_oracle.py --task bent --episodes 36 --test-episodes 4
    .venv/bin/python tools/forest_oracle.py --task bent --episodes 16 --test-episodes 4 --how
"""

from __future__ import annotations

import argparse
import time
import warnings
from dataclasses import replace
from typing import Any

import numpy as np


def main(argv: list[str] | None = None) -> int:
    from sklearn.ensemble import RandomForestRegressor
    from sklearn.linear_model import Ridge
    from sklearn.neighbors import KNeighborsRegressor

    from rtdom.control.forest import PolicyForm, train_forest
    from rtdom.tasks.cloth_tasks import get_task
    from rtdom.tasks.dagger import (
        ClothSampler,
        DaggerParams,
        _world_seed,
        action_errors,
        default_config,
    )

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--task", default="bent", help="straight, bent or twisted")
    p.add_argument("--episodes", type=int, default=36, help="training episodes (largest N)")
    p.add_argument("--test-episodes", type=int, default=4, help="held-out episodes")
    p.add_argument("--samples", type=int, default=100, help="samples per episode")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--how", action="store_true", help="also fit models on the HOW feature")
    p.add_argument("--trees", type=int, default=None, help="trees of the rtdom forest (default 10)")
    a = p.parse_args(argv)
    if a.episodes < 1 or a.test_episodes < 1 or a.samples < 2:
        p.error("--episodes, --test-episodes >= 1 and --samples >= 2")
    # The paper's forest (DAgger's parameters, its policy form whatever DAgger's default).
    forest_params = replace(DaggerParams().forest, policy="forest")
    if a.trees is not None:
        if a.trees < 1:
            p.error("--trees >= 1")
        forest_params = replace(forest_params, n_trees=a.trees)
    sampler = ClothSampler(default_config(), get_task(a.task))
    H: list[np.ndarray] = []
    S: list[np.ndarray] = []
    Y: list[np.ndarray] = []
    E: list[int] = []
    lag_prev: list[np.ndarray] = []
    lag_now: list[np.ndarray] = []
    t0 = time.perf_counter()
    try:
        for ep in range(a.episodes + a.test_episodes):
            sampler.reset(_world_seed(a.seed, 6, ep, 0))
            prev: np.ndarray | None = None
            for _ in range(a.samples):
                s = sampler.observe() if a.how else None
                r_star = sampler.expert()
                if ep >= a.episodes and prev is not None:
                    lag_prev.append(prev)
                    lag_now.append(r_star)
                prev = r_star
                if not a.how or s is not None:  # a refused frame is not a sample
                    H.append(sampler.hands_base().ravel())
                    S.append(s if s is not None else np.zeros(0))
                    Y.append(r_star)
                    E.append(ep)
                sampler.execute(r_star)
    finally:
        sampler.close()
    Ha, Sa, Ya, Ea = np.array(H), np.array(S), np.array(Y), np.array(E)
    print(f"{len(H)} samples in {time.perf_counter() - t0:.0f} s ({a.task}, seed {a.seed})")
    test = Ea >= a.episodes
    sizes = sorted({n for n in (4, 8, 16, a.episodes) if n <= a.episodes})
    print(f"{'episodes':>8} {'model':>6} {'input':>6} {'mean mm':>8} {'relative %':>10}")

    def row(n: int | str, name: str, source: str, P: np.ndarray, Yt: np.ndarray) -> None:
        e = action_errors(P, Yt)
        print(
            f"{n:>8} {name:>6} {source:>6} {e['mean_action_error_mm']:>8.1f} "
            f"{e['relative_action_error']:>10.2f}"
        )

    if lag_now:
        row("-", "lag", "-", np.array(lag_prev), np.array(lag_now))
    for n in sizes:
        train = Ea < n
        models: list[tuple[str, Any]] = [
            ("forest", RandomForestRegressor(100, random_state=0, n_jobs=1)),
            ("knn5", KNeighborsRegressor(min(5, int(train.sum())))),
        ]
        for name, model in models:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                P = model.fit(Ha[train], Ya[train]).predict(Ha[test])
            row(n, name, "hands", P, Ya[test])
        if not a.how:
            continue
        forest = train_forest(Sa[train], Ya[train], params=forest_params)
        row(n, "rtdom", "how", forest.predict_batch(Sa[test]), Ya[test])
        # Standardised, with the scale of near-constant bins floored at a tenth of the median
        # (a bin that never varied in training would otherwise blow up on a test frame).
        mu, sd = Sa[train].mean(axis=0), Sa[train].std(axis=0)
        sd = np.maximum(sd, 0.1 * float(np.median(sd)) + 1e-12)
        ridge = Ridge(alpha=10.0).fit((Sa[train] - mu) / sd, Ya[train])
        row(n, "ridge", "how", ridge.predict((Sa[test] - mu) / sd), Ya[test])
        # The controller's own policy forms (ForestTrainParams.policy): the ridge map with
        # its cross-validated λ, alone and with the forest on its residual.
        forms: tuple[tuple[PolicyForm, str], ...] = (("ridge", "rd-cv"), ("ridge+forest", "rd+f"))
        for form, label in forms:
            m = train_forest(Sa[train], Ya[train], params=replace(forest_params, policy=form))
            row(n, label, "how", m.predict_batch(Sa[test]), Ya[test])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
