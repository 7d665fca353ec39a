"""Message schemas: every type round-trips; bad payloads are refused with the field named."""

from __future__ import annotations

import dataclasses
import time
import types
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest

from rtdom.transport.base import MessageError
from rtdom.transport.messages import (
    MAX_DEPTH_M,
    MAX_FEATURE_ABS,
    MAX_FEATURE_DIM,
    MAX_GOAL_TIMEOUT_S,
    MAX_GOAL_TOLERANCE,
    MAX_JOINT_ABS_RAD,
    MAX_MESSAGE_BYTES,
    MAX_STAMP_SKEW_NS,
    MAX_TEXT_LEN,
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    CmdReply,
    CmdRequest,
    Command,
    EventMsg,
    FeatureMsg,
    GoalReply,
    GoalRequest,
    LoopStats,
    MsgType,
    RgbdFrameMsg,
    StateMsg,
    decode_any,
    message_type_of,
)
from rtdom.transport.testing import sample_frame, sample_messages
from rtdom.vocabulary import DaemonMode, EventKind, GoalMode

SAMPLES = sample_messages(np.random.default_rng(0))
IDS = [f"{type(m).__name__}-{i}" for i, m in enumerate(SAMPLES)]


def _same(a: Any, b: Any) -> bool:
    """Field-wise equality for message values (arrays by dtype, shape and content)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and np.array_equal(a, b)
        )
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(
            _same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
        )
    if isinstance(a, types.MappingProxyType | dict):
        return dict(a) == dict(b)
    return type(a) is type(b) and a == b


def _tampered(msg: Any, change: Callable[[dict[str, Any]], None]) -> bytes:
    """The encoding of ``msg`` after ``change`` edits its wire map."""
    m = msgpack.unpackb(msg.encode(), raw=False)
    change(m)
    return msgpack.packb(m, use_bin_type=True)


def _reject(cls: Any, data: bytes, field: str) -> MessageError:
    with pytest.raises(MessageError) as info:
        cls.decode(data)
    assert info.value.field == field, str(info.value)
    return info.value


@pytest.mark.parametrize("msg", SAMPLES, ids=IDS)
def test_every_message_round_trips(msg: Any) -> None:
    data = msg.encode()
    back = type(msg).decode(data)
    assert _same(msg, back)
    assert _same(msg, decode_any(data))
    assert message_type_of(data) is msg.TYPE


@pytest.mark.parametrize("msg", SAMPLES, ids=IDS)
def test_wire_map_carries_version_type_and_only_the_fields(msg: Any) -> None:
    m = msgpack.unpackb(msg.encode(), raw=False)
    assert m["v"] == SCHEMA_VERSION == 1
    assert m["type"] == msg.TYPE.value
    assert set(m) == {"v", "type"} | {f.name for f in dataclasses.fields(msg)}


def test_decoded_arrays_are_read_only_and_typed() -> None:
    state = next(m for m in SAMPLES if isinstance(m, StateMsg))
    back = StateMsg.decode(state.encode())
    assert back.left_q_rad.dtype == np.float64 and back.left_q_rad.shape == (7,)
    assert back.mode is DaemonMode.RUNNING
    assert isinstance(back.loop, LoopStats) and back.loop.deadline_misses == {"act": 2, "ik": 0}
    with pytest.raises(ValueError):
        back.left_q_rad[0] = 1.0
    frame = RgbdFrameMsg.decode(sample_frame(np.random.default_rng(1)).encode())
    assert frame.rgb.dtype == np.uint8 and frame.rgb.shape == (6, 8, 3)
    assert frame.depth_m.dtype == np.float32 and frame.depth_m.shape == (6, 8)
    assert frame.intrinsics == (600.0, 600.0, 4.0, 3.0)


def test_arrays_travel_as_dtype_shape_bytes_maps() -> None:
    msg = FeatureMsg("centroid", [1.0, 2.0, 3.0], True, "", 0, 0)  # type: ignore[arg-type]  # lists are converted
    wire = msgpack.unpackb(msg.encode(), raw=False)["values"]
    assert wire["dtype"] == "float64" and wire["shape"] == [3]
    assert np.frombuffer(wire["bytes"], "<f8").tolist() == [1.0, 2.0, 3.0]


def test_every_message_type_has_a_class() -> None:
    assert set(MESSAGE_TYPES) == set(MsgType)


def test_enums_accept_their_string_values_and_reject_others() -> None:
    assert CmdRequest("stop").command is Command.STOP  # type: ignore[arg-type]
    with pytest.raises(MessageError, match=r"CmdRequest.command: must be one of 'start'"):
        CmdRequest("explode")  # type: ignore[arg-type]
    bad = _tampered(CmdRequest(Command.START), lambda m: m.__setitem__("command", "launch"))
    _reject(CmdRequest, bad, "CmdRequest.command")


# ------------------------------------------------------------------------ header checks


@pytest.mark.parametrize("version", [0, 2, "1", 1.0, True, None])
def test_wrong_schema_version_is_refused(version: Any) -> None:
    data = _tampered(SAMPLES[0], lambda m: m.__setitem__("v", version))
    err = _reject(FeatureMsg, data, "FeatureMsg.v")
    assert "schema version" in err.reason


def test_missing_version_says_not_an_rtdom_message() -> None:
    data = _tampered(SAMPLES[0], lambda m: m.pop("v"))
    assert "not an rtdom message" in _reject(FeatureMsg, data, "FeatureMsg.v").reason


def test_message_of_another_type_is_refused() -> None:
    err = _reject(GoalRequest, CmdRequest(Command.START).encode(), "GoalRequest.type")
    assert "'goal_request'" in err.reason and "'cmd_request'" in err.reason


@pytest.mark.parametrize("msg", SAMPLES, ids=IDS)
def test_each_missing_field_is_named(msg: Any) -> None:
    for f in dataclasses.fields(msg):

        def drop(m: dict[str, Any], name: str = f.name) -> None:
            m.pop(name)

        data = _tampered(msg, drop)
        err = _reject(type(msg), data, f"{type(msg).__name__}.{f.name}")
        assert err.reason == "missing"


def test_unknown_field_is_refused() -> None:
    data = _tampered(SAMPLES[0], lambda m: m.__setitem__("colour", "red"))
    err = _reject(FeatureMsg, data, "FeatureMsg.colour")
    assert "unknown field" in err.reason


# ------------------------------------------------------------------------- field types

WRONG_TYPES: list[tuple[Any, str, Any]] = [
    (SAMPLES[0], "name", 5),
    (SAMPLES[0], "name", "bad/name"),
    (SAMPLES[0], "valid", 1),
    (SAMPLES[0], "seq", "3"),
    (SAMPLES[0], "seq", 1.5),
    (SAMPLES[0], "seq", -1),
    (SAMPLES[0], "stamp_ns", True),
    (SAMPLES[0], "reason", b"bytes"),
    (SAMPLES[0], "values", [1.0, 2.0]),
    (SAMPLES[2], "tolerance", "0.1"),
    (SAMPLES[2], "tolerance", 0.0),
    (SAMPLES[2], "timeout_s", -1.0),
    (SAMPLES[2], "mode", 1),
    (SAMPLES[3], "accepted", "yes"),
    (SAMPLES[3], "goal_id", -3),
    (SAMPLES[6], "status", [1, 2]),
    (SAMPLES[7], "controller", ""),
    (SAMPLES[7], "feature_error", "small"),
    (SAMPLES[7], "feature_error", -0.1),
    (SAMPLES[7], "loop", 3),
    (SAMPLES[8], "kind", "party"),
    (SAMPLES[8], "data", "x"),
    (SAMPLES[9], "intrinsics", {"fx": 1}),
    (SAMPLES[9], "intrinsics", [600.0, 600.0, 4.0]),
]


@pytest.mark.parametrize(
    ("msg", "field", "value"),
    WRONG_TYPES,
    ids=[f"{type(m).__name__}.{f}={v!r}" for m, f, v in WRONG_TYPES],
)
def test_wrong_field_type_or_range_is_named(msg: Any, field: str, value: Any) -> None:
    data = _tampered(msg, lambda m: m.__setitem__(field, value))
    with pytest.raises(MessageError) as info:
        type(msg).decode(data)
    assert info.value.field.startswith(f"{type(msg).__name__}.{field}"), str(info.value)


def test_scalar_map_values_must_be_scalars() -> None:
    bad = _tampered(SAMPLES[6], lambda m: m["status"].__setitem__("nested", {"a": 1}))
    err = _reject(CmdReply, bad, "CmdReply.status['nested']")
    assert "bool, int, float, str or nil" in err.reason
    bad_key = _tampered(SAMPLES[6], lambda m: m["status"].__setitem__("has space", 1))
    _reject(CmdReply, bad_key, "CmdReply.status key")


def test_nested_loop_stats_are_checked() -> None:
    state = SAMPLES[7]
    bad = _tampered(state, lambda m: m["loop"].__setitem__("ticks", -5))
    _reject(StateMsg, bad, "StateMsg.loop.ticks")
    bad = _tampered(state, lambda m: m["loop"]["deadline_misses"].__setitem__("act", "many"))
    _reject(StateMsg, bad, "StateMsg.loop.deadline_misses['act']")
    missing = _tampered(state, lambda m: m["loop"].pop("overruns"))
    _reject(StateMsg, missing, "StateMsg.loop.overruns")


# ------------------------------------------------------------------- arrays and shapes


def _set_array(
    field: str, arr: np.ndarray, wire_dtype: str | None = None
) -> Callable[[dict[str, Any]], None]:
    def change(m: dict[str, Any]) -> None:
        m[field] = {
            "dtype": wire_dtype or str(arr.dtype),
            "shape": list(arr.shape),
            "bytes": arr.tobytes(),
        }

    return change


def test_wrong_shapes_are_refused() -> None:
    state, goal, frame = SAMPLES[7], SAMPLES[2], SAMPLES[9]
    err = _reject(
        StateMsg, _tampered(state, _set_array("left_q_rad", np.zeros(6))), "StateMsg.left_q_rad"
    )
    assert "shape 7" in err.reason
    _reject(GoalRequest, _tampered(goal, _set_array("targets", np.zeros(4))), "GoalRequest.targets")
    rgba = np.zeros((6, 8, 4), np.uint8)
    _reject(RgbdFrameMsg, _tampered(frame, _set_array("rgb", rgba)), "RgbdFrameMsg.rgb")
    depth = np.zeros((6, 7), np.float32)
    err = _reject(
        RgbdFrameMsg, _tampered(frame, _set_array("depth_m", depth)), "RgbdFrameMsg.depth_m"
    )
    assert "6×8" in err.reason


def test_wire_dtype_must_match_the_field() -> None:
    f32 = np.zeros(3, np.float32)
    err = _reject(FeatureMsg, _tampered(SAMPLES[0], _set_array("values", f32)), "FeatureMsg.values")
    assert "float64" in err.reason
    int64 = np.zeros(3, np.int64)
    err = _reject(
        FeatureMsg, _tampered(SAMPLES[0], _set_array("values", int64)), "FeatureMsg.values"
    )
    assert "int64" in err.reason
    float_rgb = np.zeros((6, 8, 3), np.float32)
    _reject(RgbdFrameMsg, _tampered(SAMPLES[9], _set_array("rgb", float_rgb)), "RgbdFrameMsg.rgb")


def test_array_byte_count_must_match_shape() -> None:
    def short(m: dict[str, Any]) -> None:
        m["values"]["bytes"] = m["values"]["bytes"][:-1]

    err = _reject(FeatureMsg, _tampered(SAMPLES[0], short), "FeatureMsg.values")
    assert "needs 24 bytes, got 23" in err.reason


def test_array_map_must_have_exactly_its_keys() -> None:
    def extra(m: dict[str, Any]) -> None:
        m["values"]["order"] = "C"

    _reject(FeatureMsg, _tampered(SAMPLES[0], extra), "FeatureMsg.values")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_floats_are_refused(bad: float) -> None:
    values = np.array([1.0, bad, 3.0])
    err = _reject(
        FeatureMsg, _tampered(SAMPLES[0], _set_array("values", values)), "FeatureMsg.values"
    )
    assert "finite" in err.reason and "index 1" in err.reason
    targets = np.ones((3, 4))
    targets[2, 1] = bad
    _reject(
        GoalRequest, _tampered(SAMPLES[2], _set_array("targets", targets)), "GoalRequest.targets"
    )
    joints = np.zeros(7)
    joints[6] = bad
    _reject(
        StateMsg, _tampered(SAMPLES[7], _set_array("right_q_rad", joints)), "StateMsg.right_q_rad"
    )
    depth = np.ones((6, 8), np.float32)
    depth[3, 3] = bad
    _reject(
        RgbdFrameMsg, _tampered(SAMPLES[9], _set_array("depth_m", depth)), "RgbdFrameMsg.depth_m"
    )
    _reject(
        GoalRequest,
        _tampered(SAMPLES[2], lambda m: m.__setitem__("tolerance", bad)),
        "GoalRequest.tolerance",
    )
    bad_status = _tampered(SAMPLES[6], lambda m: m["status"].__setitem__("error", bad))
    _reject(CmdReply, bad_status, "CmdReply.status['error']")


def test_building_an_invalid_message_fails_before_it_can_be_sent() -> None:
    with pytest.raises(MessageError, match=r"FeatureMsg.values: must be finite"):
        FeatureMsg("centroid", np.array([0.0, np.nan]), True, "", 0, 0)
    with pytest.raises(MessageError, match=r"StateMsg.left_q_target_rad: must have shape 7"):
        StateMsg(
            0,
            0,
            DaemonMode.IDLE,
            "linear",
            0,
            None,
            LoopStats(0, 0, {}, 0.0, 0.0),
            np.zeros(6),
            np.zeros(7),
            np.zeros(7),
            np.zeros(7),
        )


def test_feature_invariants() -> None:
    with pytest.raises(MessageError, match=r"FeatureMsg.reason: an invalid feature must say why"):
        FeatureMsg("centroid", np.empty(0), False, "", 0, 0)
    with pytest.raises(MessageError, match=r"FeatureMsg.values: a valid feature needs"):
        FeatureMsg("centroid", np.empty(0), True, "", 0, 0)
    invalid = FeatureMsg("centroid", np.empty(0), False, "object not found", 1, 2)
    assert FeatureMsg.decode(invalid.encode()).values.shape == (0,)


def test_goal_invariants() -> None:
    with pytest.raises(MessageError, match=r"GoalRequest.targets: mode 'single' takes exactly one"):
        GoalRequest(GoalMode.SINGLE, np.zeros((2, 3)), 0.1, 0.0, "centroid")
    with pytest.raises(MessageError, match=r"GoalRequest.targets: feature dimension"):
        GoalRequest(GoalMode.SET, np.zeros((2, 0)), 0.1, 0.0, "centroid")
    with pytest.raises(MessageError, match=r"GoalReply.goal_id: an accepted goal needs an id"):
        GoalReply(True, "", 0)
    with pytest.raises(MessageError, match=r"GoalReply.reason: a rejection must say why"):
        GoalReply(False, "", 0)
    with pytest.raises(MessageError, match=r"CmdReply.reason"):
        CmdReply(False, "", {})


def test_camera_pose_must_be_a_rigid_transform() -> None:
    frame = SAMPLES[9]
    assert isinstance(frame, RgbdFrameMsg)
    skew = np.eye(4)
    skew[0, 1] = 0.5
    err = _reject(
        RgbdFrameMsg,
        _tampered(frame, _set_array("T_world_camera", skew)),
        "RgbdFrameMsg.T_world_camera",
    )
    assert "orthonormal" in err.reason
    projective = np.eye(4)
    projective[3, 0] = 1.0
    _reject(
        RgbdFrameMsg,
        _tampered(frame, _set_array("T_world_camera", projective)),
        "RgbdFrameMsg.T_world_camera",
    )
    negative = np.array(frame.depth_m)
    negative[1, 1] = -0.5
    err = _reject(
        RgbdFrameMsg, _tampered(frame, _set_array("depth_m", negative)), "RgbdFrameMsg.depth_m"
    )
    assert ">= 0" in err.reason
    _reject(
        RgbdFrameMsg,
        _tampered(frame, lambda m: m.__setitem__("intrinsics", [0.0, 600.0, 4.0, 3.0])),
        "RgbdFrameMsg.intrinsics[0] (fx)",
    )


# --------------------------------------------------------------------------- size caps


def test_feature_dimension_is_capped() -> None:
    FeatureMsg("big", np.zeros(MAX_FEATURE_DIM), True, "", 0, 0)
    with pytest.raises(MessageError, match=r"FeatureMsg.values: more than 4096 elements"):
        FeatureMsg("big", np.zeros(MAX_FEATURE_DIM + 1), True, "", 0, 0)
    too_long = _tampered(SAMPLES[0], _set_array("values", np.zeros(MAX_FEATURE_DIM + 1)))
    _reject(FeatureMsg, too_long, "FeatureMsg.values")


def test_oversize_payload_is_refused_before_parsing() -> None:
    data = b"\x00" * (MAX_MESSAGE_BYTES + 1)
    err = _reject(FeatureMsg, data, "message")
    assert "exceeds" in err.reason


def test_encoding_refuses_to_exceed_the_cap() -> None:
    goal = GoalRequest(GoalMode.SET, np.zeros((200, 1000)), 0.1, 0.0, "hog")  # 1.6 MB of targets
    with pytest.raises(MessageError, match=r"message: \d+ bytes exceeds the GoalRequest cap"):
        goal.encode()


def test_text_is_capped() -> None:
    with pytest.raises(MessageError, match=r"EventMsg.text: longer than 1024"):
        EventMsg(EventKind.FAULT, "x" * (MAX_TEXT_LEN + 1), 0, {})


@pytest.mark.parametrize(
    "data",
    [b"", b"\xc1", b"\x93\x01\x02", b"\x92\x01\x02", b"\x81\xa1v\x01", b"\xd9\x05abc", "text"],
    ids=[
        "empty",
        "reserved-byte",
        "truncated",
        "array",
        "only-version",
        "truncated-str",
        "str-not-bytes",
    ],
)
def test_garbage_is_refused_as_a_message_error(data: Any) -> None:
    for cls in MESSAGE_TYPES.values():
        with pytest.raises(MessageError):
            cls.decode(data)
    with pytest.raises(MessageError):
        decode_any(data)


# ------------------------------------------------------------ bounds on outside numbers


def test_goal_timeout_is_bounded_and_zero_still_means_none() -> None:
    goal = SAMPLES[2]
    for ok in (0.0, 5.0, MAX_GOAL_TIMEOUT_S):
        back = GoalRequest.decode(_tampered(goal, lambda m, v=ok: m.__setitem__("timeout_s", v)))
        assert back.timeout_s == ok
    for bad in (1e300, MAX_GOAL_TIMEOUT_S * 1.0001):  # the issue's `--timeout 1e300`
        data = _tampered(goal, lambda m, v=bad: m.__setitem__("timeout_s", v))
        err = _reject(GoalRequest, data, "GoalRequest.timeout_s")
        assert "<= 86400" in err.reason and "0 means no timeout" in err.reason
    with pytest.raises(MessageError, match=r"GoalRequest.timeout_s: must be <= 86400"):
        GoalRequest(GoalMode.SINGLE, np.zeros((1, 3)), 0.1, 1e300, "centroid")


def test_goal_targets_are_bounded_in_magnitude() -> None:
    goal = SAMPLES[2]
    edge = np.full((3, 4), -MAX_FEATURE_ABS)
    assert np.array_equal(
        GoalRequest.decode(_tampered(goal, _set_array("targets", edge))).targets, edge
    )
    huge = np.ones((3, 4))
    huge[1, 2] = 1e300  # the targets, accepted and then refused every tick
    err = _reject(GoalRequest, _tampered(goal, _set_array("targets", huge)), "GoalRequest.targets")
    assert "1e+300" in err.reason and "flat index 6" in err.reason and "1e+08" in err.reason
    just_over = np.full((3, 4), -MAX_FEATURE_ABS * 1.0001)
    _reject(GoalRequest, _tampered(goal, _set_array("targets", just_over)), "GoalRequest.targets")


def test_goal_tolerance_is_bounded_so_no_goal_is_reached_at_once() -> None:
    goal = SAMPLES[2]
    back = GoalRequest.decode(
        _tampered(goal, lambda m: m.__setitem__("tolerance", MAX_GOAL_TOLERANCE))
    )
    assert back.tolerance == MAX_GOAL_TOLERANCE
    for bad in (1e308, MAX_GOAL_TOLERANCE * 1.0001):  # the 1e308, "reached" at once
        data = _tampered(goal, lambda m, v=bad: m.__setitem__("tolerance", v))
        err = _reject(GoalRequest, data, "GoalRequest.tolerance")
        assert "reached at once" in err.reason
    # With the largest accepted tolerance, every accepted target still has accepted feature
    # vectors outside its reach radius: the one at the far end of the value bound.
    for target in (-MAX_FEATURE_ABS, 0.0, MAX_FEATURE_ABS):
        far = -MAX_FEATURE_ABS if target >= 0 else MAX_FEATURE_ABS
        FeatureMsg("centroid", np.full(1, far), True, "", 0, 0)  # an admissible feature
        assert abs(far - target) > MAX_GOAL_TOLERANCE


def test_feature_values_are_bounded_in_magnitude() -> None:
    FeatureMsg("how", np.full(3, MAX_FEATURE_ABS), True, "", 0, 0)
    values = np.array([1.0, -1e300, 3.0])
    err = _reject(
        FeatureMsg, _tampered(SAMPLES[0], _set_array("values", values)), "FeatureMsg.values"
    )
    assert "1e+300" in err.reason and "index 1" in err.reason


def _stamped(msg: Any, ahead_ns: int) -> bytes:
    """``msg``'s encoding with its stamp ``ahead_ns`` in the future of this host's clock."""
    return _tampered(msg, lambda m: m.__setitem__("stamp_ns", time.monotonic_ns() + ahead_ns))


STAMPED = [m for m in SAMPLES if "stamp_ns" in {f.name for f in dataclasses.fields(m)}]


@pytest.mark.parametrize("msg", STAMPED, ids=[type(m).__name__ for m in STAMPED])
def test_a_stamp_in_the_future_is_refused(msg: Any) -> None:
    hour_ns = 3600 * 10**9  # the issue's +1 h feature stamp
    err = _reject(type(msg), _stamped(msg, hour_ns), f"{type(msg).__name__}.stamp_ns")
    assert "in the future" in err.reason and "3600000 ms" in err.reason
    _reject(type(msg), _stamped(msg, 3 * MAX_STAMP_SKEW_NS), f"{type(msg).__name__}.stamp_ns")
    # Within the documented skew, and any time in the past, is fine.
    assert type(msg).decode(_stamped(msg, MAX_STAMP_SKEW_NS // 2)).stamp_ns > 0
    assert type(msg).decode(_stamped(msg, -(time.monotonic_ns() // 2))).stamp_ns > 0
    with pytest.raises(MessageError, match=r"stamp_ns: \d+ ms in the future"):
        dataclasses.replace(msg, stamp_ns=time.monotonic_ns() + hour_ns)


def test_state_message_numbers_are_bounded() -> None:
    state = SAMPLES[7]
    joints = np.zeros(7)
    joints[3] = 1e9  # feedback of 1e9 rad is no YuMi pose
    err = _reject(
        StateMsg, _tampered(state, _set_array("left_q_rad", joints)), "StateMsg.left_q_rad"
    )
    assert "1e+09 rad" in err.reason and f"{MAX_JOINT_ABS_RAD:g} rad" in err.reason
    bad = _tampered(state, lambda m: m.__setitem__("feature_error", 1e300))
    _reject(StateMsg, bad, "StateMsg.feature_error")
    bad = _tampered(state, lambda m: m["loop"].__setitem__("last_compute_ms", 1e300))
    _reject(StateMsg, bad, "StateMsg.loop.last_compute_ms")


def test_camera_frame_numbers_are_bounded() -> None:
    frame = SAMPLES[9]
    assert isinstance(frame, RgbdFrameMsg)
    depth = np.array(frame.depth_m)
    depth[2, 2] = 1e30
    err = _reject(
        RgbdFrameMsg, _tampered(frame, _set_array("depth_m", depth)), "RgbdFrameMsg.depth_m"
    )
    assert f"{MAX_DEPTH_M:g} m" in err.reason
    _reject(
        RgbdFrameMsg,
        _tampered(frame, lambda m: m.__setitem__("intrinsics", [1e300, 600.0, 4.0, 3.0])),
        "RgbdFrameMsg.intrinsics[0] (fx)",
    )
    far = np.eye(4)
    far[0, 3] = 1e12
    err = _reject(
        RgbdFrameMsg,
        _tampered(frame, _set_array("T_world_camera", far)),
        "RgbdFrameMsg.T_world_camera",
    )
    assert "camera position" in err.reason
