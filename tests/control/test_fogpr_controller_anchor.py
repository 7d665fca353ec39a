"""FO-GPR's zero anchor: no feature change asked, no motion commanded."""

from __future__ import annotations

import numpy as np

from rtdom.control.fogpr import FOGPR, FOGPRController


def _trained(anchor: bool, max_step_m: float = 0.005) -> FOGPRController:
    rng = np.random.default_rng(0)
    c = FOGPRController(
        4, 6, eta=0.1, max_step_m=max_step_m, gp=FOGPR(4, 6, sigma_rbf=0.01), zero_anchor=anchor
    )
    for _ in range(50):
        ds = rng.normal(0.0, 0.003, 4)
        c.learn(ds, rng.normal(0.0, 0.002, 6) + 0.001)  # a biased, noisy interaction
    return c


def test_at_the_goal_the_anchored_controller_commands_nothing() -> None:
    s = np.array([0.4, 0.0, 0.2, 0.004])
    anchored = _trained(True).act(s, s)
    plain = _trained(False).act(s, s)
    assert np.allclose(anchored.dr, 0.0, atol=1e-15)
    assert np.linalg.norm(plain.dr) > 1e-5  # the bias the anchor removes


def test_the_anchor_only_removes_the_residual_at_zero() -> None:
    c = _trained(True, max_step_m=1.0)  # no saturation: compare the laws exactly
    s = np.zeros(4)
    goal = np.array([0.03, 0.0, 0.0, 0.0])
    a = c.act(s, goal)
    b = _trained(False, max_step_m=1.0).act(s, goal)
    mu0 = np.zeros(6)
    c.gp.predict(np.zeros(4), out=mu0)
    assert np.allclose(a.dr, b.dr - mu0, atol=1e-15)
    assert a.variance == b.variance
