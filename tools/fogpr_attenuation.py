"""How much FO-GPR's residual GP shrinks its Jacobian mean, and why (issue 12, the sheet).

Runs one suite episode (``rtdom eval control``'s task and FO-GPR as shipped, or with
``--set key=value,...`` overrides of ``controller.fogpr``) and prints, from the episode's own
learning pairs and commands:

- ``|μ|/|m|``: the GP's command against its Jacobian mean's on the ticks whose query lies in
  the data (predictive variance < 0.9), and how often the progress guard fired there;
- the pairs' inverse residual ``δr − W·δs`` along the mean ``W·δs``, as a fraction of it
  (negative: the GP learns to cancel the mean);
- the forward fit ``δs ≈ Ĵ·δr`` per feature (R²) from the same tick's ``δr`` and from the last
  three ticks' (the object's response spread over several ticks), and the eigenvalues of
  ``Ĵ_fwd·H_inv`` (both least-squares fits on the pairs, scaled features): 1 for consistent
  forward and inverse maps, below 1 where the inverse regression is attenuated by the
  unexplained part of ``δs`` (regression dilution).

    .venv/bin/python tools/fogpr_attenuation.py --task sheet_bend --seed 206
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

import numpy as np


def main(argv: list[str] | None = None) -> int:
    from rtdom.control import fogpr as F
    from rtdom.tasks.catalogue import get_task
    from rtdom.tasks.eval_control import CONTROLLERS, episode_specs
    from rtdom.tasks.study import merge_overrides, parse_overrides, run_episode

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--task", default="sheet_bend")
    p.add_argument("--seed", type=int, default=206, help="a tuning seed")
    p.add_argument("--set", default="", help="controller.fogpr overrides, key=value,...")
    a = p.parse_args(argv)

    ticks: list[dict[str, float]] = []
    pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    act, learn = F.FOGPRController._act, F.FOGPRController._learn

    def traced_act(self: Any, s: np.ndarray, goal: np.ndarray, out: np.ndarray) -> Any:
        gp = self.gp
        m = gp._W @ (self.eta * (goal - s) / gp._scale)
        limited = self.limited
        mu, var = gp.predict(self.eta * (goal - s))
        mu = mu - self._mu0
        result = act(self, s, goal, out)
        ticks.append(
            {
                "mean": float(np.linalg.norm(m)),
                "mu": float(np.linalg.norm(mu)),
                "var": float(var),
                "limited": float(self.limited - limited),
            }
        )
        return result

    def traced_learn(self: Any, ds: np.ndarray, dr: np.ndarray) -> None:
        pairs.append((ds.copy(), dr.copy(), self.gp._W.copy(), self.gp._scale.copy()))
        learn(self, ds, dr)

    F.FOGPRController._act = traced_act  # type: ignore[method-assign]
    F.FOGPRController._learn = traced_learn  # type: ignore[method-assign]
    base = CONTROLLERS["fogpr"]
    extra = parse_overrides(",".join(f"controller.fogpr.{kv}" for kv in a.set.split(",") if kv))
    ctl = dataclasses.replace(base, overrides=merge_overrides(base.overrides, extra))
    r = run_episode(episode_specs([get_task(a.task)], [ctl], [a.seed])[0])
    print(f"{a.task} seed {a.seed}: reached {r.reached} after {r.ticks} ticks ({r.time_s} s)")

    inside = [t for t in ticks if t["var"] < 0.9 and t["mean"] > 0.0]
    ratio = np.array([t["mu"] / t["mean"] for t in inside])
    if len(ratio):
        q25, q50, q75 = np.percentile(ratio, [25, 50, 75])
        fired = np.mean([t["limited"] for t in inside])
        print(
            f"ticks with the query in the data: {len(inside)} of {len(ticks)}; |mu|/|mean| "
            f"median {q50:.2f} (quartiles {q25:.2f}, {q75:.2f}); guard fired on {fired:.0%}"
        )
    S = np.array([ds for ds, *_ in pairs])
    R = np.array([dr for _, dr, *_ in pairs])
    along = []
    for ds, dr, W, c in pairs:
        m = W @ (ds / c)
        if float(m @ m) > 0.0:
            along.append(float((dr - m) @ m / (m @ m)))
    q25, q50, q75 = np.percentile(along, [25, 50, 75])
    print(
        f"{len(pairs)} pairs: inverse residual along the mean, median {q50:+.2f} of the mean "
        f"(quartiles {q25:+.2f}, {q75:+.2f})"
    )
    Ss = S / np.sqrt((S**2).mean(axis=0))
    idx = np.arange(2, len(R))
    for lags in ((0,), (0, 1, 2)):
        X = np.hstack([R[idx - k] for k in lags])
        B = np.linalg.lstsq(X, Ss[idx], rcond=None)[0]
        r2 = 1.0 - ((Ss[idx] - X @ B) ** 2).sum(axis=0) / (Ss[idx] ** 2).sum(axis=0)
        print(f"forward fit from dr of ticks t-{max(lags)}..t: R^2 per feature {np.round(r2, 2)}")
    Jt = np.linalg.lstsq(R, Ss, rcond=None)[0]
    Ht = np.linalg.lstsq(Ss, R, rcond=None)[0]
    eig = np.sort(np.linalg.eigvals(Jt.T @ Ht.T).real)
    print(f"eigenvalues of J_fwd·H_inv (1 = consistent): {np.round(eig, 2)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
