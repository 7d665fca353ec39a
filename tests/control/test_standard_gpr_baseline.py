"""The unbounded standard GPR baseline: exact, growing, refitting on every update."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF

from rtdom.control.base import ControllerInputError
from rtdom.control.standard_gpr import StandardGPR
from rtdom.control.synthetic import clustered_stream


def test_matches_sklearn_and_grows_past_capacity() -> None:
    X, Y = clustered_stream(420, 6, 6, seed=9)
    gp = StandardGPR(6, 6, initial_capacity=16)
    gp.extend(X[:390], Y[:390])
    for i in range(390, 400):
        gp.update(X[i], Y[i])
    assert gp.size == 400  # beyond FO-GPR's M = 300: nothing is forgotten
    sk = GaussianProcessRegressor(RBF(0.6), alpha=1e-6, optimizer=None).fit(X[:400], Y[:400])
    mean_ref, std_ref = sk.predict(X[400:], return_std=True)
    for q, m_ref, s_ref in zip(X[400:], mean_ref, std_ref[:, 0], strict=True):
        m, v = gp.predict(q)
        np.testing.assert_allclose(m, m_ref, rtol=1e-6, atol=1e-6 * np.abs(m_ref).max())
        assert v == pytest.approx(s_ref**2, rel=1e-6)


def test_validates_inputs() -> None:
    gp = StandardGPR(2, 1)
    with pytest.raises(ControllerInputError, match="^ds:"):
        gp.update(np.array([np.nan, 0.0]), np.zeros(1))
    with pytest.raises(ValueError, match="^S:"):
        gp.extend(np.zeros((3, 3)), np.zeros((3, 1)))
    assert gp.size == 0
    mean, var = gp.predict(np.zeros(2))
    assert var == 1.0 and not mean.any()
