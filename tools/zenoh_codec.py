"""`msgpack`: the decoder OmniRace gives the `zenoh` command of the PyPI package zenoh-cli.

Registered in the entry-point group `zenoh_cli.codecs.decoders`, so that
`zenoh subscribe -k 'omnirace/**' --decoder msgpack` prints each OmniRace message as one JSON line.
"""

from __future__ import annotations

import json

import msgspec

from common.keys import payload_for_key
from common.messages import MessageError, to_builtins
from common.messages import decode as decode_message


def decode(key: object, payload: bytes) -> str:
    """JSON text for a sample: the typed message where the key names one, else the plain msgpack value."""
    key = str(key)
    msg_type = payload_for_key(key)
    if msg_type is not None:
        try:
            return json.dumps({"type": msg_type.SCHEMA, "payload": to_builtins(decode_message(payload, msg_type))})
        except MessageError as e:
            return json.dumps({"type": msg_type.SCHEMA, "undecodable": True, "size": len(payload), "error": str(e)})
    try:
        value = msgspec.msgpack.decode(payload)
    except msgspec.DecodeError:
        return json.dumps({"undecodable": True, "size": len(payload)})
    return json.dumps(value, default=lambda o: f"<{len(o)} bytes>" if isinstance(o, bytes | bytearray) else str(o))
