"""Synthetic RGB-D frames for tests and benchmarks: a wrinkled cloth, coloured markers.

A shipped test double (no camera, no renderer): a quadrilateral "cloth" of one colour on a
darker, slightly noisy "table", shaded by wrinkles (dark Gaussian ridges along lines),
with coloured disc markers, and a depth image (the cloth on a fronto-parallel plane at
``cloth_depth_m``, the table at ``table_depth_m``). Deterministic for a given seed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "Marker",
    "SyntheticScene",
    "Wrinkle",
    "default_markers",
    "default_wrinkles",
    "draw_marker",
    "render",
]


@dataclass(frozen=True)
class Wrinkle:
    """A dark ridge through (u, v) [px] along direction ``angle_rad`` (from the image x axis)."""

    u_px: float
    v_px: float
    angle_rad: float
    width_px: float = 6.0
    strength: float = 0.5  # fraction of the cloth brightness removed at the ridge


@dataclass(frozen=True)
class Marker:
    """A disc marker centred on pixel (u, v) with ``radius_px`` and ``colour_rgb``."""

    u_px: int
    v_px: int
    radius_px: int
    colour_rgb: tuple[int, int, int]


@dataclass(frozen=True)
class SyntheticScene:
    """What :func:`render` draws; pixel coordinates [px], depths [m]."""

    width_px: int = 640
    height_px: int = 480
    cloth_corners_px: tuple[tuple[int, int], ...] = ((170, 110), (480, 95), (500, 390), (150, 370))
    cloth_rgb: tuple[int, int, int] = (210, 180, 150)
    table_rgb: tuple[int, int, int] = (60, 70, 95)
    wrinkles: tuple[Wrinkle, ...] = ()
    markers: tuple[Marker, ...] = ()
    shift_px: tuple[int, int] = (0, 0)
    cloth_depth_m: float = 1.0
    table_depth_m: float = 1.3
    noise: float = 3.0
    seed: int = 0


def draw_marker(
    rgb: np.ndarray, depth_m: np.ndarray, marker: Marker, z_m: float | None = None
) -> None:
    """Draw ``marker`` into ``rgb`` (and its depth ``z_m`` [m] into ``depth_m`` if given)."""
    c = (int(marker.colour_rgb[0]), int(marker.colour_rgb[1]), int(marker.colour_rgb[2]))
    cv2.circle(rgb, (marker.u_px, marker.v_px), marker.radius_px, c, thickness=-1)
    if z_m is not None:
        cv2.circle(depth_m, (marker.u_px, marker.v_px), marker.radius_px, float(z_m), thickness=-1)


def render(scene: SyntheticScene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb (H, W, 3) uint8, depth (H, W) float32 [m], cloth mask (H, W) uint8 255 = cloth)."""
    h, w = scene.height_px, scene.width_px
    rng = np.random.default_rng(scene.seed)
    dx, dy = scene.shift_px
    corners = np.array([[u + dx, v + dy] for u, v in scene.cloth_corners_px], dtype=np.int32)
    mask = np.zeros((h, w), dtype=np.uint8)
    cv2.fillPoly(mask, [corners], 255)
    shade = np.ones((h, w), dtype=np.float32)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    for wr in scene.wrinkles:
        nx, ny = -math.sin(wr.angle_rad), math.cos(wr.angle_rad)
        d = (xx - (wr.u_px + dx)) * nx + (yy - (wr.v_px + dy)) * ny
        shade -= wr.strength * np.exp(-(d * d) / (2.0 * wr.width_px**2))
    np.clip(shade, 0.0, 1.0, out=shade)
    cloth = np.asarray(scene.cloth_rgb, dtype=np.float32)[None, None, :] * shade[:, :, None]
    table = np.broadcast_to(np.asarray(scene.table_rgb, dtype=np.float32), (h, w, 3))
    img = np.where(mask[:, :, None] > 0, cloth, table)
    if scene.noise > 0.0:
        img = img + rng.normal(0.0, scene.noise, size=img.shape).astype(np.float32)
    rgb = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    depth = np.where(mask > 0, scene.cloth_depth_m, scene.table_depth_m).astype(np.float32)
    for m in scene.markers:
        shifted = Marker(m.u_px + dx, m.v_px + dy, m.radius_px, m.colour_rgb)
        draw_marker(rgb, depth, shifted, scene.cloth_depth_m)
    return rgb, depth, mask


def default_wrinkles() -> tuple[Wrinkle, ...]:
    """Three wrinkles across the default cloth."""
    return (
        Wrinkle(250, 200, math.radians(70), 5.0, 0.45),
        Wrinkle(330, 260, math.radians(100), 7.0, 0.4),
        Wrinkle(400, 180, math.radians(20), 4.0, 0.35),
    )


def default_markers(colours: Sequence[tuple[int, int, int]]) -> tuple[Marker, ...]:
    """Markers near the default cloth's corners, one per colour (up to 8)."""
    spots = [
        (200, 140),
        (450, 130),
        (465, 360),
        (185, 345),
        (320, 120),
        (320, 370),
        (170, 240),
        (480, 245),
    ]
    return tuple(
        Marker(u, v, 8, (int(c[0]), int(c[1]), int(c[2])))
        for (u, v), c in zip(spots, colours, strict=False)
    )
