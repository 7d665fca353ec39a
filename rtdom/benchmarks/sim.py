"""Benchmark: the simulated world (cloth, robot, scripted human) — physics and RGB-D rendering.

Metrics (DESIGN.md JSON shape):

- ``sim_rtf_physics`` [x]: simulated time / wall time of the cloth world, physics only: per
  30 Hz control period, new joint targets for both arms (a slow sinusoid around home) and one
  ``World.step`` (16 physics steps at 480 Hz, the human moving every step). Target ≥ 3.
- ``sim_rtf_with_render`` [x]: the same plus one 640×480 RGB-D frame per control period.
- ``render_rgbd_640x480`` [ms]: one ``World.render_rgbd`` (single draw, colour and depth read
  together), p50/p99/max over the frames of the run above. Target ≤ 20 ms.
- ``physics_tick`` [ms]: one control period of physics (``World.step``), p50/p99/max.
- ``render_rgbd_640x480_renderer_two_pass`` [ms]: the same frame through ``mujoco.Renderer``
  (colour pass, then depth pass), and ``render_speedup_vs_renderer`` [x] = its p50 over ours.

MuJoCo's physics is single-threaded (one core); software GL (llvmpipe) may use more threads
for rendering. Usage: ``python -m rtdom.benchmarks.sim --seconds 20 --json out.json``.
"""

from __future__ import annotations

import time

import numpy as np

from rtdom.benchmarks.common import parser
from rtdom.hal.world import World
from rtdom.motion.description import ARMS
from rtdom.stats import Report
from rtdom.world.config import CameraConfig, WorldConfig

SMOKE_SECONDS = 0.5
#: Joint-target sinusoid around home: amplitude per joint [rad] and frequency [Hz].
_AMPLITUDE_RAD = np.array([0.08, 0.08, 0.05, 0.1, 0.1, 0.1, 0.05])
_FREQUENCY_HZ = 0.05
#: Frames rendered through mujoco.Renderer for the comparison (at most).
_COMPARISON_FRAMES = 100


def _set_targets(world: World, home: dict[str, np.ndarray]) -> None:
    t = world.time_s
    for i, arm in enumerate(ARMS):
        phase = 2.0 * np.pi * _FREQUENCY_HZ * t + np.arange(7) + i
        world.set_joint_targets(arm, home[arm] + _AMPLITUDE_RAD * np.sin(phase))


def _run(world: World, n_ticks: int, render: bool) -> tuple[float, np.ndarray, np.ndarray]:
    """(wall time [s], physics tick times [ms], render times [ms]) of ``n_ticks`` periods."""
    home = {arm: world.home_q(arm) for arm in ARMS}
    w, h = world.camera_resolution
    rgb = np.empty((h, w, 3), dtype=np.uint8)
    depth = np.empty((h, w), dtype=np.float32)
    if render:
        world.render_rgbd(rgb, depth)  # create the GL context outside the timed loop
    step_ms = np.empty(n_ticks)
    render_ms = np.empty(n_ticks if render else 0)
    wall0 = time.perf_counter_ns()
    for k in range(n_ticks):
        _set_targets(world, home)
        t0 = time.perf_counter_ns()
        world.step()
        t1 = time.perf_counter_ns()
        step_ms[k] = (t1 - t0) * 1e-6
        if render:
            world.render_rgbd(rgb, depth)
            render_ms[k] = (time.perf_counter_ns() - t1) * 1e-6
    wall_s = (time.perf_counter_ns() - wall0) * 1e-9
    return wall_s, step_ms, render_ms


def _renderer_two_pass_ms(world: World, n_frames: int) -> np.ndarray:
    import mujoco

    w, h = world.camera_resolution
    out = np.empty(n_frames)
    with mujoco.Renderer(world.model, h, w) as r:
        option = mujoco.MjvOption()
        option.sitegroup[:] = 0
        for k in range(n_frames):
            t0 = time.perf_counter_ns()
            r.update_scene(world.data, camera="camera", scene_option=option)
            r.disable_depth_rendering()
            r.render()
            r.enable_depth_rendering()
            r.render()
            out[k] = (time.perf_counter_ns() - t0) * 1e-6
            world.step()
    return out


def main(argv: list[str] | None = None) -> int:
    p = parser("Simulated world: real-time factor (physics, physics + RGB-D) and render latency")
    p.add_argument("--seconds", type=float, default=20.0, help="simulated time per run [s]")
    p.add_argument("--smoke", action="store_true", help=f"tiny run ({SMOKE_SECONDS} s)")
    args = p.parse_args(argv)
    seconds = SMOKE_SECONDS if args.smoke else args.seconds
    if not seconds > 0.0:
        p.error("--seconds must be > 0")

    cfg = WorldConfig(object="cloth", camera=CameraConfig(width_px=640, height_px=480))
    n_ticks = max(1, round(seconds * cfg.control_rate_hz))
    sim_s = n_ticks * cfg.control_period_s
    report = Report(
        "sim",
        {
            "object": cfg.object,
            "seconds": sim_s,
            "physics_rate_hz": cfg.physics_rate_hz,
            "control_rate_hz": cfg.control_rate_hz,
            "cloth_grid": list(cfg.cloth_grid),
        },
    )
    with World(cfg) as world:
        world.reset(cfg.seed)
        wall_phys, step_ms, _ = _run(world, n_ticks, render=False)
        world.reset(cfg.seed)
        wall_render, _, render_ms = _run(world, n_ticks, render=True)
        world.reset(cfg.seed)
        two_pass_ms = _renderer_two_pass_ms(world, min(n_ticks, _COMPARISON_FRAMES))

    report.value("sim_rtf_physics", sim_s / wall_phys, "x")
    report.value("sim_rtf_with_render", sim_s / wall_render, "x")
    report.latency("render_rgbd_640x480", render_ms, "ms")
    report.latency("physics_tick", step_ms, "ms")
    report.latency("render_rgbd_640x480_renderer_two_pass", two_pass_ms, "ms")
    report.value(
        "render_speedup_vs_renderer",
        float(np.percentile(two_pass_ms, 50) / np.percentile(render_ms, 50)),
        "x",
    )
    return report.finish(args.json)


if __name__ == "__main__":
    raise SystemExit(main())
