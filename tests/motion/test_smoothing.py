"""Ruckig joint smoothing: limits, convergence, the documented stop, result-code mapping."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
import ruckig

from rtdom.motion.description import YUMI
from rtdom.motion.smoothing import (
    YUMI_VELOCITY_RAD_S,
    JointSmoother,
    SmootherConfig,
    StepResult,
    TargetStatus,
    classify_ruckig_error,
    stopping_time_s,
)
from rtdom.schema import ConfigError, build

DT_S = 0.004
REL_TOL = 1e-6  # Ruckig's own floating-point slack on its limits
ARM = YUMI.arm("left")


def _smoother(**kw: object) -> JointSmoother:
    cfg = SmootherConfig(**kw)  # type: ignore[arg-type]
    return JointSmoother.from_config(cfg, "left", dt_s=DT_S, q0=np.zeros(7))


def test_limits_never_exceeded_over_random_target_streams() -> None:
    cfg = SmootherConfig()
    sm = JointSmoother.from_config(cfg, "left", dt_s=DT_S, q0=np.zeros(7))
    v = np.asarray(cfg.max_velocity_rad_s)
    a = np.asarray(cfg.max_acceleration_rad_s2)
    j = np.asarray(cfg.max_jerk_rad_s3)
    rng = np.random.default_rng(7)
    n = 4000
    q = np.empty((n, 7))
    qd = np.empty((n, 7))
    qdd = np.empty((n, 7))
    for k in range(n):
        if k % 8 == 0:  # a new controller target every 32 ms (30 Hz), anywhere in range
            # Beyond the limits too: the smoother must clamp them.
            target = rng.uniform(ARM.lower_rad - 0.5, ARM.upper_rad + 0.5)
            sm.set_target(target)
        if k % 8 == 0 and rng.random() < 0.05:
            sm.stop()
        result = sm.step()
        assert not result.is_error, result
        q[k], qd[k], qdd[k] = sm.q_rad, sm.qd_rad_s, sm.qdd_rad_s2
    # Finite differences of the position are averages of velocity, acceleration and jerk.
    vel = np.diff(q, axis=0) / DT_S
    acc = np.diff(q, n=2, axis=0) / DT_S**2
    jerk = np.diff(q, n=3, axis=0) / DT_S**3
    assert np.all(np.abs(vel) <= v * (1 + REL_TOL) + 1e-9)
    assert np.all(np.abs(acc) <= a * (1 + REL_TOL) + 1e-6)
    assert np.all(np.abs(jerk) <= j * (1 + REL_TOL) + 1e-3)
    assert np.all(np.abs(qd) <= v * (1 + REL_TOL))
    assert np.all(np.abs(qdd) <= a * (1 + REL_TOL))
    assert np.all(q >= ARM.lower_rad) and np.all(q <= ARM.upper_rad)
    # The stream was demanding: joints came close to their velocity and acceleration limits.
    assert np.max(np.abs(vel) / v) > 0.9
    assert np.max(np.abs(acc) / a) > 0.9


def test_converges_to_target_and_finishes() -> None:
    sm = _smoother()
    target = np.array([0.5, -1.0, 0.4, 1.2, -0.8, 1.5, -0.6])
    assert sm.set_target(target) is TargetStatus.ACCEPTED
    for _ in range(5000):
        if sm.step() is StepResult.FINISHED:
            break
    assert sm.last_result is StepResult.FINISHED
    np.testing.assert_allclose(sm.q_rad, target, atol=1e-9)
    np.testing.assert_allclose(sm.qd_rad_s, 0.0, atol=1e-9)
    assert sm.at_rest


def test_set_target_clamps_into_limits_and_refuses_non_finite() -> None:
    sm = _smoother(limit_margin_rad=0.02)
    far = ARM.upper_rad + 1.0
    assert sm.set_target(far) is TargetStatus.CLAMPED
    np.testing.assert_allclose(sm.target_rad, ARM.upper_rad - 0.02)
    bad = np.full(7, np.nan)
    assert sm.set_target(bad) is TargetStatus.REFUSED
    np.testing.assert_allclose(sm.target_rad, ARM.upper_rad - 0.02)  # kept
    assert (sm.clamped_count, sm.refused_count) == (1, 1)
    with pytest.raises(ValueError, match="q_rad"):
        sm.set_target(np.zeros(6))


def test_stop_reaches_zero_velocity_within_the_theoretical_time() -> None:
    # Phase synchronisation: every joint cruises (zero acceleration) at the same time, so
    # the textbook jerk-limited stopping time applies to each joint.
    sm = _smoother(synchronization="phase")
    cfg = SmootherConfig()
    a = np.asarray(cfg.max_acceleration_rad_s2)
    j = np.asarray(cfg.max_jerk_rad_s3)
    sm.set_target(ARM.upper_rad)
    sm.reset(ARM.lower_rad + 0.05)
    sm.set_target(ARM.upper_rad - 0.05)
    for _ in range(2000):
        sm.step()
        if np.all(np.abs(sm.qdd_rad_s2) < 1e-9) and np.any(np.abs(sm.qd_rad_s) > 0.5):
            break
    else:
        pytest.fail("never reached a cruise phase")
    v0 = sm.qd_rad_s.copy()
    t_theory = max(stopping_time_s(v0[i], a[i], j[i]) for i in range(7))
    sm.stop()
    steps = 0
    while np.any(np.abs(sm.qd_rad_s) > 1e-9):
        sm.step()
        steps += 1
        assert steps * DT_S <= t_theory + DT_S, "stop took longer than the limits require"
    # ...and not (much) sooner: the stop is time-optimal, not a jump.
    assert steps * DT_S >= t_theory - 2 * DT_S
    assert sm.at_rest
    assert np.all(sm.q_rad <= ARM.upper_rad)


def test_stopping_time_formula() -> None:
    # Triangular (v <= a²/j) and trapezoidal acceleration profiles.
    assert math.isclose(stopping_time_s(0.2, 5.0, 50.0), 2 * math.sqrt(0.2 / 50.0))
    assert math.isclose(stopping_time_s(-1.5, 5.0, 50.0), 1.5 / 5.0 + 5.0 / 50.0)


def _snake(name: str) -> str:
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).upper()


def test_every_ruckig_result_code_is_mapped() -> None:
    for name, member in ruckig.Result.__members__.items():
        mapped = StepResult.from_ruckig(member)
        assert mapped.name == _snake(name)
        assert mapped.value == int(member)
        assert mapped.is_error == (int(member) < 0)
    # The C++ library's codes that ruckig 0.19.4's Python enum does not expose.
    assert StepResult.from_ruckig(2) is StepResult.PAUSED
    assert StepResult.from_ruckig(-101) is StepResult.ERROR_TRAJECTORY_DURATION
    assert StepResult.from_ruckig(-104) is StepResult.ERROR_ZERO_LIMITS
    assert StepResult.from_ruckig(-999) is StepResult.ERROR


@pytest.mark.parametrize(
    ("message", "expected"),
    [
        ("[ruckig] zero limits conflict in step 1, dof: 0", StepResult.ERROR_ZERO_LIMITS),
        (
            "[ruckig] error in step 1, dof: 3 input: ...",
            StepResult.ERROR_EXECUTION_TIME_CALCULATION,
        ),
        (
            "[ruckig] error in step 2 in dof: 1 for t sync",
            StepResult.ERROR_SYNCHRONIZATION_CALCULATION,
        ),
        (
            "[ruckig] error in time synchronization: 1.0",
            StepResult.ERROR_SYNCHRONIZATION_CALCULATION,
        ),
        (
            "[ruckig] target position nan of DoF 0 should be a valid number.",
            StepResult.ERROR_INVALID_INPUT,
        ),
        ("[ruckig] something new", StepResult.ERROR),
    ],
)
def test_ruckig_exception_messages_map_to_codes(message: str, expected: StepResult) -> None:
    assert classify_ruckig_error(message) is expected


def test_real_ruckig_exception_is_classified() -> None:
    r = ruckig.Ruckig(1, DT_S)
    inp, out = ruckig.InputParameter(1), ruckig.OutputParameter(1)
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [1.0], [1.0], [1.0]
    inp.target_position = [math.nan]
    with pytest.raises(ruckig.RuckigError) as info:
        r.update(inp, out)
    assert classify_ruckig_error(str(info.value)) is StepResult.ERROR_INVALID_INPUT


class _FailingRuckig:
    """Delegates to a real Ruckig but raises once, as an internal numerical failure would."""

    def __init__(self, inner: ruckig.Ruckig) -> None:
        self.inner = inner
        self.fail_next = False

    def update(self, inp: ruckig.InputParameter, out: ruckig.OutputParameter) -> ruckig.Result:
        if self.fail_next:
            self.fail_next = False
            raise ruckig.RuckigError("[ruckig] error in step 1, dof: 2 input: ...")
        return self.inner.update(inp, out)

    def reset(self) -> None:
        self.inner.reset()


def test_ruckig_error_falls_back_to_a_stop_and_is_reported() -> None:
    sm = _smoother()
    failing = _FailingRuckig(sm._ruckig)
    sm._ruckig = failing  # type: ignore[assignment]
    sm.set_target(np.full(7, 0.5))
    for _ in range(60):
        sm.step()
    assert np.any(np.abs(sm.qd_rad_s) > 0.1)  # moving
    failing.fail_next = True
    assert sm.step() is StepResult.ERROR_EXECUTION_TIME_CALCULATION
    assert sm.error_count == 1 and sm.last_error is StepResult.ERROR_EXECUTION_TIME_CALCULATION
    assert sm.stopping
    for _ in range(500):
        sm.step()
    assert sm.at_rest
    assert np.all(sm.q_rad < 0.5)  # stopped short of the target
    sm.set_target(np.full(7, 0.5))  # a new target resumes
    assert not sm.stopping
    for _ in range(2000):
        if sm.step() is StepResult.FINISHED:
            break
    np.testing.assert_allclose(sm.q_rad, 0.5, atol=1e-9)


def test_trajectory_beyond_hard_limits_is_positional_limits_error() -> None:
    sm = _smoother(limit_margin_rad=0.0)
    q = ARM.upper_rad - 0.02
    qd = np.zeros(7)
    qd[0] = 1.5  # toward joint_1's upper limit, too fast to stop within 0.02 rad
    sm.reset(q, qd)
    sm.set_target(ARM.upper_rad)
    assert sm.step() is StepResult.ERROR_POSITIONAL_LIMITS
    assert sm.stopping and sm.error_count == 1


def test_config_defaults_are_within_the_yumi_and_validated() -> None:
    cfg = SmootherConfig()
    assert all(
        v <= vmax for v, vmax in zip(cfg.max_velocity_rad_s, YUMI_VELOCITY_RAD_S, strict=True)
    )
    np.testing.assert_allclose(YUMI_VELOCITY_RAD_S, ARM.velocity_rad_s)
    with pytest.raises(ConfigError, match=r"max_velocity_rad_s\[3\]"):
        build(SmootherConfig, {"max_velocity_rad_s": [1.0, 1.0, 1.0, 7.5, 1.0, 1.0, 1.0]})
    with pytest.raises(ConfigError, match="max_jerk_rad_s3"):
        build(SmootherConfig, {"max_jerk_rad_s3": [0.0] * 7})
    with pytest.raises(ConfigError, match="synchronization"):
        build(SmootherConfig, {"synchronization": "sometimes"})


def test_constructor_rejects_bad_limits_naming_the_argument() -> None:
    with pytest.raises(ValueError, match="a_max"):
        JointSmoother(7, dt_s=DT_S, v_max=[1] * 7, a_max=[0] * 7, j_max=[1] * 7, q0=[0] * 7)
    with pytest.raises(ValueError, match="q0"):
        JointSmoother(7, dt_s=DT_S, v_max=[1] * 7, a_max=[1] * 7, j_max=[1] * 7, q0=[0] * 6)
    with pytest.raises(ValueError, match="dt_s"):
        JointSmoother(7, dt_s=0.0, v_max=[1] * 7, a_max=[1] * 7, j_max=[1] * 7, q0=[0] * 7)


@pytest.mark.parametrize("scale", [1.0, 0.25])
def test_the_bring_up_speed_scale_slows_every_joint_to_its_share(scale: float) -> None:
    cfg = SmootherConfig(speed_scale=scale)
    v_max, a_max, _ = cfg.scaled_limits()
    np.testing.assert_allclose(v_max, scale * np.asarray(cfg.max_velocity_rad_s))
    sm = JointSmoother.from_config(cfg, "left", dt_s=DT_S, q0=np.zeros(7))
    sm.set_target(np.array([1.5, -1.5, 1.5, 1.5, -1.5, 1.5, -1.5]))  # far: cruises at v_max
    peak_v = np.zeros(7)
    peak_a = np.zeros(7)
    for _ in range(3000):
        sm.step()
        peak_v = np.maximum(peak_v, np.abs(sm.qd_rad_s))
        peak_a = np.maximum(peak_a, np.abs(sm.qdd_rad_s2))
    assert np.all(peak_v <= v_max * (1 + REL_TOL))
    assert np.all(peak_a <= a_max * (1 + REL_TOL))
    # The slowest-to-arrive joint cruises at its (scaled) limit: the scale is the speed.
    assert np.max(peak_v / v_max) > 0.99
    if scale < 1.0:
        assert np.all(peak_v <= scale * np.asarray(cfg.max_velocity_rad_s) * (1 + REL_TOL))


def test_a_speed_scale_outside_0_1_is_refused() -> None:
    for bad in (0.0, 1.5):
        with pytest.raises(ConfigError, match="speed_scale"):
            build(SmootherConfig, {"speed_scale": bad})
