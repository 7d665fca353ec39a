"""``rtdom calibrate camera``: eye-to-hand calibration of the camera against the robot base.

One gripper holds a ChArUco board (:class:`~rtdom.perception.config.CalibrationConfig`, its
mount convention there). The arm visits ``[calibration].poses`` poses drawn inside the arm's
``[envelope]`` box, each turned toward a rough guess of the camera's position, each reached
through the daemon's own pieces: pinocchio IK (:class:`~rtdom.motion.kinematics.YumiKinematics`
with ``[ik]``) for the joint target and Ruckig (:class:`~rtdom.motion.servo_core.ServoCore`
with ``[servo].smoother``) for the motion. At each pose, arm at rest: one image, the board's
pose by ``solvePnP`` on its ChArUco corners (:func:`~rtdom.perception.charuco.detect_board`),
the gripper's pose by FK of the *measured* joints. ``cv2.calibrateHandEye`` in its eye-to-hand
form (:func:`~rtdom.perception.charuco.solve_eye_to_hand`) gives ``T_base_camera``.

Refusals (:class:`CalibrationRefused`, one readable reason): fewer poses asked than
``min_views``; the sampler finds too few reachable poses; or the board is found (at least
``min_corners`` corners) in fewer than ``min_views`` poses — the reason lists why the others
failed.

The result: a TOML fragment
    :func:`write_fragment` writes ``[camera] position_base_m`` / ``quat_base_wxyz`` (the
    fields the camera process reads) and ``[camera.calibration]`` (residuals, the board in the
    gripper, the joints of every view used) to ``[calibration].fragment``, atomically (a
    temporary file in the same folder, then ``os.replace``: a reader sees the old file or the
    new one, never half of one). rtdom's configs had no includes; :mod:`rtdom.config` now
    takes a top-level ``include = ["camera_calibration.toml"]`` (paths relative to the
    including file; a key set both in the file and in a fragment is an error, so a stale
    hand-typed camera pose cannot silently win over the calibration). The fragment is a
    file the config names rather than values pasted into it, so re-calibrating rewrites one
    generated file and never touches the hand-written config.

Where it runs: :class:`SimRig` — the simulated world with the board on the gripper
(:class:`~rtdom.hal.scene.BoardMount`), in-process, the camera rendered by MuJoCo, the
servo loop stepping the physics. That is what the command runs today, and what the test
checks against the simulated camera's known pose (3 mm, 0.3°).

On the live deployment (``--live``): :class:`~rtdom.tasks.calibration_live.LiveRig` — the
daemon stopped, the running servo (EGM, or the simulated world's) moves the arm through the
``joint_targets`` channel, the camera process gives the frames. The sampler, detection, solve
and fragment are this module's. The camera process may run with a placeholder pose (the
frames' pose is not used here); the gripper must hold the board by the mount convention.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import tomli_w

from rtdom.hal.scene import TABLE_TOP_Z_M, BoardMount
from rtdom.hal.world import World
from rtdom.motion.config import EnvelopeConfig, IKConfig
from rtdom.motion.kinematics import YumiKinematics
from rtdom.motion.servo_core import ServoCore
from rtdom.motion.smoothing import SmootherConfig
from rtdom.perception.charuco import BoardView, detect_board, make_board, solve_eye_to_hand
from rtdom.perception.config import CalibrationConfig
from rtdom.schema import build
from rtdom.world.config import WorldConfig

__all__ = [
    "CalibrationRefused",
    "CalibrationResult",
    "Rig",
    "SimRig",
    "calibrate_camera",
    "fragment_dict",
    "pose_error",
    "sample_poses",
    "with_overrides",
    "write_fragment",
]

#: Centre of the sampled TCP positions per arm, robot base frame [m]: the comfortable TCP
#: position (0.40, ±0.15) raised to 0.30 m so the hanging board clears the table.
SAMPLE_CENTRE_M: dict[str, tuple[float, float, float]] = {
    "left": (0.40, 0.15, 0.30),
    "right": (0.40, -0.15, 0.30),
}
#: Attempts of the sampler per pose asked before it gives up.
_ATTEMPTS_PER_POSE = 40
#: Longest a move may take before the rig reports it failed [s].
_MOVE_TIMEOUT_S = 10.0


class CalibrationRefused(RuntimeError):
    """The calibration cannot give a trustworthy pose; ``str()`` says why."""


class Rig(Protocol):
    """What the calibration drives: one arm and one camera.

    ``move_joints`` blocks until the arm has reached ``q_rad`` (ABB order [rad]) through
    Ruckig and settled, and returns the measured joints [rad] (or None if it could not get
    there); ``capture`` returns (rgb uint8 (H, W, 3), (fx, fy, cx, cy) [px]).
    """

    def joints(self) -> np.ndarray: ...

    def move_joints(self, q_rad: np.ndarray) -> np.ndarray | None: ...

    def capture(self) -> tuple[np.ndarray, tuple[float, float, float, float]]: ...

    def close(self) -> None: ...


class SimRig:
    """The simulated world with the board on ``mount.arm``'s gripper, in-process.

    The servo loop is the servo's: one :class:`ServoCore` (Ruckig, reference guard) stepped
    every ``chunk_steps`` physics steps, its reference written to the world's joint targets.
    The other arm holds its home pose. ``T_base_camera_truth`` is the simulated camera's pose
    in the base frame, the figure the calibration is checked against.
    """

    def __init__(
        self,
        world_cfg: WorldConfig,
        mount: BoardMount,
        smoother: SmootherConfig,
        *,
        settle_s: float = 0.3,
        chunk_steps: int = 2,
    ) -> None:
        self.world = World(world_cfg, board=mount)
        self.arm = mount.arm
        self._chunk = int(chunk_steps)
        self._dt_s = self._chunk * world_cfg.physics_dt_s
        self._settle_steps = round(settle_s / world_cfg.physics_dt_s)
        self.core = ServoCore((self.arm,), smoother, self._dt_s)
        q, qd = self.world.joint_state(self.arm)
        self.core.seed(0, q, qd)
        self._t_ns = 0
        self.T_base_camera_truth = (
            np.linalg.inv(self.world.T_world_base) @ self.world.T_world_camera
        )

    def close(self) -> None:
        self.world.close()

    def joints(self) -> np.ndarray:
        return self.world.joint_state(self.arm)[0]

    def move_joints(self, q_rad: np.ndarray) -> np.ndarray | None:
        core, world = self.core, self.world
        core.set_target(0, np.asarray(q_rad, dtype=float), self._t_ns)
        for _ in range(math.ceil(_MOVE_TIMEOUT_S / self._dt_s)):
            self._t_ns += round(self._dt_s * 1e9)
            core.step(0, self._t_ns)
            world.set_joint_targets(self.arm, core.q_ref_rad[0])
            world.step_physics(self._chunk)
            if core.at_rest(0):
                break
        else:
            return None
        world.step_physics(self._settle_steps)
        return self.joints()

    def capture(self) -> tuple[np.ndarray, tuple[float, float, float, float]]:
        rgb, _ = self.world.render_rgbd()
        return rgb, self.world.camera_intrinsics


def _facing_rotation(p_tcp: np.ndarray, cal: CalibrationConfig, mount: BoardMount) -> np.ndarray:
    """R_base_tcp whose board (hanging below the TCP) faces ``camera_guess_base_m``."""
    guess = np.asarray(cal.camera_guess_base_m, dtype=float)
    hang = mount.hang_m + 0.5 * mount.board.size_m[1]
    R = np.diag([1.0, -1.0, -1.0])  # start with the tool pointing down (the IK's default)
    for _ in range(2):  # the board centre depends on the rotation: refine once
        c = p_tcp + R[:, 2] * hang
        y = guess - c
        y /= np.linalg.norm(y)
        z = np.array([0.0, 0.0, -1.0]) - y * (-y[2])
        z /= np.linalg.norm(z)
        R = np.column_stack([np.cross(y, z), y, z])
    return R


def _rotvec(v: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def sample_poses(
    cal: CalibrationConfig,
    envelope: EnvelopeConfig,
    kin: YumiKinematics,
    q_start: np.ndarray,
    *,
    table_z_base_m: float = TABLE_TOP_Z_M,
) -> list[np.ndarray]:
    """``cal.poses`` joint targets (ABB order [rad]) for ``cal.arm``, in visiting order.

    TCP positions uniform in ``SAMPLE_CENTRE_M[arm] ± half_range_m`` ∩ the arm's envelope box;
    orientation: the board faces ``camera_guess_base_m``, then turned by a random rotation of
    up to ``tilt_deg`` (uniform axis). Kept when the board's corners stay ``table_clearance_m``
    above the table (``table_z_base_m``, base frame) and on the arm's side of the base's x–z
    plane (clear of the other arm at home), and the IK converges from the previous pose. Raises
    :class:`CalibrationRefused` when too few such poses are found.
    """
    arm = cal.arm
    mount = BoardMount(cal.board, arm, cal.hang_m)
    box_lo = np.asarray(getattr(envelope, f"{arm}_box_min_m"), dtype=float)
    box_hi = np.asarray(getattr(envelope, f"{arm}_box_max_m"), dtype=float)
    centre = np.asarray(SAMPLE_CENTRE_M[arm])
    half = np.asarray(cal.half_range_m)
    lo, hi = np.maximum(centre - half, box_lo), np.minimum(centre + half, box_hi)
    if np.any(lo > hi):
        raise CalibrationRefused(
            f"the sampling region {centre.tolist()} ± {half.tolist()} m does not meet the "
            f"{arm} arm's [envelope] box {box_lo.tolist()} .. {box_hi.tolist()}"
        )
    h_m = cal.board.size_m[1]
    b = cal.board
    m = b.margin_m
    corners_board = np.array(
        [[x, y, 0.0, 1.0] for x in (-m, b.squares_x * b.square_m + m) for y in (-m, h_m - m)]
    )
    T_tcp_board = mount.T_tcp_board()
    side = 1.0 if arm == "left" else -1.0
    rng = np.random.default_rng(cal.seed)
    tilt = math.radians(cal.tilt_deg)
    q = np.asarray(q_start, dtype=float)
    out: list[np.ndarray] = []
    for _ in range(_ATTEMPTS_PER_POSE * cal.poses):
        if len(out) == cal.poses:
            break
        p = rng.uniform(lo, hi)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = _rotvec(axis * rng.uniform(0.0, tilt)) @ _facing_rotation(p, cal, mount)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = p
        corners = (T @ T_tcp_board @ corners_board.T).T[:, :3]
        if corners[:, 2].min() < table_z_base_m + cal.table_clearance_m:
            continue
        if (side * corners[:, 1]).min() < 0.0:
            continue
        res = kin.ik(arm, p, q, R, restarts=4)
        if not res.converged:
            continue
        q = res.q_rad
        out.append(q.copy())
    if len(out) < cal.poses:
        raise CalibrationRefused(
            f"found only {len(out)} reachable board poses of the {cal.poses} asked in the "
            f"{arm} arm's region (widen [calibration].half_range_m or lower tilt_deg)"
        )
    return out


@dataclass(frozen=True)
class CalibrationResult:
    """A solved calibration: ``T_base_camera`` (4×4, OpenCV optical frame in the base frame
    [m]) and ``T_tcp_board``; per view used the joints ``q_views_rad`` (ABB order [rad]) and
    the residuals (position [m], angle [rad]) of the solved pair; ``reprojection_rms_px``;
    ``refused`` the poses not used, each (index, reason)."""

    arm: str
    method: str
    T_base_camera: np.ndarray
    T_tcp_board: np.ndarray
    q_views_rad: tuple[np.ndarray, ...]
    position_residuals_m: np.ndarray
    angle_residuals_rad: np.ndarray
    reprojection_rms_px: float
    poses_visited: int
    refused: tuple[tuple[int, str], ...]

    @property
    def views(self) -> int:
        return len(self.q_views_rad)

    def summary(self) -> str:
        """Residuals in one line: rms and max position [mm], angle [deg], reprojection [px]."""
        p_mm = 1000.0 * self.position_residuals_m
        a_deg = np.degrees(self.angle_residuals_rad)
        return (
            f"{self.views} views of {self.poses_visited} poses; residuals: position rms "
            f"{np.sqrt(np.mean(p_mm**2)):.2f} mm (max {p_mm.max():.2f}), angle rms "
            f"{np.sqrt(np.mean(a_deg**2)):.3f} deg (max {a_deg.max():.3f}), reprojection rms "
            f"{self.reprojection_rms_px:.3f} px"
        )


def calibrate_camera(
    rig: Rig,
    cal: CalibrationConfig,
    *,
    envelope: EnvelopeConfig,
    ik: IKConfig,
    poses: Sequence[np.ndarray] | None = None,
    table_z_base_m: float = TABLE_TOP_Z_M,
) -> CalibrationResult:
    """Drive ``rig`` through the poses (``poses``, joint targets, or :func:`sample_poses` with
    the table top at ``table_z_base_m`` in the base frame [m]), detect the board, solve the
    camera (module docstring). Raises :class:`CalibrationRefused` with the reason when it
    cannot."""
    n_asked = cal.poses if poses is None else len(poses)
    if n_asked < cal.min_views:
        raise CalibrationRefused(
            f"{n_asked} poses asked, but the board must be seen in at least "
            f"[calibration].min_views = {cal.min_views}"
        )
    kin = YumiKinematics(ik)
    targets = (
        list(poses)
        if poses is not None
        else sample_poses(cal, envelope, kin, rig.joints(), table_z_base_m=table_z_base_m)
    )
    board = make_board(cal.board)
    T_base_tcp: list[np.ndarray] = []
    views: list[BoardView] = []
    q_used: list[np.ndarray] = []
    refused: list[tuple[int, str]] = []
    intrinsics: tuple[float, float, float, float] | None = None
    for i, q_target in enumerate(targets):
        q = rig.move_joints(q_target)
        if q is None:
            refused.append((i, "the arm did not reach the pose"))
            continue
        rgb, intrinsics = rig.capture()
        view, why = detect_board(board, rgb, intrinsics, min_corners=cal.min_corners)
        if view is None:
            refused.append((i, why))
            continue
        T_base_tcp.append(kin.fk(cal.arm, q))
        views.append(view)
        q_used.append(q)
    if len(views) < cal.min_views:
        reasons = "; ".join(f"pose {i}: {why}" for i, why in refused[:5])
        more = f" (and {len(refused) - 5} more)" if len(refused) > 5 else ""
        raise CalibrationRefused(
            f"the board was seen in {len(views)} of {len(targets)} poses, at least "
            f"{cal.min_views} needed ([calibration].min_views); {reasons}{more}"
        )
    sol = solve_eye_to_hand(
        T_base_tcp,
        [v.T_camera_board for v in views],
        method=cal.method,
        board=board,
        views=views,
        intrinsics=intrinsics,
    )
    return CalibrationResult(
        arm=cal.arm,
        method=cal.method,
        T_base_camera=sol.T_base_camera,
        T_tcp_board=sol.T_tcp_board,
        q_views_rad=tuple(q_used),
        position_residuals_m=sol.position_residuals_m,
        angle_residuals_rad=sol.angle_residuals_rad,
        reprojection_rms_px=sol.reprojection_rms_px,
        poses_visited=len(targets),
        refused=tuple(refused),
    )


def pose_error(T_estimate: np.ndarray, T_truth: np.ndarray) -> tuple[float, float]:
    """(position error [m], angle error [rad]) of one rigid transform against another."""
    dp = float(np.linalg.norm(T_estimate[:3, 3] - T_truth[:3, 3]))
    R = T_estimate[:3, :3].T @ T_truth[:3, :3]
    return dp, float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def _quat_wxyz(R: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a rotation matrix, w ≥ 0 (Shepperd's method)."""
    t = float(np.trace(R))
    if t > 0.0:
        s = 2.0 * math.sqrt(t + 1.0)
        q = (0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s)
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-300))
        v = [0.0, 0.0, 0.0]
        v[i] = 0.25 * s
        v[j] = (R[j, i] + R[i, j]) / s
        v[k] = (R[k, i] + R[i, k]) / s
        q = ((R[k, j] - R[j, k]) / s, v[0], v[1], v[2])
    n = math.sqrt(sum(c * c for c in q))
    sign = -1.0 if q[0] < 0.0 else 1.0
    return tuple(sign * c / n for c in q)  # type: ignore[return-value]


def fragment_dict(result: CalibrationResult, *, stamp: str = "") -> dict[str, object]:
    """The fragment's tables (``[camera]`` and ``[camera.calibration]``) as a mapping."""
    T = result.T_base_camera
    T_tb = result.T_tcp_board
    p_mm = 1000.0 * result.position_residuals_m
    a_deg = np.degrees(result.angle_residuals_rad)
    record = {
        "stamp": stamp,
        "arm": result.arm,
        "method": result.method,
        "views": result.views,
        "poses_visited": result.poses_visited,
        "position_residual_rms_mm": round(float(np.sqrt(np.mean(p_mm**2))), 4),
        "position_residual_max_mm": round(float(p_mm.max()), 4),
        "angle_residual_rms_deg": round(float(np.sqrt(np.mean(a_deg**2))), 5),
        "angle_residual_max_deg": round(float(a_deg.max()), 5),
        "reprojection_rms_px": round(float(result.reprojection_rms_px), 4),
        "board_position_tcp_m": [round(float(v), 6) for v in T_tb[:3, 3]],
        "board_quat_tcp_wxyz": [round(v, 8) for v in _quat_wxyz(T_tb[:3, :3])],
        "views_q_rad": [[round(float(v), 6) for v in q] for q in result.q_views_rad],
    }
    return {
        "camera": {
            "position_base_m": [round(float(v), 6) for v in T[:3, 3]],
            "quat_base_wxyz": [round(v, 8) for v in _quat_wxyz(T[:3, :3])],
            "calibration": record,
        }
    }


def write_fragment(result: CalibrationResult, path: str | Path, *, stamp: str = "") -> Path:
    """Write the result as a TOML fragment at ``path``, atomically (module docstring)."""
    path = Path(path)
    text = (
        "# Written by `rtdom calibrate camera` (eye-to-hand, ChArUco board). Include it from\n"
        '# the deployment config with  include = ["' + path.name + '"]  and do not edit it:\n'
        "# the next calibration replaces it.\n" + tomli_w.dumps(fragment_dict(result, stamp=stamp))
    )
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def with_overrides(cal: CalibrationConfig, **changes: object) -> CalibrationConfig:
    """``cal`` with the given fields replaced (None values ignored), checked by the config
    schema (types, ranges) as if set in ``[calibration]``. Raises ConfigError."""
    kept = {k: v for k, v in changes.items() if v is not None}
    return build(CalibrationConfig, kept, source="command line", prefix="calibration", base=cal)
