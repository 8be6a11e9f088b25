"""The relay's Foxglove channels in one SDK context, whatever the sink: the WebSocket server of the live relay, or
the MCAP writer of an export. Foxglove's own types go on the SDK's typed channels (protobuf, with the schema the
SDK ships); the JSON channels carry their JSON Schema.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import foxglove
import foxglove.channels

from services.foxglove.core import FOXGLOVE_TYPES, JSON_SCHEMAS, TOPICS, Output


def typed_channel(topic: str, message_type: type, context: foxglove.Context) -> Any:
    """The SDK's channel class for one of its message types (`foxglove.channels.<Type>Channel`)."""
    return getattr(foxglove.channels, f"{message_type.__name__}Channel")(topic, context=context)


class Channels:
    """Every topic of `services.foxglove.core.TOPICS`, declared at once so that a client sees them all advertised
    from its first connection, and counted as they are logged."""

    def __init__(self, context: foxglove.Context, topics: Iterable[str] = TOPICS):
        # held here: a context nobody references any more closes its channels, whoever still logs on them
        self.context = context
        self.channels: dict[str, Any] = {}
        for topic in topics:
            if topic in FOXGLOVE_TYPES:
                self.channels[topic] = typed_channel(topic, FOXGLOVE_TYPES[topic], context)
            else:
                self.channels[topic] = foxglove.Channel(topic, schema=JSON_SCHEMAS[topic], context=context)
        self.logged: dict[str, int] = dict.fromkeys(self.channels, 0)

    def wanted(self, *topics: str) -> bool:
        """Whether anyone receives one of these topics (a client subscribed to it, or a file being written)."""
        return any(self.channels[t].has_sinks() for t in topics)

    def log(self, outputs: Iterable[Output], log_time: int | None = None) -> None:
        """`log_time`: nanoseconds since the epoch (an export's recorded receive time); None = now."""
        for topic, msg in outputs:
            self.channels[topic].log(msg, log_time=log_time)
            self.logged[topic] += 1

    def close(self) -> None:
        for ch in self.channels.values():
            ch.close()
