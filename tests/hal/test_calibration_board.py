"""The calibration board in the simulated scene: only when asked, rendered as printed, where
the mount says (real MuJoCo rendering, real OpenCV detection)."""

from __future__ import annotations

import numpy as np
import pytest

from rtdom.config import Config
from rtdom.hal.scene import BOARD_GEOM, BoardMount, build_scene_xml
from rtdom.hal.world import World
from rtdom.motion.kinematics import YumiKinematics
from rtdom.perception.charuco import detect_board, make_board
from rtdom.perception.config import CalibrationConfig

#: One view's PnP pose against the mount's truth (a board 0.8 m away, 22 px squares).
VIEW_POS_TOL_M = 0.002
VIEW_ANGLE_TOL_RAD = np.radians(0.5)


def _facing(p_tcp: np.ndarray, toward: np.ndarray) -> np.ndarray:
    """R_base_tcp with tool +y (the board's face) toward ``toward``, tool z as far down as
    that allows (the board hangs below the gripper)."""
    y = toward - (p_tcp + np.array([0.0, 0.0, -0.1]))
    y /= np.linalg.norm(y)
    z = np.array([0.0, 0.0, -1.0]) + y * y[2]
    z /= np.linalg.norm(z)
    return np.column_stack([np.cross(y, z), y, z])


def test_the_default_world_has_no_board_and_keeps_its_grasps() -> None:
    cfg = Config().world
    xml = build_scene_xml(cfg)
    assert BOARD_GEOM not in xml
    assert "grasp/" in xml


def test_a_board_scene_needs_a_texture_folder() -> None:
    with pytest.raises(ValueError, match="texture_dir"):
        build_scene_xml(Config().world, BoardMount(CalibrationConfig().board))


@pytest.mark.parametrize("arm", ["left", "right"])
def test_board_is_seen_as_printed_where_the_mount_puts_it(arm: str) -> None:
    cal = CalibrationConfig(arm=arm)  # type: ignore[arg-type]
    mount = BoardMount(cal.board, arm, cal.hang_m)
    with World(Config().world, board=mount) as world:
        # The gripper holds the board, not the object (the towel's own edge constraint stays).
        m = world.model
        assert not [
            m.equality(i).name for i in range(m.neq) if m.equality(i).name.startswith("grasp/")
        ]
        kin = YumiKinematics()
        p = np.array([0.42, 0.15 if arm == "left" else -0.15, 0.30])
        res = kin.ik(
            arm, p, world.home_q(arm), _facing(p, np.array(cal.camera_guess_base_m)), restarts=8
        )
        assert res.converged
        world.set_joint_targets(arm, res.q_rad)
        for _ in range(60):
            world.step()
        rgb, _ = world.render_rgbd()
        view, why = detect_board(make_board(cal.board), rgb, world.camera_intrinsics)
        assert view is not None, why
        T_truth = np.linalg.inv(world.T_world_camera) @ world.tcp_pose(arm) @ mount.T_tcp_board()
    assert np.linalg.norm(view.T_camera_board[:3, 3] - T_truth[:3, 3]) < VIEW_POS_TOL_M
    R = view.T_camera_board[:3, :3].T @ T_truth[:3, :3]
    assert np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)) < VIEW_ANGLE_TOL_RAD
