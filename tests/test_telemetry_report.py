"""Telemetry files and the latency report built from them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rtdom.cli import main
from rtdom.runtime.deadline import Stage
from rtdom.runtime.report import latency_metrics
from rtdom.runtime.telemetry import CHUNK_ROWS, TICK_DTYPE, TelemetryRecorder, read_run


def _record(run: Path, n: int) -> None:
    rng = np.random.default_rng(3)
    with TelemetryRecorder(run, {"rate_hz": 30.0, "config": "test"}) as rec:
        for k in range(n):
            r = rec.row()
            r["tick"] = k
            r["scheduled_ns"] = k * 33_333_333
            r["jitter_ns"] = int(rng.integers(0, 200_000))
            r["start_ns"] = r["scheduled_ns"] + r["jitter_ns"]
            r["compute_ns"] = 1_000_000 + k
            r["stage_ns"][Stage.ACT] = 500_000
            r["feature_to_command_ns"] = 2_000_000
            r["feature_error"] = 1.0 / (k + 1)
            r["miss_mask"] = 1 if k == 7 else 0
            rec.commit()
            rec.flush_if_due()


def test_rows_round_trip_across_chunks(tmp_path: Path) -> None:
    n = CHUNK_ROWS * 2 + 17
    _record(tmp_path, n)
    header, rows = read_run(tmp_path)
    assert header["rate_hz"] == 30.0 and header["stages"][Stage.ACT] == "act"
    assert rows.size == n
    assert np.array_equal(rows["tick"], np.arange(n))
    assert rows["stage_ns"][0, Stage.IK] == -1  # a stage that did not run
    assert rows["stage_ns"][0, Stage.ACT] == 500_000


def test_partial_trailing_record_is_ignored(tmp_path: Path) -> None:
    _record(tmp_path, 10)
    with open(tmp_path / "telemetry.bin", "ab") as f:
        f.write(b"\x00" * (TICK_DTYPE.itemsize // 2))  # a daemon killed mid-write
    _, rows = read_run(tmp_path)
    assert rows.size == 10


def test_metrics_count_misses_and_compute_latency(tmp_path: Path) -> None:
    _record(tmp_path, 100)
    _, rows = read_run(tmp_path)
    m = latency_metrics(rows)
    assert m["deadline_misses"]["value"] == 1
    assert m["feature_to_command"]["p50"] == 2.0
    assert m["stage_act"]["max"] == 0.5
    assert m["stage_ik"]["n"] == 0


def test_cli_report_writes_html_and_plots(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    _record(tmp_path, 300)
    assert main(["report", "latency", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "tick_jitter" in out and "feature_to_command" in out
    for name in (
        "latency.html",
        "jitter_hist.png",
        "stage_latency.png",
        "compute_error.png",
        "latency.json",
    ):
        assert (tmp_path / name).stat().st_size > 0
    assert "<table>" in (tmp_path / "latency.html").read_text(encoding="utf-8")


def test_cli_report_on_a_folder_without_telemetry_fails_cleanly(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(["report", "latency", str(tmp_path)]) == 1
    assert "no telemetry.json" in capsys.readouterr().err
