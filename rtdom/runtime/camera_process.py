"""``rtdom camera``: a RealSense D4xx (or a recorded ``.bag``) as the deployment's camera.

The process takes the simulated world's place as the source of camera frames (DESIGN.md,
"Processes and data flow"): it publishes the same :class:`~rtdom.transport.messages.RgbdFrameMsg`
on the same key, ``rtdom/{robot}/camera/rgbd``, through the same shared-memory publisher, so
the perception process (``[perception.source] kind = "zenoh"``) and everything downstream run
unchanged. Per frame, on the main thread: wait for the next frame set from the *pipeline*
(:class:`Pipeline`), stamp it, put it.

What is published
    ``rgb`` (H, W, 3) uint8 and ``depth_m`` (H, W) float32 [m], depth aligned to the colour
    image (``rs.align(rs.stream.color)``) and scaled by the device's depth scale, 0 where the
    sensor has no depth; ``intrinsics`` (fx, fy, cx, cy) [px] of the colour stream's profile,
    read from the device each time it is opened (after alignment they are the depth's too).

Frames
    ``T_world_camera = T_world_base · T_base_camera``. ``T_base_camera`` is the calibrated
    pose ``[camera].position_base_m`` / ``quat_base_wxyz``; ``T_world_base`` is the pure
    translation ``[world].robot_base_pos_m`` that the perception process undoes
    (:func:`~rtdom.runtime.perception_process.T_world_base_from_config`). Perception computes
    ``T_base_world · T_world_camera = T_base_camera`` whatever ``robot_base_pos_m`` is, so a
    config shared with the simulated world gives marker positions in the base frame too.

Capture stamp
    ``time.monotonic_ns()`` when ``wait_for_frames`` returns, not the device timestamp.
    rtdom's staleness checks compare stamps with ``time.monotonic_ns()`` of the hosts'
    processes; the RealSense timestamp is in the device's clock or, with the global time
    domain, mapped to the system (wall) clock, which steps under NTP, and a ``.bag`` carries
    the time of the recording. The arrival stamp is late by the exposure readout, USB
    transfer and alignment (a few ms): the frame reads as slightly older than it is, the
    safe side of a staleness check.

Who it is on Zenoh
    The process opens its session as the deployment's ``sim`` user
    (:class:`~rtdom.transport.auth.Role` ``SIM``), the one user whose frames perception's
    access control accepts. A separate ``camera`` user would be narrower (the sim user may
    also put the ``gt_markers`` feature) but would add a line to every deployment's users
    file: files made before it would be refused until re-made with ``rtdom credentials init
    --force`` on every robot PC. The camera takes the simulated world's job, and a cell runs
    one or the other; the process lock is its own (``camera``), so ``rtdom camera`` and
    ``rtdom sim`` can be told apart in a conflict message.

Unplug and reconnect
    When ``wait_for_frames`` gets nothing within ``[camera].frame_timeout_s`` or the device
    is removed (pyrealsense2 raises ``RuntimeError`` for both), the process logs one line,
    closes the pipeline and tries to reopen it every ``[camera].retry_s``; the attempts are
    not logged one by one. Frames stop meanwhile, so perception warns that it has none and
    the controller's staleness check holds the arms. When frames arrive again, one line says
    so and how long the outage lasted. A camera absent at start is the same outage.

Playback
    ``[camera].bag_path`` plays a recording through pyrealsense2's playback device, in real
    time, with the streams it holds (colour is converted to RGB when recorded as BGR); at its
    end it starts over (``bag_repeat``) or the process exits 0. librealsense 2.59's recorder
    writes ``.db3`` (rosbag2) files; tests/runtime/test_camera_process.py records one from a
    software device and plays it through this module with pyrealsense2 2.59.1.

pyrealsense2 is an optional extra (``pip install 'rtdom[realsense]'``), imported only when a
:class:`RealSensePipeline` is made; without it the process exits 1 with one line saying so.
Tests use :class:`StandInPipeline`, the only stand-in: synthetic RGB-D frames (a cloth with
coloured markers) that can be unplugged and plugged back.

SIGTERM / SIGINT stop the loop within one frame timeout and the process exits 0, logging a
one-line summary.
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
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from rtdom.config import Config, ConfigError, load
from rtdom.runtime.identity import (
    EXIT_CONFLICT,
    IdentityError,
    ProcessRole,
    claim,
    open_role_session,
)
from rtdom.runtime.perception_process import T_world_base_from_config
from rtdom.runtime.proc_config import CameraConfig
from rtdom.runtime.signals import install_stop_signals
from rtdom.transport import keys
from rtdom.transport.auth import Role
from rtdom.transport.base import MessageError, TransportError
from rtdom.transport.messages import RgbdFrameMsg
from rtdom.transport.session import FramePublisher

__all__ = [
    "CameraFrame",
    "CameraStats",
    "Pipeline",
    "PipelineEnded",
    "PipelineError",
    "RealSensePipeline",
    "StandInPipeline",
    "T_base_camera_from_config",
    "main",
    "run_camera",
]

_log = logging.getLogger("rtdom.camera")

INSTALL_HINT = "pyrealsense2 is not installed (the realsense extra): pip install 'rtdom[realsense]'"


class PipelineError(RuntimeError):
    """The camera cannot be opened or gave no frame in time (absent, unplugged, busy)."""


class PipelineEnded(PipelineError):
    """A recording reached its end (and does not repeat): no more frames will come."""


@dataclass(frozen=True)
class CameraFrame:
    """One frame set: ``rgb`` (H, W, 3) uint8, ``depth_m`` (H, W) float32 [m] aligned to the
    colour image (0 = no depth), colour ``intrinsics`` (fx, fy, cx, cy) [px]."""

    rgb: np.ndarray
    depth_m: np.ndarray
    intrinsics: tuple[float, float, float, float]


class Pipeline(Protocol):
    """The device pipeline the camera loop runs over (shaped after ``rs.pipeline``).

    ``start`` opens the device and starts streaming; ``wait_for_frames`` blocks up to
    ``timeout_s`` [s] for the next frame set; ``stop`` closes it (safe to call when not
    started). ``start`` and ``wait_for_frames`` raise :class:`PipelineError` when there is
    no camera or no frame; all three run on the camera loop's thread.
    """

    def start(self) -> None: ...

    def wait_for_frames(self, timeout_s: float) -> CameraFrame: ...

    def stop(self) -> None: ...


def _rs_module() -> Any:
    """``pyrealsense2``, or PipelineError with one line when the extra is missing or broken."""
    try:
        import pyrealsense2 as rs  # the optional extra: only a real camera needs it
    except ModuleNotFoundError:
        raise PipelineError(INSTALL_HINT) from None
    except ImportError as exc:  # installed, but a library it links is missing (libusb)
        raise PipelineError(f"pyrealsense2 is installed but does not import: {exc}") from None
    return rs


class RealSensePipeline:
    """A RealSense D4xx, or a ``.bag`` recording, through ``pyrealsense2``.

    Streams colour (RGB8) and depth (Z16) at ``width_px`` × ``height_px`` and ``fps`` from the
    device with ``serial`` (empty: the first one), or the streams of ``bag_path``. Every
    ``RuntimeError`` of pyrealsense2 (no device, frame timeout, device removed) becomes a
    :class:`PipelineError`. Raises PipelineError at construction when pyrealsense2 is missing.
    """

    def __init__(self, cfg: CameraConfig) -> None:
        self._rs = _rs_module()
        self._cfg = cfg
        self._pipe: Any = None
        self._align: Any = None
        self._playback: Any = None
        self._depth_scale_m = 0.0
        self._bgr = False

    def start(self) -> None:
        rs, cfg = self._rs, self._cfg
        rs_cfg = rs.config()
        if cfg.bag_path:
            rs_cfg.enable_device_from_file(cfg.bag_path, repeat_playback=cfg.bag_repeat)
            rs_cfg.enable_stream(rs.stream.color)  # as recorded: size, format and rate
            rs_cfg.enable_stream(rs.stream.depth)
        else:
            if cfg.serial:
                rs_cfg.enable_device(cfg.serial)
            w, h, fps = cfg.width_px, cfg.height_px, cfg.fps
            rs_cfg.enable_stream(rs.stream.color, w, h, rs.format.rgb8, fps)
            rs_cfg.enable_stream(rs.stream.depth, w, h, rs.format.z16, fps)
        pipe = rs.pipeline()
        try:
            profile = pipe.start(rs_cfg)
            device = profile.get_device()
            self._depth_scale_m = float(device.first_depth_sensor().get_depth_scale())
            colour = profile.get_stream(rs.stream.color)
            self._bgr = colour.format() == rs.format.bgr8
            self._playback = None
            if cfg.bag_path:
                self._playback = device.as_playback()
                self._playback.set_real_time(True)  # frames at the recorded rate, not a burst
        except RuntimeError as exc:
            raise PipelineError(str(exc)) from None
        self._pipe = pipe
        self._align = rs.align(rs.stream.color)

    def wait_for_frames(self, timeout_s: float) -> CameraFrame:
        rs = self._rs
        if self._pipe is None:
            raise PipelineError("the camera is not started")
        try:
            frames = self._pipe.wait_for_frames(max(1, round(timeout_s * 1000)))
            aligned = self._align.process(frames)
            colour = aligned.get_color_frame()
            depth = aligned.get_depth_frame()
            if not colour or not depth:
                raise PipelineError("frame set without colour or depth")
            intr = colour.profile.as_video_stream_profile().get_intrinsics()
            rgb = np.asanyarray(colour.get_data())
            depth_m = np.asanyarray(depth.get_data()).astype(np.float32) * self._depth_scale_m
        except RuntimeError as exc:
            pb = self._playback
            if pb is not None and pb.current_status() == rs.playback_status.stopped:
                raise PipelineEnded(f"end of {self._cfg.bag_path}") from None
            raise PipelineError(str(exc)) from None
        if self._bgr:
            rgb = rgb[:, :, ::-1]
        return CameraFrame(
            np.ascontiguousarray(rgb), depth_m, (intr.fx, intr.fy, intr.ppx, intr.ppy)
        )

    def stop(self) -> None:
        pipe, self._pipe, self._playback = self._pipe, None, None
        if pipe is not None:
            try:
                pipe.stop()
            except RuntimeError as exc:  # an unplugged device may refuse; it is closed anyway
                _log.debug("camera: stopping the pipeline: %s", exc)


class StandInPipeline:
    """Stand-in for the device pipeline (tests, and a camera-less dry run of the process).

    Delivers ``frame`` at ``fps`` until :meth:`unplug` (from the start unless
    ``plugged_in`` is False); then ``wait_for_frames`` waits its
    timeout and raises PipelineError with pyrealsense2's words ("Frame didn't arrive within
    ..."), and ``start`` raises as for an absent device, until :meth:`plug_in`. Counts
    ``starts`` (successful) and ``failed_starts``. Thread-safe: a test unplugs from its own
    thread while the camera loop runs.
    """

    def __init__(self, frame: CameraFrame, *, fps: float = 30.0, plugged_in: bool = True) -> None:
        self.frame = frame
        self.period_s = 1.0 / fps
        self.starts = 0
        self.failed_starts = 0
        self._present = threading.Event()
        if plugged_in:
            self._present.set()
        self._running = False
        self._next_s = 0.0

    def unplug(self) -> None:
        self._present.clear()

    def plug_in(self) -> None:
        self._present.set()

    def start(self) -> None:
        if not self._present.is_set():
            self.failed_starts += 1
            raise PipelineError("No device connected")
        self.starts += 1
        self._running = True
        self._next_s = time.monotonic()

    def wait_for_frames(self, timeout_s: float) -> CameraFrame:
        if not self._running:
            raise PipelineError("wait_for_frames cannot be called before start()")
        now = time.monotonic()
        wait = max(0.0, self._next_s - now)
        if wait > timeout_s or not self._present.is_set():
            time.sleep(timeout_s)
            raise PipelineError(f"Frame didn't arrive within {round(timeout_s * 1000)}")
        time.sleep(wait)
        if not self._present.is_set():  # unplugged during the wait
            raise PipelineError(f"Frame didn't arrive within {round(timeout_s * 1000)}")
        self._next_s = max(self._next_s + self.period_s, time.monotonic())
        return self.frame

    def stop(self) -> None:
        self._running = False


def T_base_camera_from_config(cam: CameraConfig) -> np.ndarray:
    """T_base_camera (4×4) from ``[camera].position_base_m`` [m] and ``quat_base_wxyz``
    (normalised here; the config accepts a norm within 1e-3 of 1)."""
    w, x, y, z = np.asarray(cam.quat_base_wxyz, dtype=np.float64) / math.sqrt(
        sum(q * q for q in cam.quat_base_wxyz)
    )
    T = np.eye(4)
    T[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    T[:3, 3] = cam.position_base_m
    return T


@dataclass
class CameraStats:
    """Counts of one run of the camera process."""

    frames: int = 0  # frame sets from the pipeline
    published: int = 0
    publish_errors: int = 0
    bad_frames: int = 0  # refused by the message's checks (size, depth range)
    outages: int = 0  # times the camera was lost (or absent at start)
    reopen_attempts: int = 0  # failed attempts to open it

    def summary(self) -> str:
        return (
            f"camera: {self.frames} frames, {self.published} published, "
            f"{self.publish_errors} publish errors, {self.bad_frames} refused, "
            f"{self.outages} outages, {self.reopen_attempts} failed reopen attempts"
        )


class _Outage:
    """The lost-camera state: one line when it starts, one when frames resume."""

    def __init__(self, stats: CameraStats) -> None:
        self._stats = stats
        self.since_ns: int | None = None

    def begin(self, what: str, exc: PipelineError, retry_s: float) -> None:
        if self.since_ns is not None:
            self._stats.reopen_attempts += 1
            return
        self.since_ns = time.monotonic_ns()
        self._stats.outages += 1
        _log.warning("camera: %s (%s); reopening it every %g s", what, exc, retry_s)

    def end(self) -> None:
        if self.since_ns is None:
            return
        gone_s = (time.monotonic_ns() - self.since_ns) * 1e-9
        self.since_ns = None
        _log.info("camera: frames again after %.1f s without", gone_s)


def run_camera(
    cfg: Config,
    *,
    pipeline: Pipeline | None = None,
    seconds: float | None = None,
    stop_event: threading.Event | None = None,
) -> int:
    """Run the camera process until stopped; returns the exit status.

    ``pipeline``: the device pipeline (default: :class:`RealSensePipeline` of ``cfg.camera``).
    Stops on ``stop_event``, SIGTERM / SIGINT (handlers installed from the main thread and
    restored on return), after ``seconds`` [s] when given, or at the end of a recording that
    does not repeat: exit status 0. 1 when pyrealsense2 is missing, the ``.bag`` file does
    not exist or the Zenoh session cannot be opened; 2 when the robot already has a camera
    process on this host (all logged, one line). A lost camera is not an exit: the loop
    reopens it (module docstring). Raises ValueError when ``seconds`` is not positive.
    """
    if seconds is not None and not (seconds > 0.0 and math.isfinite(seconds)):
        raise ValueError(f"seconds: must be a positive number of seconds (got {seconds!r})")
    cam = cfg.camera
    if cam.bag_path and not Path(cam.bag_path).is_file():
        _log.error("camera: camera.bag_path: no such file: %s", cam.bag_path)
        return 1
    if pipeline is None:
        try:
            pipeline = RealSensePipeline(cam)
        except PipelineError as exc:
            _log.error("camera: %s", exc)
            return 1
    stop = stop_event if stop_event is not None else threading.Event()
    T_world_camera = T_world_base_from_config(cfg) @ T_base_camera_from_config(cam)
    stats = CameraStats()
    outage = _Outage(stats)
    restore_signals = install_stop_signals(stop, "camera")
    session = None
    publisher: FramePublisher | None = None
    started = False
    try:
        place = claim(cfg, ProcessRole.CAMERA)
    except IdentityError as exc:
        restore_signals()
        _log.error("camera: %s", exc)
        return EXIT_CONFLICT
    try:
        try:
            session = open_role_session(cfg, Role.SIM)
        except TransportError as exc:
            _log.error("camera: %s", exc)
            return 1
        key = keys.camera_rgbd(cfg.robot)
        publisher = FramePublisher(session, key)
        source = f"recording {cam.bag_path}" if cam.bag_path else f"device {cam.serial or 'first'}"
        _log.info("camera: %s -> %s", source, key)
        end_ns = None if seconds is None else time.monotonic_ns() + round(seconds * 1e9)
        seq = 0
        while not stop.is_set():
            if end_ns is not None and time.monotonic_ns() >= end_ns:
                break
            if not started:
                try:
                    pipeline.start()
                except PipelineError as exc:
                    outage.begin("cannot open the camera", exc, cam.retry_s)
                    stop.wait(cam.retry_s)
                    continue
                started = True
            try:
                frame = pipeline.wait_for_frames(cam.frame_timeout_s)
            except PipelineEnded as exc:
                _log.info("camera: %s", exc)
                break
            except PipelineError as exc:
                outage.begin("lost the camera", exc, cam.retry_s)
                pipeline.stop()
                started = False
                stop.wait(cam.retry_s)
                continue
            stamp_ns = time.monotonic_ns()  # capture stamp: arrival (module docstring)
            outage.end()
            stats.frames += 1
            seq += 1
            try:
                msg = RgbdFrameMsg(
                    seq=seq,
                    stamp_ns=stamp_ns,
                    rgb=frame.rgb,
                    depth_m=frame.depth_m,
                    intrinsics=frame.intrinsics,
                    T_world_camera=T_world_camera,
                )
            except MessageError as exc:
                stats.bad_frames += 1
                if stats.bad_frames == 1 or stats.bad_frames % 100 == 0:
                    _log.warning("camera: frame refused (%d so far): %s", stats.bad_frames, exc)
                continue
            if publisher.put(msg):
                stats.published += 1
            else:
                stats.publish_errors += 1
                if stats.publish_errors == 1 or stats.publish_errors % 100 == 0:
                    _log.warning(
                        "camera: frame publish failed (%d so far): %s",
                        stats.publish_errors,
                        publisher.last_error,
                    )
        return 0
    finally:
        if started:
            pipeline.stop()
        if publisher is not None:
            publisher.close()
        if session is not None:
            session.close()
        place.release()
        restore_signals()
        _log.info(stats.summary())


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m rtdom.runtime.camera_process --config FILE [--seconds S]``.

    Loads and validates the config (a bad one: one line on stderr, exit 2), logs to stderr
    at INFO, and runs :func:`run_camera` with the RealSense pipeline.
    """
    p = argparse.ArgumentParser(
        prog="rtdom camera",
        description="A RealSense D4xx (or a .bag recording) as the deployment's camera.",
    )
    p.add_argument("--config", required=True, help="TOML config ([camera] section)")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long [s]")
    args = p.parse_args(list(argv) if argv is not None else None)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(message)s")
    try:
        cfg = load(args.config)
    except ConfigError as exc:
        print(f"rtdom: config error: {exc}", file=sys.stderr)
        return 2
    try:
        return run_camera(cfg, seconds=args.seconds)
    except ValueError as exc:
        print(f"rtdom camera: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
