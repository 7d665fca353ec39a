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

from rtdom.control.fogpr import FOGPR, MeanName, ProgressName, ResidualMapName, TargetName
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


def _measure(step, n: int) -> tuple[int, int]:  # type: ignore[no-untyped-def]
    """(retained, peak transient) bytes over ``n`` calls of ``step(i)``."""
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        for i in range(n):
            step(i)
        after, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return after - before, peak - before


@pytest.mark.parametrize(
    ("residual", "progress", "residual_map", "target"),
    [
        (True, "limit", "inverse", "command"),
        (False, "limit", "inverse", "command"),
        (True, "neutral", "inverse", "command"),
        (False, "limit", "forward", "command"),
        (True, "limit", "inverse", "lag_filtered"),
    ],
)
def test_controller_with_the_jacobian_mean_does_not_allocate(
    residual: bool,
    progress: ProgressName,
    residual_map: ResidualMapName,
    target: TargetName,
) -> None:
    """act and learn with mean = "jacobian" (Broyden step, the p × p solve of W after every
    pair, rescales that re-express Ĵ) and per-feature scaling, GP on and off, with the
    residual's progress guard (min_progress = 0.5) or its progress-neutral projection, and
    with the residual fitted on the forward map (a second GP δr ↦ δs with Ĵ as its mean,
    its own input scale, and the Newton step of the command), and with the residual paired
    with the lag-filtered command (the weights' K × K solve after every pair)."""
    from rtdom.control.fogpr import FOGPRController

    d, p = 4, 6
    X, Y = clustered_stream(M + 1200, d, p, seed=3)
    X[:, 3] *= 1e-3
    gp = FOGPR(
        d, p, max_size=M, sigma_rbf=1.0, signal_std=0.002, mean="jacobian", residual=residual
    )
    c = FOGPRController(
        d,
        p,
        eta=0.1,
        max_step_m=0.005,
        exploration_scale_m=0.0005,
        gp=gp,
        zero_anchor=True,
        input_scaling="per_feature",
        rescale_ratio=1.01,
        min_progress=0.5,
        residual_progress=progress,
        residual_map=residual_map,
        residual_target=target,
    )
    s, goal = np.zeros(d), np.full(d, 0.05)
    for i in range(M + 100):
        c.learn(X[i], Y[i])
        c.act(s, goal)
    refreshes = gp.stats.refreshes
    W = gp.weights

    def step(i: int) -> None:
        c.learn(X[M + 100 + i], Y[M + 100 + i])
        c.act(s, goal)

    retained, transient = _measure(step, 500)
    assert gp.stats.refreshes > refreshes  # rescales (with their W solve) ran in the window
    assert not np.array_equal(gp.weights, W)  # and the mean kept learning
    if target == "lag_filtered":
        assert float(np.trace(c._lag_G)) > 0.0  # the weights' normal equations were fitted
    if residual_map == "forward":
        assert c.forward_gp is not None and c.forward_gp.size == M  # full: forgetting ran
    assert retained <= MAX_RETAINED_B
    assert transient <= MAX_TRANSIENT_B


def test_adaptive_jacobian_does_not_allocate() -> None:
    """The Jacobian servo's law (act: one p × d product) and learn (Broyden step by BLAS, W by
    LAPACK in place) allocate no arrays: only Python scalars and LAPACK's return tuple are
    left, a few hundred bytes at most (before issue 12 round 2 the np.outer and
    np.linalg.solve temporaries made it 2.1 kB per learn and 1.2 kB per act)."""
    from rtdom.control.jacobian import AdaptiveJacobianController

    d, p = 4, 6
    X, Y = clustered_stream(1200, d, p, seed=4)
    pairs = [(X[i], Y[i]) for i in range(len(X))]  # the views made before the window
    c = AdaptiveJacobianController(d, p, eta=0.1, max_step_m=0.005)
    s, goal, dr = np.zeros(d), np.full(d, 0.05), np.zeros(p)
    for i in range(100):
        c.learn(*pairs[i])
        c._act(s, goal, dr)
    J = c.jacobian
    learn = _measure(lambda i: c._learn(*pairs[100 + i]), 1000)  # the update itself
    act = _measure(lambda i: c._act(s, goal, dr), 1000)  # the law, without the fresh Action
    assert not np.array_equal(c.jacobian, J)  # it did learn
    for retained, transient in (learn, act):
        assert retained <= MAX_RETAINED_B
        assert transient <= 512
