"""The FO-GPR hot path allocates nothing per call beyond small fixed buffers.

Measured with tracemalloc (numpy reports its array buffers to it) over 1,000 updates and
predictions on a full set. Two bounds: nothing is retained (no growth across the calls), and
the largest transient stays far below one M × M array — numpy's ufunc iteration buffers of a
few tens of kB are the only thing allowed.
"""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from rtdom.control.fogpr import FOGPR, MeanName
from rtdom.control.synthetic import clustered_stream

M = 300
#: Net growth allowed over 1,000 calls [bytes]: about 1 kB is measured (one-off caches); a
#: leak of a single Python object per call would be 16 kB or more.
MAX_RETAINED_B = 4096
#: Largest transient allowed [bytes]: an M × M float64 array is 720 kB, an M × d one 14 kB.
MAX_TRANSIENT_B = 64 * 1024


@pytest.mark.parametrize("mean", ["zero", "linear"])
def test_update_and_predict_do_not_allocate(mean: MeanName) -> None:
    d, p = 6, 6
    X, Y = clustered_stream(M + 1200, d, p, seed=1)
    # refresh and drift check inside the measured window, too
    gp = FOGPR(d, p, max_size=M, mean=mean, refresh_every=400, check_every=10)
    out = np.zeros(p)
    for i in range(M + 100):  # fill, then warm every path (forgetting, refresh, check)
        gp.update(X[i], Y[i])
        gp.predict(X[i], out=out)
    gp.refresh()
    refreshes = gp.stats.refreshes
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        for i in range(M + 100, M + 1100):
            gp.update(X[i], Y[i])
            gp.predict(X[i], out=out)
        after, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert gp.stats.refreshes > refreshes  # the refresh path ran in the window
    assert after - before <= MAX_RETAINED_B
    assert peak - before <= MAX_TRANSIENT_B


def test_predict_writes_into_out() -> None:
    gp = FOGPR(3, 2, max_size=10)
    gp.update(np.array([0.1, 0.2, 0.3]), np.array([1.0, -1.0]))
    out = np.full(2, np.nan)
    mean, var = gp.predict(np.array([0.1, 0.2, 0.3]), out=out)
    assert mean is out
    np.testing.assert_allclose(out, [1.0, -1.0], atol=1e-5)
    assert 0.0 <= var < 1e-5


def test_controller_with_scaling_and_clip_does_not_allocate() -> None:
    """act (query clip) and learn (running scale, rescale + refresh) of the controller."""
    from rtdom.control.fogpr import FOGPRController

    d, p = 4, 6
    X, Y = clustered_stream(M + 1200, d, p, seed=2)
    X[:, 3] *= 1e-3  # a feature in other units, as the sheet's surface variation
    gp = FOGPR(d, p, max_size=M, sigma_rbf=1.0, signal_std=0.005, mean="linear")
    c = FOGPRController(
        d,
        p,
        eta=0.1,
        max_step_m=0.005,
        exploration_scale_m=0.0005,
        gp=gp,
        zero_anchor=True,
        input_scaling="per_feature",
        query_clip=1.0,
        rescale_ratio=1.01,  # rescale often, so the refresh path runs in the window
    )
    s, goal = np.zeros(d), np.full(d, 0.05)
    for i in range(M + 100):
        c.learn(X[i], Y[i])
        c.act(s, goal)
    refreshes = gp.stats.refreshes
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        for i in range(M + 100, M + 600):
            c.learn(X[i], Y[i])
            c.act(s, goal)  # the Action and its δr are the contract's only allocations
        after, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert gp.stats.refreshes > refreshes
    assert after - before <= MAX_RETAINED_B
    assert peak - before <= MAX_TRANSIENT_B
