"""``rtdom perception``: camera frames in, one feature vector per frame out, over Zenoh.

The perception process of the deployment (DESIGN.md, "Processes and data flow"). It lives in
``rtdom.runtime`` because it wires perception (pure computation) to transport and to camera
devices, which ``rtdom.perception`` never imports.

Per frame, on the main thread:

1. take the **newest** frame from the source (:class:`ZenohFrameSource`: ``RgbdFrameMsg`` on
   ``rtdom/{robot}/camera/rgbd`` through a latest-value subscriber;
   :class:`~rtdom.runtime.capture_source.CaptureFrameSource`: an OpenCV device or a recorded
   video, RGB only; :class:`GroundTruthMarkerSource`: no camera, the simulated world's
   ground-truth marker positions as :class:`MarkerPoints`). Frames that were overwritten before the loop took them are counted as
   ``dropped``; the loop never works through a backlog;
2. turn it into the configured feature vector with
   :class:`~rtdom.perception.pipeline.FramePipeline` (markers to 3-D points in the **robot
   base frame** and the point features; the image stage and HOW / HOG / colour histogram),
   the same pipeline lockstep and DAgger training run;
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

Frames: the frame message carries ``T_world_camera``; ``T_world_base`` is the pure
translation ``cfg.world.robot_base_pos_m`` (the simulated world builds the robot base with
axes parallel to the world's, see :mod:`rtdom.hal.scene`). A real camera driver calibrated
against the robot base publishes ``T_world_camera = T_base_camera`` and leaves
``robot_base_pos_m`` at zero.

Markers: the pipeline fits spheres of ``[perception.markers].radius_m`` to the simulated
world's spherical markers; when it is ``"auto"`` (the default) this process gives it the
simulated world's radius for ``[world].object`` (:func:`marker_radius_m`); set it to 0 for
flat markers on a real object.

SIGTERM / SIGINT stop the loop within one poll interval (0.1 s) and the process exits 0,
logging a one-line summary (frames, published, valid, invalid, dropped, decode errors).
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np
import zenoh

from rtdom.config import Config, ConfigError, load
from rtdom.perception.base import FeatureResult
from rtdom.perception.pipeline import Frame, FramePipeline, resolve_marker_radius_m
from rtdom.runtime.capture_source import CaptureFrameSource
from rtdom.runtime.identity import (
    EXIT_CONFLICT,
    IdentityError,
    ProcessRole,
    claim,
    open_role_session,
)
from rtdom.runtime.signals import install_stop_signals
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
from rtdom.world.objects import sim_marker_radius_m

__all__ = [
    "FrameSource",
    "GroundTruthMarkerSource",
    "MarkerPoints",
    "PerceptionStats",
    "ZenohFrameSource",
    "main",
    "marker_radius_m",
    "run_perception",
    "T_world_base_from_config",
]

_log = logging.getLogger("rtdom.perception")

#: Longest wait for a frame before the loop checks its stop conditions [s].
POLL_S = 0.1
_EMPTY = np.empty(0, dtype=np.float64)
_EMPTY.setflags(write=False)


def marker_radius_m(cfg: Config) -> float:
    """``[perception.markers].radius_m`` [m], or the simulated world's marker radius for
    ``[world].object`` (:func:`rtdom.world.objects.sim_marker_radius_m`) when it is ``"auto"``.
    Raises ValueError naming the field when it is not a radius."""
    world_r = sim_marker_radius_m(cfg.world)
    return resolve_marker_radius_m(cfg.perception.markers.radius_m, world_r)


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

    def poll(self, timeout_s: float) -> Frame | MarkerPoints | str | None: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class MarkerPoints:
    """The feedback points of one capture instant, known without a camera: ``points_base_m``
    (N, 3) [m] in the robot base frame, ``stamp_ns`` the capture stamp (the physics state's
    ``time.monotonic_ns()``), ``seq`` the publisher's counter."""

    points_base_m: np.ndarray
    stamp_ns: int
    seq: int


class _LatestSource:
    """A source on one Zenoh key through a latest-value subscriber (the two Zenoh sources
    below): waits for the newest message, counts the ones overwritten before it was taken
    (``dropped``) and the payloads that did not decode (``decode_errors``). Never finishes:
    a publisher may come back at any time."""

    kind = "zenoh"
    #: What the messages are, for the decode-error reason ("camera frame", …).
    what = "message"

    def __init__(self, session: zenoh.Session, key: str, msg_type: type[Any]) -> None:
        self.key = key
        self._sub: LatestValue[Any] = LatestValue(session, key, msg_type)
        self._last_count = 0
        self.dropped = 0
        self.decode_errors = 0

    @property
    def finished(self) -> bool:
        return False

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

    def _take(self, timeout_s: float) -> Any | str | None:
        """The newest message, a reason string for a payload that did not decode, or None."""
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
            return f"{self.what} could not be decoded: {self._sub.last_error}"
        self.dropped += max(0, got.count - self._last_count - 1)
        self._last_count = got.count
        return got.msg

    def close(self) -> None:
        self._sub.close()


class GroundTruthMarkerSource(_LatestSource):
    """``[perception.source] kind = "markers"``: the simulated world's ground-truth marker
    positions (``FeatureMsg`` ``gt_markers`` on ``key``: N markers → 3N values [m], robot
    base frame, the world's marker order) instead of camera frames.

    What it is for: measuring the loop with features that arrive at the camera rate on a
    machine that cannot render the simulated camera at that rate (the simulated world's
    physics thread publishes these at 30 Hz of simulated time whatever the renderer does).
    Point features work; image features are invalid (there is no image). Not a sensor: a
    robot has no ground truth.
    """

    kind = "markers"
    what = "ground-truth markers"

    def __init__(self, session: zenoh.Session, key: str) -> None:
        super().__init__(session, key, FeatureMsg)

    def poll(self, timeout_s: float) -> Frame | MarkerPoints | str | None:
        m = self._take(timeout_s)
        if m is None or isinstance(m, str):
            return m
        if not m.valid:
            return f"the simulated world's markers are invalid: {m.reason}"
        if m.values.size == 0 or m.values.size % 3:
            return f"ground-truth markers: {m.values.size} values is not 3 per marker"
        return MarkerPoints(m.values.reshape(-1, 3), m.stamp_ns, m.seq)


class ZenohFrameSource(_LatestSource):
    """RGB-D frames (``RgbdFrameMsg``) on ``key`` through a latest-value subscriber."""

    what = "camera frame"

    def __init__(self, session: zenoh.Session, key: str) -> None:
        super().__init__(session, key, RgbdFrameMsg)

    def poll(self, timeout_s: float) -> Frame | MarkerPoints | str | None:
        m = self._take(timeout_s)
        if m is None or isinstance(m, str):
            return m
        return Frame(m.rgb, m.depth_m, m.intrinsics, m.T_world_camera, m.stamp_ns, m.seq)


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
    if src.kind == "markers":
        return GroundTruthMarkerSource(session, keys.features(keys.GROUND_TRUTH_FEATURE, cfg.robot))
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
    Raises ValueError (before anything starts) when ``seconds`` is not positive, the
    composed feature vector is longer than a feature message carries, or the ``markers``
    source is given features that need an image. Runs the loop on the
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
    if pcfg.source.kind == "markers" and pipeline.features.needs_image:
        raise ValueError(
            f"perception.features: {list(pcfg.features)} need camera images, which the "
            "'markers' source (the world's ground-truth markers, no camera) does not give; "
            "use point features (centroid, distance, points) or a camera source"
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
                if isinstance(item, MarkerPoints):
                    result = pipeline.process(None, points_base_m=item.points_base_m)
                else:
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
