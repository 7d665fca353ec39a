"""The random-forest controller's action error: three readings and two yardsticks.

The paper (section "Random forest-based DOM controller", Eq. ``err``) profiles

.. math:: \\text{err} = \\sum_{\\langle O(c), r^*\\rangle} \\frac{1}{|r^*|\\,|D|}
          \\|r^* - \\pi(O(c))\\|^2

and reports "a relative action error of 0.4954 %". That is a *squared* error divided by
``|r*|``, so it is not a dimensionless ratio: its value depends on the unit of ``r*`` (the
paper does not give one) and on what ``|r*|`` is. Rather than pick one reading, every
evaluation prints each of them (rows of :data:`READINGS`), all with ``r*`` and ``π(s)`` in
the robot base frame [m] and ``e = π(s) − r*``:

1. ``relative_action_error`` [%] = 100 · mean ‖e‖ / ‖r*‖, the **norm ratio**: dimensionless,
   independent of the unit, the figure issue 13's targets are stated in.
2. The paper's Eq. ``err`` exactly as written, 100 · mean ‖e‖² / |r*|, in two readings of
   ``|r*|``:

   - ``paper_err`` [100 · m²]: ``|r*|`` the *dimension* of ``r*`` (6). This is how the
     paper's own notation reads: single bars count elements elsewhere in the same section
     (``|D|`` in this fraction, ``|θ| = |r*| Σ L_k``); it is also the ``err`` that
     :func:`rtdom.control.forest.train_forest` stores in a model's metrics. It is the mean
     squared error per coordinate, printed ×100 so it stands beside the paper's "%".
   - ``paper_err_norm`` [100 · m]: ``|r*|`` the Euclidean norm ‖r*‖, the other reading
     (a squared error over a length).

   Both scale with the unit of ``r*`` (in mm they would be 10⁶× and 10³× larger), which is
   why neither is a target here.
3. ``squared_relative_action_error`` [%] = 100 · Σ‖e‖² / Σ‖r*‖², the **squared ratio**:
   dimensionless but very forgiving when ``r*`` is far from the origin, since the error is
   squared against a squared norm dominated by the origin offset.

Each reading stands beside the same reading for two **yardsticks** on the same problems,
so nobody mistakes a weak metric for a strong result:

- the **constant predictor**: always the mean action of the model's training set
  (``train_action_mean`` in a model's metadata, written by DAgger). On its own training set
  its squared ratio has the closed form 100 · σ² / (‖r̄‖² + σ²) with σ² = mean ‖r* − r̄‖²
  (:func:`constant_closed_form`): small whenever the spread σ is small against ‖r̄‖;
- the **expert one sample late**: the expert's ``r*`` of sample ``t − 1`` used as the
  prediction at sample ``t`` (how far the expert itself moves in one sample period).

Two frame-free figures are kept beside them: ``mean_action_error_mm`` (mean ‖e‖) and
``task_scale_error_percent`` = 100 · RMS‖e‖ / RMS‖r* − mean r*‖ (100 % = no better than
the mean of the evaluated actions).

Pure array code; no MuJoCo. Used by :mod:`rtdom.tasks.dagger` (``rtdom train forest`` and
``rtdom eval forest``) and ``tools/forest_oracle.py``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

__all__ = [
    "PAPER_ERR_PERCENT",
    "READINGS",
    "Reading",
    "action_errors",
    "constant_closed_form",
    "constant_errors",
    "readings_table",
]

#: The paper's figure: "a relative action error of 0.4954 %" (Eq. ``err``, single-task).
PAPER_ERR_PERCENT = 0.4954


@dataclass(frozen=True)
class Reading:
    """One reading of the action error: its key in :func:`action_errors`, a printed label
    (with its formula) and its unit (the JSON ``unit``)."""

    key: str
    label: str
    unit: str


#: The readings printed side by side by ``rtdom eval forest``, in this order.
READINGS: tuple[Reading, ...] = (
    Reading("relative_action_error", "norm ratio 100·mean ‖e‖/‖r*‖", "percent"),
    Reading("paper_err", "Eq. err, |r*| = dim 6: 100·mean ‖e‖²/6", "100*m^2"),
    Reading("paper_err_norm", "Eq. err, |r*| = ‖r*‖: 100·mean ‖e‖²/‖r*‖", "100*m"),
    Reading("squared_relative_action_error", "squared ratio 100·Σ‖e‖²/Σ‖r*‖²", "percent"),
)


def action_errors(pred: np.ndarray, expert: np.ndarray) -> dict[str, float]:
    """Every reading of predictions ``pred`` against the expert's ``expert``, both ``(N, A)``
    [m] in one frame (the robot base frame): the keys of :data:`READINGS` plus
    ``mean_action_error_mm`` and ``task_scale_error_percent`` (module docstring).

    Raises ``ValueError`` naming the arguments when the shapes differ or are empty.
    """
    P = np.asarray(pred, dtype=np.float64)
    Y = np.asarray(expert, dtype=np.float64)
    if P.shape != Y.shape or P.ndim != 2 or P.shape[0] < 1 or P.shape[1] < 1:
        raise ValueError(f"pred, expert: need equal (N, A) shapes, got {P.shape}, {Y.shape}")
    e2 = np.sum((P - Y) ** 2, axis=1)  # ‖e‖² per sample [m²]
    e = np.sqrt(e2)
    norms = np.linalg.norm(Y, axis=1)
    spread = float(np.sqrt(np.mean(np.sum((Y - Y.mean(axis=0)) ** 2, axis=1))))
    rms = float(np.sqrt(np.mean(e2)))
    return {
        "relative_action_error": 100.0 * float(np.mean(e / norms)),
        "paper_err": 100.0 * float(np.mean(e2)) / Y.shape[1],
        "paper_err_norm": 100.0 * float(np.mean(e2 / norms)),
        "squared_relative_action_error": 100.0 * float(np.sum(e2) / np.sum(norms**2)),
        "mean_action_error_mm": 1000.0 * float(np.mean(e)),
        "task_scale_error_percent": 100.0 * rms / spread if spread > 0.0 else math.inf,
    }


def constant_errors(mean_action: np.ndarray, expert: np.ndarray) -> dict[str, float]:
    """The constant-predictor yardstick: :func:`action_errors` of predicting ``mean_action``
    (A,) [m] (the training set's mean action) for every row of ``expert`` (N, A) [m]."""
    c = np.asarray(mean_action, dtype=np.float64)
    Y = np.asarray(expert, dtype=np.float64)
    if c.ndim != 1 or Y.ndim != 2 or c.shape[0] != Y.shape[1]:
        raise ValueError(f"mean_action: need shape ({Y.shape[-1]},), got {c.shape}")
    return action_errors(np.broadcast_to(c, Y.shape), Y)


def constant_closed_form(train: np.ndarray) -> dict[str, float]:
    """The constant predictor's readings on its own training set ``train`` (N, A) [m], in
    closed form from its mean ``r̄`` and spread ``σ² = mean ‖r* − r̄‖²`` alone (the readings
    that have one): ``squared_relative_action_error`` = 100 σ² / (‖r̄‖² + σ²), since
    ``Σ‖r*‖² = N (‖r̄‖² + σ²)``; ``paper_err`` = 100 σ² / A; ``task_scale_error_percent`` =
    100. Used to check :func:`constant_errors` and to say why the squared ratio is weak."""
    Y = np.asarray(train, dtype=np.float64)
    mean = Y.mean(axis=0)
    var = float(np.mean(np.sum((Y - mean) ** 2, axis=1)))
    return {
        "squared_relative_action_error": 100.0 * var / (float(mean @ mean) + var),
        "paper_err": 100.0 * var / Y.shape[1],
        "task_scale_error_percent": 100.0,
    }


def readings_table(
    forest: Mapping[str, float],
    constant: Mapping[str, float] | None = None,
    expert_lag: Mapping[str, float] | None = None,
) -> str:
    """The printed comparison: one row per reading (:data:`READINGS`, then the mean error in
    mm), columns the forest, the constant predictor and the expert one sample late (``-``
    where a yardstick is missing), and the paper's figure where it applies (Eq. ``err``)."""
    cols = (forest, constant or {}, expert_lag or {})

    def cell(d: Mapping[str, float], key: str) -> str:
        return f"{d[key]:.4f}" if key in d else "-"

    width = max(len(r.label) for r in READINGS) + 2
    lines = [
        f"{'reading':<{width}} {'unit':>8} {'forest':>10} {'constant':>10} {'late expert':>11}"
        f" {'paper':>7}"
    ]
    rows = [(r.label, r.key, r.unit) for r in READINGS]
    rows.append(("mean ‖e‖", "mean_action_error_mm", "mm"))
    for label, key, unit in rows:
        paper = f"{PAPER_ERR_PERCENT}" if key.startswith("paper_err") else ""
        lines.append(
            f"{label:<{width}} {unit:>8} {cell(cols[0], key):>10} {cell(cols[1], key):>10} "
            f"{cell(cols[2], key):>11} {paper:>7}"
        )
    return "\n".join(lines)
