"""Marker geometry shared by the simulated world and perception: colours and sphere radius.

The simulated world puts a small emissive sphere on each marked feedback point
(:mod:`rtdom.hal.scene`), and perception finds each sphere's *centre* by fitting a sphere of
the known radius to the pixels it sees. Both read the numbers here, so they cannot drift
apart: the colours are the perception config's default ``[perception.markers].colours_rgb``,
and :func:`marker_radius_m` is what ``radius_m = "auto"`` resolves to.

Pure data; no MuJoCo, no OpenCV. Units: metres; colours as (r, g, b) 0 … 255.
"""

from __future__ import annotations

__all__ = [
    "MARKER_COLOURS_RGB",
    "MARKER_COLOURS_RGBA",
    "MARKER_RADIUS_M",
    "MARKER_STANDOUT_M",
    "marker_radius_m",
]

#: Marker colours (r, g, b) 0 … 255, in feedback-point order: pure primaries and yellow, far
#: apart in RGB so a per-channel threshold separates them, and far from the objects' light
#: colours.
MARKER_COLOURS_RGB: tuple[tuple[int, int, int], ...] = (
    (255, 0, 0),
    (0, 255, 0),
    (0, 0, 255),
    (255, 255, 0),
)
#: The same colours as MuJoCo rgba in [0, 1] (opaque).
MARKER_COLOURS_RGBA: tuple[tuple[float, float, float, float], ...] = tuple(
    (r / 255.0, g / 255.0, b / 255.0, 1.0) for r, g, b in MARKER_COLOURS_RGB
)

#: Smallest marker sphere radius [m]: ≈ 11 px across at 0.85 m with the default 45° / 480 px
#: camera.
MARKER_RADIUS_M = 0.008
#: How far a marker sphere stands out of the object's flex radius [m], so that a marker on a
#: thick rod (the towel, 2 cm) is not hidden inside it.
MARKER_STANDOUT_M = 0.003


def marker_radius_m(flex_radius_m: float) -> float:
    """Radius [m] of the marker spheres on an object of flex radius ``flex_radius_m`` [m].

    The one formula for it: the scene builds the spheres with it and perception fits spheres
    of this radius (0.008 m on the cloth, sheet and fabric; 0.023 m on the towel).
    """
    return max(MARKER_RADIUS_M, flex_radius_m + MARKER_STANDOUT_M)
