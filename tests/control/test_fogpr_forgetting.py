"""Selective forgetting removes i* = argmax_i Σ_j A[i, j], the point most like the others."""

from __future__ import annotations

import numpy as np
import pytest

from rtdom.control.fogpr import FOGPR, MethodName
from rtdom.control.synthetic import clustered_stream


def row_sums(S: np.ndarray, sigma_rbf: float, noise_variance: float) -> np.ndarray:
    """Σ_j A[i, j] with A = K + σ_n² I, computed from scratch."""
    d2 = ((S[:, None, :] - S[None, :, :]) ** 2).sum(-1)
    return (np.exp(-d2 / (2 * sigma_rbf**2)) + noise_variance * np.eye(len(S))).sum(1)


def as_set(S: np.ndarray) -> set[tuple[float, ...]]:
    return {tuple(row) for row in S}


@pytest.mark.parametrize("method", ["cholesky", "inverse"])
def test_forgets_the_point_the_criterion_names(method: MethodName) -> None:
    # On a line: a tight triple around 0.1 and two loners. The middle of the triple has the
    # largest covariance with the rest, so it is the one to forget.
    S0 = np.array([[0.0], [0.1], [0.2], [3.0], [6.0]])
    gp = FOGPR(1, 2, max_size=5, method=method)
    for x in S0:
        gp.update(x, np.array([x[0], -x[0]]))
    sums = row_sums(S0, gp.sigma_rbf, gp.noise_variance)
    assert int(np.argmax(sums)) == 1
    S_before, _ = gp.retained()
    assert gp.next_forget() is not None
    assert tuple(S_before[gp.next_forget()]) == (0.1,)
    gp.update(np.array([9.0]), np.array([9.0, -9.0]))
    S, R = gp.retained()
    assert as_set(S) == {(0.0,), (0.2,), (3.0,), (6.0,), (9.0,)}
    # the target left with its input
    assert {tuple(r) for r in R} == {(x, -x) for x in (0.0, 0.2, 3.0, 6.0, 9.0)}


def test_streaming_forgetting_matches_brute_force() -> None:
    """Over a clustered stream, each update removes exactly the brute-force argmax."""
    M = 40
    X, Y = clustered_stream(M + 300, 4, 3, seed=4)
    gp = FOGPR(4, 3, max_size=M)
    for i in range(M):
        gp.update(X[i], Y[i])
    checked = 0
    for i in range(M, M + 300):
        S, _ = gp.retained()
        sums = row_sums(S, gp.sigma_rbf, gp.noise_variance)
        expected = int(np.argmax(sums))
        second, first = np.sort(sums)[-2:]
        strict = first - second > 1e-9  # near-ties may legitimately go either way
        if strict:
            assert gp.next_forget() == expected
        gp.update(X[i], Y[i])
        S_after, _ = gp.retained()
        assert tuple(X[i]) in as_set(S_after)
        assert len(as_set(S) - as_set(S_after)) == 1
        if strict:
            assert as_set(S) - as_set(S_after) == {tuple(S[expected])}
            checked += 1
    assert checked > 250


def test_nothing_forgotten_below_capacity() -> None:
    gp = FOGPR(2, 1, max_size=10)
    X = np.random.default_rng(0).normal(size=(10, 2))
    for x in X:
        assert gp.next_forget() is None
        gp.update(x, np.array([1.0]))
    S, _ = gp.retained()
    assert as_set(S) == as_set(X)
    assert gp.stats.forgotten == 0
    assert gp.next_forget() is not None
