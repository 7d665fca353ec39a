"""ChArUco board and eye-to-hand solve: pure OpenCV/numpy, no MuJoCo.

The board is drawn into a synthetic camera image by a homography of its own texture (real
OpenCV detection on it); the hand-eye solve is checked on exact synthetic pose pairs, where
it must recover both unknown transforms to rounding.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rtdom.perception.charuco import (
    board_texture,
    detect_board,
    make_board,
    solve_eye_to_hand,
)
from rtdom.perception.config import CharucoBoardConfig

INTRINSICS = (580.0, 580.0, 319.5, 239.5)
POSE_TOL_M = 0.002  # a board 0.6 m away, 22 px squares, from one synthetic image
ANGLE_TOL_RAD = np.radians(1.0)
EXACT_TOL = 1e-6


def _rot(rvec: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(rvec, dtype=float))[0]


def _T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _render_board(cfg: CharucoBoardConfig, T_camera_board: np.ndarray) -> np.ndarray:
    """The board's texture seen by the INTRINSICS camera at T_camera_board (RGB uint8)."""
    px_per_m = 4000.0
    tex = board_texture(cfg, px_per_m)
    # Texture pixel (u, v) centre → board point (x, y) = ((u + 0.5)/ppm - margin, ...).
    m = cfg.margin_m
    A = np.array(
        [[1 / px_per_m, 0, 0.5 / px_per_m - m], [0, 1 / px_per_m, 0.5 / px_per_m - m], [0, 0, 1]]
    )
    fx, fy, cx, cy = INTRINSICS
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    H = (
        K
        @ np.column_stack([T_camera_board[:3, 0], T_camera_board[:3, 1], T_camera_board[:3, 3]])
        @ A
    )
    img = cv2.warpPerspective(tex, H, (640, 480), flags=cv2.INTER_AREA, borderValue=90)
    return np.repeat(img[:, :, None], 3, axis=2)


def test_texture_has_the_board_size_and_a_white_margin() -> None:
    cfg = CharucoBoardConfig()
    tex = board_texture(cfg, 4000.0)
    w_m, h_m = cfg.size_m
    assert tex.shape == (round(h_m * 4000), round(w_m * 4000))
    margin = round(cfg.margin_m * 4000)
    assert tex[:margin].min() == 255 and tex[:, :margin].min() == 255
    # The first square (inside the margin, top-left) is black in OpenCV's layout.
    assert tex[margin + 10, margin + 10] == 0


def test_detects_the_board_and_its_pose_in_a_synthetic_view() -> None:
    cfg = CharucoBoardConfig()
    T_true = _T(_rot([0.3, -0.4, 0.1]), np.array([-0.08, -0.05, 0.6]))
    rgb = _render_board(cfg, T_true)
    view, why = detect_board(make_board(cfg), rgb, INTRINSICS, min_corners=20)
    assert view is not None, why
    assert 20 <= view.n_corners <= (cfg.squares_x - 1) * (cfg.squares_y - 1)
    assert np.linalg.norm(view.T_camera_board[:3, 3] - T_true[:3, 3]) < POSE_TOL_M
    R = view.T_camera_board[:3, :3].T @ T_true[:3, :3]
    assert np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)) < ANGLE_TOL_RAD
    assert view.rms_px < 0.5


def test_a_blank_image_gives_a_reason_not_a_pose() -> None:
    view, why = detect_board(
        make_board(CharucoBoardConfig()), np.full((480, 640, 3), 90, np.uint8), INTRINSICS
    )
    assert view is None
    assert "0 ChArUco corners found" in why


def _pairs(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, list[np.ndarray], list[np.ndarray]]:
    rng = np.random.default_rng(seed)
    T_base_camera = _T(_rot([2.0, -0.3, 0.4]), np.array([0.98, 0.02, 0.8]))
    T_tcp_board = _T(_rot([1.5, 0.0, 0.0]), np.array([-0.105, 0.0, 0.025]))
    T_base_tcp, T_camera_board = [], []
    for _ in range(n):
        Tb = _T(_rot(rng.normal(scale=0.5, size=3)), rng.uniform([0.3, 0.0, 0.2], [0.5, 0.3, 0.35]))
        T_base_tcp.append(Tb)
        T_camera_board.append(np.linalg.inv(T_base_camera) @ Tb @ T_tcp_board)
    return T_base_camera, T_tcp_board, T_base_tcp, T_camera_board


@pytest.mark.parametrize("method", ["park", "tsai", "daniilidis"])
def test_eye_to_hand_recovers_both_transforms_from_exact_pairs(method: str) -> None:
    T_bc, T_tb, T_base_tcp, T_camera_board = _pairs(8, seed=1)
    sol = solve_eye_to_hand(T_base_tcp, T_camera_board, method=method)
    assert np.abs(sol.T_base_camera - T_bc).max() < EXACT_TOL
    assert np.abs(sol.T_tcp_board - T_tb).max() < EXACT_TOL
    assert sol.position_residuals_m.max() < EXACT_TOL
    assert np.isnan(sol.reprojection_rms_px)  # no corners given: no reprojection fit


def test_eye_to_hand_refuses_bad_input() -> None:
    _, _, T_base_tcp, T_camera_board = _pairs(3, seed=2)
    with pytest.raises(ValueError, match="at least 3 poses"):
        solve_eye_to_hand(T_base_tcp[:2], T_camera_board[:2])
    with pytest.raises(ValueError, match="board poses for 3 gripper poses"):
        solve_eye_to_hand(T_base_tcp, T_camera_board[:2])
    with pytest.raises(ValueError, match="unknown 'bogus'"):
        solve_eye_to_hand(T_base_tcp, T_camera_board, method="bogus")
