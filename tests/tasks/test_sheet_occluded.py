"""Task (c), the sheet bent under occlusion: the occluder, features from the frame, success.

The occluder is a visual-only plate on a per-seed path (:mod:`rtdom.world.occluder`); the
task's features are tracked in the rendered RGB-D frame and are invalid while a marker is
hidden (``[perception.points] require_all``). Real MuJoCo worlds and renders, a few
simulated seconds each.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import pytest

from rtdom.hal.scene import OCCLUDER_BODY
from rtdom.hal.world import World
from rtdom.perception.markers import MarkerStatus
from rtdom.perception.pipeline import Frame, FramePipeline
from rtdom.runtime.lockstep import make_lockstep
from rtdom.tasks.catalogue import HELD_OUT_FIRST_SEED, TASKS
from rtdom.tasks.eval_control import CONTROLLERS, episode_specs
from rtdom.tasks.study import EpisodeResult, run_episode, study_config
from rtdom.world.config import OccluderConfig
from rtdom.world.occluder import OccluderPath

SEED = HELD_OUT_FIRST_SEED
#: The sheet's marked points by side of the sheet: world +y (the robot's left) holds
#: markers 0 and 2, world −y markers 1 and 3 (rtdom.world.objects).
MARKERS_ON_SIDE = {1.0: (0, 2), -1.0: (1, 3)}
#: Tracked features against the world's own marker positions, in full view [m].
TRACKED_ATOL_M = 0.001
#: A marker-coloured or sheet-coloured pixel changed by the plate: any channel by more.
PIXEL_CHANGE = 30


def _step_to(world: World, step: Callable[[], None], t_s: float) -> None:
    """Call ``step`` (one control period) until ``world``'s time reaches ``t_s`` [s]."""
    while world.time_s < t_s - 1e-9:
        step()


def test_the_occluder_path_is_drawn_per_seed_and_parks_over_one_side() -> None:
    cfg = OccluderConfig(enabled=True)
    a, b = OccluderPath(cfg, SEED), OccluderPath(cfg, SEED)
    assert (a.side, a.t_enter_s, a.dwell_s) == (b.side, b.t_enter_s, b.dwell_s)
    draws = {(p.side, p.t_enter_s) for p in (OccluderPath(cfg, s) for s in range(SEED, SEED + 8))}
    assert len(draws) == 8 and {s for s, _ in draws} == {1.0, -1.0}
    assert cfg.enter_s[0] <= a.t_enter_s <= cfg.enter_s[1]
    assert cfg.dwell_s[0] <= a.dwell_s <= cfg.dwell_s[1]
    away, park = a.side * cfg.away_offset_m, a.side * cfg.park_offset_m
    assert a.lateral_m(0.0) == away and a.lateral_m(a.t_gone_s + 1.0) == away
    assert a.lateral_m(0.5 * (a.t_parked_s + a.t_leave_s)) == park
    mid_in = a.lateral_m(a.t_enter_s + 0.5 * a.slide_s)
    assert math.isclose(mid_in, 0.5 * (away + park), abs_tol=1e-12)
    assert a.position_m(a.t_parked_s)[1] == pytest.approx(cfg.centre_m[1] + park)


def test_the_occluder_hides_one_side_of_the_sheet_in_the_frame_without_touching_it() -> None:
    """At the same instant, a world with the plate parked and one without it: the same physics
    to the bit (no contact), a third to two thirds of the sheet's pixels covered, and the two
    marked points of the parked side lost by the tracker while the other two are found."""
    cfg = study_config("sheet_occluded")
    with World(cfg.world) as world, World(study_config("sheet").world) as clear:
        world.reset(SEED)
        clear.reset(SEED)
        path = world.occluder
        assert path is not None and clear.occluder is None
        geom = world.model.geom(OCCLUDER_BODY)
        assert int(geom.contype[0]) == 0 and int(geom.conaffinity[0]) == 0
        t_mid = 0.5 * (path.t_parked_s + path.t_leave_s)
        _step_to(world, world.step, t_mid)
        _step_to(clear, clear.step, t_mid)
        assert world.time_s == clear.time_s
        np.testing.assert_array_equal(world.vertex_positions(), clear.vertex_positions())

        rgb, depth = world.render_rgbd()
        rgb_clear, _ = clear.render_rgbd()
        sheet_rgb = np.array([200, 210, 220])  # the sheet's light grey-blue under the lights
        sheet = np.all(np.abs(rgb_clear.astype(int) - sheet_rgb) < 40, axis=2)
        changed = np.any(np.abs(rgb.astype(int) - rgb_clear.astype(int)) > PIXEL_CHANGE, axis=2)
        hidden = float(np.count_nonzero(sheet & changed)) / float(np.count_nonzero(sheet))
        assert np.count_nonzero(sheet) > 5000
        assert 0.3 < hidden < 0.7, hidden

        pipeline = FramePipeline(
            cfg.perception, world.T_world_base, marker_radius_m=world.layout.object.marker_radius_m
        )
        frame = Frame(rgb, depth, world.camera_intrinsics, world.T_world_camera, 0, 1)
        assert not pipeline.process(frame).valid
        obs = pipeline.last_observation
        assert obs is not None
        for m in MARKERS_ON_SIDE[path.side]:
            assert obs.status[m] is MarkerStatus.OCCLUDED
        for m in MARKERS_ON_SIDE[-path.side]:
            assert obs.status[m] is MarkerStatus.OK


def test_features_come_from_the_frame_and_hold_while_a_marker_is_hidden() -> None:
    """In full view the features are tracked in the frame (close to, not equal to, the ground
    truth's); with the plate parked they are invalid with the hidden markers named; with one
    marker still hidden, the default pipeline on the same frame would give a centroid of three
    markers, centimetres off, where the task's holds."""
    cfg = study_config("sheet_occluded")
    with make_lockstep(cfg, tracked=True, seed=SEED) as run:
        world, feats = run.world, run.features
        truth = FramePipeline(
            cfg.perception,
            world.T_world_base,
            marker_radius_m=world.layout.object.marker_radius_m,
            features=feats.features,
        )
        gt = truth.process(None, points_base_m=world.to_base(world.marker_positions()))
        s = feats.latest()
        assert s.valid and gt.values is not None
        assert feats.pipeline.last_observation is not None  # tracked, not given points
        assert not np.array_equal(s.values, gt.values)
        np.testing.assert_allclose(s.values, gt.values, atol=TRACKED_ATOL_M)

        path = world.occluder
        assert path is not None
        _step_to(world, run.step, 0.5 * (path.t_parked_s + path.t_leave_s))
        s = feats.latest()
        assert not s.valid
        assert "not every marked point is visible" in s.reason and "not visible" in s.reason

        # Sliding out, the plate uncovers one marker before the other: three of four seen.
        while sum(feats.pipeline.last_observation.valid) != 3:  # type: ignore[union-attr]
            assert world.time_s < path.t_gone_s
            run.step()
        assert not feats.latest().valid
        rgb, depth = world.render_rgbd()
        frame = Frame(rgb, depth, world.camera_intrinsics, world.T_world_camera, 0, 1)
        lenient_cfg = dataclasses.replace(
            cfg.perception, points=dataclasses.replace(cfg.perception.points, require_all=False)
        )
        lenient = FramePipeline(
            lenient_cfg,
            world.T_world_base,
            marker_radius_m=world.layout.object.marker_radius_m,
            features=feats.features,
        ).process(frame)
        gt = truth.process(None, points_base_m=world.to_base(world.marker_positions()))
        assert lenient.valid and lenient.values is not None and gt.values is not None
        assert np.linalg.norm(lenient.values[:3] - gt.values[:3]) > 0.01  # a centroid of three


def test_success_criterion_on_a_constructed_success_and_failure() -> None:
    task = TASKS["sheet_occluded"]
    assert task.tracked and task.obj == "sheet_occluded"
    ok = EpisodeResult(
        obj=task.obj,
        variant="sheet_occluded/fogpr",
        seed=SEED,
        reached=True,
        ticks=120,
        time_s=4.0,
        start_error=0.05,
        final_error=0.9 * task.tolerance,
        min_error=0.9 * task.tolerance,
        max_error=0.05,
        ik_failures=0,
        envelope_clamps=0,
        step_clamps=0,
        learned=90,
        offsets_m=[[0.0] * 3] * 2,
    )
    assert task.succeeded(ok)
    assert not task.succeeded(dataclasses.replace(ok, reached=False, time_s=None))
    assert not task.succeeded(dataclasses.replace(ok, ticks=task.max_ticks() + 1))
    assert not task.succeeded(dataclasses.replace(ok, final_error=2.0 * task.tolerance))


def test_one_short_episode_is_deterministic_and_holds_while_the_plate_is_parked() -> None:
    """One second of FO-GPR with a quick plate (in at 0.2 s, parked 0.4 s): twice the same
    episode, error for error, and no learning pair while the features were invalid."""
    task = dataclasses.replace(TASKS["sheet_occluded"], time_limit_s=1.0)
    (spec,) = episode_specs([task], [CONTROLLERS["fogpr"]], [SEED])
    quick = {
        "world": {"occluder": {"speed_m_s": 2.0, "enter_s": [0.2, 0.2], "dwell_s": [0.4, 0.4]}}
    }
    spec = dataclasses.replace(spec, overrides={**spec.overrides, **quick})
    a, b = run_episode(spec), run_episode(spec)
    assert a.to_dict() == b.to_dict()
    assert a.ticks == task.max_ticks()
    held = round(0.4 * 30)
    assert a.learned <= a.ticks - held
