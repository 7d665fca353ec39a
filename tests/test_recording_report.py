"""Run recordings (MCAP) and the latency report built from them."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from rtdom.cli import main
from rtdom.runtime.deadline import Stage
from rtdom.runtime.recording import RECORDING_FILE, RunRecorder, read_messages, read_run
from rtdom.runtime.report import latency_metrics


def _record(run: Path, n: int, *, chunk_kb: int = 64) -> None:
    rng = np.random.default_rng(3)
    meta = {"rate_hz": 30.0, "config": "test"}
    with RunRecorder(run, meta, queue_len=n + 1, chunk_kb=chunk_kb) as rec:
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
            r["q_target_rad"][1, 3] = 0.25
            rec.commit()


def test_rows_round_trip_across_chunks(tmp_path: Path) -> None:
    n = 700  # about 500 B of JSON a row: several 64 kB chunks
    _record(tmp_path, n)
    header, rows = read_run(tmp_path)
    assert header["rate_hz"] == 30.0 and header["stages"][Stage.ACT] == "act"
    assert rows.size == n
    assert np.array_equal(rows["tick"], np.arange(n))
    assert rows["stage_ns"][0, Stage.IK] == -1  # a stage that did not run
    assert rows["stage_ns"][0, Stage.ACT] == 500_000
    assert rows["feature_error"][3] == 0.25 and np.isnan(rows["variance"][0])  # NaN as null
    assert rows["q_target_rad"][5, 1, 3] == 0.25


def test_a_recording_cut_short_reads_back_to_its_last_whole_chunk(tmp_path: Path) -> None:
    _record(tmp_path, 600, chunk_kb=8)
    path = tmp_path / RECORDING_FILE
    whole = path.read_bytes()
    # No footer, no summary, and half of the last chunk: what a killed daemon leaves.
    path.write_bytes(whole[: len(whole) * 2 // 3])
    _, rows = read_run(tmp_path)
    assert 100 < rows.size < 600
    assert np.array_equal(rows["tick"], np.arange(rows.size))  # a prefix, in order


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


def test_cli_report_on_a_folder_without_a_recording_fails_cleanly(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(["report", "latency", str(tmp_path)]) == 1
    assert "no recording.mcap" in capsys.readouterr().err


def test_a_failing_disk_stops_the_writer_and_the_loop_drops_and_counts(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path, {"rate_hz": 30.0}, queue_len=16, flush_s=0.01)

    def full(*_: object) -> None:
        raise OSError(28, "No space left on device")

    rec._file.flush = full  # type: ignore[method-assign]
    rec.row()
    rec.commit()
    deadline = time.monotonic() + 10.0
    while not rec.failed and time.monotonic() < deadline:
        time.sleep(0.01)
    assert "No space left" in rec.failed
    for _ in range(40):  # the ring fills (nobody drains it) and then drops; never blocks
        rec.row()
        rec.commit()
    assert rec.dropped == 40 - 16  # the first row was taken before the flush failed
    rec.close()  # does not raise


@dataclasses.dataclass(frozen=True)
class _Sample:
    stamp_s: float
    s: np.ndarray


def test_an_offline_writer_waits_for_room_and_loses_nothing(tmp_path: Path) -> None:
    """``block_when_full``: a producer far faster than the writer (a ring of 4, a writer that
    would wake every 10 s) waits instead of dropping; its own topic has its schema."""
    with RunRecorder(
        tmp_path,
        {"robot": "r"},
        queue_len=4,
        flush_s=10.0,
        file_name="offline.mcap",
        block_when_full=True,
        extra_topics={"sample": ("/r/sample", _Sample)},
        message_topics=False,
    ) as rec:
        for k in range(200):
            r = rec.row()
            r["tick"] = k
            rec.commit()
            assert rec.put("sample", _Sample(k / 30.0, np.full(3, float(k))), k)
    assert rec.dropped == 0 and rec.rows_written == 200 and rec.written == 200
    got: dict[str, list[bytes]] = {}
    schemas = {}
    for schema, ch, m in read_messages(tmp_path / "offline.mcap"):
        got.setdefault(ch.topic, []).append(m.data)
        schemas[ch.topic] = schema.name if schema is not None else ""
    assert schemas == {"/rtdom/r/tick": "rtdom.Tick", "/r/sample": "rtdom._Sample"}
    assert [json.loads(d)["s"][0] for d in got["/r/sample"]] == [float(k) for k in range(200)]
    _, rows = read_run(tmp_path / "offline.mcap")  # a file, not a run folder
    assert rows["tick"].tolist() == list(range(200))


def test_the_writer_holds_off_while_the_loop_is_in_a_tick(tmp_path: Path) -> None:
    # The writer's JSON encoding takes the GIL: it must run in the loop's slack only.
    rec = RunRecorder(tmp_path, {"rate_hz": 30.0}, queue_len=16, flush_s=0.01)
    rec.gate_timeout_s = 10.0  # longer than the test: only idle() can release the writer
    try:
        rec.busy()
        row = rec.row()
        row["tick"] = 1
        rec.commit()
        time.sleep(0.3)  # thirty flush intervals
        assert rec.rows_written == 0
        rec.idle()
        deadline = time.monotonic() + 5.0
        while rec.rows_written == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert rec.rows_written == 1
    finally:
        rec.close()
    _, rows = read_run(tmp_path)
    assert rows["tick"].tolist() == [1]
