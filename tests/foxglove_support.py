"""Reading Foxglove channels back in the tests: protobuf messages decoded with the schemas the Foxglove SDK ships
(never downloaded), JSON ones validated against the JSON Schema their channel declares."""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import pytest

protobuf = pytest.importorskip("google.protobuf", reason="the Foxglove tests decode protobuf (test extra)")
fastjsonschema = pytest.importorskip("fastjsonschema", reason="the Foxglove tests validate JSON (test extra)")
foxglove_messages = pytest.importorskip("foxglove.messages", reason="needs the Foxglove SDK: omnirace[foxglove]")

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402


@cache
def published_schema(name: str) -> bytes:
    """The SDK's own schema of a Foxglove type ('foxglove.CompressedImage'): its FileDescriptorSet."""
    cls = getattr(foxglove_messages, name.removeprefix("foxglove."))
    schema = cls.get_schema()
    assert schema.name == name and schema.encoding == "protobuf"
    return bytes(schema.data)


@cache
def _message_class(name: str, data: bytes) -> Any:
    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(data).file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def decode_protobuf(name: str, data: bytes, schema: bytes | None = None) -> Any:
    """Parse `data` as Foxglove type `name` with `schema` (default: the SDK's), and check that nothing in it is
    outside the schema: re-encoding gives the same bytes back."""
    cls = _message_class(name, schema if schema is not None else published_schema(name))
    msg = cls.FromString(data)
    assert msg.SerializeToString() == data, f"{name}: bytes outside the schema"
    return msg


def parse(obj: Any) -> Any:
    """An SDK message object as the protobuf message it encodes to."""
    return decode_protobuf(type(obj).get_schema().name, obj.encode())


@cache
def _validator(schema_text: str) -> Any:
    return fastjsonschema.compile(json.loads(schema_text))


def validate_json(schema: dict[str, Any] | str, value: Any) -> None:
    text = schema if isinstance(schema, str) else json.dumps(schema, sort_keys=True)
    _validator(text)(value)


def seconds(ts: Any) -> float:
    """A protobuf google.protobuf.Timestamp in seconds."""
    return ts.seconds + ts.nanos / 1e9


@dataclass
class Logged:
    topic: str
    schema_name: str
    log_time_ns: int
    message: Any  # a protobuf message, or the decoded JSON


def read_foxglove(path: Path) -> tuple[dict[str, list[Logged]], dict[str, int]]:
    """Every Foxglove channel of an MCAP file, each message checked against its schema; and the count of
    messages on the other (msgpack) channels, by topic."""
    from mcap.reader import make_reader

    out: dict[str, list[Logged]] = {}
    raw: dict[str, int] = {}
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if channel.message_encoding == "protobuf":
                assert schema is not None and schema.encoding == "protobuf"
                assert schema.data == published_schema(schema.name), f"{channel.topic}: not the SDK's schema"
                decoded = decode_protobuf(schema.name, message.data, schema.data)
            elif channel.message_encoding == "json":
                assert schema is not None and schema.encoding == "jsonschema"
                decoded = json.loads(message.data)
                validate_json(schema.data.decode(), decoded)
            else:
                raw[channel.topic] = raw.get(channel.topic, 0) + 1
                continue
            out.setdefault(channel.topic, []).append(Logged(channel.topic, schema.name, message.log_time, decoded))
    return out, raw
