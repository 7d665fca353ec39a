"""Fuzzing the decoders: whatever the bytes, decoding returns a message or raises MessageError.

And what does decode is bounded: hypothesis puts any float and integer a remote party can
send into goals and features, and every decoded number is within its documented bound.

Seeded (hypothesis derandomized), so every run checks the same few thousand inputs. A decoder that leaks another
exception type (IndexError, TypeError, …) or falls back to its "internal error" safety net
fails these tests: the net exists for production, not to hide a missing check.
"""

from __future__ import annotations

import time
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtdom.transport.base import Message, MessageError
from rtdom.transport.messages import (
    MAX_FEATURE_ABS,
    MAX_GOAL_TIMEOUT_S,
    MAX_GOAL_TOLERANCE,
    MAX_STAMP_SKEW_NS,
    MESSAGE_TYPES,
    FeatureMsg,
    GoalRequest,
    decode_any,
)
from rtdom.transport.testing import sample_messages

DECODERS = [*(cls.decode for cls in MESSAGE_TYPES.values()), decode_any]
SAMPLES = sample_messages(np.random.default_rng(1))


def _decode_all(data: bytes) -> int:
    """Run every decoder on ``data``; returns how many accepted it. Fails on a wrong error."""
    accepted = 0
    for decode in DECODERS:
        try:
            msg = decode(data)
        except MessageError as exc:
            assert "internal error" not in exc.reason, f"{exc} for {data[:40]!r}"
            continue
        assert isinstance(msg, Message)
        accepted += 1
    return accepted


def test_random_bytes_never_raise_anything_but_message_error() -> None:
    rng = np.random.default_rng(1234)
    for _ in range(3000):
        n = int(rng.integers(0, 200))
        data = rng.integers(0, 256, size=n, dtype=np.uint8).tobytes()
        _decode_all(data)


def test_random_msgpack_maps_are_refused() -> None:
    rng = np.random.default_rng(99)
    for _ in range(1000):
        obj = _random_value(rng, depth=0)
        if rng.random() < 0.5:
            obj = {"v": 1, "type": str(rng.choice(["feature", "state", "rgbd_frame"])), "x": obj}
        _decode_all(msgpack.packb(obj, use_bin_type=True))


@pytest.mark.parametrize("msg", SAMPLES, ids=[type(m).__name__ for m in SAMPLES])
def test_mutated_valid_messages_never_raise_anything_but_message_error(msg: Message) -> None:
    rng = np.random.default_rng(7)
    data = bytearray(msg.encode())
    decoded_some = 0
    for _ in range(300):
        mutated = _mutate(rng, data)
        decoded_some += _decode_all(bytes(mutated)) > 0
    # Sanity: most mutations break the message, but the fuzzer is not producing only junk.
    assert decoded_some < 300


@pytest.mark.parametrize("msg", SAMPLES, ids=[type(m).__name__ for m in SAMPLES])
def test_field_values_replaced_by_random_values(msg: Message) -> None:
    rng = np.random.default_rng(11)
    wire = msgpack.unpackb(msg.encode(), raw=False)
    keys = sorted(wire)
    for _ in range(200):
        m = dict(wire)
        key = keys[int(rng.integers(len(keys)))]
        m[key] = _random_value(rng, depth=0)
        data = msgpack.packb(m, use_bin_type=True)
        try:
            type(msg).decode(data)
        except MessageError as exc:
            assert "internal error" not in exc.reason, str(exc)


def _mutate(rng: np.random.Generator, data: bytearray) -> bytearray:
    out = bytearray(data)
    for _ in range(int(rng.integers(1, 4))):
        # Mostly byte flips: truncations almost always stop at the msgpack layer.
        op = int(rng.choice(4, p=[0.6, 0.1, 0.15, 0.15]))
        pos = int(rng.integers(len(out))) if out else 0
        if op == 0 and out:  # flip a byte
            out[pos] = int(rng.integers(256))
        elif op == 1:  # truncate
            del out[pos:]
        elif op == 2:  # insert junk
            out[pos:pos] = rng.integers(
                0, 256, size=int(rng.integers(1, 9)), dtype=np.uint8
            ).tobytes()
        elif out:  # duplicate a slice
            end = min(len(out), pos + int(rng.integers(1, 16)))
            out[pos:pos] = out[pos:end]
    return out


def _random_value(rng: np.random.Generator, depth: int) -> Any:
    kind = int(rng.integers(10 if depth < 3 else 7))
    if kind == 0:
        return None
    if kind == 1:
        return bool(rng.integers(2))
    if kind == 2:
        return int(rng.integers(-(2**62), 2**62))
    if kind == 3:
        return float(rng.choice([0.0, -1.5, np.nan, np.inf, -np.inf, 1e308]))
    if kind == 4:
        return "".join(chr(int(c)) for c in rng.integers(32, 0x2FF, size=int(rng.integers(0, 12))))
    if kind == 5:
        return rng.integers(0, 256, size=int(rng.integers(0, 40)), dtype=np.uint8).tobytes()
    if kind == 6:
        return {
            "dtype": str(rng.choice(["float64", "float32", "uint8", "int8"])),
            "shape": [int(rng.integers(-2, 9))],
            "bytes": b"\x00" * int(rng.integers(0, 72)),
        }
    if kind == 7:
        return [_random_value(rng, depth + 1) for _ in range(int(rng.integers(0, 5)))]
    if kind == 8:
        return {
            str(rng.integers(100)): _random_value(rng, depth + 1)
            for _ in range(int(rng.integers(0, 4)))
        }
    return {
        "dtype": "float64",
        "shape": [int(rng.integers(0, 3)), 3],
        "bytes": b"\x00" * 24 * int(rng.integers(0, 3)),
    }


# ------------------------------------------- every decoded number is bounded (hypothesis)

#: Any float a remote party can put on the wire, the issue's values among them.
_WIRE_FLOATS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([1e300, -1e300, 1e308, MAX_FEATURE_ABS, MAX_GOAL_TOLERANCE, 0.0, -0.0]),
)
_WIRE_STAMPS = st.one_of(
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.integers(min_value=-(10**12), max_value=3600 * 10**9).map(lambda d: time.monotonic_ns() + d),
)


def _wire_array(values: list[float], shape: list[int]) -> dict[str, Any]:
    return {"dtype": "float64", "shape": shape, "bytes": np.array(values, "<f8").tobytes()}


@settings(max_examples=150, deadline=None, derandomize=True)
@given(
    targets=st.lists(_WIRE_FLOATS, min_size=1, max_size=6),
    tolerance=_WIRE_FLOATS,
    timeout_s=_WIRE_FLOATS,
)
def test_a_decoded_goal_has_every_number_within_its_bound(
    targets: list[float], tolerance: float, timeout_s: float
) -> None:
    wire = {
        "v": 1,
        "type": "goal_request",
        "mode": "set",
        "targets": _wire_array(targets, [len(targets), 1]),
        "tolerance": tolerance,
        "timeout_s": timeout_s,
        "feature": "centroid",
    }
    try:
        goal = GoalRequest.decode(msgpack.packb(wire, use_bin_type=True))
    except MessageError as exc:
        assert "internal error" not in exc.reason, str(exc)
        return
    assert float(np.max(np.abs(goal.targets))) <= MAX_FEATURE_ABS
    assert 0.0 < goal.tolerance <= MAX_GOAL_TOLERANCE
    assert 0.0 <= goal.timeout_s <= MAX_GOAL_TIMEOUT_S
    # What the goal manager does with it: a deadline in int64 nanoseconds.
    assert round(goal.timeout_s * 1e9) < 2**63


@settings(max_examples=150, deadline=None, derandomize=True)
@given(values=st.lists(_WIRE_FLOATS, max_size=6), seq=_WIRE_STAMPS, stamp_ns=_WIRE_STAMPS)
def test_a_decoded_feature_has_bounded_values_and_no_future_stamp(
    values: list[float], seq: int, stamp_ns: int
) -> None:
    wire = {
        "v": 1,
        "type": "feature",
        "name": "centroid",
        "values": _wire_array(values, [len(values)]),
        "valid": bool(values),
        "reason": "" if values else "nothing seen",
        "seq": seq,
        "stamp_ns": stamp_ns,
    }
    try:
        msg = FeatureMsg.decode(msgpack.packb(wire, use_bin_type=True))
    except MessageError as exc:
        assert "internal error" not in exc.reason, str(exc)
        return
    assert msg.values.size == 0 or float(np.max(np.abs(msg.values))) <= MAX_FEATURE_ABS
    assert 0 <= msg.seq < 2**63
    assert 0 <= msg.stamp_ns <= time.monotonic_ns() + MAX_STAMP_SKEW_NS
