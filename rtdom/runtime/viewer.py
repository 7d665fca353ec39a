"""``rtdom view``: a live Foxglove view of a running deployment (WebSocket, read-only).

The viewer is a Zenoh client of the deployment (its ``client`` user, as ``rtdom status``)
that only subscribes: it declares no publisher and sends no query, so it can never send a
goal or a command. It serves the state (30 Hz), the events and the feature messages on a
Foxglove WebSocket server (``foxglove-sdk``) under the topics and JSON schemas of the
recordings (:mod:`rtdom.runtime.record_json`), so one Foxglove layout
(``configs/foxglove/rtdom.json``) shows a recording and a live deployment alike. The tick
rows and the goal and command replies are not on Zenoh; they are in the recording only.

Camera: every ``1 / view.camera_hz`` the newest RGB-D frame on ``rtdom/{robot}/camera/rgbd``
(the frames perception reads; they never reach the daemon) is encoded as JPEG and served
on ``/rtdom/{robot}/camera/rgb`` as Foxglove's ``CompressedImage``. Off with
``camera_hz = 0`` (``configs/yumi.toml``: encoding JPEG costs a core share on the robot PC).
This is where camera images are recorded too: ``rtdom view --record FILE`` writes everything
it serves, images included, to an MCAP file beside the daemon's ``recording.mcap`` (same
topics, wall-clock log times, so Foxglove opens both together).

Server address: ``[view]`` ``host`` and ``port``, loopback (``127.0.0.1``) and 8765
(Foxglove's default) unless the config or ``--host`` / ``--port`` say otherwise; serving beyond loopback is an explicit choice, as
for Zenoh.

Threads: the Zenoh callbacks only append the payload to a bounded queue per topic (full:
the oldest is dropped and counted); the viewer's own thread (:meth:`Viewer.pump`) decodes,
converts to JSON and hands each message to the server.
"""

from __future__ import annotations

import collections
import json
import logging
import threading
import time
from typing import Any

import foxglove
import zenoh
from foxglove.channels import CompressedImageChannel
from foxglove.messages import CompressedImage, Timestamp

from rtdom.config import Config
from rtdom.runtime.record_json import (
    TOPIC_TYPES,
    camera_topic,
    encode,
    schema_of_topic,
    topic_dict,
    topics,
)
from rtdom.transport import keys
from rtdom.transport.base import MessageError
from rtdom.transport.messages import RgbdFrameMsg
from rtdom.transport.session import LatestValue

log = logging.getLogger("rtdom.view")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
#: Payloads kept per topic between two pumps (the viewer's thread fell behind: oldest go).
QUEUE_LEN = 256
#: The live topics (keys of :func:`~rtdom.runtime.record_json.topics`).
LIVE = ("state", "events", "features")


class _Feed:
    """One Zenoh subscription whose callback stores payloads in a bounded queue."""

    def __init__(self, session: zenoh.Session, key: str, kind: str) -> None:
        self.kind = kind
        self.queue: collections.deque[tuple[bytes, int]] = collections.deque(maxlen=QUEUE_LEN)
        self.received = 0
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh thread: store the payload and its wall-clock receive time; no work."""
        self.received += 1
        self.queue.append((sample.payload.to_bytes(), time.time_ns()))

    def close(self) -> None:
        self._sub.undeclare()


class Viewer:
    """Serves the deployment of ``cfg`` to Foxglove on ``host:port`` (module docstring).

    ``session`` is the deployment's client session (the caller's; closed by the caller).
    ``port = 0`` picks a free port (:attr:`port` says which).
    """

    def __init__(
        self,
        cfg: Config,
        session: zenoh.Session,
        *,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        record: str | None = None,
    ) -> None:
        self.cfg = cfg
        names = topics(cfg.robot, cfg.perception.name)
        self.context = foxglove.Context()
        self.channels: dict[str, foxglove.Channel] = {}
        for kind in LIVE:
            name, schema = schema_of_topic(kind)
            self.channels[kind] = foxglove.Channel(
                names[kind],
                schema=foxglove.Schema(
                    name=name, encoding="jsonschema", data=json.dumps(schema).encode("utf-8")
                ),
                message_encoding="json",
                context=self.context,
            )
        self.server = foxglove.start_server(
            name=f"rtdom {cfg.robot}", host=host, port=port, context=self.context
        )
        robot = cfg.robot
        zkeys = {
            "state": keys.state(robot),
            "events": keys.events(robot),
            "features": keys.features(cfg.perception.name, robot),
        }
        self.feeds = [_Feed(session, zkeys[k], k) for k in LIVE]
        view = cfg.view
        self.camera: LatestValue[RgbdFrameMsg] | None = None
        self.camera_channel: CompressedImageChannel | None = None
        self.images = 0
        if view.camera_hz > 0:
            self.camera = LatestValue(session, keys.camera_rgbd(robot), RgbdFrameMsg)
            self.camera_channel = CompressedImageChannel(camera_topic(robot), context=self.context)
        self._camera_period_ns = round(1e9 / view.camera_hz) if view.camera_hz > 0 else 0
        self._next_image_ns = 0
        #: The MCAP file of ``--record`` (foxglove-sdk writes what the server serves).
        self.mcap = foxglove.open_mcap(record, context=self.context) if record else None
        #: Messages served, and payloads that did not decode (counted, skipped).
        self.served = 0
        self.decode_errors = 0
        self.stop_requested = threading.Event()

    @property
    def port(self) -> int:
        return int(self.server.port)

    def pump(self) -> int:
        """Decode and serve what arrived since the last call; the number served (the
        viewer's thread)."""
        n = 0
        for feed in self.feeds:
            cls = TOPIC_TYPES[feed.kind]
            channel = self.channels[feed.kind]
            while feed.queue:
                payload, t_ns = feed.queue.popleft()
                try:
                    msg = cls.decode(payload)  # type: ignore[attr-defined]
                    data = encode(topic_dict(msg))
                except (MessageError, TypeError, ValueError) as exc:
                    self.decode_errors += 1
                    if self.decode_errors == 1:
                        log.warning("view: a %s payload was skipped: %s", feed.kind, exc)
                    continue
                channel.log(data, log_time=t_ns)
                n += 1
        n += self._pump_camera()
        self.served += n
        return n

    def _pump_camera(self) -> int:
        """The newest camera frame as JPEG, at most every ``1 / view.camera_hz``."""
        if self.camera is None or self.camera_channel is None:
            return 0
        now = time.monotonic_ns()
        if now < self._next_image_ns:
            return 0
        rec = self.camera.take()
        if rec is None:
            return 0
        self._next_image_ns = now + self._camera_period_ns
        jpeg = camera_jpeg(rec.msg, self.cfg.view.jpeg_quality)
        if jpeg is None:
            self.decode_errors += 1
            return 0
        # Stamped with the wall-clock time of the encoding: the frame's stamp is monotonic.
        image = CompressedImage(
            timestamp=Timestamp.from_epoch_secs(time.time()),
            frame_id="camera",
            data=jpeg,
            format="jpeg",
        )
        self.camera_channel.log(image, log_time=time.time_ns())
        self.images += 1
        return 1

    def run(self, period_s: float = 0.02) -> None:
        """Pump every ``period_s`` [s] until :attr:`stop_requested` is set."""
        while not self.stop_requested.wait(period_s):
            self.pump()

    def status(self) -> dict[str, Any]:
        return {
            "port": self.port,
            "served": self.served,
            "received": {f.kind: f.received for f in self.feeds},
            "decode_errors": self.decode_errors,
        }

    def close(self) -> None:
        for feed in self.feeds:
            feed.close()
        if self.camera is not None:
            self.camera.close()
        if self.mcap is not None:
            self.mcap.close()
        self.server.stop()

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def camera_jpeg(frame: RgbdFrameMsg, quality: int) -> bytes | None:
    """The frame's RGB image as JPEG bytes; None if OpenCV cannot encode it."""
    import cv2

    bgr = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR)
    ok, jpeg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    return jpeg.tobytes() if ok else None


def describe(viewer: Viewer, host: str) -> str:
    """One line for the operator: where to point Foxglove."""
    return (
        f"rtdom view: robot {viewer.cfg.robot!r} on ws://{host}:{viewer.port} (Foxglove: "
        f"Open connection → Foxglove WebSocket); read-only, Ctrl-C stops"
    )


__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "Viewer", "camera_jpeg", "describe"]
