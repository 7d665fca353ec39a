"""Per-tick telemetry recorded to a file per run, written in the slack.

A run folder holds ``telemetry.bin`` (fixed-size little-endian records, :data:`TICK_DTYPE`,
appended in chunks) and ``telemetry.json`` (the dtype description, rate, config name and
start time; written first, so a killed daemon still leaves a readable file: a trailing
partial record is ignored on read).

Threading: :class:`TelemetryRecorder` is owned by the loop thread. ``record()`` fills the
next row of a preallocated chunk (no allocation); ``flush_if_due()`` writes a full chunk
and is called in the slack after the write. Nothing grows per tick.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from rtdom.runtime.deadline import N_STAGES, Stage

#: One row per controller tick. Times are ns on the monotonic clock unless noted.
TICK_DTYPE = np.dtype(
    [
        ("tick", "<i8"),  # tick index
        ("scheduled_ns", "<i8"),  # slot start on the absolute schedule
        ("start_ns", "<i8"),  # actual start
        ("jitter_ns", "<i8"),  # start - scheduled
        ("missed", "<i4"),  # cycles skipped before this tick (overrun)
        ("compute_ns", "<i8"),  # start → end of publish, minus the wait for a due frame
        ("wait_ns", "<i8"),  # read stage waiting for a due frame (phase-locked input)
        ("stage_ns", "<i8", (N_STAGES,)),  # per stage, order of Stage; -1 = did not run
        ("miss_mask", "<u2"),  # bit i = stage i missed its budget
        ("feature_age_ns", "<i8"),  # capture stamp → tick start; -1 = no features
        ("feature_to_command_ns", "<i8"),  # feature received → joint targets written; -1 = none
        ("feature_error", "<f8"),  # ‖s* − s‖ of the active target; NaN = no goal/features
        ("mode", "<u1"),  # DaemonMode index
        ("held", "<u1"),  # 1 = this tick commanded hold (zero δr)
        ("hold_reason", "<u1"),  # rtdom.runtime.modes.HoldReason value (0 = none)
        ("envelope_flags", "<u2"),  # EnvelopeFlag bits
        ("variance", "<f8"),  # controller's predictive variance (NaN if none)
    ]
)

CHUNK_ROWS = 256
STAGE_NAMES = [s.label for s in Stage]


class TelemetryRecorder:
    """Appends tick rows to ``<run_dir>/telemetry.bin`` in chunks of :data:`CHUNK_ROWS`."""

    def __init__(self, run_dir: Path | str, meta: dict[str, Any]) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        header = {
            "format": "rtdom-telemetry",
            "version": 3,
            "dtype": [list(d) for d in _dtype_descr()],
            "stages": STAGE_NAMES,
            "started_unix_s": time.time(),  # wall clock for humans only, never for control
            **meta,
        }
        tmp = self.run_dir / "telemetry.json.tmp"
        tmp.write_text(json.dumps(header, indent=2) + "\n", encoding="utf-8")
        os.replace(tmp, self.run_dir / "telemetry.json")
        self._file = open(self.run_dir / "telemetry.bin", "ab", buffering=0)  # noqa: SIM115
        self._chunk = np.zeros(CHUNK_ROWS, dtype=TICK_DTYPE)
        self._n = 0
        self.rows_written = 0

    def row(self) -> np.void:
        """The next row to fill (a view into the preallocated chunk)."""
        if self._n >= CHUNK_ROWS:  # nobody flushed in the slack: write now, keep every row
            self.flush()
        r = self._chunk[self._n]
        r["stage_ns"][:] = -1
        r["feature_age_ns"] = -1
        r["feature_to_command_ns"] = -1
        r["feature_error"] = np.nan
        r["variance"] = np.nan
        r["miss_mask"] = 0
        r["envelope_flags"] = 0
        r["held"] = 0
        r["hold_reason"] = 0
        r["missed"] = 0
        return r  # type: ignore[no-any-return]

    def commit(self) -> None:
        """Mark the row returned by :meth:`row` as complete."""
        self._n += 1

    @property
    def flush_due(self) -> bool:
        return self._n >= CHUNK_ROWS

    def flush(self) -> None:
        """Write the rows recorded so far (called in the slack, or at shutdown)."""
        if self._n:
            self._file.write(self._chunk[: self._n].tobytes())
            self.rows_written += self._n
            self._n = 0

    def flush_if_due(self) -> bool:
        if self.flush_due:
            self.flush()
            return True
        return False

    def close(self) -> None:
        if not self._file.closed:
            self.flush()
            self._file.close()

    def __enter__(self) -> TelemetryRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _dtype_descr() -> list[tuple[Any, ...]]:
    return [tuple(d) for d in TICK_DTYPE.descr]


def read_run(run_dir: Path | str) -> tuple[dict[str, Any], np.ndarray]:
    """Load a run's header and tick rows (a trailing partial record is dropped)."""
    run = Path(run_dir)
    header_path = run / "telemetry.json"
    if not header_path.exists():
        raise FileNotFoundError(f"{run}: no telemetry.json (is this an rtdom run folder?)")
    header = json.loads(header_path.read_text(encoding="utf-8"))
    if header.get("format") != "rtdom-telemetry" or header.get("version") != 3:
        raise ValueError(f"{header_path}: not an rtdom telemetry v3 header")
    raw = (run / "telemetry.bin").read_bytes() if (run / "telemetry.bin").exists() else b""
    n = len(raw) // TICK_DTYPE.itemsize
    rows = np.frombuffer(raw[: n * TICK_DTYPE.itemsize], dtype=TICK_DTYPE)
    return header, rows
