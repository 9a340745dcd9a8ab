"""JSON schemas of flightd's message dataclasses, generated from their field types (pure).

The recorder writes every flightd message as JSON (`mcap_log.to_jsonable`) under the schema made
here, so Foxglove knows each field's type and any field can be plotted (`/odometry/raw.p_ned_m[2]`).
The mapping follows `to_jsonable`:

- float -> number or null (NaN and inf are written as null: JSON has neither);
- int -> integer, bool -> boolean, str -> string, an enum -> string restricted to its values;
- tuple[X, Y, Z] -> an array of exactly those items; tuple[X, ...], list[X] -> array of X;
- dict[str, X] -> object with X values; a nested dataclass -> its own object schema;
- X | None -> X or null; Any (numpy arrays) -> no constraint.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import types
import typing
from typing import Any

NUMBER: dict[str, Any] = {"type": ["number", "null"]}  # NaN / inf are written as null


def _of_type(tp: Any) -> dict[str, Any]:
    if tp is Any or tp is object:
        return {}
    if tp is type(None):
        return {"type": "null"}
    if tp is bool:
        return {"type": "boolean"}
    if tp is int:
        return {"type": "integer"}
    if tp is float:
        return dict(NUMBER)
    if tp is str:
        return {"type": "string"}
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        values = [m.value for m in tp]
        kind = "string" if all(isinstance(v, str) for v in values) else "integer"
        return {"type": kind, "enum": values}
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return json_schema(tp)
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        options = [_of_type(a) for a in args]
        if any(o == {} for o in options):
            return {}
        return {"anyOf": options}
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return {"type": "array", "items": _of_type(args[0])}
        items = [_of_type(a) for a in args]
        return {"type": "array", "prefixItems": items, "minItems": len(items), "maxItems": len(items)}
    if origin in (list, typing.Sequence):
        return {"type": "array", "items": _of_type(args[0]) if args else {}}
    if origin is dict:
        return {"type": "object", "additionalProperties": _of_type(args[1]) if len(args) == 2 else {}}
    raise TypeError(f"no JSON schema for field type {tp!r}")


@functools.cache
def json_schema(cls: type) -> dict[str, Any]:
    """The JSON schema (draft 2020-12) of a message dataclass: every field, typed and required."""
    if not (dataclasses.is_dataclass(cls) and isinstance(cls, type)):
        raise TypeError(f"{cls!r} is not a dataclass")
    hints = typing.get_type_hints(cls)
    props = {f.name: _of_type(hints[f.name]) for f in dataclasses.fields(cls)}
    doc = (cls.__doc__ or "").strip().split("\n")[0]
    return {
        "title": f"flightd.{cls.__name__}",
        "description": doc,
        "type": "object",
        "properties": props,
        "required": list(props),
    }


def with_fields(schema: dict[str, Any], **extra: dict[str, Any]) -> dict[str, Any]:
    """`schema` with more (optional) top-level properties, e.g. the Unix stamp added on recording."""
    return {**schema, "properties": {**schema["properties"], **extra}}
