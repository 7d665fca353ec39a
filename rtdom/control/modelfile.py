"""The versioned model file: arrays plus JSON metadata, written atomically, read with checks.

One format serves every offline model of :mod:`rtdom.control`: the random-forest
controller (kind ``"forest"``) and the visual feedback dictionary (``"dictionary"``). The
recorded ``(s, r)`` streams the dictionary is built from are MCAP files
(:mod:`rtdom.tasks.recorder`); their old kind ``"recording"`` here is gone, and the recorder's
reader refuses such a file with a line saying to record it again.

File layout (``.npz``: an uncompressed zip of ``.npy`` members, read with
``allow_pickle=False``, so loading a file never executes code):

- ``__meta__``: a 1-D ``uint8`` array holding UTF-8 JSON with
  ``{"format": "rtdom-model", "version": 1, "kind": ..., "created_at": ISO-8601 UTC,
  "arrays": {name: {"dtype": "float64", "shape": [...]}, ...}, "meta": {...}}``.
  ``meta`` is the producer's metadata (task names, feature spec, seed, metrics, training
  parameters, units); the ``arrays`` manifest lets the reader tell a missing or reshaped
  member from a corrupt one.
- one member per named array: numeric dtypes only (bool, integer, float), no object arrays.

Atomicity: :func:`write_model_file` writes to a temporary file in the destination's
directory, ``fsync``\\ s it, renames it over the destination with ``os.replace`` (atomic on
POSIX within one file system) and ``fsync``\\ s the directory. A process killed at any point
leaves either the previous file or the complete new one at ``path``, never a partial one; at
worst a stale ``.<name>.*.tmp`` file remains beside it, which readers never open.

Reading (:func:`read_model_file`) refuses, with :class:`ModelFileError` naming the file and
the reason: a missing, truncated or corrupt file (zip structure or member CRC), a file of
another format, another version or another kind, a missing or extra array, an array whose
dtype or shape differs from the manifest or from the caller's shape contract, and
non-finite values in any float array.

Threads: file I/O; call at start-up or from a training tool, never in the control loop.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import tempfile
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "META_KEY",
    "ModelFile",
    "ModelFileError",
    "ModelKind",
    "ShapeSpec",
    "read_model_file",
    "write_model_file",
]

#: Value of the ``format`` field; anything else is not an rtdom model file.
FORMAT_NAME = "rtdom-model"
#: Version of the layout described in the module docstring. Bump on any incompatible change;
#: readers refuse other versions rather than guess.
FORMAT_VERSION = 1
#: Name of the metadata member.
META_KEY = "__meta__"

ModelKind = Literal["forest", "dictionary"]
_KINDS: tuple[str, ...] = ("forest", "dictionary")

#: A shape contract: one entry per axis, an int (that exact length) or a str (a symbol that
#: must take the same length wherever it appears in one file, e.g. ``"N"`` rows of S and R).
ShapeSpec = tuple[int | str, ...]

#: Largest metadata JSON accepted [bytes]; a larger ``__meta__`` means a damaged file.
MAX_META_BYTES = 16 * 1024 * 1024


class ModelFileError(ValueError):
    """A model file that cannot be used; ``str()`` is ``"<path>: <reason>"``."""

    def __init__(self, path: str | os.PathLike[str], reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


@dataclass(frozen=True)
class ModelFile:
    """A model file's contents after all checks.

    Attributes:
        kind: ``"forest"`` or ``"dictionary"``.
        version: the format version (always :data:`FORMAT_VERSION` once read).
        created_at: ISO-8601 UTC time of writing.
        arrays: the named arrays (read-only views are not enforced; callers copy if they
            mutate).
        meta: the producer's metadata mapping (JSON types).
    """

    kind: str
    version: int
    created_at: str
    arrays: dict[str, np.ndarray]
    meta: dict[str, Any]


def _check_array(name: str, a: object) -> np.ndarray:
    if not isinstance(name, str) or not name or name == META_KEY or "/" in name:
        raise ValueError(f"arrays: invalid array name {name!r}")
    arr = np.asarray(a)
    if arr.dtype.kind not in "biuf":
        raise ValueError(f"arrays[{name!r}]: dtype {arr.dtype} is not bool, integer or float")
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise ValueError(f"arrays[{name!r}]: must be finite (contains NaN or inf)")
    return np.ascontiguousarray(arr)


def write_model_file(
    path: str | os.PathLike[str],
    kind: ModelKind,
    arrays: Mapping[str, np.ndarray],
    meta: Mapping[str, Any],
    *,
    compress: bool = False,
) -> Path:
    """Write ``arrays`` and ``meta`` to ``path`` atomically; return the resolved path.

    Args:
        path: destination file (conventionally ``*.npz``); its directory must exist.
        kind: what the file holds (see the module docstring).
        arrays: named numeric arrays; float arrays must be finite.
        meta: JSON-serialisable metadata (task, features, seed, metrics, ...). Non-finite
            floats are refused (JSON has no NaN).
        compress: deflate the members (smaller recordings, slower to write and read).

    Raises:
        ValueError: an invalid kind, array or metadata, naming the argument.
        OSError: the file system refused the write; the destination is then unchanged.
    """
    if kind not in _KINDS:
        raise ValueError(f"kind: must be one of {', '.join(_KINDS)} (got {kind!r})")
    checked = {name: _check_array(name, a) for name, a in arrays.items()}
    header = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "kind": kind,
        "created_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "arrays": {n: {"dtype": a.dtype.str, "shape": list(a.shape)} for n, a in checked.items()},
        "meta": dict(meta),
    }
    try:
        text = json.dumps(header, allow_nan=False, sort_keys=True)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"meta: not JSON-serialisable without NaN/inf ({exc})") from None
    members: dict[str, np.ndarray] = {META_KEY: np.frombuffer(text.encode("utf-8"), np.uint8)}
    members.update(checked)

    dest = Path(path).resolve()
    directory = dest.parent
    fd, tmp_name = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as fh:
            if compress:
                np.savez_compressed(fh, allow_pickle=False, **members)  # type: ignore[arg-type]
            else:
                np.savez(fh, allow_pickle=False, **members)  # type: ignore[arg-type]
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp_name, dest)
    except BaseException:
        # Remove the partial temporary file; the destination was never touched.
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp_name)
        raise
    _fsync_directory(directory)
    return dest


def _fsync_directory(directory: Path) -> None:
    """Make the rename durable. Some file systems refuse a directory fsync (EINVAL); the
    rename is still atomic there, only its durability across a power cut is the FS's."""
    try:
        dfd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dfd)
    except OSError as exc:
        if exc.errno not in (22, 95):  # EINVAL, EOPNOTSUPP: not supported for directories
            raise
    finally:
        os.close(dfd)


def _bind_shapes(
    path: str, arrays: Mapping[str, np.ndarray], shapes: Mapping[str, ShapeSpec]
) -> dict[str, int]:
    """Check ``arrays`` against the shape contract; return the bound symbols."""
    bound: dict[str, int] = {}
    for name, spec in shapes.items():
        a = arrays[name]
        if a.ndim != len(spec):
            raise ModelFileError(
                path, f"array {name!r}: expected {len(spec)} dimensions, got shape {a.shape}"
            )
        for axis, (want, got) in enumerate(zip(spec, a.shape, strict=True)):
            if isinstance(want, int):
                if got != want:
                    raise ModelFileError(
                        path, f"array {name!r}: axis {axis} has length {got}, expected {want}"
                    )
            elif want in bound:
                if got != bound[want]:
                    raise ModelFileError(
                        path,
                        f"array {name!r}: axis {axis} has length {got}, but {want} = "
                        f"{bound[want]} elsewhere in the file",
                    )
            else:
                bound[want] = int(got)
    return bound


def read_model_file(
    path: str | os.PathLike[str],
    kind: ModelKind,
    shapes: Mapping[str, ShapeSpec] | None = None,
    *,
    optional: Sequence[str] = (),
) -> ModelFile:
    """Read and check a model file of ``kind``; :class:`ModelFileError` with the reason if not.

    Args:
        path: the file.
        kind: the kind the caller expects; a file of another kind is refused.
        shapes: the arrays the caller needs and their shape contract (see
            :data:`ShapeSpec`); each must be present. Arrays the contract does not name
            are refused unless listed in ``optional`` (an unexpected array means the file
            was written by something else).
        optional: names of arrays that may be present or absent.
    """
    p = str(path)
    if not os.path.isfile(p):
        raise ModelFileError(p, "no such file")
    try:
        with np.load(p, allow_pickle=False) as npz:
            names = list(npz.files)
            if META_KEY not in names:
                raise ModelFileError(p, f"not an rtdom model file (no {META_KEY} member)")
            meta_raw = npz[META_KEY]
            if meta_raw.dtype != np.uint8 or meta_raw.ndim != 1 or meta_raw.size > MAX_META_BYTES:
                raise ModelFileError(p, f"metadata member {META_KEY} is malformed")
            header = _parse_header(p, bytes(meta_raw.tobytes()))
            _check_header(p, header, kind)
            manifest: dict[str, Any] = header["arrays"]
            present = sorted(n for n in names if n != META_KEY)
            missing = sorted(set(manifest) - set(present))
            if missing:
                raise ModelFileError(p, f"missing arrays: {', '.join(missing)}")
            extra = sorted(set(present) - set(manifest))
            if extra:
                raise ModelFileError(p, f"arrays not in the manifest: {', '.join(extra)}")
            arrays = {n: npz[n] for n in present}
    except ModelFileError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError) as exc:
        raise ModelFileError(p, f"truncated or corrupt file ({exc})") from None
    except (OSError, ValueError, KeyError) as exc:
        # np.load raises ValueError/OSError for a non-zip or damaged member header.
        raise ModelFileError(p, f"unreadable or corrupt file ({exc})") from None

    for n, a in arrays.items():
        entry = manifest[n]
        if not isinstance(entry, dict):
            raise ModelFileError(p, f"manifest entry of {n!r} is malformed")
        if a.dtype.str != entry.get("dtype") or list(a.shape) != entry.get("shape"):
            raise ModelFileError(
                p,
                f"array {n!r}: {a.dtype.str} {list(a.shape)} does not match the manifest "
                f"({entry.get('dtype')} {entry.get('shape')})",
            )
        if a.dtype.kind not in "biuf":
            raise ModelFileError(p, f"array {n!r}: dtype {a.dtype} is not numeric")
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise ModelFileError(p, f"array {n!r}: contains NaN or inf")
    if shapes is not None:
        missing = sorted(set(shapes) - set(arrays))
        if missing:
            raise ModelFileError(p, f"missing arrays: {', '.join(missing)}")
        unexpected = sorted(set(arrays) - set(shapes) - set(optional))
        if unexpected:
            raise ModelFileError(p, f"unexpected arrays: {', '.join(unexpected)}")
        _bind_shapes(p, arrays, shapes)
    return ModelFile(
        kind=header["kind"],
        version=int(header["version"]),
        created_at=str(header.get("created_at", "")),
        arrays=arrays,
        meta=dict(header["meta"]),
    )


def _parse_header(path: str, raw: bytes) -> dict[str, Any]:
    try:
        header = json.loads(raw.decode("utf-8"), parse_constant=_refuse_constant)
    except (UnicodeDecodeError, json.JSONDecodeError, ValueError) as exc:
        raise ModelFileError(path, f"metadata is not valid JSON ({exc})") from None
    if not isinstance(header, dict):
        raise ModelFileError(path, "metadata is not a JSON object")
    return header


def _refuse_constant(name: str) -> float:
    raise ValueError(f"non-finite constant {name} in metadata")


def _check_header(path: str, header: Mapping[str, Any], kind: str) -> None:
    fmt = header.get("format")
    if fmt != FORMAT_NAME:
        raise ModelFileError(path, f"format is {fmt!r}, not {FORMAT_NAME!r}")
    version = header.get("version")
    if version != FORMAT_VERSION:
        raise ModelFileError(
            path, f"format version {version!r} is not supported (this rtdom reads {FORMAT_VERSION})"
        )
    got = header.get("kind")
    if got != kind:
        raise ModelFileError(path, f"holds a {got!r} model, expected {kind!r}")
    if not isinstance(header.get("arrays"), dict):
        raise ModelFileError(path, "metadata has no array manifest")
    if not isinstance(header.get("meta"), dict):
        raise ModelFileError(path, "metadata has no 'meta' object")
