"""The paper's two analysis figures of FO-GPR: update time, and selective forgetting.

One long stream of learning pairs ``(δs, δr)`` from the world (an open-loop exploration of
``ticks`` control periods on the task's object: :func:`rtdom.tasks.study.explore_pairs`, the
grippers' random walk, which keeps coming back to where it was) is fed, pair by pair, to three
regressors with the same kernel and noise:

- ``fogpr``: FO-GPR, ``M`` points, the paper's selective forgetting;
- ``fifo``: the same set size ``M`` forgetting the oldest point;
- ``standard``: the standard GPR, unbounded, refitting the exact GP on every update
  (:class:`~rtdom.control.standard_gpr.StandardGPR`).

Before each update every model predicts the pair's ``δr`` from its ``δs`` (prequential, so the
error is always on a pair the model has not seen), and the update is timed. Figure 1: update
time per step, FO-GPR against standard GPR (bounded against growing); figure 2: the one-step
prediction error, FO-GPR against the standard GPR and FIFO forgetting of the same ``M``.

Units: inputs are divided by each feature's RMS change over the stream (what FO-GPR's
``input_scaling = "per_feature"`` does online), so ``σ_RBF = 1`` means one typical change;
kernel amplitude ``σ_f`` and noise ``σ_n`` are the task config's (``controller.fogpr``
``signal_std_m``, ``sigma_n``; all three models fit ``δr / σ_f`` with unit amplitude and noise
``σ_n / σ_f``, which is the same GP); errors in millimetres; zero mean function for all three
(the regressors themselves are compared, not the controllers). Times are this machine's
(``time.perf_counter_ns``), meaningful as a ratio between the models of one run.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["gp_analysis", "plot_gp_analysis", "summary"]


def gp_analysis(
    obj: str = "towel", seed: int = 1000, ticks: int = 600, max_size: int = 300
) -> dict[str, Any]:
    """Run the comparison (module docstring) and return per model the update times [µs] and
    the one-step prediction errors ‖δr̂ − δr‖ [mm], per step."""
    from rtdom.control.fogpr import FOGPR
    from rtdom.control.standard_gpr import StandardGPR
    from rtdom.tasks.study import explore_pairs, study_config

    cfg = study_config(obj)
    sigma_f = cfg.controller.fogpr.signal_std_m
    noise = cfg.controller.fogpr.sigma_n / sigma_f
    S, R = explore_pairs(cfg, seed, ticks)
    rms = np.sqrt(np.mean(S**2, axis=0))
    X = S / np.where(rms > 0.0, rms, 1.0)
    Y = R / sigma_f
    d, p = X.shape[1], R.shape[1]
    models: dict[str, Any] = {
        "fogpr": FOGPR(d, p, max_size=max_size, sigma_rbf=1.0, sigma_n=noise),
        "fifo": FOGPR(d, p, max_size=max_size, sigma_rbf=1.0, sigma_n=noise, forgetting="fifo"),
        "standard": StandardGPR(d, p, sigma_rbf=1.0, sigma_n=noise),
    }
    update_us: dict[str, list[float]] = {k: [] for k in models}
    error_mm: dict[str, list[float]] = {k: [] for k in models}
    for x, y in zip(X, Y, strict=True):
        for name, gp in models.items():
            mu, _ = gp.predict(x)
            error_mm[name].append(float(np.linalg.norm(mu - y)) * sigma_f * 1e3)
            t0 = time.perf_counter_ns()
            gp.update(x, y)
            update_us[name].append((time.perf_counter_ns() - t0) / 1e3)
    return {
        "object": obj,
        "seed": seed,
        "pairs": len(X),
        "max_size": max_size,
        "signal_std_m": sigma_f,
        "sigma_n_m": noise * sigma_f,
        "zero_predictor_error_mm": float(np.linalg.norm(R, axis=1).mean() * 1e3),
        "update_us": update_us,
        "error_mm": error_mm,
    }


def _smooth(v: list[float], n: int = 50) -> np.ndarray:
    a = np.asarray(v)
    c = np.cumsum(np.insert(a, 0, 0.0))
    k = np.minimum(np.arange(1, a.size + 1), n)
    return (c[1:] - c[np.arange(a.size) + 1 - k]) / k


def plot_gp_analysis(doc: dict[str, Any], out_dir: Path) -> list[Path]:
    """``gp_update_time.png`` and ``gp_forgetting.png`` of a :func:`gp_analysis` result."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    M = doc["max_size"]
    paths = []
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, label in (("fogpr", f"FO-GPR (M = {M})"), ("standard", "standard GPR")):
        t = doc["update_us"][name]
        ax.plot(np.arange(1, len(t) + 1), np.asarray(t) / 1e3, lw=0.8, label=label)
    ax.axvline(M, color="k", lw=0.8, ls="--")
    ax.set_yscale("log")
    ax.set_xlabel("step (learning pairs so far)")
    ax.set_ylabel("model update time [ms]")
    ax.set_title(f"update time per step ({doc['object']}, {doc['pairs']} pairs)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out_dir / "gp_update_time.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, label in (
        ("fogpr", f"FO-GPR, selective forgetting (M = {M})"),
        ("fifo", f"FIFO forgetting (M = {M})"),
        ("standard", "standard GPR (no forgetting)"),
    ):
        ax.plot(_smooth(doc["error_mm"][name]), lw=1.0, label=label)
    ax.axvline(M, color="k", lw=0.8, ls="--")
    ax.set_xlabel("step")
    ax.set_ylabel("one-step prediction error ‖δr̂ − δr‖ [mm] (mean of 50)")
    ax.set_title(f"selective forgetting ({doc['object']})")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out_dir / "gp_forgetting.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def summary(doc: dict[str, Any]) -> dict[str, dict[str, float]]:
    """Per model: median update time [µs] over the last 100 steps, and mean one-step error
    [mm] over the steps after the set filled (the forgetting regime)."""
    M = doc["max_size"]
    out = {}
    for name in doc["update_us"]:
        t = np.asarray(doc["update_us"][name])
        e = np.asarray(doc["error_mm"][name])
        out[name] = {
            "update_us_last100_p50": float(np.median(t[-100:])),
            "error_mm_after_M": float(e[M:].mean()) if e.size > M else float("nan"),
        }
    return out
