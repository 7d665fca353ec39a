"""Recording for the visual feedback dictionary: random end-effector motion in the simulated world.

Paper, section "Manipulation using the visual feedback dictionary": the dictionary is built
from a recorded stream of frame features ``s⁽ᵗ⁾`` and end-effector configurations ``r⁽ᵗ⁾``
made while the robot moves the object, "teleoperated or by random motion". Here the motion
is random and runs through the daemon's own pipeline in lockstep
(:func:`rtdom.runtime.lockstep.make_lockstep`): a goal-free
:class:`RandomMotionController` picks a target for each TCP uniformly inside the safety
envelope's box (shrunk by :data:`BOX_MARGIN_M`), with the two TCPs' distance inside the
envelope's separation band (the object is neither torn nor the grippers collided), and moves
the command toward it at most ``step_m`` per tick; a new target is drawn when both are
reached or after :data:`STALL_TICKS` ticks without getting 0.5 mm closer (IK or the
envelope can stop a move short). The envelope, the leash, the IK and Ruckig apply as in the daemon, so every
recorded configuration is one the robot can be commanded to.

Each tick records, after the world step: the configured features ``s`` (ground truth of the
marked points, or tracked from the rendered frame with ``tracked=True``, or image features),
``r`` = the measured TCP positions [left xyz, right xyz] in the robot base frame [m], and the
sim time [s]. Ticks whose features are invalid are skipped (counted).

File: MCAP (zstd chunks), written by the run recorder of every daemon run
(:class:`~rtdom.runtime.recording.RunRecorder`, its writer thread, in the mode that waits for
room instead of dropping: the lockstep loop runs faster than real time). It holds

- ``/rtdom/{robot}/record/sample`` (:class:`RecordedSample`, JSON with a JSON Schema): one
  message per valid frame, ``stamp_s``, ``s``, ``r_m``; log time = the frame's capture time;
- ``/rtdom/{robot}/tick``: the loop's tick row of every tick (joint targets, commanded TCPs,
  mode, envelope flags), as in a daemon run, so a recording opens in Foxglove with the
  layout ``configs/foxglove/rtdom.json`` and in ``tools/plot_run.py``;
- the metadata record ``rtdom.run``: ``kind = "dictionary_recording"``, features, frame, object,
  seed, step, the config.

A recorder that is killed leaves every chunk written before the kill readable (the MCAP
chunked layout, :func:`~rtdom.runtime.recording.read_messages`): at most the open chunk
(``chunk_kb``, 64 kB of JSON by default: a few dozen frames) is lost. :func:`read_recording` reads it back; an old
``.rtdom`` recording (the zip format before MCAP) is refused with a line saying to record it
again. Entry point :func:`main_record` (``rtdom record``); the dictionary is built from the
file by :func:`main_build_dictionary` (``rtdom train dictionary``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from rtdom.config import Config
from rtdom.config import load as load_config
from rtdom.control.base import ActionSource, Controller, StateCopy
from rtdom.control.modelfile import ModelFileError
from rtdom.runtime.recording import RunRecorder, read_messages, read_metadata

if TYPE_CHECKING:
    from rtdom.runtime.lockstep import LockstepRun
    from rtdom.runtime.loop_io import FeatureSample

__all__ = [
    "BOX_MARGIN_M",
    "STALL_TICKS",
    "RECORDING_KIND",
    "RandomMotionController",
    "RecordResult",
    "RecordedSample",
    "Recording",
    "RecordingError",
    "read_recording",
    "main_build_dictionary",
    "add_record_arguments",
    "main_record",
    "run_record",
    "record_random_motion",
]

#: Targets are drawn this far inside the envelope's box [m] (the leash and the box clamp
#: would otherwise stop the command on the boundary).
BOX_MARGIN_M = 0.01
#: Ticks without getting 0.5 mm closer to the target before a new one is drawn.
STALL_TICKS = 15
#: Progress that resets the stall count [m].
_PROGRESS_M = 5e-4


class RandomMotionController(Controller):
    """Goal-free random motion of both TCPs between uniformly drawn targets (module doc).

    Args:
        feature_dim: dimension of the features the loop hands to :meth:`act` (unused).
        box_lo, box_hi: per-arm target boxes, ``(2, 3)`` [m], base frame, rows left, right.
        step_m: largest command step per tick (norm over both TCPs) [m].
        seed: seed of the target draws.
        separation_m: ``(min, max)`` distance between the two target TCPs [m].
        script: optional ``(K, 6)`` TCP targets [m] followed one per tick before the first
            random target (a scripted start, e.g. the table tasks' crumpling motion); the
            command is still saturated to ``step_m``.
    """

    name = "random_motion"
    goal_free: ClassVar[bool] = True

    def __init__(
        self,
        feature_dim: int,
        box_lo: np.ndarray,
        box_hi: np.ndarray,
        *,
        step_m: float,
        seed: int,
        separation_m: tuple[float, float] = (0.0, math.inf),
        script: np.ndarray | None = None,
    ) -> None:
        super().__init__(feature_dim, 6, max_step_m=step_m)
        self._script = np.zeros((0, 6)) if script is None else np.asarray(script, dtype=float)
        if self._script.ndim != 2 or self._script.shape[1] != 6:
            raise ValueError(f"script: expected (K, 6) TCP targets, got {self._script.shape}")
        self._script_tick = 0
        if not 0.0 <= separation_m[0] < separation_m[1]:
            raise ValueError(f"separation_m: need 0 <= min < max (got {separation_m})")
        self._sep = (float(separation_m[0]), float(separation_m[1]))
        lo = np.asarray(box_lo, dtype=np.float64).reshape(2, 3)
        hi = np.asarray(box_hi, dtype=np.float64).reshape(2, 3)
        if not np.all(hi > lo):
            raise ValueError(f"box_lo, box_hi: need lo < hi on every axis (got {lo}, {hi})")
        self._lo, self._hi = lo, hi
        self._rng = np.random.default_rng(seed)
        self._r = StateCopy(6)
        self._target = self._draw()
        self._best = math.inf
        self._still = 0
        #: Targets drawn so far (the first included).
        self.targets_drawn = 1

    def _draw(self) -> np.ndarray:
        for _ in range(1000):
            t = self._rng.uniform(self._lo, self._hi)
            if self._sep[0] <= float(np.linalg.norm(t[0] - t[1])) <= self._sep[1]:
                return t.reshape(6)
        raise ValueError("box_lo, box_hi, separation_m: no target pair fits the band")

    def set_state(self, r: np.ndarray | None) -> None:
        self._r.set(r)

    def _act(self, s: np.ndarray, goal: np.ndarray, out: np.ndarray) -> tuple[float, ActionSource]:
        if not self._r.known:
            out[:] = 0.0
            return 0.0, ActionSource.HOLD
        if self._script_tick < len(self._script):
            np.subtract(self._script[self._script_tick], self._r.r, out=out)
            self._script_tick += 1
            return 0.0, ActionSource.MEAN
        np.subtract(self._target, self._r.r, out=out)
        dist = float(np.linalg.norm(out))
        if dist < self._best - _PROGRESS_M:
            self._best, self._still = dist, 0
        else:
            self._still += 1
        if dist < 0.5 * self.max_step_m or self._still >= STALL_TICKS:
            self._target = self._draw()
            self.targets_drawn += 1
            self._best, self._still = math.inf, 0
            np.subtract(self._target, self._r.r, out=out)
        return 0.0, ActionSource.MEAN  # the base class saturates to step_m

    def clear(self) -> None:
        """Nothing learned."""

    def _learn(self, ds: np.ndarray, dr: np.ndarray) -> None:
        """Nothing to learn: the motion is random by design."""


#: The ``kind`` of an ``rtdom record`` file in its ``rtdom.run`` metadata.
RECORDING_KIND = "dictionary_recording"
#: The first bytes of an MCAP file, and of the zip an old ``.rtdom`` recording was.
_MCAP_MAGIC = b"\x89MCAP0\r\n"
_ZIP_MAGIC = b"PK\x03\x04"


@dataclass(frozen=True)
class RecordedSample:
    """One recorded frame: sim time [s], features ``s`` [feature units], measured TCPs
    ``r_m`` = [left xyz, right xyz] in the robot base frame [m]."""

    stamp_s: float
    s: np.ndarray
    r_m: np.ndarray


def sample_topic(robot: str) -> str:
    """The topic of the recorded frames (:class:`RecordedSample`)."""
    return f"/rtdom/{robot}/record/sample"


class RecordResult:
    """What a recording run produced: the file, valid frames, invalid ticks skipped, random
    targets drawn, ticks recorded (every tick's row, valid or not)."""

    def __init__(self, path: Path, frames: int, invalid: int, targets: int, ticks: int = 0) -> None:
        self.path = path
        self.frames = frames
        self.invalid = invalid
        self.targets = targets
        self.ticks = ticks


class RecordingError(ValueError):
    """A recording that cannot be used; ``str()`` is ``"<path>: <reason>"``."""

    def __init__(self, path: str | os.PathLike[str], reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


@dataclass(frozen=True)
class Recording:
    """A recording read back: features ``S`` (N × D), measured TCPs ``R`` (N × 6) [m], sim
    stamps (N,) [s], the recorder's metadata, and the tick rows the file holds."""

    S: np.ndarray
    R: np.ndarray
    stamps: np.ndarray
    meta: dict[str, Any]
    ticks: int


def read_recording(path: str | os.PathLike[str]) -> Recording:
    """Read a file written by ``rtdom record`` (whole, or cut short by a kill).

    Raises :class:`RecordingError` naming the file: no such file, an old ``.rtdom``
    recording (record it again), not MCAP, not a recording of ``rtdom record``, no frames,
    frames of different sizes, non-finite values or decreasing stamps.
    """
    p = Path(path)
    if not p.is_file():
        raise RecordingError(p, "no such file")
    with open(p, "rb") as f:
        magic = f.read(len(_MCAP_MAGIC))
    if magic.startswith(_ZIP_MAGIC):
        raise RecordingError(
            p,
            "an old .rtdom recording (the format before MCAP); rtdom reads MCAP recordings "
            "only: record it again with rtdom record -o FILE.mcap",
        )
    if magic != _MCAP_MAGIC:
        raise RecordingError(p, "not an MCAP file (not written by rtdom record)")
    meta = read_metadata(p)
    if meta.get("kind") != RECORDING_KIND:
        raise RecordingError(
            p, f"not a recording of rtdom record (metadata kind {meta.get('kind')!r})"
        )
    topic = str(meta.get("sample_topic", sample_topic(str(meta.get("robot", "yumi")))))
    S: list[list[float]] = []
    R: list[list[float]] = []
    T: list[float] = []
    ticks = 0
    for _, ch, m in read_messages(p):
        if ch.topic == topic:
            d = json.loads(m.data)
            S.append(d["s"])
            R.append(d["r_m"])
            T.append(d["stamp_s"])
        elif ch.topic.endswith("/tick"):
            ticks += 1
    if not S:
        raise RecordingError(p, "holds no frames")
    try:
        S_a = np.array(S, dtype=np.float64)
        R_a = np.array(R, dtype=np.float64)
        t_a = np.array(T, dtype=np.float64)
    except (TypeError, ValueError) as exc:  # ragged rows or null values
        raise RecordingError(
            p, f"frames of different sizes or with missing values ({exc})"
        ) from None
    if S_a.ndim != 2 or R_a.ndim != 2 or R_a.shape[1] != 6:
        raise RecordingError(
            p, f"frames of shape s {S_a.shape}, r {R_a.shape}; expected (N, D), (N, 6)"
        )
    if not (np.isfinite(S_a).all() and np.isfinite(R_a).all() and np.isfinite(t_a).all()):
        raise RecordingError(p, "frames with NaN or inf")
    if t_a.size > 1 and not bool(np.all(np.diff(t_a) >= 0.0)):
        raise RecordingError(p, "stamps are not non-decreasing")
    return Recording(S_a, R_a, t_a, meta, ticks)


def _target_boxes(cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    env = cfg.envelope
    lo = np.array([env.left_box_min_m, env.right_box_min_m], dtype=np.float64) + BOX_MARGIN_M
    hi = np.array([env.left_box_max_m, env.right_box_max_m], dtype=np.float64) - BOX_MARGIN_M
    return lo, hi


def random_motion_controller(
    cfg: Config, dim: int, *, step_m: float, seed: int, script: np.ndarray | None = None
) -> RandomMotionController:
    """The recorder's random-target controller for ``cfg``'s envelope: targets in the boxes
    and the separation band, each shrunk by :data:`BOX_MARGIN_M` (after ``script``, if any)."""
    lo, hi = _target_boxes(cfg)
    env = cfg.envelope
    band = (env.min_separation_m + BOX_MARGIN_M, env.max_separation_m - BOX_MARGIN_M)
    return RandomMotionController(
        dim, lo, hi, step_m=step_m, seed=seed, separation_m=band, script=script
    )


@dataclass
class FrameTally:
    """What :func:`valid_frames` saw: valid samples yielded, invalid ones skipped."""

    valid: int = 0
    invalid: int = 0


def valid_frames(
    run: LockstepRun, frames: int, tally: FrameTally | None = None
) -> Iterator[FeatureSample]:
    """Step the started lockstep ``run`` and yield each valid feature sample, until
    ``frames`` were yielded or ``4·frames + 100`` ticks passed, counting in ``tally`` (the
    recorder's and the dictionary evaluation's collection loop)."""
    t = FrameTally() if tally is None else tally
    for _ in range(4 * frames + 100):
        if t.valid >= frames:
            return
        run.step()
        sample = run.features.latest()
        if not sample.valid:
            t.invalid += 1
            continue
        t.valid += 1
        yield sample


def record_random_motion(
    cfg: Config,
    path: str | Path,
    frames: int,
    *,
    seed: int = 0,
    step_m: float = 0.003,
    tracked: bool = False,
    chunk_kb: int = 64,
    progress: bool = False,
) -> RecordResult:
    """Record ``frames`` valid frames of random motion (module docstring) to ``path`` (MCAP).

    ``cfg``: world, perception (the features), envelope (the target boxes), loop and servo
    sections as the daemon uses them. Raises ValueError for bad arguments before anything
    runs. ``chunk_kb``: uncompressed MCAP chunk size [kB], what a killed recorder can lose.
    """
    from rtdom.runtime.lockstep import SIM_T0_NS, make_lockstep
    from rtdom.schema import to_dict

    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 2:
        raise ValueError(f"frames: must be an integer >= 2 (got {frames!r})")
    if not (step_m > 0.0 and math.isfinite(step_m)):
        raise ValueError(f"step_m: must be a positive number [m] (got {step_m!r})")
    if chunk_kb < 1:
        raise ValueError(f"chunk_kb: must be >= 1 (got {chunk_kb})")
    out = Path(path)
    if not out.parent.is_dir():
        raise ValueError(f"path: folder {out.parent} does not exist")
    from rtdom.perception.spec import build_feature_set

    # The feature dimension as the daemon computes it (points: one per configured marker).
    n_markers = len(cfg.perception.markers.colours_rgb)
    dim = build_feature_set(cfg.perception, n_points=n_markers).dim
    ctrl = random_motion_controller(cfg, dim, step_m=step_m, seed=seed)
    topic = sample_topic(cfg.robot)
    meta = {
        "kind": RECORDING_KIND,
        "robot": cfg.robot,
        "feature": cfg.perception.name,
        "rate_hz": cfg.loop.rate_hz,
        "controller": RandomMotionController.name,
        "sample_topic": topic,
        "features": list(cfg.perception.features),
        "frame": "robot base (yumi_base_link) [m]; r_m = [left TCP; right TCP] measured",
        "object": cfg.world.object,
        "seed": seed,
        "step_m": step_m,
        "tracked": tracked,
        "motion": "random targets in the envelope box",
        "config": to_dict(cfg),
    }
    recorder = RunRecorder(
        out.parent,
        meta,
        chunk_kb=chunk_kb,
        file_name=out.name,
        block_when_full=True,
        extra_topics={"sample": (topic, RecordedSample)},
        message_topics=False,
        epoch_offset_ns=time.time_ns() - SIM_T0_NS,  # log times: now + sim time
    )
    n = 0
    tally = FrameTally()
    try:  # from here the lockstep run closes the recorder (summary, footer) with the world
        run = make_lockstep(cfg, controller=ctrl, tracked=tracked, seed=seed, telemetry=recorder)
    except BaseException:
        recorder.close()
        raise
    t_print = time.monotonic()
    try:
        run.loop.start_command()
        for sample in valid_frames(run, frames, tally):
            # A new message per frame (the writer thread encodes it later): copies, frozen.
            msg = RecordedSample(
                run.world.time_s, sample.values.copy(), run.world.tcp_positions_base()
            )
            recorder.put("sample", msg, sample.stamp_ns)
            n += 1
            if progress and time.monotonic() - t_print > 2.0:
                t_print = time.monotonic()
                print(f"\r  recorded {n}/{frames}", end="", file=sys.stderr, flush=True)
    finally:
        run.close()
    if recorder.failed:
        raise OSError(recorder.failed)
    if n < 2:
        raise RuntimeError(f"recorded {n} valid frames ({tally.invalid} invalid)")
    if progress:
        print(file=sys.stderr)
    return RecordResult(out, n, tally.invalid, ctrl.targets_drawn, recorder.rows_written)


#: ``rtdom record``'s description (the CLI's subparser and :func:`main_record`).
RECORD_DESCRIPTION = (
    "Record random end-effector motion in the simulated world (features s, TCP positions r) "
    "for the visual feedback dictionary."
)


def add_record_arguments(p: argparse.ArgumentParser) -> None:
    """``rtdom record``'s flags (shared by the CLI's subparser and :func:`main_record`)."""
    p.add_argument("-o", "--output", required=True, help="recording to write (MCAP, *.mcap)")
    p.add_argument("--config", default=None, help="TOML config (default: the embedded default)")
    p.add_argument("--frames", type=int, default=2000, help="valid frames to record")
    p.add_argument("--seed", type=int, default=0, help="world and motion seed")
    p.add_argument("--step-mm", type=float, default=3.0, help="largest TCP step per tick [mm]")
    p.add_argument("--tracked", action="store_true", help="features from the rendered frame")
    p.add_argument("--chunk-kb", type=int, default=64, help="MCAP chunk [kB]: what a kill can lose")


def main_record(argv: Sequence[str]) -> int:
    """``rtdom record -o FILE [--config FILE] [--frames N] [--seed S] [--step-mm X] [--tracked]``."""
    p = argparse.ArgumentParser(prog="rtdom record", description=RECORD_DESCRIPTION)
    add_record_arguments(p)
    return run_record(p.parse_args(list(argv)))


def run_record(a: argparse.Namespace) -> int:
    """Run ``rtdom record`` with parsed arguments; the exit status."""
    try:
        cfg = Config() if a.config is None else load_config(a.config)
        res = record_random_motion(
            cfg,
            a.output,
            a.frames,
            seed=a.seed,
            step_m=a.step_mm * 1e-3,
            tracked=a.tracked,
            chunk_kb=a.chunk_kb,
            progress=True,
        )
    except ValueError as exc:
        print(f"rtdom record: {exc}", file=sys.stderr)
        return 2
    print(
        f"wrote {res.path}: {res.frames} frames ({res.invalid} invalid skipped), "
        f"{res.ticks} tick rows, {res.targets} random targets"
    )
    return 0


def main_build_dictionary(argv: Sequence[str]) -> int:
    """``rtdom train dictionary RECORDING -o MODEL [--size N] [--pairs M] [--seed S]``."""
    from rtdom.control.dictionary import VisualFeedbackDictionary

    p = argparse.ArgumentParser(
        prog="rtdom train dictionary",
        description="Build the visual feedback dictionary from a recording (paper, Algorithm "
        "'Building the visual feedback dictionary').",
    )
    p.add_argument("recording", help="MCAP file written by rtdom record")
    p.add_argument("-o", "--output", required=True, help="dictionary model file to write")
    p.add_argument("--size", type=int, default=100, help="N_dic: dictionary words")
    p.add_argument("--pairs", type=int, default=5000, help="random index pairs sampled")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(list(argv))
    try:
        rec = read_recording(a.recording)
        d = VisualFeedbackDictionary.build(
            rec.S,
            rec.R,
            n_dic=a.size,
            n_pairs=a.pairs,
            seed=a.seed,
            features=",".join(str(f) for f in rec.meta.get("features", [])),
            meta={"recording": str(a.recording), "object": rec.meta.get("object")},
        )
        path = d.save(a.output)
    except (ValueError, ModelFileError) as exc:  # RecordingError is a ValueError
        print(f"rtdom train dictionary: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}: {d.size} words of {d.feature_dim}-D Δs → {d.action_dim}-D Δr")
    return 0
