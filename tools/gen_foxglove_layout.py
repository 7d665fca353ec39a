"""Write the Foxglove layout ``configs/foxglove/rtdom.json`` from the recording's topic names.

    .venv/bin/python tools/gen_foxglove_layout.py          # rewrite the layout
    .venv/bin/python tools/gen_foxglove_layout.py --check  # exit 1 if it is stale

The layout is built with ``foxglove.layouts`` (foxglove-sdk) for the default robot and
feature (``yumi``, ``shape``), over the topics of :func:`rtdom.runtime.record_json.topics`, so
a renamed topic or field fails ``tests/test_foxglove_layout.py`` instead of leaving an empty
panel. Panels: the camera, the feature error, the joint targets of each arm, the mode (state
transitions), deadline misses and overruns, and the events.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import foxglove.layouts as fl

from rtdom.config import Config
from rtdom.runtime.record_json import camera_topic, topics

ROOT = Path(__file__).resolve().parent.parent
LAYOUT_PATH = ROOT / "configs" / "foxglove" / "rtdom.json"


def build(robot: str, feature: str) -> fl.Layout:
    """The rtdom layout for ``robot`` and ``feature``."""
    t = topics(robot, feature)
    state, tick = t["state"], t["tick"]

    def plot(title: str, series: list[tuple[str, str]]) -> fl.PlotPanel:
        paths = [fl.PlotSeries(value=v, label=label) for v, label in series]
        return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=paths, show_legend=True))

    joints = [
        plot(
            f"{arm} joint targets [rad]",
            [(f"{state}.{arm}_q_target_rad[{j}]", f"{arm}/joint_{j + 1}") for j in range(7)],
        )
        for arm in ("left", "right")
    ]
    error = plot(
        "feature error ‖s* − s‖",
        [(f"{state}.feature_error", "state"), (f"{tick}.feature_error", "tick (recording)")],
    )
    misses = plot(
        "deadline misses and overruns",
        [
            (f"{state}.loop.overruns", "overruns"),
            *[
                (f"{state}.loop.deadline_misses.{stage}", f"misses {stage}")
                for stage in ("read", "act", "envelope", "ik", "write", "publish", "learn")
            ],
            (f"{tick}.compute_ms", "tick compute [ms] (recording)"),
        ],
    )
    mode = fl.StateTransitionsPanel(
        title="mode",
        config=fl.StateTransitionsConfig(
            paths=[
                fl.StateTransitionsSeries(value=f"{state}.mode", label="mode"),
                fl.StateTransitionsSeries(value=f"{tick}.mode", label="mode (recording)"),
            ]
        ),
    )
    camera = fl.ImagePanel(
        title="camera",
        config=fl.ImageConfig(image_mode=fl.ImageModeConfig(image_topic=camera_topic(robot))),
    )
    events = fl.RawMessagesPanel(
        title="events", config=fl.RawMessagesConfig(topic_path=t["events"])
    )

    def column(*panels: fl.BasePanel) -> fl.SplitContainer:
        return fl.SplitContainer(
            direction="column", items=[fl.SplitItem(content=p) for p in panels]
        )

    return fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(content=column(camera, events)),
                fl.SplitItem(content=column(error, mode, misses)),
                fl.SplitItem(content=column(*joints)),
            ],
        )
    )


def render() -> str:
    cfg = Config()
    doc = json.loads(build(cfg.robot, cfg.perception.name).to_json())
    return json.dumps(doc, indent=2, ensure_ascii=False) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="only check; exit 1 if stale")
    args = p.parse_args(argv)
    text = render()
    if args.check:
        current = LAYOUT_PATH.read_text(encoding="utf-8") if LAYOUT_PATH.exists() else ""
        if current != text:
            print(f"{LAYOUT_PATH} is stale: run tools/gen_foxglove_layout.py", file=sys.stderr)
            return 1
        return 0
    LAYOUT_PATH.parent.mkdir(parents=True, exist_ok=True)
    LAYOUT_PATH.write_text(text, encoding="utf-8")
    print(f"wrote {LAYOUT_PATH}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
