"""``tools/plot_run.py``: the layout's panels drawn from real MCAP files (a recording of
``rtdom record`` and a foxglove-sdk file with a camera image, as ``rtdom view --record``
writes it)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import cv2
import foxglove
import numpy as np
import pytest
from foxglove.channels import CompressedImageChannel
from foxglove.messages import CompressedImage, Timestamp

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))

import plot_run  # noqa: E402

from rtdom.config import Config  # noqa: E402
from rtdom.runtime.record_json import camera_topic  # noqa: E402
from rtdom.tasks.recorder import record_random_motion  # noqa: E402


def _camera_mcap(path: Path, robot: str) -> np.ndarray:
    """A foxglove-sdk MCAP with one JPEG on the camera topic (protobuf, as the viewer's)."""
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[:, :32, 0] = 255  # left half red: a colour swap would show
    ok, jpeg = cv2.imencode(".jpg", rgb[:, :, ::-1])
    assert ok
    ctx = foxglove.Context()
    writer = foxglove.open_mcap(str(path), context=ctx)
    channel = CompressedImageChannel(camera_topic(robot), context=ctx)
    image = CompressedImage(
        timestamp=Timestamp.from_epoch_secs(time.time()),
        frame_id="camera",
        data=jpeg.tobytes(),
        format="jpeg",
    )
    channel.log(image, log_time=time.time_ns())
    writer.close()
    return rgb


def test_the_panels_are_drawn_from_a_recording_and_a_camera_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = Config()
    res = record_random_motion(cfg, tmp_path / "rec.mcap", 30, seed=1)
    rgb = _camera_mcap(tmp_path / "view.mcap", cfg.robot)
    run = plot_run.load([str(res.path), str(tmp_path / "view.mcap")])
    assert len(run.ticks) == res.ticks and len(run.state) == 0
    assert set(run.ticks.mode) <= {"idle", "running", "holding"}
    q = np.asarray(run.ticks.q_target_rad["left"])
    assert q.shape == (res.ticks, 7) and float(np.ptp(q, axis=0).max()) > 0.0  # arms moved
    (img,) = run.images
    decoded = cv2.imdecode(np.frombuffer(img[1], np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
    assert np.abs(decoded.astype(int) - rgb).mean() < 10  # the same image, colours in order
    out = tmp_path / "run.png"
    assert plot_run.main([str(res.path), str(tmp_path / "view.mcap"), "-o", str(out)]) == 0
    assert f"{res.ticks} tick rows" in capsys.readouterr().out
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000


def test_a_missing_input_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert plot_run.main([str(tmp_path / "nope"), "-o", str(tmp_path / "x.png")]) == 2
    assert "plot_run:" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()
