"""Draw a run's MCAP recording as the Foxglove layout's panels, into one PNG (matplotlib).

    .venv/bin/python tools/plot_run.py runs/run-20261217-221300 -o run.png
    .venv/bin/python tools/plot_run.py runs/demo/daemon view.mcap -o run.png

A stand-in for a screenshot of ``configs/foxglove/rtdom.json`` where the Foxglove app cannot
run (no GUI, no network): the same panels, drawn by rtdom from the MCAP files, in the
layout's arrangement: camera and events | feature error, mode, deadline misses and overruns
| joint targets of the left and the right arm. It is not what Foxglove renders.

Inputs: a run folder (its ``recording.mcap``) or MCAP files, any number; their messages are
merged on their log times (wall clock), as Foxglove merges files opened together. The plots
come from the tick rows (``/rtdom/{robot}/tick``: a daemon run, ``rtdom record``, an
evaluation episode's trace) or, in a file without them (``rtdom view --record``), from the
state messages. The camera panel shows the ``foxglove.CompressedImage`` nearest to
``--frame-at`` (default: the last), from ``rtdom view --record``'s file: the daemon's
recording holds no images; without one the panel says so.
"""

from __future__ import annotations

import argparse
import base64
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from rtdom.runtime.record_json import STAGE_NAMES  # noqa: E402
from rtdom.runtime.recording import RECORDING_FILE, read_messages  # noqa: E402

IMAGE_SCHEMA = "foxglove.CompressedImage"
ARMS = ("left", "right")


@dataclass
class Series:
    """What the panels plot, on one time axis (log time [s] after the first message)."""

    t_s: list[float] = field(default_factory=list)
    feature_error: list[float] = field(default_factory=list)
    mode: list[str] = field(default_factory=list)
    q_target_rad: dict[str, list[list[float]]] = field(
        default_factory=lambda: {a: [] for a in ARMS}
    )
    misses: dict[str, list[int]] = field(default_factory=dict)  # cumulative, per stage
    overruns: list[int] = field(default_factory=list)  # cumulative
    compute_ms: list[float] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.t_s)


@dataclass
class RunData:
    ticks: Series
    state: Series
    events: list[tuple[float, str]]
    images: list[tuple[float, bytes, str]]  # (t [s], data, format)
    t0_ns: int
    sources: list[str]


def _paths(inputs: list[str]) -> list[Path]:
    out = []
    for s in inputs:
        p = Path(s)
        if p.is_dir():
            p = p / RECORDING_FILE
        if not p.is_file():
            raise FileNotFoundError(f"{s}: no such MCAP file (or run folder with {RECORDING_FILE})")
        out.append(p)
    return out


def _num(x: Any) -> float:
    return float("nan") if x is None else float(x)


def _image(schema: Any, channel: Any, data: bytes) -> tuple[bytes, str] | None:
    """(compressed bytes, format) of a CompressedImage in JSON or protobuf (foxglove-sdk)."""
    if channel.message_encoding == "json":
        d = json.loads(data)
        return base64.b64decode(d["data"]), str(d.get("format", "jpeg"))
    if channel.message_encoding == "protobuf":
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

        pool = descriptor_pool.DescriptorPool()
        pending = list(descriptor_pb2.FileDescriptorSet.FromString(schema.data).file)
        while pending:  # dependencies first, whatever order the set lists them in
            fd = pending.pop(0)
            try:
                pool.Add(fd)
            except TypeError:
                pending.append(fd)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
        msg = cls.FromString(data)
        return bytes(msg.data), str(msg.format)
    return None


def load(inputs: list[str]) -> RunData:
    """Read the files (module docstring)."""
    raw: list[tuple[int, Any, Any, bytes]] = []
    paths = _paths(inputs)
    for path in paths:
        for schema, ch, m in read_messages(path):
            raw.append((m.log_time, schema, ch, m.data))
    if not raw:
        raise ValueError(f"{', '.join(map(str, paths))}: no messages")
    raw.sort(key=lambda r: r[0])
    t0 = raw[0][0]
    ticks, state = Series(), Series()
    events: list[tuple[float, str]] = []
    images: list[tuple[float, bytes, str]] = []
    for log_ns, schema, ch, data in raw:
        t = (log_ns - t0) / 1e9
        name = schema.name if schema is not None else ""
        if name == IMAGE_SCHEMA:
            img = _image(schema, ch, data)
            if img is not None:
                images.append((t, *img))
            continue
        if ch.message_encoding != "json":
            continue
        if name == "rtdom.Tick":
            d = json.loads(data)
            _tick(ticks, t, d)
        elif name == "rtdom.StateMsg":
            _state(state, t, json.loads(data))
        elif name == "rtdom.EventMsg":
            d = json.loads(data)
            events.append((t, f"{d.get('kind', '?')}: {d.get('text', '')}"))
    return RunData(ticks, state, events, images, t0, [str(p) for p in paths])


def _tick(s: Series, t: float, d: dict[str, Any]) -> None:
    prev = {k: v[-1] for k, v in s.misses.items()} if len(s) else dict.fromkeys(STAGE_NAMES, 0)
    s.t_s.append(t)
    s.feature_error.append(_num(d.get("feature_error")))
    s.mode.append(str(d.get("mode", "?")))
    for arm in ARMS:
        s.q_target_rad[arm].append([_num(x) for x in d.get(f"{arm}_q_target_rad", [None] * 7)])
    mask = int(d.get("miss_mask", 0))
    for i, stage in enumerate(STAGE_NAMES):
        s.misses.setdefault(stage, []).append(prev.get(stage, 0) + ((mask >> i) & 1))
    s.overruns.append((s.overruns[-1] if s.overruns else 0) + int(d.get("missed", 0)))
    s.compute_ms.append(_num(d.get("compute_ms")))


def _state(s: Series, t: float, d: dict[str, Any]) -> None:
    loop = d.get("loop") or {}
    s.t_s.append(t)
    s.feature_error.append(_num(d.get("feature_error")))
    s.mode.append(str(d.get("mode", "?")))
    for arm in ARMS:
        s.q_target_rad[arm].append([_num(x) for x in d.get(f"{arm}_q_target_rad", [None] * 7)])
    for stage, n in (loop.get("deadline_misses") or {}).items():
        s.misses.setdefault(stage, []).append(int(n))
    s.overruns.append(int(loop.get("overruns", 0)))
    s.compute_ms.append(_num(loop.get("last_compute_ms")))


def _mode_panel(ax: Any, s: Series) -> None:
    from matplotlib.patches import Patch

    names = sorted(set(s.mode))
    colours = {m: f"C{i % 10}" for i, m in enumerate(names)}
    t = np.asarray(s.t_s)
    start = 0
    for i in range(1, len(s) + 1):
        if i == len(s) or s.mode[i] != s.mode[start]:
            end = t[i] if i < len(s) else t[-1]
            width = max(end - t[start], 1e-3)
            ax.broken_barh([(t[start], width)], (0, 1), color=colours[s.mode[start]])
            start = i
    ax.set_yticks([])
    ax.set_ylim(0, 1)
    handles = [Patch(color=colours[m], label=m) for m in names]
    ax.legend(handles=handles, loc="lower left", bbox_to_anchor=(0, 1.0), fontsize=7, ncol=4)


def draw(run: RunData, out: Path, *, frame_at_s: float | None = None, title: str = "") -> Path:
    """The PNG of ``run`` (module docstring)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = run.ticks if len(run.ticks) else run.state
    source = "tick rows" if len(run.ticks) else "state messages"
    fig = plt.figure(figsize=(15, 8.2))
    gs = fig.add_gridspec(6, 3, width_ratios=[1.15, 1, 1], hspace=0.9, wspace=0.25)
    cam = fig.add_subplot(gs[0:4, 0])
    ev = fig.add_subplot(gs[4:6, 0])
    err = fig.add_subplot(gs[0:2, 1])
    mode = fig.add_subplot(gs[2:3, 1], sharex=err)
    miss = fig.add_subplot(gs[3:6, 1], sharex=err)
    joints = {"left": fig.add_subplot(gs[0:3, 2], sharex=err)}
    joints["right"] = fig.add_subplot(gs[3:6, 2], sharex=err)

    cam.set_title("camera", fontsize=10)
    cam.set_xticks([])
    cam.set_yticks([])
    if run.images:
        import cv2

        want = run.images[-1][0] if frame_at_s is None else frame_at_s
        t_img, data, _fmt = min(run.images, key=lambda im: abs(im[0] - want))
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        cam.imshow(bgr[:, :, ::-1])
        cam.set_title(f"camera ({IMAGE_SCHEMA}, t = {t_img:.1f} s)", fontsize=10)
    else:
        cam.text(
            0.5,
            0.5,
            "no camera images in these files\n(the daemon's recording holds none;\n"
            "rtdom view --record writes them)",
            ha="center",
            va="center",
            fontsize=9,
            transform=cam.transAxes,
        )

    ev.set_title("events", fontsize=10)
    ev.axis("off")
    lines = [f"{t:7.2f} s  {text}"[:70] for t, text in run.events[-9:]] or ["(no events)"]
    ev.text(0, 1, "\n".join(lines), va="top", family="monospace", fontsize=7)

    t = np.asarray(s.t_s)
    if len(s):
        err.plot(t, s.feature_error, lw=1.2, label=f"feature_error ({source})")
        finite = np.isfinite(np.asarray(s.feature_error))
        if finite.any() and np.nanmin(np.asarray(s.feature_error)[finite]) > 0:
            err.set_yscale("log")
        err.legend(fontsize=7)
        _mode_panel(mode, s)
        for stage in STAGE_NAMES:
            if stage in s.misses and len(s.misses[stage]) == len(s):
                miss.step(t, s.misses[stage], where="post", lw=1, label=f"misses {stage}")
        miss.step(t, s.overruns, where="post", lw=1.5, color="k", label="overruns")
        miss.set_ylabel("count since start", fontsize=8)
        miss.legend(fontsize=6, ncol=2, loc="upper left")
        cax = miss.twinx()
        cax.plot(t, s.compute_ms, lw=0.6, color="0.6")
        cax.set_ylabel("tick compute [ms] (grey)", fontsize=8)
        for arm, ax in joints.items():
            q = np.asarray(s.q_target_rad[arm], dtype=float)
            for j in range(q.shape[1]):
                ax.plot(t, q[:, j], lw=1, label=f"{arm}/joint_{j + 1}")
            ax.legend(fontsize=6, ncol=4, loc="upper left")
    err.set_title("feature error ‖s* − s‖", fontsize=10)
    mode.set_title("mode", fontsize=10, loc="right")
    miss.set_title("deadline misses and overruns", fontsize=10)
    for arm, ax in joints.items():
        ax.set_title(f"{arm} joint targets [rad]", fontsize=10)
    for ax in (miss, joints["right"]):
        ax.set_xlabel("time [s] (log time after the first message)", fontsize=8)
    for ax in (err, mode, miss, *joints.values()):
        ax.tick_params(labelsize=7)
    fig.suptitle(
        (title or ", ".join(run.sources))
        + "\ndrawn by tools/plot_run.py from the MCAP (matplotlib), the panels of "
        "configs/foxglove/rtdom.json; not a Foxglove screenshot",
        fontsize=9,
    )
    fig.savefig(out, dpi=72)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("inputs", nargs="+", help="run folders or MCAP files (merged)")
    p.add_argument("-o", "--output", required=True, help="PNG to write")
    p.add_argument("--frame-at", type=float, default=None, help="camera frame nearest this [s]")
    p.add_argument("--title", default="", help="title line (default: the input files)")
    a = p.parse_args(argv)
    try:
        run = load(a.inputs)
    except (FileNotFoundError, ValueError) as exc:
        print(f"plot_run: {exc}", file=sys.stderr)
        return 2
    path = draw(run, Path(a.output), frame_at_s=a.frame_at, title=a.title)
    print(
        f"wrote {path}: {len(run.ticks)} tick rows, {len(run.state)} states, "
        f"{len(run.events)} events, {len(run.images)} images"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
