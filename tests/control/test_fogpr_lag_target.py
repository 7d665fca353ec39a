"""FO-GPR's lag-filtered residual target (issue 12, round 5: ``residual_target = "lag_filtered"``).

An object that answers a command over several ticks (the sheet: about three) makes ``δs_t``
carry motion that the tick's ``δr_t`` does not explain, and the inverse GP's regression of
``δr`` on ``δs`` is attenuated. The option pairs ``δs_t`` with the lag-filtered command
``Σ a_k δr_{t−k}``, the weights fitted online through Broyden's ``Ĵ``. Here on a linear plant
with a known response ``δs_t = J·Σ a_k δr_{t−k}``. Pure and deterministic.
"""

from __future__ import annotations

import numpy as np
import pytest
from linear_plant import ETA, J_TRUE, MAX_STEP_M, D, P

from rtdom.control.config import ControllerConfig
from rtdom.control.fogpr import FOGPR, FOGPRController
from rtdom.control.registry import make_controller
from rtdom.schema import ConfigError, build

#: The lagged plant's response: a fifth of a command shows in its own tick, the rest later.
LAG = (0.2, 0.5, 0.3)


def lagged_pairs(n: int, seed: int, lag: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """``n`` pairs (δs_t, δr_t) of ``δs_t = J·Σ_k lag[k]·δr_{t−k}``, δr white, 2 mm."""
    rng = np.random.default_rng(seed)
    R = rng.normal(0.0, 0.002, (n, P))
    S = np.zeros((n, D))
    for k, a in enumerate(lag):
        S[k:] += a * (R[: n - k] @ J_TRUE.T)
    return S, R


def _controller(target: str = "lag_filtered") -> FOGPRController:
    table = {"fogpr": {"residual_target": target, "exploration_scale_m": 0.0}}
    c = make_controller(build(ControllerConfig, table), D, P)
    assert isinstance(c, FOGPRController) and c.residual_target == target
    return c


def test_the_weights_recover_the_lag_and_stay_on_the_tick_without_one() -> None:
    """Fitted weights ≈ the plant's response; an object that answers within the tick gets
    (almost) all weight on the tick's own command, i.e. the paper's pair."""
    for lag in (LAG, (1.0,)):
        c = _controller()
        S, R = lagged_pairs(300, seed=1, lag=lag)
        for ds, dr in zip(S, R, strict=True):
            c.learn(ds, dr)
        a = c.lag_weights
        assert a.shape == (3,) and np.all(a >= 0.0)
        assert float(a.sum()) == pytest.approx(1.0)
        want = np.zeros(3)
        want[: len(lag)] = lag
        np.testing.assert_allclose(a, want, atol=0.1)
    c.clear()
    np.testing.assert_array_equal(c.lag_weights, [1.0, 0.0, 0.0])


def test_the_gp_gets_the_filtered_command_and_the_mean_the_ticks_own() -> None:
    """The GP's newest point is paired with Σ a_k δr_{t−k} (the weights of that pair); the
    Jacobian mean learns exactly as with the tick's own command (the Jacobian servo's law)."""
    lag, plain = _controller(), _controller("command")
    S, R = lagged_pairs(40, seed=2, lag=LAG)
    for ds, dr in zip(S, R, strict=True):
        lag.learn(ds, dr)
        plain.learn(ds, dr)
    _, Y = lag.gp.retained()
    a = lag.lag_weights
    np.testing.assert_allclose(Y[-1], a[0] * R[-1] + a[1] * R[-2] + a[2] * R[-3], rtol=1e-12)
    _, Y_plain = plain.gp.retained()
    np.testing.assert_array_equal(Y_plain[-1], R[-1])
    assert lag.gp.jacobian is not None and plain.gp.jacobian is not None
    np.testing.assert_array_equal(lag.gp.jacobian, plain.gp.jacobian)


def test_the_filtered_target_undoes_the_attenuation_of_a_lagged_plant() -> None:
    """On the lagged plant, guard off: paired with the tick's command the residual cuts the
    mean's predicted progress (δs_t holds motion δr_t does not explain); paired with the
    filtered command the GP's answer is the command the plant needs, ``J⁺·q``."""
    s, goal = np.zeros(D), np.array([0.004, -0.002, 0.002, 0.003])
    q = ETA * (goal - s)
    need = np.linalg.pinv(J_TRUE) @ q
    ratios = {}
    for target in ("command", "lag_filtered"):
        table = {"fogpr": {"residual_target": target, "min_progress": 0.0}}
        c = make_controller(build(ControllerConfig, table), D, P)
        assert isinstance(c, FOGPRController)
        c.exploration_scale_m = 0.0
        S, R = lagged_pairs(200, seed=3, lag=LAG)
        for ds, dr in zip(S, R, strict=True):
            c.learn(ds, dr)
        dr = c.act(s, goal).dr
        ratios[target] = float(dr @ need) / float(need @ need)
    assert ratios["command"] < 0.5
    assert 0.8 < ratios["lag_filtered"] < 1.2


def test_residual_target_is_validated() -> None:
    with pytest.raises(ValueError, match="residual_target"):
        FOGPRController(D, P, eta=ETA, max_step_m=MAX_STEP_M, residual_target="both")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="lag_ticks"):
        FOGPRController(D, P, eta=ETA, max_step_m=MAX_STEP_M, lag_ticks=0)
    with pytest.raises(ValueError, match="mean = 'jacobian'"):
        FOGPRController(
            D,
            P,
            eta=ETA,
            max_step_m=MAX_STEP_M,
            gp=FOGPR(D, P, mean="linear"),
            residual_target="lag_filtered",
        )
    with pytest.raises(ValueError, match="residual_map = 'inverse'"):
        FOGPRController(
            D,
            P,
            eta=ETA,
            max_step_m=MAX_STEP_M,
            gp=FOGPR(D, P, mean="jacobian", residual=False),
            residual_map="forward",
            residual_target="lag_filtered",
        )
    with pytest.raises(ConfigError, match=r"controller\.fogpr\.residual_target"):
        build(ControllerConfig, {"fogpr": {"residual_target": "both"}}, prefix="controller")
    with pytest.raises(ConfigError, match=r"controller\.fogpr\.lag_ticks"):
        build(ControllerConfig, {"fogpr": {"lag_ticks": 0}}, prefix="controller")
    with pytest.raises((ConfigError, ValueError), match="residual_target"):
        build(ControllerConfig, {"fogpr": {"residual_target": "lag_filtered", "mean": "linear"}})
