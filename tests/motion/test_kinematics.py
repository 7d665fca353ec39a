"""YumiKinematics: FK in the base frame, Jacobian vs finite differences, IK behaviour."""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from rtdom.motion.config import IKConfig
from rtdom.motion.description import (
    ARMS,
    YUMI,
    compose_flange_pose,
    flange_to_tcp,
    rpy_to_matrix,
)
from rtdom.motion.kinematics import COMFORT_TCP_M, IKResult, YumiKinematics

FD_STEP_RAD = 1e-6
JAC_ATOL = 1e-6  # central differences at 1e-6 rad are good to ~1e-9; margin for rounding
CONVERGED_M = 1e-3  # the acceptance bar for "reached" in the random-target tests [m]
N_TARGETS = 500


@pytest.fixture(scope="module")
def kin() -> YumiKinematics:
    return YumiKinematics()


@pytest.fixture(scope="module")
def kin_pos() -> YumiKinematics:
    return YumiKinematics(IKConfig(orientation_weight_m=0.0))


def _rand_q(kin: YumiKinematics, arm: str, rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(kin.lower_rad(arm), kin.upper_rad(arm))


def _rot_err(R_a: np.ndarray, R_b: np.ndarray) -> float:
    return float(np.linalg.norm(pin.log3(R_a.T @ R_b)))


def _within_limits(kin: YumiKinematics, arm: str, q: np.ndarray) -> bool:
    return bool(np.all(q >= kin.lower_rad(arm)) and np.all(q <= kin.upper_rad(arm)))


# ----------------------------------------------------------------------------- FK
def test_fk_is_in_the_base_frame_not_the_urdf_world(kin: YumiKinematics) -> None:
    """The URDF world sits 0.1 m below yumi_base_link; fk must not include that offset."""
    q = np.zeros(7)
    for arm in ARMS:
        np.testing.assert_allclose(
            kin.fk(arm, q, "flange"), compose_flange_pose(arm, q), atol=1e-12
        )
        np.testing.assert_allclose(
            kin.fk(arm, q, "tcp"), compose_flange_pose(arm, q) @ flange_to_tcp(), atol=1e-9
        )


def test_fk_is_a_rigid_transform_and_left_right_mirror(kin: YumiKinematics) -> None:
    T_left = kin.fk("left", np.zeros(7))
    T_right = kin.fk("right", np.zeros(7))
    np.testing.assert_allclose(T_left[:3, :3] @ T_left[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_array_equal(T_left[3], [0.0, 0.0, 0.0, 1.0])
    # The arms mirror each other about the base x-z plane (the table's shoulder mounts
    # differ by a few mrad, hence the 5 mm tolerance).
    mirrored = T_right[:3, 3] * np.array([1.0, -1.0, 1.0])
    np.testing.assert_allclose(T_left[:3, 3], mirrored, atol=5e-3)
    assert abs(T_left[1, 3]) > 0.01


def test_fk_does_not_modify_its_input(kin: YumiKinematics) -> None:
    q = np.linspace(-0.5, 0.5, 7)
    before = q.copy()
    kin.fk("right", q)
    kin.jacobian("right", q)
    np.testing.assert_array_equal(q, before)


# ----------------------------------------------------------------------------- Jacobian
@pytest.mark.parametrize("arm", ARMS)
@pytest.mark.parametrize("frame", ["tcp", "flange"])
def test_jacobian_matches_finite_differences(kin: YumiKinematics, arm: str, frame: str) -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        q = _rand_q(kin, arm, rng)
        J = kin.jacobian(arm, q, frame)  # type: ignore[arg-type]
        assert J.shape == (6, 7)
        J_fd = np.zeros((6, 7))
        for k in range(7):
            dq = np.zeros(7)
            dq[k] = FD_STEP_RAD
            T_p = kin.fk(arm, q + dq, frame)  # type: ignore[arg-type]
            T_m = kin.fk(arm, q - dq, frame)  # type: ignore[arg-type]
            J_fd[:3, k] = (T_p[:3, 3] - T_m[:3, 3]) / (2 * FD_STEP_RAD)
            # Base-frame angular velocity: R(q+h) = exp(ω̂·2h) R(q−h).
            J_fd[3:, k] = pin.log3(T_p[:3, :3] @ T_m[:3, :3].T) / (2 * FD_STEP_RAD)
        np.testing.assert_allclose(J, J_fd, atol=JAC_ATOL)


def test_jacobian_columns_follow_abb_order(kin: YumiKinematics) -> None:
    """Column k is ABB joint_{k+1}: joint_7 (the arm angle) is third in the chain, so its
    axis is the z axis after the joint_1, joint_2 and joint_7 origins."""
    arm = YUMI.arm("left")
    J = kin.jacobian("left", np.zeros(7))
    R = np.eye(3)
    axis_by_abb: dict[int, np.ndarray] = {}
    for joint in arm.joints:  # chain order; at q = 0 only the origins rotate
        R = R @ rpy_to_matrix(joint.rpy_rad)
        axis_by_abb[joint.abb_number] = R[:, 2]
    for n in range(1, 8):
        np.testing.assert_allclose(J[3:, n - 1], axis_by_abb[n], atol=1e-9)


# ----------------------------------------------------------------------------- IK
def _check_ik_result(kin: YumiKinematics, arm: str, r: IKResult, p: np.ndarray) -> float:
    """Recomputes the position error from the returned joints; returns it [m]."""
    assert r.q_rad.shape == (7,)
    assert np.all(np.isfinite(r.q_rad))
    assert _within_limits(kin, arm, r.q_rad), f"{arm}: {r.q_rad} outside the limits"
    err = float(np.linalg.norm(kin.fk(arm, r.q_rad)[:3, 3] - p))
    assert err == pytest.approx(r.position_error_m, abs=1e-9)
    return err


def test_ik_reaches_random_poses_with_orientation(kin: YumiKinematics) -> None:
    """FK of random in-limit joints → IK from the comfort posture back to the same pose."""
    rng = np.random.default_rng(2024)
    reached = 0
    for i in range(N_TARGETS):
        arm = ARMS[i % 2]
        T = kin.fk(arm, _rand_q(kin, arm, rng))
        r = kin.ik(arm, T[:3, 3], kin.comfort_posture(arm), T[:3, :3], restarts=20, rng=rng)
        err = _check_ik_result(kin, arm, r, T[:3, 3])
        rot = _rot_err(kin.fk(arm, r.q_rad)[:3, :3], T[:3, :3])
        assert rot == pytest.approx(r.orientation_error_rad, abs=1e-9)
        if r.converged:
            assert err <= kin.config.tolerance_m
            assert rot <= kin.config.orientation_tolerance_rad
        reached += r.converged and err <= CONVERGED_M
    assert reached >= 0.99 * N_TARGETS, f"only {reached}/{N_TARGETS} reached"


def test_ik_reaches_random_positions_position_only(kin_pos: YumiKinematics) -> None:
    rng = np.random.default_rng(7)
    reached = 0
    for i in range(N_TARGETS):
        arm = ARMS[i % 2]
        p = kin_pos.fk(arm, _rand_q(kin_pos, arm, rng))[:3, 3]
        r = kin_pos.ik(arm, p, kin_pos.comfort_posture(arm), restarts=5, rng=rng)
        err = _check_ik_result(kin_pos, arm, r, p)
        assert r.orientation_error_rad == 0.0
        reached += r.converged and err <= CONVERGED_M
    assert reached >= 0.99 * N_TARGETS, f"only {reached}/{N_TARGETS} reached"


def test_ik_holds_the_configured_orientation(kin: YumiKinematics) -> None:
    """Without R_target the TCP ends at IKConfig.tcp_rpy_rad (gripper down by default)."""
    rng = np.random.default_rng(9)
    R_hold = kin.R_hold
    np.testing.assert_allclose(R_hold @ [0.0, 0.0, 1.0], [0.0, 0.0, -1.0], atol=1e-9)
    for arm in ARMS:
        for _ in range(20):
            p = np.asarray(COMFORT_TCP_M[arm]) + rng.uniform(-0.08, 0.08, 3)
            r = kin.ik(arm, p, kin.comfort_posture(arm))
            assert r.converged
            T = kin.fk(arm, r.q_rad)
            assert np.linalg.norm(T[:3, 3] - p) <= kin.config.tolerance_m
            assert _rot_err(T[:3, :3], R_hold) <= kin.config.orientation_tolerance_rad


def test_ik_tracks_small_steps_from_the_current_joints(kin: YumiKinematics) -> None:
    """The daemon's case: each tick the target moves a few mm from the last solution."""
    rng = np.random.default_rng(10)
    for arm in ARMS:
        q = kin.comfort_posture(arm)
        p = kin.fk(arm, q)[:3, 3]
        for _ in range(60):
            p = p + rng.normal(0.0, 0.004, 3)
            r = kin.ik(arm, p, q)
            assert r.converged
            assert r.iterations <= 10
            # Continuity: a few mm of TCP motion is a small joint motion (no branch jump).
            assert np.max(np.abs(r.q_rad - q)) < 0.2
            q = r.q_rad


def test_comfort_posture_is_in_limits_and_at_its_documented_pose(kin: YumiKinematics) -> None:
    for arm in ARMS:
        q = kin.comfort_posture(arm)
        assert _within_limits(kin, arm, q)
        margin = np.minimum(q - kin.lower_rad(arm), kin.upper_rad(arm) - q)
        assert margin.min() > 0.3  # well inside every range [rad]
        T = kin.fk(arm, q)
        assert np.linalg.norm(T[:3, 3] - COMFORT_TCP_M[arm]) < 2e-3
        assert _rot_err(T[:3, :3], kin.R_hold) < 5e-3


def test_ik_nullspace_pulls_toward_comfort() -> None:
    """Same targets with and without the null-space term: with it, the arm angle ends closer
    to the comfort posture while the TCP task is met equally."""
    with_pull = YumiKinematics(IKConfig(nullspace_gain=0.2))
    without = YumiKinematics(IKConfig(nullspace_gain=0.0))
    rng = np.random.default_rng(13)
    closer = 0
    trials = 20
    for i in range(trials):
        arm = ARMS[i % 2]
        comfort = with_pull.comfort_posture(arm)
        # A seed with the arm angle (joint_7) turned away from comfort.
        seed = comfort.copy()
        seed[6] += 0.8 if seed[6] < 0 else -0.8
        p = np.asarray(COMFORT_TCP_M[arm]) + rng.uniform(-0.05, 0.05, 3)
        a = with_pull.ik(arm, p, seed)
        b = without.ik(arm, p, seed)
        assert a.converged and b.converged
        closer += np.linalg.norm(a.q_rad - comfort) < np.linalg.norm(b.q_rad - comfort) - 1e-3
    assert closer >= trials - 1


def test_ik_step_cap_limits_each_iteration() -> None:
    cfg = IKConfig(max_iterations=1, max_step_rad=0.05)
    kin = YumiKinematics(cfg)
    arm = "left"
    seed = kin.comfort_posture(arm)
    p = kin.fk(arm, seed)[:3, 3] + np.array([0.0, 0.0, -0.3])
    r = kin.ik(arm, p, seed)
    assert not r.converged
    assert r.iterations == 1
    step = np.abs(r.q_rad - seed)
    assert step.max() <= cfg.max_step_rad + 1e-12
    assert step.max() > 0.5 * cfg.max_step_rad  # it did move, at the cap
    assert r.position_error_m < 0.3  # and toward the target


@pytest.mark.parametrize("arm", ARMS)
def test_ik_unreachable_target_returns_best_feasible(kin: YumiKinematics, arm: str) -> None:
    q0 = kin.comfort_posture(arm)
    for direction in ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, -1.0, 1.0]):
        p = kin.fk(arm, q0)[:3, 3] + 2.0 * np.asarray(direction) / np.linalg.norm(direction)
        r = kin.ik(arm, p, q0, restarts=2, rng=np.random.default_rng(1))
        assert not r.converged
        err = _check_ik_result(kin, arm, r, p)
        # The arm reaches about 0.6 m from the shoulder: the best is well over 1 m short,
        # but it must have stretched toward the target rather than stayed put.
        assert 1.0 < err < 2.0


def test_ik_clamps_an_out_of_limit_seed(kin: YumiKinematics) -> None:
    arm = "right"
    seed = kin.upper_rad(arm) + 0.5
    p = np.asarray(COMFORT_TCP_M[arm])
    r = kin.ik(arm, p, seed, restarts=3, rng=np.random.default_rng(2))
    _check_ik_result(kin, arm, r, p)
    assert r.converged


def test_ik_is_deterministic_for_a_seeded_rng(kin: YumiKinematics) -> None:
    p = kin.fk("left", np.array([1.0, -1.0, 0.5, 2.0, 1.0, -2.0, 1.0]))[:3, 3]
    seed = kin.comfort_posture("left")
    a = kin.ik("left", p, seed, restarts=4, rng=np.random.default_rng(3))
    b = kin.ik("left", p, seed, restarts=4, rng=np.random.default_rng(3))
    np.testing.assert_array_equal(a.q_rad, b.q_rad)
    assert a.iterations == b.iterations


def test_ik_does_not_modify_inputs(kin: YumiKinematics) -> None:
    seed = kin.comfort_posture("left")
    p = np.asarray(COMFORT_TCP_M["left"]) + 0.02
    R = kin.R_hold
    copies = (seed.copy(), p.copy(), R.copy())
    kin.ik("left", p, seed, R)
    for a, b in zip((seed, p, R), copies, strict=True):
        np.testing.assert_array_equal(a, b)


def test_ik_result_is_frozen(kin: YumiKinematics) -> None:
    r = kin.ik("left", np.asarray(COMFORT_TCP_M["left"]), kin.comfort_posture("left"))
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.converged = False  # type: ignore[misc]


def test_limit_helpers_match_table_and_return_copies(kin: YumiKinematics) -> None:
    for arm in ARMS:
        np.testing.assert_array_equal(kin.lower_rad(arm), YUMI.arm(arm).lower_rad)
        np.testing.assert_array_equal(kin.upper_rad(arm), YUMI.arm(arm).upper_rad)
    lo = kin.lower_rad("left")
    lo[:] = 0.0
    assert kin.lower_rad("left")[0] < 0.0


# ----------------------------------------------------------------------------- bad input
GOOD_P = np.array([0.4, 0.15, 0.25])
GOOD_Q = np.zeros(7)


@pytest.mark.parametrize(
    ("call", "argument"),
    [
        (lambda k: k.fk("middle", GOOD_Q), "arm"),
        (lambda k: k.fk("left", np.zeros(6)), "q_rad"),
        (lambda k: k.fk("left", np.full(7, np.nan)), "q_rad"),
        (lambda k: k.fk("left", GOOD_Q, "elbow"), "frame"),
        (lambda k: k.jacobian("left", np.zeros((7, 1))), "q_rad"),
        (lambda k: k.jacobian("left", [0.0] * 6 + [np.inf]), "q_rad"),
        (lambda k: k.jacobian("left", GOOD_Q, "wrist"), "frame"),
        (lambda k: k.ik("up", GOOD_P, GOOD_Q), "arm"),
        (lambda k: k.ik("left", GOOD_P[:2], GOOD_Q), "p_target_m"),
        (lambda k: k.ik("left", [np.nan, 0.0, 0.0], GOOD_Q), "p_target_m"),
        (lambda k: k.ik("left", "abc", GOOD_Q), "p_target_m"),
        (lambda k: k.ik("left", GOOD_P, np.zeros(8)), "q_seed_rad"),
        (lambda k: k.ik("left", GOOD_P, np.full(7, np.nan)), "q_seed_rad"),
        (lambda k: k.ik("left", GOOD_P, GOOD_Q, np.eye(4)), "R_target"),
        (lambda k: k.ik("left", GOOD_P, GOOD_Q, 2.0 * np.eye(3)), "R_target"),
        (lambda k: k.ik("left", GOOD_P, GOOD_Q, np.diag([1.0, 1.0, -1.0])), "R_target"),
        (lambda k: k.ik("left", GOOD_P, GOOD_Q, np.full((3, 3), np.nan)), "R_target"),
        (lambda k: k.ik("left", GOOD_P, GOOD_Q, restarts=-1), "restarts"),
        (lambda k: k.ik("left", GOOD_P, GOOD_Q, restarts=1.5), "restarts"),
        (lambda k: k.ik("left", GOOD_P, GOOD_Q, rng=3), "rng"),
    ],
)
def test_bad_input_raises_value_error_naming_the_argument(
    kin: YumiKinematics, call: object, argument: str
) -> None:
    with pytest.raises(ValueError, match=rf"^{argument}: "):
        call(kin)  # type: ignore[operator]
