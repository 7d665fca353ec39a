"""The linear plant the FO-GPR residual tests share (imported by name: pytest puts this
folder on the path): a 4-D feature answering two 3-D gripper motions."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from rtdom.control.config import ControllerConfig
from rtdom.control.fogpr import FOGPRController
from rtdom.control.registry import make_controller
from rtdom.schema import build

#: Feature and action dimensions.
D, P = 4, 6
#: The controller's gain and step limit [m] in these tests.
ETA, MAX_STEP_M = 0.1, 0.005
#: The plant's Jacobian at rest: centroid-like rows and one antisymmetric "shape" row.
J_TRUE = np.array(
    [
        [0.5, 0.0, 0.0, 0.5, 0.0, 0.0],
        [0.0, 0.5, 0.0, 0.0, 0.5, 0.0],
        [0.0, 0.0, 0.5, 0.0, 0.0, 0.5],
        [0.6, 0.0, 0.0, -0.6, 0.0, 0.0],
    ]
)


def wandering_pairs(
    plant: Callable[[np.ndarray], np.ndarray], n: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` pairs (δs, δr) of ``plant`` around a wandering configuration, δr of a few mm."""
    rng = np.random.default_rng(seed)
    r = np.zeros(P)
    S, R = [], []
    for _ in range(n):
        dr = rng.normal(0.0, 0.002, P)
        S.append(plant(r + dr) - plant(r))
        R.append(dr)
        r = r + dr
    return np.array(S), np.array(R)


def noisy_progress(
    table: dict[str, Any], S: np.ndarray, R: np.ndarray, noise_seed: int
) -> tuple[FOGPRController, float, float]:
    """FO-GPR from the config ``table`` (exploration off) after learning the pairs with
    ``δs`` noise of twice its spread (a response the tick's ``δr`` does not explain), then
    one command toward a goal a few spreads away: the controller, the command's progress
    predicted by the Jacobian mean and the mean's own command's (the GP's scaled units)."""
    noise = np.random.default_rng(noise_seed).normal(0.0, 2.0 * S.std(axis=0), S.shape)
    s, goal = np.zeros(D), 0.01 * S.std(axis=0) / 0.1 * np.array([1.0, -1.0, 0.5, 1.0])
    c = make_controller(build(ControllerConfig, table), D, P)
    assert isinstance(c, FOGPRController)
    c.exploration_scale_m = 0.0
    for ds, dr in zip(S + noise, R, strict=True):
        c.learn(ds, dr)
    dr = c.act(s, goal).dr
    q = c.eta * (goal - s)
    J, scale = c.gp.jacobian, c.gp.input_scale
    assert J is not None
    g = (J / scale[:, None] ** 2).T @ q  # progress in the GP's scaled units
    return c, float(g @ dr), float(g @ (c.gp.weights @ q))
