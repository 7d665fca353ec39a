"""``rtdom perception``: camera frames in, one feature vector per frame out, over Zenoh.

The perception process of the deployment (DESIGN.md, "Processes and data flow"). It lives in
``rtdom.runtime`` because it wires perception (pure computation) to transport and to camera
devices, which ``rtdom.perception`` never imports.

Per frame, on the main thread:

1. take the **newest** frame from the source (:class:`ZenohFrameSource`: ``RgbdFrameMsg`` on
   ``rtdom/{robot}/camera/rgbd`` through a latest-value subscriber; :class:`CaptureFrameSource`:
   an OpenCV device or a recorded video, RGB only). Frames that were overwritten before the
   loop took them are counted as ``dropped``; the loop never works through a backlog;
2. point features: track the coloured markers (:class:`MarkerLocator`) to 3-D points in the
   **robot base frame** and compute the configured point features; image features: the
   shared image stage and HOW / HOG / colour histogram (:func:`~rtdom.perception.spec.build_feature_set`);
3. publish ``FeatureMsg(name=cfg.perception.name, values, valid, reason, seq, stamp_ns)`` on
   ``rtdom/{robot}/features/{name}``, where ``stamp_ns`` is the frame's **capture** stamp
   (``time.monotonic_ns()`` of the camera host), so the controller's staleness check measures
   the age of the picture, not of the computation.

A frame that cannot be used (empty, wrong size or dtype, all background, markers occluded or
without depth, a payload that does not decode) gives an *invalid* message whose reason says
why; nothing in a frame can crash the process or put a NaN on the wire.

Frame stamps are not trusted: a frame stamped more than ``MAX_STAMP_SKEW_NS`` in the future
of this host's ``time.monotonic_ns()`` (:func:`frame_stamp_reason`) is refused, published as
an invalid feature stamped with its arrival time, and never processed. A valid feature with
that stamp would read as fresh to the controller until the clock caught up with it (the
daemon refuses such a message too). The Zenoh source's decoder already refuses it
(:class:`~rtdom.transport.messages.RgbdFrameMsg`); the check in the loop covers every
source.

Frames: ``T_base_camera = inv(T_world_base) · T_world_camera``. The frame message carries
``T_world_camera``; ``T_world_base`` is the pure translation ``cfg.world.robot_base_pos_m``
(the simulated world builds the robot base with axes parallel to the world's, see
:mod:`rtdom.hal.scene`). A real camera driver calibrated against the robot base publishes
``T_world_camera = T_base_camera`` and leaves ``robot_base_pos_m`` at zero.

Markers: the simulated world's markers are spheres centred on the feedback points; the
tracker sees their surface, and :class:`MarkerLocator` fits a sphere of the marker radius to
find each centre. The radius is ``[perception.markers].radius_m``, or, when it is ``"auto"``
(the default), the simulated world's for ``[world].object`` (:func:`marker_radius_m`); set
it to 0 for flat markers on a real object.

SIGTERM / SIGINT stop the loop within one poll interval (0.1 s) and the process exits 0,
logging a one-line summary (frames, published, valid, invalid, dropped, decode errors).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np
import zenoh

from rtdom.config import Config, ConfigError, load
from rtdom.hal.config import WorldConfig
from rtdom.perception.base import FeatureResult
from rtdom.perception.config import MarkerConfig, PerceptionConfig
from rtdom.perception.markers import CameraIntrinsics, MarkerObservation, MarkerTracker
from rtdom.perception.segmentation import Segmenter
from rtdom.perception.spec import FeatureSet, build_feature_set
from rtdom.runtime.identity import (
    EXIT_CONFLICT,
    IdentityError,
    ProcessRole,
    claim,
    open_role_session,
)
from rtdom.runtime.signals import install_stop_signals
from rtdom.tasks.objects import object_spec
from rtdom.transport import keys
from rtdom.transport.auth import Role
from rtdom.transport.base import MessageError, TransportError
from rtdom.transport.messages import (
    MAX_FEATURE_DIM,
    MAX_STAMP_SKEW_NS,
    MAX_TEXT_LEN,
    FeatureMsg,
    RgbdFrameMsg,
    stamp_future_ns,
)
from rtdom.transport.session import LatestValue, MsgPublisher

__all__ = [
    "CaptureFrameSource",
    "Frame",
    "FramePipeline",
    "FrameSource",
    "MarkerLocator",
    "PerceptionStats",
    "ZenohFrameSource",
    "main",
    "marker_radius_m",
    "run_perception",
    "sim_marker_radius_m",
    "T_world_base_from_config",
]

_log = logging.getLogger("rtdom.perception")

#: Longest wait for a frame before the loop checks its stop conditions [s].
POLL_S = 0.1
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
#: The simulated world's marker spheres (rtdom.hal.scene): at least 8 mm, and 3 mm proud of
#: the object's flex radius [m].
SIM_MARKER_RADIUS_M = 0.008
SIM_MARKER_STANDOUT_M = 0.003
_EMPTY = np.empty(0, dtype=np.float64)
_EMPTY.setflags(write=False)


def sim_marker_radius_m(world: WorldConfig) -> float:
    """Radius [m] of the simulated world's marker spheres for ``world.object``.

    Mirrors :func:`rtdom.hal.scene.build_scene_xml` (``max(MARKER_RADIUS_M, flex radius +
    3 mm)``, so a marker stands out of a thick rod) without importing MuJoCo here;
    tests/perception/test_perception_sim_markers.py checks it against the compiled scene.
    """
    spec = object_spec(world.object, world.cloth_grid)
    return max(SIM_MARKER_RADIUS_M, spec.radius_m + SIM_MARKER_STANDOUT_M)


def marker_radius_m(cfg: Config) -> float:
    """``[perception.markers].radius_m`` [m], the simulated world's when it is ``"auto"``."""
    r = cfg.perception.markers.radius_m
    return sim_marker_radius_m(cfg.world) if r == "auto" else float(r)


def T_world_base_from_config(cfg: Config) -> np.ndarray:
    """T_world_base (4×4) of the robot base: the pure translation ``cfg.world.robot_base_pos_m``."""
    T = np.eye(4)
    T[:3, 3] = cfg.world.robot_base_pos_m
    return T


def frame_stamp_reason(stamp_ns: int, now_ns: int | None = None) -> str | None:
    """Why a frame stamped ``stamp_ns`` [ns] cannot be used (None if it can): a capture
    stamp more than ``MAX_STAMP_SKEW_NS`` in the future of ``now_ns`` (default: this host's
    ``time.monotonic_ns()``, the clock every rtdom process stamps with)."""
    ahead_ns = stamp_future_ns(stamp_ns, now_ns)
    if ahead_ns <= MAX_STAMP_SKEW_NS:
        return None
    return (
        f"camera frame stamped {ahead_ns / 1e6:.0f} ms in the future of this host's clock "
        f"(at most {MAX_STAMP_SKEW_NS / 1e6:g} ms): refused"
    )


def _clip(text: str) -> str:
    """A reason short enough for a message (MAX_TEXT_LEN characters)."""
    return text if len(text) <= MAX_TEXT_LEN else text[: MAX_TEXT_LEN - 1] + "…"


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


class FrameSource(Protocol):
    """Where frames come from. Used from the process's main thread only.

    :meth:`poll` waits at most ``timeout_s`` [s] and returns the newest frame not yet taken,
    a reason string when an arrival could not be turned into a frame (it is published as an
    invalid feature), or None when nothing arrived. ``dropped`` counts frames that were
    overwritten by newer ones before the loop took them; ``decode_errors`` arrivals that were
    not frames; ``finished`` is True when the source has ended (end of a video file, a
    device that stopped: then ``failed``), and ``end_reason`` says how.
    """

    kind: str
    dropped: int
    decode_errors: int

    @property
    def finished(self) -> bool: ...

    @property
    def failed(self) -> bool:
        """Whether the source ended by a fault (a device that stopped), not a normal end."""
        ...

    @property
    def end_reason(self) -> str: ...

    def poll(self, timeout_s: float) -> Frame | str | None: ...

    def close(self) -> None: ...


class ZenohFrameSource:
    """RGB-D frames (``RgbdFrameMsg``) on ``key`` through a latest-value subscriber."""

    kind = "zenoh"

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.key = key
        self._sub = LatestValue(session, key, RgbdFrameMsg)
        self._last_count = 0
        self.dropped = 0
        self.decode_errors = 0

    @property
    def finished(self) -> bool:
        return False  # a publisher may come back at any time

    @property
    def failed(self) -> bool:
        return False

    @property
    def end_reason(self) -> str:
        return ""

    @property
    def arrivals(self) -> int:
        """Payloads received so far, including dropped and undecodable ones."""
        return self._sub.arrivals

    def poll(self, timeout_s: float) -> Frame | str | None:
        if not self._sub.wait(timeout_s):  # woken by the subscriber's callback
            return None
        errors_before = self._sub.decode_errors
        got = self._sub.take()
        if got is None:
            if self._sub.decode_errors == errors_before:
                return None  # already taken (a wake-up raced with the previous take)
            self.decode_errors += self._sub.decode_errors - errors_before
            arrivals = self._sub.arrivals  # the bad payload and any newer one stored since
            self.dropped += max(0, arrivals - self._last_count - 1)
            self._last_count = arrivals
            return f"camera frame could not be decoded: {self._sub.last_error}"
        self.dropped += max(0, got.count - self._last_count - 1)
        self._last_count = got.count
        m = got.msg
        return Frame(m.rgb, m.depth_m, m.intrinsics, m.T_world_camera, m.stamp_ns, m.seq)

    def close(self) -> None:
        self._sub.close()


class CaptureFrameSource:
    """RGB frames from ``cv2.VideoCapture``: a device index (``opencv``) or a file (``video``).

    A reader thread calls ``read()`` (which blocks on a device at the camera's rate; a file is
    paced to ``rate_hz`` on an absolute monotonic schedule, without catch-up bursts) and keeps
    only the newest frame, converted to RGB, with its read time as the capture stamp. No
    depth and no camera model: point features are invalid with a reason, image features work.
    Raises OSError from the constructor when the device or file cannot be opened.
    """

    def __init__(
        self,
        kind: str,
        *,
        device: int = 0,
        path: str = "",
        loop: bool = False,
        rate_hz: float = 0.0,
        width_px: int = 640,
        height_px: int = 480,
    ) -> None:
        if kind not in ("opencv", "video"):
            raise ValueError(f"kind: must be 'opencv' or 'video' (got {kind!r})")
        self.kind = kind
        self._cap = cv2.VideoCapture(device) if kind == "opencv" else cv2.VideoCapture(path)
        what = f"camera device {device}" if kind == "opencv" else f"video file {path!r}"
        if not self._cap.isOpened():
            raise OSError(f"cannot open {what}")
        if kind == "opencv":
            # Ask for the configured size and the smallest driver queue (newest frame first).
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width_px)
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height_px)
            self._cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
            self._period_ns = 0
        else:
            fps = rate_hz if rate_hz > 0.0 else float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
            if not (math.isfinite(fps) and fps > 0.0):
                fps = 30.0
            self._period_ns = round(1e9 / fps)
        self._what = what
        self._loop = loop
        self._lock = threading.Lock()
        self._slot: tuple[np.ndarray, int, int] | None = None
        self._arrivals = 0
        self._last_count = 0
        self._ended = False
        self._end_reason = ""
        self._stop = threading.Event()
        self.arrived = threading.Event()
        self.dropped = 0
        self.decode_errors = 0
        self._thread = threading.Thread(target=self._reader, name=f"{kind}-reader", daemon=True)
        self._thread.start()

    @property
    def finished(self) -> bool:
        """True once the file has ended (not looping) or the device stopped delivering."""
        with self._lock:
            return self._ended and (self._slot is None or self._slot[2] == self._last_count)

    @property
    def failed(self) -> bool:
        """A device that stops delivering has failed; the end of a file is normal."""
        return self.kind == "opencv" and self.finished

    @property
    def end_reason(self) -> str:
        return self._end_reason

    def _reader(self) -> None:
        """Reader thread: read, convert, store the newest frame; pace a file."""
        next_ns = time.monotonic_ns()
        while not self._stop.is_set():
            ok, bgr = self._cap.read()
            if not ok or bgr is None:
                if self.kind == "video" and self._loop and self._arrivals > 0:
                    self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    continue
                self._end_reason = (
                    f"end of {self._what}"
                    if self.kind == "video"
                    else f"{self._what} stopped delivering frames"
                )
                with self._lock:
                    self._ended = True
                self.arrived.set()
                return
            stamp = time.monotonic_ns()
            if bgr.ndim == 3 and bgr.shape[2] == 3:
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            else:  # a grey or 4-channel device: hand it on, the pipeline reports the shape
                rgb = bgr
            with self._lock:
                self._arrivals += 1
                self._slot = (rgb, stamp, self._arrivals)
            self.arrived.set()
            if self._period_ns:
                next_ns += self._period_ns
                now = time.monotonic_ns()
                if next_ns < now - self._period_ns:
                    next_ns = now  # fell behind by more than a frame: skip, no burst
                self._stop.wait(max(0.0, (next_ns - now) * 1e-9))

    def poll(self, timeout_s: float) -> Frame | str | None:
        if not self.arrived.wait(timeout_s):
            return None
        self.arrived.clear()
        with self._lock:
            slot = self._slot
        if slot is None or slot[2] == self._last_count:
            return None
        rgb, stamp, count = slot
        self.dropped += max(0, count - self._last_count - 1)
        self._last_count = count
        return Frame(rgb, None, None, None, stamp, count)

    def close(self) -> None:
        """Stop the reader thread and release the device or file (idempotent)."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._cap.release()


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
    marker-coloured pixels with a valid depth in a window around the tracked centroid are
    back-projected to camera-frame points p_i, and Gauss–Newton minimises
    Σ (‖p_i − c‖ − r)² over the centre c, starting from the surface point moved r along its
    ray. Any visible part of a sphere determines its centre, so partial occlusion does not
    bias it (simulated world: ≤ 0.1 mm cloth, ≤ 0.2 mm towel). With fewer than
    ``MIN_FIT_POINTS`` pixels, or a fit that does not converge near the start, the surface
    point moves r/√2 along its ray instead (the median depth of a fully visible sphere lies
    r/√2 in front of its centre). ``radius_m`` = 0 (flat markers) keeps the tracker's points.
    The ``radius_m`` argument overrides ``markers.radius_m``; one of them must be a number
    (``"auto"`` is resolved by :func:`marker_radius_m`).

    Built when the camera model changes; :meth:`locate` once per frame on the perception
    thread (≈ 0.1 ms per marker for the fit).
    """

    def __init__(
        self,
        markers: MarkerConfig,
        intrinsics: CameraIntrinsics,
        T_base_camera: np.ndarray,
        radius_m: float | None = None,
    ) -> None:
        radius = markers.radius_m if radius_m is None else radius_m
        if isinstance(radius, str) or not (0.0 <= radius <= 0.1):
            raise ValueError(
                f"radius_m: need the marker radius in [0, 0.1] m (got {radius!r}); "
                "markers.radius_m = 'auto' is resolved by marker_radius_m(cfg)"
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
        cols = np.asarray(markers.colours_rgb, dtype=np.int16)
        self._lo = np.clip(cols - markers.tolerance, 0, 255).astype(np.uint8)
        self._hi = np.clip(cols + markers.tolerance, 0, 255).astype(np.uint8)
        self._depth_min, self._depth_max = markers.depth_min_m, markers.depth_max_m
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
        own = cv2.inRange(rgb[v0:v1, u0:u1], self._lo[m], self._hi[m]) > 0
        own &= np.isfinite(z) & (z >= self._depth_min) & (z <= self._depth_max)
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

    ``cfg``: the perception section; ``T_world_base`` (4×4): the robot base in the frame the
    frames' ``T_world_camera`` is given in; ``marker_radius_m`` [m] overrides
    ``cfg.markers.radius_m`` (one must be a number when there are point features: see
    :func:`marker_radius_m`); ``segmenter`` overrides the config's (a fitted colour model,
    for example). Runs on the perception thread, once per frame; never raises on frame
    contents. Raises ValueError at construction for a bad transform or a missing radius.
    """

    def __init__(
        self,
        cfg: PerceptionConfig,
        T_world_base: np.ndarray,
        *,
        marker_radius_m: float | None = None,
        segmenter: Segmenter | None = None,
    ) -> None:
        T = np.asarray(T_world_base, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_world_base: must be a finite 4x4 matrix, got shape {T.shape}")
        self.cfg = cfg
        self.features: FeatureSet = build_feature_set(cfg, segmenter=segmenter)
        r = cfg.markers.radius_m if marker_radius_m is None else marker_radius_m
        self.marker_radius_m: float | None = None if isinstance(r, str) else float(r)
        if self.features.needs_points and self.marker_radius_m is None:
            raise ValueError(
                "marker_radius_m: the point features need the marker radius (markers.radius_m "
                "is 'auto'; resolve it with marker_radius_m(cfg))"
            )
        self._T_base_world = np.linalg.inv(T)
        self._locator: MarkerLocator | None = None
        self._camera_key: tuple[tuple[float, ...], bytes] | None = None
        self.last_observation: MarkerObservation | None = None

    @property
    def dim(self) -> int:
        """Length of the published vector when valid."""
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

    def process(self, frame: Frame) -> FeatureResult:
        """The feature vector of ``frame`` (valid) or an invalid result with its reason."""
        fs = self.features
        points = valid = None
        obs = None
        if fs.needs_points:
            if frame.depth_m is None:
                return FeatureResult.invalid(
                    "the frame has no depth (RGB-only source): point features need RGB-D "
                    "frames to put the markers in 3-D"
                )
            locator = self._locator_for(frame)
            if isinstance(locator, str):
                return FeatureResult.invalid(locator)
            obs = locator.locate(frame.rgb, frame.depth_m)
            self.last_observation = obs
            points, valid = obs.points_base_m, obs.valid
        result = fs.extract(
            points=points,
            valid=valid,
            rgb=frame.rgb if fs.needs_image else None,
            depth=frame.depth_m if fs.needs_image else None,
        )
        if not result.valid and obs is not None and not obs.all_valid:
            # Say which markers failed and why (the feature alone only knows "point k").
            why = list(dict.fromkeys(r for r in obs.reasons if r))
            return FeatureResult.invalid(f"{result.reason} ({'; '.join(why)})")
        return result


# ---------------------------------------------------------------------------------- process
@dataclass
class PerceptionStats:
    """Counters of one run (the exit summary); all counts since start."""

    frames: int = 0  # frames processed
    published: int = 0  # feature messages put
    valid: int = 0
    invalid: int = 0
    dropped: int = 0  # frames overwritten before the loop took them
    decode_errors: int = 0  # arrivals that were not frames
    publish_errors: int = 0  # puts that failed
    errors: int = 0  # frames whose processing raised (a bug; the frame is reported invalid)

    def summary(self, kind: str) -> str:
        return (
            f"perception summary: source={kind} frames={self.frames} "
            f"published={self.published} valid={self.valid} invalid={self.invalid} "
            f"dropped={self.dropped} decode_errors={self.decode_errors} "
            f"publish_errors={self.publish_errors} errors={self.errors}"
        )


def _make_source(cfg: Config, session: zenoh.Session) -> FrameSource:
    src = cfg.perception.source
    if src.kind in ("zenoh", "sim"):
        return ZenohFrameSource(session, keys.camera_rgbd(cfg.robot))
    return CaptureFrameSource(
        src.kind,
        device=src.device,
        path=src.path,
        loop=src.loop,
        rate_hz=src.rate_hz,
        width_px=cfg.perception.width_px,
        height_px=cfg.perception.height_px,
    )


class _Publisher:
    """Builds and puts one FeatureMsg per frame, counting in ``stats``."""

    def __init__(self, pub: MsgPublisher, name: str, stats: PerceptionStats) -> None:
        self._pub = pub
        self._name = name
        self._stats = stats
        self._seq = 0
        self._last_valid = True
        self._last_reason = ""

    def publish(self, result: FeatureResult, stamp_ns: int) -> None:
        self._seq += 1
        st = self._stats
        try:
            if result.valid and result.values is not None:
                msg = FeatureMsg(self._name, result.values, True, "", self._seq, stamp_ns)
            else:
                reason = _clip(result.reason or "invalid input")
                msg = FeatureMsg(self._name, _EMPTY, False, reason, self._seq, stamp_ns)
        except MessageError as exc:  # e.g. a stamp outside int64: say so instead of stopping
            msg = FeatureMsg(
                self._name, _EMPTY, False, _clip(f"unpublishable result: {exc}"), self._seq, 0
            )
        if msg.valid:
            st.valid += 1
        else:
            st.invalid += 1
        if msg.valid != self._last_valid or (not msg.valid and msg.reason != self._last_reason):
            # Log transitions (and a changed reason), not every frame: one line per episode.
            if msg.valid:
                _log.info("features valid again (frame %d)", self._seq)
            else:
                _log.info("features invalid (frame %d): %s", self._seq, msg.reason)
            self._last_valid, self._last_reason = msg.valid, msg.reason
        if self._pub.put(msg):
            st.published += 1
        else:
            st.publish_errors += 1
            if st.publish_errors == 1 or st.publish_errors % 100 == 0:
                _log.warning(
                    "feature publish failed (%d so far): %s",
                    st.publish_errors,
                    self._pub.last_error,
                )


def run_perception(
    cfg: Config, *, seconds: float | None = None, stop_event: threading.Event | None = None
) -> int:
    """Run the perception process until stopped; returns the exit status.

    Stops on ``stop_event``, SIGTERM / SIGINT (handlers are installed when called from the
    main thread, and restored on return), after ``seconds`` [s] of wall time when given, or
    at the end of a non-looping video. Exit status 0 after a stop; 1 when the Zenoh session
    or the frame source cannot be opened, or a camera device stops delivering; 2 when the
    robot already has a perception process on this host (all logged, one line).
    Raises ValueError (before anything starts) when ``seconds`` is not positive or the
    composed feature vector is longer than a feature message carries. Runs the loop on the
    calling thread.
    """
    if seconds is not None and not (seconds > 0.0 and math.isfinite(seconds)):
        raise ValueError(f"seconds: must be a positive number of seconds (got {seconds!r})")
    stop = stop_event if stop_event is not None else threading.Event()
    pcfg = cfg.perception
    cv2.setNumThreads(pcfg.cv_threads)
    pipeline = FramePipeline(
        pcfg, T_world_base_from_config(cfg), marker_radius_m=marker_radius_m(cfg)
    )
    if pipeline.dim > MAX_FEATURE_DIM:
        raise ValueError(
            f"perception.features: the composed vector has {pipeline.dim} values, more than a "
            f"feature message carries ({MAX_FEATURE_DIM})"
        )
    stats = PerceptionStats()

    restore_signals = install_stop_signals(stop, "perception")

    session = None
    source: FrameSource | None = None
    try:
        place = claim(cfg, ProcessRole.PERCEPTION)  # one per robot (rtdom.runtime.identity)
    except IdentityError as exc:
        _log.error("perception: %s", exc)
        return EXIT_CONFLICT
    try:
        try:
            session = open_role_session(cfg, Role.PERCEPTION)
        except TransportError as exc:
            _log.error("perception: %s", exc)
            return 1
        key = keys.features(pcfg.name, cfg.robot)
        try:
            source = _make_source(cfg, session)
        except OSError as exc:
            _log.error("perception: %s", exc)
            return 1
        publisher = _Publisher(MsgPublisher(session, key), pcfg.name, stats)
        _log.info(
            "perception: source=%s features=%s (dim %d, marker radius %.4g m) -> %s",
            pcfg.source.kind,
            ",".join(pcfg.features),
            pipeline.dim,
            pipeline.marker_radius_m or 0.0,
            key,
        )
        end_ns = None if seconds is None else time.monotonic_ns() + round(seconds * 1e9)
        stall_ns = round(pcfg.source.stall_warn_s * 1e9)
        last_frame_ns = last_warn_ns = time.monotonic_ns()
        while not stop.is_set():
            now = time.monotonic_ns()
            if end_ns is not None and now >= end_ns:
                break
            if source.finished:
                if source.failed:  # a camera that stops is a fault: exit 1 so it is restarted
                    _log.error("perception: %s", source.end_reason)
                    return 1
                _log.info("perception: %s", source.end_reason)
                break
            timeout = POLL_S if end_ns is None else min(POLL_S, max(0.0, (end_ns - now) * 1e-9))
            item = source.poll(timeout)
            if item is None:
                now = time.monotonic_ns()
                if now - last_frame_ns >= stall_ns and now - last_warn_ns >= stall_ns:
                    _log.warning(
                        "perception: no camera frame for %.1f s (source %s)",
                        (now - last_frame_ns) * 1e-9,
                        pcfg.source.kind,
                    )
                    last_warn_ns = now
                continue
            last_frame_ns = time.monotonic_ns()
            if isinstance(item, str):  # an arrival that is not a frame: say so, no stamp of its own
                stats.decode_errors = source.decode_errors
                publisher.publish(FeatureResult.invalid(item), last_frame_ns)
                continue
            stats.frames += 1
            future = frame_stamp_reason(item.stamp_ns, last_frame_ns)
            if future is not None:  # not processed: no valid feature may carry this stamp
                publisher.publish(FeatureResult.invalid(future), last_frame_ns)
                continue
            try:
                result = pipeline.process(item)
            except Exception as exc:  # a bug in an extractor must not stop the camera loop
                stats.errors += 1
                if stats.errors == 1 or stats.errors % 100 == 0:
                    _log.exception(
                        "perception: processing a frame failed (%d so far)", stats.errors
                    )
                result = FeatureResult.invalid(f"internal error in feature extraction: {exc!r}")
            publisher.publish(result, item.stamp_ns)
        return 0
    finally:
        if source is not None:
            stats.dropped = source.dropped
            stats.decode_errors = source.decode_errors
            source.close()
        if session is not None:
            session.close()
        place.release()
        restore_signals()
        _log.info(stats.summary(pcfg.source.kind))


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m rtdom.runtime.perception_process [--config FILE] [--seconds S]``.

    Loads and validates the config (a bad one: one line on stderr, exit 2), logs to stderr
    at INFO, and runs :func:`run_perception`.
    """
    p = argparse.ArgumentParser(
        prog="rtdom perception",
        description="Camera frames in, feature vectors out over Zenoh (the perception process).",
    )
    p.add_argument("--config", help="TOML config (default: embedded simulated world)")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long [s]")
    args = p.parse_args(list(argv) if argv is not None else None)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(message)s")
    try:
        cfg = load(args.config)
    except ConfigError as exc:
        print(f"rtdom: config error: {exc}", file=sys.stderr)
        return 2
    try:
        return run_perception(cfg, seconds=args.seconds)
    except ValueError as exc:
        print(f"rtdom perception: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
