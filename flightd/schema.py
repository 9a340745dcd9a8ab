"""Typed, validated configuration from YAML: frozen dataclasses whose fields declare unit, range
and a one-line reason in their metadata, and one loader that refuses anything unknown.

    @dataclass(frozen=True)
    class Limits:
        max_accel_mps2: float = param(4.0, "m/s^2", 0.1, 20.0, "acceleration command clamp")

`load(Limits, {"max_accel_mps2": 50}, source="profiles/x.yaml", path="control.limits")` raises
ConfigError("profiles/x.yaml: control.limits.max_accel_mps2 = 50 is outside [0.1, 20] (m/s^2)").
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A profile or scenario value is wrong; the message names file, key path and what is allowed."""


def param(
    default: Any,
    unit: str = "",
    min: float | None = None,
    max: float | None = None,
    doc: str = "",
    *,
    choices: tuple[Any, ...] | None = None,
    tunable: bool = False,
) -> Any:
    """Declare a field with its unit, range and reason. Mutable defaults are copied per instance."""
    meta = {"unit": unit, "min": min, "max": max, "doc": doc, "choices": choices, "tunable": tunable}
    if isinstance(default, list | dict):
        return dataclasses.field(default_factory=functools.partial(_copy, default), metadata=meta)
    if dataclasses.is_dataclass(default) and not isinstance(default, type):
        return dataclasses.field(default_factory=functools.partial(_identity, default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def section(cls: type[T], doc: str = "") -> Any:
    """A nested config section with its own defaults."""
    return dataclasses.field(default_factory=cls, metadata={"doc": doc, "section": True})


def _identity(v: Any) -> Any:
    return v


def _copy(v: Any) -> Any:
    if isinstance(v, list):
        return [_copy(x) for x in v]
    if isinstance(v, dict):
        return {k: _copy(x) for k, x in v.items()}
    return v


def read_yaml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(f"{p}: cannot read ({e.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"{p}: not valid YAML: {e}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: top level must be a mapping, is {type(data).__name__}")
    return data


def load_file(cls: type[T], path: str | Path) -> T:
    return load(cls, read_yaml(path), source=str(path))


def load(cls: type[T], data: Any, *, source: str = "<config>", path: str = "") -> T:
    """Build `cls` from plain data, validating every key, type and range."""
    return typing.cast(T, _build(cls, data, source, path))


def _where(source: str, path: str) -> str:
    return f"{source}: {path or '<top>'}"


def _build(cls: Any, data: Any, source: str, path: str) -> Any:
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{_where(source, path)} must be a mapping, is {type(data).__name__} {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = [k for k in data if k not in fields]
    if unknown:
        allowed = ", ".join(sorted(fields))
        raise ConfigError(
            f"{_where(source, _join(path, str(unknown[0])))}: unknown key; allowed keys here: {allowed}"
        )
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        f = fields[name]
        kwargs[name] = _convert(hints[name], value, f.metadata, source, _join(path, name))
    try:
        obj = cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{_where(source, path)}: {e}") from None
    check = getattr(obj, "validate", None)
    if callable(check):
        try:
            check()
        except ConfigError as e:
            raise ConfigError(f"{_where(source, path)}: {e}") from None
    return obj


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _convert(tp: Any, value: Any, meta: Mapping[str, Any], source: str, path: str) -> Any:
    where = _where(source, path)
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            if len(members) != len(typing.get_args(tp)):
                return None
            raise ConfigError(f"{where} may not be null")
        return _convert(members[0], value, meta, source, path)
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, source, path)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        allowed = [m.value for m in tp]
        if value not in allowed:
            raise ConfigError(f"{where} = {value!r} is not one of {allowed}")
        return tp(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} = {value!r} must be true or false")
        return value
    if tp in (int, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where} = {value!r} must be a number ({tp.__name__})")
        if tp is int and not float(value).is_integer():
            raise ConfigError(f"{where} = {value!r} must be an integer")
        v = tp(value)
        if isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"{where} = {value!r} must be finite")
        _check_range(value, meta, where)  # the value as written, so the message quotes the file
        return v
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} = {value!r} must be a string")
        choices = meta.get("choices")
        if choices and value not in choices:
            raise ConfigError(f"{where} = {value!r} is not one of {list(choices)}")
        return value
    if origin in (tuple, list):
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where} = {value!r} must be a list")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{where} = {value!r} must have {len(args)} elements")
            return tuple(
                _convert(a, v, meta, source, f"{path}[{i}]")
                for i, (a, v) in enumerate(zip(args, value, strict=True))
            )
        item_t = args[0] if args else Any
        items = [_convert(item_t, v, meta, source, f"{path}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where} must be a mapping")
        _, vt = typing.get_args(tp)
        return {str(k): _convert(vt, v, meta, source, _join(path, str(k))) for k, v in value.items()}
    return value


def check_fields(obj: Any, prefix: str) -> None:
    """The loader's per-field checks on an already-built flat config (direct construction in code
    bypasses `load()`): choices, then for ranged fields a finite number, an integer where the
    default is one, and the range. Messages read "<prefix>.<field> must be in [lo, hi] unit, is v"."""
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        choices = f.metadata.get("choices")
        if choices and v not in choices:
            raise ConfigError(f"{prefix}.{f.name} must be one of {list(choices)}, is {v!r}")
        lo, hi = f.metadata.get("min"), f.metadata.get("max")
        if lo is None and hi is None:
            continue
        # Vector fields (tuples) have the range per component.
        for i, x in enumerate(v) if isinstance(v, tuple | list) else ((None, v),):
            name = f.name if i is None else f"{f.name}[{i}]"
            if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
                raise ConfigError(f"{prefix}.{name} must be a finite number, is {x!r}")
            if isinstance(f.default, int) and not isinstance(f.default, bool) and not float(x).is_integer():
                raise ConfigError(f"{prefix}.{name} must be an integer, is {x!r}")
            if (lo is not None and x < lo) or (hi is not None and x > hi):
                unit = f" {f.metadata['unit']}" if f.metadata.get("unit") else ""
                raise ConfigError(
                    f"{prefix}.{name} must be in [{_fmt(lo, '-inf')}, {_fmt(hi, '+inf')}]{unit}, is {x!r}"
                )


def _check_range(v: float, meta: Mapping[str, Any], where: str) -> None:
    lo, hi = meta.get("min"), meta.get("max")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        unit = f" ({meta['unit']})" if meta.get("unit") else ""
        raise ConfigError(f"{where} = {v!r} is outside [{_fmt(lo, '-inf')}, {_fmt(hi, 'inf')}]{unit}")


def _fmt(x: float | None, unbounded: str) -> str:
    if x is None:
        return unbounded
    return f"{x:g}"


def describe(cls: type[Any], prefix: str = "") -> list[dict[str, Any]]:
    """Flatten a config class into rows (key path, type, default, unit, range, doc) for docs and PARAMs."""
    rows: list[dict[str, Any]] = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key = _join(prefix, f.name)
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            rows.extend(describe(tp, key))  # type: ignore[arg-type]
            continue
        default = (
            f.default
            if f.default is not dataclasses.MISSING
            else (f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        )
        rows.append(
            {
                "key": key,
                "type": getattr(tp, "__name__", str(tp)),
                "default": default,
                "unit": f.metadata.get("unit", ""),
                "min": f.metadata.get("min"),
                "max": f.metadata.get("max"),
                "doc": f.metadata.get("doc", ""),
                "tunable": f.metadata.get("tunable", False),
            }
        )
    return rows
