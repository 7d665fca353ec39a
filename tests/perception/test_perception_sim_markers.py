"""Marker tracking on the simulated world's RGB-D camera agrees with the ground truth.

The world's markers are emissive spheres centred on flex vertices (``marker_positions()``
is the centre); the camera sees their surface. :class:`MarkerLocator` tracks them with the
world's intrinsics and extrinsics and fits a sphere of the markers' radius to each marker's
visible surface pixels (see its docstring): without that step the points lie 0.7–0.85 r in
front of the centres (6 mm for the cloth, 19 mm for the towel), and a plain shift along the
viewing ray leaves up to 3.7 mm where the cloth hides part of a sphere.
The arms swing their first two joints and the scripted human moves the cloth's far corners
while the frames are taken, so the markers move by centimetres.
"""

from __future__ import annotations

import numpy as np
import pytest

from rtdom.hal.world import World
from rtdom.perception.config import MarkerConfig
from rtdom.perception.markers import CameraIntrinsics, MarkerStatus
from rtdom.perception.pipeline import MarkerLocator
from rtdom.world.config import WorldConfig
from rtdom.world.objects import sim_marker_radius_m

#: Agreement of a tracked marker with its ground-truth centre at 640×480 [m].
POINT_TOL_M = 0.003
#: Frames per object and control periods between frames (8 periods = 0.27 s).
N_FRAMES = 12
STEPS_PER_FRAME = 8
#: Markers must move at least this much over the run, or the test proves nothing [m].
MIN_MOTION_M = 0.01


def _marker_config(world: World) -> MarkerConfig:
    """Colours from the world's marker rgba; radius as the process resolves 'auto'."""
    colours = tuple(
        (int(round(255 * c[0])), int(round(255 * c[1])), int(round(255 * c[2])))
        for c in world.marker_rgba
    )
    return MarkerConfig(colours_rgb=colours, radius_m=sim_marker_radius_m(world.cfg))


@pytest.mark.parametrize("obj", ["cloth", "towel", "sheet", "fabric"])
def test_sim_marker_radius_matches_the_compiled_scene(obj: str) -> None:
    """The radius perception resolves for 'auto' is the compiled scene's, sphere by sphere."""
    import mujoco

    from rtdom.hal.scene import build_scene_xml

    cfg = WorldConfig(object=obj)  # type: ignore[arg-type]
    model = mujoco.MjModel.from_xml_string(build_scene_xml(cfg))
    sizes = [
        float(model.geom_size[g, 0])
        for g in range(model.ngeom)
        if (model.geom(g).name or "").startswith("marker/")
    ]
    assert sizes and all(s == pytest.approx(sim_marker_radius_m(cfg), abs=1e-12) for s in sizes)


@pytest.mark.parametrize("obj", ["cloth", "towel"])
def test_default_marker_colours_are_the_compiled_scene_s(obj: str) -> None:
    """Perception's default colours track the world's markers with no config (0..255 rgb)."""
    with World(WorldConfig(object=obj)) as world:  # type: ignore[arg-type]
        assert _marker_config(world).colours_rgb == MarkerConfig().colours_rgb


def _locator(world: World, markers: MarkerConfig) -> MarkerLocator:
    fx, fy, cx, cy = world.camera_intrinsics
    w, h = world.camera_resolution
    T_base_camera = np.linalg.inv(world.T_world_base) @ world.T_world_camera
    return MarkerLocator(markers, CameraIntrinsics(fx, fy, cx, cy, w, h), T_base_camera)


def _move_arms(world: World, home: dict[str, np.ndarray]) -> None:
    """Swing joint_1 (mirrored) and joint_2 of both arms: ±0.08 rad, ±0.06 rad."""
    t = world.time_s
    for arm, sign in (("left", 1.0), ("right", -1.0)):
        q = home[arm].copy()
        q[0] += sign * 0.08 * np.sin(2.0 * np.pi * 0.5 * t)
        q[1] += 0.06 * np.sin(2.0 * np.pi * 0.4 * t)
        world.set_joint_targets(arm, q)


def _run(obj: str, markers: MarkerConfig | None = None) -> tuple[np.ndarray, np.ndarray, list]:
    """(tracked points (F, M, 3), ground truth (F, M, 3), statuses) in the base frame [m]."""
    with World(WorldConfig(object=obj, seed=3)) as world:
        mc = markers or _marker_config(world)
        locator = _locator(world, mc)
        T_base_world = np.linalg.inv(world.T_world_base)
        home = {arm: world.home_q(arm) for arm in ("left", "right")}
        tracked, truth, status = [], [], []
        for _ in range(N_FRAMES):
            for _ in range(STEPS_PER_FRAME):
                _move_arms(world, home)
                world.step()
            rgb, depth = world.render_rgbd()
            obs = locator.locate(rgb, depth)
            gt = world.marker_positions() @ T_base_world[:3, :3].T + T_base_world[:3, 3]
            tracked.append(obs.points_base_m)
            truth.append(gt)
            status.append(obs.status)
            assert world.max_grasp_error_m() < 0.005  # the grippers still hold the object
        return np.array(tracked), np.array(truth), status


def test_cloth_markers_match_ground_truth_within_3mm_while_moving() -> None:
    tracked, truth, status = _run("cloth")
    assert all(s == (MarkerStatus.OK,) * 4 for s in status), status
    err = np.linalg.norm(tracked - truth, axis=2)
    assert err.max() < POINT_TOL_M, err.max()
    motion = np.linalg.norm(truth[-1] - truth[0], axis=1)
    assert motion.min() > MIN_MOTION_M, motion


def test_towel_markers_match_ground_truth_within_3mm_or_are_reported_invalid() -> None:
    tracked, truth, status = _run("towel")
    flat = [s for frame in status for s in frame]
    ok = np.array([[s is MarkerStatus.OK for s in frame] for frame in status])
    # The towel's 23 mm spheres on the bending rod sometimes show a thin sliver of their
    # colour beside the main disc (where rod segments meet); the tracker then reports the
    # marker ambiguous: an invalid point with a reason, never a wrong number.
    assert all(s in (MarkerStatus.OK, MarkerStatus.AMBIGUOUS) for s in flat), flat
    assert ok.mean() >= 0.9, ok.mean()
    err = np.linalg.norm(tracked - truth, axis=2)[ok]
    assert err.max() < POINT_TOL_M, err.max()
    assert np.all(np.isnan(tracked[~ok]))
    motion = np.linalg.norm(truth[-1] - truth[0], axis=1)
    assert motion.min() > MIN_MOTION_M, motion


@pytest.mark.parametrize("obj", ["cloth", "towel"])
def test_without_the_radius_step_points_lie_in_front_of_the_centres(obj: str) -> None:
    """The sphere fit is what brings the error under 3 mm (flat-marker setting: radius 0)."""
    radius = sim_marker_radius_m(WorldConfig(object=obj))  # type: ignore[arg-type]
    tracked, truth, status = _run(obj, MarkerConfig(radius_m=0.0))
    ok = np.array([[s is MarkerStatus.OK for s in frame] for frame in status])
    err = np.linalg.norm(tracked - truth, axis=2)[ok]
    assert err.min() > 0.5 * radius > POINT_TOL_M / 2.0
