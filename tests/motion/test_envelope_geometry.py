"""The envelope geometry the controller loop applies around the safety envelope: the leash
that bounds how far the command leads the arm, and sliding along the separation band."""

from __future__ import annotations

import dataclasses

import numpy as np

from rtdom.motion.config import EnvelopeConfig
from rtdom.motion.envelope import EnvelopeFlag, SafetyEnvelope, leash, slide_along_band

LEAD_M = 0.01
SEP_ATOL_M = 1e-9  # rounding allowance on the separation band [m]


def test_leash_pulls_a_command_that_leads_too_far_back_along_its_direction() -> None:
    r_meas = np.array([[0.40, 0.15, 0.25], [0.40, -0.15, 0.25]])
    r_cmd = r_meas.copy()
    r_cmd[0] += [0.03, 0.04, 0.0]  # 5 cm ahead: beyond the leash
    r_cmd[1] += [0.0, 0.0, 0.004]  # 4 mm ahead: within it
    right_before = r_cmd[1].copy()
    leash(r_cmd, r_meas, LEAD_M)
    lead = r_cmd[0] - r_meas[0]
    assert np.isclose(np.linalg.norm(lead), LEAD_M)
    assert np.allclose(lead / np.linalg.norm(lead), [0.6, 0.8, 0.0])  # same direction
    assert np.array_equal(r_cmd[1], right_before)  # within the leash: untouched


def _envelope() -> SafetyEnvelope:
    return SafetyEnvelope(dataclasses.replace(EnvelopeConfig(), max_step_m=0.01))


def test_a_step_stopped_at_the_upper_band_slides_along_it() -> None:
    cfg = EnvelopeConfig()
    env = _envelope()
    half = cfg.max_separation_m / 2
    r = np.array([[0.40, half, 0.25], [0.40, -half, 0.25]])  # at the upper bound
    dr = np.array([0.0, 0.004, 0.004, 0.0, 0.0, 0.0])  # outward (y) and up (z), left only
    res = env.limit(r, dr)
    assert res.flags & EnvelopeFlag.SEPARATION_MAX and res.separation_scale < 0.5
    assert slide_along_band(r, dr, res.flags)
    # The outward part is gone, the motion along the band is kept.
    assert dr[1] - dr[4] <= 0.0 and dr[2] > 0.003
    again = env.limit(r, dr)
    target = r + again.dr_m.reshape(2, 3)
    assert np.linalg.norm(target[0] - target[1]) <= cfg.max_separation_m + SEP_ATOL_M
    assert np.linalg.norm(again.dr_m) > 0.003  # the grippers still move


def test_motion_that_does_not_leave_the_band_is_not_changed() -> None:
    cfg = EnvelopeConfig()
    half = cfg.max_separation_m / 2
    r = np.array([[0.40, half, 0.25], [0.40, -half, 0.25]])
    inward = np.array([0.0, -0.002, 0.0, 0.0, 0.002, 0.0])
    before = inward.copy()
    assert not slide_along_band(r, inward, EnvelopeFlag.SEPARATION_MAX)
    assert np.array_equal(inward, before)
    assert not slide_along_band(np.zeros((2, 3)), inward, EnvelopeFlag.SEPARATION_MAX)
