"""Marker tracking on synthetic RGB-D frames: exact 3-D points in the base frame, and
occluded, ambiguous and depth-less markers reported invalid (never a wrong number)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rtdom.perception.config import PerceptionConfig
from rtdom.perception.markers import CameraIntrinsics, MarkerStatus, MarkerTracker
from rtdom.perception.spec import build_feature_set
from rtdom.perception.synthetic import Marker, draw_marker

K = CameraIntrinsics(fx=610.0, fy=605.0, cx=321.5, cy=238.0)
COLOURS = ((255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 0))
POINT_ATOL_M = 1e-9  # integer disc centres and a constant depth per disc: exact


def _T_base_camera() -> np.ndarray:
    """Camera 1 m in front of and 0.8 m above the base, looking back and down 30°."""
    a = math.radians(30.0)
    # Columns: camera x, y, z axes in the base frame (x right = −base y, z forward).
    z = np.array([-math.cos(a), 0.0, -math.sin(a)])
    x = np.array([0.0, -1.0, 0.0])
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = [1.0, 0.0, 0.8]
    return T


def _scene(spots: list[tuple[int, int, float]]) -> tuple[np.ndarray, np.ndarray]:
    rgb = np.full((480, 640, 3), (90, 90, 100), dtype=np.uint8)
    depth = np.full((480, 640), 1.6, dtype=np.float32)
    for (u, v, z), c in zip(spots, COLOURS, strict=False):
        draw_marker(rgb, depth, Marker(u, v, 9, c), z)
    return rgb, depth


def _expected(u: float, v: float, z: float) -> np.ndarray:
    z = float(np.float32(z))  # the depth image is float32
    p = np.array([(u - K.cx) * z / K.fx, (v - K.cy) * z / K.fy, z, 1.0])
    return (_T_base_camera() @ p)[:3]


SPOTS = [(200, 150, 0.9), (430, 140, 1.05), (450, 350, 1.2), (180, 330, 0.95)]


def _tracker() -> MarkerTracker:
    return MarkerTracker(COLOURS, K, _T_base_camera(), min_pixels=20, search_scale=4)


def test_markers_map_to_exact_base_frame_points() -> None:
    rgb, depth = _scene(SPOTS)
    obs = _tracker().track(rgb, depth)
    assert obs.all_valid and obs.status == (MarkerStatus.OK,) * 4
    for m, (u, v, z) in enumerate(SPOTS):
        np.testing.assert_allclose(obs.pixels_uv[m], [u, v], atol=1e-9)
        np.testing.assert_allclose(obs.points_base_m[m], _expected(u, v, z), atol=POINT_ATOL_M)


def test_occluded_marker_is_invalid_and_others_unaffected() -> None:
    rgb, depth = _scene(SPOTS)
    rgb[130:170, 180:220] = (90, 90, 100)  # a hand over marker 0
    obs = _tracker().track(rgb, depth)
    assert obs.status[0] == MarkerStatus.OCCLUDED and not obs.valid[0]
    assert np.all(np.isnan(obs.points_base_m[0]))
    assert "occluded" in obs.reasons[0]
    assert obs.valid[1:].all()
    np.testing.assert_allclose(obs.points_base_m[2], _expected(*SPOTS[2]), atol=POINT_ATOL_M)


def test_mostly_occluded_marker_with_few_pixels_is_occluded() -> None:
    rgb, depth = _scene(SPOTS)
    rgb[140:170, 180:220] = (90, 90, 100)  # leaves a thin sliver of marker 0
    obs = _tracker().track(rgb, depth)
    assert obs.status[0] == MarkerStatus.OCCLUDED, obs.reasons[0]


def test_two_blobs_of_one_colour_are_ambiguous() -> None:
    rgb, depth = _scene(SPOTS)
    draw_marker(rgb, depth, Marker(560, 60, 9, COLOURS[2]), 1.0)  # a second blue patch
    obs = _tracker().track(rgb, depth)
    assert obs.status[2] == MarkerStatus.AMBIGUOUS and not obs.valid[2]
    assert "2 separate blobs" in obs.reasons[2]
    assert np.all(np.isnan(obs.points_base_m[2]))
    assert obs.valid[[0, 1, 3]].all()


def test_marker_without_valid_depth_is_invalid() -> None:
    rgb, depth = _scene(SPOTS)
    depth[320:341, 170:191] = 0.0  # the depth camera sees nothing under marker 3
    depth[130:140, 420:441] = np.nan  # and part of marker 1 is NaN: the median copes
    obs = _tracker().track(rgb, depth)
    assert obs.status[3] == MarkerStatus.NO_DEPTH and "valid depth" in obs.reasons[3]
    assert obs.valid[1]
    np.testing.assert_allclose(obs.points_base_m[1], _expected(*SPOTS[1]), atol=POINT_ATOL_M)


def test_median_depth_ignores_mixed_edge_pixels() -> None:
    rgb, depth = _scene(SPOTS)
    u, v, z = SPOTS[0]
    ys, xs = np.nonzero(np.all(rgb == COLOURS[0], axis=2))
    edge = np.hypot(xs - u, ys - v) > 7.5  # the outer ring of the disc sees the background
    depth[ys[edge], xs[edge]] = 1.6
    assert edge.mean() < 0.4
    obs = _tracker().track(rgb, depth)
    np.testing.assert_allclose(obs.points_base_m[0], _expected(u, v, z), atol=POINT_ATOL_M)


def test_bad_frames_mark_every_marker_invalid() -> None:
    rgb, depth = _scene(SPOTS)
    t = _tracker()
    for frame, d in (
        (rgb[:100], depth),
        (rgb.astype(np.float32), depth),
        (rgb, depth.astype(np.uint16)),
    ):
        obs = t.track(frame, d)
        assert not obs.valid.any() and set(obs.status) == {MarkerStatus.BAD_FRAME}
        assert np.all(np.isnan(obs.points_base_m))


def test_tracker_rejects_bad_configuration() -> None:
    with pytest.raises(ValueError, match="T_base_camera"):
        MarkerTracker(COLOURS, K, np.eye(4) * 2.0)
    with pytest.raises(ValueError, match="colours_rgb"):
        MarkerTracker([(300, 0, 0)], K, np.eye(4))
    with pytest.raises(ValueError, match="fx"):
        CameraIntrinsics(fx=0.0, fy=1.0, cx=0.0, cy=0.0)


def test_marker_points_feed_the_rolled_towel_feature() -> None:
    # [centroid, distance(0,1)]: the paper's 4-D rolled-towel feature from tracked markers.
    cfg = PerceptionConfig(features=("centroid", "distance(0,1)"))
    fs = build_feature_set(cfg)
    assert fs.dim == 4
    rgb, depth = _scene(SPOTS)
    obs = _tracker().track(rgb, depth)
    r = fs.extract(points=obs.points_base_m, valid=obs.valid)
    pts = np.array([_expected(*s) for s in SPOTS])
    np.testing.assert_allclose(r.values[:3], pts.mean(axis=0), atol=1e-9)
    assert r.values[3] == pytest.approx(float(np.sum((pts[0] - pts[1]) ** 2)), abs=1e-9)
    # Marker 0 occluded: the centroid alone would still be defined, the distance is not,
    # so the composed feature is invalid with the reason (never NaN).
    rgb[130:170, 180:220] = (90, 90, 100)
    obs = _tracker().track(rgb, depth)
    r = fs.extract(points=obs.points_base_m, valid=obs.valid)
    assert (
        not r.valid and r.values is None and "distance(0,1)" in r.reason and "point 0" in r.reason
    )
