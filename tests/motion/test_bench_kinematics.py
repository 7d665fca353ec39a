"""Smoke run of the kinematics benchmark: it runs, exits 0 and writes the required metrics."""

from __future__ import annotations

import json
from pathlib import Path

from rtdom.benchmarks.kinematics import main

REQUIRED = {"fk": "us", "jacobian": "us", "ik_solve": "ms", "ik_solve_cold": "ms"}


def test_kinematics_benchmark_smoke(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    assert main(["--smoke", "--json", str(out)]) == 0
    data = json.loads(out.read_text(encoding="utf-8"))
    assert "machine" in data
    metrics = data["metrics"]
    for name, unit in REQUIRED.items():
        m = metrics[name]
        assert m["unit"] == unit
        assert m["n"] == 20
        assert 0.0 < m["p50"] <= m["p99"] <= m["max"]
    # The per-tick solves are the daemon's case: they must all converge.
    assert metrics["ik_solve_converged_fraction"]["value"] == 1.0
