"""Replay a recorded run's feature arrivals through the phase lock and the read stage's wait.

    .venv/bin/python tools/phase_replay.py RUN [RUN ...] [--setting Q,LEAD_MS,WAIT_MS[,old]] ...

RUN is a daemon run folder with ``daemon/recording.mcap`` (``tools/bench_loop.py --out DIR``
keeps one), recorded with the messages on (``[daemon] record_messages``, the default). The
feature messages' log times are their receive times at the daemon (monotonic clock, shifted
by the recording's epoch offset, which the first tick row gives back). Each setting replays
those arrivals through :class:`~rtdom.runtime.phase.ArrivalPhaseLock` and the read rule of
:meth:`rtdom.runtime.loop.ControllerLoop._newest_sample`: a frame in before the tick start is
taken at the start; else the tick waits up to ``WAIT_MS`` for one; and (unless the setting
ends in ``,old``, the rule before session 6) with periodic frames (the lock's spread under
the wait) an unread frame older than half a period at the start is last period's, so the
tick waits for the due one as well. ``feature_to_command`` is
then the take time minus the arrival plus a fixed 1.7 ms of compute (the calm runs' p50);
the first 150 ticks are left out, as the benchmark does.

Why: the benchmark's tail depends on a few late frames, and runs on this machine differ
more than the settings do; replaying the same arrivals compares the settings on identical
input (a ratio in one run). What it cannot show: how the schedule itself changes the
arrivals (a different tick placement moves the daemon's own load), and the frames the daemon
never took (two arrivals between ticks, or one the rule skipped) are not in the recording.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from rtdom.runtime.phase import ArrivalPhaseLock
from rtdom.runtime.recording import read_messages, read_run

PERIOD_NS = 33_333_333
COMPUTE_NS = 1_700_000
WARMUP_TICKS = 150


def arrivals(run: Path) -> np.ndarray:
    """Receive times [ns, monotonic] of the feature messages a run's daemon recorded."""
    _, rows = read_run(run / "daemon")
    recv: list[int] = []
    first_tick: int | None = None
    for _, channel, message in read_messages(run / "daemon" / "recording.mcap"):
        if channel.topic.endswith("/tick") and first_tick is None:
            first_tick = message.log_time
        elif "/features/" in channel.topic:
            recv.append(message.log_time)
    if first_tick is None or not recv:
        raise SystemExit(f"{run}: no tick rows or no feature messages in the recording")
    return np.sort(np.array(recv, dtype=np.int64) - (first_tick - int(rows["start_ns"][0])))


def replay(recv: np.ndarray, quantile: float, lead_ms: float, wait_ms: float, skip_old: bool):
    """``feature_to_command`` [ms] of every frame taken, after the warm-up."""
    lock = ArrivalPhaseLock(PERIOD_NS, quantile=quantile, margin_ns=round(lead_ms * 1e6))
    wait_ns, stale_ns = round(wait_ms * 1e6), PERIOD_NS // 2
    n, i, last, out = len(recv), 0, -1, []
    t = int(recv[0]) + 5_000_000
    while t < recv[-1]:
        while i + 1 < n and recv[i + 1] <= t:
            i += 1
        take, j = t, -1
        skip = skip_old and lock.spread_ns < wait_ns  # the daemon's frames_periodic
        if recv[i] <= t and i > last:
            j = i
            if skip and t - recv[i] > stale_ns and i + 1 < n and recv[i + 1] <= t + wait_ns:
                j = i + 1
                take = int(recv[j])
            elif skip and t - recv[i] > stale_ns:
                take = t + wait_ns  # waited in vain, then took the old one
        elif last + 1 < n and recv[last + 1] <= t + wait_ns:
            j = last + 1
            take = int(recv[j])
        if j >= 0:
            out.append(take + COMPUTE_NS - int(recv[j]))
            last = j
            lock.observe(int(recv[j]))
        nxt = t + PERIOD_NS
        t = nxt + lock.correction_ns(nxt)
    return np.array(out[WARMUP_TICKS:]) / 1e6


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("runs", nargs="+", type=Path, help="run folders (bench_loop --out)")
    p.add_argument(
        "--setting",
        action="append",
        default=None,
        help="Q,LEAD_MS,WAIT_MS[,old] (repeatable; default: the shipped one and 0.99,-3,7,old)",
    )
    p.add_argument("--json", default=None, help="write the figures as JSON")
    a = p.parse_args(argv)
    settings = a.setting or ["0.95,-3,7", "0.99,-3,7,old"]
    results = []
    for run in a.runs:
        recv = arrivals(run)
        for text in settings:
            parts = text.split(",")
            if len(parts) not in (3, 4) or (len(parts) == 4 and parts[3] != "old"):
                p.error(f"--setting {text!r}: expected Q,LEAD_MS,WAIT_MS[,old]")
            q, lead, wait = (float(x) for x in parts[:3])
            f2c = replay(recv, q, lead, wait, skip_old=len(parts) == 3)
            row = {
                "run": str(run),
                "setting": text,
                "p50_ms": float(np.percentile(f2c, 50)),
                "p99_ms": float(np.percentile(f2c, 99)),
                "over_8ms_pct": float(np.mean(f2c > 8.0) * 100),
            }
            results.append(row)
            print(
                f"{run}  {text:>16}  feature_to_command p50 {row['p50_ms']:.2f}  "
                f"p99 {row['p99_ms']:.2f} ms  > 8 ms {row['over_8ms_pct']:.1f} %"
            )
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
