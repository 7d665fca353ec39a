"""Message schemas: versioned msgpack maps, validated when built and when decoded.

(About 1,100 lines, over the project's ~500, on purpose: the whole wire schema, every
message with its bounds and its checks, is one file, so every number a remote party
controls is read and reviewed in one place and decoding has one error type. Split per
message, the bounds would be spread over files that must agree.)

Wire format (schema version :data:`SCHEMA_VERSION`): every message is one msgpack map with

- ``"v"``: the schema version (int). A decoder refuses any other version: a field change
  bumps the version, there are no optional or ignored fields.
- ``"type"``: the message type (:class:`MsgType` value, a string).
- one key per dataclass field, all required, nothing else. Enums travel as their string
  value, scalar maps as msgpack maps, arrays as ``{"dtype", "shape", "bytes"}`` maps with
  little-endian data (dtype ``"float32"``, ``"float64"``, and ``"uint8"`` / ``"uint16"``
  for images).

Validation is in one place: each message's ``__post_init__``. Building a message in Python
runs it (so an invalid message cannot be sent) and ``decode`` runs it on what arrived,
after checking the payload size, the msgpack structure, the version, the type, the key set
and each array's dtype and byte count. Any problem raises :class:`MessageError` naming the
field (``"FeatureMsg.values: must be finite (NaN at index 3)"``); decoding raises nothing
else, whatever the bytes.

Arrays in messages are read-only. A message does not copy the arrays it is built from
(decoded arrays are views into the payload), so do not modify an array after handing it to a
message; copy it out (``np.array(msg.values)``) to get a writable one.

Clock: every ``stamp_ns`` is ``time.monotonic_ns()`` [ns] taken on the producing host.
CLOCK_MONOTONIC is one clock for all processes on a Linux host, so stamps compare across
the perception process, the daemon and the servo on the robot PC; they do not compare
across hosts. A stamp is therefore never later than the reader's own clock: one more than
:data:`MAX_STAMP_SKEW_NS` in the future of this host's ``time.monotonic_ns()`` (checked when
the message is built or decoded) is refused, because a receiver that trusted it would think
the data fresh for as long as the stamp lies ahead (a +1 h feature stamp switched the
staleness watchdog off for an hour).

Bounds: every number a remote party controls is bounded here, at the decoder, and the
reason is in the one :class:`MessageError`; consumers check only what depends on them (the
daemon: the feature name and dimension). Feature values and goal targets:
|x| ≤ :data:`MAX_FEATURE_ABS`; goal tolerance: 0 < tol ≤ :data:`MAX_GOAL_TOLERANCE`; goal
timeout: 0 (none) ≤ t ≤ :data:`MAX_GOAL_TIMEOUT_S`; joints in the state message:
|q| ≤ :data:`MAX_JOINT_ABS_RAD`; the feature error: ≤ :data:`MAX_FEATURE_ERROR`; loop
timings: ≤ :data:`MAX_DURATION_MS`; camera frames: depth ≤ :data:`MAX_DEPTH_M`, intrinsics
≤ :data:`MAX_INTRINSIC_PX`, camera position ≤ :data:`MAX_POSITION_M`; stamps as above;
integers (counters, ids) in int64. The values of scalar maps (command status, event data)
are display values for people and logs, which no rtdom code computes with: they are only
required to be finite (floats) and int64 (integers).
"""

from __future__ import annotations

import dataclasses
import math
import re
import time
import types
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from typing import Any, ClassVar, Self, TypeVar

import msgpack
import numpy as np

from rtdom.transport.base import Message, MessageError
from rtdom.vocabulary import DaemonMode, EventKind, GoalMode

__all__ = [
    "MessageError",
    "SCHEMA_VERSION",
    "MAX_FEATURE_DIM",
    "MAX_GOAL_TARGETS",
    "MAX_MESSAGE_BYTES",
    "MAX_FRAME_BYTES",
    "MAX_IMAGE_SIDE_PX",
    "MAX_IMAGE_PIXELS",
    "MAX_NAME_LEN",
    "MAX_TEXT_LEN",
    "MAX_MAP_ENTRIES",
    "MAX_FEATURE_ABS",
    "MAX_FEATURE_ERROR",
    "MAX_GOAL_TOLERANCE",
    "MAX_GOAL_TIMEOUT_S",
    "MAX_STAMP_SKEW_NS",
    "MAX_JOINT_ABS_RAD",
    "MAX_DURATION_MS",
    "MAX_DEPTH_M",
    "MAX_INTRINSIC_PX",
    "MAX_POSITION_M",
    "N_ARM_JOINTS",
    "stamp_future_ns",
    "check_goal",
    "Scalar",
    "MsgType",
    "Command",
    "FeatureMsg",
    "GoalRequest",
    "GoalReply",
    "CmdRequest",
    "CmdReply",
    "LoopStats",
    "StateMsg",
    "EventMsg",
    "RgbdFrameMsg",
    "MESSAGE_TYPES",
    "decode_any",
    "message_type_of",
]

SCHEMA_VERSION = 1

#: Longest feature vector (and goal target) accepted [elements].
MAX_FEATURE_DIM = 4096
#: Most targets in one goal (a set or a sequence of feature vectors).
MAX_GOAL_TARGETS = 256
#: Cap on every message except camera frames [bytes].
MAX_MESSAGE_BYTES = 1 << 20
#: Largest image side [px] and pixel count (a 3840×2160 frame fits).
MAX_IMAGE_SIDE_PX = 4096
MAX_IMAGE_PIXELS = 1 << 23
#: Cap on a camera frame: RGB (3 B/px) + depth (4 B/px) at MAX_IMAGE_PIXELS, plus headers [bytes].
MAX_FRAME_BYTES = 7 * MAX_IMAGE_PIXELS + (1 << 16)
#: Names (features, controllers, map keys): letters, digits, '-', '_' [characters].
MAX_NAME_LEN = 64
#: Free text (reasons, event text, string values in maps) [characters].
MAX_TEXT_LEN = 1024
#: Entries in a scalar map (status, event data, deadline misses per stage).
MAX_MAP_ENTRIES = 64
#: Joints per YuMi arm (ABB order joint_1 … joint_7, see rtdom.motion.description).
N_ARM_JOINTS = 7

#: Largest magnitude of a feature value and of a goal target element [feature units].
#: rtdom's features (rtdom.perception) are: positions and centroids in the robot base frame
#: [m] (a few metres at most), squared distances [m²] (tens at most), surface variation in
#: [0, 1/3], histograms (FPFH, HOG, colour) in [0, 1], and HOW cell sums of Gabor energy (at
#: most about 4.5 per working pixel, grey levels in [0, 1]) over at most MAX_IMAGE_PIXELS
#: pixels, below 4e7 even for one cell spanning the largest frame. 1e8 holds every one with
#: margin; a larger value is a fault, not a feature (and 1e300 overflows ‖s − s*‖² to inf).
MAX_FEATURE_ABS = 1e8
#: Largest goal tolerance, the reach radius ‖s − s*‖ [feature units]: 1 % of
#: MAX_FEATURE_ABS. It is generous for the largest feature (HOW, whose default cell sums are
#: at most ~5e4) and, being smaller than MAX_FEATURE_ABS, leaves admissible features outside
#: the tolerance ball of every admissible target: no accepted tolerance makes every goal
#: "reached" at once (1e308 did).
MAX_GOAL_TOLERANCE = 1e6
#: Longest goal timeout [s] (24 h); 0 means no timeout. A cloth manipulation goal takes
#: seconds to minutes; longer than a day is a typo or an attack (1e300 s overflowed the
#: goal manager's deadline in ns).
MAX_GOAL_TIMEOUT_S = 86_400.0
#: How far a stamp may lie in the future of the receiving host's ``time.monotonic_ns()``
#: [ns]. All rtdom processes stamp with the one CLOCK_MONOTONIC of the robot PC and a stamp
#: is taken before its message is sent, so a true stamp is never in the future; the 10 ms
#: allow for a camera driver that maps its device clock onto the host clock (the sensor's
#: exposure time, with a millisecond-level mapping error). The staleness watchdog's limit
#: then holds to within this skew.
MAX_STAMP_SKEW_NS = 10_000_000
#: Largest joint angle in a state message [rad]: one turn. No YuMi joint reaches it (the
#: widest, joint_4, is ±5.06 rad, rtdom.motion.description).
MAX_JOINT_ABS_RAD = 2.0 * math.pi
#: Largest feature error ‖s − s*‖ [feature units]: the diameter of the admissible feature
#: box, 2 · MAX_FEATURE_ABS · √MAX_FEATURE_DIM.
MAX_FEATURE_ERROR = 2.0 * MAX_FEATURE_ABS * math.sqrt(MAX_FEATURE_DIM)
#: Largest duration in the loop statistics [ms] (one hour: a tick that took longer is not a
#: measurement the daemon reports).
MAX_DURATION_MS = 3_600_000.0
#: Largest depth in a camera frame [m]. Depth cameras measure to tens of metres and the
#: simulated world's far plane is 20 m; 10 km is a fault, not a depth.
MAX_DEPTH_M = 10_000.0
#: Largest camera intrinsic (fx, fy, |cx|, |cy|) [px]. A 4096-px image with a 1° field of
#: view needs fx ≈ 2.3e5 px.
MAX_INTRINSIC_PX = 1e6
#: Largest coordinate of the camera position in ``T_world_camera`` [m].
MAX_POSITION_M = 1_000.0

_INT64_MAX = (1 << 63) - 1
E = TypeVar("E", bound=Enum)
_NAME_RE = re.compile(rf"[A-Za-z0-9_-]{{1,{MAX_NAME_LEN}}}")
#: Wire dtype names → little-endian numpy dtypes.
_WIRE_DTYPES: dict[str, np.dtype[Any]] = {
    "float32": np.dtype("<f4"),
    "float64": np.dtype("<f8"),
    "uint8": np.dtype("u1"),
    "uint16": np.dtype("<u2"),
}
_ARRAY_KEYS = frozenset(("dtype", "shape", "bytes"))
_MAX_NDIM = 3
#: Rotation part of a transform must be orthonormal to this tolerance (float32 round trips).
_ROTATION_ATOL = 1e-6

#: A value in a scalar map (status, event data). Floats must be finite.
Scalar = bool | int | float | str | None


class MsgType(Enum):
    """The ``"type"`` field: which schema a payload follows."""

    FEATURE = "feature"
    GOAL_REQUEST = "goal_request"
    GOAL_REPLY = "goal_reply"
    CMD_REQUEST = "cmd_request"
    CMD_REPLY = "cmd_reply"
    STATE = "state"
    EVENT = "event"
    RGBD_FRAME = "rgbd_frame"


class Command(Enum):
    """Daemon commands on ``rtdom/{robot}/cmd``."""

    START = "start"  # begin closed-loop control toward the current goal
    STOP = "stop"  # stop the arms safely and leave closed-loop control
    HOLD = "hold"  # keep the current joint targets, keep reading inputs
    RESET = "reset"  # reset the controller (and clear a fault), back to idle
    STATUS = "status"  # no action; the reply's status map describes the daemon


# --------------------------------------------------------------------------- field checks
# Each check takes the owner's name and the field name so that errors read "Type.field: …",
# coerces what a Python caller may reasonably pass (numpy scalars, lists) and rejects the
# rest. They are the only place where types are checked, for built and decoded messages.


def _fail(owner: str, name: str, reason: str) -> MessageError:
    return MessageError(f"{owner}.{name}", reason)


def _check_int(owner: str, name: str, value: Any, *, ge: int = 0, le: int = _INT64_MAX) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise _fail(owner, name, f"must be an integer (got {type(value).__name__})")
    v = int(value)
    if v < ge or v > le:
        raise _fail(owner, name, f"must be in [{ge}, {le}] (got {v})")
    return v


def _check_float(
    owner: str,
    name: str,
    value: Any,
    *,
    gt: float | None = None,
    ge: float | None = None,
    le: float | None = None,
    why: str = "",
) -> float:
    """``value`` as a finite float within the given bounds; ``why`` explains ``le``."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise _fail(owner, name, f"must be a number (got {type(value).__name__})")
    try:
        v = float(value)
    except OverflowError:  # a Python int beyond the float range
        raise _fail(
            owner, name, f"must be finite (got an integer of {int(value).bit_length()} bits)"
        ) from None
    if not math.isfinite(v):
        raise _fail(owner, name, f"must be finite (got {v})")
    if gt is not None and not v > gt:
        raise _fail(owner, name, f"must be > {gt} (got {v})")
    if ge is not None and not v >= ge:
        raise _fail(owner, name, f"must be >= {ge} (got {v})")
    if le is not None and not v <= le:
        raise _fail(owner, name, f"must be <= {le:g}{why} (got {v:g})")
    return v


def stamp_future_ns(stamp_ns: int, now_ns: int | None = None) -> int:
    """How far ``stamp_ns`` lies in the future of ``now_ns`` (default: this host's
    ``time.monotonic_ns()``) [ns]; 0 or negative for a stamp in the past. A stamp with more
    than :data:`MAX_STAMP_SKEW_NS` is invalid (module docstring, "Clock")."""
    return stamp_ns - (time.monotonic_ns() if now_ns is None else now_ns)


def _check_stamp(owner: str, name: str, value: Any) -> int:
    """A ``time.monotonic_ns()`` stamp [ns]: int64, >= 0, not in the future beyond the skew."""
    v = _check_int(owner, name, value)
    ahead_ns = stamp_future_ns(v)
    if ahead_ns > MAX_STAMP_SKEW_NS:
        raise _fail(
            owner,
            name,
            f"{ahead_ns / 1e6:.0f} ms in the future of this host's clock (time.monotonic_ns(); "
            f"at most {MAX_STAMP_SKEW_NS / 1e6:g} ms allowed, all rtdom processes share it)",
        )
    return v


def _check_bool(owner: str, name: str, value: Any) -> bool:
    if not isinstance(value, bool | np.bool_):
        raise _fail(owner, name, f"must be true or false (got {type(value).__name__})")
    return bool(value)


def _check_text(owner: str, name: str, value: Any, *, max_len: int = MAX_TEXT_LEN) -> str:
    if not isinstance(value, str):
        raise _fail(owner, name, f"must be a string (got {type(value).__name__})")
    if len(value) > max_len:
        raise _fail(owner, name, f"longer than {max_len} characters ({len(value)})")
    return value


def _check_name(owner: str, name: str, value: Any) -> str:
    text = _check_text(owner, name, value, max_len=MAX_NAME_LEN)
    if not _NAME_RE.fullmatch(text):
        raise _fail(
            owner,
            name,
            f"must be 1-{MAX_NAME_LEN} letters, digits, '-' or '_' (got {text!r})",
        )
    return text


def _check_enum(owner: str, name: str, value: Any, enum: type[E]) -> E:
    if isinstance(value, enum):
        return value
    for member in enum:
        if isinstance(value, str) and member.value == value:
            return member
    valid = ", ".join(repr(m.value) for m in enum)
    raise _fail(owner, name, f"must be one of {valid} (got {value!r})")


def _check_scalar_map(owner: str, name: str, value: Any) -> Mapping[str, Scalar]:
    if not isinstance(value, Mapping):
        raise _fail(owner, name, f"must be a map (got {type(value).__name__})")
    if len(value) > MAX_MAP_ENTRIES:
        raise _fail(owner, name, f"more than {MAX_MAP_ENTRIES} entries ({len(value)})")
    out: dict[str, Scalar] = {}
    for key, item in value.items():
        where = f"{name}[{key!r}]"
        _check_name(owner, f"{name} key", key)
        if item is None or isinstance(item, bool):
            out[key] = item
        elif isinstance(item, int | np.integer):
            out[key] = _check_int(owner, where, item, ge=-_INT64_MAX - 1)
        elif isinstance(item, float | np.floating):
            out[key] = _check_float(owner, where, item)
        elif isinstance(item, str):
            out[key] = _check_text(owner, where, item)
        else:
            raise _fail(
                owner, where, f"must be a bool, int, float, str or nil (got {type(item).__name__})"
            )
    return types.MappingProxyType(out)


def _check_array(
    owner: str,
    name: str,
    value: Any,
    *,
    dtype: str,
    shape: tuple[int | None, ...],
    max_elems: int,
    finite: bool,
    max_abs: float | None = None,
    unit: str = "",
) -> np.ndarray:
    """A read-only array of ``dtype`` whose shape matches ``shape`` (None = any length).

    Float fields accept any real numeric input and convert it; integer (image) fields
    require exactly their dtype, so a float image is refused instead of truncated. With
    ``max_abs`` every element must satisfy ``|x| <= max_abs`` (``unit`` names its unit).
    """
    target = _WIRE_DTYPES[dtype]
    if isinstance(value, np.ndarray):
        arr = value
    elif isinstance(value, list | tuple):
        try:
            arr = np.asarray(value)
        except (ValueError, TypeError) as exc:
            raise _fail(owner, name, f"not a regular array ({exc})") from None
    else:
        raise _fail(owner, name, f"must be an array (got {type(value).__name__})")
    if target.kind == "f":
        if arr.dtype.kind not in "fiu":
            raise _fail(owner, name, f"must be real numbers (got dtype {arr.dtype})")
        if arr.dtype != target:
            arr = arr.astype(target)
    elif arr.dtype.kind != target.kind or arr.dtype.itemsize != target.itemsize:
        raise _fail(owner, name, f"must have dtype {dtype} (got {arr.dtype})")
    if arr.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(arr.shape, shape, strict=True)
    ):
        want_text = "×".join("N" if s is None else str(s) for s in shape)
        raise _fail(owner, name, f"must have shape {want_text} (got {arr.shape})")
    if arr.size > max_elems:
        raise _fail(owner, name, f"more than {max_elems} elements ({arr.size})")
    if finite and target.kind == "f" and arr.size and not np.isfinite(arr).all():
        bad = int(np.flatnonzero(~np.isfinite(arr.reshape(-1)))[0])
        raise _fail(owner, name, f"must be finite ({arr.reshape(-1)[bad]} at flat index {bad})")
    if max_abs is not None and arr.size:
        # Two reductions, no temporary: the decoder runs on the loop thread for features.
        lo, hi = float(arr.min()), float(arr.max())
        if lo < -max_abs or hi > max_abs:
            flat = arr.reshape(-1)
            bad = int(np.argmin(flat) if lo < -max_abs else np.argmax(flat))
            raise _fail(
                owner,
                name,
                f"magnitude {abs(float(flat[bad])):g}{unit} at flat index {bad} exceeds the "
                f"bound {max_abs:g}{unit}",
            )
    view = arr.view()
    view.flags.writeable = False
    return view


# -------------------------------------------------------------------------- wire encoding


def _encode_array(arr: np.ndarray) -> dict[str, Any]:
    wire = next(
        k
        for k, d in _WIRE_DTYPES.items()
        if d.kind == arr.dtype.kind and d.itemsize == arr.dtype.itemsize
    )
    data = np.ascontiguousarray(arr, dtype=_WIRE_DTYPES[wire])
    return {"dtype": wire, "shape": list(data.shape), "bytes": data.data.cast("B")}


def _decode_array(owner: str, name: str, raw: Any, dtypes: tuple[str, ...]) -> np.ndarray:
    """The ndarray view of a wire array map; checks keys, dtype, shape and byte count."""
    if not isinstance(raw, dict):
        raise _fail(
            owner, name, f"must be an array map {{dtype, shape, bytes}} (got {type(raw).__name__})"
        )
    if set(raw) != _ARRAY_KEYS:
        raise _fail(
            owner,
            name,
            f"array map must have keys dtype, shape, bytes (got {sorted(map(str, raw))})",
        )
    dtype, shape, data = raw["dtype"], raw["shape"], raw["bytes"]
    if dtype not in dtypes:
        raise _fail(owner, name, f"dtype must be {' or '.join(dtypes)} (got {dtype!r})")
    if (
        not isinstance(shape, list)
        or len(shape) > _MAX_NDIM
        or not all(type(s) is int and 0 <= s <= MAX_IMAGE_PIXELS for s in shape)
    ):
        raise _fail(
            owner, name, f"shape must be a list of at most {_MAX_NDIM} sizes (got {shape!r})"
        )
    if not isinstance(data, bytes):
        raise _fail(owner, name, f"array bytes must be binary (got {type(data).__name__})")
    np_dtype = _WIRE_DTYPES[dtype]
    count = math.prod(shape)
    if count * np_dtype.itemsize != len(data):
        raise _fail(
            owner,
            name,
            f"shape {tuple(shape)} of {dtype} needs {count * np_dtype.itemsize} bytes, got {len(data)}",
        )
    return np.frombuffer(data, dtype=np_dtype).reshape(shape)


def _unpack(owner: str, data: Any, max_bytes: int) -> dict[str, Any]:
    """Parse payload bytes into a map; refuses oversize, non-msgpack and non-map payloads."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise MessageError("message", f"payload must be bytes (got {type(data).__name__})")
    size = data.nbytes if isinstance(data, memoryview) else len(data)
    if size == 0:
        raise MessageError("message", "empty payload")
    if size > max_bytes:
        raise MessageError("message", f"{size} bytes exceeds the {owner} cap of {max_bytes} bytes")
    try:
        obj = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            max_str_len=4 * MAX_TEXT_LEN,
            max_bin_len=max_bytes,
            max_array_len=16,
            max_map_len=4 * MAX_MAP_ENTRIES,
            max_ext_len=0,
        )
    except Exception as exc:  # msgpack raises many types: ExtraData, FormatError, StackError, …
        raise MessageError(
            "message", f"not valid msgpack ({type(exc).__name__}: {str(exc)[:120]})"
        ) from None
    if not isinstance(obj, dict):
        raise MessageError("message", f"must be a msgpack map (got {type(obj).__name__})")
    return obj


def _check_header(
    owner: str, obj: dict[str, Any], msg_type: MsgType, fields: frozenset[str]
) -> None:
    if "v" not in obj:
        raise _fail(owner, "v", "missing (not an rtdom message?)")
    version = obj["v"]
    if type(version) is not int or version != SCHEMA_VERSION:
        raise _fail(
            owner,
            "v",
            f"unsupported schema version {version!r} (this build reads {SCHEMA_VERSION})",
        )
    if obj.get("type") != msg_type.value:
        raise _fail(owner, "type", f"expected {msg_type.value!r} (got {obj.get('type')!r})")
    _check_keys(owner, obj, fields | {"v", "type"})


def _check_keys(owner: str, obj: dict[str, Any], allowed: frozenset[str] | set[str]) -> None:
    missing = sorted(allowed - set(obj))
    if missing:
        raise _fail(owner, missing[0], "missing")
    unknown = sorted(str(k) for k in set(obj) - allowed)
    if unknown:
        raise _fail(owner, unknown[0], f"unknown field (valid: {', '.join(sorted(allowed))})")


def _field_names(cls: type) -> frozenset[str]:
    return frozenset(f.name for f in dataclasses.fields(cls))


class _MessageBase(Message):
    """encode/decode shared by all messages; subclasses give TYPE, to_fields and from_fields."""

    TYPE: ClassVar[MsgType]
    MAX_BYTES: ClassVar[int] = MAX_MESSAGE_BYTES

    def encode(self) -> bytes:
        """The msgpack bytes. Raises MessageError if they exceed ``MAX_BYTES``."""
        data: bytes = msgpack.packb(self.to_map(), use_bin_type=True)
        if len(data) > self.MAX_BYTES:
            raise MessageError(
                "message",
                f"{len(data)} bytes exceeds the {type(self).__name__} cap of {self.MAX_BYTES} bytes",
            )
        return data

    def to_map(self) -> dict[str, Any]:
        out: dict[str, Any] = {"v": SCHEMA_VERSION, "type": self.TYPE.value}
        out.update(self._to_fields())
        return out

    def _to_fields(self) -> dict[str, Any]:
        raise NotImplementedError

    @classmethod
    def _from_fields(cls, obj: dict[str, Any]) -> Self:
        raise NotImplementedError

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview) -> Self:
        """Parse and validate a payload. Raises :class:`MessageError` and nothing else."""
        owner = cls.__name__
        obj = _unpack(owner, data, cls.MAX_BYTES)
        _check_header(owner, obj, cls.TYPE, _field_names(cls))
        try:
            return cls._from_fields(obj)
        except MessageError:
            raise
        except Exception as exc:  # a checker missed a case: still honour the one-error contract
            raise MessageError(
                owner, f"internal error while decoding ({type(exc).__name__}: {exc})"
            ) from exc


def _plain(m: Mapping[str, Scalar]) -> dict[str, Scalar]:
    return dict(m)


# ------------------------------------------------------------------------------ messages


@dataclass(frozen=True, eq=False)
class FeatureMsg(_MessageBase):
    """A feature vector from the perception process, on ``rtdom/{robot}/features/{name}``.

    Published at the camera rate (30 Hz). An invalid feature (object not found, markers
    occluded …) has ``valid=False`` and a non-empty ``reason``; its ``values`` may be empty
    but are never NaN. Values are bounded by :data:`MAX_FEATURE_ABS`; the stamp may not lie
    in the future (:data:`MAX_STAMP_SKEW_NS`).
    """

    TYPE: ClassVar[MsgType] = MsgType.FEATURE

    name: str  # extractor name, the {name} in the key
    values: np.ndarray  # (N,) float64, N <= MAX_FEATURE_DIM, units of the extractor
    valid: bool
    reason: str  # why invalid; may be "" when valid
    seq: int  # per-publisher counter, +1 per frame
    stamp_ns: int  # capture stamp of the frame, time.monotonic_ns() [ns]

    def __post_init__(self) -> None:
        o = type(self).__name__
        _set(self, "name", _check_name(o, "name", self.name))
        values = _check_array(
            o,
            "values",
            self.values,
            dtype="float64",
            shape=(None,),
            max_elems=MAX_FEATURE_DIM,
            finite=True,
            max_abs=MAX_FEATURE_ABS,
        )
        _set(self, "values", values)
        _set(self, "valid", _check_bool(o, "valid", self.valid))
        _set(self, "reason", _check_text(o, "reason", self.reason))
        _set(self, "seq", _check_int(o, "seq", self.seq))
        _set(self, "stamp_ns", _check_stamp(o, "stamp_ns", self.stamp_ns))
        if self.valid and values.size == 0:
            raise _fail(o, "values", "a valid feature needs at least one value")
        if not self.valid and not self.reason:
            raise _fail(o, "reason", "an invalid feature must say why")

    def _to_fields(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "values": _encode_array(self.values),
            "valid": self.valid,
            "reason": self.reason,
            "seq": self.seq,
            "stamp_ns": self.stamp_ns,
        }

    @classmethod
    def _from_fields(cls, obj: dict[str, Any]) -> Self:
        o = cls.__name__
        return cls(
            name=obj["name"],
            values=_decode_array(o, "values", obj["values"], ("float64",)),
            valid=obj["valid"],
            reason=obj["reason"],
            seq=obj["seq"],
            stamp_ns=obj["stamp_ns"],
        )


@dataclass(frozen=True, eq=False)
class GoalReply(_MessageBase):
    """The daemon's answer to a :class:`GoalRequest`."""

    TYPE: ClassVar[MsgType] = MsgType.GOAL_REPLY

    accepted: bool
    reason: str  # why rejected (or a note when accepted)
    goal_id: int  # >= 1 when accepted, 0 when rejected

    def __post_init__(self) -> None:
        o = type(self).__name__
        _set(self, "accepted", _check_bool(o, "accepted", self.accepted))
        _set(self, "reason", _check_text(o, "reason", self.reason))
        _set(self, "goal_id", _check_int(o, "goal_id", self.goal_id))
        if self.accepted and self.goal_id == 0:
            raise _fail(o, "goal_id", "an accepted goal needs an id >= 1")
        if not self.accepted and not self.reason:
            raise _fail(o, "reason", "a rejection must say why")

    @classmethod
    def rejected(cls, reason: str) -> Self:
        """A rejection with ``reason`` (used for malformed and overflowing requests)."""
        return cls(accepted=False, reason=reason, goal_id=0)

    def _to_fields(self) -> dict[str, Any]:
        return {"accepted": self.accepted, "reason": self.reason, "goal_id": self.goal_id}

    @classmethod
    def _from_fields(cls, obj: dict[str, Any]) -> Self:
        return cls(accepted=obj["accepted"], reason=obj["reason"], goal_id=obj["goal_id"])


def check_goal(
    owner: str, mode: Any, targets: Any, tolerance: Any, timeout_s: Any
) -> tuple[GoalMode, np.ndarray, float, float]:
    """The checks of a goal, once for the stack: ``(mode, targets, tolerance, timeout_s)``
    coerced, or :class:`MessageError` naming ``owner.field`` and the reason.

    :class:`GoalRequest` runs them when it is built or decoded, and
    :class:`rtdom.runtime.goals.Goal` runs them when a goal is built in process (lockstep,
    tasks), so a goal is bounded the same way wherever it comes from. ``targets``: a
    ``(K, D)`` array of real numbers (float64, read-only), 1 ≤ K ≤ MAX_GOAL_TARGETS (K = 1
    for ``single``), 1 ≤ D ≤ MAX_FEATURE_DIM, finite, |x| ≤ MAX_FEATURE_ABS; ``tolerance``
    in (0, MAX_GOAL_TOLERANCE]; ``timeout_s`` in [0, MAX_GOAL_TIMEOUT_S] [s], 0 = none.
    """
    o = owner
    mode = _check_enum(o, "mode", mode, GoalMode)
    targets = _check_array(
        o,
        "targets",
        targets,
        dtype="float64",
        shape=(None, None),
        max_elems=MAX_GOAL_TARGETS * MAX_FEATURE_DIM,
        finite=True,
        max_abs=MAX_FEATURE_ABS,
    )
    k, d = targets.shape
    if not 1 <= k <= MAX_GOAL_TARGETS:
        raise _fail(o, "targets", f"needs 1-{MAX_GOAL_TARGETS} targets (got {k})")
    if not 1 <= d <= MAX_FEATURE_DIM:
        raise _fail(o, "targets", f"feature dimension must be 1-{MAX_FEATURE_DIM} (got {d})")
    if mode is GoalMode.SINGLE and k != 1:
        raise _fail(o, "targets", f"mode 'single' takes exactly one target (got {k})")
    tolerance = _check_float(
        o,
        "tolerance",
        tolerance,
        gt=0.0,
        le=MAX_GOAL_TOLERANCE,
        why=" feature units (a larger reach radius would count goals reached at once)",
    )
    timeout_s = _check_float(
        o,
        "timeout_s",
        timeout_s,
        ge=0.0,
        le=MAX_GOAL_TIMEOUT_S,
        why=" s (24 h; 0 means no timeout)",
    )
    return mode, targets, tolerance, timeout_s


@dataclass(frozen=True, eq=False)
class GoalRequest(_MessageBase):
    """A goal for the daemon, a query on ``rtdom/{robot}/goal`` answered by :class:`GoalReply`."""

    TYPE: ClassVar[MsgType] = MsgType.GOAL_REQUEST
    REPLY: ClassVar[type[GoalReply]] = GoalReply

    mode: GoalMode
    targets: (
        np.ndarray
    )  # (K, D) float64 target feature vectors; K == 1 for SINGLE; |x| <= MAX_FEATURE_ABS
    tolerance: float  # (0, MAX_GOAL_TOLERANCE], distance ‖s − s*‖ counted as reached, feature units
    timeout_s: float  # [0, MAX_GOAL_TIMEOUT_S] [s]; 0 means no timeout
    feature: str  # name of the feature the targets are expressed in

    def __post_init__(self) -> None:
        o = type(self).__name__
        mode, targets, tolerance, timeout_s = check_goal(
            o, self.mode, self.targets, self.tolerance, self.timeout_s
        )
        _set(self, "mode", mode)
        _set(self, "targets", targets)
        _set(self, "tolerance", tolerance)
        _set(self, "timeout_s", timeout_s)
        _set(self, "feature", _check_name(o, "feature", self.feature))

    def _to_fields(self) -> dict[str, Any]:
        return {
            "mode": self.mode.value,
            "targets": _encode_array(self.targets),
            "tolerance": self.tolerance,
            "timeout_s": self.timeout_s,
            "feature": self.feature,
        }

    @classmethod
    def _from_fields(cls, obj: dict[str, Any]) -> Self:
        o = cls.__name__
        return cls(
            mode=obj["mode"],
            targets=_decode_array(o, "targets", obj["targets"], ("float64",)),
            tolerance=obj["tolerance"],
            timeout_s=obj["timeout_s"],
            feature=obj["feature"],
        )


@dataclass(frozen=True, eq=False)
class CmdReply(_MessageBase):
    """The daemon's answer to a :class:`CmdRequest`; ``status`` is a small scalar map."""

    TYPE: ClassVar[MsgType] = MsgType.CMD_REPLY

    ok: bool
    reason: str  # why not ok (or a note)
    status: Mapping[str, Scalar]  # e.g. {"mode": "running", "goal_id": 3, "ticks": 1200}

    def __post_init__(self) -> None:
        o = type(self).__name__
        _set(self, "ok", _check_bool(o, "ok", self.ok))
        _set(self, "reason", _check_text(o, "reason", self.reason))
        _set(self, "status", _check_scalar_map(o, "status", self.status))
        if not self.ok and not self.reason:
            raise _fail(o, "reason", "a failed command must say why")

    @classmethod
    def rejected(cls, reason: str) -> Self:
        """A refusal with ``reason`` (used for malformed and overflowing requests)."""
        return cls(ok=False, reason=reason, status={})

    def _to_fields(self) -> dict[str, Any]:
        return {"ok": self.ok, "reason": self.reason, "status": _plain(self.status)}

    @classmethod
    def _from_fields(cls, obj: dict[str, Any]) -> Self:
        return cls(ok=obj["ok"], reason=obj["reason"], status=obj["status"])


@dataclass(frozen=True, eq=False)
class CmdRequest(_MessageBase):
    """A command, a query on ``rtdom/{robot}/cmd`` answered by :class:`CmdReply`."""

    TYPE: ClassVar[MsgType] = MsgType.CMD_REQUEST
    REPLY: ClassVar[type[CmdReply]] = CmdReply

    command: Command

    def __post_init__(self) -> None:
        _set(self, "command", _check_enum(type(self).__name__, "command", self.command, Command))

    def _to_fields(self) -> dict[str, Any]:
        return {"command": self.command.value}

    @classmethod
    def _from_fields(cls, obj: dict[str, Any]) -> Self:
        return cls(command=obj["command"])


@dataclass(frozen=True, eq=False)
class LoopStats:
    """Controller loop telemetry inside :class:`StateMsg` (Polymetis-style latency feedback)."""

    ticks: int  # ticks run since start
    overruns: int  # ticks whose work exceeded the period (cycles skipped, not caught up)
    deadline_misses: Mapping[str, int]  # stage name ("act", "ik", …) → misses since start
    last_compute_ms: float  # work time of the last tick [ms]
    prev_tick_latency_ms: float  # wake-up → targets written, previous tick [ms]

    def __post_init__(self) -> None:
        o = "StateMsg.loop"
        _set(self, "ticks", _check_int(o, "ticks", self.ticks))
        _set(self, "overruns", _check_int(o, "overruns", self.overruns))
        misses = self.deadline_misses
        if not isinstance(misses, Mapping):
            raise _fail(o, "deadline_misses", f"must be a map (got {type(misses).__name__})")
        if len(misses) > MAX_MAP_ENTRIES:
            raise _fail(o, "deadline_misses", f"more than {MAX_MAP_ENTRIES} stages ({len(misses)})")
        checked = {
            _check_name(o, "deadline_misses key", k): _check_int(o, f"deadline_misses[{k!r}]", v)
            for k, v in misses.items()
        }
        _set(self, "deadline_misses", types.MappingProxyType(checked))
        _set(
            self,
            "last_compute_ms",
            _check_float(o, "last_compute_ms", self.last_compute_ms, ge=0.0, le=MAX_DURATION_MS),
        )
        _set(
            self,
            "prev_tick_latency_ms",
            _check_float(
                o, "prev_tick_latency_ms", self.prev_tick_latency_ms, ge=0.0, le=MAX_DURATION_MS
            ),
        )

    def to_map(self) -> dict[str, Any]:
        return {
            "ticks": self.ticks,
            "overruns": self.overruns,
            "deadline_misses": dict(self.deadline_misses),
            "last_compute_ms": self.last_compute_ms,
            "prev_tick_latency_ms": self.prev_tick_latency_ms,
        }

    @classmethod
    def from_map(cls, raw: Any) -> LoopStats:
        if not isinstance(raw, dict):
            raise _fail("StateMsg", "loop", f"must be a map (got {type(raw).__name__})")
        _check_keys("StateMsg.loop", raw, _field_names(cls))
        return cls(**raw)


_JOINT_FIELDS = ("left_q_target_rad", "right_q_target_rad", "left_q_rad", "right_q_rad")


@dataclass(frozen=True, eq=False)
class StateMsg(_MessageBase):
    """The daemon's state at 30 Hz on ``rtdom/{robot}/state``.

    Joint vectors are per arm, ABB order joint_1 … joint_7 [rad], |q| <= MAX_JOINT_ABS_RAD:
    the targets the daemon last wrote to the servo and the joints it last read back.
    """

    TYPE: ClassVar[MsgType] = MsgType.STATE

    seq: int  # tick number
    stamp_ns: int  # tick start, time.monotonic_ns() [ns]
    mode: DaemonMode
    controller: str  # registry name of the active controller
    goal_id: int  # active goal, 0 if none
    feature_error: float | None  # ‖s − s*‖ for the active goal (feature units), None if none
    loop: LoopStats
    left_q_target_rad: np.ndarray  # (7,)
    right_q_target_rad: np.ndarray  # (7,)
    left_q_rad: np.ndarray  # (7,)
    right_q_rad: np.ndarray  # (7,)
    fault: str = ""  # why the mode is FAULT (one line for a person); "" otherwise

    def __post_init__(self) -> None:
        o = type(self).__name__
        _set(self, "seq", _check_int(o, "seq", self.seq))
        _set(self, "stamp_ns", _check_stamp(o, "stamp_ns", self.stamp_ns))
        _set(self, "mode", _check_enum(o, "mode", self.mode, DaemonMode))
        _set(self, "controller", _check_name(o, "controller", self.controller))
        _set(self, "goal_id", _check_int(o, "goal_id", self.goal_id))
        if self.feature_error is not None:
            _set(
                self,
                "feature_error",
                _check_float(o, "feature_error", self.feature_error, ge=0.0, le=MAX_FEATURE_ERROR),
            )
        if not isinstance(self.loop, LoopStats):
            raise _fail(o, "loop", f"must be LoopStats (got {type(self.loop).__name__})")
        for name in _JOINT_FIELDS:
            arr = _check_array(
                o,
                name,
                getattr(self, name),
                dtype="float64",
                shape=(N_ARM_JOINTS,),
                max_elems=N_ARM_JOINTS,
                finite=True,
                max_abs=MAX_JOINT_ABS_RAD,
                unit=" rad",
            )
            _set(self, name, arr)
        _set(self, "fault", _check_text(o, "fault", self.fault))

    def _to_fields(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "seq": self.seq,
            "stamp_ns": self.stamp_ns,
            "mode": self.mode.value,
            "controller": self.controller,
            "goal_id": self.goal_id,
            "feature_error": self.feature_error,
            "loop": self.loop.to_map(),
            "fault": self.fault,
        }
        for name in _JOINT_FIELDS:
            out[name] = _encode_array(getattr(self, name))
        return out

    @classmethod
    def _from_fields(cls, obj: dict[str, Any]) -> Self:
        o = cls.__name__
        joints = {name: _decode_array(o, name, obj[name], ("float64",)) for name in _JOINT_FIELDS}
        return cls(
            seq=obj["seq"],
            stamp_ns=obj["stamp_ns"],
            mode=obj["mode"],
            controller=obj["controller"],
            goal_id=obj["goal_id"],
            feature_error=obj["feature_error"],
            loop=LoopStats.from_map(obj["loop"]),
            fault=obj["fault"],
            **joints,
        )


@dataclass(frozen=True, eq=False)
class EventMsg(_MessageBase):
    """Something that happened in the daemon, on ``rtdom/{robot}/events``."""

    TYPE: ClassVar[MsgType] = MsgType.EVENT

    kind: EventKind
    text: str  # one line for a person
    stamp_ns: int  # when it happened, time.monotonic_ns() [ns]
    data: Mapping[str, Scalar]  # details, e.g. {"stage": "act", "elapsed_ms": 7.1}

    def __post_init__(self) -> None:
        o = type(self).__name__
        _set(self, "kind", _check_enum(o, "kind", self.kind, EventKind))
        _set(self, "text", _check_text(o, "text", self.text))
        _set(self, "stamp_ns", _check_stamp(o, "stamp_ns", self.stamp_ns))
        _set(self, "data", _check_scalar_map(o, "data", self.data))

    def _to_fields(self) -> dict[str, Any]:
        return {
            "kind": self.kind.value,
            "text": self.text,
            "stamp_ns": self.stamp_ns,
            "data": _plain(self.data),
        }

    @classmethod
    def _from_fields(cls, obj: dict[str, Any]) -> Self:
        return cls(kind=obj["kind"], text=obj["text"], stamp_ns=obj["stamp_ns"], data=obj["data"])


@dataclass(frozen=True, eq=False)
class RgbdFrameMsg(_MessageBase):
    """An RGB-D frame on ``rtdom/{robot}/camera/rgbd`` (Zenoh shared memory on one host).

    Camera frame: OpenCV optical convention (x right, y down, z forward), pixel (u, v) with
    u along the image width; ``intrinsics`` are the pinhole (fx, fy, cx, cy) [px]. Depth is
    along the optical axis [m], 0 where invalid.
    """

    TYPE: ClassVar[MsgType] = MsgType.RGBD_FRAME
    MAX_BYTES: ClassVar[int] = MAX_FRAME_BYTES

    seq: int  # frame counter
    stamp_ns: int  # capture stamp, time.monotonic_ns() [ns]
    rgb: np.ndarray  # (H, W, 3) uint8
    depth_m: np.ndarray  # (H, W) float32 [m], >= 0, 0 = invalid
    intrinsics: tuple[float, float, float, float]  # fx, fy, cx, cy [px]
    T_world_camera: np.ndarray  # (4, 4) float64 homogeneous transform, world ← camera [m]

    def __post_init__(self) -> None:
        o = type(self).__name__
        _set(self, "seq", _check_int(o, "seq", self.seq))
        _set(self, "stamp_ns", _check_stamp(o, "stamp_ns", self.stamp_ns))
        rgb = _check_array(
            o,
            "rgb",
            self.rgb,
            dtype="uint8",
            shape=(None, None, 3),
            max_elems=3 * MAX_IMAGE_PIXELS,
            finite=False,
        )
        h, w = rgb.shape[:2]
        if not (
            1 <= h <= MAX_IMAGE_SIDE_PX
            and 1 <= w <= MAX_IMAGE_SIDE_PX
            and h * w <= MAX_IMAGE_PIXELS
        ):
            raise _fail(
                o,
                "rgb",
                f"image size {w}×{h} px outside 1-{MAX_IMAGE_SIDE_PX} per side / {MAX_IMAGE_PIXELS} px",
            )
        _set(self, "rgb", rgb)
        depth = _check_array(
            o,
            "depth_m",
            self.depth_m,
            dtype="float32",
            shape=(h, w),
            max_elems=MAX_IMAGE_PIXELS,
            finite=True,
            max_abs=MAX_DEPTH_M,
            unit=" m",
        )
        if depth.size and float(depth.min()) < 0.0:
            raise _fail(o, "depth_m", f"must be >= 0 (min {float(depth.min())})")
        _set(self, "depth_m", depth)
        k = self.intrinsics
        if not isinstance(k, list | tuple | np.ndarray) or len(k) != 4:
            raise _fail(o, "intrinsics", f"must be (fx, fy, cx, cy) (got {k!r:.80})")
        px = MAX_INTRINSIC_PX
        fx = _check_float(o, "intrinsics[0] (fx)", k[0], gt=0.0, le=px, why=" px")
        fy = _check_float(o, "intrinsics[1] (fy)", k[1], gt=0.0, le=px, why=" px")
        cx = _check_float(o, "intrinsics[2] (cx)", k[2], ge=-px, le=px, why=" px")
        cy = _check_float(o, "intrinsics[3] (cy)", k[3], ge=-px, le=px, why=" px")
        _set(self, "intrinsics", (fx, fy, cx, cy))
        T = _check_array(
            o,
            "T_world_camera",
            self.T_world_camera,
            dtype="float64",
            shape=(4, 4),
            max_elems=16,
            finite=True,
        )
        if float(np.max(np.abs(T[:3, 3]))) > MAX_POSITION_M:
            raise _fail(
                o,
                "T_world_camera",
                f"camera position {T[:3, 3].tolist()} m beyond {MAX_POSITION_M:g} m of the origin",
            )
        if not np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0]):
            raise _fail(o, "T_world_camera", f"last row must be [0, 0, 0, 1] (got {T[3].tolist()})")
        R = T[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=_ROTATION_ATOL) or np.linalg.det(R) <= 0.0:
            raise _fail(o, "T_world_camera", "rotation part must be orthonormal with det +1")
        _set(self, "T_world_camera", T)

    def _to_fields(self) -> dict[str, Any]:
        return {
            "seq": self.seq,
            "stamp_ns": self.stamp_ns,
            "rgb": _encode_array(self.rgb),
            "depth_m": _encode_array(self.depth_m),
            "intrinsics": list(self.intrinsics),
            "T_world_camera": _encode_array(self.T_world_camera),
        }

    @classmethod
    def _from_fields(cls, obj: dict[str, Any]) -> Self:
        o = cls.__name__
        intrinsics = obj["intrinsics"]
        if not isinstance(intrinsics, list):
            raise _fail(
                o, "intrinsics", f"must be an array of 4 numbers (got {type(intrinsics).__name__})"
            )
        return cls(
            seq=obj["seq"],
            stamp_ns=obj["stamp_ns"],
            rgb=_decode_array(o, "rgb", obj["rgb"], ("uint8",)),
            depth_m=_decode_array(o, "depth_m", obj["depth_m"], ("float32",)),
            intrinsics=tuple(intrinsics),  # type: ignore[arg-type]  # length checked in __post_init__
            T_world_camera=_decode_array(o, "T_world_camera", obj["T_world_camera"], ("float64",)),
        )


def _set(obj: object, name: str, value: Any) -> None:
    """Store a coerced field on a frozen dataclass (only from its ``__post_init__``)."""
    object.__setattr__(obj, name, value)


#: Every message class by its ``"type"`` value.
MESSAGE_TYPES: dict[MsgType, type[_MessageBase]] = {
    cls.TYPE: cls
    for cls in (
        FeatureMsg,
        GoalRequest,
        GoalReply,
        CmdRequest,
        CmdReply,
        StateMsg,
        EventMsg,
        RgbdFrameMsg,
    )
}


def message_type_of(data: bytes | bytearray | memoryview) -> MsgType:
    """The :class:`MsgType` of a payload (checks the version too). Raises MessageError."""
    obj = _unpack("message", data, MAX_FRAME_BYTES)
    if "v" not in obj:
        raise MessageError("message.v", "missing (not an rtdom message?)")
    if type(obj["v"]) is not int or obj["v"] != SCHEMA_VERSION:
        raise MessageError(
            "message.v",
            f"unsupported schema version {obj['v']!r} (this build reads {SCHEMA_VERSION})",
        )
    raw = obj.get("type")
    for t in MsgType:
        if t.value == raw:
            return t
    valid = ", ".join(repr(t.value) for t in MsgType)
    raise MessageError("message.type", f"must be one of {valid} (got {raw!r})")


def decode_any(data: bytes | bytearray | memoryview) -> Message:
    """Decode a payload of any rtdom message type (tools, loggers). Raises MessageError.

    Parses the map twice (type, then the full decode); use the class's ``decode`` on hot paths.
    """
    return MESSAGE_TYPES[message_type_of(data)].decode(data)
