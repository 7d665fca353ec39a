"""Marker tracking: coloured markers on the feedback points → 3-D points in the robot base frame.

Per frame and per marker colour:

1. coarse search: the frame subsampled by ``search_scale`` (every s-th pixel), thresholded
   per channel to the colour ± ``tolerance`` (``cv2.inRange``), split into 8-connected blobs;
   blobs smaller than the equivalent of ``min_pixels`` are specks and ignored;
2. no blob → **occluded**; two or more blobs → **ambiguous** (the marker cannot be told
   from another patch of its colour); one blob → refine;
3. refinement at full resolution in the blob's bounding box (grown by one search step):
   the marker's pixels, their centroid (u, v) [px], and the median of their valid depths
   Z [m] (finite, within ``[depth_min_m, depth_max_m]``); fewer than ``min_pixels`` pixels →
   occluded, fewer than ``min_depth_fraction`` of the pixels with a valid depth → **no depth**;
4. back-projection with the pinhole intrinsics, OpenCV camera convention (x right, y down,
   z forward, pixel centres at integer (u, v)): X = (u − cx) Z / fx, Y = (v − cy) Z / fy;
   then p_base = T_base_camera · [X, Y, Z, 1].

A marker that is occluded, ambiguous or without depth is reported invalid with its reason;
its row of ``points_base_m`` is NaN so it can never be used by mistake as a number (the
point features read the validity mask and report their own invalid result, never NaN).

Runs in the perception process once per frame (30 FPS), single-threaded; target ≤ 3 ms at
640×480 for a handful of markers.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "CameraIntrinsics",
    "MarkerObservation",
    "MarkerStatus",
    "MarkerTracker",
    "colour_bounds",
]


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics [px] of a ``width_px`` × ``height_px`` image."""

    fx: float
    fy: float
    cx: float
    cy: float
    width_px: int = 640
    height_px: int = 480

    def __post_init__(self) -> None:
        if not (self.fx > 0.0 and self.fy > 0.0):
            raise ValueError(f"fx, fy: focal lengths must be > 0 px (got {self.fx}, {self.fy})")
        if self.width_px < 1 or self.height_px < 1:
            raise ValueError("width_px, height_px: must be >= 1")


def colour_bounds(
    colours_rgb: Sequence[tuple[int, int, int]] | np.ndarray, tolerance: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel thresholds of the marker colours: ``(lo, hi)``, each (M, 3) uint8.

    A pixel is marker m's colour when every channel lies in ``[lo[m], hi[m]]``, i.e. within
    ``tolerance`` [0 … 255] of ``colours_rgb[m]`` (r, g, b), clipped to 0 … 255. The one
    definition of "a marker's colour": :class:`MarkerTracker` and the sphere fit of
    :class:`rtdom.perception.pipeline.MarkerLocator` both threshold through it.
    """
    cols = np.asarray(colours_rgb, dtype=np.int64).reshape(-1, 3)
    lo = np.clip(cols - int(tolerance), 0, 255).astype(np.uint8)
    hi = np.clip(cols + int(tolerance), 0, 255).astype(np.uint8)
    return lo, hi


#: A second blob of a marker's colour makes it ambiguous only if it has at least this
#: fraction of the largest blob's area.
AMBIGUITY_AREA_RATIO = 0.25
#: Blobs of one colour whose union spans at most this many times the largest blob's size
#: are pieces of one partly occluded marker and are merged.
MERGE_EXTENT = 3.0


class MarkerStatus(enum.IntEnum):
    """Outcome of one marker in one frame."""

    OK = 0
    OCCLUDED = 1  # too few pixels of the marker's colour
    AMBIGUOUS = 2  # two or more separate blobs of the marker's colour
    NO_DEPTH = 3  # the marker's pixels have no valid depth
    BAD_FRAME = 4  # the frame itself cannot be used (shape, dtype)


@dataclass(frozen=True)
class MarkerObservation:
    """Markers seen in one frame.

    ``points_base_m`` (M, 3) float64 [m] in the robot base frame, NaN rows where invalid;
    ``pixels_uv`` (M, 2) float64 centroids [px] (NaN where not found); ``valid`` (M,) bool;
    ``status`` one :class:`MarkerStatus` per marker; ``reasons`` "" or a sentence per marker.
    """

    points_base_m: np.ndarray
    pixels_uv: np.ndarray
    valid: np.ndarray
    status: tuple[MarkerStatus, ...]
    reasons: tuple[str, ...]

    @property
    def all_valid(self) -> bool:
        return bool(np.all(self.valid))


class MarkerTracker:
    """Tracks M coloured markers; built once, :meth:`track` per frame.

    ``colours_rgb``: one (r, g, b) 0 … 255 per marker, in feedback-point order;
    ``T_base_camera`` (4, 4): pose of the camera (OpenCV optical frame) in the base frame;
    ``tolerance``: per-channel colour tolerance [0 … 255]; ``min_pixels``: fewest marker
    pixels at full resolution; ``search_scale``: subsampling of the coarse search.
    """

    def __init__(
        self,
        colours_rgb: Sequence[tuple[int, int, int]],
        intrinsics: CameraIntrinsics,
        T_base_camera: np.ndarray,
        tolerance: int = 40,
        min_pixels: int = 20,
        search_scale: int = 4,
        depth_min_m: float = 0.05,
        depth_max_m: float = 5.0,
        min_depth_fraction: float = 0.3,
    ) -> None:
        cols = np.asarray(colours_rgb, dtype=np.int64)
        if cols.ndim != 2 or cols.shape[1] != 3 or cols.shape[0] < 1:
            raise ValueError(
                f"colours_rgb: must be a non-empty list of (r, g, b), got shape {cols.shape}"
            )
        if np.any(cols < 0) or np.any(cols > 255):
            raise ValueError("colours_rgb: channels must be in 0 … 255")
        T = np.asarray(T_base_camera, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_base_camera: must be a finite 4x4 matrix, got shape {T.shape}")
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or not np.allclose(T[3], [0, 0, 0, 1]):
            raise ValueError(
                "T_base_camera: must be a rigid transform (orthonormal rotation, last row 0 0 0 1)"
            )
        if not 0 <= tolerance <= 255:
            raise ValueError(f"tolerance: must be in 0 … 255 (got {tolerance})")
        if min_pixels < 1 or search_scale < 1:
            raise ValueError("min_pixels, search_scale: must be >= 1")
        if not 0.0 < depth_min_m < depth_max_m:
            raise ValueError("depth_min_m, depth_max_m: need 0 < depth_min_m < depth_max_m")
        if not 0.0 < min_depth_fraction <= 1.0:
            raise ValueError(f"min_depth_fraction: must be in (0, 1] (got {min_depth_fraction})")
        self.intrinsics = intrinsics
        self.T_base_camera = T
        self.n_markers = cols.shape[0]
        self._lo, self._hi = colour_bounds(cols, tolerance)
        self.min_pixels = int(min_pixels)
        self.search_scale = int(search_scale)
        # A speck smaller than a quarter of the smallest marker (in search pixels) is noise.
        self._min_blob = max(1, int(np.ceil(min_pixels / (4.0 * search_scale * search_scale))))
        self.depth_min_m, self.depth_max_m = float(depth_min_m), float(depth_max_m)
        self.min_depth_fraction = float(min_depth_fraction)
        m = self.n_markers
        self._points = np.full((m, 3), np.nan)
        self._uv = np.full((m, 2), np.nan)

    def colour_mask(self, m: int, rgb: np.ndarray) -> np.ndarray:
        """Marker ``m``'s pixels in ``rgb`` (h, w, 3) uint8: (h, w) uint8, 255 where the
        pixel is the marker's colour (:func:`colour_bounds`), else 0."""
        return cv2.inRange(rgb, self._lo[m], self._hi[m])

    def depth_ok(self, z_m: np.ndarray) -> np.ndarray:
        """Which depths ``z_m`` [m] are valid: finite and within ``[depth_min_m, depth_max_m]``."""
        return np.isfinite(z_m) & (z_m >= self.depth_min_m) & (z_m <= self.depth_max_m)

    def _bad_frame(self, reason: str) -> MarkerObservation:
        m = self.n_markers
        return MarkerObservation(
            points_base_m=np.full((m, 3), np.nan),
            pixels_uv=np.full((m, 2), np.nan),
            valid=np.zeros(m, dtype=bool),
            status=(MarkerStatus.BAD_FRAME,) * m,
            reasons=(reason,) * m,
        )

    def track(self, rgb: np.ndarray, depth_m: np.ndarray) -> MarkerObservation:
        """Find every marker in ``rgb`` (H, W, 3) uint8 with ``depth_m`` (H, W) float [m].

        Depth is the distance along the optical axis; 0, NaN or out-of-range values are
        invalid. Never raises on frame contents.
        """
        K = self.intrinsics
        shape = (K.height_px, K.width_px)
        if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.shape != (*shape, 3):
            got = f"{rgb.dtype} {rgb.shape}" if isinstance(rgb, np.ndarray) else type(rgb).__name__
            return self._bad_frame(f"rgb must be ({shape[0]}, {shape[1]}, 3) uint8, got {got}")
        if (
            not isinstance(depth_m, np.ndarray)
            or depth_m.dtype.kind != "f"
            or depth_m.shape != shape
        ):
            got = (
                f"{depth_m.dtype} {depth_m.shape}"
                if isinstance(depth_m, np.ndarray)
                else type(depth_m).__name__
            )
            return self._bad_frame(
                f"depth must be ({shape[0]}, {shape[1]}) float metres, got {got}"
            )
        s = self.search_scale
        small = np.ascontiguousarray(rgb[::s, ::s])
        points, uv = self._points, self._uv
        points.fill(np.nan)
        uv.fill(np.nan)
        valid = np.zeros(self.n_markers, dtype=bool)
        status: list[MarkerStatus] = []
        reasons: list[str] = []
        R, t = self.T_base_camera[:3, :3], self.T_base_camera[:3, 3]
        for m in range(self.n_markers):
            coarse = self.colour_mask(m, small)
            n, _, stats, _ = cv2.connectedComponentsWithStats(coarse, connectivity=8)
            blobs = [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= self._min_blob]
            if not blobs:
                status.append(MarkerStatus.OCCLUDED)
                reasons.append(
                    f"marker {m}: not visible (no pixels of its colour; occluded or out of view)"
                )
                continue
            if len(blobs) > 1:
                # A sliver of the marker's colour beside its disc (an edge seen past a fold)
                # is not a second marker: only blobs of comparable size make it ambiguous.
                largest = max(int(stats[i, cv2.CC_STAT_AREA]) for i in blobs)
                blobs = [
                    i for i in blobs if stats[i, cv2.CC_STAT_AREA] >= AMBIGUITY_AREA_RATIO * largest
                ]
            x0, y0, bw, bh = (int(v) for v in stats[blobs[0], :4])
            if len(blobs) > 1:
                # Pieces of one marker split by an occluder (a sphere half-buried in a rolled
                # towel shows as caps around it) lie within a few marker sizes of each other:
                # take their union. Blobs farther apart are two things of the marker's colour,
                # and the marker is ambiguous rather than a wrong number.
                xs0 = min(int(stats[i, 0]) for i in blobs)
                ys0 = min(int(stats[i, 1]) for i in blobs)
                xs1 = max(int(stats[i, 0] + stats[i, 2]) for i in blobs)
                ys1 = max(int(stats[i, 1] + stats[i, 3]) for i in blobs)
                big = max(blobs, key=lambda i: int(stats[i, cv2.CC_STAT_AREA]))
                size = max(int(stats[big, 2]), int(stats[big, 3]), 2)
                if max(xs1 - xs0, ys1 - ys0) > MERGE_EXTENT * size:
                    status.append(MarkerStatus.AMBIGUOUS)
                    reasons.append(
                        f"marker {m}: ambiguous ({len(blobs)} separate blobs of its colour)"
                    )
                    continue
                x0, y0, bw, bh = xs0, ys0, xs1 - xs0, ys1 - ys0
            # Blob box in full-resolution pixels, grown by one search step on every side.
            u0, v0 = max(0, (x0 - 1) * s), max(0, (y0 - 1) * s)
            u1, v1 = min(shape[1], (x0 + bw + 1) * s), min(shape[0], (y0 + bh + 1) * s)
            fine = self.colour_mask(m, rgb[v0:v1, u0:u1])
            vs, us = np.nonzero(fine)
            if vs.size < self.min_pixels:
                status.append(MarkerStatus.OCCLUDED)
                reasons.append(
                    f"marker {m}: only {vs.size} pixels (< {self.min_pixels}); partly occluded"
                )
                continue
            z = depth_m[v0:v1, u0:u1][vs, us]
            ok = self.depth_ok(z)
            n_ok = int(np.count_nonzero(ok))
            if n_ok < max(1, int(np.ceil(self.min_depth_fraction * vs.size))):
                status.append(MarkerStatus.NO_DEPTH)
                reasons.append(
                    f"marker {m}: {n_ok} of {vs.size} pixels have a valid depth "
                    f"(in [{self.depth_min_m}, {self.depth_max_m}] m)"
                )
                continue
            zm = float(np.median(z[ok]))
            u = float(us.mean()) + u0
            v = float(vs.mean()) + v0
            p_cam = np.array([(u - K.cx) * zm / K.fx, (v - K.cy) * zm / K.fy, zm])
            points[m] = R @ p_cam + t
            uv[m] = (u, v)
            valid[m] = True
            status.append(MarkerStatus.OK)
            reasons.append("")
        return MarkerObservation(
            points_base_m=points.copy(),
            pixels_uv=uv.copy(),
            valid=valid,
            status=tuple(status),
            reasons=tuple(reasons),
        )
