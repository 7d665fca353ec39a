"""``rtdom demo``: the simulated YuMi holding the cloth, moving its grippers through the IK.

This is the first demo (Foundation issue): lockstep, headless. Both TCPs follow a scripted
stretch-and-relax in the robot base frame (apart and up, then back together and down),
each 30 Hz tick solves the TCP-position IK (pinocchio, orientation held at the home pose)
seeded from the measured joints, sends the joint targets to the MuJoCo world's position
actuators and steps the physics. At the end it writes a PNG of the final camera frame
(RGB beside the depth) and ``summary.json``, and prints a one-screen summary.

The closed loop with a learned controller, perception and the daemon replaces this script
when the daemon issue lands.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from rtdom.config import Config
from rtdom.motion.description import ARMS

#: Amplitudes of the scripted motion, base frame [m].
STRETCH_M = 0.02  # each gripper moves outward (±y) by up to this much
LIFT_M = 0.04  # both grippers rise by up to this much


def scripted_offsets(t_s: float, duration_s: float) -> dict[str, np.ndarray]:
    """TCP offsets from the home position at time ``t_s`` [s], base frame [m].

    One smooth cycle over ``duration_s``: outward stretch and lift that peak at mid-time,
    then relax back to home (zero velocity at both ends).
    """
    phase = min(max(t_s / duration_s, 0.0), 1.0)
    w = 0.5 * (1.0 - math.cos(2.0 * math.pi * phase))  # 0 → 1 → 0, smooth
    return {
        "left": np.array([0.0, +STRETCH_M * w, LIFT_M * w]),
        "right": np.array([0.0, -STRETCH_M * w, LIFT_M * w]),
    }


def _status_line(text: str) -> None:
    if sys.stdout.isatty():
        sys.stdout.write("\r" + text.ljust(100))
        sys.stdout.flush()
    else:
        print(text)


def _save_picture(path: Path, rgb: np.ndarray, depth: np.ndarray) -> None:
    import cv2

    valid = depth > 0
    d = np.zeros(depth.shape, dtype=np.uint8)
    if valid.any():
        lo, hi = float(depth[valid].min()), float(depth[valid].max())
        scaled = (depth - lo) / max(hi - lo, 1e-6)
        d[valid] = (255 * (1.0 - np.clip(scaled[valid], 0.0, 1.0))).astype(np.uint8)
    depth_bgr = cv2.applyColorMap(d, cv2.COLORMAP_VIRIDIS)
    depth_bgr[~valid] = 0
    picture = np.concatenate([cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), depth_bgr], axis=1)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), picture):
        raise OSError(f"could not write {path}")


def run_demo(cfg: Config, *, seconds: float, out_dir: Path) -> int:
    """Run the scripted demo for ``seconds`` of simulated time; returns the exit status."""
    from rtdom.hal.world import World
    from rtdom.motion.kinematics import YumiKinematics

    if not (seconds > 0 and math.isfinite(seconds)):
        print("rtdom demo: --seconds must be a positive number", file=sys.stderr)
        return 2
    kin = YumiKinematics(cfg.ik)
    n_ticks = max(1, round(seconds * cfg.world.control_rate_hz))
    dt = cfg.world.control_period_s
    not_converged = 0
    max_grip_err_m = 0.0
    with World(cfg.world) as world:
        world.reset(cfg.world.seed)
        home = {arm: world.home_q(arm) for arm in ARMS}
        T_home = {arm: kin.fk(arm, home[arm]) for arm in ARMS}
        print(
            f"rtdom demo: YuMi holding the {cfg.world.object}, {n_ticks} ticks at "
            f"{cfg.world.control_rate_hz:g} Hz ({seconds:g} s simulated), "
            f"physics {cfg.world.physics_rate_hz:g} Hz"
        )
        wall0 = time.perf_counter()
        for k in range(n_ticks):
            offsets = scripted_offsets(k * dt, seconds)
            for arm in ARMS:
                q_now, _ = world.joint_state(arm)
                target = T_home[arm][:3, 3] + offsets[arm]
                result = kin.ik(arm, target, q_now, R_target=T_home[arm][:3, :3])
                not_converged += 0 if result.converged else 1
                world.set_joint_targets(arm, result.q_rad)
            world.step()
            max_grip_err_m = max(max_grip_err_m, world.max_grasp_error_m())
            if k % round(cfg.world.control_rate_hz / 2) == 0 or k == n_ticks - 1:
                elapsed = time.perf_counter() - wall0
                rtf = (k + 1) * dt / max(elapsed, 1e-9)
                _status_line(
                    f"  t={world.time_s:6.2f} s  tick {k + 1:5d}/{n_ticks}  "
                    f"real-time x{rtf:5.2f}  grasp err {1000 * max_grip_err_m:5.2f} mm  "
                    f"IK misses {not_converged}"
                )
        wall = time.perf_counter() - wall0
        if sys.stdout.isatty():
            print()
        rgb, depth = world.render_rgbd()
        corners = world.grasp_positions()
        sim_time = world.time_s

    picture = out_dir / "final_frame.png"
    _save_picture(picture, rgb, depth)
    corners_m = {k: [round(float(x), 5) for x in v] for k, v in corners.items()}
    summary: dict[str, object] = {
        "object": cfg.world.object,
        "ticks": n_ticks,
        "physics_steps": n_ticks * cfg.world.substeps,
        "sim_time_s": sim_time,
        "wall_time_s": wall,
        "real_time_factor": n_ticks * dt / wall,
        "ik_not_converged": not_converged,
        "max_grasp_error_mm": 1000 * max_grip_err_m,
        "corners_world_m": corners_m,
        "picture": str(picture),
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")

    print("\nSummary")
    print(f"  ticks / physics steps  {n_ticks} / {summary['physics_steps']}")
    print(f"  simulated / wall time  {sim_time:.2f} s / {wall:.2f} s")
    print(f"  real-time factor       x{summary['real_time_factor']:.2f}")
    print(f"  IK not converged       {not_converged} of {n_ticks * len(ARMS)} solves")
    print(f"  max grasp error        {summary['max_grasp_error_mm']:.2f} mm")
    print("  corner positions (world frame, m)")
    for name, pos in corners_m.items():
        print(f"    {name:<12} {pos[0]:+.4f} {pos[1]:+.4f} {pos[2]:+.4f}")
    print(f"  picture                {picture}")
    print(f"  summary                {out_dir / 'summary.json'}")
    return 0
