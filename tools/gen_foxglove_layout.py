"""Write the Foxglove layout ``configs/foxglove/rtdom.json`` from the recording's topic names.

    .venv/bin/python tools/gen_foxglove_layout.py          # rewrite the layout
    .venv/bin/python tools/gen_foxglove_layout.py --check  # exit 1 if it is stale

The layout is built with ``foxglove.layouts`` (foxglove-sdk) for the default robot and
feature (``yumi``, ``shape``), over the topics of :func:`rtdom.runtime.record_json.topics`, so
a renamed topic or field fails ``tests/test_foxglove_layout.py`` instead of leaving an empty
panel. Panels: the camera, the feature error, the joint targets of each arm, the mode (state
transitions), deadline misses and overruns, and the events.

The file is written in the layout format that the app's *Import layout* reads and its
*Export layout* writes (``configById``, ``layout`` as a react-mosaic tree,
``globalVariables``, ``userNodes``, ``playbackConfig``), which Lichtblick (the open-source
fork of Foxglove Studio) reads too, not in foxglove-sdk's own ``Layout.to_json`` format: that
one is for the SDK's notebook viewer, and Lichtblick rejects it ("missing or invalid fields:
configById, globalVariables, playbackConfig"). :func:`app_layout` converts: plot series get
``enabled`` and ``timestampMethod`` (a series without ``enabled`` is not drawn), a split of n
items becomes nested binary splits, and titles go under both apps' title keys.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path
from typing import Any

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
        config = fl.PlotConfig(
            paths=paths, show_legend=True, legend_display="left", sidebar_dimension=150
        )
        return fl.PlotPanel(title=title, config=config)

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


#: The config keys under which Foxglove and Lichtblick keep a panel's own title.
TITLE_KEYS = ("foxglovePanelTitle", "lichtblickPanelTitle")


def app_layout(sdk: dict[str, Any]) -> dict[str, Any]:
    """The app's import/export layout for a foxglove-sdk layout document (``Layout.to_json``)."""
    config_by_id: dict[str, Any] = {}

    def panel(node: dict[str, Any]) -> str:
        kind, cfg = node["panelType"], dict(node.get("config", {}))
        if kind in ("Plot", "StateTransitions"):
            cfg["paths"] = [
                {**p, "enabled": True, "timestampMethod": "receiveTime"}
                if kind == "Plot"
                else {**p, "timestampMethod": "receiveTime"}
                for p in cfg["paths"]
            ]
        if "title" in node:
            cfg.update({k: node["title"] for k in TITLE_KEYS})
        # stable ids: the same layout writes the same file
        digest = hashlib.sha1(f"{len(config_by_id)}:{kind}".encode()).hexdigest()[:7]
        pid = f"{kind}!{digest}"
        config_by_id[pid] = cfg
        return pid

    def tree(node: dict[str, Any]) -> Any:
        if node["type"] == "panel":
            return panel(node)
        if node["type"] != "split":
            raise ValueError(f"unsupported layout node {node['type']!r}")
        items = node["items"]
        subtrees = [tree(item["content"]) for item in items]
        weights = [float(item.get("proportion", 1)) for item in items]

        def split(k: int) -> Any:  # items k.. as a right-leaning binary tree
            if k == len(subtrees) - 1:
                return subtrees[k]
            return {
                "direction": node["direction"],
                "first": subtrees[k],
                "second": split(k + 1),
                "splitPercentage": round(100 * weights[k] / sum(weights[k:]), 3),
            }

        return split(0)

    layout = tree(sdk["content"])
    return {
        "configById": config_by_id,
        "globalVariables": sdk.get("variables", {}),
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": layout,
    }


def render() -> str:
    cfg = Config()
    doc = app_layout(json.loads(build(cfg.robot, cfg.perception.name).to_json()))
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
