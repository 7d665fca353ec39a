"""Benchmark: YuMi forward kinematics, Jacobian and single-arm TCP IK (pinocchio).

Metrics (DESIGN.md JSON shape):

- ``fk`` [us]: one ``YumiKinematics.fk`` call (TCP pose) at random in-limit joints.
- ``jacobian`` [us]: one ``YumiKinematics.jacobian`` call at random in-limit joints.
- ``ik_solve`` [ms]: one single-arm IK solve as the daemon runs it each 30 Hz tick: the seed
  is the previous solution and the target a random step (σ = :data:`TICK_STEP_SIGMA_M` per
  axis, i.e. a few mm to a cm) from the previous target, wandering within
  ±:data:`WORKSPACE_HALF_M` of the comfort TCP, orientation held at ``IKConfig.tcp_rpy_rad``.
- ``ik_solve_cold`` [ms]: one solve seeded at the comfort posture toward a random target in
  the same box (orientation held, no restarts): the first tick after a reset.
- ``*_converged_fraction`` and ``*_iterations_mean``: how those solves ended.

Usage: ``python -m rtdom.benchmarks.kinematics --iterations 2000 --json out.json``.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from rtdom.benchmarks.common import parser
from rtdom.motion.description import ARMS
from rtdom.motion.kinematics import COMFORT_TCP_M, YumiKinematics
from rtdom.stats import Report

#: Per-axis standard deviation of the per-tick target step [m].
TICK_STEP_SIGMA_M = 0.004
#: Half-size of the box around the comfort TCP that targets stay in [m].
WORKSPACE_HALF_M = 0.10
SMOKE_ITERATIONS = 20
WARMUP_CALLS = 20
SEED = 20240


def _time_calls(fn: Callable[[int], object], n: int, scale: float) -> np.ndarray:
    """Run ``fn(i)`` for i in range(n); per-call durations in units of ``1/scale`` s."""
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter_ns()
        fn(i)
        out[i] = (time.perf_counter_ns() - t0) * 1e-9 * scale
    return out


def main(argv: list[str] | None = None) -> int:
    p = parser("YuMi FK, Jacobian and single-arm IK latency (pinocchio)")
    p.add_argument("--iterations", type=int, default=2000, help="calls timed per metric")
    p.add_argument("--smoke", action="store_true", help=f"tiny run ({SMOKE_ITERATIONS} calls)")
    args = p.parse_args(argv)
    n = SMOKE_ITERATIONS if args.smoke else args.iterations
    if n < 1:
        p.error("--iterations must be >= 1")

    kin = YumiKinematics()
    rng = np.random.default_rng(SEED)
    arms = [ARMS[i % 2] for i in range(n)]
    q_rand = [rng.uniform(kin.lower_rad(a), kin.upper_rad(a)) for a in arms]
    centre = {a: np.asarray(COMFORT_TCP_M[a]) for a in ARMS}

    for i in range(WARMUP_CALLS):
        kin.fk(arms[i % n], q_rand[i % n])
        kin.jacobian(arms[i % n], q_rand[i % n])

    report = Report(
        "kinematics",
        {"iterations": n, "tick_step_sigma_m": TICK_STEP_SIGMA_M, "box_half_m": WORKSPACE_HALF_M},
    )
    report.latency("fk", _time_calls(lambda i: kin.fk(arms[i], q_rand[i]), n, 1e6), "us")
    report.latency(
        "jacobian", _time_calls(lambda i: kin.jacobian(arms[i], q_rand[i]), n, 1e6), "us"
    )

    # Warm (per-tick) solves: a random walk of the target per arm, seeded by the last answer.
    q_now = {a: kin.comfort_posture(a) for a in ARMS}
    p_now = {a: kin.fk(a, q_now[a])[:3, 3] for a in ARMS}
    targets = []
    for a in arms:
        step = rng.normal(0.0, TICK_STEP_SIGMA_M, 3)
        p_next = np.clip(
            p_now[a] + step, centre[a] - WORKSPACE_HALF_M, centre[a] + WORKSPACE_HALF_M
        )
        p_now[a] = p_next
        targets.append(p_next)
    warm_conv = np.zeros(n, dtype=bool)
    warm_iters = np.zeros(n)

    def warm(i: int) -> None:
        a = arms[i]
        r = kin.ik(a, targets[i], q_now[a])
        q_now[a] = r.q_rad
        warm_conv[i] = r.converged
        warm_iters[i] = r.iterations

    report.latency("ik_solve", _time_calls(warm, n, 1e3), "ms")
    report.value("ik_solve_converged_fraction", float(warm_conv.mean()), "1")
    report.value("ik_solve_iterations_mean", float(warm_iters.mean()), "1")

    cold_targets = [centre[a] + rng.uniform(-WORKSPACE_HALF_M, WORKSPACE_HALF_M, 3) for a in arms]
    comfort = {a: kin.comfort_posture(a) for a in ARMS}
    cold_conv = np.zeros(n, dtype=bool)
    cold_iters = np.zeros(n)

    def cold(i: int) -> None:
        r = kin.ik(arms[i], cold_targets[i], comfort[arms[i]])
        cold_conv[i] = r.converged
        cold_iters[i] = r.iterations

    report.latency("ik_solve_cold", _time_calls(cold, n, 1e3), "ms")
    report.value("ik_solve_cold_converged_fraction", float(cold_conv.mean()), "1")
    report.value("ik_solve_cold_iterations_mean", float(cold_iters.mean()), "1")
    return report.finish(args.json)


if __name__ == "__main__":
    raise SystemExit(main())
