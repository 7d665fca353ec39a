"""Lockstep mode: world → perception → controller → servo in one process, in order.

Deterministic and faster than real time; tests and training use it. The controller tick is
the same :class:`~rtdom.runtime.loop.ControllerLoop` the daemon runs; only the clock (the
sim-stepped :class:`~rtdom.runtime.clock.LoopClock`, paced by ``World.step``) and the two
seams differ:

- :class:`WorldFeatures` computes the configured features once per world step. Point
  features come from the world's marked feedback points, in the robot base frame: ground
  truth by default, or tracked from the rendered RGB-D frame (``tracked=True``, the
  perception path). Image features (HOW, HOG, colour histogram) are computed from the
  world's rendered camera frame by the same :class:`~rtdom.perception.spec.FeatureSet` the
  perception process builds (``build_feature_set(cfg.perception)``, called with the frame's
  ``rgb`` and ``depth`` as :class:`~rtdom.runtime.perception_process.FramePipeline` calls it),
  so a policy trained on HOW features sees the same vector in lockstep as in the daemon.
  The frame is rendered once per step and shared by the tracker and the image features.
- :class:`LocalServo` plays the servo: one Ruckig smoother per arm stepped once per tick
  (the servo process steps it at 250 Hz), its setpoint sent to the world's position
  actuators.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rtdom.config import Config
from rtdom.control.base import Controller
from rtdom.control.registry import make_controller
from rtdom.hal.world import World
from rtdom.motion.description import ARMS, YUMI
from rtdom.motion.smoothing import JointSmoother, SmootherConfig
from rtdom.perception.spec import FeatureSet, build_feature_set
from rtdom.runtime.clock import ClockMode, LoopClock
from rtdom.runtime.loop import ControllerLoop
from rtdom.runtime.loop_io import FeatureSample
from rtdom.runtime.telemetry import TelemetryRecorder
from rtdom.transport.channels import ServoCommand


class SimTime:
    """The lockstep clock [ns]: world time, so feature stamps and goal timeouts use it."""

    def __init__(self, world: World, t0_ns: int = 1_000_000_000) -> None:
        self.world = world
        self.t0_ns = t0_ns

    def now_ns(self) -> int:
        return self.t0_ns + round(self.world.time_s * 1e9)


class WorldFeatures:
    """The configured features of the world, once per world step (see the module docstring).

    Args:
        world: the simulated world (its camera renders the frames).
        features: the feature set (point and/or image features).
        clock: the lockstep clock (feature stamps).
        tracked: point features from markers tracked in the rendered frame (needs ``cfg``)
            rather than the ground-truth marker positions.
        cfg: the config (markers section for tracking).

    Raises ValueError when image features are configured for a camera size other than the
    world's (every frame would be refused) or tracking lacks the config.
    """

    def __init__(
        self,
        world: World,
        features: FeatureSet,
        clock: SimTime,
        *,
        tracked: bool = False,
        cfg: Config | None = None,
    ) -> None:
        self.world = world
        self.features = features
        self.clock = clock
        self.sample = FeatureSample(values=np.zeros(features.dim))
        self._T_base_world = np.linalg.inv(world.T_world_base)
        self._points = np.zeros((len(world.marker_names), 3))
        self._seq = 0
        self._tracker = None
        self._rgb: np.ndarray | None = None
        self._depth: np.ndarray | None = None
        if features.needs_image or tracked:
            w, h = world.camera_resolution
            prep = features.preparer
            if prep is not None and (prep.width_px, prep.height_px) != (w, h):
                raise ValueError(
                    f"perception.width_px, perception.height_px: the image features expect "
                    f"{prep.width_px}x{prep.height_px} frames, the world's camera renders "
                    f"{w}x{h} (world.camera)"
                )
            # Rendered into in place every step (no per-frame allocation).
            self._rgb = np.empty((h, w, 3), dtype=np.uint8)
            self._depth = np.empty((h, w), dtype=np.float32)
        if tracked:
            from rtdom.perception.markers import CameraIntrinsics
            from rtdom.runtime.perception_process import MarkerLocator, marker_radius_m

            if cfg is None:
                raise ValueError("cfg: tracked features need the config (markers section)")
            fx, fy, cx, cy = world.camera_intrinsics
            w, h = world.camera_resolution
            T_base_camera = self._T_base_world @ world.T_world_camera
            self._tracker = MarkerLocator(
                cfg.perception.markers,
                CameraIntrinsics(fx, fy, cx, cy, w, h),
                T_base_camera,
                radius_m=marker_radius_m(cfg),
            )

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
        fs = self.features
        rgb = depth = None
        if self._rgb is not None and self._depth is not None:
            rgb, depth = self.world.render_rgbd(self._rgb, self._depth)
        points = valid = None
        if fs.needs_points:
            if self._tracker is not None:
                assert rgb is not None and depth is not None  # rendered when tracked
                obs = self._tracker.locate(rgb, depth)
                points, valid = np.nan_to_num(obs.points_base_m), obs.valid
            else:
                world_pts = self.world.marker_positions()
                self._points[:] = (
                    world_pts @ self._T_base_world[:3, :3].T + self._T_base_world[:3, 3]
                )
                points = self._points
        result = fs.extract(
            points=points,
            valid=valid,
            rgb=rgb if fs.needs_image else None,
            depth=depth if fs.needs_image else None,
        )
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


class LocalServo:
    """The servo in lockstep: Ruckig per arm, one step per tick, into the world's actuators."""

    def __init__(self, world: World, smoother: SmootherConfig, dt_s: float, clock: SimTime) -> None:
        self.world = world
        self.clock = clock
        self.stamp_ns = 0
        self.smoothers = {
            arm: JointSmoother.from_config(smoother, arm, dt_s=dt_s, q0=world.joint_state(arm)[0])
            for arm in ARMS
        }
        self._lower = np.stack([YUMI.arm(a).lower_rad for a in ARMS])
        self._upper = np.stack([YUMI.arm(a).upper_rad for a in ARMS])

    def read(self, q_out: np.ndarray) -> bool:
        for i, arm in enumerate(ARMS):
            q_out[i] = self.world.joint_state(arm)[0]
        self.stamp_ns = self.clock.now_ns()
        return True

    def write(self, q_target: np.ndarray, command: ServoCommand) -> bool:
        for i, arm in enumerate(ARMS):
            sm = self.smoothers[arm]
            if command is ServoCommand.STOP:
                if not sm.stopping:
                    sm.stop()
            else:
                sm.set_target(q_target[i])
            sm.step()
            self.world.set_joint_targets(arm, sm.q_rad)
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
    telemetry: TelemetryRecorder | None = None,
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
    fs = build_feature_set(cfg.perception, n_points=len(world.marker_names))
    if controller is None:
        controller = make_controller(cfg.controller, fs.dim, 6)
    features = WorldFeatures(world, fs, simtime, tracked=tracked, cfg=cfg)
    smoother = getattr(getattr(cfg, "servo", None), "smoother", SmootherConfig())
    servo = LocalServo(world, smoother, cfg.world.control_period_s, simtime)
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

    clock = LoopClock(ClockMode.SIM_STEPPED, cfg.world.control_period_s, pace=pace)
    return LockstepRun(cfg, world, loop, clock, features, servo)
