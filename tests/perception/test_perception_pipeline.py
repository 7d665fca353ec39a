"""The frame → markers → features pipeline (rtdom.perception.pipeline), without a process:
point and image features from one world frame, the reasons of frames it cannot use, points
given instead of located, the marker radius it fits and the colour thresholds it shares
with the tracker."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rtdom.benchmarks.features import world_frames
from rtdom.perception.config import MarkerConfig, PerceptionConfig
from rtdom.perception.markers import CameraIntrinsics, colour_bounds
from rtdom.perception.pipeline import (
    Frame,
    FramePipeline,
    MarkerLocator,
    resolve_marker_radius_m,
)
from rtdom.perception.spec import build_feature_set


def test_pipeline_mixes_point_and_image_features_and_reports_missing_camera_model() -> None:
    frames = world_frames(1)
    cfg = PerceptionConfig(features=("centroid", "distance(0,1)", "hog"))
    pipeline = FramePipeline(cfg, np.eye(4), marker_radius_m=0.008)  # the cloth's spheres
    frame = Frame(frames.rgb[0], frames.depth_m[0], frames.intrinsics, frames.T_world_camera, 7, 1)
    r = pipeline.process(frame)
    assert r.valid and r.values is not None and r.values.shape == (3 + 1 + 1260,)
    np.testing.assert_allclose(r.values[:3], frames.markers_base_m[0].mean(axis=0), atol=0.003)
    # No camera model (an RGB-D driver that does not send one): invalid, with the reason.
    r = pipeline.process(dataclasses.replace(frame, intrinsics=None))
    assert not r.valid and "camera model" in r.reason
    with pytest.raises(ValueError, match="marker_radius_m"):
        FramePipeline(cfg, np.eye(4))  # radius 'auto' needs the world: resolve_marker_radius_m
    # Image features alone need neither depth nor a camera model (nor a marker radius).
    hog = FramePipeline(PerceptionConfig(features=("hog",)), np.eye(4))
    r = hog.process(Frame(frames.rgb[0], None, None, None, 7, 1))
    assert r.valid and r.values is not None and r.values.shape == (1260,)
    # A garbage array where the image should be: invalid, never an exception.
    bad = Frame(np.zeros((3, 3), dtype=np.float64), None, None, None, 7, 1)
    r = hog.process(bad)
    assert not r.valid and r.reason


def test_a_marker_that_is_not_seen_is_named_in_the_reason() -> None:
    frames = world_frames(1)
    colours = ((255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 0, 255))  # no magenta marker
    cfg = PerceptionConfig(features=("positions",), markers=MarkerConfig(colours_rgb=colours))
    pipeline = FramePipeline(cfg, np.eye(4), marker_radius_m=0.008)
    frame = Frame(frames.rgb[0], frames.depth_m[0], frames.intrinsics, frames.T_world_camera, 7, 1)
    r = pipeline.process(frame)
    assert not r.valid and "positions" in r.reason and "marker 3: not visible" in r.reason
    obs = pipeline.last_observation
    assert obs is not None and obs.valid.tolist() == [True, True, True, False]


def test_given_points_are_used_instead_of_the_markers() -> None:
    """Lockstep's ground truth: points known without a camera, no frame needed."""
    cfg = PerceptionConfig(features=("centroid", "distance(0,1)"))
    pipeline = FramePipeline(cfg, np.eye(4), marker_radius_m=0.008)
    p = np.array([[0.4, 0.1, 0.2], [0.4, -0.1, 0.2], [0.5, 0.1, 0.2], [0.5, -0.1, 0.2]])
    r = pipeline.process(None, points_base_m=p)
    assert r.valid and r.values is not None
    np.testing.assert_allclose(r.values, [0.45, 0.0, 0.2, 0.04], atol=1e-12)
    assert pipeline.last_observation is None  # nothing was located
    r = pipeline.process(None)
    assert not r.valid and "no camera frame" in r.reason
    # Image features with points but no frame: invalid, with the reason.
    mixed = FramePipeline(
        PerceptionConfig(features=("centroid", "hog")), np.eye(4), marker_radius_m=0.0
    )
    r = mixed.process(None, points_base_m=p)
    assert not r.valid and "no camera frame" in r.reason


def test_a_feature_set_built_by_the_caller_is_the_one_used() -> None:
    cfg = PerceptionConfig(features=("positions",))
    fs = build_feature_set(cfg, specs=["centroid"], n_points=None)
    pipeline = FramePipeline(cfg, np.eye(4), features=fs, marker_radius_m=0.0)
    assert pipeline.features is fs and pipeline.dim == 3
    r = pipeline.process(None, points_base_m=np.array([[1.0, 2.0, 3.0], [3.0, 2.0, 1.0]]))
    assert r.valid and r.values is not None
    np.testing.assert_allclose(r.values, [2.0, 2.0, 2.0])


def test_pipeline_refuses_a_bad_transform_naming_it() -> None:
    with pytest.raises(ValueError, match="T_world_base"):
        FramePipeline(PerceptionConfig(features=("hog",)), np.full((4, 4), np.nan))


def test_resolve_marker_radius_takes_the_configured_number_or_the_worlds() -> None:
    assert resolve_marker_radius_m("auto", 0.023) == 0.023
    assert resolve_marker_radius_m(0.0, 0.023) == 0.0  # flat markers on a real object
    assert resolve_marker_radius_m(0.012, 0.008) == 0.012
    with pytest.raises(ValueError, match="world_radius_m"):
        resolve_marker_radius_m("auto", -0.001)
    with pytest.raises(ValueError, match="markers.radius_m"):
        resolve_marker_radius_m(0.5, 0.008)
    with pytest.raises(ValueError, match="markers.radius_m"):
        resolve_marker_radius_m("big", 0.008)


def test_colour_bounds_are_the_colour_within_the_tolerance_clipped_to_a_byte() -> None:
    lo, hi = colour_bounds(((250, 10, 128), (0, 255, 40)), 40)
    assert lo.dtype == hi.dtype == np.uint8
    assert lo.tolist() == [[210, 0, 88], [0, 215, 0]]
    assert hi.tolist() == [[255, 50, 168], [40, 255, 80]]


def test_the_sphere_fit_thresholds_colours_as_the_tracker_does() -> None:
    """One threshold: a pixel at the tolerance's edge is a marker pixel for both stages,
    one step beyond it for neither."""
    K = CameraIntrinsics(600.0, 600.0, 31.5, 23.5, 64, 48)
    markers = MarkerConfig(colours_rgb=((200, 30, 30),), tolerance=20)
    loc = MarkerLocator(markers, K, np.eye(4), radius_m=0.0)
    patch = np.array([[[220, 10, 50], [221, 10, 50], [180, 50, 10], [179, 50, 10]]], np.uint8)
    assert (loc.tracker.colour_mask(0, patch) > 0).tolist() == [[True, False, True, False]]
    z = np.array([0.04, 0.05, 5.0, 5.1, np.nan])
    assert loc.tracker.depth_ok(z).tolist() == [False, True, True, False, False]
