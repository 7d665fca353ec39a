"""The world process renders its camera on a thread of its own and records statistics windows.

``run_sim`` runs in this process (shared memory or EGM emulator on loopback UDP, a real Zenoh
session): frames arrive over Zenoh at the camera rate, the renders happen on one thread that
is not the physics thread, a deliberately slow render drops frames (counted) while the
emulator keeps its 4 ms schedule, and SIGUSR1 marks land in the ``--stats`` file with the
final counters. Figures are read from the stats file the run writes.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import signal
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from types import FrameType

import numpy as np
import pytest
import zenoh

from rtdom.cli import build_parser
from rtdom.config import Config
from rtdom.hal.egm_config import EgmEmulatorConfig
from rtdom.hal.world import RgbdRenderer, World
from rtdom.runtime.proc_config import SimConfig
from rtdom.runtime.sim_process import GT_MARKERS_FEATURE, run_sim
from rtdom.transport import keys
from rtdom.transport.config import ZenohConfig
from rtdom.transport.messages import FeatureMsg, RgbdFrameMsg
from rtdom.transport.session import free_udp_ports
from rtdom.transport.testing import open_loopback_hub, shared_users
from rtdom.world.config import CameraConfig, HumanConfig, WorldConfig

CAMERA = CameraConfig(width_px=160, height_px=120)
CAMERA_RATE_HZ = 30.0
EGM_CYCLE_S = 0.004
RUN_S = 2.5  # s of wall time per run_sim (after the world is built)
SLOW_RENDER_S = 0.06  # s: twice the 33 ms frame period
# Generous for a loaded 2-core CI machine: a rendering physics thread would reach about a
# third of real time with SLOW_RENDER_S per frame at 30 Hz; the render thread keeps it whole.
SCHEDULE_FRACTION = 0.6
FRAME_FRACTION = 0.5  # frames received / frames due, with nothing slowing the renders


def _cfg(zenoh_cfg: ZenohConfig | None = None) -> Config:
    world = WorldConfig(object="towel", human=HumanConfig(enabled=False), camera=CAMERA)
    return dataclasses.replace(
        Config(),
        robot=f"rt{os.getpid()}{uuid.uuid4().hex[:6]}",
        world=world,
        zenoh=zenoh_cfg if zenoh_cfg is not None else ZenohConfig(),
    )


class _Threads:
    """Which threads rendered and which stepped the physics (wraps the real methods)."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, render_sleep_s: float = 0.0) -> None:
        self.render: set[int] = set()
        self.physics: set[int] = set()
        self.renders = 0
        render = RgbdRenderer.render
        step = World.step_physics

        def traced_render(
            renderer: RgbdRenderer,
            data: object,
            rgb_out: np.ndarray | None = None,
            depth_out: np.ndarray | None = None,
        ) -> tuple[np.ndarray, np.ndarray]:
            self.render.add(threading.get_ident())
            self.renders += 1
            if render_sleep_s > 0.0:
                time.sleep(render_sleep_s)  # releases the GIL, as MuJoCo's render calls do
            return render(renderer, data, rgb_out, depth_out)  # type: ignore[arg-type]

        def traced_step(world: World, n_steps: int) -> None:
            self.physics.add(threading.get_ident())
            step(world, n_steps)

        monkeypatch.setattr(RgbdRenderer, "render", traced_render)
        monkeypatch.setattr(World, "step_physics", traced_step)


@pytest.fixture
def sigusr1_guard() -> Iterator[list[int]]:
    """A counting SIGUSR1 handler around the test, so a signal outside run_sim is harmless."""
    seen: list[int] = []

    def handler(signum: int, frame: FrameType | None) -> None:
        seen.append(signum)

    previous = signal.signal(signal.SIGUSR1, handler)
    try:
        yield seen
    finally:
        signal.signal(signal.SIGUSR1, previous)


def _read_stats(path: Path) -> dict[str, object]:
    doc = json.loads(path.read_text(encoding="utf-8"))
    assert isinstance(doc, dict)
    return doc


# ---------------------------------------------------------------------------- the snapshot


def test_a_snapshot_renders_on_another_thread_exactly_as_the_world_did() -> None:
    # The cloth with the scripted human moving it: flex vertices and mocap hands; a short
    # depth range so that the far part of the table is clipped.
    world = World(WorldConfig(camera=dataclasses.replace(CAMERA, depth_max_m=1.0)))
    try:
        world.step_physics(48)
        snapshot = world.new_snapshot_data()
        world.snapshot_into(snapshot)
        rgb_then, depth_then = world.render_rgbd()
        world.step_physics(96)  # the world moves on: 0.2 s of the human pulling the cloth
        rgb_now, depth_now = world.render_rgbd()
        assert not np.array_equal(depth_now, depth_then)
        out: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        errors: list[BaseException] = []

        def render_elsewhere() -> None:
            try:
                renderer = world.new_camera_renderer()  # its own GL context, on this thread
                try:
                    rgb, depth = renderer.render(snapshot)
                    unclipped = depth.copy()
                    world.clip_depth(depth, np.zeros(depth.shape, dtype=bool))
                    out.append((rgb, depth, unclipped))
                finally:
                    renderer.close()
            except BaseException as exc:
                errors.append(exc)

        thread = threading.Thread(target=render_elsewhere)
        thread.start()
        thread.join()
        assert not errors, errors
        rgb, depth, unclipped = out[0]
        np.testing.assert_array_equal(rgb, rgb_then)
        np.testing.assert_array_equal(depth, depth_then)
        assert (unclipped > world.cfg.camera.depth_max_m).any()  # the clipping had work to do
        world.clip_depth(unclipped)  # the form without a scratch buffer agrees
        np.testing.assert_array_equal(unclipped, depth_then)
    finally:
        world.close()


# ---------------------------------------------------------------------------- whole runs


@pytest.mark.parametrize("render_thread", [True, False], ids=["render-thread", "physics-thread"])
def test_frames_arrive_at_the_camera_rate_stamped_with_their_snapshot(
    render_thread: bool, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    threads = _Threads(monkeypatch)
    hub, port = open_loopback_hub()  # the client user of this process's throwaway users
    cfg = _cfg(
        ZenohConfig.connecting_to(port).replace(credentials_dir=str(shared_users().path.parent))
    )
    frames: list[RgbdFrameMsg] = []
    truth: dict[int, int] = {}  # seq -> stamp of the ground truth

    def on_frame(sample: zenoh.Sample) -> None:
        frames.append(RgbdFrameMsg.decode(sample.payload.to_bytes()))

    def on_truth(sample: zenoh.Sample) -> None:
        msg = FeatureMsg.decode(sample.payload.to_bytes())
        truth[msg.seq] = msg.stamp_ns

    subs = [
        hub.declare_subscriber(keys.camera_rgbd(cfg.robot), on_frame),
        hub.declare_subscriber(keys.features(GT_MARKERS_FEATURE, cfg.robot), on_truth),
    ]
    stats_path = tmp_path / "stats.json"
    try:
        rc = run_sim(
            cfg,
            seconds=RUN_S,
            sim_cfg=SimConfig(camera_rate_hz=CAMERA_RATE_HZ, render_thread=render_thread),
            stats_path=stats_path,
        )
        time.sleep(0.2)  # the last frames in flight through Zenoh
    finally:
        for sub in subs:
            sub.undeclare()
        hub.close()
    assert rc == 0
    final = _read_stats(stats_path)["final"]
    assert isinstance(final, dict)
    sim_time_s = float(final["sim_time_s"])
    due = sim_time_s * CAMERA_RATE_HZ
    assert final["frames"] >= FRAME_FRACTION * due, final
    assert len(frames) >= FRAME_FRACTION * due, (len(frames), due)
    assert final["frame_errors"] == 0
    seqs = [f.seq for f in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    stamps = [f.stamp_ns for f in frames]
    assert stamps == sorted(stamps)
    # A frame carries the stamp of its snapshot: the ground truth of the same slot (published
    # by the physics thread when it took the snapshot) has the very same stamp.
    matched = [f for f in frames if f.seq in truth]
    assert len(matched) >= FRAME_FRACTION * len(frames)
    assert all(truth[f.seq] == f.stamp_ns for f in matched)
    last = frames[-1]
    assert last.rgb.shape == (CAMERA.height_px, CAMERA.width_px, 3)
    assert (last.depth_m > 0).mean() > 0.5  # table and robot fill most of the view
    assert threads.physics and threads.render
    if render_thread:
        assert len(threads.render) == 1  # one render thread, for the warm-up and every frame
        assert threads.render.isdisjoint(threads.physics)
    else:
        assert threads.render == threads.physics
        assert final["frames_dropped"] == 0


def test_a_slow_render_drops_frames_while_the_emulator_keeps_its_schedule(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    threads = _Threads(monkeypatch, render_sleep_s=SLOW_RENDER_S)
    cfg = dataclasses.replace(_cfg(), egm_emulator=EgmEmulatorConfig(sensor_host="127.0.0.1"))
    stats_path = tmp_path / "stats.json"
    # Nobody answers on the sensor ports: the sessions time out after 1 s, the emulator's
    # cycles (and the physics) go on, which is what this test watches.
    (port,) = free_udp_ports(1)
    rc = run_sim(
        cfg,
        egm=True,
        seconds=RUN_S,
        left_port=port,
        right_port=port + 1 if port < 65535 else port - 1,
        sim_cfg=SimConfig(camera_rate_hz=CAMERA_RATE_HZ, publish_ground_truth=False),
        stats_path=stats_path,
    )
    assert rc == 0
    doc = _read_stats(stats_path)
    assert doc["mode"] == "egm" and doc["marks"] == []
    final = doc["final"]
    assert isinstance(final, dict)
    cycles_due = RUN_S / EGM_CYCLE_S
    assert final["cycles"] >= SCHEDULE_FRACTION * cycles_due, final
    assert final["sim_time_s"] >= SCHEDULE_FRACTION * RUN_S, final
    assert final["overruns"] <= (1.0 - SCHEDULE_FRACTION) * cycles_due, final
    assert final["frames_dropped"] > 0, final
    assert final["frames"] > 0
    # Every due slot was either rendered or dropped (the renders include the warm-up).
    slots = int(final["frames"]) + int(final["frames_dropped"]) + int(final["frame_errors"])
    assert abs(slots - final["sim_time_s"] * CAMERA_RATE_HZ) <= 2, final
    assert threads.renders == int(final["frames"]) + 1
    assert len(threads.render) == 1 and threads.render.isdisjoint(threads.physics)
    arms = final["emulator"]
    assert isinstance(arms, dict) and set(arms) == {"left", "right"}
    for arm_stats in arms.values():
        assert arm_stats["sent"] > 0 and isinstance(arm_stats["sent"], int)
        assert arm_stats["state"] in ("running", "stopped")


def test_stats_file_holds_each_mark_and_the_final_counters(
    sigusr1_guard: list[int], tmp_path: Path
) -> None:
    assert threading.current_thread() is threading.main_thread()  # signal handlers need it
    guard = signal.getsignal(signal.SIGUSR1)
    stats_path = tmp_path / "stats.json"
    sent: list[float] = []

    def send_marks() -> None:
        # Only while run_sim's handler is in place (the guard catches anything else).
        deadline = time.monotonic() + 30.0
        while signal.getsignal(signal.SIGUSR1) is guard and time.monotonic() < deadline:
            time.sleep(0.01)
        for pause_s in (0.5, 0.7):
            time.sleep(pause_s)
            if signal.getsignal(signal.SIGUSR1) is not guard:
                os.kill(os.getpid(), signal.SIGUSR1)
                sent.append(time.monotonic())

    sender = threading.Thread(target=send_marks)
    sender.start()
    try:
        rc = run_sim(
            _cfg(),
            seconds=RUN_S,
            sim_cfg=SimConfig(camera_rate_hz=CAMERA_RATE_HZ),
            stats_path=stats_path,
        )
    finally:
        sender.join()
    assert rc == 0
    assert len(sent) == 2 and sigusr1_guard == []  # both reached run_sim's handler
    assert signal.getsignal(signal.SIGUSR1) is guard  # and it put the previous one back
    doc = _read_stats(stats_path)
    assert doc["mode"] == "shm"
    marks = doc["marks"]
    assert isinstance(marks, list) and len(marks) == 2
    final = doc["final"]
    assert isinstance(final, dict)
    rows = [*marks, final]
    fields = ("t_ns", "sim_time_s", "frames", "frames_dropped", "frame_errors")
    for row in rows:
        assert set(fields) <= set(row), row
    for earlier, later in zip(rows, rows[1:], strict=False):
        assert later["t_ns"] > earlier["t_ns"]
        for name in fields[1:]:
            assert later[name] >= earlier[name], (name, earlier, later)
    assert final["frames"] > marks[0]["frames"]  # the run went on after the first mark
    assert final["sim_time_s"] > marks[1]["sim_time_s"]


def test_a_render_thread_that_cannot_render_fails_at_start(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    def no_gl(world: World) -> RgbdRenderer:
        raise RuntimeError("no GL display")

    monkeypatch.setattr(World, "new_camera_renderer", no_gl)
    with caplog.at_level(logging.ERROR, logger="rtdom.sim"):
        rc = run_sim(_cfg(), seconds=RUN_S, sim_cfg=SimConfig(publish_ground_truth=False))
    assert rc == 1
    assert "cannot render the camera (RuntimeError: no GL display)" in caplog.text
    assert "MUJOCO_GL" in caplog.text


def test_stats_path_is_checked_and_the_cli_passes_it(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="stats_path"):
        run_sim(_cfg(), seconds=1.0, stats_path=tmp_path / "missing" / "stats.json")
    with pytest.raises(ValueError, match="stats_path"):
        run_sim(_cfg(), seconds=1.0, stats_path=tmp_path)
    args = build_parser().parse_args(["sim", "--egm", "--stats", str(tmp_path / "s.json")])
    assert args.stats == str(tmp_path / "s.json") and args.egm
    assert build_parser().parse_args(["sim"]).stats is None
