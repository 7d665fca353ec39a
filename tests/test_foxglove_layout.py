"""The Foxglove layout ``configs/foxglove/rtdom.json``: current with its generator, and every
panel's topic and field is one that a recording or ``rtdom view`` carries."""

from __future__ import annotations

import json
import re
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))

import gen_foxglove_layout  # noqa: E402

from rtdom.config import Config  # noqa: E402
from rtdom.runtime.record_json import camera_topic, schema_of_topic, topics  # noqa: E402


def _strings(node: Any, key: str) -> Iterator[str]:
    if isinstance(node, dict):
        for k, v in node.items():
            if k == key and isinstance(v, str):
                yield v
            yield from _strings(v, key)
    elif isinstance(node, list):
        for v in node:
            yield from _strings(v, key)


def test_the_layout_file_is_current() -> None:
    assert gen_foxglove_layout.main(["--check"]) == 0


def test_every_plotted_path_names_a_field_of_its_topics_schema() -> None:
    cfg = Config()
    doc = json.loads(gen_foxglove_layout.LAYOUT_PATH.read_text(encoding="utf-8"))
    by_topic = {t: kind for kind, t in topics(cfg.robot, cfg.perception.name).items()}
    paths = list(_strings(doc, "value"))
    assert len(paths) > 10
    for path in paths:
        topic, _, fields = path.partition(".")
        assert topic in by_topic, path
        schema = schema_of_topic(by_topic[topic])[1]
        for name in re.sub(r"\[\d+\]", "", fields).split("."):
            props = schema.get("properties")
            if props is None:  # a map (deadline misses by stage): its keys are data
                break
            assert name in props, f"{path}: no field {name!r}"
            schema = props[name]
    assert set(_strings(doc, "imageTopic")) == {camera_topic(cfg.robot)}
    assert set(_strings(doc, "topicPath")) <= set(by_topic)


def _leaves(node: Any) -> Iterator[str]:
    if isinstance(node, str):
        yield node
    else:
        assert set(node) == {"direction", "first", "second", "splitPercentage"}, node
        assert node["direction"] in ("row", "column")
        assert 0 < node["splitPercentage"] < 100
        yield from _leaves(node["first"])
        yield from _leaves(node["second"])


def test_the_file_is_in_the_apps_import_format() -> None:
    """What the app's *Import layout* (and Lichtblick's) checks, and what makes panels draw:
    ``configById``, ``globalVariables`` and ``playbackConfig.speed`` present, the mosaic tree
    names each configured panel once, every plot series enabled."""
    doc = json.loads(gen_foxglove_layout.LAYOUT_PATH.read_text(encoding="utf-8"))
    assert isinstance(doc["configById"], dict) and isinstance(doc["globalVariables"], dict)
    assert isinstance(doc["playbackConfig"]["speed"], (int, float))
    leaves = list(_leaves(doc["layout"]))
    assert sorted(leaves) == sorted(doc["configById"])
    kinds = sorted(pid.split("!")[0] for pid in leaves)
    assert kinds == ["Image", "Plot", "Plot", "Plot", "Plot", "RawMessages", "StateTransitions"]
    for pid, cfg in doc["configById"].items():
        assert cfg["foxglovePanelTitle"] == cfg["lichtblickPanelTitle"] != ""
        if pid.startswith("Plot!"):
            assert all(p["enabled"] is True for p in cfg["paths"]), pid


def test_splits_keep_the_sdk_layouts_proportions() -> None:
    """Three equal columns become 33.3 % then 50 % of the rest."""
    doc = json.loads(gen_foxglove_layout.LAYOUT_PATH.read_text(encoding="utf-8"))
    root = doc["layout"]
    assert root["direction"] == "row" and root["splitPercentage"] == 33.333
    assert root["second"]["direction"] == "row" and root["second"]["splitPercentage"] == 50.0
    assert root["first"]["first"].startswith("Image!")
