"""``rtdom camera`` over a pipeline stand-in: its frames become valid features, and it
survives an unplug.

End to end on loopback with the deployment's users: this test's session is the hub (the
daemon's user, as the features' receiver), a real perception process (``run_perception``)
and the camera process (``run_camera`` with :class:`StandInPipeline`, the only stand-in)
run in threads. The stand-in delivers one synthetic RGB-D frame (a cloth with the world's
marker colours) as a device would; the test checks the marker positions perception reports
in the robot base frame against the back-projection through the configured camera pose.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from rtdom.benchmarks.features import perception_config_toml
from rtdom.config import Config, loads
from rtdom.perception.synthetic import SyntheticScene, default_markers, render
from rtdom.runtime.camera_process import (
    CameraFrame,
    PipelineEnded,
    PipelineError,
    RealSensePipeline,
    StandInPipeline,
    T_base_camera_from_config,
    run_camera,
)
from rtdom.runtime.perception_process import run_perception
from rtdom.transport import keys
from rtdom.transport.auth import Role
from rtdom.transport.messages import FeatureMsg, RgbdFrameMsg
from rtdom.transport.session import LatestValue
from rtdom.transport.testing import (
    loopback_auth,
    make_users,
    open_loopback_hub,
    open_loopback_peer,
    wait_until,
)

FEATURE = "shape"
WAIT_S = 20.0  # start-up and discovery on a loaded machine; conditions are polled
INTRINSICS = (600.0, 600.0, 320.0, 240.0)  # fx, fy, cx, cy [px]
CLOTH_DEPTH_M = 0.9
POSITION_ATOL_M = 0.01  # marker centre from a disc of 8 px at 0.9 m: well under 1 cm
# Camera 0.9 m above the base origin + (0.4, 0, 0), looking straight down (180° about x).
CAMERA_TOML = "[camera]\nposition_base_m = [0.4, 0.0, 0.9]\nquat_base_wxyz = [0.0, 1.0, 0.0, 0.0]\n"


def _config(port: int, robot: str, credentials_dir: str, camera_extra: str = "") -> Config:
    toml = perception_config_toml(
        port,
        ["positions"],
        FEATURE,
        robot_base_pos_m=(0.1, 0.2, 0.05),  # T_world_base is not the identity
        robot=robot,
        credentials_dir=credentials_dir,
    )
    # Flat disc markers on a real object: no sphere fit.
    return loads(toml + "[perception.markers]\nradius_m = 0.0\n" + CAMERA_TOML + camera_extra)


def _frame(cfg: Config) -> tuple[CameraFrame, np.ndarray]:
    """The stand-in's frame and the markers' expected positions in the base frame (N, 3) [m]."""
    markers = default_markers(cfg.perception.markers.colours_rgb)
    scene = SyntheticScene(markers=markers, cloth_depth_m=CLOTH_DEPTH_M, noise=0.0)
    rgb, depth, _ = render(scene)
    fx, fy, cx, cy = INTRINSICS
    p_cam = np.array(
        [
            [(m.u_px - cx) * CLOTH_DEPTH_M / fx, (m.v_px - cy) * CLOTH_DEPTH_M / fy, CLOTH_DEPTH_M]
            for m in markers
        ]
    )
    T = T_base_camera_from_config(cfg.camera)
    return CameraFrame(rgb, depth, INTRINSICS), p_cam @ T[:3, :3].T + T[:3, 3]


class _Deployment:
    """Hub, perception thread and camera thread of one test; features collected."""

    def __init__(self, tmp_path: Path, *, recording: bool = False, plugged_in: bool = True) -> None:
        self.robot = f"camtest{os.getpid()}"  # its own locks: other runs on this host do not clash
        users = make_users(tmp_path / "users")
        self.hub, port = open_loopback_hub(
            auth=loopback_auth(Role.DAEMON, users=users, robot=self.robot, feature=FEATURE)
        )
        self.cfg = _config(port, self.robot, str(users.path.parent))
        self.frame, self.expected_base_m = _frame(self.cfg)
        self.pipeline: StandInPipeline | None = StandInPipeline(
            self.frame, fps=30.0, plugged_in=plugged_in
        )
        if recording:  # the real pipeline (pyrealsense2 playback) over a recorded file
            path = tmp_path / "cloth.db3"
            _record(path, self.frame)
            extra = f'bag_path = "{path}"\n'
            self.cfg = _config(port, self.robot, str(users.path.parent), extra)
            self.pipeline = None
        self.stop = threading.Event()
        self.codes: dict[str, int] = {}
        self._threads = [
            threading.Thread(target=self._run, args=(name, fn), daemon=True)
            for name, fn in (
                ("perception", lambda: run_perception(self.cfg, stop_event=self.stop)),
                (
                    "camera",
                    lambda: run_camera(self.cfg, pipeline=self.pipeline, stop_event=self.stop),
                ),
            )
        ]
        self.features = LatestValue(self.hub, keys.features(FEATURE, self.robot), FeatureMsg)
        # The hub (the daemon's user) takes no frames; a client session sees what is sent.
        self.viewer = open_loopback_peer(
            port, auth=loopback_auth(Role.CLIENT, users=users, robot=self.robot)
        )
        self.frames = LatestValue(self.viewer, keys.camera_rgbd(self.robot), RgbdFrameMsg)
        for t in self._threads:
            t.start()

    def _run(self, name: str, fn: Callable[[], int]) -> None:
        self.codes[name] = fn()

    def next_feature(self, done: Callable[[FeatureMsg], bool]) -> FeatureMsg:
        deadline = time.monotonic() + WAIT_S
        last = None
        while time.monotonic() < deadline:
            if self.features.wait(0.05):
                got = self.features.take()
                if got is not None:
                    last = got.msg
                    if done(last):
                        return last
        raise AssertionError(f"no such feature within {WAIT_S} s (last: {last})")

    def close(self) -> None:
        self.stop.set()
        for t in self._threads:
            t.join(WAIT_S)
        self.features.close()
        self.frames.close()
        self.viewer.close()
        self.hub.close()
        assert not any(t.is_alive() for t in self._threads)


@pytest.fixture
def deployment(tmp_path: Path) -> Iterator[_Deployment]:
    d = _Deployment(tmp_path)
    try:
        yield d
    finally:
        d.close()
    assert d.codes == {"perception": 0, "camera": 0}


def test_stand_in_frames_become_valid_marker_positions_in_the_base_frame(
    deployment: _Deployment,
) -> None:
    msg = deployment.next_feature(lambda m: m.valid)
    got = msg.values.reshape(-1, 3)
    assert got.shape == deployment.expected_base_m.shape
    np.testing.assert_allclose(got, deployment.expected_base_m, atol=POSITION_ATOL_M)
    assert msg.stamp_ns <= time.monotonic_ns()  # the camera's arrival stamp, carried through
    frame = deployment.frames.take()
    assert frame is not None
    T_world_base = np.eye(4)
    T_world_base[:3, 3] = (0.1, 0.2, 0.05)
    np.testing.assert_allclose(
        frame.msg.T_world_camera, T_world_base @ T_base_camera_from_config(deployment.cfg.camera)
    )
    assert tuple(frame.msg.intrinsics) == INTRINSICS


def _record(path: Path, frame: CameraFrame, n: int = 30) -> None:
    """A pyrealsense2 recording of ``n`` copies of ``frame`` from a software device (no
    camera needed): colour RGB8 and depth Z16 (1 mm units) at 30 FPS, depth and colour
    sensors at the same place (identity extrinsics). librealsense 2.59 records ``.db3``."""
    rs = pytest.importorskip("pyrealsense2")
    h, w = frame.depth_m.shape
    fx, fy, cx, cy = frame.intrinsics
    dev = rs.software_device()
    sensors, profiles = [], []
    for uid, (name, stype, fmt, bpp) in enumerate(
        (
            ("Depth", rs.stream.depth, rs.format.z16, 2),
            ("Color", rs.stream.color, rs.format.rgb8, 3),
        )
    ):
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = (
            stype,
            0,
            uid,
            w,
            h,
            30,
            bpp,
            fmt,
        )
        k = rs.intrinsics()
        k.width, k.height, k.fx, k.fy, k.ppx, k.ppy = w, h, fx, fy, cx, cy
        k.model, k.coeffs = rs.distortion.none, [0.0] * 5
        vs.intrinsics = k
        sensor = dev.add_sensor(name)
        sensors.append(sensor)
        profiles.append(sensor.add_video_stream(vs))
    sensors[0].add_read_only_option(rs.option.depth_units, 0.001)
    same_place = rs.extrinsics()
    same_place.rotation, same_place.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
    profiles[0].register_extrinsics_to(profiles[1], same_place)
    dev.create_matcher(rs.matchers.dlr_c)
    recorder = rs.recorder(str(path), dev)
    sink = rs.syncer()
    for sensor, profile in zip(sensors, profiles, strict=True):
        sensor.open(profile)
        sensor.start(sink)
    depth_mm = np.rint(frame.depth_m * 1000.0).astype(np.uint16)
    for i in range(n):
        for sensor, profile, pixels, bpp in zip(
            sensors, profiles, (depth_mm, frame.rgb), (2, 3), strict=True
        ):
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride = pixels, bpp, bpp * w
            f.timestamp, f.frame_number = i * 1000.0 / 30.0, i
            f.domain = rs.timestamp_domain.hardware_clock
            f.profile = profile.as_video_stream_profile()
            if bpp == 2:
                f.depth_units = 0.001
            sensor.on_video_frame(f)
    for sensor in sensors:
        sensor.stop()
        sensor.close()
    del recorder  # writes the file


def test_a_recording_plays_through_pyrealsense2_into_valid_features(tmp_path: Path) -> None:
    pytest.importorskip("pyrealsense2")
    d = _Deployment(tmp_path, recording=True)
    try:
        msg = d.next_feature(lambda m: m.valid)
        np.testing.assert_allclose(
            msg.values.reshape(-1, 3), d.expected_base_m, atol=POSITION_ATOL_M
        )
        frame = d.frames.take()
        assert frame is not None and tuple(frame.msg.intrinsics) == INTRINSICS  # from the file
    finally:
        d.close()
    assert d.codes == {"perception": 0, "camera": 0}


def test_unplug_logs_one_line_reconnects_and_frames_resume(
    deployment: _Deployment, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="rtdom.camera")
    first = deployment.next_feature(lambda m: m.valid)
    assert deployment.pipeline is not None
    deployment.pipeline.unplug()
    unplugged_ns = time.monotonic_ns()
    time.sleep(3.5)  # the 1 s frame timeout, then about two failed reopen attempts
    assert deployment.pipeline.failed_starts >= 2  # it kept trying, once a second
    lost = [r for r in caplog.records if "lost the camera" in r.getMessage()]
    assert len(lost) == 1, [r.getMessage() for r in caplog.records]
    assert "Frame didn't arrive" in lost[0].getMessage()
    deployment.pipeline.plug_in()
    again = deployment.next_feature(lambda m: m.valid and m.stamp_ns > unplugged_ns)
    assert again.seq > first.seq
    assert deployment.pipeline.starts == 2  # opened at start, and once after the unplug
    resumed = [r for r in caplog.records if "frames again" in r.getMessage()]
    assert len(resumed) == 1
    outage_lines = [r for r in caplog.records if r.name == "rtdom.camera" and r.levelno >= 30]
    assert len(outage_lines) == 1  # one warning for the whole outage, not one per attempt


def test_a_camera_absent_at_start_is_waited_for(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="rtdom.camera")
    d = _Deployment(tmp_path, plugged_in=False)
    try:
        assert d.pipeline is not None
        assert wait_until(lambda: d.pipeline is not None and d.pipeline.failed_starts >= 2, WAIT_S)
        d.pipeline.plug_in()
        msg = d.next_feature(lambda m: m.valid)
        np.testing.assert_allclose(
            msg.values.reshape(-1, 3), d.expected_base_m, atol=POSITION_ATOL_M
        )
    finally:
        d.close()
    assert d.codes == {"perception": 0, "camera": 0}
    lines = [r.getMessage() for r in caplog.records if r.name == "rtdom.camera"]
    assert sum("cannot open the camera" in line for line in lines) == 1, lines
    assert sum("frames again" in line for line in lines) == 1, lines


def test_without_pyrealsense2_the_real_pipeline_says_how_to_install_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import fails: not installed
    with pytest.raises(PipelineError, match=r"pip install 'rtdom\[realsense\]'"):
        RealSensePipeline(loads("").camera)
    cfg = loads('robot = "camtest-norealsense"\n')
    assert run_camera(cfg) == 1  # one line logged, nothing started


def test_rtdom_camera_command_exits_1_on_a_missing_recording(tmp_path: Path) -> None:
    from rtdom.cli import main

    config = tmp_path / "camera.toml"
    config.write_text(f'[camera]\nbag_path = "{tmp_path / "none.bag"}"\n', encoding="utf-8")
    assert main(["camera", "--config", str(config)]) == 1


def test_the_real_pipeline_reads_a_recording_to_its_end(tmp_path: Path) -> None:
    """RealSensePipeline alone: depth in metres aligned to colour, the recorded intrinsics,
    every frame once, then PipelineEnded (``bag_repeat = false``)."""
    pytest.importorskip("pyrealsense2")
    cfg = _config(1, "camtest-bag", "")  # the port is never used: no session here
    frame, _ = _frame(cfg)
    path = tmp_path / "cloth.db3"
    _record(path, frame, n=10)
    pipe = RealSensePipeline(loads(f'[camera]\nbag_path = "{path}"\nbag_repeat = false\n').camera)
    pipe.start()
    got: list[CameraFrame] = []
    try:
        with pytest.raises(PipelineEnded, match="end of"):
            for _ in range(100):
                got.append(pipe.wait_for_frames(1.0))
    finally:
        pipe.stop()
    assert 1 <= len(got) <= 10  # playback may skip a frame on a loaded machine, never repeat
    assert got[0].intrinsics == INTRINSICS
    np.testing.assert_array_equal(got[0].rgb, frame.rgb)
    cloth = frame.depth_m == np.float32(CLOTH_DEPTH_M)
    on_cloth = got[0].depth_m[cloth]
    seen = on_cloth > 0.0  # alignment leaves a few holes (0 = no depth), e.g. at the edges
    assert seen.mean() > 0.95
    np.testing.assert_allclose(on_cloth[seen], CLOTH_DEPTH_M, atol=0.0015)  # 1 mm units
