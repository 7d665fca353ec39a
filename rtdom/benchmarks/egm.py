"""EGM reply latency: rtdom's EGM backend (one process) answering the emulator (another).

The backend process runs the hardware-clocked servo loop (``serve_once``, Ruckig step,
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

Issue targets: reply p99 ≤ 0.5 ms, max ≤ 2 ms, zero missed replies without faults.
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing as mp
import os
import time
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from rtdom.benchmarks.common import Report, parser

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
    missed = sum(r["missed_replies"] for r in robot.values())
    lost_up = sum(c["lost_packets"] for c in sensor.values())
    lost_down = sum(r["sensor_seq_gaps"] for r in robot.values())
    report.value("egm_missed_replies", missed, "count")
    report.value("egm_lost_packets", lost_up + lost_down, "count")
    report.value("egm_lost_robot_to_sensor", lost_up, "count")
    report.value("egm_lost_sensor_to_robot", lost_down, "count")
    report.value("egm_robot_messages", sum(r["sent"] for r in robot.values()), "count")
    report.value("egm_replies", sum(c["replies"] for c in sensor.values()), "count")
    report.value("egm_guard_clamps", sum(c["guard_clamps"] for c in sensor.values()), "count")
    report.value("egm_emulator_overruns", overruns, "cycles")
    return report


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__.splitlines()[0] if __doc__ else "EGM benchmark")
    p.add_argument("--seconds", type=float, default=10.0, help="measured duration [s]")
    p.add_argument("--smoke", action="store_true", help="tiny run for CI (1 s)")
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
