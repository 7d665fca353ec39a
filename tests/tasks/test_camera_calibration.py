"""``rtdom calibrate camera`` on the simulated cell: real MuJoCo rendering of the board on the
gripper, real OpenCV detection and calibrateHandEye, the daemon's pinocchio IK and Ruckig.

The simulated camera's pose is known, so the recovered pose is checked against it."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import numpy as np
import pytest

from rtdom.cli import main
from rtdom.config import Config, load
from rtdom.hal.scene import BoardMount
from rtdom.motion.kinematics import YumiKinematics
from rtdom.perception.config import CalibrationConfig
from rtdom.runtime.camera_process import T_base_camera_from_config
from rtdom.tasks.calibration import (
    CalibrationRefused,
    SimRig,
    calibrate_camera,
    pose_error,
    write_fragment,
)

#: The issue's figure: the recovered camera pose within 3 mm and 0.3 deg of the simulated one.
CAMERA_POS_TOL_M = 0.003
CAMERA_ANGLE_TOL_RAD = math.radians(0.3)
#: The fragment rounds positions to 1 um and quaternions to 1e-8.
FRAGMENT_TOL = 1e-5


def _rig(cfg: Config, cal: CalibrationConfig) -> SimRig:
    return SimRig(cfg.world, BoardMount(cal.board, cal.arm, cal.hang_m), cfg.servo.smoother)


def test_recovers_the_simulated_camera_pose_and_writes_a_loadable_fragment(
    tmp_path: Path,
) -> None:
    cfg = Config()
    cal = cfg.calibration
    rig = _rig(cfg, cal)
    try:
        result = calibrate_camera(rig, cal, envelope=cfg.envelope, ik=cfg.ik)
    finally:
        rig.close()
    dp, da = pose_error(result.T_base_camera, rig.T_base_camera_truth)
    assert dp < CAMERA_POS_TOL_M, f"position error {dp * 1000:.2f} mm"
    assert da < CAMERA_ANGLE_TOL_RAD, f"angle error {math.degrees(da):.3f} deg"
    # The by-product, the board in the gripper, matches the mount too.
    bp, ba = pose_error(
        result.T_tcp_board, BoardMount(cal.board, cal.arm, cal.hang_m).T_tcp_board()
    )
    assert bp < CAMERA_POS_TOL_M and ba < CAMERA_ANGLE_TOL_RAD
    assert result.views >= cal.min_views and result.poses_visited == cal.poses
    assert result.reprojection_rms_px < 0.5
    # Every view used was inside the left arm's envelope box (the daemon's FK of its joints).
    kin = YumiKinematics(cfg.ik)
    lo, hi = np.array(cfg.envelope.left_box_min_m), np.array(cfg.envelope.left_box_max_m)
    for q in result.q_views_rad:
        p = kin.fk("left", q)[:3, 3]
        assert np.all(p >= lo - 1e-3) and np.all(p <= hi + 1e-3)

    frag = tmp_path / "camera_calibration.toml"
    frag.write_text("stale", encoding="utf-8")  # replaced whole, not appended to
    write_fragment(result, frag, stamp="2026-01-01T00:00:00+00:00")
    assert [p.name for p in tmp_path.iterdir()] == [frag.name]  # no temporary file left
    main_cfg = tmp_path / "robot.toml"
    main_cfg.write_text(f'include = ["{frag.name}"]\n', encoding="utf-8")
    loaded = load(main_cfg)
    T_loaded = T_base_camera_from_config(loaded.camera)
    assert np.abs(T_loaded - result.T_base_camera).max() < FRAGMENT_TOL
    rec = loaded.camera.calibration
    assert rec.views == result.views and len(rec.views_q_rad) == result.views
    assert rec.position_residual_rms_mm > 0.0 and rec.arm == "left"


def test_refuses_when_the_board_is_turned_away_from_the_camera() -> None:
    cfg = Config()
    # The board faces a point far to the robot's left: the camera sees it edge-on or from behind.
    cal = dataclasses.replace(
        cfg.calibration, poses=4, min_views=3, camera_guess_base_m=(0.4, 0.9, 0.3)
    )
    rig = _rig(cfg, cal)
    try:
        with pytest.raises(CalibrationRefused, match=r"seen in 0 of 4 poses, at least 3 needed"):
            calibrate_camera(rig, cal, envelope=cfg.envelope, ik=cfg.ik)
    finally:
        rig.close()


def test_cli_refuses_too_few_poses_with_the_reason(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["calibrate", "camera", "--poses", "2", "--out", "/nonexistent/x.toml"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "refused" in err and "2 poses asked" in err and "min_views = 8" in err


def test_cli_calibrates_with_the_right_arm_and_prints_the_figure(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cal.toml"
    rc = main(["calibrate", "camera", "--arm", "right", "--poses", "12", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    m = re.search(r"position error ([0-9.]+) mm, angle error ([0-9.]+) deg", text)
    assert m is not None, text
    assert float(m.group(1)) < CAMERA_POS_TOL_M * 1000 and float(m.group(2)) < 0.3
    assert "residuals: position rms" in text
    (tmp_path / "robot.toml").write_text('include = ["cal.toml"]\n', encoding="utf-8")
    assert load(tmp_path / "robot.toml").camera.calibration.arm == "right"


def test_a_camera_away_from_the_guess_is_found_where_it_is() -> None:
    """The guess only turns the board; a camera moved 10 cm and re-aimed is recovered."""
    cfg = Config()
    camera = dataclasses.replace(
        cfg.world.camera, pos_m=(0.93, 0.08, 0.76), lookat_m=(0.5, 0.05, 0.12)
    )
    cfg = dataclasses.replace(cfg, world=dataclasses.replace(cfg.world, camera=camera))
    cal = dataclasses.replace(cfg.calibration, poses=12)
    rig = _rig(cfg, cal)
    try:
        result = calibrate_camera(rig, cal, envelope=cfg.envelope, ik=cfg.ik)
    finally:
        rig.close()
    assert np.linalg.norm(rig.T_base_camera_truth[:3, 3] - cal.camera_guess_base_m) > 0.09
    dp, da = pose_error(result.T_base_camera, rig.T_base_camera_truth)
    assert dp < CAMERA_POS_TOL_M and da < CAMERA_ANGLE_TOL_RAD
