"""JSON for a run's messages: the same topics, payloads and schemas in a recording and live.

Recordings (:mod:`rtdom.runtime.recording`, MCAP) and the live view
(:mod:`rtdom.runtime.viewer`, Foxglove WebSocket) both carry each message as JSON
(``json`` message encoding) with a JSON Schema (``jsonschema``), so Foxglove shows every
topic without a plugin and one layout (``configs/foxglove/rtdom.json``) fits both.

Payloads (:func:`topic_dict`, :func:`tick_dict`): a message dataclass becomes an object of
its fields; arrays become lists of numbers (the joint targets ``left_q_target_rad[0]`` … are
plottable); enums become their value. The tick row (:data:`TICK_DTYPE`) becomes an object of
its columns, the per-stage durations keyed by stage name. Everything here allocates: it runs
on the recorder's writer thread and the viewer's thread, never in the loop.

The schemas are the subset that Foxglove Studio's JSON Schema parser, which Lichtblick keeps
(``packages/mcap-support/src/parseJsonSchema.ts``), accepts: one ``type`` per field and per
array item, arrays of numbers or of objects, never of arrays. With a type list such as
``["number", "null"]`` it refuses the whole topic (Lichtblick 1.28.1: "Unsupported type
["number","null"] for feature_error", and every plot of the tick, state, features and goal
topics stayed empty). So:

- a number field that is not finite is *left out* of the payload (JSON has no NaN; the
  field's schema is a plain ``number``, and no field is ``required``); readers take a
  missing field as NaN (:func:`tick_row`) or None (:func:`rtdom.tasks.study.read_trace`);
- an array *element* that is not finite is ``null``: the one place where a payload leaves
  its schema (``items: number``), because leaving the element out would shift the others
  and leaving the array out would lose it; the viewers do not check values against the
  schema and show a gap;
- a 2-D array (a goal's ``targets``, K rows of D; an episode's gripper offsets) is sent as
  rows, ``[{"values": [...]}, ...]``, so that ``targets[0].values[1]`` is a plottable path.

:func:`message_dict` is the plain form, with ``None`` for a missing number and lists of lists
for 2-D arrays, for metadata that is read back as JSON (an episode's spec).
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import types
import typing
from collections.abc import Mapping
from typing import Any

import numpy as np

from rtdom.runtime.deadline import N_STAGES, Stage
from rtdom.transport import keys
from rtdom.transport.messages import (
    CmdReply,
    CmdRequest,
    EventMsg,
    FeatureMsg,
    GoalReply,
    GoalRequest,
    StateMsg,
)
from rtdom.vocabulary import DaemonMode

#: One row per controller tick, the loop's preallocated record. Times are ns on the
#: monotonic clock unless noted; joint targets and TCPs are left arm then right arm.
TICK_DTYPE = np.dtype(
    [
        ("tick", "<i8"),  # tick index
        ("scheduled_ns", "<i8"),  # slot start on the absolute schedule
        ("start_ns", "<i8"),  # actual start
        ("jitter_ns", "<i8"),  # start - scheduled
        ("missed", "<i4"),  # cycles skipped before this tick (overrun)
        ("compute_ns", "<i8"),  # start → end of publish, minus the wait for a due frame
        ("wait_ns", "<i8"),  # read stage waiting for a due frame (phase-locked input)
        ("stage_ns", "<i8", (N_STAGES,)),  # per stage, order of Stage; -1 = did not run
        ("miss_mask", "<u2"),  # bit i = stage i missed its budget
        ("feature_age_ns", "<i8"),  # capture stamp → tick start; -1 = no features
        ("feature_to_command_ns", "<i8"),  # feature received → joint targets written; -1 = none
        ("feature_error", "<f8"),  # ‖s* − s‖ of the active target; NaN = no goal/features
        ("mode", "<u1"),  # DaemonMode index
        ("held", "<u1"),  # 1 = this tick commanded hold (zero δr)
        ("hold_reason", "<u1"),  # rtdom.runtime.modes.HoldReason value (0 = none)
        ("envelope_flags", "<u2"),  # EnvelopeFlag bits
        ("variance", "<f8"),  # controller's predictive variance (NaN if none)
        ("q_target_rad", "<f8", (2, 7)),  # joint targets written this tick [rad]
        ("tcp_cmd_m", "<f8", (2, 3)),  # commanded TCP positions, robot base frame [m]
    ]
)
STAGE_NAMES = [s.label for s in Stage]
#: The integer columns, written as they are.
_INT_COLUMNS = tuple(
    n
    for n in TICK_DTYPE.names or ()
    if TICK_DTYPE[n].kind in "iu" and TICK_DTYPE[n].ndim == 0 and n != "mode"
)
_MODES = list(DaemonMode)
_ARMS = ("left", "right")


def topics(robot: str, feature: str) -> dict[str, str]:
    """Topic names by what they carry, for ``robot`` and the feature ``feature``: the Zenoh
    key with a leading ``/`` (Foxglove's convention); the tick row, not on Zenoh, is
    ``/rtdom/{robot}/tick``; a query's request and reply are ``…/request`` and ``…/reply``."""
    return {
        "tick": f"/rtdom/{robot}/tick",
        "state": "/" + keys.state(robot),
        "events": "/" + keys.events(robot),
        "features": "/" + keys.features(feature, robot),
        "goal": "/" + keys.goal(robot) + "/request",
        "goal_reply": "/" + keys.goal(robot) + "/reply",
        "cmd": "/" + keys.cmd(robot) + "/request",
        "cmd_reply": "/" + keys.cmd(robot) + "/reply",
    }


def camera_topic(robot: str) -> str:
    """The camera's RGB images (Foxglove ``CompressedImage``), beside the Zenoh key of the
    RGB-D frames they are taken from."""
    return "/" + keys.camera_rgbd(robot).rsplit("/", 1)[0] + "/rgb"


#: The message type each topic (the keys of :func:`topics` but ``tick``) carries.
TOPIC_TYPES: dict[str, type] = {
    "state": StateMsg,
    "events": EventMsg,
    "features": FeatureMsg,
    "goal": GoalRequest,
    "goal_reply": GoalReply,
    "cmd": CmdRequest,
    "cmd_reply": CmdReply,
}


def _num(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _value(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        if v.dtype.kind == "f":
            return [_value(x) for x in v.tolist()] if v.ndim > 1 else _floats(v)
        return v.tolist()
    if isinstance(v, float):
        return _num(v)
    if isinstance(v, bool | int | str) or v is None:
        return v
    if isinstance(v, enum.Enum):
        return v.value
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return message_dict(v)
    if isinstance(v, Mapping):
        return {str(k): _value(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_value(x) for x in v]
    if isinstance(v, np.generic):
        return _value(v.item())
    return str(v)


def _floats(a: np.ndarray) -> list[float | None]:
    if np.isfinite(a).all():
        return a.tolist()  # type: ignore[no-any-return]
    return [_num(x) for x in a.tolist()]


def message_dict(msg: Any) -> dict[str, Any]:
    """A message dataclass as a JSON-ready dict (module docstring)."""
    return {f.name: _value(getattr(msg, f.name)) for f in dataclasses.fields(msg)}


#: Array fields (numpy arrays, whose type hint does not say their rank) that are 2-D: their
#: schema is rows, ``[{"values": [...]}, ...]`` (module docstring).
ROW_FIELDS: dict[type, tuple[str, ...]] = {GoalRequest: ("targets",)}


def _payload(d: dict[str, Any]) -> dict[str, Any]:
    """``d`` without its None values (nested objects likewise), lists of lists as rows."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if v is None:
            continue
        if isinstance(v, dict):
            v = _payload(v)
        elif isinstance(v, list) and v and all(isinstance(r, list) for r in v):
            v = [{"values": r} for r in v]
        out[k] = v
    return out


def from_payload(d: dict[str, Any]) -> dict[str, Any]:
    """A payload of :func:`topic_dict` with its rows as lists of lists again (left-out
    numbers stay out: the reader knows its fields)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            v = from_payload(v)
        elif (
            isinstance(v, list)
            and v
            and all(isinstance(r, dict) and r.keys() == {"values"} for r in v)
        ):
            v = [r["values"] for r in v]
        out[k] = v
    return out


def topic_dict(msg: Any) -> dict[str, Any]:
    """A message dataclass as the payload of its recorded or served topic: numbers that are
    not finite left out, 2-D arrays as rows (module docstring)."""
    return _payload(message_dict(msg))


def encode(obj: dict[str, Any]) -> bytes:
    """Compact JSON bytes (no NaN: callers pass finite numbers or None)."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8")


def tick_dict(row: np.void) -> dict[str, Any]:
    """A :data:`TICK_DTYPE` row as a JSON-ready dict; the per-stage durations by stage name,
    joint targets and TCPs by arm, ``mode`` the mode's name (``mode_code`` its index)."""
    mode = int(row["mode"])
    d: dict[str, Any] = {name: int(row[name]) for name in _INT_COLUMNS}
    d["compute_ms"] = int(row["compute_ns"]) / 1e6
    d["stage_ns"] = dict(zip(STAGE_NAMES, row["stage_ns"].tolist(), strict=True))
    d["feature_error"] = _num(float(row["feature_error"]))
    d["variance"] = _num(float(row["variance"]))
    d["mode_code"] = mode
    d["mode"] = _MODES[mode].value if mode < len(_MODES) else str(mode)
    for i, arm in enumerate(_ARMS):
        d[f"{arm}_q_target_rad"] = _floats(row["q_target_rad"][i])
        d[f"{arm}_tcp_cmd_m"] = _floats(row["tcp_cmd_m"][i])
    return _payload(d)


def tick_row(d: Mapping[str, Any], row: np.void) -> None:
    """Fill ``row`` from a dict made by :func:`tick_dict` (the reader's inverse); a missing
    number or array (not finite when recorded) becomes NaN."""
    for name in TICK_DTYPE.names or ():
        if name in ("stage_ns", "q_target_rad", "tcp_cmd_m", "mode"):
            continue
        v = d.get(name)
        row[name] = np.nan if v is None else v
    row["mode"] = d.get("mode_code", 0)
    stages = d.get("stage_ns", {})
    row["stage_ns"][:] = [stages.get(n, -1) for n in STAGE_NAMES]
    for i, arm in enumerate(_ARMS):
        for col, key in (
            ("q_target_rad", f"{arm}_q_target_rad"),
            ("tcp_cmd_m", f"{arm}_tcp_cmd_m"),
        ):
            vals = d.get(key)
            if vals is not None:
                row[col][i] = [np.nan if x is None else x for x in vals]


# -- JSON Schemas --------------------------------------------------------------------------

_NUMBER: dict[str, Any] = {"type": "number"}  # absent when not finite (module docstring)
_ARRAY: dict[str, Any] = {"type": "array", "items": {"type": "number"}}
_ITEM_TYPES = ("number", "integer", "string", "boolean")
_ROWS: dict[str, Any] = {
    "type": "array",
    "items": {"type": "object", "properties": {"values": _ARRAY}},
}


def _schema_of(tp: Any) -> dict[str, Any]:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        parts = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(parts) == 1 and parts[0] is float:
            return dict(_NUMBER)
        return {}
    if origin is not None and isinstance(origin, type) and issubclass(origin, Mapping):
        return {"type": "object"}
    if origin in (tuple, list):
        args = {a for a in typing.get_args(tp) if a is not Ellipsis}  # tuple[X, ...], list[X]
        item = _schema_of(args.pop()) if len(args) == 1 else {}
        if item.get("type") == "array":
            return dict(_ROWS)
        return {"type": "array", "items": item} if item.get("type") in _ITEM_TYPES else {}
    if tp is bool:
        return {"type": "boolean"}
    if tp is int:
        return {"type": "integer"}
    if tp is float:
        return dict(_NUMBER)
    if tp is str:
        return {"type": "string"}
    if tp is np.ndarray:
        return dict(_ARRAY)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return {"type": "string", "enum": [m.value for m in tp]}
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return dataclass_schema(tp)
    return {}


def dataclass_schema(cls: type) -> dict[str, Any]:
    """The JSON Schema of :func:`message_dict` for a message dataclass, from its type hints."""
    hints = typing.get_type_hints(cls)
    props = {f.name: _schema_of(hints[f.name]) for f in dataclasses.fields(cls)}
    for name in ROW_FIELDS.get(cls, ()):
        props[name] = dict(_ROWS)
    # A field without a single type would make the viewers refuse the whole topic (module
    # docstring): such fields stay in the payload but out of the schema.
    props = {name: schema for name, schema in props.items() if schema}
    return {"type": "object", "title": cls.__name__, "properties": props}


def tick_schema() -> dict[str, Any]:
    """The JSON Schema of :func:`tick_dict`."""
    props: dict[str, Any] = {name: {"type": "integer"} for name in (*_INT_COLUMNS, "mode_code")}
    props["compute_ms"] = {"type": "number"}
    props["stage_ns"] = {
        "type": "object",
        "properties": {n: {"type": "integer"} for n in STAGE_NAMES},
    }
    props["feature_error"] = dict(_NUMBER)
    props["variance"] = dict(_NUMBER)
    props["mode"] = {"type": "string", "enum": [m.value for m in DaemonMode]}
    for arm in _ARMS:
        props[f"{arm}_q_target_rad"] = dict(_ARRAY)
        props[f"{arm}_tcp_cmd_m"] = dict(_ARRAY)
    return {"type": "object", "title": "rtdom.Tick", "properties": props}


def schema_of_topic(kind: str) -> tuple[str, dict[str, Any]]:
    """(schema name, JSON Schema) for a topic kind (a key of :func:`topics`)."""
    if kind == "tick":
        return "rtdom.Tick", tick_schema()
    cls = TOPIC_TYPES[kind]
    return f"rtdom.{cls.__name__}", dataclass_schema(cls)


__all__ = [
    "ROW_FIELDS",
    "STAGE_NAMES",
    "TICK_DTYPE",
    "TOPIC_TYPES",
    "camera_topic",
    "dataclass_schema",
    "encode",
    "from_payload",
    "message_dict",
    "schema_of_topic",
    "tick_dict",
    "tick_row",
    "tick_schema",
    "topic_dict",
    "topics",
]
