"""Servo statistics for benchmarks (``rtdom servo --stats FILE``).

Each SIGUSR1 records a *mark* on the servo's loop thread after the current cycle (the time,
and per arm the backend's counters and, for a backend that replies to hardware such as EGM,
how many reply latencies were recorded so far); at exit the process writes ``FILE`` (npz: the
reply-latency samples per arm and the marks as JSON), so a benchmark can cut out the window
between two marks (:func:`read_servo_stats`). The handler only counts the request; nothing
is written during the loop.
"""

from __future__ import annotations

import io
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from rtdom.hal.base import ArmBackend
from rtdom.runtime.marks import Marks, write_atomic

__all__ = ["ServoStats", "read_servo_stats"]


class ServoStats(Marks):
    """SIGUSR1 marks (:class:`~rtdom.runtime.marks.Marks`) and, at exit, the stats file
    (module docstring). The loop polls with :meth:`snapshot` of its backend after each cycle;
    :meth:`write` saves the file atomically (temporary file + rename) after the loop."""

    def __init__(self, path: str | Path) -> None:
        super().__init__()
        self.path = Path(path)

    @staticmethod
    def snapshot(backend: ArmBackend) -> dict[str, Any]:
        """One mark: the time, the backend's counters per arm and, for a backend that replies
        to hardware (EGM), how many reply latencies each arm has recorded."""
        mark: dict[str, Any] = {"t_ns": time.monotonic_ns(), "counters": backend.counters_dict()}
        rings = {a: backend.latency_ring(a) for a in backend.arms}
        counts = {a: ring.count for a, ring in rings.items() if ring is not None}
        if counts:
            mark["latency_count"] = counts
        return mark

    def write(self, backend: ArmBackend) -> None:
        final = self.snapshot(backend)
        arrays: dict[str, np.ndarray] = {}
        for arm in backend.arms:
            ring = backend.latency_ring(arm)
            if ring is not None:
                arrays[f"latency_ns_{arm}"] = ring.samples_ns()
        doc = {"marks": self.marks, "final": final}
        arrays["meta"] = np.frombuffer(json.dumps(doc).encode("utf-8"), dtype=np.uint8)
        buf = io.BytesIO()
        # numpy's stub types **kwds as the keyword-only allow_pickle's bool.
        np.savez(buf, **arrays)  # type: ignore[arg-type]
        write_atomic(self.path, buf.getvalue())


def read_servo_stats(path: str | Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The marks document and the latency samples per arm [ns] of a ``--stats`` file.

    Latency samples are the newest ``len`` of ``final["latency_count"][arm]`` recorded, oldest
    first: sample ``i`` of the array is recording number ``count − len + i``.
    """
    with np.load(path, allow_pickle=False) as z:
        doc = json.loads(bytes(z["meta"]).decode("utf-8"))
        arrays = {k[len("latency_ns_") :]: z[k] for k in z.files if k.startswith("latency_ns_")}
    return doc, arrays
