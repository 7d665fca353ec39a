"""Latency statistics and the figures report: machine facts, p50/p99/max, table and JSON.

Layer 0 (imports nothing of rtdom): the benchmarks, the telemetry latency report
(:mod:`rtdom.runtime.report`) and training/evaluation (:mod:`rtdom.tasks.dagger`) share it.
Benchmark-only plumbing (the ``--json`` argument parser) is :mod:`rtdom.benchmarks.common`.

JSON shape (DESIGN.md)::

    {"machine": {...}, "metrics": {"<name>": {"p50": x, "p99": x, "max": x, "unit": "us"},
                                   "<name>": {"value": x, "unit": "..."}}}
"""

from __future__ import annotations

import json
import os
import platform
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def machine_info() -> dict[str, Any]:
    """What the figures were measured on."""
    info: dict[str, Any] = {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "numpy": np.__version__,
    }
    if hasattr(os, "sched_getaffinity"):
        info["affinity_cpus"] = len(os.sched_getaffinity(0))
    for var in ("OPENBLAS_CORETYPE", "OMP_NUM_THREADS", "MUJOCO_GL"):
        if var in os.environ:
            info[var] = os.environ[var]
    return info


def latency_stats(samples: Sequence[float] | np.ndarray, unit: str) -> dict[str, Any]:
    """p50/p99/max (and mean, n) of latency samples already expressed in ``unit``."""
    a = np.asarray(samples, dtype=float)
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None, "mean": None, "n": 0, "unit": unit}
    return {
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "mean": float(a.mean()),
        "n": int(a.size),
        "unit": unit,
    }


def value(x: float | int, unit: str) -> dict[str, Any]:
    return {"value": x, "unit": unit}


class Report:
    """Collects metrics, prints a table, writes JSON. One per benchmark run."""

    def __init__(self, title: str, params: dict[str, Any] | None = None) -> None:
        self.title = title
        self.params = dict(params or {})
        self.metrics: dict[str, dict[str, Any]] = {}

    def latency(self, name: str, samples: Sequence[float] | np.ndarray, unit: str) -> None:
        self.metrics[name] = latency_stats(samples, unit)

    def value(self, name: str, x: float | int, unit: str) -> None:
        self.metrics[name] = value(x, unit)

    def print_table(self, file: Any = None) -> None:
        out = file or sys.stdout
        print(f"\n{self.title}", file=out)
        if self.params:
            print("  " + ", ".join(f"{k}={v}" for k, v in self.params.items()), file=out)
        width = max([len(n) for n in self.metrics] + [6])
        print(f"  {'metric':<{width}}  {'p50':>10} {'p99':>10} {'max':>10}  unit", file=out)
        for name, m in self.metrics.items():
            if "value" in m:
                print(f"  {name:<{width}}  {_fmt(m['value']):>32}  {m['unit']}", file=out)
            else:
                print(
                    f"  {name:<{width}}  {_fmt(m['p50']):>10} {_fmt(m['p99']):>10} "
                    f"{_fmt(m['max']):>10}  {m['unit']}",
                    file=out,
                )

    def to_json(self) -> dict[str, Any]:
        return {
            "benchmark": self.title,
            "params": self.params,
            "machine": machine_info(),
            "metrics": self.metrics,
        }

    def write_json(self, path: str | Path | None) -> None:
        if path is None:
            return
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_suffix(p.suffix + ".tmp")
        tmp.write_text(json.dumps(self.to_json(), indent=2) + "\n", encoding="utf-8")
        os.replace(tmp, p)

    def finish(self, json_path: str | Path | None) -> int:
        self.print_table()
        self.write_json(json_path)
        if json_path:
            print(f"\nwrote {json_path}")
        return 0


def _fmt(x: Any) -> str:
    if x is None:
        return "-"
    if isinstance(x, int):
        return str(x)
    if abs(x) >= 100:
        return f"{x:.1f}"
    if abs(x) >= 1:
        return f"{x:.3f}"
    return f"{x:.4g}"
