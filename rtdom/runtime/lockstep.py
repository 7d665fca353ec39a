"""Lockstep mode: world → perception → controller → servo in one process, in order.

Deterministic and faster than real time; tests and training use it. The controller tick is
the same :class:`~rtdom.runtime.loop.ControllerLoop` the daemon runs; only the clock (the
sim-stepped :class:`~rtdom.runtime.clock.LoopClock`, paced by ``World.step``) and the two
seams differ:

- :class:`WorldFeatures` computes the configured features once per world step. Point
  features come from the world's marked feedback points, in the robot base frame: ground
  truth by default, or tracked from the rendered RGB-D frame (``tracked=True``, the
  perception path). Image features (HOW, HOG, colour histogram) are computed from the
  world's rendered camera frame. Both go through the perception process's
  :class:`~rtdom.perception.pipeline.FramePipeline` (frame → markers → features), so a
  policy trained on HOW features sees the same vector in lockstep as in the daemon. The
  frame is rendered once per step and shared by the tracker and the image features.
- :class:`LocalServo` plays the servo: the same servo core as every arm backend
  (:class:`~rtdom.motion.servo_core.ServoCore`: Ruckig per arm, the reference guard) stepped
  once per tick (the servo process steps it at 250 Hz), its guarded reference sent to the
  world's position actuators.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rtdom.config import Config
from rtdom.control.base import Controller
from rtdom.control.registry import make_controller
from rtdom.hal.world import World
from rtdom.motion.description import ARMS
from rtdom.motion.servo_core import ServoCore
from rtdom.motion.smoothing import SmootherConfig
from rtdom.perception.pipeline import Frame, FramePipeline, resolve_marker_radius_m
from rtdom.perception.spec import FeatureSet, build_feature_set
from rtdom.runtime.clock import ClockMode, LoopClock
from rtdom.runtime.loop import ControllerLoop
from rtdom.runtime.loop_io import FeatureSample
from rtdom.runtime.recording import RunRecorder
from rtdom.transport.channels import ServoCommand

#: The lockstep clock's reading at world time 0 [ns] (not 0: "never" stamps stay apart).
SIM_T0_NS = 1_000_000_000


class SimTime:
    """The lockstep clock [ns]: world time, so feature stamps and goal timeouts use it."""

    def __init__(self, world: World, t0_ns: int = SIM_T0_NS) -> None:
        self.world = world
        self.t0_ns = t0_ns

    def now_ns(self) -> int:
        return self.t0_ns + round(self.world.time_s * 1e9)


class WorldFeatures:
    """The configured features of the world, once per world step (see the module docstring).

    Every step goes through the perception process's
    :class:`~rtdom.perception.pipeline.FramePipeline`: the rendered frame (with the world's
    camera model) when there are image features or ``tracked``, and, without ``tracked``,
    the world's marked feedback points in the robot base frame as the point features' input.
    So the same world state gives the vector (or the invalid reason) the daemon would get.

    Args:
        world: the simulated world (its camera renders the frames).
        features: the feature set (point and/or image features).
        clock: the lockstep clock (feature stamps).
        cfg: the config: ``[perception]`` (markers, image size); its
            ``markers.radius_m = "auto"`` resolves to this world's marker spheres.
        tracked: point features from markers tracked in the rendered frame rather than the
            ground-truth marker positions.

    ``[perception.points] cloud = "object_vertices"``: the point features read every vertex
    of the object (ground truth, base frame) instead of the marked points: the surface a
    depth camera would see, for cloud features (towel folding's FPFH). Not with ``tracked``
    (the tracker finds markers, not a surface): ValueError.

    Raises ValueError when the perception image size differs from the world's camera while
    a frame is needed, tracked markers included (the daemon's perception would refuse every
    frame; lockstep used to track at the camera's size whatever ``[perception]`` said).
    """

    def __init__(
        self,
        world: World,
        features: FeatureSet,
        clock: SimTime,
        *,
        cfg: Config,
        tracked: bool = False,
    ) -> None:
        self.world = world
        self.features = features
        self.clock = clock
        self.sample = FeatureSample(values=np.zeros(features.dim))
        self._seq = 0
        self._points: np.ndarray | None = None
        self._vertices = cfg.perception.points.cloud == "object_vertices"
        if self._vertices and tracked:
            raise ValueError(
                "perception.points.cloud: 'object_vertices' is ground truth; tracked features "
                "come from the markers in the rendered frame (use cloud = 'markers')"
            )
        if features.needs_points and not tracked:
            self._points = np.zeros((_n_points(world, cfg), 3))
        radius_m = resolve_marker_radius_m(
            cfg.perception.markers.radius_m, world.layout.object.marker_radius_m
        )
        self.pipeline = FramePipeline(
            cfg.perception, world.T_world_base, marker_radius_m=radius_m, features=features
        )
        self._rgb: np.ndarray | None = None
        self._depth: np.ndarray | None = None
        if features.needs_image or tracked:
            w, h = world.camera_resolution
            pw, ph = cfg.perception.width_px, cfg.perception.height_px
            if (pw, ph) != (w, h):
                raise ValueError(
                    f"perception.width_px, perception.height_px: the pipeline expects "
                    f"{pw}x{ph} frames, the world's camera renders {w}x{h} (world.camera)"
                )
            # Rendered into in place every step (no per-frame allocation).
            self._rgb = np.empty((h, w, 3), dtype=np.uint8)
            self._depth = np.empty((h, w), dtype=np.float32)
        self._intrinsics = world.camera_intrinsics
        self._T_world_camera = world.T_world_camera

    def latest(self) -> FeatureSample:
        """The features captured after the last world step (the loop's read stage)."""
        if self.sample.seq < 0:
            self.capture()
        return self.sample

    def wait_newer(self, seq: int, timeout_ns: int) -> FeatureSample:
        """Lockstep never waits: the features of this step were captured before the tick."""
        return self.latest()

    def capture(self) -> FeatureSample:
        """Compute the features of the current world state: the camera's shutter, once per
        world step, outside the controller's tick (as the perception process is)."""
        now = self.clock.now_ns()
        frame = None
        if self._rgb is not None and self._depth is not None:
            rgb, depth = self.world.render_rgbd(self._rgb, self._depth)
            frame = Frame(rgb, depth, self._intrinsics, self._T_world_camera, now, self._seq + 1)
        if self._points is not None:
            world_m = (
                self.world.vertex_positions() if self._vertices else self.world.marker_positions()
            )
            self._points[:] = self.world.to_base(world_m)
        result = self.pipeline.process(frame, points_base_m=self._points)
        s = self.sample
        s.valid = bool(result.valid and result.values is not None)
        s.reason = result.reason
        if s.valid and result.values is not None:
            s.values[:] = result.values
        self._seq += 1
        s.seq = self._seq
        s.stamp_ns = now
        s.recv_ns = now
        return s


def _n_points(world: World, cfg: Config) -> int:
    """The point features' input size: the object's vertices or its marked points."""
    if cfg.perception.points.cloud == "object_vertices":
        return world.layout.object.n_vertices
    return len(world.marker_names)


class LocalServo:
    """The servo in lockstep: the servo core (Ruckig per arm and the reference guard), one
    step per tick, into the world's actuators.

    The core is seeded at the world's joints. It has no target watchdog: lockstep writes a
    target (or a stop) every tick, in the same thread, so a target cannot go stale.
    """

    def __init__(self, world: World, smoother: SmootherConfig, dt_s: float, clock: SimTime) -> None:
        self.world = world
        self.clock = clock
        self.stamp_ns = 0
        self.core = ServoCore(ARMS, smoother, dt_s)
        for i, arm in enumerate(ARMS):
            self.core.seed(i, world.joint_state(arm)[0])

    def read(self, q_out: np.ndarray) -> bool:
        for i, arm in enumerate(ARMS):
            q_out[i] = self.world.joint_state(arm)[0]
        self.stamp_ns = self.clock.now_ns()
        return True

    def write(self, q_target: np.ndarray, command: ServoCommand) -> bool:
        core = self.core
        now = self.clock.now_ns()
        for i, arm in enumerate(ARMS):
            if command is ServoCommand.STOP:
                if not core.stopping(i):
                    core.stop(i)
            else:
                core.set_target(i, q_target[i], now)
            core.step(i, now)
            self.world.set_joint_targets(arm, core.q_ref_rad[i])
        return True


@dataclass
class LockstepRun:
    """What :func:`make_lockstep` builds; ``step()`` advances one tick."""

    cfg: Config
    world: World
    loop: ControllerLoop
    clock: LoopClock
    features: WorldFeatures
    servo: LocalServo

    def step(self) -> None:
        """One tick: world step (paced by the clock), then the controller tick."""
        info = self.clock.tick()
        self.loop.tick(info)

    def run(self, ticks: int) -> None:
        for _ in range(ticks):
            self.step()

    def close(self) -> None:
        if self.loop.telemetry is not None:
            self.loop.telemetry.close()
        self.world.close()

    def __enter__(self) -> LockstepRun:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_lockstep(
    cfg: Config,
    *,
    controller: Controller | None = None,
    tracked: bool = False,
    telemetry: RunRecorder | None = None,
    seed: int | None = None,
) -> LockstepRun:
    """Build the lockstep pipeline from a config (world reset with ``seed``).

    ``controller`` defaults to the configured one (:func:`make_controller`, which loads an
    offline model file). A goal-free controller (the forest policy) starts acting after
    ``run.loop.start_command()``, as after ``rtdom cmd start`` in the daemon; other
    controllers after ``run.loop.set_goal(...)``.
    """
    world = World(cfg.world)
    world.reset(cfg.world.seed if seed is None else seed)
    simtime = SimTime(world)
    fs = build_feature_set(cfg.perception, n_points=_n_points(world, cfg))
    if controller is None:
        controller = make_controller(cfg.controller, fs.dim, 6)
    features = WorldFeatures(world, fs, simtime, cfg=cfg, tracked=tracked)
    servo = LocalServo(world, cfg.servo.smoother, cfg.world.control_period_s, simtime)
    # Stage timing on the sim clock (which does not move within a tick): no deadline
    # fallback can fire because the machine was busy, so the same seed gives the same
    # trajectory. Real timing is what the daemon and tools/bench_loop.py measure.
    loop = ControllerLoop(
        cfg,
        controller,
        features,
        servo,
        telemetry=telemetry,
        now_ns=simtime.now_ns,
        perf_ns=simtime.now_ns,
    )

    def pace() -> None:
        world.step()
        features.capture()

    # Slot 0 at SIM_T0_NS: tick rows and feature stamps (SimTime) on one time base.
    clock = LoopClock(
        ClockMode.SIM_STEPPED, cfg.world.control_period_s, pace=pace, sim_start_ns=SIM_T0_NS
    )
    return LockstepRun(cfg, world, loop, clock, features, servo)
