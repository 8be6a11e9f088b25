"""Recordings: every message with its time, in an MCAP file; the writer of `omnirace record` and the reader of
`omnirace replay` and of the race evaluation. One module owns the file's layout, because the reader's tolerance
of a cut-short file rests on how the writer lays it out.

Each key becomes an MCAP channel (topic = the key, message encoding `msgpack`, schema = the JSON Schema generated
from the struct, so Foxglove and the `mcap` CLI can list and inspect it). The payload bytes are kept exactly as
they crossed the bus, malformed ones included; log time is the receive time, publish time the message's own
capture time when it has one.

A recording must survive its recorder's death (kill -9, power cut of the laptop's process, OOM): the writer closes
an MCAP chunk and hands it to the OS at least every `FLUSH_INTERVAL_S` and whenever it reaches `CHUNK_BYTES`, and
each schema and channel is written in the chunk of its first message, before it; so a file cut anywhere is a valid
MCAP prefix that describes itself up to its last complete chunk. The reader goes through the file front to back
(it never needs the summary at the end) and keeps every message of every complete chunk of its own msgpack
channels; channels of other encodings (the Foxglove channels `omnirace export` writes beside them) are passed over.
"""

from __future__ import annotations

import heapq
import io
import json
import logging
import os
import struct
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel as McapChannel
from mcap.records import Chunk as McapChunk
from mcap.records import Message as McapMessage
from mcap.records import Schema as McapSchema
from mcap.stream_reader import breakup_chunk
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from common.keys import STREAMS, Stream, payload_for_key
from common.messages import BY_SCHEMA, Message, MessageError, decode, json_schema

log = logging.getLogger("omnirace.record")
MESSAGE_ENCODING = "msgpack"
MAX_MCAP_NS = 2**63 - 1  # MCAP times are unsigned 64-bit nanoseconds; keep clear of the top bit
# a recorder killed outright loses at most the messages of the last interval (plus those still in its queue)
FLUSH_INTERVAL_S = 0.5
# a chunk is closed early at this size: a frame of the camera (1.2 MB) is a chunk of its own, as it was
CHUNK_BYTES = 1024 * 1024
RECORD_HEAD = struct.Struct("<BQ")  # every MCAP record: opcode, body length


@dataclass(frozen=True)
class Recorded:
    key: str
    schema: str | None
    payload: bytes
    log_time_ns: int


class Recorder:
    """Writes samples to an MCAP file; one channel per key, registered on first sight.

    What it has been given is on disk (in the OS's hands: a process kill loses nothing of it) within
    `flush_interval_s` of the oldest message not yet there, or as soon as `chunk_bytes` are waiting; call
    `flush_if_due` when idle, so that the last messages before a quiet spell do not wait for the next one.
    """

    def __init__(self, path: Path, clock: Callable[[], float] = time.monotonic,
                 flush_interval_s: float = FLUSH_INTERVAL_S, chunk_bytes: int = CHUNK_BYTES):
        self.path = path
        self._clock = clock
        self._flush_interval_s = flush_interval_s
        self._chunk_bytes = chunk_bytes
        self._f = path.open("wb")
        self._w = Writer(self._f, chunk_size=chunk_bytes, compression=CompressionType.LZ4)
        self._w.start(profile="", library="omnirace")
        self._f.flush()  # even a recorder killed before its first message leaves a valid (empty) MCAP file
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._pending_bytes = 0
        self._pending_since: float | None = None  # clock time of the oldest message not yet on disk
        self.count = 0
        self.flushes = 0
        self.undecodable = 0  # kept all the same, counted for the summary line

    def _channel(self, key: str, schema: str | None) -> int:
        if key in self._channels:
            return self._channels[key]
        msg_type = BY_SCHEMA.get(schema or "") or payload_for_key(key)
        schema_id = 0
        if msg_type is not None:
            if msg_type.SCHEMA not in self._schemas:
                self._schemas[msg_type.SCHEMA] = self._w.register_schema(
                    name=msg_type.SCHEMA, encoding="jsonschema", data=json.dumps(json_schema(msg_type)).encode())
            schema_id = self._schemas[msg_type.SCHEMA]
        self._channels[key] = self._w.register_channel(topic=key, message_encoding=MESSAGE_ENCODING, schema_id=schema_id)
        return self._channels[key]

    def write(self, rec: Recorded) -> None:
        publish_ns = rec.log_time_ns
        msg_type = BY_SCHEMA.get(rec.schema or "") or payload_for_key(rec.key)
        if msg_type is not None:
            try:
                capture_ns = int(decode(rec.payload, msg_type).header.capture_time * 1e9)
                if 0 < capture_ns <= MAX_MCAP_NS:
                    publish_ns = capture_ns
            except MessageError:
                self.undecodable += 1  # kept as it came: a recording is evidence, bad payloads included
        self._w.add_message(self._channel(rec.key, rec.schema), log_time=rec.log_time_ns, data=rec.payload,
                            publish_time=publish_ns, sequence=self.count)
        self.count += 1
        self._pending_bytes += len(rec.payload)
        if self._pending_since is None:
            self._pending_since = self._clock()
        self.flush_if_due()

    def flush_if_due(self) -> bool:
        """Closes the chunk in progress and hands it to the OS if it is big or old enough; True if it did."""
        if self._pending_since is None:
            return False
        if self._pending_bytes < self._chunk_bytes and self._clock() - self._pending_since < self._flush_interval_s:
            return False
        self._w.flush()
        self._pending_bytes = 0
        self._pending_since = None
        self.flushes += 1
        return True

    def close(self) -> None:
        self._w.finish()
        self._f.close()


class RecordingError(Exception):
    """A file that is not an MCAP recording at all (a cut-short one is not an error: see `Recording`)."""


class TruncatedRecording(UserWarning):
    """A recording that ends before its footer: its recorder was killed, or is still writing it."""


def _utc(ns: int) -> str:
    return datetime.fromtimestamp(ns / 1e9, UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


class Recording:
    """The samples of an MCAP recording, in log-time order, read front to back without its summary.

    A file cut short (a killed recorder) reads to its last complete record: after iterating, `truncated` tells so,
    `cut_at` is the byte offset where the readable part ends and `end_ns` the log time of the newest sample read.
    A complete record that does not parse is skipped and counted in `damaged`. Order: each chunk holds its
    messages in any order; messages are held back until the next chunk's first log time has passed them (the
    recorder writes chunks one after the other in receive order: a chunk never begins before the one ahead of it).
    """

    def __init__(self, path: Path):
        self.path = path
        self.truncated = False
        self.complete = False
        self.cut_at: int | None = None
        self.size = 0
        self.end_ns = 0
        self.count = 0
        self.damaged = 0

    def describe(self) -> str:
        """One line on how the file ended."""
        if not self.truncated:
            return f"{self.path}: complete, {self.count} messages"
        upto = f"up to {_utc(self.end_ns)}" if self.count else "no complete chunk"
        rest = self.size - (self.cut_at or 0)
        tail = (f"its last {rest} of {self.size} bytes are an unfinished record" if rest
                else "it ends without the summary and footer of a closed recording")
        return f"{self.path} was cut short (its recorder did not close it): {self.count} messages read, {upto}; {tail}"

    def __iter__(self) -> Iterator[Recorded]:
        with self.path.open("rb") as f:
            self.size = os.fstat(f.fileno()).st_size
            magic = f.read(len(MCAP0_MAGIC))
            if magic != MCAP0_MAGIC[: len(magic)]:
                raise RecordingError(f"{self.path}: not an MCAP recording")
            schemas: dict[int, str] = {}
            channels: dict[int, tuple[str, int]] = {}
            foreign: set[int] = set()
            held: list[tuple[int, int, Recorded]] = []
            order = 0
            pos = len(magic)
            while True:
                if len(magic) < len(MCAP0_MAGIC):
                    self._cut(0)
                    break
                head = f.read(RECORD_HEAD.size)
                if len(head) < RECORD_HEAD.size:
                    self._cut(pos)
                    break
                opcode, length = RECORD_HEAD.unpack(head)
                if length > self.size - pos - RECORD_HEAD.size:  # checked before reading: never allocate a lie
                    self._cut(pos)
                    break
                body = f.read(length)
                pos += RECORD_HEAD.size + length
                if opcode == Opcode.FOOTER:
                    if f.read(len(MCAP0_MAGIC)) == MCAP0_MAGIC:
                        self.complete = True
                    else:
                        self._cut(pos)
                    break
                try:
                    records, start_ns = _parse(opcode, body)
                except Exception as e:  # any decompressor's or parser's complaint: one bad record, not the end
                    self.damaged += 1
                    log.warning("%s: a damaged record at byte %d skipped: %s", self.path, pos - length, e)
                    continue
                if start_ns is not None:
                    while held and held[0][0] <= start_ns:
                        yield self._out(heapq.heappop(held)[2])
                for r in records:
                    if isinstance(r, McapSchema):
                        schemas[r.id] = r.name
                    elif isinstance(r, McapChannel):
                        if r.message_encoding == MESSAGE_ENCODING:
                            channels[r.id] = (r.topic, r.schema_id)
                        else:
                            foreign.add(r.id)
                    elif isinstance(r, McapMessage):
                        if r.channel_id in foreign:
                            continue  # another encoding's view (an export's Foxglove channels): not our messages
                        if r.channel_id not in channels:
                            self.damaged += 1
                            continue
                        topic, schema_id = channels[r.channel_id]
                        order += 1
                        heapq.heappush(held, (r.log_time, order, Recorded(topic, schemas.get(schema_id),
                                                                          bytes(r.data), r.log_time)))
            while held:
                yield self._out(heapq.heappop(held)[2])

    def _cut(self, at: int) -> None:
        self.truncated = True
        self.cut_at = at

    def _out(self, rec: Recorded) -> Recorded:
        self.count += 1
        self.end_ns = max(self.end_ns, rec.log_time_ns)
        return rec


def _parse(opcode: int, body: bytes) -> tuple[list[Any], int | None]:
    """The schemas, channels and messages of one top-level record, and the earliest log time it may hold."""
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.CHUNK:
        chunk = McapChunk.read(stream)
        return breakup_chunk(chunk, validate_crc=True), chunk.message_start_time
    if opcode == Opcode.MESSAGE:
        message = McapMessage.read(stream, len(body))
        return [message], message.log_time
    if opcode == Opcode.SCHEMA:
        return [McapSchema.read(stream)], None
    if opcode == Opcode.CHANNEL:
        return [McapChannel.read(stream)], None
    return [], None  # indexes, statistics and the like: the messages themselves are all a reader needs


def read(path: Path) -> Iterator[Recorded]:
    """Every recorded sample in log-time order; a file cut short gives all it holds, with a TruncatedRecording
    warning saying up to when. Raises RecordingError for a file that is not MCAP."""
    recording = Recording(path)
    yield from recording
    if recording.truncated:
        warnings.warn(recording.describe(), TruncatedRecording, stacklevel=2)


def read_messages(path: Path, stream: Stream | None = None) -> Iterator[tuple[float, str, Message]]:
    """(receive time in s, key, decoded message) of the valid samples, optionally of one stream only."""
    for rec in read(path):
        msg_type = BY_SCHEMA.get(rec.schema or "") or payload_for_key(rec.key)
        if msg_type is None or (stream is not None and msg_type is not STREAMS[stream].payload):
            continue
        try:
            yield rec.log_time_ns / 1e9, rec.key, decode(rec.payload, msg_type)
        except MessageError:
            continue
