"""SafetyEnvelope: each limit on its own, then thousands of adversarial inputs."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from rtdom.motion.config import EnvelopeConfig
from rtdom.motion.envelope import EnvelopeFlag, SafetyEnvelope

CFG = EnvelopeConfig()
STEP = CFG.max_step_m
POS_ATOL_M = 1e-12  # rounding allowance on box and step bounds [m]
SEP_ATOL_M = 1e-9  # rounding allowance on the separation band [m]

# Home-like TCPs: 0.40 m forward, ±0.15 m to the side, 0.25 m up (separation 0.30 m).
HOME = np.array([0.40, 0.15, 0.25, 0.40, -0.15, 0.25])


def env(**overrides: object) -> SafetyEnvelope:
    return SafetyEnvelope(dataclasses.replace(CFG, **overrides))  # type: ignore[arg-type]


def sep(tcp: np.ndarray) -> float:
    return float(np.linalg.norm(tcp[:3] - tcp[3:]))


def test_small_request_passes_unchanged() -> None:
    dr = np.array([0.001, -0.002, 0.001, 0.002, 0.0, -0.001])
    res = SafetyEnvelope(CFG).limit(HOME, dr)
    assert res.flags == EnvelopeFlag.NONE and not res.limited
    np.testing.assert_allclose(res.dr_m, dr, atol=1e-15)


def test_two_by_three_layout_is_accepted() -> None:
    dr = np.array([0.001, 0.0, 0.0, 0.0, 0.0, 0.001])
    res = SafetyEnvelope(CFG).limit(HOME.reshape(2, 3), dr.reshape(2, 3))
    np.testing.assert_allclose(res.dr_m, dr, atol=1e-15)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_request_holds(bad: float) -> None:
    dr = np.full(6, 0.001)
    dr[4] = bad
    res = SafetyEnvelope(CFG).limit(HOME, dr)
    assert res.flags == EnvelopeFlag.NONFINITE_DR and res.flags.held
    assert res.dr_m.tolist() == [0.0] * 6


def test_invalid_tcp_holds() -> None:
    tcp = HOME.copy()
    tcp[1] = math.nan
    res = SafetyEnvelope(CFG).limit(tcp, np.full(6, 0.001))
    assert res.flags == EnvelopeFlag.INVALID_TCP and res.flags.held
    assert res.dr_m.tolist() == [0.0] * 6
    tcp[1] = 1e6  # finite but absurd
    assert SafetyEnvelope(CFG).limit(tcp, np.zeros(6)).flags == EnvelopeFlag.INVALID_TCP


def test_step_is_shortened_keeping_its_direction() -> None:
    dr = np.array([0.03, 0.04, 0.0, 0.0, 0.0, 0.0])  # 5 cm left, nothing right
    res = SafetyEnvelope(CFG).limit(HOME, dr)
    assert res.flags == EnvelopeFlag.STEP_LEFT
    assert np.linalg.norm(res.dr_m[:3]) == pytest.approx(STEP, rel=1e-9)
    assert np.linalg.norm(res.dr_m[:3]) <= STEP
    np.testing.assert_allclose(res.dr_m[:3] / np.linalg.norm(res.dr_m[:3]), [0.6, 0.8, 0.0])
    assert res.dr_m[3:].tolist() == [0.0, 0.0, 0.0]


def test_box_clips_each_axis() -> None:
    tcp = HOME.copy()
    tcp[0] = tcp[3] = CFG.left_box_max_m[0] - 0.001  # 1 mm from the boxes' x limit
    res = SafetyEnvelope(CFG).limit(tcp, np.array([0.004, 0.0, 0.0, 0.0, 0.0, 0.0]))
    assert res.flags == EnvelopeFlag.BOX_LEFT
    assert tcp[0] + res.dr_m[0] == pytest.approx(CFG.left_box_max_m[0])


def test_huge_request_is_finite_box_and_step_limited() -> None:
    res = SafetyEnvelope(CFG).limit(HOME, np.array([1e30, -1e30, 1e30, 1e308, 1e308, -1e308]))
    assert np.all(np.isfinite(res.dr_m))
    assert res.flags & EnvelopeFlag.BOX_LEFT and res.flags & EnvelopeFlag.STEP_RIGHT
    assert np.linalg.norm(res.dr_m[:3]) <= STEP and np.linalg.norm(res.dr_m[3:]) <= STEP


def test_separation_max_stops_the_grippers_at_the_limit() -> None:
    e = env(max_step_m=0.05)
    # Each gripper moves 4 cm outward: 0.30 → 0.38 m, limit 0.34 m.
    res = e.limit(HOME, np.array([0.0, 0.04, 0.0, 0.0, -0.04, 0.0]))
    assert res.flags == EnvelopeFlag.SEPARATION_MAX
    assert res.separation_scale == pytest.approx(0.5, rel=1e-6)
    assert sep(HOME + res.dr_m) == pytest.approx(CFG.max_separation_m, abs=1e-9)
    assert sep(HOME + res.dr_m) <= CFG.max_separation_m


def test_moving_the_pair_together_is_never_limited_by_separation() -> None:
    dr = np.array([0.002, 0.004, -0.001, 0.002, 0.004, -0.001])
    tcp = HOME.copy()
    tcp[1], tcp[4] = 0.17, -0.17  # separation 0.34 m: exactly at the limit
    res = SafetyEnvelope(CFG).limit(tcp, dr)
    assert res.flags == EnvelopeFlag.NONE
    np.testing.assert_allclose(res.dr_m, dr, atol=1e-15)


def test_separation_min_is_checked_along_the_segment() -> None:
    # With a large step limit the grippers could swap sides in one tick: the end points
    # are 0.1 m apart but the straight path passes through contact. The envelope stops
    # them where the path first reaches 0.08 m.
    e = env(max_step_m=0.2, left_box_min_m=(0.2, -0.3, 0.05), right_box_max_m=(0.65, 0.3, 0.55))
    tcp = np.array([0.4, 0.05, 0.25, 0.4, -0.05, 0.25])
    res = e.limit(tcp, np.array([0.0, -0.1, 0.0, 0.0, 0.1, 0.0]))
    assert res.flags == EnvelopeFlag.SEPARATION_MIN
    assert res.separation_scale == pytest.approx(0.1, rel=1e-6)
    assert sep(tcp + res.dr_m) == pytest.approx(CFG.min_separation_m, abs=1e-9)


def test_outside_a_limit_the_envelope_creates_no_motion_and_allows_recovery() -> None:
    e = SafetyEnvelope(CFG)
    wide = HOME.copy()
    wide[1], wide[4] = 0.20, -0.20  # 0.40 m apart, beyond the 0.34 m limit
    wide[2] = 0.60  # left TCP above its box (z max 0.55)
    res = e.limit(wide, np.zeros(6))
    assert res.flags == EnvelopeFlag.NONE and res.dr_m.tolist() == [0.0] * 6
    # Further out is refused ...
    res = e.limit(wide, np.array([0.0, 0.002, 0.002, 0.0, -0.002, 0.0]))
    assert res.dr_m[2] == 0.0  # no higher above the box
    assert sep(wide + res.dr_m) <= sep(wide) + SEP_ATOL_M
    # ... back in is allowed.
    back = np.array([0.0, -0.002, -0.002, 0.0, 0.002, 0.0])
    res = e.limit(wide, back)
    assert res.flags == EnvelopeFlag.NONE
    np.testing.assert_allclose(res.dr_m, back, atol=1e-15)


def test_wrong_shapes_name_the_argument() -> None:
    e = SafetyEnvelope(CFG)
    with pytest.raises(ValueError, match="tcp_m"):
        e.limit(np.zeros(3), np.zeros(6))
    with pytest.raises(ValueError, match="dr_m"):
        e.limit(HOME, np.zeros(7))


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="left_box_max_m: x upper bound"):
        SafetyEnvelope(dataclasses.replace(CFG, left_box_max_m=(0.1, 0.45, 0.55)))
    with pytest.raises(ValueError, match="min_separation_m"):
        SafetyEnvelope(dataclasses.replace(CFG, min_separation_m=0.5))
    with pytest.raises(ValueError, match="max_step_m: must be finite"):
        SafetyEnvelope(dataclasses.replace(CFG, max_step_m=math.nan))


def _sample_tcp(rng: np.random.Generator) -> np.ndarray:
    """TCPs inside both boxes with a separation inside the band (rejection sampling)."""
    lo = np.array(CFG.left_box_min_m + CFG.right_box_min_m)
    hi = np.array(CFG.left_box_max_m + CFG.right_box_max_m)
    while True:
        tcp = rng.uniform(lo, hi)
        if CFG.min_separation_m <= sep(tcp) <= CFG.max_separation_m:
            return tcp


_SPECIALS = np.array([math.nan, math.inf, -math.inf, 1e30, -1e30, 1e308, -1e308, 5e-324, -0.0, 0.0])


def _sample_dr(rng: np.random.Generator, tcp: np.ndarray) -> np.ndarray:
    kind = rng.integers(6)
    if kind == 0:  # ordinary steps around the limit
        return rng.normal(0.0, STEP, 6)
    if kind == 1:  # large steps
        return rng.normal(0.0, 0.5, 6)
    if kind == 2:  # pull the grippers apart hard
        d = tcp[:3] - tcp[3:]
        return np.concatenate([d, -d]) * rng.uniform(0.0, 3.0)
    if kind == 3:  # push them together, past each other
        d = tcp[3:] - tcp[:3]
        return np.concatenate([d, -d]) * rng.uniform(0.0, 3.0)
    dr = rng.normal(0.0, 0.05, 6)  # sprinkle specials
    idx = rng.choice(6, size=rng.integers(1, 7), replace=False)
    dr[idx] = rng.choice(_SPECIALS, size=idx.size)
    return dr


def test_envelope_holds_whatever_it_is_fed() -> None:
    rng = np.random.default_rng(20240611)
    configs = [
        CFG,
        dataclasses.replace(CFG, max_step_m=0.1),  # steps large enough to cross the band
        dataclasses.replace(CFG, max_separation_m=0.25, min_separation_m=0.2),
    ]
    lo = np.array(CFG.left_box_min_m + CFG.right_box_min_m)
    hi = np.array(CFG.left_box_max_m + CFG.right_box_max_m)
    checked = 0
    for cfg in configs:
        e = SafetyEnvelope(cfg)
        for _ in range(2000):
            tcp = _sample_tcp(rng)
            if not cfg.min_separation_m <= sep(tcp) <= cfg.max_separation_m:
                continue
            dr = _sample_dr(rng, tcp)
            res = e.limit(tcp, dr)
            out = res.dr_m
            assert np.all(np.isfinite(out))
            if not np.all(np.isfinite(dr)):
                assert res.flags == EnvelopeFlag.NONFINITE_DR and not out.any()
            target = tcp + out
            assert np.all(target >= lo - POS_ATOL_M) and np.all(target <= hi + POS_ATOL_M)
            assert np.linalg.norm(out[:3]) <= cfg.max_step_m + POS_ATOL_M
            assert np.linalg.norm(out[3:]) <= cfg.max_step_m + POS_ATOL_M
            # The band holds at the target and along the way there.
            for a in np.linspace(0.0, 1.0, 11):
                s = sep(tcp + a * out)
                assert cfg.min_separation_m - SEP_ATOL_M <= s <= cfg.max_separation_m + SEP_ATOL_M
            checked += 1
    assert checked > 3000
