"""FO-GPR's residual on the forward map (issue 12, round 4: ``residual_map = "forward"``).

The inverse GP regresses δr on δs; when δs carries motion the tick's δr does not explain (the
sheet's lagged response, here noise on δs), that fit is attenuated toward no motion and its
residual cuts the Jacobian mean's command. The forward GP regresses δs on δr (the same
direction as Broyden's Ĵ), so the unexplained motion sits in its output, which least squares
averages out, and the command it inverts is not shrunk. Pure and deterministic.
"""

from __future__ import annotations

import numpy as np
import pytest
from linear_plant import ETA, J_TRUE, MAX_STEP_M, D, P, noisy_progress, wandering_pairs

from rtdom.control.config import ControllerConfig
from rtdom.control.fogpr import FOGPR, FOGPRController
from rtdom.schema import ConfigError, build


def plant(r_m: np.ndarray) -> np.ndarray:
    """Features of the gripper configuration ``r_m`` (6,) [m]: linear plus a bend term."""
    s = J_TRUE @ r_m
    s[2] += 4.0 * (r_m[0] - r_m[3]) ** 2
    return s


def random_pairs(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` pairs (δs, δr) of this file's plant (:func:`linear_plant.wandering_pairs`)."""
    return wandering_pairs(plant, n, seed)


def _progress_ratio(residual_map: str, seed: int) -> float:
    """Jacobian-predicted progress of the command over the mean's, after noisy-δs pairs."""
    S, R = random_pairs(80, seed=seed)
    table = {"fogpr": {"residual_map": residual_map, "min_progress": 0.0}}
    c, got, want = noisy_progress(table, S, R, noise_seed=seed + 2)
    assert c.residual_map == residual_map
    return got / want


def test_the_forward_residual_does_not_shrink_the_command() -> None:
    """Same noisy pairs, guard off: the inverse residual cuts the mean's progress to a
    fraction, the forward one leaves it about whole (unbiased, only noisy)."""
    inverse = [_progress_ratio("inverse", seed) for seed in (3, 4, 5)]
    forward = [_progress_ratio("forward", seed) for seed in (3, 4, 5)]
    assert max(inverse) < 0.5
    assert 0.7 < float(np.mean(forward)) < 1.5
    assert min(forward) > max(inverse)


def test_the_forward_command_is_a_newton_step_on_the_forward_model() -> None:
    """δr = δr₀ + W·(q − f(δr₀)), δr₀ = W·q, f the forward GP's mean (Ĵ plus the residual):
    the command written by act, and the forward GP really models δs − Ĵ·δr."""
    gp = FOGPR(D, P, mean="jacobian", sigma_rbf=1.0, signal_std=0.001, residual=False)
    c = FOGPRController(D, P, eta=ETA, max_step_m=1.0, gp=gp, residual_map="forward")
    S, R = random_pairs(60, seed=11)
    for ds, dr in zip(S, R, strict=True):
        c.learn(ds, dr)
    fwd = c.forward_gp
    assert fwd is not None and fwd.size == 60
    J = gp.jacobian
    assert J is not None
    np.testing.assert_allclose(fwd.weights, J, rtol=1e-12, atol=1e-15)  # the mean is Ĵ
    s, goal = np.zeros(D), np.array([0.002, -0.001, 0.001, 0.0005])
    q = ETA * (goal - s)
    W = gp.weights
    dr0 = W @ q
    f, _ = fwd.predict(dr0)
    assert not np.allclose(f, J @ dr0, rtol=1e-3)  # the residual g(δr₀) is not zero
    np.testing.assert_allclose(c.act(s, goal).dr, dr0 + W @ (q - f), rtol=1e-9, atol=1e-15)


def test_residual_map_is_validated() -> None:
    with pytest.raises(ValueError, match="residual_map"):
        FOGPRController(D, P, eta=ETA, max_step_m=MAX_STEP_M, residual_map="both")  # type: ignore[arg-type]
    gp = FOGPR(D, P, mean="jacobian")  # keeps points: the forward GP would hold them too
    with pytest.raises(ValueError, match="residual=False"):
        FOGPRController(D, P, eta=ETA, max_step_m=MAX_STEP_M, gp=gp, residual_map="forward")
    with pytest.raises(ValueError, match="mean = 'jacobian'"):
        FOGPRController(
            D,
            P,
            eta=ETA,
            max_step_m=MAX_STEP_M,
            gp=FOGPR(D, P, mean="linear", residual=False),
            residual_map="forward",
        )
    with pytest.raises(ConfigError, match=r"controller\.fogpr\.residual_map"):
        build(ControllerConfig, {"fogpr": {"residual_map": "both"}}, prefix="controller")
    with pytest.raises((ConfigError, ValueError), match="residual_map"):
        build(ControllerConfig, {"fogpr": {"residual_map": "forward", "mean": "linear"}})
