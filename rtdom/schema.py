"""Declarative config schema: frozen dataclasses whose fields carry type, default, doc, range.

Every config section in rtdom is a frozen dataclass built with :func:`param`. Loading
(:func:`build`) walks the dataclass against a TOML table and rejects, before anything
starts, unknown keys, wrong types, out-of-range values and broken cross-field invariants
(a section's ``validate()`` method), raising :class:`ConfigError` that names the file and
the dotted field. The CLI turns that error into one line on stderr and exit status 2.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from typing import Any, Literal, TypeVar, get_args, get_origin


class ConfigError(ValueError):
    """A config value that cannot be used. ``str()`` is one readable line."""

    def __init__(self, source: str, field: str, message: str) -> None:
        self.source = source
        self.field = field
        self.message = message
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{field}: {message}" if field else f"{where}{message}")


def param(
    default: Any,
    doc: str,
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
    length: int | None = None,
) -> Any:
    """A config field: default, one-line description (with units) and range.

    Ranges apply to numbers and element-wise to tuples of numbers; ``length`` fixes a
    tuple's length. Mutable defaults are not allowed: use tuples.
    """
    meta = {"doc": doc, "gt": gt, "ge": ge, "lt": lt, "le": le, "length": length}
    if dataclasses.is_dataclass(default):
        return dataclasses.field(default_factory=lambda: default, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


T = TypeVar("T")


def _type_name(tp: Any) -> str:
    if get_origin(tp) is Literal:
        return " | ".join(repr(a) for a in get_args(tp))
    return getattr(tp, "__name__", str(tp))


def _check_range(value: float, meta: Mapping[str, Any], source: str, name: str) -> None:
    if not math.isfinite(value):
        raise ConfigError(source, name, f"must be finite (got {value})")
    for key, ok, text in (
        ("gt", lambda a, b: a > b, ">"),
        ("ge", lambda a, b: a >= b, ">="),
        ("lt", lambda a, b: a < b, "<"),
        ("le", lambda a, b: a <= b, "<="),
    ):
        bound = meta.get(key)
        if bound is not None and not ok(value, bound):
            raise ConfigError(source, name, f"must be {text} {bound} (got {value})")


def _coerce(tp: Any, value: Any, meta: Mapping[str, Any], source: str, name: str) -> Any:
    origin = get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(source, name, f"must be a table, got {type(value).__name__}")
        return build(tp, value, source=source, prefix=name)  # type: ignore[arg-type]
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            valid = ", ".join(repr(c) for c in choices)
            raise ConfigError(source, name, f"must be one of {valid} (got {value!r})")
        return value
    if origin in (types.UnionType, typing.Union):
        args = [a for a in get_args(tp) if a is not type(None)]
        if value is None and len(args) < len(get_args(tp)):
            return None
        errors = []
        for a in args:
            try:
                return _coerce(a, value, meta, source, name)
            except ConfigError as exc:
                errors.append(exc.message)
        raise ConfigError(source, name, "; ".join(errors))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(source, name, f"must be true or false (got {value!r})")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(source, name, f"must be an integer (got {value!r})")
        _check_range(value, meta, source, name)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(source, name, f"must be a number (got {value!r})")
        _check_range(float(value), meta, source, name)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(source, name, f"must be a string (got {value!r})")
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(source, name, f"must be an array (got {value!r})")
        targs = get_args(tp)
        length = meta.get("length")
        if length is not None and len(value) != length:
            raise ConfigError(source, name, f"must have {length} elements (got {len(value)})")
        elem = targs[0]
        if len(targs) == 2 and targs[1] is Ellipsis or len(targs) == 1:
            return tuple(
                _coerce(elem, v, meta, source, f"{name}[{i}]") for i, v in enumerate(value)
            )
        if len(value) != len(targs):
            raise ConfigError(source, name, f"must have {len(targs)} elements (got {len(value)})")
        return tuple(
            _coerce(a, v, meta, source, f"{name}[{i}]")
            for i, (a, v) in enumerate(zip(targs, value, strict=True))
        )
    raise ConfigError(source, name, f"unsupported field type {_type_name(tp)}")


def build(
    cls: type[T],
    data: Mapping[str, Any],
    *,
    source: str = "",
    prefix: str = "",
    base: T | None = None,
) -> T:
    """Build and validate the dataclass ``cls`` from a (TOML) mapping.

    Missing keys take their values from ``base`` (default: ``cls()``), and a nested section
    starts from its parent's default instance, so a file only states what differs from the
    embedded default. Unknown keys are rejected with the list of valid names. After the fields, ``cls.validate(self)`` (if defined) checks invariants and
    raises ``ValueError("field: message")``, which is re-raised as :class:`ConfigError`.
    """
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f"[{prefix}] " if prefix else ""
        raise ConfigError(
            source,
            f"{prefix}.{unknown[0]}" if prefix else unknown[0],
            f"unknown key {where}(valid keys: {', '.join(sorted(fields))})",
        )
    start = cls() if base is None else base
    kwargs: dict[str, Any] = {}
    for fname, f in fields.items():
        if fname not in data:
            continue
        dotted = f"{prefix}.{fname}" if prefix else fname
        tp = hints[fname]
        if dataclasses.is_dataclass(tp) and isinstance(data[fname], Mapping):
            kwargs[fname] = build(
                tp,  # type: ignore[arg-type]
                data[fname],
                source=source,
                prefix=dotted,
                base=getattr(start, fname),
            )
        else:
            kwargs[fname] = _coerce(tp, data[fname], f.metadata, source, dotted)
    obj = dataclasses.replace(start, **kwargs)  # type: ignore[type-var]
    validate = getattr(obj, "validate", None)
    if validate is not None:
        try:
            validate()
        except ConfigError:
            raise
        except ValueError as exc:
            text = str(exc)
            field, _, message = text.partition(": ")
            dotted = f"{prefix}.{field}" if prefix else field
            raise ConfigError(source, dotted, message or text) from None
    return obj


def describe(cls: type, prefix: str = "", default: Any = None) -> list[tuple[str, str, str, str]]:
    """(dotted name, type, default, doc) rows for the README's config reference.

    Defaults are read from ``default`` (an instance; ``cls()`` when None), so a section
    whose parent sets a different default instance shows the parent's values.
    """
    rows: list[tuple[str, str, str, str]] = []
    hints = typing.get_type_hints(cls)
    obj = cls() if default is None else default
    for f in dataclasses.fields(cls):
        dotted = f"{prefix}.{f.name}" if prefix else f.name
        tp = hints[f.name]
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(tp):
            rows.extend(describe(tp, dotted, value))  # type: ignore[arg-type]
            continue
        rows.append((dotted, _type_name(tp), repr(value), f.metadata.get("doc", "")))
    return rows


def to_dict(obj: Any) -> dict[str, Any]:
    """A config dataclass as a plain TOML-able mapping (tuples become lists)."""

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        return v

    return conv(obj)  # type: ignore[no-any-return]
