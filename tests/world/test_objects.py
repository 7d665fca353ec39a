"""Object facts (pure data, no MuJoCo): the paper's cloth, grids, holes and pegs, markers."""

from __future__ import annotations

import numpy as np
import pytest

from rtdom.world.config import WorldConfig
from rtdom.world.markers import (
    MARKER_COLOURS_RGB,
    MARKER_COLOURS_RGBA,
    MARKER_RADIUS_M,
    marker_radius_m,
)
from rtdom.world.objects import (
    CLOTH_CORNERS_M,
    OBJECT_NAMES,
    grid_index,
    object_spec,
    sim_marker_radius_m,
)


def test_cloth_facts_match_the_paper() -> None:
    obj = object_spec("cloth")
    assert obj.grid == (13, 15) and obj.n_vertices == 195
    holders = {g.name: (g.vertex, g.holder) for g in obj.grasps}
    assert holders == {
        "v0": (0, "left"),
        "v1": (12, "right"),
        "v2": (182, "human_v2"),
        "v3": (194, "human_v3"),
    }
    for name, (vertex, _) in holders.items():
        np.testing.assert_allclose(obj.points_m[vertex], CLOTH_CORNERS_M[name], atol=1e-12)
    assert [mk.vertex for mk in obj.markers] == [55, 61, 133, 139]
    assert len({mk.rgba for mk in obj.markers}) == len(obj.markers)
    # Every triangle is counter-clockwise seen from +z (normal up).
    p = obj.points_m[obj.elements]
    normals = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    assert np.all(normals[:, 2] > 0)


def test_cloth_grid_is_configurable() -> None:
    obj = object_spec("cloth", (7, 9))
    assert obj.n_vertices == 63
    assert obj.grasp("v3").vertex == grid_index(6, 8, 7)
    np.testing.assert_allclose(obj.points_m[obj.grasp("v3").vertex], CLOTH_CORNERS_M["v3"])


def test_fabric_has_two_holes_with_pegs_under_them() -> None:
    obj = object_spec("fabric")
    nx = obj.grid[0]
    assert len(obj.holes) == 2 and len(obj.pegs) == 2
    cells = (obj.grid[0] - 1) * (obj.grid[1] - 1)
    assert len(obj.elements) == 2 * (cells - 2)
    for (hx, hy), peg in zip(obj.holes, obj.pegs, strict=True):
        corners = {grid_index(hx + i, hy + j, nx) for i in (0, 1) for j in (0, 1)}
        # No element spans the hole cell (all three vertices among its corners).
        assert not any(set(tri.tolist()) <= corners for tri in obj.elements)
        centre = obj.points_m[sorted(corners)].mean(axis=0)
        np.testing.assert_allclose(peg.xy_m, centre[:2], atol=1e-12)


def test_unknown_object_lists_the_valid_ones() -> None:
    with pytest.raises(ValueError, match="cloth, towel, sheet, fabric"):
        object_spec("rope")


def test_marker_radius_is_at_least_8_mm_and_stands_out_of_a_thick_object() -> None:
    radii = {name: object_spec(name).marker_radius_m for name in OBJECT_NAMES}
    assert radii == pytest.approx({"cloth": 0.008, "towel": 0.023, "sheet": 0.008, "fabric": 0.008})
    assert marker_radius_m(0.0) == MARKER_RADIUS_M
    for name in OBJECT_NAMES:
        assert sim_marker_radius_m(WorldConfig(object=name)) == radii[name]  # type: ignore[arg-type]


def test_every_object_s_markers_wear_the_marker_colours_in_order() -> None:
    assert (
        tuple((r / 255, g / 255, b / 255, 1.0) for r, g, b in MARKER_COLOURS_RGB)
        == MARKER_COLOURS_RGBA
    )
    for name in OBJECT_NAMES:
        assert tuple(mk.rgba for mk in object_spec(name).markers) == MARKER_COLOURS_RGBA
