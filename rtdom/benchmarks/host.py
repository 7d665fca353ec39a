"""What the host did to the benchmark: CPU steal and CPU pressure, sampled beside a run.

A deadline miss on a virtual machine can come from the hypervisor: while the vCPU is
descheduled, nothing in the guest runs, whatever its priority. Linux counts that time as
*steal* (the 8th field of the ``cpu`` line of ``/proc/stat``, in USER_HZ ticks). The
guest's own contention shows in CPU pressure (``/proc/pressure/cpu``, PSI ``some``: the time
at least one runnable task waited for a CPU, in µs). :class:`HostSampler` reads both every
``period_s`` on a thread of the benchmark process (not one of the measured processes), and
:func:`attribute` sets them against the loop's miss ticks: how many misses fell in a sample
interval with steal, against how many of all ticks did. Misses that come from steal land in
steal intervals far more often than ticks do in general; misses of the code do not.

Either source may be missing (no PSI in the kernel, no ``/proc`` outside Linux): its column
is then NaN and the report says so. Resolution: steal is counted in 10 ms ticks (USER_HZ 100),
so a stall shorter than that may be missed or rounded up; PSI is in µs.
"""

from __future__ import annotations

import math
import os
import threading
import time
from pathlib import Path

import numpy as np

__all__ = ["HostSampler", "attribute", "read_psi_some_us", "read_steal_ticks"]

PROC_STAT = Path("/proc/stat")
PSI_CPU = Path("/proc/pressure/cpu")


def _text(path: Path, text: str | None) -> str | None:
    """``text``, or the file's text (None when it cannot be read)."""
    if text is not None:
        return text
    try:
        return path.read_text()
    except OSError:
        return None


def read_steal_ticks(text: str | None = None) -> float:
    """Steal time of all CPUs [USER_HZ ticks] from ``/proc/stat`` (or ``text``); NaN if the
    line or field is missing."""
    for line in (_text(PROC_STAT, text) or "").splitlines():
        parts = line.split()
        if parts and parts[0] == "cpu":
            return float(parts[8]) if len(parts) > 8 else math.nan
    return math.nan


def read_psi_some_us(text: str | None = None) -> float:
    """CPU pressure ``some`` total [µs] from ``/proc/pressure/cpu`` (or ``text``); NaN if
    the kernel has no PSI."""
    for line in (_text(PSI_CPU, text) or "").splitlines():
        if line.startswith("some "):
            for field in line.split()[1:]:
                key, _, value = field.partition("=")
                if key == "total":
                    return float(value)
    return math.nan


class HostSampler:
    """Samples (monotonic time [ns], steal [USER_HZ ticks], PSI some [µs]) every
    ``period_s`` on a daemon thread between :meth:`start` and :meth:`stop`."""

    def __init__(self, period_s: float = 0.05) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s: must be > 0 (got {period_s})")
        self.period_s = period_s
        self._rows: list[tuple[int, float, float]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="host-sampler", daemon=True)

    def start(self) -> HostSampler:
        self._thread.start()
        return self

    def _sample(self) -> None:
        self._rows.append((time.monotonic_ns(), read_steal_ticks(), read_psi_some_us()))

    def _run(self) -> None:
        self._sample()
        while not self._stop.wait(self.period_s):
            self._sample()

    def stop(self) -> np.ndarray:
        """Stop and return the samples, shape (n, 3): time [ns], steal, PSI."""
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._sample()
        return np.array(self._rows, dtype=np.float64).reshape(-1, 3)


def attribute(
    samples: np.ndarray, tick_start_ns: np.ndarray, miss: np.ndarray, *, user_hz: int | None = None
) -> dict[str, float]:
    """Set host stalls against miss ticks.

    A tick counts as *in steal* when steal grew over the sample interval that holds its
    start or the next one (a tick can cross a sample), and its PSI is the pressure of those
    two intervals [ms]. Returns: ``steal_ms`` over the samples, ``ticks``, ``misses``,
    ``ticks_in_steal``, ``misses_in_steal``, and the mean PSI stall of miss ticks and of all
    ticks (``psi_ms_misses``, ``psi_ms_ticks``). NaN where a source is missing or there are
    no misses.
    """
    hz = user_hz or os.sysconf("SC_CLK_TCK")
    t, steal, psi = samples[:, 0], samples[:, 1], samples[:, 2]
    nan = math.nan
    out = {
        "steal_ms": float(steal[-1] - steal[0]) * 1e3 / hz if len(t) > 1 else nan,
        "ticks": float(tick_start_ns.size),
        "misses": float(np.count_nonzero(miss)),
        "ticks_in_steal": nan,
        "misses_in_steal": nan,
        "psi_ms_ticks": nan,
        "psi_ms_misses": nan,
    }
    if len(t) < 3 or tick_start_ns.size == 0:
        return out
    # interval k is (t[k], t[k+1]]; the tick's interval and the one after it
    k = np.clip(np.searchsorted(t, tick_start_ns, side="left") - 1, 0, len(t) - 3)
    d_steal = steal[k + 2] - steal[k]
    d_psi = (psi[k + 2] - psi[k]) / 1e3
    miss = miss.astype(bool)
    if np.all(np.isfinite(d_steal)):
        in_steal = d_steal > 0
        out["ticks_in_steal"] = float(np.count_nonzero(in_steal))
        out["misses_in_steal"] = float(np.count_nonzero(in_steal & miss))
    if np.all(np.isfinite(d_psi)):
        out["psi_ms_ticks"] = float(d_psi.mean())
        if miss.any():
            out["psi_ms_misses"] = float(d_psi[miss].mean())
    return out
