"""The servo core: Ruckig per arm, the reference guard, the target watchdog (pure math, exact)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from rtdom.motion.description import ARMS, N_ARM_JOINTS, YUMI
from rtdom.motion.servo_core import CoreCounters, ServoCore, StepEvents
from rtdom.motion.smoothing import SmootherConfig, TargetStatus

DT_S = 0.004
DT_NS = 4_000_000
TIMEOUT_S = 0.1
LEFT = YUMI.arm("left")
Q0 = np.array([0.1, -0.5, 0.2, 0.3, 0.4, 0.5, 0.6])


def make_core(**kw: object) -> ServoCore:
    core = ServoCore(ARMS, SmootherConfig(), DT_S, **kw)  # type: ignore[arg-type]
    for i in range(len(ARMS)):
        core.seed(i, Q0)
    return core


def test_stale_targets_stop_the_arm_and_a_fresh_target_resumes() -> None:
    core = make_core(target_timeout_s=TIMEOUT_S)
    assert core.set_target(0, Q0 + 1.0, 0) is TargetStatus.ACCEPTED
    t = 0
    for _ in range(20):  # 80 ms: fresh
        t += DT_NS
        assert core.step(0, t) == StepEvents.NONE
    assert not core.stopping(0) and np.all(core.qd_ref_rad_s[0] > 0.0)
    t = round(TIMEOUT_S * 1e9) + DT_NS  # the newest target is now older than the timeout
    assert core.step(0, t) & StepEvents.TARGET_STALE
    assert core.stopping(0) and not core.has_target(0)
    assert core.counters[0].stale_stops == 1
    for _ in range(500):  # braking to rest; the watchdog fires once per stale run
        t += DT_NS
        assert not core.step(0, t) & StepEvents.TARGET_STALE
    assert core.at_rest(0) and core.counters[0].stale_stops == 1
    assert np.all(core.q_ref_rad[0] < Q0 + 1.0 - 0.1)  # stopped short
    core.set_target(0, Q0 + 1.0, t)
    core.step(0, t + DT_NS)
    assert not core.stopping(0) and np.all(core.qd_ref_rad_s[0] > 0.0)


def test_without_a_watchdog_an_old_target_is_tracked() -> None:
    core = make_core()
    core.set_target(0, Q0 + 0.2, 0)
    for k in range(1, 2000):
        assert core.step(0, k * 10**9) == StepEvents.NONE  # 1 s apart: no watchdog
    np.testing.assert_allclose(core.q_ref_rad[0], Q0 + 0.2, atol=1e-9)
    assert core.counters[0].stale_stops == 0


def test_references_stay_within_the_limits_and_the_per_cycle_step() -> None:
    cfg = SmootherConfig()
    core = make_core()
    assert core.set_target(0, LEFT.upper_rad + 3.0, 0) is TargetStatus.CLAMPED
    refs = [core.q_ref_rad[0].copy()]
    for k in range(1, 3000):
        core.step(0, k * DT_NS)
        refs.append(core.q_ref_rad[0].copy())
    sent = np.array(refs)
    assert np.all(sent <= LEFT.upper_rad) and np.all(sent >= LEFT.lower_rad)
    v_max = np.asarray(cfg.max_velocity_rad_s)
    assert np.all(np.abs(np.diff(sent, axis=0)) <= v_max * DT_S * (1 + 1e-6) + 1e-12)
    np.testing.assert_allclose(sent[-1], LEFT.upper_rad - cfg.limit_margin_rad, atol=1e-6)
    c = core.counters[0]
    assert c.targets_clamped == 1 and c.guard_clamps == 0 and c.steps == 2999


def test_non_finite_targets_are_refused_and_the_previous_one_kept() -> None:
    core = make_core()
    core.set_target(1, Q0 + 0.1, 0)
    bad = Q0.copy()
    bad[3] = math.nan
    assert core.set_target(1, bad, 1) is TargetStatus.REFUSED
    np.testing.assert_array_equal(core.smoothers[1].target_rad, Q0 + 0.1)
    core.refuse_misshaped()
    assert core.counters[1].targets_refused == 1 and core.counters[0].targets_refused == 1


def test_seed_clips_into_the_limits_and_holds_there() -> None:
    core = ServoCore(ARMS, SmootherConfig(), DT_S)
    beyond = LEFT.upper_rad + 0.01  # measured a little beyond (within the feedback margin)
    core.seed(0, beyond, np.full(N_ARM_JOINTS, 100.0))  # and moving faster than Ruckig may
    np.testing.assert_array_equal(core.q_ref_rad[0], LEFT.upper_rad)
    assert not core.has_target(0)
    for k in range(1, 1000):
        core.step(0, k * DT_NS)
    assert core.at_rest(0)
    np.testing.assert_allclose(core.q_ref_rad[0], LEFT.upper_rad, atol=1e-9)  # braked back


def test_hold_sets_the_reference_without_stepping() -> None:
    core = make_core()
    core.hold(0, LEFT.lower_rad - 1.0)
    np.testing.assert_array_equal(core.q_ref_rad[0], LEFT.lower_rad)
    np.testing.assert_array_equal(core.qd_ref_rad_s[0], 0.0)
    assert core.counters[0].steps == 0


def test_a_backend_can_own_the_counters() -> None:
    @dataclass
    class Mine(CoreCounters):
        replies: int = 0

    mine = [Mine(), Mine()]
    core = ServoCore(ARMS, SmootherConfig(), DT_S, counters=mine)
    core.step(1, DT_NS)
    assert mine[1].steps == 1 and mine[1].as_dict()["replies"] == 0
    with pytest.raises(ValueError, match="counters"):
        ServoCore(ARMS, SmootherConfig(), DT_S, counters=mine[:1])
    with pytest.raises(ValueError, match="target_timeout_s"):
        ServoCore(ARMS, SmootherConfig(), DT_S, target_timeout_s=0.0)


def test_the_reference_guard_follows_the_bring_up_speed_scale() -> None:
    # The guard refuses a reference step no scaled joint can make in one cycle.
    full = ServoCore(ARMS, SmootherConfig(), DT_S)
    slow = ServoCore(ARMS, SmootherConfig(speed_scale=0.1), DT_S)
    for g_full, g_slow in zip(full.guards, slow.guards, strict=True):
        np.testing.assert_allclose(g_slow.max_step, 0.1 * g_full.max_step)
