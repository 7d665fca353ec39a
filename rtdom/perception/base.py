"""The perception interface: feature results and the two kinds of feature extractor.

Feature extraction is pure computation on arrays (this package never imports
``rtdom.hal`` or ``rtdom.transport``). There are two kinds of extractor:

* **point features** map the 3-D feedback points of the object, ``points`` (N, 3) float
  [m] in one frame (the robot base frame in rtdom), plus an optional per-point validity
  mask (a marker that was occluded), to a vector: centroid, positions, distances,
  surface variation, extended FPFH (:mod:`rtdom.perception.points`);
* **image features** map a camera frame, ``rgb`` (H, W, 3) uint8 and optionally ``depth``
  (H, W) [m], to a vector: HOW, HOG, colour histogram (:mod:`rtdom.perception.how`,
  :mod:`rtdom.perception.image`). The frame is first turned into a :class:`PreparedImage`
  (working-resolution grey image and foreground mask) once, and every image extractor of
  a feature set reads that, so HOW + HOG segments and resizes one time.

Every extractor has a fixed ``dim`` known at construction. Contract: an extractor never
raises on data and never returns NaN or inf. An input that cannot be used (empty, wrong
shape or dtype, non-finite, all background, a degenerate neighbourhood, an occluded
feedback point the feature needs) gives ``FeatureResult(values=None, valid=False,
reason=...)`` whose reason says what was wrong and what to check. Construction errors
(a bad spec or parameter) raise ``ValueError`` naming the argument: they happen once,
before anything runs.

Extractors run in the perception process, once per camera frame (30 FPS), on one thread.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = [
    "FeatureResult",
    "ImageFeature",
    "PointFeature",
    "PreparedImage",
    "check_points",
    "check_rgb",
]


@dataclass(frozen=True)
class FeatureResult:
    """One feature vector, or the reason there is none.

    ``values`` is a finite float64 (dim,) array when ``valid``; ``None`` otherwise.
    ``reason`` is empty when valid, and one readable sentence when not.
    """

    values: np.ndarray | None
    valid: bool
    reason: str = ""

    @staticmethod
    def ok(values: np.ndarray) -> FeatureResult:
        """A valid result; turns a non-finite vector into an invalid one (never NaN out)."""
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(v)):
            bad = int(np.count_nonzero(~np.isfinite(v)))
            return FeatureResult.invalid(f"{bad} of {v.size} feature values are not finite")
        return FeatureResult(values=v, valid=True, reason="")

    @staticmethod
    def invalid(reason: str) -> FeatureResult:
        """An invalid result; ``reason`` must be non-empty."""
        return FeatureResult(values=None, valid=False, reason=reason or "invalid input")


@runtime_checkable
class PointFeature(Protocol):
    """A feature of the object's 3-D feedback points.

    ``__call__(points, valid)``: ``points`` (N, 3) float [m]; ``valid`` (N,) bool or None
    (all valid). Returns a :class:`FeatureResult` of length ``dim``.
    """

    name: str
    dim: int

    def __call__(self, points: np.ndarray, valid: np.ndarray | None = None) -> FeatureResult: ...


@dataclass(frozen=True)
class PreparedImage:
    """A camera frame after the shared image stage (resize, grey, segmentation).

    ``grey`` (h, w) float32 in [0, 1] at the working resolution, background pixels set to 0,
    and ``grey_u8`` the same as uint8 0 … 255;
    ``rgb`` (h, w, 3) uint8 at the working resolution (not masked); ``mask`` (h, w) uint8,
    255 = object (foreground), 0 = background; ``scale`` the integer downsampling factor
    from the camera image (camera px = working px × scale); ``depth`` the camera-resolution
    depth image [m] or None. ``foreground_px`` is the number of foreground pixels.
    """

    grey: np.ndarray
    grey_u8: np.ndarray
    rgb: np.ndarray
    mask: np.ndarray
    scale: int
    foreground_px: int
    depth: np.ndarray | None = None


@runtime_checkable
class ImageFeature(Protocol):
    """A feature of a camera frame, computed from its :class:`PreparedImage`."""

    name: str
    dim: int

    def __call__(self, image: PreparedImage) -> FeatureResult: ...


def check_points(points: object, n_expected: int | None = None) -> str:
    """Why ``points`` is not a usable (N, 3) finite float array, or "" if it is.

    ``n_expected``: the number of feedback points the feature was built for (None: any N).
    """
    if not isinstance(points, np.ndarray):
        return f"points must be a numpy array, got {type(points).__name__}"
    if points.dtype.kind != "f":
        return f"points must be float, got dtype {points.dtype}"
    if points.ndim != 2 or points.shape[1] != 3:
        return f"points must have shape (N, 3), got {points.shape}"
    if points.shape[0] == 0:
        return "no feedback points (empty array)"
    if n_expected is not None and points.shape[0] != n_expected:
        return f"expected {n_expected} feedback points, got {points.shape[0]}"
    return ""


def check_rgb(rgb: object, width_px: int, height_px: int) -> str:
    """Why ``rgb`` is not a (height, width, 3) uint8 frame, or "" if it is."""
    if not isinstance(rgb, np.ndarray):
        return f"rgb must be a numpy array, got {type(rgb).__name__}"
    if rgb.size == 0:
        return "empty frame"
    if rgb.dtype != np.uint8:
        return f"rgb must be uint8, got dtype {rgb.dtype}"
    if rgb.shape != (height_px, width_px, 3):
        return (
            f"rgb must have shape ({height_px}, {width_px}, 3) (the configured camera size), "
            f"got {rgb.shape}"
        )
    return ""
