"""The peg-in-hole tasks (d, e, and (d)'s draping fabric): their success test, goals, and the fabrics they use.

The criterion runs on constructed feature vectors (no simulation); the fabrics run a few
simulated seconds of the real MuJoCo world at home.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from rtdom.hal.world import World
from rtdom.tasks import peg_in_hole
from rtdom.tasks.catalogue import TASKS, PegInHoleTask
from rtdom.tasks.eval_control import episode_specs, resolve_controllers
from rtdom.tasks.study import EpisodeResult
from rtdom.world.objects import grid_index, peg_positions_world

#: Hole centres' sag below the grippers at home, bounds per task [m]: (d, e) carried out level
#: (measured 23 mm unstretchable, 27 mm stretchable), the drape hanging between the level
#: fabric and the limp one (measured 70 mm; the limp fabric's is 105 mm).
SAG_BOUNDS_M = {
    "peg_in_hole": (0.010, 0.045),
    "peg_in_hole_stretch": (0.010, 0.045),
    "peg_in_hole_drape": (0.050, 0.090),
}
#: Hole centres' distance at rest [m] (0.125 m flat) and how far it may drift at home.
HOLE_DISTANCE_M, HOLE_DISTANCE_ATOL_M = 0.125, 0.002
#: Seed of these tests (neither a tuning seed nor a held-out one).
SEED = 500


def _result(task: PegInHoleTask, s: np.ndarray, ticks: int = 100) -> EpisodeResult:
    return EpisodeResult(
        obj=task.obj,
        variant=f"{task.name}/fogpr",
        seed=SEED,
        reached=False,
        ticks=ticks,
        time_s=None,
        start_error=0.1,
        final_error=0.01,
        min_error=0.01,
        max_error=0.1,
        ik_failures=0,
        envelope_clamps=0,
        step_clamps=0,
        learned=0,
        offsets_m=[[0.0] * 3] * 2,
        final_features=[float(v) for v in s],
    )


@pytest.mark.parametrize("name", list(SAG_BOUNDS_M))
def test_success_is_both_holes_on_their_pegs(name: str) -> None:
    task = TASKS[name]
    assert isinstance(task, PegInHoleTask)
    cfg = task.config(SEED)
    _, tops = peg_in_hole.pegs_base(cfg)
    on = tops - np.array([0.0, 0.0, 0.01])  # 1 cm down each peg
    assert task.succeeded(_result(task, on.reshape(-1)))
    assert not task.succeeded(_result(task, on.reshape(-1), ticks=task.max_ticks() + 1))
    off = on.copy()
    off[1, 1] += peg_in_hole.CLEARANCE_M + 0.001  # the right hole misses its peg sideways
    assert not task.succeeded(_result(task, off.reshape(-1)))
    above = on + np.array([0.0, 0.0, 0.012])  # over the pegs, not lowered (2 mm above tops)
    assert not task.succeeded(_result(task, above.reshape(-1)))
    pressed = on.copy()
    pressed[:, 2] = 0.01  # pushed down to 1 cm above the table
    assert not task.succeeded(_result(task, pressed.reshape(-1)))
    assert not task.succeeded(_result(task, np.full(6, math.nan)))
    assert not task.succeeded(_result(task, on.reshape(-1)[:3]))


def test_each_seed_places_the_pegs_and_the_goal_goes_over_then_down() -> None:
    task = TASKS["peg_in_hole"]
    offsets = {peg_in_hole.peg_offset(s) for s in range(1000, 1020)}
    assert len(offsets) == 20
    for off in offsets:
        for v, (lo, hi) in zip(off, peg_in_hole.PEG_OFFSET_RANGE, strict=True):
            assert lo <= v <= hi
    (spec,) = episode_specs([task], resolve_controllers("fogpr"), [SEED])
    assert spec.overrides["world"]["peg_offset"] == list(peg_in_hole.peg_offset(SEED))
    assert spec.overrides["controller"]["name"] == "fogpr"
    over, down = (np.array(t).reshape(2, 3) for t in spec.goal_targets)
    _, tops = peg_in_hole.pegs_base(task.config(SEED))
    np.testing.assert_allclose(over[:, :2], tops[:, :2])
    np.testing.assert_allclose(down[:, :2], tops[:, :2])
    np.testing.assert_allclose(over[:, 2], tops[:, 2] + peg_in_hole.APPROACH_HEIGHT_M)
    np.testing.assert_allclose(down[:, 2], tops[:, 2] - peg_in_hole.INSERTION_DEPTH_M)
    assert task.succeeded(_result(task, down.reshape(-1)))  # the goal itself is a success
    # The pegs stay 0.125 m apart (the holes' spacing) whatever the placement.
    assert np.linalg.norm(tops[0, :2] - tops[1, :2]) == pytest.approx(HOLE_DISTANCE_M)


@pytest.mark.parametrize("name", list(SAG_BOUNDS_M))
def test_the_fabric_builds_and_holds_its_sag_finite_at_home(name: str) -> None:
    """3 s at home: no NaN, grasps held, the holes the task's sag below the grippers."""
    task = TASKS[name]
    cfg = task.config(SEED)
    with World(cfg.world) as world:
        obj = world.layout.object
        model = world.model
        xy = peg_positions_world(obj, world.layout.T_world_object, cfg.world.peg_offset)
        for peg, p in zip(obj.pegs, xy, strict=True):
            g = model.geom(peg.name)
            assert g.type == mujoco.mjtGeom.mjGEOM_CYLINDER
            np.testing.assert_allclose(model.geom_pos[g.id][:2], p, atol=1e-6)  # MJCF: 6 digits
        z_grip = world.tcp_pose("left")[2, 3]
        for _ in range(90):
            world.step()
        assert world.is_finite()
        assert world.max_grasp_error_m() < 0.003
        v = world.vertex_positions()
        nx = obj.grid[0]
        centres = np.array(
            [
                v[[grid_index(hx + i, hy + j, nx) for i in (0, 1) for j in (0, 1)]].mean(axis=0)
                for hx, hy in obj.holes
            ]
        )
        sag = z_grip - centres[:, 2]
        low, high = SAG_BOUNDS_M[name]
        assert np.all((sag > low) & (sag < high)), sag
        assert np.linalg.norm(centres[0] - centres[1]) == pytest.approx(
            HOLE_DISTANCE_M, abs=HOLE_DISTANCE_ATOL_M
        )
        # The feature (markers' midpoints) is the hole centres.
        markers = world.marker_positions()
        np.testing.assert_allclose(0.5 * (markers[0::2] + markers[1::2]), centres, atol=0.002)
