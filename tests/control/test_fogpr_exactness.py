"""FO-GPR equals an exact GP on its retained set after long clustered streams.

The stream (``clustered_stream``) crowds inputs into three clusters along a 3-dimensional
subspace, which with σ_n = 0.001 drives the Gram matrix to a condition number near 1e8 —
where an explicit inverse maintained by rank-2 updates loses all accuracy. The reference is
scikit-learn's ``GaussianProcessRegressor`` with ``optimizer=None`` (same RBF length scale,
``alpha = σ_n²``) fitted on :meth:`FOGPR.retained`.
"""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF

from rtdom.control.fogpr import FOGPR
from rtdom.control.standard_gpr import StandardGPR
from rtdom.control.synthetic import clustered_stream

#: Relative agreement required of the mean (per query, against its largest component) and of
#: the variance (against itself).
RTOL = 1e-6
OUTPUT_DIM = 6
QUERIES = 40


def reference(gp: FOGPR, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """sklearn exact GP on gp's retained set (residuals of the linear mean, if any)."""
    S, R = gp.retained()
    W = gp.weights
    sk = GaussianProcessRegressor(
        RBF(length_scale=gp.sigma_rbf), alpha=gp.noise_variance, optimizer=None
    ).fit(S, R - S @ W.T)
    mean, std = sk.predict(Q, return_std=True)
    var = std[:, 0] ** 2  # the same for every output: one shared kernel
    K = sk.kernel_(S) + gp.noise_variance * np.eye(len(S))
    return mean + Q @ W.T, var, float(np.linalg.cond(K))


def assert_matches(gp: FOGPR, Q: np.ndarray, *, min_cond: float) -> None:
    mean_ref, var_ref, cond = reference(gp, Q)
    assert cond > min_cond, "the stream must make the Gram matrix ill-conditioned"
    for q, m_ref, v_ref in zip(Q, mean_ref, var_ref, strict=True):
        m, v = gp.predict(q)
        assert m.shape == (OUTPUT_DIM,)
        assert np.abs(m - m_ref).max() <= RTOL * np.abs(m_ref).max()
        assert abs(v - v_ref) <= RTOL * v_ref


@pytest.mark.parametrize("input_dim", [4, 6, 135])
def test_matches_exact_gp_after_20000_updates(input_dim: int) -> None:
    n = 20_000
    X, Y = clustered_stream(n + QUERIES, input_dim, OUTPUT_DIM, seed=input_dim)
    gp = FOGPR(input_dim, OUTPUT_DIM)  # paper defaults: M = 300, σ_RBF = 0.6, σ_n = 0.001
    for i in range(n):
        gp.update(X[i], Y[i])
    assert gp.size == 300
    stats = gp.stats
    assert stats.updates == n and stats.forgotten == n - 300
    assert stats.max_drift < 1e-13  # the factor itself never drifted
    assert_matches(gp, X[n:], min_cond=3e7)


def test_exact_without_periodic_refresh() -> None:
    """The Cholesky factor stays exact on its own: no refresh in 20,000 updates."""
    n = 20_000
    X, Y = clustered_stream(n + QUERIES, 6, OUTPUT_DIM, seed=11)
    gp = FOGPR(6, OUTPUT_DIM, refresh_every=0)
    for i in range(n):
        gp.update(X[i], Y[i])
    assert gp.stats.refreshes == 0
    assert_matches(gp, X[n:], min_cond=3e7)


def test_linear_mean_matches_exact_gp_on_residuals() -> None:
    n = 3000
    X, Y = clustered_stream(n + QUERIES, 6, OUTPUT_DIM, seed=5)
    gp = FOGPR(6, OUTPUT_DIM, mean="linear")
    for i in range(n):
        gp.update(X[i], Y[i])
    assert np.abs(gp.weights).max() > 0.1  # W was learned
    assert_matches(gp, X[n:], min_cond=1e6)


def test_equals_standard_gpr_until_full() -> None:
    """Below M both keep every point, so the two must agree (the paper's observation)."""
    X, Y = clustered_stream(250, 4, OUTPUT_DIM, seed=2)
    fo, std = FOGPR(4, OUTPUT_DIM), StandardGPR(4, OUTPUT_DIM)
    for x, y in zip(X[:200], Y[:200], strict=True):
        fo.update(x, y)
        std.update(x, y)
    for q in X[200:]:
        (m1, v1), (m2, v2) = fo.predict(q), std.predict(q)
        np.testing.assert_allclose(m1, m2, rtol=1e-8, atol=1e-10)
        assert v1 == pytest.approx(v2, rel=1e-6)
    std.update(X[200], Y[200])
    assert std.size == 201  # the baseline grows without bound


def test_inverse_method_detects_drift_and_refreshes() -> None:
    """The paper's explicit-inverse path needs its drift check on a clustered stream."""
    M = 60
    X, Y = clustered_stream(400 + QUERIES, 6, OUTPUT_DIM, seed=8)
    gp = FOGPR(6, OUTPUT_DIM, max_size=M, method="inverse", refresh_every=0)
    for i in range(400):
        gp.update(X[i], Y[i])
    stats = gp.stats
    assert stats.refreshes > 0  # drift was detected and repaired
    assert stats.max_drift > gp.inverse_drift_tol
    mean_ref, _, _ = reference(gp, X[400:])
    for q, m_ref in zip(X[400:], mean_ref, strict=True):
        m, _ = gp.predict(q)
        assert np.abs(m - m_ref).max() <= RTOL * np.abs(m_ref).max()
