"""The scripted human: the paper's constraints hold at every step, determinism, validation."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from rtdom.world.config import HumanConfig
from rtdom.world.human import ScriptedHuman

REST_V2 = np.array([0.75, 0.15, 0.20])
REST_V3 = np.array([0.75, -0.15, 0.20])
AWAY = np.array([1.0, 0.0, 0.0])
N_STEPS = 10_000
SEP_TOL_M = 1e-9  # the rest pair is 0.3 m apart up to rounding
PAPER_SEPARATION_M = 0.3
PAPER_SPEED_M_S = 0.1


def _trajectory(human: ScriptedHuman, dt_s: float, n: int) -> np.ndarray:
    out = np.empty((n + 1, 2, 3))
    out[0] = human.positions
    for k in range(n):
        out[k + 1] = human.step(dt_s)
    return out


@pytest.mark.parametrize("seed", [0, 1, 7])
@pytest.mark.parametrize("dt_s", [1.0 / 480.0, 1.0 / 30.0])
def test_constraints_hold_over_10000_steps(seed: int, dt_s: float) -> None:
    cfg = HumanConfig()
    traj = _trajectory(ScriptedHuman(cfg, REST_V2, REST_V3, seed, away_dir=AWAY), dt_s, N_STEPS)
    sep = np.linalg.norm(traj[:, 0] - traj[:, 1], axis=1)
    assert sep.min() >= cfg.min_separation_m > 0.0
    assert sep.max() <= cfg.max_separation_m + SEP_TOL_M
    assert sep.max() <= PAPER_SEPARATION_M + SEP_TOL_M
    step = np.diff(traj, axis=0)
    speed = np.linalg.norm(step, axis=2) / dt_s  # per hand, Euclidean
    assert speed.max() < cfg.max_speed_m_s
    # The paper's form: infinity norm of the stacked [v2; v3] change per unit time.
    assert np.abs(step.reshape(N_STEPS, 6)).max() / dt_s < PAPER_SPEED_M_S
    # Targets stay near the rest pose and never beyond it away from the robot.
    offset = traj - np.stack([REST_V2, REST_V3])
    assert np.linalg.norm(offset, axis=2).max() <= cfg.target_radius_m + 1e-12
    assert (offset @ AWAY).max() <= 1e-12
    # It really moves: both hands travel, and get well away from the rest pose.
    assert speed.sum(axis=0).min() * dt_s > 0.2
    assert np.linalg.norm(offset, axis=2).max() > 0.5 * cfg.target_radius_m


def test_tight_separation_bounds_hold() -> None:
    """Narrow [min, max] band: the closed-form path check keeps the middle of each move legal."""
    cfg = replace(HumanConfig(), min_separation_m=0.27, target_radius_m=0.08)
    traj = _trajectory(ScriptedHuman(cfg, REST_V2, REST_V3, 3), 1.0 / 480.0, N_STEPS)
    sep = np.linalg.norm(traj[:, 0] - traj[:, 1], axis=1)
    assert sep.min() >= 0.27
    assert sep.max() <= cfg.max_separation_m + SEP_TOL_M
    assert np.ptp(sep) > 0.01  # it moved within the band


def test_same_seed_same_trajectory_different_seed_differs() -> None:
    cfg = HumanConfig()
    a = _trajectory(ScriptedHuman(cfg, REST_V2, REST_V3, 5), 1.0 / 480.0, 3000)
    b = _trajectory(ScriptedHuman(cfg, REST_V2, REST_V3, 5), 1.0 / 480.0, 3000)
    c = _trajectory(ScriptedHuman(cfg, REST_V2, REST_V3, 6), 1.0 / 480.0, 3000)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_reset_replays_and_restarts_at_rest() -> None:
    human = ScriptedHuman(HumanConfig(), REST_V2, REST_V3, 2)
    first = _trajectory(human, 0.01, 500)
    human.reset(2)
    assert human.time_s == 0.0
    assert np.array_equal(human.positions, np.stack([REST_V2, REST_V3]))
    assert np.array_equal(_trajectory(human, 0.01, 500), first)


def test_disabled_human_stays_at_rest() -> None:
    cfg = replace(HumanConfig(), enabled=False)
    traj = _trajectory(ScriptedHuman(cfg, REST_V2, REST_V3, 0), 0.01, 2000)
    assert np.array_equal(traj, np.broadcast_to(np.stack([REST_V2, REST_V3]), traj.shape))


def test_large_steps_cross_several_phases_without_breaking_the_bounds() -> None:
    cfg = replace(HumanConfig(), dwell_s=0.0)
    human = ScriptedHuman(cfg, REST_V2, REST_V3, 4)
    for _ in range(2000):
        p = human.step(0.5)
        sep = float(np.linalg.norm(p[0] - p[1]))
        assert cfg.min_separation_m <= sep <= cfg.max_separation_m + SEP_TOL_M
    assert human.time_s == pytest.approx(1000.0)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"rest_v3": np.array([0.75, -0.30, 0.20])}, "rest_v2"),  # 0.45 m apart
        ({"rest_v3": np.array([0.75, 0.14, 0.20])}, "rest_v2"),  # 1 cm apart < min
        ({"rest_v2": np.array([np.nan, 0.0, 0.0])}, "rest_v2"),
        ({"rest_v3": (0.0, 0.0)}, "rest_v3"),
        ({"seed": -1}, "seed"),
        ({"away_dir": (0.0, 0.0, 0.0)}, "away_dir"),
    ],
)
def test_invalid_arguments_name_the_field(kwargs: dict[str, object], field: str) -> None:
    args: dict[str, object] = {"rest_v2": REST_V2, "rest_v3": REST_V3, "seed": 0}
    args.update(kwargs)
    with pytest.raises(ValueError, match=field):
        ScriptedHuman(HumanConfig(), **args)  # type: ignore[arg-type]


def test_step_rejects_non_positive_dt() -> None:
    human = ScriptedHuman(HumanConfig(), REST_V2, REST_V3, 0)
    with pytest.raises(ValueError, match="dt_s"):
        human.step(0.0)
