"""Recording random end-effector motion in the simulated world, and the visual feedback
dictionary built from it driving the towel to a goal in lockstep."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rtdom.cli import main as cli_main
from rtdom.config import Config
from rtdom.control.dictionary import VisualFeedbackDictionary
from rtdom.control.modelfile import read_recording
from rtdom.runtime.goals import Goal
from rtdom.runtime.lockstep import make_lockstep
from rtdom.tasks.recorder import RandomMotionController, record_random_motion
from rtdom.tasks.shapes import DEFAULT_OFFSETS_M, goal_from_offsets


def test_recording_holds_features_and_measured_tcps_inside_the_envelope(tmp_path: Path) -> None:
    cfg = Config()
    res = record_random_motion(cfg, tmp_path / "rec.rtdom", 400, seed=2, checkpoint_every=100)
    rec = read_recording(res.path)
    assert rec.S.shape == (400, 4) and rec.R.shape == (400, 6)
    assert res.frames == 400 and res.targets > 2  # several random targets were visited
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


def test_a_killed_recorder_leaves_its_last_complete_checkpoint(tmp_path: Path) -> None:
    out = tmp_path / "rec.rtdom"
    argv = [sys.executable, "-m", "rtdom.cli", "record", "-o", str(out), "--frames", "100000"]
    proc = subprocess.Popen([*argv, "--checkpoint-every", "50"], stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60.0
        while not out.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert out.exists(), "no checkpoint within 60 s"
        time.sleep(0.3)  # more checkpoints are being written when the kill comes
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=10)
    rec = read_recording(out)  # a complete file (the write is atomic), never a torn one
    assert rec.S.shape[0] >= 50 and rec.S.shape[0] % 50 == 0


def test_dictionary_from_a_recording_drives_the_towel_to_the_goal(tmp_path: Path) -> None:
    """Paper pipeline: record random motion → build (K-means words) → sparse-coded control."""
    cfg = Config()
    rec_path = record_random_motion(cfg, tmp_path / "rec.rtdom", 2000, seed=3).path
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
    bad = tmp_path / "bad.rtdom"
    bad.write_bytes(b"not a recording")
    assert cli_main(["train", "dictionary", str(bad), "-o", str(tmp_path / "d.rtdom")]) == 2
    err = capsys.readouterr().err
    assert "rtdom train dictionary:" in err and str(bad) in err
    assert not (tmp_path / "d.rtdom").exists()
