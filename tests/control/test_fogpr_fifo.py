"""FIFO forgetting: the baseline of the paper's selective-forgetting figure."""

from __future__ import annotations

import numpy as np
import pytest

from rtdom.control.fogpr import FOGPR


def _stream(n: int, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    S = rng.normal(scale=0.01, size=(n, 4))
    return S, np.tanh(S @ rng.normal(size=(4, 6)))


def test_fifo_keeps_the_newest_points_in_order_and_selective_does_not() -> None:
    M, n = 20, 57
    S, R = _stream(n)
    fifo = FOGPR(4, 6, max_size=M, sigma_rbf=0.01, forgetting="fifo")
    sel = FOGPR(4, 6, max_size=M, sigma_rbf=0.01)
    for gp in (fifo, sel):
        for ds, dr in zip(S, R, strict=True):
            gp.update(ds, dr)
    kept, _ = fifo.retained()
    np.testing.assert_allclose(kept, S[-M:], rtol=0, atol=1e-15)
    assert fifo.next_forget() == 0
    kept_sel, _ = sel.retained()
    assert not np.allclose(kept_sel, S[-M:])  # selective forgetting kept some older points
    # Both still are the exact GP on what they kept.
    for gp, Sk in ((fifo, kept), (sel, kept_sel)):
        exact = FOGPR(4, 6, max_size=M, sigma_rbf=0.01)
        _, Rk = gp.retained()
        for ds, dr in zip(Sk, Rk, strict=True):
            exact.update(ds, dr)
        q = S[5]
        np.testing.assert_allclose(gp.predict(q)[0], exact.predict(q)[0], rtol=1e-7, atol=1e-12)


def test_fifo_needs_the_cholesky_path_and_a_known_name() -> None:
    with pytest.raises(ValueError, match="fifo.*cholesky"):
        FOGPR(4, 6, forgetting="fifo", method="inverse")
    with pytest.raises(ValueError, match="forgetting"):
        FOGPR(4, 6, forgetting="lru")  # type: ignore[arg-type]
