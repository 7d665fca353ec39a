"""ChArUco board: its image, its detection and pose in a camera image, and eye-to-hand solving.

Pure computation on arrays with OpenCV's ``aruco`` module (``cv2.aruco.CharucoBoard``,
``cv2.aruco.CharucoDetector``, ``cv2.solvePnP``, ``cv2.calibrateHandEye``); no MuJoCo, no
robot. :mod:`rtdom.hal.scene` renders :func:`board_texture` on a gripper and
:mod:`rtdom.tasks.calibration` drives the arm and calls :func:`detect_board` and
:func:`solve_eye_to_hand`.

Frames
    The **board frame** is OpenCV's: origin at the outer corner of the first chessboard
    square (the top-left of :func:`board_texture`'s squares, inside the white margin), x
    along the board's columns (its long side), y along its rows, z = x × y *into* the board
    (away from a camera that sees the printed face). ``T_camera_board`` maps board points
    into the camera's OpenCV optical frame (x right, y down, z forward) [m].

Eye-to-hand
    The camera is fixed in the robot base frame and the board is fixed in the gripper, so
    for every view i: ``T_base_camera · T_camera_board_i = T_base_tcp_i · T_tcp_board``
    with two unknowns, ``T_base_camera`` and ``T_tcp_board``. ``cv2.calibrateHandEye`` is
    written for the eye-in-hand case (camera on the gripper); given the *inverted* gripper
    poses (base → gripper, ``inv(T_base_tcp_i)``) in place of gripper → base, the
    "camera-to-gripper" transform it returns is ``T_base_camera``.
    :func:`solve_eye_to_hand` then recovers ``T_tcp_board`` as the mean over the views and,
    given the detected corners, refines both transforms together by least squares on the
    reprojection error of every corner of every view (``scipy.optimize.least_squares``,
    12 parameters), and reports how far each view disagrees with the pair (the residuals).

    Why the refinement: the closed-form solve weighs each view's PnP pose equally, and a
    PnP pose is least certain along the line of sight (a board 0.8 m away, 22 px squares:
    about 0.5 mm per view, correlated with the board's tilt). On the simulated cell the
    closed form alone lands 2-4 mm from the true camera position with 20 views; the joint
    reprojection fit, which trusts the FK and weighs each corner by what the image says,
    lands well under 1 mm (README, "Camera calibration").
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares

from rtdom.perception.config import CharucoBoardConfig

__all__ = [
    "BoardView",
    "EyeToHandSolution",
    "HAND_EYE_METHODS",
    "board_texture",
    "detect_board",
    "make_board",
    "solve_eye_to_hand",
]

#: ``[calibration].method`` → OpenCV's hand-eye method.
HAND_EYE_METHODS: dict[str, int] = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}


def make_board(cfg: CharucoBoardConfig) -> cv2.aruco.CharucoBoard:
    """The OpenCV board of ``cfg`` (object points in the board frame [m])."""
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, cfg.dictionary))
    return cv2.aruco.CharucoBoard(
        (cfg.squares_x, cfg.squares_y), cfg.square_m, cfg.marker_m, dictionary
    )


def board_texture(cfg: CharucoBoardConfig, px_per_m: float = 4000.0) -> np.ndarray:
    """The printed face, white margin included: grey uint8 (H, W), row 0 = the board's y = 0
    side, column 0 = its x = 0 side; ``px_per_m`` [px/m] sets the resolution."""
    if not px_per_m > 0.0:
        raise ValueError(f"px_per_m: must be > 0 (got {px_per_m!r})")
    w_px = round(cfg.squares_x * cfg.square_m * px_per_m)
    h_px = round(cfg.squares_y * cfg.square_m * px_per_m)
    margin_px = round(cfg.margin_m * px_per_m)
    inner = make_board(cfg).generateImage((w_px, h_px), marginSize=0)
    return cv2.copyMakeBorder(
        inner, margin_px, margin_px, margin_px, margin_px, cv2.BORDER_CONSTANT, value=255
    )


@dataclass(frozen=True)
class BoardView:
    """The board found in one image.

    ``T_camera_board`` (4×4) from ``cv2.solvePnP`` on the ChArUco corners; ``corner_ids``
    (n,) and ``corners_px`` (n, 2) the interpolated corners [px]; ``rms_px`` the
    reprojection error of the pose over them [px]; ``markers`` ArUco markers decoded.
    """

    T_camera_board: np.ndarray
    corner_ids: np.ndarray
    corners_px: np.ndarray
    rms_px: float
    markers: int

    @property
    def n_corners(self) -> int:
        return int(self.corner_ids.shape[0])


def _camera_matrix(intrinsics: tuple[float, float, float, float]) -> np.ndarray:
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _to_T(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = np.ravel(tvec)
    return T


def detect_board(
    board: cv2.aruco.CharucoBoard,
    rgb: np.ndarray,
    intrinsics: tuple[float, float, float, float],
    *,
    min_corners: int = 4,
    detector: cv2.aruco.CharucoDetector | None = None,
) -> tuple[BoardView | None, str]:
    """Find ``board`` in ``rgb`` (H, W, 3) uint8 and its pose, with (fx, fy, cx, cy) [px] and
    no lens distortion (the frames rtdom publishes are rectified).

    Returns ``(view, "")``, or ``(None, reason)`` when fewer than ``min_corners`` ChArUco
    corners were found (the reason says how many markers and corners were) or the PnP solve
    failed. Corners are refined to sub-pixel by the detector; the pose is ``SOLVEPNP_IPPE``
    (planar) refined by Levenberg–Marquardt.
    """
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb: expected uint8 (H, W, 3), got {rgb.dtype} {rgb.shape}")
    det = detector if detector is not None else cv2.aruco.CharucoDetector(board)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    corners, ids, _marker_corners, marker_ids = det.detectBoard(gray)
    markers = 0 if marker_ids is None else len(marker_ids)
    n = 0 if ids is None else len(ids)
    if n < max(4, min_corners):
        return None, f"{n} ChArUco corners found ({markers} markers), {max(4, min_corners)} needed"
    obj = np.asarray(board.getChessboardCorners(), dtype=np.float64)[ids.ravel().astype(np.intp)]
    img = corners.reshape(-1, 2).astype(np.float64)
    K = _camera_matrix(intrinsics)
    dist = np.zeros(5)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None, f"solvePnP failed on {n} corners"
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    view = BoardView(_to_T(rvec, tvec), ids.ravel().astype(np.int64), img, rms, markers)
    return view, ""


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _angle_rad(R: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def _mean_rotation(Rs: np.ndarray) -> np.ndarray:
    """Chordal L2 mean of rotations (n, 3, 3): the rotation nearest their arithmetic mean."""
    U, _, Vt = np.linalg.svd(Rs.mean(axis=0))
    R = U @ Vt
    if np.linalg.det(R) < 0.0:
        U[:, -1] *= -1.0
        R = U @ Vt
    return np.asarray(R)


@dataclass(frozen=True)
class EyeToHandSolution:
    """The result of :func:`solve_eye_to_hand`.

    ``T_base_camera`` and ``T_tcp_board`` (4×4); per view i the residuals of
    ``T_base_camera · T_camera_board_i`` against ``T_base_tcp_i · T_tcp_board``: position
    ``position_residuals_m`` (n,) [m] (the board origin) and angle ``angle_residuals_rad``
    (n,) [rad]; ``reprojection_rms_px`` the rms distance [px] between the detected corners
    and the corners projected through the solved chain (FK · T_tcp_board into the camera),
    when the views' corners were given (else NaN).
    """

    T_base_camera: np.ndarray
    T_tcp_board: np.ndarray
    position_residuals_m: np.ndarray
    angle_residuals_rad: np.ndarray
    reprojection_rms_px: float


def solve_eye_to_hand(
    T_base_tcp: list[np.ndarray],
    T_camera_board: list[np.ndarray],
    *,
    method: str = "park",
    board: cv2.aruco.CharucoBoard | None = None,
    views: list[BoardView] | None = None,
    intrinsics: tuple[float, float, float, float] | None = None,
) -> EyeToHandSolution:
    """``T_base_camera`` of a fixed camera from gripper poses (FK, base frame) and board poses
    (camera frame) of the same n ≥ 3 instants, the board fixed in the gripper.

    ``cv2.calibrateHandEye`` in its eye-to-hand form (module docstring). ``board``, ``views``
    and ``intrinsics`` (all or none) add the reprojection residual. Raises ValueError for
    mismatched lengths, fewer than 3 pairs or an unknown ``method``.
    """
    n = len(T_base_tcp)
    if n != len(T_camera_board):
        raise ValueError(f"T_camera_board: {len(T_camera_board)} board poses for {n} gripper poses")
    if n < 3:
        raise ValueError(f"T_base_tcp: hand-eye calibration needs at least 3 poses, got {n}")
    if method not in HAND_EYE_METHODS:
        raise ValueError(f"method: unknown {method!r}; valid: {', '.join(HAND_EYE_METHODS)}")
    T_tcp_base = [_inv(np.asarray(T, dtype=np.float64)) for T in T_base_tcp]
    R_cam2base, t_cam2base = cv2.calibrateHandEye(
        [T[:3, :3] for T in T_tcp_base],
        [T[:3, 3].reshape(3, 1) for T in T_tcp_base],
        [np.asarray(T, dtype=np.float64)[:3, :3] for T in T_camera_board],
        [np.asarray(T, dtype=np.float64)[:3, 3].reshape(3, 1) for T in T_camera_board],
        method=HAND_EYE_METHODS[method],
    )
    T_base_camera = np.eye(4)
    T_base_camera[:3, :3] = R_cam2base
    T_base_camera[:3, 3] = np.ravel(t_cam2base)
    # Each view's board-in-gripper pose implied by the solved camera; their mean is T_tcp_board.
    implied = np.array(
        [Tt @ T_base_camera @ Tc for Tt, Tc in zip(T_tcp_base, T_camera_board, strict=True)]
    )
    T_tcp_board = np.eye(4)
    T_tcp_board[:3, :3] = _mean_rotation(implied[:, :3, :3])
    T_tcp_board[:3, 3] = implied[:, :3, 3].mean(axis=0)
    rms = float("nan")
    if board is not None and views is not None and intrinsics is not None:
        T_base_camera, T_tcp_board, rms = _refine(
            T_base_camera, T_tcp_board, T_base_tcp, board, views, intrinsics
        )
    pos_res = np.empty(n)
    ang_res = np.empty(n)
    for i, (Tb, Tc) in enumerate(zip(T_base_tcp, T_camera_board, strict=True)):
        lhs = T_base_camera @ Tc
        rhs = np.asarray(Tb) @ T_tcp_board
        pos_res[i] = float(np.linalg.norm(lhs[:3, 3] - rhs[:3, 3]))
        ang_res[i] = _angle_rad(lhs[:3, :3].T @ rhs[:3, :3])
    return EyeToHandSolution(T_base_camera, T_tcp_board, pos_res, ang_res, rms)


def _from_params(x: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(x[:3])[0]
    T[:3, 3] = x[3:6]
    return T


def _refine(
    T_base_camera: np.ndarray,
    T_tcp_board: np.ndarray,
    T_base_tcp: list[np.ndarray],
    board: cv2.aruco.CharucoBoard,
    views: list[BoardView],
    intrinsics: tuple[float, float, float, float],
) -> tuple[np.ndarray, np.ndarray, float]:
    """Both transforms refined on the corners' reprojection; returns them and the rms [px]."""
    if len(views) != len(T_base_tcp):
        raise ValueError(f"views: {len(views)} views for {len(T_base_tcp)} gripper poses")
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    all_obj = np.asarray(board.getChessboardCorners(), dtype=np.float64)
    # Board corners of every view moved into the base frame by FK (fixed), homogeneous.
    obj = [np.c_[all_obj[v.corner_ids], np.ones(v.n_corners)] for v in views]
    Tb = [np.asarray(T, dtype=np.float64) for T in T_base_tcp]
    measured = np.concatenate([v.corners_px for v in views]).ravel()

    def residuals(x: np.ndarray) -> np.ndarray:
        T_camera_base = _inv(_from_params(x[:6]))
        T_tb = _from_params(x[6:])
        pts = np.concatenate(
            [(T_camera_base @ T @ T_tb @ o.T).T[:, :3] for T, o in zip(Tb, obj, strict=True)]
        )
        uv = np.c_[fx * pts[:, 0] / pts[:, 2] + cx, fy * pts[:, 1] / pts[:, 2] + cy]
        return uv.ravel() - measured

    x0 = np.concatenate(
        [
            cv2.Rodrigues(T_base_camera[:3, :3])[0].ravel(),
            T_base_camera[:3, 3],
            cv2.Rodrigues(T_tcp_board[:3, :3])[0].ravel(),
            T_tcp_board[:3, 3],
        ]
    )
    fit = least_squares(residuals, x0, method="lm", x_scale="jac")
    rms = float(np.sqrt(np.mean(fit.fun.reshape(-1, 2) ** 2) * 2.0))
    return _from_params(fit.x[:6]), _from_params(fit.x[6:]), rms
