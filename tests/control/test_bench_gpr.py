"""Smoke run of the GPR benchmark: it runs, exits 0 and writes the required metrics."""

from __future__ import annotations

import json
from pathlib import Path

from rtdom.benchmarks.gpr import INPUT_DIMS, SIZES_M, STANDARD_SIZES_N, main


def test_gpr_benchmark_smoke(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    assert main(["--smoke", "--json", str(out)]) == 0
    data = json.loads(out.read_text(encoding="utf-8"))
    assert "machine" in data
    metrics = data["metrics"]
    for M in SIZES_M:
        for d in INPUT_DIMS:
            for kind in ("fogpr_update", "fogpr_predict", "sklearn_refit", "sklearn_predict"):
                m = metrics[f"{kind}_M{M}_d{d}"]
                assert m["unit"] == "us"
                assert 0.0 < m["p50"] <= m["p99"] <= m["max"]
            assert metrics[f"speedup_vs_sklearn_M{M}_d{d}"]["value"] > 0.0
    for N in STANDARD_SIZES_N:
        assert metrics[f"standard_update_N{N}_d6"]["unit"] == "us"
        assert metrics[f"standard_predict_N{N}_d6"]["p50"] > 0.0
    assert metrics["sklearn_refit_N2000_d6"]["p50"] > 0.0
    # the exactness figures are part of every run
    assert metrics["fogpr_mean_relerr_M300_d6"]["value"] < 1e-6
    assert metrics["fogpr_var_relerr_M300_d6"]["value"] < 1e-6
    assert metrics["gram_cond_M300_d6"]["value"] > 1e6
    assert 0.0 <= metrics["fogpr_inverse_refresh_fraction_M300_d6"]["value"] <= 1.0
