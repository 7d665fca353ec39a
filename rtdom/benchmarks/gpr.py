"""Benchmark: FO-GPR update/predict latency against scikit-learn refits and the standard GPR.

All inputs come from :func:`rtdom.control.synthetic.clustered_stream` (clustered feature
velocities; Gram condition numbers of order 1e7-1e8 with the paper's σ_RBF = 0.6,
σ_n = 0.001), output dimension 6. Metrics (DESIGN.md JSON shape, latencies in µs):

- ``fogpr_update_M{M}_d{d}``: one :meth:`FOGPR.update` on a full set (selective forgetting
  plus insertion, drift checks and periodic refreshes included) for M ∈ {100, 300, 1000},
  d ∈ {4, 6, 135}; ``fogpr_predict_M{M}_d{d}``: one predictive mean and variance.
- ``sklearn_refit_M{M}_d{d}``: ``GaussianProcessRegressor(RBF(0.6), alpha=σ_n²,
  optimizer=None).fit`` on FO-GPR's retained set (what a refit-per-sample online GP costs);
  ``sklearn_predict_M{M}_d{d}``: its mean and standard deviation at one point;
  ``speedup_vs_sklearn_M{M}_d{d}``: sklearn refit p50 / FO-GPR update p50.
- ``standard_update_N{N}_d6`` / ``standard_predict_N{N}_d6``: the unbounded standard GPR
  (:class:`rtdom.control.standard_gpr.StandardGPR`) at N ∈ {100, 300, 1000, 2000} points,
  and ``sklearn_refit_N2000_d6``: the paper's cost-versus-N comparison.
- The representation decision at M = 300, d = 6: ``fogpr_inverse_update_M300_d6`` (the
  paper's explicit-inverse update with drift check and refresh), its
  ``fogpr_inverse_refresh_fraction_M300_d6``, ``fogpr_refresh_M300_d6`` (one full refresh of
  the Cholesky factor), ``gram_cond_M300_d6``, and ``*_mean_relerr`` / ``*_var_relerr``: the
  largest relative error of each representation's mean and variance against an exact GP
  (scipy Cholesky) on its own retained set, after the timed updates.

Usage: ``python -m rtdom.benchmarks.gpr --iterations 3000 --json out.json`` (about 20 s);
``--smoke`` for CI (about 2 s).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from scipy.linalg import cho_factor, cho_solve, solve_triangular
from scipy.spatial.distance import cdist
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF

from rtdom.benchmarks.common import parser
from rtdom.control.fogpr import FOGPR, PAPER_SIGMA_N, PAPER_SIGMA_RBF
from rtdom.control.standard_gpr import StandardGPR
from rtdom.control.synthetic import clustered_stream
from rtdom.stats import Report

SIZES_M = (100, 300, 1000)
INPUT_DIMS = (4, 6, 135)
STANDARD_SIZES_N = (100, 300, 1000, 2000)
OUTPUT_DIM = 6
#: Timed scikit-learn refits per size (full run); they dominate the run time at M = 1000.
SKLEARN_REFITS = {100: 200, 300: 100, 1000: 20, 2000: 5}
#: Timed standard-GPR updates per size (each is a full O(N³) refit).
STANDARD_UPDATES = {100: 100, 300: 50, 1000: 10, 2000: 5}
SMOKE_ITERATIONS = 10
ACCURACY_QUERIES = 50
SEED = 3


def _time_calls(fn: Callable[[int], object], n: int) -> np.ndarray:
    """Per-call durations of ``fn(i)``, i in range(n), in µs."""
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter_ns()
        fn(i)
        out[i] = (time.perf_counter_ns() - t0) * 1e-3
    return out


def _sklearn(S: np.ndarray, Y: np.ndarray) -> GaussianProcessRegressor:
    gp = GaussianProcessRegressor(
        RBF(length_scale=PAPER_SIGMA_RBF), alpha=PAPER_SIGMA_N**2, optimizer=None
    )
    return gp.fit(S, Y)


def exact_gp(
    S: np.ndarray, Y: np.ndarray, Q: np.ndarray, sigma_rbf: float, noise_variance: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """Exact zero-mean GP (scipy Cholesky) on (S, Y): mean (q × p), variance (q,), cond(A)."""
    g = -1.0 / (2.0 * sigma_rbf**2)
    A = np.exp(g * cdist(S, S, "sqeuclidean")) + noise_variance * np.eye(len(S))
    cond = float(np.linalg.cond(A))
    L = cho_factor(A, lower=True)
    Ks = np.exp(g * cdist(Q, S, "sqeuclidean"))
    V = solve_triangular(L[0], Ks.T, lower=True)
    return Ks @ cho_solve(L, Y), 1.0 - np.einsum("ij,ij->j", V, V), cond


def _relerr(gp: FOGPR, Q: np.ndarray) -> tuple[float, float, float]:
    """Largest relative mean and variance errors of ``gp`` against the exact GP, and cond."""
    S, Y = gp.retained()
    mu_ref, var_ref, cond = exact_gp(S, Y, Q, gp.sigma_rbf, gp.noise_variance)
    mean_err = var_err = 0.0
    for q, m_ref, v_ref in zip(Q, mu_ref, var_ref, strict=True):
        m, v = gp.predict(q)
        mean_err = max(mean_err, float(np.abs(m - m_ref).max() / np.abs(m_ref).max()))
        var_err = max(var_err, abs(v - float(v_ref)) / float(v_ref))
    return mean_err, var_err, cond


def _bench_fogpr_cell(
    report: Report, M: int, d: int, X: np.ndarray, Y: np.ndarray, n: int, refits: int
) -> None:
    """FO-GPR update/predict on a full set of size M, and sklearn on the same retained set."""
    gp = FOGPR(d, OUTPUT_DIM, max_size=M)
    for i in range(M):
        gp.update(X[i], Y[i])
    out = np.zeros(OUTPUT_DIM)
    upd = _time_calls(lambda i: gp.update(X[M + i], Y[M + i]), n)
    pred = _time_calls(lambda i: gp.predict(X[M + n + i], out=out), n)
    report.latency(f"fogpr_update_M{M}_d{d}", upd, "us")
    report.latency(f"fogpr_predict_M{M}_d{d}", pred, "us")
    S, R = gp.retained()
    sk = _sklearn(S, R)
    refit = _time_calls(lambda i: _sklearn(S, R), refits)
    sk_pred = _time_calls(
        lambda i: sk.predict(X[M + i : M + i + 1], return_std=True), max(refits, 20)
    )
    report.latency(f"sklearn_refit_M{M}_d{d}", refit, "us")
    report.latency(f"sklearn_predict_M{M}_d{d}", sk_pred, "us")
    report.value(
        f"speedup_vs_sklearn_M{M}_d{d}",
        float(np.median(refit) / np.median(upd)),
        "x (sklearn refit p50 / fogpr update p50)",
    )


def _bench_standard(
    report: Report, N: int, d: int, X: np.ndarray, Y: np.ndarray, updates: int
) -> None:
    """The unbounded standard GPR: ``updates`` refits ending at N points, then predictions."""
    std = StandardGPR(d, OUTPUT_DIM)
    start = N - updates
    std.extend(X[:start], Y[:start])
    upd = _time_calls(lambda i: std.update(X[start + i], Y[start + i]), updates)
    pred = _time_calls(lambda i: std.predict(X[N + i]), max(updates, 20))
    report.latency(f"standard_update_N{N}_d{d}", upd, "us")
    report.latency(f"standard_predict_N{N}_d{d}", pred, "us")


def _bench_decision(report: Report, X: np.ndarray, Y: np.ndarray, n: int) -> None:
    """Cholesky factor vs the paper's explicit inverse at M = 300, d = 6: cost and accuracy."""
    M, d = 300, X.shape[1]
    Q = X[-ACCURACY_QUERIES:]
    n_inv = min(n, 300)  # each inverse update may carry an O(M³) refresh
    chol = FOGPR(d, OUTPUT_DIM, max_size=M)
    inv = FOGPR(d, OUTPUT_DIM, max_size=M, method="inverse")
    for i in range(M):
        chol.update(X[i], Y[i])
        inv.update(X[i], Y[i])
    refreshes0 = inv.stats.refreshes
    upd = _time_calls(lambda i: inv.update(X[M + i], Y[M + i]), n_inv)
    report.latency(f"fogpr_inverse_update_M{M}_d{d}", upd, "us")
    report.value(
        f"fogpr_inverse_refresh_fraction_M{M}_d{d}",
        (inv.stats.refreshes - refreshes0) / n_inv,
        "refreshes per update",
    )
    for i in range(n):
        chol.update(X[M + i], Y[M + i])
    refresh = _time_calls(lambda i: chol.refresh(), max(5, n // 50))
    report.latency(f"fogpr_refresh_M{M}_d{d}", refresh, "us")
    mean_err, var_err, cond = _relerr(chol, Q)
    report.value(f"gram_cond_M{M}_d{d}", cond, "1")
    report.value(f"fogpr_mean_relerr_M{M}_d{d}", mean_err, "1")
    report.value(f"fogpr_var_relerr_M{M}_d{d}", var_err, "1")
    report.value(f"fogpr_max_drift_M{M}_d{d}", chol.stats.max_drift, "1 (|RᵀR − A| of a row)")
    mean_err, var_err, _ = _relerr(inv, Q)
    report.value(f"fogpr_inverse_mean_relerr_M{M}_d{d}", mean_err, "1")
    report.value(f"fogpr_inverse_var_relerr_M{M}_d{d}", var_err, "1")


def main(argv: list[str] | None = None) -> int:
    p = parser("FO-GPR update/predict latency vs scikit-learn refit and the standard GPR")
    p.add_argument(
        "--iterations", type=int, default=3000, help="FO-GPR calls timed per metric (full set)"
    )
    p.add_argument("--smoke", action="store_true", help="tiny run for CI (seconds)")
    args = p.parse_args(argv)
    n = SMOKE_ITERATIONS if args.smoke else args.iterations
    if n < 1:
        p.error("--iterations must be >= 1")
    sk_reps = {k: (1 if args.smoke else v) for k, v in SKLEARN_REFITS.items()}
    std_reps = {k: (1 if args.smoke else v) for k, v in STANDARD_UPDATES.items()}

    report = Report(
        "gpr",
        {
            "iterations": n,
            "output_dim": OUTPUT_DIM,
            "sigma_rbf": PAPER_SIGMA_RBF,
            "sigma_n": PAPER_SIGMA_N,
            "smoke": args.smoke,
        },
    )
    streams = {
        d: clustered_stream(max(SIZES_M) + 2 * n + ACCURACY_QUERIES, d, OUTPUT_DIM, seed=SEED + d)
        for d in INPUT_DIMS
    }
    for M in SIZES_M:
        for d in INPUT_DIMS:
            _bench_fogpr_cell(report, M, d, *streams[d], n, sk_reps[M])

    # The unbounded standard GPR as N grows (the paper's cost-versus-N figure), d = 6.
    d = 6
    X, Y = clustered_stream(max(STANDARD_SIZES_N) + 50, d, OUTPUT_DIM, seed=SEED + 100)
    for N in STANDARD_SIZES_N:
        _bench_standard(report, N, d, X, Y, std_reps[N])
    N = max(STANDARD_SIZES_N)
    refit = _time_calls(lambda i: _sklearn(X[:N], Y[:N]), sk_reps[N])
    report.latency(f"sklearn_refit_N{N}_d{d}", refit, "us")

    _bench_decision(report, *streams[6], n)
    return report.finish(args.json)


if __name__ == "__main__":
    raise SystemExit(main())
