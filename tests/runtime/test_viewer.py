"""The viewer on one plain Zenoh session (no deployment): what it serves, it records with
``--record``, camera images as Foxglove ``CompressedImage`` (JPEG) at the configured rate."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import cv2
import numpy as np
import zenoh

from rtdom.config import Config
from rtdom.runtime.record_json import camera_topic, topics
from rtdom.runtime.recording import read_messages
from rtdom.runtime.viewer import Viewer, camera_jpeg
from rtdom.transport import keys
from rtdom.transport.messages import EventMsg, RgbdFrameMsg
from rtdom.transport.testing import wait_until
from rtdom.vocabulary import EventKind


def _session() -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def _frame(seq: int) -> RgbdFrameMsg:
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[:, :32, 0] = 255  # left half red: a colour swap would show
    return RgbdFrameMsg(
        seq=seq,
        stamp_ns=time.monotonic_ns(),
        rgb=rgb,
        depth_m=np.ones((48, 64), np.float32),
        intrinsics=(60.0, 60.0, 32.0, 24.0),
        T_world_camera=np.eye(4),
    )


def test_a_camera_frame_becomes_a_jpeg_of_the_same_image() -> None:
    jpeg = camera_jpeg(_frame(1), quality=90)
    assert jpeg is not None and jpeg[:2] == b"\xff\xd8"  # the JPEG start-of-image marker
    bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert bgr.shape == (48, 64, 3)
    assert bgr[24, 10, 2] > 200 and bgr[24, 10, 0] < 50  # red stays red (BGR order)
    assert bgr[24, 50].max() < 50


def test_the_viewer_records_what_it_serves_camera_included(tmp_path: Path) -> None:
    cfg = Config()
    cfg = dataclasses.replace(cfg, view=dataclasses.replace(cfg.view, camera_hz=30.0))
    session = _session()
    out = tmp_path / "view.mcap"
    try:
        with Viewer(cfg, session, port=0, record=str(out)) as viewer:
            assert viewer.port > 0
            session.put(keys.camera_rgbd(cfg.robot), _frame(1).encode())
            event = EventMsg(kind=EventKind.FAULT, text="x", stamp_ns=1, data={"stage": "act"})
            session.put(keys.events(cfg.robot), event.encode())
            session.put(keys.events(cfg.robot), b"\xc1 not a message")  # skipped, counted

            # Pump until the image and the bad event are through; Zenoh delivers one key's
            # puts in order, so the good event came before the bad one.
            def through() -> bool:
                viewer.pump()
                return viewer.images > 0 and viewer.decode_errors > 0

            assert wait_until(through, 10.0)
            viewer.pump()
            assert viewer.decode_errors == 1
    finally:
        session.close()
    got: dict[str, list[bytes]] = {}
    schemas: dict[str, str] = {}
    for schema, ch, msg in read_messages(out):
        got.setdefault(ch.topic, []).append(msg.data)
        schemas[ch.topic] = schema.name if schema is not None else ""
    assert schemas[camera_topic(cfg.robot)] == "foxglove.CompressedImage"
    events_topic = topics(cfg.robot, cfg.perception.name)["events"]
    assert [json.loads(d)["data"] for d in got[events_topic]] == [{"stage": "act"}]
