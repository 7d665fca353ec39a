"""Closed-loop comparisons on the synthetic plants (the paper's controller comparison).

- A smooth nonlinear plant whose small steps have 2.5× the gain of large ones: the linear
  servo calibrated on large steps (G = −J⁻¹) with η = 0.9 sees a loop factor 1 − 0.9·2.5 < −1
  near the goal and ends in a limit cycle; FO-GPR (the paper's linear mean, paper defaults
  otherwise) learns H and reaches the goal.
- A linear plant with an unknown rotation: the adaptive Jacobian converges.
"""

from __future__ import annotations

import numpy as np
import pytest

from rtdom.control.base import ActionSource
from rtdom.control.fogpr import FOGPR, FOGPRController
from rtdom.control.jacobian import AdaptiveJacobianController
from rtdom.control.linear import LinearServoController
from rtdom.control.synthetic import (
    GainScheduledPlant,
    LinearPlant,
    explore,
    rotation_2d,
    run_closed_loop,
)

ETA = 0.9
STEPS = 60
MAX_STEP = 3.0  # synthetic units
#: Feature noise of the plants (std); the GP settles at a few times this.
NOISE = 1e-3
GOAL_TOL = 0.02
J_NONLINEAR = rotation_2d(0.6) @ np.diag([1.0, 0.7])


def problem(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return 2.0 * rng.normal(size=2), 2.0 * rng.normal(size=2)


@pytest.mark.parametrize("seed", range(6))
def test_fogpr_reaches_goal_where_linear_servo_oscillates(seed: int) -> None:
    s0, goal = problem(seed)
    plant = GainScheduledPlant(
        J_NONLINEAR, small_step_gain=2.5, knee_m=1.0, noise_std=NOISE, seed=seed
    )

    linear = LinearServoController(
        2, 2, eta=ETA, max_step_m=MAX_STEP, gain_matrix=-np.linalg.inv(J_NONLINEAR)
    )
    lin = run_closed_loop(linear, plant, s0, goal, STEPS)
    tail = lin.features[-10:] - goal
    assert np.linalg.norm(tail, axis=1).min() > 10 * GOAL_TOL  # never settles ...
    # ... because it overshoots: the error flips sign from tick to tick (a 2-cycle)
    flips = np.einsum("ij,ij->i", tail[1:], tail[:-1])
    assert np.all(flips < 0.0)

    fogpr = FOGPRController(
        2, 2, eta=ETA, max_step_m=MAX_STEP, gp=FOGPR(2, 2, mean="linear"), seed=seed
    )
    explore(fogpr, plant, 150, MAX_STEP, seed=seed)  # the paper's random-controller phase
    gp = run_closed_loop(fogpr, plant, s0, goal, STEPS)
    assert gp.errors[-10:].max() < GOAL_TOL
    assert gp.errors[-1] < 0.01 * gp.errors[0]
    assert ActionSource.MEAN in gp.sources()


@pytest.mark.parametrize("seed", range(4))
def test_adaptive_jacobian_converges_on_linear_plant(seed: int) -> None:
    J_true = rotation_2d(0.7) @ np.diag([1.0, 0.5])
    plant = LinearPlant(J_true, noise_std=0.0, seed=seed)
    ctrl = AdaptiveJacobianController(2, 2, eta=0.5, max_step_m=MAX_STEP, init_gain=1.0)
    s0, goal = problem(seed)
    result = run_closed_loop(ctrl, plant, s0, goal, 80)
    assert result.errors[-1] < 1e-6 * result.errors[0]
    # along the direction it last moved by a measurable step, Ĵ now predicts the plant
    dr = [a.dr for a in result.actions if np.linalg.norm(a.dr) > 1e-4][-1]
    ds = J_true @ dr
    assert np.linalg.norm(ctrl.jacobian @ dr - ds) < 1e-2 * np.linalg.norm(ds)


def test_adaptive_jacobian_without_learning_stays_wrong() -> None:
    """Control for the test above: with a wrong Ĵ and no learning the loop does not converge."""
    J_true = rotation_2d(2.0) @ np.diag([1.0, 0.5])  # > 90°: the initial Ĵ points away
    plant = LinearPlant(J_true)
    ctrl = AdaptiveJacobianController(2, 2, eta=0.5, max_step_m=MAX_STEP)
    s0, goal = problem(0)
    assert run_closed_loop(ctrl, plant, s0, goal, 40, learn=False).final_error > 1.0
    ctrl.clear()
    assert run_closed_loop(ctrl, plant, s0, goal, 80).final_error < 1e-6


def test_linear_servo_converges_on_linear_plant_with_paper_sign() -> None:
    """δr = η·G·(s − s*) with G = −J⁻¹ contracts the error by 1 − η on δs = J·δr."""
    J = rotation_2d(0.3) @ np.diag([1.0, 0.8])
    ctrl = LinearServoController(2, 2, eta=0.5, max_step_m=MAX_STEP, gain_matrix=-np.linalg.inv(J))
    s0, goal = problem(1)
    result = run_closed_loop(ctrl, LinearPlant(J), s0, goal, 5)
    np.testing.assert_allclose(result.errors[1:] / result.errors[:-1], 0.5, rtol=1e-9)
