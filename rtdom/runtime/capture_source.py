"""Camera frames from OpenCV: a capture device or a recorded video file, RGB only.

One of the perception process's frame sources (:mod:`rtdom.runtime.perception_process`,
``[perception.source] kind = "opencv"`` or ``"video"``); the other, RGB-D frames over Zenoh,
is in that module. A reader thread owns the ``cv2.VideoCapture``; the process's main thread
polls for the newest frame.
"""

from __future__ import annotations

import math
import threading
import time

import cv2
import numpy as np

from rtdom.perception.pipeline import Frame

__all__ = ["CaptureFrameSource"]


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
