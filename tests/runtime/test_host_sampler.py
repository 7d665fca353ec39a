"""The benchmark's host sampler: steal and CPU pressure parsed, and set against miss ticks."""

from __future__ import annotations

import math
import time

import numpy as np

from rtdom.benchmarks.host import HostSampler, attribute, read_psi_some_us, read_steal_ticks

STAT = "cpu  929762 1486014 128264 1530832 3905 0 3811 2786 0 0\ncpu0 1 2 3 4 5 6 7 8 0 0\n"
PSI = "some avg10=97.54 avg60=55.52 avg300=47.62 total=7837300246\nfull avg10=0.00 total=0\n"


def test_steal_and_pressure_are_read_from_their_fields() -> None:
    assert read_steal_ticks(STAT) == 2786.0
    assert read_psi_some_us(PSI) == 7837300246.0
    assert math.isnan(read_steal_ticks("intr 1 2 3\n"))
    assert math.isnan(read_psi_some_us("full avg10=0.00 total=0\n"))


def test_misses_in_a_steal_interval_are_told_apart_from_the_ticks_in_general() -> None:
    # 50 ms samples over 2 s; steal grows by 3 ticks (30 ms) between 1.00 and 1.05 s only,
    # and the CPU pressure grows 5 ms in every interval, 20 ms more in that one.
    t = np.arange(0, 2.0001, 0.05) * 1e9
    steal = np.where(t > 1.0e9 + 1, 3.0, 0.0) + 100.0
    psi = 5e3 * np.arange(t.size) + np.where(t > 1.0e9 + 1, 20e3, 0.0)
    samples = np.column_stack([t, steal, psi])
    ticks = np.round(np.arange(60) * (1e9 / 30)).astype(np.int64)  # 30 Hz over 2 s
    miss = np.zeros(60, dtype=bool)
    miss[[31, 5]] = True  # one tick at 1.033 s (in steal), one at 0.167 s (not)
    out = attribute(samples, ticks, miss, user_hz=100)
    assert out["steal_ms"] == 30.0
    assert out["misses"] == 2 and out["misses_in_steal"] == 1
    # the ticks whose interval or the next one holds the steal: starts in (0.95, 1.05] s
    in_steal = (ticks > 0.95e9) & (ticks <= 1.05e9)
    assert out["ticks_in_steal"] == np.count_nonzero(in_steal)
    assert out["psi_ms_misses"] == (30.0 + 10.0) / 2
    assert out["psi_ms_ticks"] < out["psi_ms_misses"]


def test_the_sampler_takes_samples_until_stopped() -> None:
    sampler = HostSampler(period_s=0.01).start()
    time.sleep(0.1)
    rows = sampler.stop()
    assert rows.shape[1] == 3 and rows.shape[0] >= 3
    assert np.all(np.diff(rows[:, 0]) > 0)
