"""`omnirace export RUN.mcap --foxglove OUT.mcap`: a recording (`omnirace record`, `omnirace demo`) as an MCAP
file that the Foxglove app opens with its own panels: the channels of the live relay (`omnirace foxglove`,
`services.foxglove.core`), in Foxglove's message types, beside the recorded msgpack channels (so `omnirace replay`
and `omnirace race eval` read the file as they read the recording), or instead of them with `--no-raw`.

Every message keeps its recorded receive time as its log time; the Foxglove messages carry the capture times of
the messages they come from. And `omnirace foxglove layout --write | --check`: the layout file of
deploy/foxglove/layout.json, from `services.foxglove.layout`.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.config import ConfigError, option
from common.imaging import ImageMaker
from common.keys import payload_for_key, wrong_sender
from common.messages import (
    BY_SCHEMA,
    Command,
    Frame,
    Gesture,
    Hand,
    Message,
    MessageError,
    Telemetry,
    decode,
    json_schema,
)
from common.record import MESSAGE_ENCODING, Recorded, Recording, RecordingError
from common.track import TrackError, load_track
from tools.options import parse

log = logging.getLogger("omnirace.export")
PROGRESS_S = 2.0  # a line on how far the export is, at most this often
REPO = Path(__file__).resolve().parents[1]
LAYOUT_FILE = REPO / "deploy" / "foxglove" / "layout.json"


@dataclass(frozen=True)
class ExportConfig:
    file: Path = option(help="a recording (.mcap) written by omnirace record or omnirace demo")
    foxglove: Path = option(help="the MCAP file to write, with Foxglove's message types")
    raw: bool = option(True, "also copy the recorded msgpack channels, as they were (omnirace replay and race eval "
                             "read them); --no-raw writes only the Foxglove channels")
    track: str = option("", "the race track flown, drawn in 3-D: a shipped one (short, paper) or a track TOML "
                            "file; none = no track")
    origin: str = option("", "LAT,LON,ALT of the autopilot's home, to place the vehicle on the map; none = none")
    image_width: int = option(0, "downscale images wider than this, in pixels (0 = as recorded)")
    image_quality: int = option(80, "JPEG quality of images made from raw frames, 1-100")
    image_hz: float = option(0.0, "most camera images a second of the recording (0 = every frame)")
    vehicle: str = option("", "export only this vehicle's keys (none = every vehicle in the recording)")
    overwrite: bool = option(False, "replace --foxglove's file if it exists")

    def validate(self) -> None:
        if self.image_width != 0 and not 64 <= self.image_width <= 4096:
            raise ConfigError(f"--image-width {self.image_width} must be 0 (as recorded) or 64-4096 pixels")
        if not 1 <= self.image_quality <= 100:
            raise ConfigError(f"--image-quality {self.image_quality} must be between 1 and 100")
        if not 0.0 <= self.image_hz <= 1000.0:
            raise ConfigError(f"--image-hz {self.image_hz} must be between 0 (every frame) and 1000")
        if self.track:
            try:
                load_track(self.track)
            except TrackError as e:
                raise ConfigError(f"--track: {e}") from None


@dataclass
class ExportResult:
    read: int = 0  # recorded messages
    raw: int = 0  # copied as they were
    foxglove: int = 0  # Foxglove messages written
    images: int = 0
    undecodable: int = 0  # recorded payloads that are not valid messages (copied raw all the same)
    other_vehicle: int = 0
    no_image: int = 0  # frames no image could be made of here (raw frames without OpenCV)
    duration_s: float = 0.0  # of the recording, first to last message
    truncated: str = ""  # how a recording cut short ended


class Exporter:
    """Recorded samples in, the Foxglove file's messages out (through an SDK context with an MCAP writer)."""

    def __init__(self, cfg: ExportConfig, context: Any):
        from services.foxglove.channels import Channels
        from services.foxglove.core import ImagePacer, Origin, Relay

        self.cfg = cfg
        self.context = context
        gates = load_track(cfg.track).gates if cfg.track else ()
        self.relay = Relay(image_width=cfg.image_width, gates=gates,
                           origin=Origin.parse(cfg.origin) if cfg.origin else None)
        self.channels = Channels(context)
        self.images = ImageMaker(cfg.image_width, cfg.image_quality, log)
        self.raw_channels: dict[str, Any] = {}
        self.result = ExportResult()
        self.pacer = ImagePacer(cfg.image_hz)
        self._first_ns: int | None = None
        self._last_ns: int | None = None

    def _raw_channel(self, rec: Recorded, msg_type: type[Message] | None) -> Any:
        import foxglove

        ch = self.raw_channels.get(rec.key)
        if ch is None:
            # the recorder's layout (common.record): a key's channel, msgpack, with the struct's JSON Schema
            schema = (foxglove.Schema(name=msg_type.SCHEMA, encoding="jsonschema",
                                      data=json.dumps(json_schema(msg_type)).encode())
                      if msg_type is not None else foxglove.Schema(name=rec.schema or "", encoding="", data=b""))
            ch = self.raw_channels[rec.key] = foxglove.Channel(rec.key, schema=schema,
                                                               message_encoding=MESSAGE_ENCODING,
                                                               context=self.context)
        return ch

    def add(self, rec: Recorded) -> None:
        r = self.result
        r.read += 1
        if self.cfg.vehicle and rec.key.split("/")[1:2] != [self.cfg.vehicle]:
            r.other_vehicle += 1
            return
        t_ns = rec.log_time_ns
        if self._first_ns is None:
            self._first_ns = t_ns
        self._last_ns = max(self._last_ns or t_ns, t_ns)
        r.duration_s = max(r.duration_s, (t_ns - self._first_ns) / 1e9)
        msg_type = BY_SCHEMA.get(rec.schema or "") or payload_for_key(rec.key)
        if self.cfg.raw:
            self._raw_channel(rec, msg_type).log(rec.payload, log_time=t_ns)
            r.raw += 1
        if msg_type is None:
            return
        try:
            msg = decode(rec.payload, msg_type)
        except MessageError:
            r.undecodable += 1
            return
        if wrong_sender(rec.key, msg):
            r.undecodable += 1
            return
        now = t_ns / 1e9
        self._log(self._map(msg, now), t_ns)
        self._log(self.relay.tick(now), t_ns)

    def _map(self, msg: Message, now: float) -> list[Any]:
        relay = self.relay
        if isinstance(msg, Frame):
            relay.frame_seen(msg, now)
            if not self.pacer.take(now):
                return []
            try:
                image = self.images.make(msg)
            except MessageError:
                self.result.undecodable += 1
                return []
            if image is None:
                self.result.no_image += 1
                return []
            self.result.images += 1
            return relay.image(msg, *image)
        if isinstance(msg, Hand):
            return relay.hand(msg, now)
        if isinstance(msg, Gesture):
            return relay.gesture(msg, now)
        if isinstance(msg, Telemetry):
            return relay.telemetry(msg, now)
        if isinstance(msg, Command):
            return relay.command(msg, now)
        return []

    def finish(self) -> None:
        if self._last_ns is not None:
            self._log(self.relay.finish(self._last_ns / 1e9), self._last_ns)

    def _log(self, outputs: list[Any], t_ns: int) -> None:
        if outputs:
            self.channels.log(outputs, log_time=t_ns)
            self.result.foxglove += len(outputs)


def export(cfg: ExportConfig, progress: Any = None) -> ExportResult:
    """Write `cfg.foxglove` from `cfg.file`; the file appears only once complete (written beside it, then renamed).
    Raises RecordingError for a file that is not a recording."""
    import foxglove
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    out = cfg.foxglove
    partial = out.with_name(out.name + ".partial")
    recording = Recording(cfg.file)
    context = foxglove.Context()
    # LZ4, as the recorder writes: common.record's reader (replay, race eval) decompresses it without zstd
    writer = foxglove.open_mcap(str(partial), allow_overwrite=True, context=context,
                                writer_options=MCAPWriteOptions(compression=MCAPCompression.Lz4))
    exporter = Exporter(cfg, context)
    said = time.monotonic()
    try:
        for rec in recording:
            exporter.add(rec)
            if progress is not None and time.monotonic() - said >= PROGRESS_S:
                said = time.monotonic()
                progress(exporter.result)
        exporter.finish()
        writer.close()
    except BaseException:
        writer.close()
        partial.unlink(missing_ok=True)
        raise
    exporter.channels.close()
    os.replace(partial, out)
    if recording.truncated:
        exporter.result.truncated = recording.describe()
    return exporter.result


def main(argv: list[str] | None = None) -> int:
    p, cfg = parse(ExportConfig, "export", argv,
                   "Write a recording's messages into an MCAP file in Foxglove's own message types (the live relay's "
                   "channels: camera image, hand annotations, palm and vehicle transforms, flown path, track, "
                   "demand, states, health), so the Foxglove app shows it in its Image, 3D, Plot and Map panels "
                   "with deploy/foxglove/layout.json.", positional=("file",))
    if not cfg.file.is_file():
        p.exit(2, f"omnirace export: {cfg.file}: no such file\n")
    if cfg.foxglove.resolve() == cfg.file.resolve():
        p.exit(2, f"omnirace export: --foxglove {cfg.foxglove} is the recording itself: name another file\n")
    if cfg.foxglove.exists() and not cfg.overwrite:
        p.exit(2, f"omnirace export: {cfg.foxglove} exists (--overwrite replaces it)\n")
    try:
        import foxglove  # noqa: F401
    except ImportError:
        p.exit(2, "omnirace export: needs the Foxglove SDK: pip install 'omnirace[foxglove]'\n")
    cfg.foxglove.parent.mkdir(parents=True, exist_ok=True)

    def progress(r: ExportResult) -> None:
        sys.stderr.write(f"  {r.read} messages read, {r.duration_s:.1f} s of the recording...\n")

    try:
        r = export(cfg, progress)
    except RecordingError as e:
        sys.stderr.write(f"omnirace export: {e}\n")
        return 1
    except OSError as e:
        sys.stderr.write(f"omnirace export: {cfg.foxglove}: {e.strerror or e}\n")
        return 1
    if r.truncated:
        sys.stderr.write(f"omnirace export: {r.truncated}; exported what it holds\n")
    notes = [f"{n} {what}" for n, what in ((r.undecodable, "not valid messages"),
                                           (r.other_vehicle, "of other vehicles, left out"),
                                           (r.no_image, "raw frames without an image (no OpenCV)")) if n]
    sys.stdout.write(f"wrote {cfg.foxglove}: {r.foxglove} Foxglove messages ({r.images} images)"
                     + (f" and the {r.raw} recorded ones" if cfg.raw else "")
                     + f", {r.duration_s:.1f} s of flight" + (f"; {', '.join(notes)}" if notes else "") + "\n")
    return 0


@dataclass(frozen=True)
class LayoutConfig:
    write: bool = option(False, f"write the layout to {LAYOUT_FILE.relative_to(REPO)}")
    check: bool = option(False, "exit 1 if the layout file differs from what the relay's topics make")


def layout_main(argv: list[str]) -> int:
    """`omnirace foxglove layout [--write | --check]`: print, write or check deploy/foxglove/layout.json."""
    if not argv or argv[0] != "layout":
        sys.stderr.write("usage: omnirace foxglove layout [--write | --check]   (omnirace foxglove --help for the "
                         "relay)\n")
        return 2
    p, cfg = parse(LayoutConfig, "foxglove layout", argv[1:],
                   "The Foxglove layout for OmniRace's channels (import it in the app: Layouts -> Import from "
                   "file): printed, written to the repository, or checked against it.")
    try:
        from services.foxglove.layout import text
    except ImportError:
        p.exit(2, "omnirace foxglove layout: needs the Foxglove SDK: pip install 'omnirace[foxglove]'\n")
    made = text()
    if cfg.check:
        current = LAYOUT_FILE.read_text() if LAYOUT_FILE.is_file() else ""
        if current != made:
            sys.stderr.write(f"{LAYOUT_FILE} is out of date: omnirace foxglove layout --write\n")
            return 1
        return 0
    if cfg.write:
        LAYOUT_FILE.parent.mkdir(parents=True, exist_ok=True)
        LAYOUT_FILE.write_text(made)
        sys.stdout.write(f"wrote {LAYOUT_FILE}\n")
        return 0
    sys.stdout.write(made)
    return 0
