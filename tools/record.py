"""`omnirace record` and `omnirace replay`: the messages of a key expression into an MCAP file, and back on the
bus.

Replay publishes the same bytes on the same keys (optionally of another vehicle) with each key's QoS, at the
recorded rate or scaled by --speed; never the recorded commands unless asked (`--include-commands`), and then as
a new sender's: fresh headers, a new session, new command ids, so that a live flightlink takes them for what they
are, not for the operator's consent it once had. The file's layout is `common.record`'s.
"""

from __future__ import annotations

import logging
import queue
import secrets
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import zenoh

from common.bus import (
    TOOL_CONNECT_TIMEOUT_S,
    BusConfig,
    ConnectError,
    declare_raw_publisher,
    schema_of,
    tool_session,
)
from common.config import ConfigError, option
from common.keys import STREAMS, Stream, payload_for_key, stream_of
from common.messages import (
    BY_SCHEMA,
    Command,
    Header,
    Message,
    MessageError,
    decode,
    encode,
    new_header,
    new_session_id,
)
from common.record import Recorded, Recorder, Recording, RecordingError
from tools.options import parse

log = logging.getLogger("omnirace.record")
REPLAY_STAGE = "replay"
POLL_S = 0.1  # how often the recorder looks at its deadline and flushes while no message comes
# `omnirace spy` names its time limit --timeout: either word works for both
ALIASES = {"duration": ("--timeout",)}


@dataclass(frozen=True)
class RecordConfig:
    bus: BusConfig
    out: Path = option(help="the .mcap file to write")
    keyexpr: str = option("**", "relative to the vehicle unless it starts with omnirace/ (** = everything of the "
                                "vehicle)")
    duration: float = option(0.0, "stop after S seconds, the wait for a --connect router included; 0 = until "
                                  "Ctrl-C")
    count: int = option(0, "stop after N messages; 0 = no limit")

    def validate(self) -> None:
        if self.duration < 0:
            raise ConfigError(f"--duration {self.duration} must not be negative")
        if self.count < 0:
            raise ConfigError(f"--count {self.count} must not be negative")


@dataclass(frozen=True)
class ReplayConfig:
    bus: BusConfig
    file: Path = option(help="an .mcap file written by omnirace record")
    speed: float = option(1.0, "time scale (2 = twice as fast; 0 = as fast as possible)")
    keep_vehicle: bool = option(False, "publish on the recorded vehicle's keys instead of --vehicle's")
    retime: bool = option(False, "shift every message's header times to now (the services drop old messages as "
                                 "stale; use this to feed a live pipeline)")
    only: tuple[Stream, ...] = option((), "replay only these streams (e.g. --only hand: feed a live pipeline the "
                                          "recorded operator); none = all", choices=[s.value for s in Stream])
    include_commands: bool = option(False, "also publish the recorded commands, as a new sender (fresh headers, a "
                                           "new session, new command ids); a live flightlink still refuses their "
                                           "arm, take-off and flight, which carry the recorded control epoch")

    def validate(self) -> None:
        if self.speed < 0:
            raise ConfigError(f"--speed {self.speed} must not be negative")


def cmd_record(argv: list[str]) -> int:
    _p, cfg = parse(RecordConfig, "record", argv, "Record every message matching KEYEXPR, with its time, into an "
                    "MCAP file.", positional=("keyexpr",), aliases=ALIASES)
    key = cfg.bus.keys.resolve(cfg.keyexpr)
    out = cfg.out
    out.parent.mkdir(parents=True, exist_ok=True)
    q: queue.Queue[Recorded] = queue.Queue()  # unbounded on purpose: a recorder keeps everything

    def on_sample(sample: zenoh.Sample) -> None:
        q.put(Recorded(str(sample.key_expr), schema_of(sample.encoding), sample.payload.to_bytes(), time.time_ns()))

    rec = Recorder(out)
    deadline = time.monotonic() + cfg.duration if cfg.duration > 0 else None
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        # the launchers stop a tool with SIGTERM: close the file as Ctrl-C does rather than leave it cut short
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    failed = 0
    connect_error = ""

    def write(r: Recorded) -> None:
        nonlocal failed
        try:
            rec.write(r)
        except Exception as e:  # one sample the file cannot take must not end the recording
            failed += 1
            if failed == 1 or failed % 100 == 0:
                log.warning("could not record a sample of %s (%d so far): %s", r.key, failed, e)

    def idle_flush() -> None:
        nonlocal failed
        try:
            rec.flush_if_due()
        except OSError as e:  # a full disk: keep listening, the next flush may find room
            failed += 1
            log.warning("could not flush %s: %s", out, e)
    try:
        with tool_session(cfg.bus, wait=0.5, connect_timeout=cfg.duration or TOOL_CONNECT_TIMEOUT_S) as session:
            session.declare_subscriber(key, on_sample)
            sys.stderr.write(f"recording {key} to {out} (Ctrl-C stops)\n")
            while not stop.is_set():
                if deadline is not None and time.monotonic() >= deadline:
                    break
                if cfg.count and rec.count >= cfg.count:
                    break
                try:
                    r = q.get(timeout=POLL_S)
                except queue.Empty:
                    idle_flush()
                    continue
                write(r)
    except ConnectError as e:
        connect_error = str(e)
    except KeyboardInterrupt:
        pass
    finally:
        while not q.empty() and not (cfg.count and rec.count >= cfg.count):
            write(q.get_nowait())
        rec.close()
    if connect_error:
        out.unlink(missing_ok=True)  # an empty recording would look like a quiet bus
        sys.stderr.write(f"omnirace record: {connect_error}; nothing recorded\n")
        return 1
    bad = f" ({rec.undecodable} of them not valid messages)" if rec.undecodable else ""
    lost = f"; {failed} could not be written" if failed else ""
    sys.stderr.write(f"recorded {rec.count} messages to {out}{bad}{lost}\n")
    return 0


def cmd_replay(argv: list[str]) -> int:
    p, cfg = parse(ReplayConfig, "replay", argv, "Publish a recording again, on the same keys, at the recorded rate.",
                   positional=("file",))
    if not cfg.file.is_file():
        p.exit(2, f"omnirace replay: {cfg.file}: no such file\n")
    pubs: dict[str, Any] = {}
    n = 0
    skipped = 0
    commands = CommandRewriter()
    recording = Recording(cfg.file)
    try:
        with tool_session(cfg.bus) as session:
            t0_rec = t0_wall = None
            for rec in recording:
                if cfg.only and stream_of(rec.key) not in cfg.only:
                    continue
                is_command = _payload_type(rec) is Command
                if is_command and not cfg.include_commands:
                    skipped += 1
                    continue
                key = rec.key if cfg.keep_vehicle else cfg.bus.keys.retarget(rec.key)
                if key not in pubs:
                    pubs[key] = _publisher(session, key, rec.schema)
                if t0_rec is None:
                    t0_rec, t0_wall = rec.log_time_ns, time.monotonic()
                if cfg.speed > 0:
                    due = t0_wall + (rec.log_time_ns - t0_rec) / 1e9 / cfg.speed
                    delay = due - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                payload = rec.payload
                if is_command:
                    payload = commands.rewrite(payload)
                elif cfg.retime:
                    payload = _retimed(rec, time.time() - rec.log_time_ns / 1e9)
                pubs[key].put(payload)
                n += 1
    except KeyboardInterrupt:
        pass
    except RecordingError as e:
        sys.stderr.write(f"omnirace replay: {e}\n")
        return 1
    except ConnectError as e:
        sys.stderr.write(f"omnirace replay: {e}\n")
        return 1
    if recording.truncated:
        sys.stderr.write(f"omnirace replay: {recording.describe()}\n")
    if recording.damaged:
        sys.stderr.write(f"omnirace replay: skipped {recording.damaged} damaged records of {cfg.file}\n")
    if skipped:
        sys.stderr.write(f"skipped {skipped} recorded commands (--include-commands publishes them as a new sender)\n")
    sys.stderr.write(f"replayed {n} messages from {cfg.file}\n")
    return 0


def _payload_type(rec: Recorded) -> type[Message] | None:
    return BY_SCHEMA.get(rec.schema or "") or payload_for_key(rec.key)


class CommandRewriter:
    """Recorded commands re-issued by this replay: its own session, a rising seq, fresh times, new command ids.

    A receiver that remembers the recorded sender's session, seq or command ids, or that checks the time, sees a
    new sender and new actions, never the recorded ones repeated; the recorded control epoch stays, so the
    vehicle's consent is not forged either. A payload that does not decode goes out as it was (receivers refuse it).
    """

    def __init__(self, session: int | None = None, first_id: int | None = None):
        self.session = new_session_id() if session is None else session
        self.seq = 0
        self._ids: dict[tuple[str, int, int], int] = {}
        # drawn, not 1: a receiver that keys the ids it has executed by source alone must not take a replayed
        # action for one it already did
        self._next_id = secrets.randbelow(2**31) + 1 if first_id is None else first_id

    def rewrite(self, payload: bytes) -> bytes:
        try:
            cmd = decode(payload, Command)
        except MessageError:
            return payload
        command_id = 0
        if cmd.command_id:
            recorded = (cmd.source.value, cmd.session, cmd.command_id)
            command_id = self._ids.get(recorded, 0)
            if not command_id:
                command_id = self._ids[recorded] = self._next_id
                self._next_id += 1
        self.seq += 1
        return encode(msgspec.structs.replace(cmd, header=new_header(REPLAY_STAGE, self.seq), session=self.session,
                                              command_id=command_id))


def _retimed(rec: Recorded, shift_s: float) -> bytes:
    """The payload with its header times moved by `shift_s`; a payload that does not decode stays as it was."""
    msg_type = _payload_type(rec)
    if msg_type is None:
        return rec.payload
    try:
        msg = decode(rec.payload, msg_type)
    except MessageError:
        return rec.payload
    h = msg.header
    msg.header = Header(version=h.version, seq=h.seq, capture_time=h.capture_time + shift_s,
                        stamps={k: v + shift_s for k, v in h.stamps.items()})
    return encode(msg)


def _publisher(session: zenoh.Session, key: str, schema: str | None) -> Any:
    msg_type = BY_SCHEMA.get(schema or "") or payload_for_key(key)
    spec = next((s for s in STREAMS.values() if s.payload is msg_type), None)
    return declare_raw_publisher(session, key, msg_type, spec.qos if spec else None)
