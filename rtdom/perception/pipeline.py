"""One camera frame → markers → the configured feature vector (pure numpy / OpenCV).

The one path from a rendered or captured frame to features, used by the perception process
(:mod:`rtdom.runtime.perception_process`: sources, Zenoh, the loop), by lockstep
(:class:`rtdom.runtime.lockstep.WorldFeatures`) and by the DAgger sampler
(:class:`rtdom.tasks.dagger.ClothSampler`), so the three see the same vector for the same
frame. Per frame (:meth:`FramePipeline.process`):

1. point features: locate the coloured markers (:class:`MarkerLocator`: the
   :class:`~rtdom.perception.markers.MarkerTracker`, then a sphere fit for spherical markers)
   to 3-D points in the **robot base frame**, or take the points the caller already knows
   (the simulated world's ground truth);
2. image features: the shared image stage and HOW / HOG / colour histogram;
3. the composed vector (:class:`~rtdom.perception.spec.FeatureSet`), or an invalid result
   whose reason says why (and, for markers, which ones failed).

Hidden markers: a point feature is computed from the markers found in the frame (a marker
partly hidden is still found, and the sphere fit places its centre from the visible part).
A marker not found at all is left out by default; with ``[perception.points] require_all``
any marker not found makes the point features invalid, so the loop holds until it is seen
again (a centroid of three of four markers is a different feature, not a noisy one).

Frames: ``T_base_camera = inv(T_world_base) · T_world_camera``. A frame carries
``T_world_camera``; the pipeline is given ``T_world_base``, the robot base in the same world
frame (a camera calibrated against the robot base gives ``T_world_camera = T_base_camera``
and ``T_world_base = I``).

Markers: the simulated world's markers are spheres centred on the feedback points; the
tracker sees their surface, and :class:`MarkerLocator` fits a sphere of the marker radius to
find each centre. The radius is ``[perception.markers].radius_m`` or, when that is
``"auto"``, the simulated world's marker radius, which this package does not know: the
caller passes it in (:func:`resolve_marker_radius_m`; the number is a world fact,
:func:`rtdom.world.objects.sim_marker_radius_m`). 0 means flat markers on a real object.

Never raises on frame contents; construction errors (a bad transform, a missing radius)
raise ValueError naming the argument. Runs on one thread (the perception process's main
thread, or the lockstep / training thread), once per frame.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from rtdom.perception.base import FeatureResult
from rtdom.perception.config import MarkerConfig, PerceptionConfig
from rtdom.perception.markers import CameraIntrinsics, MarkerObservation, MarkerTracker
from rtdom.perception.segmentation import Segmenter
from rtdom.perception.spec import FeatureSet, build_feature_set

__all__ = [
    "Frame",
    "FramePipeline",
    "MarkerLocator",
    "resolve_marker_radius_m",
]

#: Sphere fit of spherical markers: fewest surface pixels, largest window half size [px],
#: Gauss–Newton iterations and the step below which it has converged [m].
MIN_FIT_POINTS = 8
MAX_FIT_WINDOW_PX = 64
FIT_ITERATIONS = 10
FIT_STEP_TOL_M = 1e-7
#: Median depth of a fully visible sphere's pixels lies r/√2 in front of its centre (the
#: depth offset √(r² − ρ²) with ρ² uniform over the disc has median r·√½); used when the
#: sphere fit has too few pixels.
_MEDIAN_SURFACE_OFFSET = math.sqrt(0.5)
#: Largest marker radius the locator accepts [m] (the config's bound).
_MAX_RADIUS_M = 0.1


def resolve_marker_radius_m(radius_m: float | str, world_radius_m: float) -> float:
    """The marker radius [m] to fit: ``radius_m`` (``[perception.markers].radius_m``), or
    ``world_radius_m`` (the simulated world's marker spheres for its object) when it is
    ``"auto"``.

    Pure: the world's number is the caller's (the perception process from ``[world]``,
    lockstep from its world). Raises ValueError naming the field when the result is not a
    radius in [0, 0.1] m.
    """
    if isinstance(radius_m, str):
        if radius_m != "auto":
            raise ValueError(f"markers.radius_m: a number [m] or 'auto' (got {radius_m!r})")
        r, field = float(world_radius_m), "world_radius_m"
    else:
        r, field = float(radius_m), "markers.radius_m"
    if not 0.0 <= r <= _MAX_RADIUS_M:
        raise ValueError(f"{field}: the marker radius must be in [0, {_MAX_RADIUS_M}] m (got {r})")
    return r


# ---------------------------------------------------------------------------------- frames
@dataclass(frozen=True)
class Frame:
    """One camera frame from any source.

    ``rgb`` (H, W, 3) uint8; ``depth_m`` (H, W) float [m] along the optical axis, 0 where
    invalid, or None for an RGB-only source; ``intrinsics`` (fx, fy, cx, cy) [px] and
    ``T_world_camera`` (4×4, OpenCV optical frame) or None when the source does not know them;
    ``stamp_ns`` the capture stamp (``time.monotonic_ns()``); ``seq`` the source's frame counter.
    """

    rgb: np.ndarray
    depth_m: np.ndarray | None
    intrinsics: tuple[float, float, float, float] | None
    T_world_camera: np.ndarray | None
    stamp_ns: int
    seq: int


# ---------------------------------------------------------------------------------- markers
class MarkerLocator:
    """Coloured markers → 3-D feedback points in the robot base frame, for spherical markers.

    :class:`~rtdom.perception.markers.MarkerTracker` back-projects the median depth of a
    marker's pixels: a point on the surface the camera sees. The feedback point is the
    marker's *centre* (in the simulated world, the flex vertex the sphere sits on), and that
    surface point lies 0.7–0.85 r in front of it along the viewing ray (6 mm for the cloth's
    8 mm spheres, 19 mm for the towel's 23 mm ones). A fixed shift along the ray is not
    enough: the cloth hides the lower half of each sphere, which moves the pixel centroid
    (up to 3.7 mm of error once the cloth tilts). So for ``radius_m`` > 0 every valid marker
    is refined by fitting a sphere of that known radius to its visible surface: the
    marker-coloured pixels (the tracker's thresholds) with a valid depth in a window around
    the tracked centroid are back-projected to camera-frame points p_i, and Gauss–Newton
    minimises Σ (‖p_i − c‖ − r)² over the centre c, starting from the surface point moved r
    along its ray. Any visible part of a sphere determines its centre, so partial occlusion
    does not bias it (simulated world: ≤ 0.1 mm cloth, ≤ 0.2 mm towel). With fewer than
    ``MIN_FIT_POINTS`` pixels, or a fit that does not converge near the start, the surface
    point moves r/√2 along its ray instead (the median depth of a fully visible sphere lies
    r/√2 in front of its centre). ``radius_m`` = 0 (flat markers) keeps the tracker's points.
    The ``radius_m`` argument overrides ``markers.radius_m``; one of them must be a number
    (``"auto"`` is resolved by :func:`resolve_marker_radius_m`).

    Built when the camera model changes; :meth:`locate` once per frame (≈ 0.1 ms per marker
    for the fit).
    """

    def __init__(
        self,
        markers: MarkerConfig,
        intrinsics: CameraIntrinsics,
        T_base_camera: np.ndarray,
        radius_m: float | None = None,
    ) -> None:
        radius = markers.radius_m if radius_m is None else radius_m
        if isinstance(radius, str) or not (0.0 <= radius <= _MAX_RADIUS_M):
            raise ValueError(
                f"radius_m: need the marker radius in [0, {_MAX_RADIUS_M}] m (got {radius!r}); "
                "markers.radius_m = 'auto' is resolved by resolve_marker_radius_m"
            )
        self.tracker = MarkerTracker(
            markers.colours_rgb,
            intrinsics,
            T_base_camera,
            tolerance=markers.tolerance,
            min_pixels=markers.min_pixels,
            search_scale=markers.search_scale,
            depth_min_m=markers.depth_min_m,
            depth_max_m=markers.depth_max_m,
            min_depth_fraction=markers.min_depth_fraction,
        )
        self.radius_m = float(radius)
        self.intrinsics = intrinsics
        T = self.tracker.T_base_camera
        self._R, self._t = T[:3, :3].copy(), T[:3, 3].copy()
        self.fallbacks = 0  # markers placed by the r/√2 shift instead of the sphere fit

    def locate(self, rgb: np.ndarray, depth_m: np.ndarray) -> MarkerObservation:
        """Markers of one frame (see :meth:`MarkerTracker.track`), centres for spheres."""
        obs = self.tracker.track(rgb, depth_m)
        if self.radius_m <= 0.0 or not np.any(obs.valid):
            return obs
        points = obs.points_base_m.copy()
        for m in np.flatnonzero(obs.valid):
            surface = self._R.T @ (points[m] - self._t)  # camera frame [m]
            centre = self._fit_centre(int(m), rgb, depth_m, obs.pixels_uv[m], surface)
            if centre is None:
                self.fallbacks += 1
                ray = surface / np.linalg.norm(surface)
                centre = surface + self.radius_m * _MEDIAN_SURFACE_OFFSET * ray
            points[m] = self._R @ centre + self._t
        return dataclasses.replace(obs, points_base_m=points)

    def _fit_centre(
        self,
        m: int,
        rgb: np.ndarray,
        depth_m: np.ndarray,
        uv: np.ndarray,
        surface: np.ndarray,
    ) -> np.ndarray | None:
        """Centre (camera frame [m]) of the sphere of radius r through marker m's pixels."""
        K, r = self.intrinsics, self.radius_m
        # Window: 1.5 projected radii around the centroid, plus a margin for the centroid's
        # shift under partial occlusion.
        half = min(MAX_FIT_WINDOW_PX, int(math.ceil(1.5 * K.fx * r / surface[2])) + 2)
        ui, vi = int(round(float(uv[0]))), int(round(float(uv[1])))
        u0, v0 = max(0, ui - half), max(0, vi - half)
        u1, v1 = min(K.width_px, ui + half + 1), min(K.height_px, vi + half + 1)
        z = depth_m[v0:v1, u0:u1]
        own = self.tracker.colour_mask(m, rgb[v0:v1, u0:u1]) > 0
        own &= self.tracker.depth_ok(z)
        vs, us = np.nonzero(own)
        if vs.size < MIN_FIT_POINTS:
            return None
        zs = z[vs, us].astype(np.float64)
        P = np.empty((vs.size, 3))
        P[:, 0] = (us + u0 - K.cx) * zs / K.fx
        P[:, 1] = (vs + v0 - K.cy) * zs / K.fy
        P[:, 2] = zs
        start = surface + r * surface / np.linalg.norm(surface)
        c = start.copy()
        for _ in range(FIT_ITERATIONS):
            d = P - c
            n = np.linalg.norm(d, axis=1)
            if np.any(n < 1e-9):
                return None
            J = d / n[:, None]  # −∂(‖p − c‖ − r)/∂c
            step = np.linalg.solve(J.T @ J + 1e-12 * np.eye(3), J.T @ (n - r))
            c += step
            if float(step @ step) < FIT_STEP_TOL_M**2:
                break
        if not np.all(np.isfinite(c)) or np.linalg.norm(c - start) > r:
            return None  # not a sphere of this radius (a flat patch of the marker's colour)
        return c


# ---------------------------------------------------------------------------------- pipeline
class FramePipeline:
    """One frame → the configured feature vector (or the reason there is none).

    ``cfg``: the perception section (markers, image size, feature specs); ``T_world_base``
    (4×4): the robot base in the frame the frames' ``T_world_camera`` is given in;
    ``marker_radius_m`` [m] overrides ``cfg.markers.radius_m`` (one must be a number when
    markers are located: see :func:`resolve_marker_radius_m`); ``features``: a feature set
    built by the caller (a fixed number of points, another list of specs) instead of
    ``build_feature_set(cfg)``; ``segmenter`` overrides the config's (a fitted colour model,
    for example; only without ``features``). Runs on one thread, once per frame; never
    raises on frame contents. Raises ValueError at construction for a bad transform or a
    missing radius.
    """

    def __init__(
        self,
        cfg: PerceptionConfig,
        T_world_base: np.ndarray,
        *,
        marker_radius_m: float | None = None,
        features: FeatureSet | None = None,
        segmenter: Segmenter | None = None,
    ) -> None:
        T = np.asarray(T_world_base, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_world_base: must be a finite 4x4 matrix, got shape {T.shape}")
        if features is not None and segmenter is not None:
            raise ValueError("segmenter: give it to build_feature_set when passing features")
        self.cfg = cfg
        self.features: FeatureSet = (
            features if features is not None else build_feature_set(cfg, segmenter=segmenter)
        )
        r = cfg.markers.radius_m if marker_radius_m is None else marker_radius_m
        self.marker_radius_m: float | None = None if isinstance(r, str) else float(r)
        if self.features.needs_points and self.marker_radius_m is None:
            raise ValueError(
                "marker_radius_m: the point features need the marker radius (markers.radius_m "
                "is 'auto'; resolve it with resolve_marker_radius_m)"
            )
        self._T_base_world = np.linalg.inv(T)
        self._locator: MarkerLocator | None = None
        self._camera_key: tuple[tuple[float, ...], bytes] | None = None
        self.last_observation: MarkerObservation | None = None

    @property
    def dim(self) -> int:
        """Length of the feature vector when valid."""
        return self.features.dim

    def _locator_for(self, frame: Frame) -> MarkerLocator | str:
        """The locator for this frame's camera model (rebuilt only when it changes)."""
        if frame.intrinsics is None or frame.T_world_camera is None:
            return "the frame has no camera model (intrinsics, pose): point features need one"
        key = (tuple(frame.intrinsics), np.asarray(frame.T_world_camera).tobytes())
        if self._locator is None or key != self._camera_key:
            fx, fy, cx, cy = frame.intrinsics
            try:
                intr = CameraIntrinsics(fx, fy, cx, cy, self.cfg.width_px, self.cfg.height_px)
                T_base_camera = self._T_base_world @ np.asarray(frame.T_world_camera)
                self._locator = MarkerLocator(
                    self.cfg.markers, intr, T_base_camera, self.marker_radius_m
                )
            except ValueError as exc:
                self._locator = None
                return f"unusable camera model in the frame: {exc}"
            self._camera_key = key
        return self._locator

    def process(
        self, frame: Frame | None, *, points_base_m: np.ndarray | None = None
    ) -> FeatureResult:
        """The feature vector of ``frame`` (valid) or an invalid result with its reason.

        ``points_base_m`` (N, 3) [m], robot base frame: feedback points known without the
        camera (the simulated world's ground truth), used instead of locating the markers
        in the frame, all observed. ``frame`` may be None when no feature needs it (point
        features on given points).
        """
        fs = self.features
        points = valid = None
        obs = None
        if fs.needs_points:
            if points_base_m is not None:
                points = points_base_m
            elif frame is None:
                return FeatureResult.invalid("no camera frame: point features need one")
            elif frame.depth_m is None:
                return FeatureResult.invalid(
                    "the frame has no depth (RGB-only source): point features need RGB-D "
                    "frames to put the markers in 3-D"
                )
            else:
                locator = self._locator_for(frame)
                if isinstance(locator, str):
                    return FeatureResult.invalid(locator)
                obs = locator.locate(frame.rgb, frame.depth_m)
                self.last_observation = obs
                points, valid = obs.points_base_m, obs.valid
                if self.cfg.points.require_all and not obs.all_valid:
                    # A centroid or a surface variation of the visible subset is another
                    # feature: one marker of the sheet's four moves c by centimetres and
                    # makes σ of the other three exactly 0. The loop holds instead.
                    hidden = "; ".join(dict.fromkeys(r for r in obs.reasons if r))
                    return FeatureResult.invalid(f"not every marked point is visible ({hidden})")
        rgb = depth = None
        if frame is not None and fs.needs_image:
            rgb, depth = frame.rgb, frame.depth_m
        result = fs.extract(points=points, valid=valid, rgb=rgb, depth=depth)
        if not result.valid and obs is not None and not obs.all_valid:
            # Say which markers failed and why (the feature alone only knows "point k").
            why = list(dict.fromkeys(r for r in obs.reasons if r))
            return FeatureResult.invalid(f"{result.reason} ({'; '.join(why)})")
        return result
