"""Per-object facts of the simulated deformable objects: vertices, grasps, markers, holes, pegs.

Pure data and geometry (no MuJoCo): the scene builder (:mod:`rtdom.hal.scene`) turns an
:class:`ObjectSpec` into MJCF, and perception, tasks, goal samplers and tests read the same
facts. The markers' colours and sphere radius come from :mod:`rtdom.world.markers`.

Object frame
------------
Every object is described in its own *object frame* [m]: origin at grasp point ``v0`` (held by
the **left** gripper), x axis toward ``v1`` (held by the **right** gripper), y axis away from
the robot (toward the far edge, where the scripted human holds the cloth), z axis up (the
normal of the flat rest shape). This is the paper's cloth frame: corners v0=(0,0,0),
v1=(0.3,0,0), v2=(0,0.35,0), v3=(0.3,0.35,0). The scene places the object frame at the left
TCP's home position with x toward the right TCP (world −y) and z up, so every object rests
flat (2-D) or straight (1-D) between the grippers.

Vertex numbering
----------------
2-D objects are ``nx`` × ``ny`` grids (``nx`` along x, ``ny`` along y) and vertex
``(ix, iy)`` has index ``iy * nx + ix`` (:func:`grid_index`); the MuJoCo body holding vertex
``i`` of object ``name`` is ``{name}_{i}``. The 1-D towel's vertices are numbered from the
left end (index 0) to the right end.

Objects (defaults)
------------------
=========  ============  =====  ================================================================
object     size [m]      grid   grasps (holder)
=========  ============  =====  ================================================================
cloth      0.30 × 0.35   13×15  v0=0 (left), v1=12 (right), v2=182 (human), v3=194 (human)
towel      0.30 long     16     v0=0 + 1 (left), v1=15 + 14 (right): clamped ends
sheet      0.30 × 0.20   9×7    v0=0 + 9 (left), v1=8 + 17 (right): clamped corners
fabric     0.30 × 0.20   13×9   v0=0 + 13 (left), v1=12 + 25 (right); holes (3,5), (8,5)
=========  ============  =====  ================================================================

Marked feedback points (four per object, colours red, green, blue, yellow in that order:
:data:`~rtdom.world.markers.MARKER_COLOURS_RGB`, the default marker colours of the perception
config):

- cloth 13×15: ``near_left`` (3,4)=55, ``near_right`` (9,4)=61, ``far_left`` (3,10)=133,
  ``far_right`` (9,10)=139 ("near" = robot side, "left" = the robot's left);
- towel: vertices 3, 6, 9, 12 (``left_outer``, ``left_inner``, ``right_inner``, ``right_outer``);
- sheet 9×7: (2,2)=20, (6,2)=24, (2,5)=47, (6,5)=51;
- fabric 13×9: two diagonal corners per hole, so each hole's centre is the midpoint of its
  pair: hole ``left`` (3,5)=68 and (4,6)=82, hole ``right`` (8,5)=73 and (9,6)=87.

The fabric's pegs (0.10 m tall, 6 mm radius) stand on the table under the hole centres of the
flat rest layout, object coordinates (0.0875, 0.1375) and (0.2125, 0.1375), moved as a pair by
``WorldConfig.peg_offset`` (:func:`peg_positions_world`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from rtdom.world.config import WorldConfig
from rtdom.world.markers import MARKER_COLOURS_RGBA, marker_radius_m

__all__ = [
    "CLOTH_CORNERS_M",
    "GraspSpec",
    "HolderName",
    "MarkerSpec",
    "OBJECT_NAMES",
    "ObjectSpec",
    "PegSpec",
    "grid_index",
    "object_spec",
    "peg_positions_world",
    "sim_marker_radius_m",
]

OBJECT_NAMES: tuple[str, ...] = ("cloth", "towel", "sheet", "fabric")

#: Who holds a grasp point: a gripper (its TCP) or one of the scripted human's hands.
HolderName = Literal["left", "right", "human_v2", "human_v3"]

#: The paper's cloth corners in the object frame [m] (35 cm × 30 cm cloth).
CLOTH_CORNERS_M: dict[str, tuple[float, float, float]] = {
    "v0": (0.0, 0.0, 0.0),
    "v1": (0.3, 0.0, 0.0),
    "v2": (0.0, 0.35, 0.0),
    "v3": (0.3, 0.35, 0.0),
}


@dataclass(frozen=True)
class GraspSpec:
    """One grasped vertex.

    ``name`` is the grasp point's label (``v0`` … ``v3``; a clamped end's second vertex is
    ``v0_clamp`` / ``v1_clamp``). ``primary`` marks the vertex at the holder's point (the TCP or
    the hand); a clamp vertex sits beside it so the gripper also holds the object's
    orientation, and follows the gripper at its rest offset in the holder frame.
    """

    name: str
    vertex: int
    holder: HolderName
    primary: bool = True


@dataclass(frozen=True)
class MarkerSpec:
    """A marked feedback point: a small coloured sphere on vertex ``vertex``."""

    name: str
    vertex: int
    rgba: tuple[float, float, float, float]


@dataclass(frozen=True)
class PegSpec:
    """A vertical peg on the table under point ``xy_m`` of the object frame [m]."""

    name: str
    xy_m: tuple[float, float]
    radius_m: float
    height_m: float


@dataclass(frozen=True)
class ObjectSpec:
    """Geometry and mass of one deformable object, in the object frame (see module doc).

    ``points_m`` (N, 3) rest positions [m]; ``elements`` (E, dim+1) vertex indices (triangles
    counter-clockwise seen from +z for 2-D, segments for 1-D); ``radius_m`` the flex's
    collision/render radius (half the thickness of a 2-D object, the towel's radius).
    """

    name: str
    dim: int
    grid: tuple[int, int]
    size_m: tuple[float, float]
    points_m: np.ndarray
    elements: np.ndarray
    mass_kg: float
    radius_m: float
    rgba: tuple[float, float, float, float]
    grasps: tuple[GraspSpec, ...]
    markers: tuple[MarkerSpec, ...]
    holes: tuple[tuple[int, int], ...] = ()
    pegs: tuple[PegSpec, ...] = ()

    @property
    def n_vertices(self) -> int:
        return int(self.points_m.shape[0])

    @property
    def marker_radius_m(self) -> float:
        """Radius [m] of this object's marker spheres (:func:`~rtdom.world.markers.marker_radius_m`)."""
        return marker_radius_m(self.radius_m)

    def grasp(self, name: str) -> GraspSpec:
        """The grasp called ``name``; KeyError lists the valid names."""
        for g in self.grasps:
            if g.name == name:
                return g
        valid = ", ".join(g.name for g in self.grasps)
        raise KeyError(f"object {self.name!r} has no grasp {name!r}; valid: {valid}")


def grid_index(ix: int, iy: int, nx: int) -> int:
    """Index of grid vertex (ix, iy) in an ``nx``-wide grid (row-major along x)."""
    return iy * nx + ix


def _grid_points(nx: int, ny: int, lx_m: float, ly_m: float) -> np.ndarray:
    xs = np.linspace(0.0, lx_m, nx)
    ys = np.linspace(0.0, ly_m, ny)
    pts = np.zeros((nx * ny, 3))
    for iy in range(ny):
        for ix in range(nx):
            pts[grid_index(ix, iy, nx)] = (xs[ix], ys[iy], 0.0)
    return pts


def _grid_triangles(nx: int, ny: int, holes: tuple[tuple[int, int], ...] = ()) -> np.ndarray:
    """Two counter-clockwise triangles per grid cell, none in the ``holes`` cells."""
    tris: list[tuple[int, int, int]] = []
    skip = set(holes)
    for iy in range(ny - 1):
        for ix in range(nx - 1):
            if (ix, iy) in skip:
                continue
            a = grid_index(ix, iy, nx)
            b = grid_index(ix + 1, iy, nx)
            c = grid_index(ix + 1, iy + 1, nx)
            d = grid_index(ix, iy + 1, nx)
            tris.append((a, b, c))
            tris.append((a, c, d))
    return np.array(tris, dtype=np.int64)


def _markers(names: tuple[str, ...], vertices: tuple[int, ...]) -> tuple[MarkerSpec, ...]:
    return tuple(
        MarkerSpec(n, v, MARKER_COLOURS_RGBA[k])
        for k, (n, v) in enumerate(zip(names, vertices, strict=True))
    )


def _cloth(grid: tuple[int, int]) -> ObjectSpec:
    nx, ny = grid
    if nx < 5 or ny < 5:
        raise ValueError(f"cloth_grid: needs at least 5 vertices per side (got {grid})")
    lx, ly = CLOTH_CORNERS_M["v1"][0], CLOTH_CORNERS_M["v2"][1]
    # Quarter points of the cloth, rounded to the grid: (3, 4), (9, 4), (3, 10), (9, 10) at 13×15.
    qx = (round((nx - 1) / 4), round(3 * (nx - 1) / 4))
    qy = (round((ny - 1) / 3.5), round(2.5 * (ny - 1) / 3.5))
    markers = _markers(
        ("near_left", "near_right", "far_left", "far_right"),
        (
            grid_index(qx[0], qy[0], nx),
            grid_index(qx[1], qy[0], nx),
            grid_index(qx[0], qy[1], nx),
            grid_index(qx[1], qy[1], nx),
        ),
    )
    grasps = (
        GraspSpec("v0", grid_index(0, 0, nx), "left"),
        GraspSpec("v1", grid_index(nx - 1, 0, nx), "right"),
        GraspSpec("v2", grid_index(0, ny - 1, nx), "human_v2"),
        GraspSpec("v3", grid_index(nx - 1, ny - 1, nx), "human_v3"),
    )
    return ObjectSpec(
        name="cloth",
        dim=2,
        grid=(nx, ny),
        size_m=(lx, ly),
        points_m=_grid_points(nx, ny, lx, ly),
        elements=_grid_triangles(nx, ny),
        mass_kg=0.05,
        radius_m=0.002,
        rgba=(0.90, 0.85, 0.75, 1.0),
        grasps=grasps,
        markers=markers,
    )


def _towel() -> ObjectSpec:
    n, length = 16, 0.30
    pts = np.zeros((n, 3))
    pts[:, 0] = np.linspace(0.0, length, n)
    segs = np.array([(i, i + 1) for i in range(n - 1)], dtype=np.int64)
    grasps = (
        GraspSpec("v0", 0, "left"),
        GraspSpec("v0_clamp", 1, "left", primary=False),
        GraspSpec("v1", n - 1, "right"),
        GraspSpec("v1_clamp", n - 2, "right", primary=False),
    )
    markers = _markers(("left_outer", "left_inner", "right_inner", "right_outer"), (3, 6, 9, 12))
    return ObjectSpec(
        name="towel",
        dim=1,
        grid=(n, 1),
        size_m=(length, 0.0),
        points_m=pts,
        elements=segs,
        mass_kg=0.15,
        radius_m=0.02,
        rgba=(0.92, 0.92, 0.88, 1.0),
        grasps=grasps,
        markers=markers,
    )


def _sheet() -> ObjectSpec:
    nx, ny, lx, ly = 9, 7, 0.30, 0.20
    grasps = (
        GraspSpec("v0", grid_index(0, 0, nx), "left"),
        GraspSpec("v0_clamp", grid_index(0, 1, nx), "left", primary=False),
        GraspSpec("v1", grid_index(nx - 1, 0, nx), "right"),
        GraspSpec("v1_clamp", grid_index(nx - 1, 1, nx), "right", primary=False),
    )
    markers = _markers(
        ("near_left", "near_right", "far_left", "far_right"),
        (
            grid_index(2, 2, nx),
            grid_index(6, 2, nx),
            grid_index(2, 5, nx),
            grid_index(6, 5, nx),
        ),
    )
    return ObjectSpec(
        name="sheet",
        dim=2,
        grid=(nx, ny),
        size_m=(lx, ly),
        points_m=_grid_points(nx, ny, lx, ly),
        elements=_grid_triangles(nx, ny),
        mass_kg=0.10,
        radius_m=0.001,
        rgba=(0.80, 0.86, 0.90, 1.0),
        grasps=grasps,
        markers=markers,
    )


def _fabric() -> ObjectSpec:
    nx, ny, lx, ly = 13, 9, 0.30, 0.20
    holes = ((3, 5), (8, 5))
    dx, dy = lx / (nx - 1), ly / (ny - 1)
    # Clamped corners, as the sheet's: each gripper holds a strip of the near edge's side, so
    # a fabric with bending stiffness is carried out level rather than pivoting on a point.
    grasps = (
        GraspSpec("v0", grid_index(0, 0, nx), "left"),
        GraspSpec("v0_clamp", grid_index(0, 1, nx), "left", primary=False),
        GraspSpec("v1", grid_index(nx - 1, 0, nx), "right"),
        GraspSpec("v1_clamp", grid_index(nx - 1, 1, nx), "right", primary=False),
    )
    (ax, ay), (bx, by) = holes
    markers = _markers(
        ("hole_left_a", "hole_left_b", "hole_right_a", "hole_right_b"),
        (
            grid_index(ax, ay, nx),
            grid_index(ax + 1, ay + 1, nx),
            grid_index(bx, by, nx),
            grid_index(bx + 1, by + 1, nx),
        ),
    )
    pegs = tuple(
        PegSpec(f"peg_{side}", ((hx + 0.5) * dx, (hy + 0.5) * dy), 0.006, 0.10)
        for side, (hx, hy) in zip(("left", "right"), holes, strict=True)
    )
    return ObjectSpec(
        name="fabric",
        dim=2,
        grid=(nx, ny),
        size_m=(lx, ly),
        points_m=_grid_points(nx, ny, lx, ly),
        elements=_grid_triangles(nx, ny, holes),
        mass_kg=0.04,
        radius_m=0.002,
        rgba=(0.72, 0.66, 0.80, 1.0),
        grasps=grasps,
        markers=markers,
        holes=holes,
        pegs=pegs,
    )


def object_spec(name: str, cloth_grid: tuple[int, int] = (13, 15)) -> ObjectSpec:
    """The :class:`ObjectSpec` of object ``name``; ``cloth_grid`` applies to the cloth only.

    Raises ValueError naming the valid objects for an unknown name.
    """
    if name == "cloth":
        return _cloth(cloth_grid)
    if name == "towel":
        return _towel()
    if name == "sheet":
        return _sheet()
    if name == "fabric":
        return _fabric()
    raise ValueError(f"object: unknown object {name!r}; valid: {', '.join(OBJECT_NAMES)}")


def peg_positions_world(
    obj: ObjectSpec, T_world_object: np.ndarray, offset: tuple[float, float, float]
) -> np.ndarray:
    """The (P, 2) world x, y [m] of ``obj``'s peg axes: the nominal places (under the flat
    rest layout's hole centres, ``T_world_object`` placing the object frame) turned by
    ``offset[2]`` [deg] about their midpoint and moved by ``offset[:2]`` [m]."""
    if not obj.pegs:
        return np.zeros((0, 2))
    xy = np.array([peg.xy_m for peg in obj.pegs])
    p = np.column_stack([xy, np.zeros(len(xy)), np.ones(len(xy))]) @ T_world_object.T
    p = p[:, :2]
    mid = p.mean(axis=0)
    a = np.radians(offset[2])
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return (p - mid) @ R.T + mid + np.array(offset[:2])


def sim_marker_radius_m(world: WorldConfig) -> float:
    """Radius [m] of the simulated world's marker spheres for ``world.object``.

    What ``[perception.markers].radius_m = "auto"`` resolves to; the scene builds the spheres
    with the same :attr:`ObjectSpec.marker_radius_m`.
    """
    return object_spec(world.object, world.cloth_grid).marker_radius_m
