"""Benchmark of the real deployment's 30 Hz loop: world, servo, perception and daemon processes.

Starts the four processes (:class:`~rtdom.runtime.supervisor.Deployment`) on the embedded
default task, sends a goal that is never reached (tolerance 1e-9) so the controller works
every tick, runs for ``--seconds`` and reads the daemon's telemetry. Metrics (DESIGN.md
conventions): ``tick_jitter`` (|tick start − scheduled start|), ``tick_compute`` (tick
start → publish done, minus ``frame_wait``, the read stage's bounded wait for a due frame,
which is reported on its own), ``feature_to_command`` (feature message received → joint targets
written, ticks that commanded motion) in ms, ``deadline_misses`` (ticks with a stage over
budget) and ``overruns`` (ticks that skipped cycles) as counts. The first ``--warmup`` seconds
after the goal (phase lock settling) are left out and reported separately as a count, and so
are the ticks after the benchmark stops the deployment (goal cancelled, arms brought to rest).

    .venv/bin/python tools/bench_loop.py --seconds 600 --json out/bench_loop.json

``--config FILE`` runs another task; a goal-free policy (the random forest,
``configs/forest_bent.toml``) is started with the daemon's ``start`` command instead of a goal,
and ``feature_to_command`` then counts every tick the policy moved the arms.

``--cpus N`` is the degraded-machine run: the benchmark restricts itself to the first ``N``
CPUs before it starts the deployment, so all four processes (and every thread they start)
inherit that affinity and share ``N`` cores. Besides the loop's figures it reports what
degrades: ``held_ticks`` (ticks a watchdog or the deadline monitor held), ``feature_age``
(capture → the tick that read it) and ``stale_holds`` / ``late_holds`` (ticks held for stale
or invalid features, and for a stage over budget); ``hold_<reason>`` counts the held ticks
per hold reason (``hold_no_features``, ``hold_stale_features`` …) in every run.

``--camera markers`` takes the simulated camera out of the measurement: the world renders no
frames and the perception process computes the features from the world's ground-truth marker
positions (``[perception.source] kind = "markers"``, published from the physics thread at
the camera rate), so features arrive at 30 Hz even on a machine that cannot render and
detect markers at that rate. ``feature_rate`` (distinct frames the loop read, per second)
says which case a run was: below the loop's rate, ticks without a new frame do not count in
``feature_to_command`` and a frame waits up to a period for the next tick whatever the phase
lock does.

``--flood HZ``: the second half of the measured window floods the daemon with goal queries at
``HZ`` (three in four good, one malformed) and malformed feature messages (from the
deployment's perception user) at ``HZ / 10``, and the run reports ``tick_jitter`` over the
quiet half and the flooded half separately (``tick_jitter_quiet``, ``tick_jitter_flood``) and
their p99 ratio: a daemon that worked in its Zenoh callbacks, or queued every goal, would
show it there (tests/integration/test_daemon_processes.py checks the behaviour).

What the host did (:mod:`rtdom.benchmarks.host`): ``host_steal`` (the VM's CPU steal over
the run), ``ticks_in_steal`` and ``misses_in_steal`` (ticks, and miss ticks, in a 50 ms
sample interval in which steal grew) and ``psi_per_tick`` / ``psi_per_miss`` (the CPU
pressure of those intervals): misses that the hypervisor caused fall in steal intervals far
more often than ticks in general.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from rtdom.benchmarks.common import parser
from rtdom.benchmarks.host import HostSampler, attribute
from rtdom.config import Config
from rtdom.config import load as load_config
from rtdom.runtime.recording import read_run
from rtdom.runtime.report import latency_metrics
from rtdom.runtime.supervisor import Deployment
from rtdom.stats import Report
from rtdom.tasks.shapes import DEFAULT_OFFSETS_M, goal_from_offsets
from rtdom.transport.messages import Command
from rtdom.transport.session import free_tcp_port

#: The CI smoke size [s] (tests/integration/test_bench_loop_smoke.py).
SMOKE_S = 10.0


def bench_config(rt_priority: int, base: Config | None = None) -> Config:
    """``base`` (default: the embedded default) with a free hub port and, optionally,
    SCHED_FIFO."""
    cfg = Config() if base is None else base
    zenoh = cfg.zenoh.replace(hub_port=free_tcp_port())
    loop = cfg.loop
    servo = cfg.servo
    if rt_priority > 0:
        loop = dataclasses.replace(
            loop, realtime=dataclasses.replace(loop.realtime, sched_fifo_priority=rt_priority)
        )
        servo = dataclasses.replace(
            servo, realtime=dataclasses.replace(servo.realtime, sched_fifo_priority=rt_priority + 1)
        )
    return dataclasses.replace(
        cfg, zenoh=zenoh, loop=loop, servo=servo, robot=f"bench{int(time.time()) % 100000}"
    )


def markers_camera(cfg: Config) -> Config:
    """``cfg`` without the simulated camera: no rendered frames, features from the world's
    ground-truth markers (``--camera markers``, the module docstring)."""
    source = dataclasses.replace(cfg.perception.source, kind="markers")
    return dataclasses.replace(
        cfg,
        perception=dataclasses.replace(cfg.perception, source=source),
        sim=dataclasses.replace(cfg.sim, publish_frames=False, publish_ground_truth=True),
    )


def feature_rate_hz(rows: np.ndarray) -> float:
    """Distinct frames (capture stamps) the loop's ticks read, per second of the rows' span."""
    ok = rows["feature_age_ns"] >= 0
    if rows.size < 2 or not ok.any():
        return 0.0
    frames = np.unique(rows["start_ns"][ok] - rows["feature_age_ns"][ok]).size
    return frames / ((int(rows["start_ns"][-1]) - int(rows["start_ns"][0])) * 1e-9)


def _restrict_cpus(n: int) -> set[int]:
    """Pin this process (and so every process it starts) to the first ``n`` of its CPUs;
    0 keeps them all. Returns the CPUs in use."""
    cpus = sorted(os.sched_getaffinity(0))
    if n < 0 or n > len(cpus):
        raise SystemExit(f"bench loop: --cpus must be 0..{len(cpus)} (got {n})")
    if n:
        cpus = cpus[:n]
        os.sched_setaffinity(0, cpus)
    return set(cpus)


def _holds_by_reason(rows: np.ndarray) -> dict[str, int]:
    """Held ticks per hold reason (``no_features``, ``stale_features`` …: every reason but
    ``none``, zeros included, so the JSON has the same keys in every run)."""
    from rtdom.runtime.loop import HoldReason

    if "hold_reason" not in (rows.dtype.names or ()):
        return {}
    codes = rows["hold_reason"]
    return {
        r.name.lower(): int((codes == int(r)).sum()) for r in HoldReason if r is not HoldReason.NONE
    }


def _holds(rows: np.ndarray, kind: str) -> int:
    """Ticks held for stale/invalid features (``stale``) or for a stage over budget
    (``late``), from the telemetry's hold reason."""
    from rtdom.runtime.modes import HoldReason

    reasons = {
        "stale": (HoldReason.STALE_FEATURES, HoldReason.INVALID_FEATURES, HoldReason.NO_FEATURES),
        "late": (HoldReason.ACT_LATE, HoldReason.ENVELOPE),
    }[kind]
    if "hold_reason" not in (rows.dtype.names or ()):
        return -1
    return int(np.isin(rows["hold_reason"], [int(r) for r in reasons]).sum())


def _flood(dep: Deployment, goal: np.ndarray, rate_hz: float, until: float) -> int:
    """Goal queries at ``rate_hz`` until ``until`` (``time.monotonic``), malformed features at
    a tenth of it; returns how many queries were sent."""
    from rtdom.runtime.identity import open_role_session
    from rtdom.transport import keys
    from rtdom.transport.auth import Role
    from rtdom.transport.messages import FeatureMsg, GoalRequest
    from rtdom.vocabulary import GoalMode

    cfg = dep.cfg
    good = GoalRequest(
        mode=GoalMode.SINGLE,
        targets=np.atleast_2d(goal),
        tolerance=1e-9,
        timeout_s=0.0,
        feature=cfg.perception.name,
    ).encode()
    garbage = [b"", b"\xc1\xff\x00", os.urandom(64)]
    bad_feature = FeatureMsg("shape", np.zeros(3), True, "", 1, time.monotonic_ns()).encode()
    injector = open_role_session(cfg, Role.PERCEPTION, create=False)
    pub = injector.declare_publisher(keys.features(cfg.perception.name, cfg.robot))
    key = keys.goal(cfg.robot)
    sent = 0
    next_t = time.monotonic()
    try:
        while time.monotonic() < until and not dep.dead():
            dep.session.get(key, payload=good if sent % 4 else garbage[sent % 3])
            if sent % 10 == 0:
                pub.put(bad_feature if sent % 20 == 0 else garbage[(sent // 10) % 3])
            sent += 1
            next_t += 1.0 / rate_hz
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    finally:
        pub.undeclare()
        injector.close()
    return sent


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0, help="measured run length [s]")
    p.add_argument("--warmup", type=float, default=3.0, help="left out after the goal [s]")
    p.add_argument("--rt-priority", type=int, default=0, help="SCHED_FIFO priority (0: off)")
    p.add_argument("--smoke", action="store_true", help=f"CI size: {SMOKE_S:g} s")
    p.add_argument("--out", default=None, help="keep the run folder here (default: temporary)")
    p.add_argument("--config", default=None, help="TOML config (default: the embedded default)")
    p.add_argument(
        "--cpus",
        type=int,
        default=0,
        help="run every process on the first N CPUs only (degraded machine; 0: all)",
    )
    p.add_argument(
        "--camera",
        choices=("rendered", "markers"),
        default="rendered",
        help="rendered: the simulated RGB-D camera and marker detection (default); markers: "
        "features from the world's ground-truth markers, no render",
    )
    p.add_argument(
        "--flood",
        type=float,
        default=0.0,
        help="flood goal queries at this rate [Hz] over the second half of the window",
    )
    args = p.parse_args(argv)
    cpus = _restrict_cpus(args.cpus)
    seconds = SMOKE_S if args.smoke else args.seconds
    cfg = bench_config(args.rt_priority, None if args.config is None else load_config(args.config))
    if args.camera == "markers":
        cfg = markers_camera(cfg)
    with tempfile.TemporaryDirectory(prefix="rtdom-bench-loop-") as tmp:
        out = Path(args.out) if args.out else Path(tmp)
        report = Report(
            "loop",
            {
                "seconds": seconds,
                "warmup_s": args.warmup,
                "rate_hz": cfg.loop.rate_hz,
                "controller": cfg.controller.name,
                "object": cfg.world.object,
                "sched_fifo": args.rt_priority or "off",
                "phase_lock": cfg.loop.phase_lock,
                "camera": args.camera,
                "cpus": ",".join(str(c) for c in sorted(cpus)),
            },
        )
        host = HostSampler().start()
        with Deployment(cfg, out) as dep:
            dep.start()
            why = dep.wait_ready(timeout_s=90.0)
            if why is not None:
                print(f"bench loop: deployment did not come up: {why}")
                dep.stop()
                return 0
            goal: np.ndarray | None = None
            if dep.goal_free():
                accepted = dep.command(Command.START).ok
            else:
                goal = goal_from_offsets(cfg, DEFAULT_OFFSETS_M, tracked=True)
                accepted = dep.send_goal(goal, tolerance=1e-9, timeout_s=0.0).accepted
            t_goal = time.monotonic_ns()
            deadline = time.monotonic() + seconds + args.warmup
            flood_at = time.monotonic() + args.warmup + seconds / 2
            flood_ns = [0, 0]
            last_print = 0.0
            while time.monotonic() < deadline and not dep.dead():
                if (
                    args.flood > 0
                    and goal is not None
                    and time.monotonic() >= flood_at
                    and not flood_ns[0]
                ):
                    flood_ns[0] = time.monotonic_ns()
                    _flood(dep, goal, args.flood, deadline)
                    flood_ns[1] = time.monotonic_ns()
                    continue
                time.sleep(0.5)
                if seconds >= 60 and time.monotonic() - last_print > 30:
                    last_print = time.monotonic()
                    left = deadline - time.monotonic()
                    print(f"  bench loop: {left:5.0f} s left", flush=True)
            t_stop = time.monotonic_ns()  # the ticks after this bring the arms to rest
            codes = dep.stop()
        host_samples = host.stop()
        _, rows = read_run(out / "daemon")
        start = rows["start_ns"]
        measured = rows[(start >= t_goal + round(args.warmup * 1e9)) & (start < t_stop)]
        m = latency_metrics(measured)
        for name in ("tick_jitter", "tick_compute", "feature_to_command", "frame_wait"):
            report.metrics[name] = m[name]
        report.value("deadline_misses", m["deadline_misses"]["value"], "count")
        report.value("overruns", m["overruns"]["value"], "count")
        report.value("ticks", int(measured.size), "count")
        report.value("held_ticks", m["held_ticks"]["value"], "count")
        if args.flood > 0 and flood_ns[1]:
            quiet = measured[measured["start_ns"] < flood_ns[0]]
            flooded = measured[
                (measured["start_ns"] >= flood_ns[0]) & (measured["start_ns"] < flood_ns[1])
            ]
            jq = np.abs(quiet["jitter_ns"]) / 1e6
            jf = np.abs(flooded["jitter_ns"]) / 1e6
            report.latency("tick_jitter_quiet", jq, "ms")
            report.latency("tick_jitter_flood", jf, "ms")
            if jq.size and jf.size:
                ratio = float(np.percentile(jf, 99)) / max(float(np.percentile(jq, 99)), 1e-6)
                report.value("flood_jitter_p99_ratio", ratio, "x")
        age = measured["feature_age_ns"]
        report.latency("feature_age", age[age >= 0] / 1e6, "ms")
        report.value("feature_rate", feature_rate_hz(measured), "Hz")
        report.value("stale_holds", _holds(measured, "stale"), "count")
        report.value("late_holds", _holds(measured, "late"), "count")
        for reason, n in _holds_by_reason(measured).items():
            report.value(f"hold_{reason}", n, "count")
        report.value(
            "warmup_ticks_left_out", int((start < t_goal + round(args.warmup * 1e9)).sum()), "count"
        )
        period_ms = 1e3 / cfg.loop.rate_hz
        dt = np.diff(measured["start_ns"]) / 1e6 if measured.size > 1 else np.zeros(0)
        report.value(
            "mean_period",
            float(dt.mean()) if dt.size else float("nan"),
            f"ms (nominal {period_ms:.3f})",
        )
        hs = attribute(host_samples, measured["start_ns"], measured["miss_mask"] != 0)
        report.value("host_steal", hs["steal_ms"], "ms (CPU steal of the VM, whole run)")
        report.value("ticks_in_steal", hs["ticks_in_steal"], f"count of {int(hs['ticks'])}")
        report.value("misses_in_steal", hs["misses_in_steal"], f"count of {int(hs['misses'])}")
        report.value("psi_per_tick", hs["psi_ms_ticks"], "ms (CPU pressure, mean over ticks)")
        report.value("psi_per_miss", hs["psi_ms_misses"], "ms (mean over miss ticks)")
        report.value("goal_accepted", int(accepted), "bool")
        report.value("processes_exit_nonzero", sum(1 for c in codes.values() if c != 0), "count")
    return report.finish(args.json)


if __name__ == "__main__":
    raise SystemExit(main())
