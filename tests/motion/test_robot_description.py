"""The one robot table gives the same kinematics through all three routes.

pinocchio (from ``urdf_xml()``), MuJoCo (from ``mjcf_robot_xml()``) and the transforms
composed directly from the table (``compose_flange_pose()``) must agree on every flange and
TCP pose, in the robot base frame, at random in-limit configurations.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from rtdom.motion.description import (
    ABB_TO_CHAIN,
    ARMS,
    CHAIN_ORDER,
    CHAIN_TO_ABB,
    YUMI,
    compose_flange_pose,
    flange_to_tcp,
    mjcf_robot_xml,
    urdf_xml,
)
from rtdom.motion.kinematics import YumiKinematics

POS_ATOL_M = 1e-6
ROT_ATOL_RAD = 1e-6
N_CONFIGS = 200
#: Deliberately not at the origin, so a base-frame slip would show.
MJ_BASE_POS_M = (0.25, -0.1, 0.72)


def _rot_err(R_a: np.ndarray, R_b: np.ndarray) -> float:
    return float(np.linalg.norm(pin.log3(R_a.T @ R_b)))


def _mujoco_model() -> mujoco.MjModel:
    body, actuators = mjcf_robot_xml(base_pos_m=MJ_BASE_POS_M)
    # Joint ranges in the fragment are radians; MJCF's default angle unit is degrees.
    xml = (
        '<mujoco><compiler angle="radian"/>'
        f"<worldbody>{body}</worldbody><actuator>{actuators}</actuator></mujoco>"
    )
    return mujoco.MjModel.from_xml_string(xml)


@pytest.fixture(scope="module")
def mj() -> tuple[mujoco.MjModel, mujoco.MjData]:
    model = _mujoco_model()
    return model, mujoco.MjData(model)


@pytest.fixture(scope="module")
def kin() -> YumiKinematics:
    return YumiKinematics()


@pytest.fixture(scope="module")
def pin_full() -> tuple[pin.Model, pin.Data]:
    model = pin.buildModelFromXML(urdf_xml())
    return model, model.createData()


def _random_configs(arm: str, n: int, seed: int) -> np.ndarray:
    spec = YUMI.arm(arm)
    return np.random.default_rng(seed).uniform(spec.lower_rad, spec.upper_rad, size=(n, 7))


def _mj_site_pose_in_base(
    model: mujoco.MjModel, data: mujoco.MjData, arm: str, q_abb: np.ndarray, site: str
) -> np.ndarray:
    data.qpos[:] = 0.0
    for k in range(7):
        data.qpos[model.joint(f"{arm}/joint_{k + 1}").qposadr[0]] = q_abb[k]
    mujoco.mj_kinematics(model, data)
    base = model.body("yumi_base_link").id
    T_w_b = np.eye(4)
    T_w_b[:3, :3] = data.xmat[base].reshape(3, 3)
    T_w_b[:3, 3] = data.xpos[base]
    s = model.site(f"{arm}/{site}").id
    T_w_s = np.eye(4)
    T_w_s[:3, :3] = data.site_xmat[s].reshape(3, 3)
    T_w_s[:3, 3] = data.site_xpos[s]
    return np.linalg.inv(T_w_b) @ T_w_s


def _pin_frame_in_base(
    model: pin.Model, data: pin.Data, arm: str, q_abb: np.ndarray, frame: str
) -> np.ndarray:
    """Straight from the full 14-DOF URDF model, independent of YumiKinematics."""
    q = pin.neutral(model)
    for k in range(7):
        q[model.joints[model.getJointId(f"{arm}/joint_{k + 1}")].idx_q] = q_abb[k]
    pin.framesForwardKinematics(model, data, q)
    T_w_b = data.oMf[model.getFrameId("yumi_base_link")].homogeneous
    T_w_f = data.oMf[model.getFrameId(f"{arm}/{frame}")].homogeneous
    return np.linalg.inv(T_w_b) @ T_w_f


def _assert_same_pose(T_a: np.ndarray, T_b: np.ndarray, what: str) -> None:
    dp = float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))
    dr = _rot_err(T_a[:3, :3], T_b[:3, :3])
    assert dp < POS_ATOL_M, f"{what}: position differs by {dp:.3g} m"
    assert dr < ROT_ATOL_RAD, f"{what}: orientation differs by {dr:.3g} rad"


@pytest.mark.parametrize("arm", ARMS)
def test_urdf_mujoco_and_table_agree_on_flange_and_tcp(
    arm: str,
    mj: tuple[mujoco.MjModel, mujoco.MjData],
    pin_full: tuple[pin.Model, pin.Data],
    kin: YumiKinematics,
) -> None:
    T_flange_tcp = flange_to_tcp()
    for i, q in enumerate(_random_configs(arm, N_CONFIGS, seed=11 if arm == "left" else 12)):
        T_table = compose_flange_pose(arm, q)
        T_urdf = _pin_frame_in_base(*pin_full, arm, q, "flange")
        T_mj = _mj_site_pose_in_base(*mj, arm, q, "flange")
        _assert_same_pose(T_urdf, T_table, f"{arm} #{i} flange urdf vs table")
        _assert_same_pose(T_mj, T_table, f"{arm} #{i} flange mujoco vs table")
        _assert_same_pose(kin.fk(arm, q, "flange"), T_table, f"{arm} #{i} flange fk vs table")

        T_table_tcp = T_table @ T_flange_tcp
        T_urdf_tcp = _pin_frame_in_base(*pin_full, arm, q, "tcp")
        T_mj_tcp = _mj_site_pose_in_base(*mj, arm, q, "tcp")
        _assert_same_pose(T_urdf_tcp, T_table_tcp, f"{arm} #{i} tcp urdf vs table")
        _assert_same_pose(T_mj_tcp, T_table_tcp, f"{arm} #{i} tcp mujoco vs table")
        _assert_same_pose(kin.fk(arm, q, "tcp"), T_table_tcp, f"{arm} #{i} tcp fk vs table")


def test_configurations_actually_move_the_flange() -> None:
    """Guards the agreement test against a degenerate table (e.g. joints ignored)."""
    qs = _random_configs("left", 20, seed=3)
    positions = np.array([compose_flange_pose("left", q)[:3, 3] for q in qs])
    assert np.ptp(positions, axis=0).min() > 0.1


def test_urdf_joint_limits_match_table(pin_full: tuple[pin.Model, pin.Data]) -> None:
    model, _ = pin_full
    for arm in ARMS:
        spec = YUMI.arm(arm)
        for k in range(7):
            idx = model.joints[model.getJointId(f"{arm}/joint_{k + 1}")].idx_q
            assert model.lowerPositionLimit[idx] == pytest.approx(spec.lower_rad[k], abs=1e-9)
            assert model.upperPositionLimit[idx] == pytest.approx(spec.upper_rad[k], abs=1e-9)


def test_mujoco_joint_ranges_match_table(mj: tuple[mujoco.MjModel, mujoco.MjData]) -> None:
    model, _ = mj
    for arm in ARMS:
        spec = YUMI.arm(arm)
        for k in range(7):
            name = f"{arm}/joint_{k + 1}"
            np.testing.assert_allclose(
                model.jnt_range[model.joint(name).id],
                [spec.lower_rad[k], spec.upper_rad[k]],
                atol=1e-9,
            )
            np.testing.assert_allclose(
                model.actuator_ctrlrange[model.actuator(name).id],
                [spec.lower_rad[k], spec.upper_rad[k]],
                atol=1e-9,
            )


def test_chain_order_maps_are_inverse_permutations() -> None:
    q_abb = np.arange(1.0, 8.0)  # value = ABB number
    q_chain = q_abb[ABB_TO_CHAIN]
    assert tuple(int(v) for v in q_chain) == CHAIN_ORDER
    np.testing.assert_array_equal(q_chain[CHAIN_TO_ABB], q_abb)


def test_pinocchio_chain_follows_the_table(pin_full: tuple[pin.Model, pin.Data]) -> None:
    """Each arm's joints appear in the URDF tree in physical (chain) order 1, 2, 7, 3, 4, 5, 6."""
    model, _ = pin_full
    for arm in ARMS:
        parents = []
        for n in CHAIN_ORDER:
            jid = model.getJointId(f"{arm}/joint_{n}")
            parents.append(model.names[model.parents[jid]])
        expected = ["universe"] + [f"{arm}/joint_{n}" for n in CHAIN_ORDER[:-1]]
        assert parents == expected
