"""Lockstep's features are the perception pipeline's: for the same world state, the vector
(or the invalid reason) the daemon's perception process would publish."""

from __future__ import annotations

import numpy as np
import pytest

from rtdom.config import Config, loads
from rtdom.perception.pipeline import Frame, FramePipeline
from rtdom.runtime.lockstep import LockstepRun, make_lockstep
from rtdom.runtime.perception_process import T_world_base_from_config, marker_radius_m


def _config(colours: str = "[[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 0]]") -> Config:
    return loads(
        f"""
[world.human]
enabled = false
[perception]
features = ["centroid", "distance(0,1)"]
[perception.markers]
colours_rgb = {colours}
"""
    )


def _process_result(cfg: Config, run: LockstepRun) -> tuple[bool, str, np.ndarray | None]:
    """What the perception process computes from the world's current frame."""
    rgb, depth = run.world.render_rgbd()
    pipeline = FramePipeline(
        cfg.perception, T_world_base_from_config(cfg), marker_radius_m=marker_radius_m(cfg)
    )
    frame = Frame(rgb, depth, run.world.camera_intrinsics, run.world.T_world_camera, 0, 0)
    r = pipeline.process(frame)
    return r.valid, r.reason, r.values


def test_tracked_lockstep_features_are_the_perception_process_features() -> None:
    cfg = _config()
    with make_lockstep(cfg, tracked=True, seed=4) as run:
        for _ in range(3):
            run.step()
        sample = run.features.latest()
        valid, reason, values = _process_result(cfg, run)
        assert valid and sample.valid, (reason, sample.reason)
        assert values is not None
        np.testing.assert_array_equal(sample.values, values)


def test_tracked_lockstep_names_the_marker_it_cannot_see_as_the_process_does() -> None:
    """A marker colour the world does not have: invalid, and the reason says which marker
    and why (not only 'point 0'), word for word what the process publishes."""
    cfg = _config("[[255, 0, 255], [0, 255, 0], [0, 0, 255], [255, 255, 0]]")
    with make_lockstep(cfg, tracked=True, seed=4) as run:
        run.step()
        sample = run.features.latest()
        valid, reason, _ = _process_result(cfg, run)
        assert not valid and not sample.valid
        assert "distance(0,1)" in sample.reason and "marker 0: not visible" in sample.reason
        assert sample.reason == reason


def test_ground_truth_points_are_the_worlds_markers_in_the_base_frame() -> None:
    cfg = _config()
    with make_lockstep(cfg, seed=4) as run:
        run.step()
        sample = run.features.latest()
        truth = run.world.to_base(run.world.marker_positions())
        assert sample.valid
        d = truth[0] - truth[1]
        np.testing.assert_allclose(sample.values[:3], truth.mean(axis=0), atol=1e-12)
        assert sample.values[3] == pytest.approx(float(d @ d), abs=1e-12)


def test_lockstep_refuses_a_perception_size_other_than_the_worlds_camera() -> None:
    cfg = loads(
        """
[world.camera]
width_px = 320
height_px = 240
[perception]
features = ["centroid"]
"""
    )
    with pytest.raises(ValueError, match="perception.width_px"):
        make_lockstep(cfg, tracked=True)
