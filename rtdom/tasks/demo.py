"""``rtdom demo``: the closed loop on the simulated YuMi, and the scripted first demo.

:func:`run_closed_loop_demo` (``rtdom demo``, ``make demo``) starts the real deployment —
the simulated world (``rtdom sim``), the servo, the perception process and the controller
daemon, each in its own process (:class:`~rtdom.runtime.supervisor.Deployment`) — computes a
goal shape (the features the object shows after a known gripper move, made in lockstep on a
fresh world), sends it like ``rtdom goal`` does, shows a live one-line status (feature
error, loop rate, deadline misses), and at the end prints a summary, writes a PNG of the
last camera frame and the latency report of the daemon's telemetry. Beside a running
deployment of the same robot name or the same hub port it refuses with one line and exit
status 2, before it starts anything (:mod:`rtdom.runtime.identity`).

The demo is an application on the top floor (``tasks/``, beside the other things a user
runs), not part of the runtime: it composes a deployment (runtime), a goal shape
(:mod:`rtdom.tasks.shapes`) and the latency report, and nothing in the runtime needs it.

:func:`run_demo` (``rtdom demo --scripted``) is the first demo (Foundation issue): lockstep,
headless, no controller. Both TCPs follow a scripted
stretch-and-relax in the robot base frame (apart and up, then back together and down),
each 30 Hz tick solves the TCP-position IK (pinocchio, orientation held at the home pose)
seeded from the measured joints, sends the joint targets to the MuJoCo world's position
actuators and steps the physics. At the end it writes a PNG of the final camera frame
(RGB beside the depth) and ``summary.json``, and prints a one-screen summary.

"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from rtdom.config import Config
from rtdom.motion.description import ARMS

if TYPE_CHECKING:
    from rtdom.runtime.supervisor import Deployment

#: Goal tolerance of the closed-loop demo (feature units: m for the centroid, m² distance).
DEMO_TOLERANCE = 0.003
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


def run_closed_loop_demo(cfg: Config, *, seconds: float, out_dir: Path) -> int:
    """The closed-loop demo on the real process deployment; returns the exit status."""
    from rtdom.runtime.identity import EXIT_CONFLICT, IdentityError
    from rtdom.runtime.report import format_table, write_report
    from rtdom.runtime.supervisor import Deployment
    from rtdom.tasks.shapes import DEFAULT_OFFSETS_M, goal_from_offsets
    from rtdom.transport.base import TransportError

    if not (seconds > 0 and math.isfinite(seconds)):
        print("rtdom demo: --seconds must be a positive number", file=sys.stderr)
        return 2
    tolerance = DEMO_TOLERANCE
    print(
        f"rtdom demo: YuMi holding the {cfg.world.object}; controller {cfg.controller.name}; "
        f"feature {list(cfg.perception.features)}"
    )
    t_start = time.monotonic()
    reached_at: float | None = None
    final_error = math.nan
    try:
        deployment = Deployment(cfg, out_dir)
    except (IdentityError, TransportError) as exc:
        print(f"rtdom demo: {exc}", file=sys.stderr)
        return EXIT_CONFLICT
    with deployment as dep:
        print(f"  starting sim, servo, perception and daemon (logs in {dep.logs}) ...")
        dep.start()
        why = dep.wait_ready(timeout_s=90.0)
        if why is not None:
            print(f"rtdom demo: the deployment did not come up: {why}", file=sys.stderr)
            return 1  # leaving the with block stops the deployment
        if dep.goal_free():
            return _run_policy(dep, cfg, seconds=seconds, out_dir=out_dir)
        print("  making the goal shape (open-loop gripper move in lockstep) ...")
        goal = goal_from_offsets(cfg, DEFAULT_OFFSETS_M, tracked=True)
        print(f"  goal s* = [{', '.join(f'{v:.4f}' for v in goal)}], tolerance {tolerance}")
        reply = dep.send_goal(goal, tolerance, timeout_s=seconds)
        if not reply.accepted:
            print(f"rtdom demo: goal rejected: {reply.reason}", file=sys.stderr)
            return 1
        print(f"  goal {reply.goal_id} accepted; servoing (up to {seconds:g} s)")
        t_goal = time.monotonic()
        ticks0, t_rate = None, t_goal
        rate = 0.0
        end = t_goal + seconds
        while time.monotonic() < end:
            time.sleep(0.25)
            if dep.dead():
                print(f"\nrtdom demo: a process exited early: {dep.dead()}", file=sys.stderr)
                break
            st = dep.poll_state()
            status = dep.status()
            err = status.get("feature_error")
            final_error = float(err) if isinstance(err, int | float) and err >= 0 else math.nan
            if st is not None:
                now = time.monotonic()
                if ticks0 is not None and now > t_rate:
                    rate = (st.loop.ticks - ticks0) / (now - t_rate)
                ticks0, t_rate = st.loop.ticks, now
                misses = sum(st.loop.deadline_misses.values())
                _status_line(
                    f"  t={now - t_goal:5.1f} s  {status.get('goal_status')!s:<9} error {final_error:8.5f}  "
                    f"{rate:5.1f} Hz  misses {misses}  overruns {st.loop.overruns}  mode {st.mode.value}"
                )
            if status.get("goal_status") == "reached" and reached_at is None:
                reached_at = time.monotonic() - t_goal
                end = min(end, time.monotonic() + 2.0)  # show it holding the shape
            elif status.get("goal_status") in ("timed_out", "cancelled"):
                break
        if sys.stdout.isatty():
            print()
        frame = dep.latest_frame()
        codes = dep.stop()
    picture = out_dir / "final_frame.png"
    if frame is not None:
        _save_picture(picture, frame.rgb, frame.depth_m)
    report_dir = out_dir / "report"
    try:
        metrics = write_report(out_dir / "daemon", report_dir)
    except (FileNotFoundError, ValueError) as exc:
        print(f"rtdom demo: no latency report: {exc}", file=sys.stderr)
        metrics = {}
    summary = {
        "object": cfg.world.object,
        "controller": cfg.controller.name,
        "goal": [float(v) for v in goal],
        "tolerance": tolerance,
        "reached": reached_at is not None,
        "time_to_reach_s": reached_at,
        "final_feature_error": final_error,
        "exit_codes": codes,
        "wall_time_s": time.monotonic() - t_start,
        "latency": metrics,
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    print("\nSummary")
    reached_text = "no" if reached_at is None else f"yes, after {reached_at:.1f} s"
    print(f"  goal reached           {reached_text}")
    print(f"  final feature error    {final_error:.5f} (tolerance {tolerance})")
    print(f"  process exit codes     {', '.join(f'{k} {v}' for k, v in codes.items())}")
    if metrics:
        print(
            format_table(
                {
                    k: metrics[k]
                    for k in (
                        "tick_jitter",
                        "tick_compute",
                        "feature_to_command",
                        "deadline_misses",
                        "overruns",
                        "ticks",
                    )
                    if k in metrics
                }
            )
        )
    if frame is not None:
        print(f"  picture                {picture}")
    print(f"  latency report         {report_dir / 'latency.html'}")
    print(f"  summary                {out_dir / 'summary.json'}")
    clean = all(c == 0 for c in codes.values())
    return 0 if reached_at is not None and clean else 1


def _run_policy(dep: Deployment, cfg: Config, *, seconds: float, out_dir: Path) -> int:
    """Goal-free policy (the random forest): ``start``, run ``seconds`` while the scripted
    human moves, ``stop``; exit 0 when the policy ran (mode ``running`` seen), the daemon never
    entered ``fault`` and every process exited 0. Holds are reported, not failed on: a tick
    whose ``act`` overran its budget, or whose frame came late, holds by design (the deadline
    monitor's fallback), and how often that happens depends on the machine, as in the goal
    demo. Stops the deployment (when it returns early, the caller's ``with Deployment`` block
    does)."""
    from rtdom.transport.messages import Command

    reply = dep.command(Command.START)
    if not reply.ok:
        print(f"rtdom demo: start refused: {reply.reason}", file=sys.stderr)
        return 1  # the caller's with block stops the deployment
    print(f"  policy {cfg.controller.name!r} started (goal-free); running {seconds:g} s")
    t0 = time.monotonic()
    misses = 0
    modes: set[str] = set()
    max_step_mm = 0.0
    while time.monotonic() < t0 + seconds and not dep.dead():
        time.sleep(0.25)
        st = dep.poll_state()
        status = dep.status()
        step = status.get("action_m")
        step_mm = 1e3 * float(step) if isinstance(step, int | float) else math.nan
        if step_mm > max_step_mm:  # NaN (the policy did not act) compares False
            max_step_mm = step_mm
        if st is not None:
            misses = sum(st.loop.deadline_misses.values())
            modes.add(st.mode.value)
            _status_line(
                f"  t={time.monotonic() - t0:5.1f} s  mode {st.mode.value:<8} hold "
                f"{status.get('hold')!s:<14} step {step_mm:6.2f} mm"
                f"  misses {misses}  overruns {st.loop.overruns}"
            )
    if sys.stdout.isatty():
        print()
    dead = dep.dead()
    dep.command(Command.STOP)
    frame = dep.latest_frame()
    codes = dep.stop()
    if frame is not None:
        _save_picture(out_dir / "final_frame.png", frame.rgb, frame.depth_m)
    summary = {
        "object": cfg.world.object,
        "controller": cfg.controller.name,
        "policy_seconds": seconds,
        "modes_seen": sorted(modes),
        "max_step_mm": max_step_mm,
        "deadline_misses": misses,
        "exit_codes": codes,
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    print("\nSummary")
    print(f"  modes seen             {', '.join(sorted(modes))}")
    print(f"  deadline misses        {misses}")
    print(f"  process exit codes     {', '.join(f'{k} {v}' for k, v in codes.items())}")
    print(f"  summary                {out_dir / 'summary.json'}")
    ok = not dead and "running" in modes and "fault" not in modes
    ok = ok and all(c == 0 for c in codes.values())
    return 0 if ok else 1
