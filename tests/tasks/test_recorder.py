"""Recording random end-effector motion in the simulated world (an MCAP file), and the
visual feedback dictionary built from it driving the towel to a goal in lockstep."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from rtdom.cli import main as cli_main
from rtdom.config import Config
from rtdom.control.dictionary import VisualFeedbackDictionary
from rtdom.runtime.goals import Goal
from rtdom.runtime.lockstep import make_lockstep
from rtdom.tasks.recorder import (
    RandomMotionController,
    RecordingError,
    read_recording,
    record_random_motion,
    sample_topic,
)
from rtdom.tasks.shapes import DEFAULT_OFFSETS_M, goal_from_offsets


def test_recording_holds_features_and_measured_tcps_inside_the_envelope(tmp_path: Path) -> None:
    cfg = Config()
    res = record_random_motion(cfg, tmp_path / "rec.mcap", 400, seed=2)
    rec = read_recording(res.path)
    assert rec.S.shape == (400, 4) and rec.R.shape == (400, 6)
    assert res.frames == 400 and res.targets > 2  # several random targets were visited
    assert rec.ticks == res.ticks == res.frames + res.invalid  # one tick row per tick
    assert bool(np.all(np.diff(rec.stamps) > 0.0))
    assert np.allclose(np.diff(rec.stamps), cfg.world.control_period_s)
    # The arms really moved, and stayed in the envelope's boxes (1 cm of tracking slack).
    assert float(np.ptp(rec.R, axis=0).min()) > 0.02
    env = cfg.envelope
    lo = np.concatenate([env.left_box_min_m, env.right_box_min_m]) - 0.01
    hi = np.concatenate([env.left_box_max_m, env.right_box_max_m]) + 0.01
    assert bool(np.all((lo <= rec.R) & (hi >= rec.R)))
    sep = np.linalg.norm(rec.R[:, :3] - rec.R[:, 3:], axis=1)
    assert sep.max() <= env.max_separation_m + 0.01 and sep.min() >= env.min_separation_m - 0.01
    assert rec.meta["features"] == list(cfg.perception.features) and rec.meta["seed"] == 2


def test_recording_reads_back_with_the_mcap_reader(tmp_path: Path) -> None:
    """Any MCAP reader opens it: a summary, a JSON Schema per channel, counts as recorded."""
    cfg = Config()
    res = record_random_motion(cfg, tmp_path / "rec.mcap", 60, seed=4)
    with open(res.path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        by_topic = {c.topic: c for c in summary.channels.values()}
        assert set(by_topic) == {sample_topic(cfg.robot), f"/rtdom/{cfg.robot}/tick"}
        for ch in by_topic.values():
            schema = summary.schemas[ch.schema_id]
            assert ch.message_encoding == "json" and schema.encoding == "jsonschema"
            assert json.loads(schema.data)["type"] == "object"
        counts = summary.statistics.channel_message_counts
        sample_ch = by_topic[sample_topic(cfg.robot)]
        assert counts[sample_ch.id] == res.frames == 60
        assert counts[by_topic[f"/rtdom/{cfg.robot}/tick"].id] == res.ticks
        f.seek(0)
        samples = [
            json.loads(m.data)
            for _, ch, m in make_reader(f).iter_messages(topics=[sample_ch.topic])
        ]
    props = json.loads(summary.schemas[sample_ch.schema_id].data)["properties"]
    assert set(samples[0]) == set(props) == {"stamp_s", "s", "r_m"}
    assert len(samples[0]["s"]) == 4 and len(samples[0]["r_m"]) == 6
    np.testing.assert_allclose(read_recording(res.path).S[0], samples[0]["s"])


def test_targets_respect_the_separation_band() -> None:
    lo = np.array([[0.3, 0.0, 0.1], [0.3, -0.3, 0.1]])
    hi = np.array([[0.5, 0.3, 0.3], [0.5, 0.0, 0.3]])
    c = RandomMotionController(4, lo, hi, step_m=0.003, seed=0, separation_m=(0.1, 0.2))
    for _ in range(50):
        t = c._draw().reshape(2, 3)
        assert 0.1 <= np.linalg.norm(t[0] - t[1]) <= 0.2
        assert bool(np.all((t >= lo) & (t <= hi)))
    with pytest.raises(ValueError, match="separation_m"):
        RandomMotionController(4, lo, hi, step_m=0.003, seed=0, separation_m=(0.2, 0.1))


def test_a_killed_recorder_leaves_a_file_readable_to_its_last_chunk(tmp_path: Path) -> None:
    out = tmp_path / "rec.mcap"
    argv = [sys.executable, "-m", "rtdom.cli", "record", "-o", str(out), "--frames", "100000"]
    proc = subprocess.Popen([*argv, "--chunk-kb", "8"], stderr=subprocess.DEVNULL)
    seen = 0
    try:
        deadline = time.monotonic() + 90.0
        while time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
            with contextlib.suppress(RecordingError):  # not yet a whole chunk on disk
                seen = read_recording(out).S.shape[0]  # the recorder is still writing
            if seen >= 50:
                break
        assert seen >= 50, "fewer than 50 frames on disk within 90 s"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
    rec = read_recording(out)  # no summary, no footer: every whole chunk still reads back
    assert rec.S.shape[0] >= seen and rec.R.shape == (rec.S.shape[0], 6)
    assert out.read_bytes()[-8:] != b"\x89MCAP0\r\n"  # really cut short: no closing magic


def test_dictionary_from_a_recording_drives_the_towel_to_the_goal(tmp_path: Path) -> None:
    """Paper pipeline: record random motion → build (K-means words) → sparse-coded control."""
    cfg = Config()
    rec_path = record_random_motion(cfg, tmp_path / "rec.mcap", 2000, seed=3).path
    model = tmp_path / "dict.rtdom"
    argv = ["train", "dictionary", str(rec_path), "-o", str(model), "--size", "100"]
    assert cli_main([*argv, "--pairs", "5000"]) == 0
    assert VisualFeedbackDictionary.load(model).size > 50
    c = cfg.controller
    dcfg = dataclasses.replace(
        cfg,
        controller=dataclasses.replace(
            c,
            name="dictionary",
            dictionary=dataclasses.replace(c.dictionary, model_path=str(model)),
        ),
    )
    goal = goal_from_offsets(dcfg, DEFAULT_OFFSETS_M)
    with make_lockstep(dcfg, seed=11) as run:
        assert run.loop.set_goal(Goal.single(goal, 0.003)) is None
        start = None
        for _ in range(300):
            run.step()
            if start is None:
                start = run.loop.out.feature_error
            if run.loop.goals.status.value == "reached":
                break
        assert start is not None and start > 0.03  # the goal was not where the towel started
        assert run.loop.goals.status.value == "reached"


def test_train_dictionary_refuses_a_corrupt_recording(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not a recording")
    assert cli_main(["train", "dictionary", str(bad), "-o", str(tmp_path / "d.rtdom")]) == 2
    err = capsys.readouterr().err
    assert "rtdom train dictionary:" in err and str(bad) in err and "not an MCAP file" in err
    assert not (tmp_path / "d.rtdom").exists()


def test_an_old_rtdom_recording_is_refused_with_what_to_do(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The format before MCAP (an npz of S, R, stamps): one line saying to record again."""
    old = tmp_path / "rec.rtdom"
    meta = json.dumps({"format": "rtdom-model", "version": 1, "kind": "recording"}).encode()
    with open(old, "wb") as f:
        np.savez(f, __meta__=np.frombuffer(meta, np.uint8), S=np.zeros((3, 4)))
    with pytest.raises(RecordingError, match="old .rtdom recording"):
        read_recording(old)
    assert cli_main(["train", "dictionary", str(old), "-o", str(tmp_path / "d.rtdom")]) == 2
    err = capsys.readouterr().err
    assert str(old) in err and "record it again with rtdom record" in err
