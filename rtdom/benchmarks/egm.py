"""EGM reply latency of the servo, with the daemon running FO-GPR in the other process.

Default (``--deployment``, what the issue's targets are about): the real hardware-in-the-loop
deployment of :class:`~rtdom.runtime.supervisor.Deployment` with ``[servo].backend = "egm"``
on the embedded default task (rolled towel, FO-GPR): ``rtdom sim --egm`` (the EGM emulator
playing the YuMi controller at 250 Hz per arm, driving the MuJoCo world, rendering the
camera), ``rtdom servo`` (the EGM backend: Ruckig, one reply per robot message), ``rtdom
perception`` and ``rtdom run`` (the 30 Hz daemon, FO-GPR learning and acting every tick
toward a goal that is never reached). All on loopback, same bytes as with the robot. The
servo and the world process record statistics windows (:meth:`Deployment.mark`, SIGUSR1);
the figures are taken between a mark after ``--warmup`` seconds and a mark ``--seconds``
later, so start-up and shut-down are left out. ``--rt-priority N`` runs the servo at
SCHED_FIFO N + 1, the daemon at N and the world process's emulator thread at N + 2 (the
robot controller is its own computer on a real cell; here it must not be starved by the
other processes).

``--isolated``: the backend alone (one process) answering the emulator (another), no daemon:
the backend process runs the hardware-clocked servo loop (``serve_once``, Ruckig step,
reply) for both arms while a 30 Hz "controller" in the same loop writes a slow sinusoidal
joint target. The emulator plays the YuMi controller at
250 Hz per arm with a :class:`~rtdom.hal.egm_emulator.KinematicPlant`, in this process's
main thread. ``--rt-priority N`` runs both sides under SCHED_FIFO, as a servo would run on
the robot PC (it needs CAP_SYS_NICE; the table says whether it took). After a warm-up,
figures are taken over ``--seconds``:

- ``egm_reply`` [ms]: robot message woke the servo loop → reply sent (backend side).
- ``egm_missed_replies``: robot cycles in which no reply arrived before the robot's next
  message (robot side; EGM does not echo sequence numbers).
- ``egm_lost_packets``: sequence gaps, robot → sensor (counted by the backend) plus
  sensor → robot (counted by the emulator).
- ``egm_round_trip`` [ms]: robot send → reply received (robot side, both kernels' UDP paths).

In deployment mode the daemon's figures over the same run are printed beside them
(``loop_tick_compute``, ``loop_deadline_misses``) to show the controller was working, and
``egm_emulator_overruns`` counts robot cycles the emulator itself sent late.
``egm_window_skew`` [ms] is how much of the servo's window lies outside the emulator's
(each process takes its mark when its loop next reaches it): compare ``egm_replies`` with
``egm_robot_messages`` allowing one reply per arm per 4 ms of it.

Issue targets: reply p99 ≤ 0.5 ms, max ≤ 2 ms, zero missed replies without faults.
"""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing as mp
import os
import tempfile
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from rtdom.benchmarks.common import parser
from rtdom.stats import Report
from rtdom.transport.session import free_udp_ports

#: The CI smoke size of the deployment benchmark [s] (tests/egm/test_bench_egm_smoke.py).
SMOKE_S = 10.0
_CONTROL_PERIOD_NS = round(1e9 / 30.0)
_AMPLITUDE_RAD = 0.2
_FREQUENCY_HZ = 0.25


def _set_rt_priority(priority: int) -> bool:
    """Put the calling thread under SCHED_FIFO at ``priority`` (as a servo would run on the
    robot PC); False when not asked for or not permitted."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError):
        return False
    return True


def _backend_process(conn: Connection, latency_capacity: int, rt_priority: int) -> None:
    """Child process: the servo loop. Protocol on ``conn``: send ports; recv "measure",
    "stop"; send results."""
    from rtdom.hal.base import Status
    from rtdom.hal.egm import EgmBackend
    from rtdom.hal.egm_config import EgmConfig

    cfg = EgmConfig(
        bind_host="127.0.0.1", left_port=0, right_port=0, latency_capacity=latency_capacity
    )
    backend = EgmBackend(cfg)
    if backend.configure() is not Status.OK or backend.activate() is not Status.OK:
        conn.send({"error": "backend configure/activate failed"})
        return
    rt = _set_rt_priority(rt_priority)
    conn.send({"ports": [backend.channel(a).local_port for a in backend.arms], "rt": rt})
    q_hold: np.ndarray | None = None
    target = np.zeros((len(backend.arms), 7))
    t_start = time.perf_counter_ns()
    next_write = t_start
    baseline: dict[str, dict[str, int]] = backend.counters_dict()
    while True:
        backend.serve_once(0.05)
        backend.read()
        now = time.perf_counter_ns()
        if backend.state.valid.all():
            if q_hold is None:
                q_hold = backend.state.q_rad.copy()
            if now >= next_write:
                phase = 2.0 * math.pi * _FREQUENCY_HZ * (now - t_start) * 1e-9
                np.add(q_hold, _AMPLITUDE_RAD * math.sin(phase), out=target)
                backend.write(target)
                next_write += _CONTROL_PERIOD_NS
                if next_write <= now:
                    next_write = now + _CONTROL_PERIOD_NS
        # After the reply (outside the measured path): keeps the two windows aligned.
        if conn.poll():
            try:
                msg = conn.recv()
            except EOFError:  # the parent went away
                return
            if msg == "measure":
                for ch in (backend.channel(a) for a in backend.arms):
                    ch.latency.clear()
                baseline = backend.counters_dict()
            elif msg == "stop":
                break
    counters = backend.counters_dict()
    delta = {
        arm: {k: counters[arm][k] - baseline[arm][k] for k in counters[arm]} for arm in counters
    }
    conn.send({"latency_ns": backend.reply_latency_ns().tolist(), "counters": delta})
    backend.deactivate()
    backend.cleanup()


def _report_counts(
    report: Report, robot: dict[str, dict[str, int]], lost_up: int, replies: int
) -> None:
    """The count metrics shared by both modes: ``robot`` holds the emulator's per-arm counter
    deltas, ``lost_up`` the backend's robot → sensor sequence gaps."""
    missed = sum(r["missed_replies"] for r in robot.values())
    lost_down = sum(r["sensor_seq_gaps"] for r in robot.values())
    report.value("egm_missed_replies", missed, "count")
    report.value("egm_lost_packets", lost_up + lost_down, "count")
    report.value("egm_lost_robot_to_sensor", lost_up, "count")
    report.value("egm_lost_sensor_to_robot", lost_down, "count")
    report.value("egm_robot_messages", sum(r["sent"] for r in robot.values()), "count")
    report.value("egm_replies", replies, "count")


def _stats_delta(after: Any, before: Any) -> dict[str, int]:
    return {
        f.name: getattr(after, f.name) - getattr(before, f.name)
        for f in dataclasses.fields(after)
        if isinstance(getattr(after, f.name), int)
    }


def run(
    seconds: float,
    *,
    warmup_s: float = 0.5,
    loss_rate: float = 0.0,
    jitter_s: float = 0.0,
    delay_s: float = 0.0,
    duplicate_rate: float = 0.0,
    rt_priority: int = 0,
) -> Report:
    from rtdom.hal.egm_config import EgmEmulatorConfig, FaultConfig
    from rtdom.hal.egm_emulator import EgmEmulator, KinematicPlant

    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    cycles = int(seconds / 0.004) + 1000
    proc = ctx.Process(target=_backend_process, args=(child, 2 * cycles, rt_priority), daemon=True)
    proc.start()
    try:
        if not parent.poll(60.0):
            raise RuntimeError("the backend process did not start")
        hello = parent.recv()
        if "error" in hello:
            raise RuntimeError(hello["error"])
        left, right = hello["ports"]
        faults = FaultConfig(
            loss_rate=loss_rate, jitter_s=jitter_s, delay_s=delay_s, duplicate_rate=duplicate_rate
        )
        cfg = EgmEmulatorConfig(left_port=left, right_port=right, faults=faults)
        q0 = {
            "left": [0.0, -1.0, 0.3, 0.5, 0.0, 0.6, 0.2],
            "right": [0.0, -1.0, 0.3, -0.5, 0.0, 0.6, -0.2],
        }
        plant = KinematicPlant(q0, tau_s=0.01)
        emulator = EgmEmulator(cfg, plant, rtt_capacity=cycles)
        rt_robot = False
        try:
            # The robot side runs in this (main) thread, in segments around the window.
            rt_robot = _set_rt_priority(rt_priority)
            emulator.run_for(warmup_s)
            parent.send("measure")
            before = {arm: emulator.stats(arm) for arm in cfg.arms}
            rtt_before = {arm: emulator.round_trip_count(arm) for arm in cfg.arms}
            emulator.run_for(seconds)
            after = {arm: emulator.stats(arm) for arm in cfg.arms}
            rtt = []
            for arm in cfg.arms:
                samples = emulator.round_trip_ns(arm)
                new = emulator.round_trip_count(arm) - rtt_before[arm]
                rtt.append(samples[-new:] if new > 0 else samples[:0])
            parent.send("stop")
            if not parent.poll(30.0):
                raise RuntimeError("the backend process did not report")
            result = parent.recv()
        finally:
            emulator.close()
            if rt_robot:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        overruns = emulator.overruns
    finally:
        proc.join(10.0)
        if proc.is_alive():
            proc.terminate()
            proc.join(5.0)

    robot = {arm: _stats_delta(after[arm], before[arm]) for arm in cfg.arms}
    sensor = result["counters"]
    report = Report(
        "EGM servo: backend (own process) answering the emulator, 2 arms x 250 Hz",
        {
            "seconds": seconds,
            "loss": loss_rate,
            "jitter_ms": jitter_s * 1e3,
            "delay_ms": delay_s * 1e3,
            "dup": duplicate_rate,
            "sched_fifo": f"{rt_priority} (robot {rt_robot}, servo {hello['rt']})"
            if rt_priority > 0
            else "off",
        },
    )
    report.latency("egm_reply", np.asarray(result["latency_ns"], dtype=float) * 1e-6, "ms")
    report.latency("egm_round_trip", np.concatenate(rtt).astype(float) * 1e-6, "ms")
    _report_counts(
        report,
        robot,
        sum(c["lost_packets"] for c in sensor.values()),
        sum(c["replies"] for c in sensor.values()),
    )
    report.value("egm_guard_clamps", sum(c["guard_clamps"] for c in sensor.values()), "count")
    report.value("egm_emulator_overruns", overruns, "cycles")
    return report


def deployment_config(seconds: float, rt_priority: int) -> Any:
    """The embedded default over EGM on loopback: free ports, a unique robot name, a reply
    latency ring that holds the whole run, optional SCHED_FIFO for servo and daemon (as
    :func:`rtdom.benchmarks.loop.bench_config`)."""
    from rtdom.benchmarks.loop import bench_config

    cfg = bench_config(rt_priority)
    left, right = free_udp_ports(2)
    capacity = int((seconds + 120.0) * 250.0)  # whole run per arm, with start-up margin
    egm = dataclasses.replace(
        cfg.egm, bind_host="127.0.0.1", left_port=left, right_port=right, latency_capacity=capacity
    )
    emu = dataclasses.replace(
        cfg.egm_emulator, sensor_host="127.0.0.1", left_port=left, right_port=right
    )
    return dataclasses.replace(
        cfg,
        egm=egm,
        egm_emulator=emu,
        servo=dataclasses.replace(cfg.servo, backend="egm"),
        robot=f"benchegm{os.getpid() % 100000}",
    )


def _sim_arm_counts(mark: dict[str, Any], arm: str) -> dict[str, int]:
    """Per-arm emulator counters of one sim stats mark."""
    return {k: int(v) for k, v in mark["emulator"][arm].items() if isinstance(v, int | float)}


def run_deployment(
    seconds: float, *, warmup_s: float = 5.0, rt_priority: int = 0, out: Path | None = None
) -> Report:
    """The HIL deployment with FO-GPR in the daemon (module docstring)."""
    from rtdom.runtime.recording import read_run
    from rtdom.runtime.report import latency_metrics
    from rtdom.runtime.servo_stats import read_servo_stats
    from rtdom.runtime.supervisor import Deployment
    from rtdom.tasks.shapes import DEFAULT_OFFSETS_M, goal_from_offsets

    cfg = deployment_config(seconds + warmup_s, rt_priority)
    goal = goal_from_offsets(cfg, DEFAULT_OFFSETS_M, tracked=True)
    report = Report(
        "EGM servo in the HIL deployment (daemon running FO-GPR in another process)",
        {
            "seconds": seconds,
            "warmup_s": warmup_s,
            "controller": cfg.controller.name,
            "object": cfg.world.object,
            "sched_fifo": f"servo {rt_priority + 1}, daemon {rt_priority}, emulator "
            f"{rt_priority + 2}"
            if rt_priority > 0
            else "off",
        },
    )
    with tempfile.TemporaryDirectory(prefix="rtdom-bench-egm-") as tmp:
        run_dir = out if out is not None else Path(tmp)
        with Deployment(cfg, run_dir, stats=True) as dep:
            dep.start()
            why = dep.wait_ready(timeout_s=90.0)
            if why is not None:  # leaving the with block stops the deployment
                raise RuntimeError(f"the deployment did not come up: {why}")
            emulator_rt = False
            if rt_priority > 0:
                try:
                    os.sched_setscheduler(
                        dep.pid("sim"), os.SCHED_FIFO, os.sched_param(rt_priority + 2)
                    )
                    emulator_rt = True
                except OSError:  # no permission (not root, no LimitRTPRIO): run without
                    pass
            reply = dep.send_goal(goal, tolerance=1e-9, timeout_s=0.0)
            if not reply.accepted:
                raise RuntimeError(f"the daemon refused the goal: {reply.reason}")
            t_goal = time.monotonic_ns()
            time.sleep(warmup_s)
            dep.mark()
            t0 = time.monotonic_ns()
            deadline = time.monotonic() + seconds
            last_print = time.monotonic()
            while time.monotonic() < deadline and not dep.dead():
                time.sleep(min(0.5, max(0.0, deadline - time.monotonic())))
                if seconds >= 60 and time.monotonic() - last_print > 30:
                    last_print = time.monotonic()
                    print(f"  bench egm: {deadline - time.monotonic():5.0f} s left", flush=True)
            dead = dep.dead()
            dep.mark()
            t1 = time.monotonic_ns()
            time.sleep(0.3)  # both loops take the mark within a cycle / an emulator slice
            codes = dep.stop()
        if dead:
            raise RuntimeError(f"processes exited during the run: {dead} (logs in {run_dir})")
        doc, lat = read_servo_stats(run_dir / "servo_stats.npz")
        sim_doc = json.loads((run_dir / "sim_stats.json").read_text(encoding="utf-8"))
        _, rows = read_run(run_dir / "daemon")
    if len(doc["marks"]) != 2 or len(sim_doc["marks"]) != 2:
        raise RuntimeError(
            f"expected 2 marks from servo and sim, got {len(doc['marks'])} and "
            f"{len(sim_doc['marks'])}"
        )
    m0, m1 = doc["marks"]
    final_count = doc["final"]["latency_count"]
    windows = []
    for arm, samples in lat.items():
        first = final_count[arm] - samples.size  # recording number of samples[0]
        a, b = m0["latency_count"][arm] - first, m1["latency_count"][arm] - first
        if a < 0:
            raise RuntimeError(f"latency ring too small for the run ({arm}: {a})")
        windows.append(samples[a:b])
    lost_up = sum(
        m1["counters"][a]["lost_packets"] - m0["counters"][a]["lost_packets"] for a in lat
    )
    s0, s1 = sim_doc["marks"]
    arms = list(s1["emulator"])
    robot = {}
    for a in arms:
        before = _sim_arm_counts(s0, a)
        robot[a] = {k: v - before.get(k, 0) for k, v in _sim_arm_counts(s1, a).items()}
    report.latency("egm_reply", np.concatenate(windows).astype(float) * 1e-6, "ms")
    _report_counts(
        report,
        robot,
        lost_up,
        sum(m1["counters"][a]["replies"] - m0["counters"][a]["replies"] for a in lat),
    )
    report.value("egm_emulator_overruns", int(s1["overruns"]) - int(s0["overruns"]), "cycles")
    # The two processes take a mark when their loop next gets to it (the emulator at the end
    # of its 0.1 s slice), so their windows differ: the part of the servo's window outside
    # the emulator's, during which replies count but robot messages do not.
    skew_ns = max(0, int(s0["t_ns"]) - int(m0["t_ns"])) + max(0, int(m1["t_ns"]) - int(s1["t_ns"]))
    report.value("egm_window_skew", skew_ns * 1e-6, "ms")
    report.value("emulator_sched_fifo", int(emulator_rt), "bool")
    measured = rows[(rows["start_ns"] >= t0) & (rows["start_ns"] < t1)]
    lm = latency_metrics(measured)
    report.metrics["loop_tick_compute"] = lm["tick_compute"]
    report.value("loop_deadline_misses", lm["deadline_misses"]["value"], "count")
    report.value("loop_ticks", int(measured.size), "count")
    report.value("loop_ticks_since_goal", int((rows["start_ns"] >= t_goal).sum()), "count")
    report.value("processes_exit_nonzero", sum(1 for c in codes.values() if c != 0), "count")
    return report


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__.splitlines()[0] if __doc__ else "EGM benchmark")
    p.add_argument("--seconds", type=float, default=60.0, help="measured duration [s]")
    p.add_argument(
        "--smoke",
        action="store_true",
        help=f"CI size: {SMOKE_S:g} s (deployment) or 1 s (--isolated)",
    )
    p.add_argument(
        "--isolated",
        action="store_true",
        help="the backend alone against the emulator (no daemon, no world); faults allowed",
    )
    p.add_argument(
        "--warmup", type=float, default=5.0, help="deployment: left out after the goal [s]"
    )
    p.add_argument("--out", default=None, help="deployment: keep the run folder here")
    p.add_argument("--loss", type=float, default=0.0, help="injected loss rate per direction")
    p.add_argument("--jitter-ms", type=float, default=0.0, help="injected jitter [ms]")
    p.add_argument("--delay-ms", type=float, default=0.0, help="injected delay [ms]")
    p.add_argument("--duplicate", type=float, default=0.0, help="injected duplicate rate")
    p.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        help="run both sides under SCHED_FIFO at this priority (1-99; needs CAP_SYS_NICE)",
    )
    args = p.parse_args(argv)
    if not args.isolated:
        if args.loss or args.jitter_ms or args.delay_ms or args.duplicate:
            p.error("fault injection needs --isolated (the deployment runs without faults)")
        seconds = SMOKE_S if args.smoke else args.seconds
        if seconds <= 0.0:
            p.error("--seconds: must be > 0")
        report = run_deployment(
            seconds,
            warmup_s=args.warmup,
            rt_priority=args.rt_priority,
            out=Path(args.out) if args.out else None,
        )
        return report.finish(args.json)
    seconds = 1.0 if args.smoke else args.seconds
    if seconds <= 0.0:
        p.error("--seconds: must be > 0")
    report = run(
        seconds,
        warmup_s=0.3 if args.smoke else 0.5,
        loss_rate=args.loss,
        jitter_s=args.jitter_ms * 1e-3,
        delay_s=args.delay_ms * 1e-3,
        duplicate_rate=args.duplicate,
        rt_priority=args.rt_priority,
    )
    return report.finish(args.json)


if __name__ == "__main__":
    raise SystemExit(main())
