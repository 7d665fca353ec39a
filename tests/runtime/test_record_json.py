"""Recorded and served payloads and their JSON Schemas: what Foxglove Studio's and Lichtblick's
schema parser takes (one type per field, arrays of numbers or objects), and what a non-finite
number or a 2-D array becomes (rtdom.runtime.record_json's docstring)."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest

from rtdom.runtime.record_json import (
    TICK_DTYPE,
    TOPIC_TYPES,
    dataclass_schema,
    encode,
    from_payload,
    message_dict,
    schema_of_topic,
    tick_dict,
    tick_row,
    topic_dict,
)
from rtdom.transport.messages import GoalRequest, LoopStats, StateMsg
from rtdom.vocabulary import DaemonMode, GoalMode

SCALARS = {"boolean", "string", "number", "integer"}


def parse_like_the_viewer(schema: dict[str, Any], path: str = "") -> None:
    """Raise where the JSON Schema parser of Foxglove Studio and Lichtblick
    (packages/mcap-support/src/parseJsonSchema.ts) would: a field whose ``type`` is not one
    of its names (a list of types, none), an array item that is not a scalar or an object."""
    assert schema.get("type") == "object", f"{path}: not an object"
    for name, field in (schema.get("properties") or {}).items():
        where = f"{path}.{name}"
        kind = field.get("type")
        if isinstance(kind, str) and kind in SCALARS:
            continue
        if kind == "object":
            parse_like_the_viewer(field, where)
        elif kind == "array":
            items = field.get("items")
            assert isinstance(items, dict), f"{where}: array without an item schema"
            if items.get("type") == "object":
                parse_like_the_viewer(items, where)
            else:
                item = items.get("type")
                assert isinstance(item, str) and item in SCALARS, f"{where}: item type {item!r}"
        else:
            raise AssertionError(f"{where}: unsupported type {kind!r}")


@pytest.mark.parametrize("kind", ["tick", *TOPIC_TYPES])
def test_every_topic_schema_is_one_the_viewers_parse(kind: str) -> None:
    parse_like_the_viewer(schema_of_topic(kind)[1])


def test_an_episode_traces_result_schema_is_one_the_viewers_parse() -> None:
    from rtdom.tasks.study import EpisodeResult

    schema = dataclass_schema(EpisodeResult)
    parse_like_the_viewer(schema)
    assert schema["properties"]["errors"]["items"] == {"type": "number"}
    assert schema["properties"]["offsets_m"]["items"]["type"] == "object"  # rows


def test_the_checker_refuses_what_lichtblick_refused() -> None:
    bad = {"type": "object", "properties": {"feature_error": {"type": ["number", "null"]}}}
    with pytest.raises(AssertionError, match="feature_error"):
        parse_like_the_viewer(bad)
    nested = {"type": "array", "items": {"type": "array"}}
    with pytest.raises(AssertionError, match="targets"):
        parse_like_the_viewer({"type": "object", "properties": {"targets": nested}})


def _state(feature_error: float | None) -> StateMsg:
    q = np.zeros(7)
    stats = LoopStats(
        ticks=3,
        overruns=0,
        deadline_misses={"read": 0},
        last_compute_ms=1.0,
        prev_tick_latency_ms=2.0,
    )
    return StateMsg(3, 1, DaemonMode.IDLE, "fogpr", 0, feature_error, stats, q, q, q, q)


def test_a_missing_number_is_left_out_of_the_payload_not_null() -> None:
    assert "feature_error" not in topic_dict(_state(None))
    assert topic_dict(_state(0.25))["feature_error"] == 0.25
    assert message_dict(_state(None))["feature_error"] is None  # the plain form keeps it
    assert b"null" not in encode(topic_dict(_state(None)))


def test_a_goals_targets_go_as_rows_of_values() -> None:
    targets = np.array([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]])
    goal = GoalRequest(GoalMode.SEQUENCE, targets, 0.01, 10.0, "centroid")
    rows = topic_dict(goal)["targets"]
    assert rows == [{"values": [0.1, 0.2, 0.3]}, {"values": [0.4, 0.5, 0.6]}]
    assert message_dict(goal)["targets"] == targets.tolist()
    assert from_payload(topic_dict(goal))["targets"] == targets.tolist()


def test_a_tick_row_with_non_finite_values_reads_back_as_nan() -> None:
    row = np.zeros(1, dtype=TICK_DTYPE)[0]
    row["feature_error"] = np.nan
    row["q_target_rad"][0] = np.arange(7.0)
    row["tcp_cmd_m"][1] = [0.1, np.nan, 0.3]
    d = json.loads(encode(tick_dict(row)))
    assert "feature_error" not in d  # a number field: left out
    assert d["right_tcp_cmd_m"] == [0.1, None, 0.3]  # an array element: null, in place
    assert d["left_q_target_rad"] == list(range(7))
    back = np.zeros(1, dtype=TICK_DTYPE)[0]
    tick_row(d, back)
    assert math.isnan(back["feature_error"])
    assert back["tcp_cmd_m"][1][0] == 0.1 and math.isnan(back["tcp_cmd_m"][1][1])
    assert back["q_target_rad"][0].tolist() == list(range(7))
