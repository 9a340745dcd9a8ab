"""Decode every message of a recording with its own schema, as a viewer would (test helper).

protobuf channels: the message class is built from the schema record's FileDescriptorSet (nothing
of foxglove-sdk is used to read back); json channels: the payload is validated against the
channel's JSON schema (draft 2020-12); flightd.frame.v1 channels: flightd.record.frames.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jsonschema
from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory
from mcap.reader import make_reader

from flightd.record.frames import ENCODING as FRAME_ENCODING
from flightd.record.frames import decode_frame


class Decoders:
    def __init__(self) -> None:
        self._proto: dict[int, Any] = {}
        self._json: dict[int, Any] = {}

    def decode(self, schema: Any, channel: Any, data: bytes) -> Any:
        enc = channel.message_encoding
        if enc == "protobuf":
            assert schema is not None and schema.encoding == "protobuf", channel.topic
            cls = self._proto.get(schema.id)
            if cls is None:
                fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
                pool = descriptor_pool.DescriptorPool()
                for fd in fds.file:
                    pool.Add(fd)
                cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
                self._proto[schema.id] = cls
            msg = cls.FromString(data)
            return json_format.MessageToDict(msg, preserving_proto_field_name=True)
        if enc == "json":
            assert schema is not None and schema.encoding == "jsonschema", channel.topic
            validator = self._json.get(schema.id)
            if validator is None:
                spec = json.loads(schema.data)
                jsonschema.Draft202012Validator.check_schema(spec)
                validator = jsonschema.Draft202012Validator(spec)
                self._json[schema.id] = validator
            value = json.loads(data)
            validator.validate(value)
            return value
        if enc == FRAME_ENCODING:
            header, array = decode_frame(data)
            return {"header": header, "shape": list(array.shape)}
        raise AssertionError(f"{channel.topic}: unknown message encoding {enc!r}")


def decode_all(path: str | Path) -> list[tuple[str, int, Any]]:
    """(topic, log_time_ns, decoded) of every message, in log-time order; raises on any message
    its schema does not decode or validate."""
    dec = Decoders()
    out = []
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            out.append((channel.topic, message.log_time, dec.decode(schema, channel, message.data)))
    return out


def by_topic(path: str | Path) -> dict[str, list[Any]]:
    got: dict[str, list[Any]] = {}
    for topic, _t, m in decode_all(path):
        got.setdefault(topic, []).append(m)
    return got
