"""Config sections of the servo (``[servo]``), simulated-world (``[sim]``) and camera
(``[camera]``) processes.

The servo (:mod:`rtdom.runtime.servo`) takes the controller daemon's joint targets from the
``joint_targets`` shared-memory channel, smooths them with Ruckig and drives either the MuJoCo
world (backend ``mujoco``, through the ``sim_reference`` / ``sim_feedback`` channels, paced by
the monotonic clock at ``rate_hz``) or the YuMi over EGM (backend ``egm``, clocked by the
robot's 4 ms messages; the sockets and EGM timeouts are in ``[egm]``). The world process
(:mod:`rtdom.runtime.sim_process`) advances the physics in real time, renders the camera and
publishes frames and ground truth over Zenoh. The camera process
(:mod:`rtdom.runtime.camera_process`) takes the world's place on a real cell: a RealSense
D4xx (or a recorded ``.bag``) publishing the same frames on the same key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from rtdom.motion.smoothing import SmootherConfig
from rtdom.runtime.config import RealtimeConfig
from rtdom.schema import param

__all__ = [
    "CameraCalibrationRecord",
    "CameraConfig",
    "ServoBackendName",
    "ServoConfig",
    "SimConfig",
]

ServoBackendName = Literal["mujoco", "egm"]


@dataclass(frozen=True)
class ServoConfig:
    """The servo process: backend, rate, watchdogs, Ruckig limits, real-time options.

    ``smoother`` and ``target_timeout_s`` apply to both backends: with ``backend = "egm"`` the
    servo hands them to the EGM backend in place of ``[egm].smoother`` and
    ``[egm].target_timeout_s`` (one place for the servo's limits).
    """

    backend: ServoBackendName = param(
        "mujoco",
        "mujoco (the simulated world through shared memory) or egm (the YuMi, or the EGM "
        "emulator of `rtdom sim --egm`, over UDP)",
    )
    rate_hz: float = param(
        250.0,
        "servo rate of the mujoco backend [Hz]; the egm backend is clocked by the robot "
        "(one Ruckig step per EGM message, [egm].cycle_s)",
        ge=10.0,
        le=1000.0,
    )
    target_timeout_s: float = param(
        0.2,
        "daemon targets older than this are stale: the arms stop through Ruckig [s]",
        gt=0.0,
        le=10.0,
    )
    feedback_timeout_s: float = param(
        0.05,
        "mujoco backend: world feedback older than this is a communication loss [s]",
        gt=0.0,
        le=10.0,
    )
    stop_timeout_s: float = param(
        0.8,
        "on SIGTERM/SIGINT, brake for at most this long before exiting [s]; the default "
        "leaves room to exit within 1 s",
        gt=0.0,
        le=10.0,
    )
    targets_wait_s: float = param(
        10.0,
        "at start, wait this long for the daemon to create the joint_targets channel [s]",
        ge=0.0,
        le=600.0,
    )
    spin_us: float = param(
        100.0,
        "mujoco backend: busy-wait this long before each cycle instead of sleeping [us]",
        ge=0.0,
        le=5000.0,
    )
    smoother: SmootherConfig = param(SmootherConfig(), "Ruckig limits per joint")
    realtime: RealtimeConfig = param(
        RealtimeConfig(), "real-time options of the servo thread (SCHED_FIFO, affinity, GC)"
    )

    @property
    def period_s(self) -> float:
        """Servo period of the mujoco backend [s]."""
        return 1.0 / self.rate_hz

    def validate(self) -> None:
        period_s = 1.0 / self.rate_hz
        if self.target_timeout_s <= 2.0 * period_s:
            raise ValueError(
                f"target_timeout_s: {self.target_timeout_s:g} s must span more than two servo "
                f"cycles ({2.0 * period_s:g} s)"
            )
        if self.feedback_timeout_s <= 2.0 * period_s:
            raise ValueError(
                f"feedback_timeout_s: {self.feedback_timeout_s:g} s must span more than two "
                f"servo cycles ({2.0 * period_s:g} s)"
            )
        if self.spin_us * 1e-6 >= period_s:
            raise ValueError(
                f"spin_us: {self.spin_us:g} us must be < the servo period ({period_s * 1e6:g} us)"
            )


@dataclass(frozen=True)
class SimConfig:
    """The simulated-world process (``rtdom sim``): pacing, camera and ground-truth output."""

    camera_rate_hz: float = param(
        30.0, "camera frames per simulated second [Hz] (paper: 30 FPS)", gt=0.0, le=240.0
    )
    publish_frames: bool = param(
        True, "render the camera and publish RGB-D frames on rtdom/{robot}/camera/rgbd"
    )
    render_thread: bool = param(
        True,
        "render the camera on its own thread from a snapshot of the physics state, so a "
        "render (about 4 ms at 640x480) does not delay the physics or the EGM emulator; a "
        "frame due while the previous one still renders is dropped and counted; false "
        "renders on the physics thread",
    )
    publish_ground_truth: bool = param(
        True,
        "publish the marker positions in the robot base frame (3N values [m]) as the feature "
        "'gt_markers' at the camera rate (tests and the demo use it as ground truth)",
    )
    realtime_pacing: bool = param(
        True,
        "advance the physics in step with the monotonic clock; false runs it as fast as the "
        "CPU allows (offline runs; a servo then sees sim time run fast)",
    )
    chunk_steps: int = param(
        2,
        "physics steps per chunk: the newest servo reference is applied and the feedback "
        "written once per chunk (2 steps of 1/480 s ≈ the servo's 4 ms)",
        ge=1,
        le=100,
    )
    max_lag_s: float = param(
        0.1,
        "when the physics falls behind real time by more than this, the backlog is dropped "
        "(no catch-up burst) and a warning logged [s]",
        gt=0.0,
        le=10.0,
    )
    warn_interval_s: float = param(
        1.0, "at most one falling-behind warning per this interval [s]", gt=0.0
    )


#: Frame rates a RealSense D4xx offers for 640×480 colour and depth together [FPS].
REALSENSE_FPS = (6, 15, 30, 60)


@dataclass(frozen=True)
class CameraCalibrationRecord:
    """How ``[camera]``'s pose was measured: written by ``rtdom calibrate camera`` into its
    fragment beside the pose, read by nobody at run time (it is the pose's provenance).

    Residuals are per view, of ``T_base_camera · T_camera_board`` against FK ·
    ``T_tcp_board`` (:mod:`rtdom.perception.charuco`); empty/zero until a calibration ran.
    """

    stamp: str = param("", "when the calibration ran (UTC, ISO 8601)")
    arm: str = param("", "the arm that held the board")
    method: str = param("", "cv2.calibrateHandEye method, then the joint reprojection fit")
    views: int = param(0, "poses in which the board was found and used", ge=0)
    poses_visited: int = param(0, "poses the arm visited", ge=0)
    position_residual_rms_mm: float = param(
        0.0, "rms position residual over the views [mm]", ge=0.0
    )
    position_residual_max_mm: float = param(0.0, "largest position residual [mm]", ge=0.0)
    angle_residual_rms_deg: float = param(0.0, "rms angle residual over the views [deg]", ge=0.0)
    angle_residual_max_deg: float = param(0.0, "largest angle residual [deg]", ge=0.0)
    reprojection_rms_px: float = param(0.0, "rms corner reprojection error of the fit [px]", ge=0.0)
    board_position_tcp_m: tuple[float, float, float] = param(
        (0.0, 0.0, 0.0), "the board frame's origin in the TCP frame, as solved [m]", length=3
    )
    board_quat_tcp_wxyz: tuple[float, float, float, float] = param(
        (1.0, 0.0, 0.0, 0.0),
        "the board frame's orientation in the TCP frame (w, x, y, z)",
        length=4,
    )
    views_q_rad: tuple[tuple[float, ...], ...] = param(
        (), "joints of every view used, ABB order [rad]"
    )


@dataclass(frozen=True)
class CameraConfig:
    """The camera process (``rtdom camera``): which RealSense, its streams, where it sits.

    ``position_base_m`` and ``quat_base_wxyz`` are T_base_camera, the pose of the colour
    camera's optical frame (OpenCV convention: x right, y down, z forward) in the robot base
    frame, from a hand-eye calibration.
    """

    serial: str = param("", "serial number of the RealSense to open; empty = the first one found")
    width_px: int = param(640, "colour and depth width [px] (paper: 640)", ge=16, le=1920)
    height_px: int = param(480, "colour and depth height [px] (paper: 480)", ge=16, le=1080)
    fps: int = param(30, "frame rate [FPS] (paper: 30); one of 6, 15, 30, 60", ge=1, le=60)
    bag_path: str = param(
        "",
        "play this recording (pyrealsense2 playback: a .bag, or the .db3 that librealsense "
        "2.59 records) instead of opening a device; empty = a live camera",
    )
    bag_repeat: bool = param(True, "start the .bag over at its end; false stops the process there")
    position_base_m: tuple[float, float, float] = param(
        (0.0, 0.0, 0.0), "camera optical centre in the robot base frame [m]", length=3
    )
    quat_base_wxyz: tuple[float, float, float, float] = param(
        (1.0, 0.0, 0.0, 0.0),
        "camera orientation in the robot base frame, unit quaternion (w, x, y, z)",
        length=4,
    )
    frame_timeout_s: float = param(
        1.0,
        "no frame for this long means the camera is gone: log one line, close it and reopen [s]",
        gt=0.0,
        le=30.0,
    )
    retry_s: float = param(1.0, "interval between attempts to reopen a lost camera [s]", gt=0.0)
    calibration: CameraCalibrationRecord = param(
        CameraCalibrationRecord(),
        "provenance of position_base_m / quat_base_wxyz (written by rtdom calibrate camera)",
    )

    def validate(self) -> None:
        if self.fps not in REALSENSE_FPS:
            raise ValueError(f"fps: must be one of {list(REALSENSE_FPS)} (got {self.fps})")
        n = math.sqrt(sum(q * q for q in self.quat_base_wxyz))
        if not abs(n - 1.0) <= 1e-3:
            raise ValueError(f"quat_base_wxyz: must be a unit quaternion (norm {n:.6g})")
