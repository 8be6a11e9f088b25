"""A deterministic payload mutator for fuzzing the services' input keys.

`fuzz_payloads(valid, n, seed)` turns one valid message into `n` hostile payloads, cycling through every
`Mutation` so that each kind appears: random bytes, bit flips, truncation, wrong schema versions, NaN/inf in a
float field (including the raw bytes of float arrays), wrong array shapes and dtypes, huge arrays, wrong types,
missing fields, extra fields, deep nesting, huge strings, header times in the future or at 0. Mutations work on
the plain msgpack map, so they reach the decoder exactly as bytes from a foreign or broken publisher would. Each
payload says whether a subscriber of this build accepts it (`accepted`: it decodes and its times pass the bus's
check): a mutation can by chance leave a valid message; those reach the service's handler, which is where
robustness matters most. Future times are relative to the valid message's own capture time, so that the same
seed gives the same bytes.
"""

from __future__ import annotations

import enum
import math
import random
import struct
import time
from dataclasses import dataclass
from typing import Any

import msgspec

from common.bus import BusConfig, untimely
from common.messages import Message, MessageError, decode, encode

HUGE_BYTES = 3 * 1024 * 1024  # "a few MB": more than a camera frame of the deployment
DEPTHS = (200, 1000, 5000, 100_000)  # nesting levels; msgspec recurses once per level
STRING_LENGTHS = (257, 5000, 100_000, 5 * 1024 * 1024)
FUTURE_S = (3600.0, 86400.0, 1e6, 1e9)  # still ahead when a long fuzz run finally sends them
_SKEW = BusConfig().max_clock_skew
NON_FINITE = (math.nan, math.inf, -math.inf)
_FLOAT_DTYPES = {"<f4": "<f", "<f8": "<d"}
_OTHER_DTYPES = ("<f4", "<f8", "<u2", "|u1", "|b1", ">f4", "<i8", "object", "")


class Mutation(enum.StrEnum):
    RANDOM_BYTES = "random_bytes"
    BIT_FLIPS = "bit_flips"
    TRUNCATED = "truncated"
    SCHEMA_VERSION = "schema_version"
    NON_FINITE = "non_finite"
    ARRAY_SHAPE = "array_shape"
    ARRAY_DTYPE = "array_dtype"
    HUGE_ARRAY = "huge_array"
    WRONG_TYPE = "wrong_type"
    MISSING_FIELD = "missing_field"
    EXTRA_FIELD = "extra_field"
    DEEP = "deep"
    HUGE_STRING = "huge_string"
    FUTURE_TIME = "future_time"
    ZERO_TIME = "zero_time"


@dataclass(frozen=True)
class Fuzzed:
    mutation: Mutation
    data: bytes
    accepted: bool  # this build's decoder accepts it as the key's message type
    what: str  # which field was hit, for failure messages


Path = tuple[Any, ...]


def _leaves(obj: Any, path: Path = ()) -> list[tuple[Path, Any]]:
    """Every (path, value) of a plain msgpack structure, containers included."""
    out = [(path, obj)] if path else []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _leaves(v, (*path, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _leaves(v, (*path, i))
    return out


def _is_array(v: Any) -> bool:
    return isinstance(v, dict) and {"data", "shape", "dtype"} <= set(v)


def _get(root: Any, path: Path) -> Any:
    for p in path:
        root = root[p]
    return root


def _set(root: Any, path: Path, value: Any) -> None:
    _get(root, path[:-1])[path[-1]] = value


def _delete(root: Any, path: Path) -> None:
    parent = _get(root, path[:-1])
    if isinstance(parent, list):
        parent.pop(path[-1])
    else:
        del parent[path[-1]]


class Fuzzer:
    """Seeded: the same seed and base message give the same payloads, run after run."""

    def __init__(self, seed: int):
        self.rng = random.Random(seed)

    def payloads(self, valid: Message, n: int) -> list[Fuzzed]:
        cls = type(valid)
        base = encode(valid)
        kinds = list(Mutation)
        out = []
        for i in range(n):
            kind = kinds[i % len(kinds)]
            data, what = self.mutate(kind, base)
            out.append(Fuzzed(kind, data, _accepted(data, cls), what))
        return out

    def mutate(self, kind: Mutation, base: bytes) -> tuple[bytes, str]:
        rng = self.rng
        if kind is Mutation.RANDOM_BYTES:
            return rng.randbytes(rng.choice([0, 1, 2, 7, 64, 512, 4096])), "whole payload"
        if kind is Mutation.BIT_FLIPS:
            b = bytearray(base)
            for _ in range(rng.randrange(1, 9)):
                b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            return bytes(b), "whole payload"
        if kind is Mutation.TRUNCATED:
            return base[: rng.randrange(len(base))], "whole payload"
        plain = msgspec.msgpack.decode(base)
        if kind is Mutation.DEEP:
            return self._deep(plain)
        what = self._mutate_plain(kind, plain)
        return msgspec.msgpack.encode(plain), what

    def _deep(self, plain: dict[str, Any]) -> tuple[bytes, str]:
        """A field nested `depth` levels deep: built as bytes, since msgspec itself cannot encode that deep."""
        rng = self.rng
        depth = rng.choice(DEPTHS)
        inner = rng.choice([b"\x91", b"\x81\xa1k"])  # a one-element array or a one-entry map per level
        nested = inner * depth + b"\xc0"
        where = rng.choice(["root", "header"])
        name = rng.choice(["zzz", "extra"])
        if where == "header" and isinstance(plain.get("header"), dict):
            header = _with_entry(msgspec.msgpack.encode(plain.pop("header")), msgspec.msgpack.encode(name) + nested)
            return (_with_entry(msgspec.msgpack.encode(plain), msgspec.msgpack.encode("header") + header),
                    f"header.{name}: {depth} deep")
        return _with_entry(msgspec.msgpack.encode(plain), msgspec.msgpack.encode(name) + nested), f"{name}: {depth} deep"

    def _mutate_plain(self, kind: Mutation, plain: dict[str, Any]) -> str:
        rng = self.rng
        leaves = _leaves(plain)
        arrays = [(p, v) for p, v in leaves if _is_array(v)]
        if kind is Mutation.HUGE_STRING:
            strings = [p for p, v in leaves if isinstance(v, str)]
            value = "x" * rng.choice(STRING_LENGTHS)
            if strings and rng.random() < 0.7:
                p = rng.choice(strings)
                _set(plain, p, value)
                return f"{_name(p)}: {len(value)} characters"
            plain["header"]["stamps"][value[:rng.choice([300, 5000])]] = plain["header"]["capture_time"]
            return "header.stamps: a long stage name"
        if kind is Mutation.FUTURE_TIME:
            h = plain["header"]
            ahead = rng.choice(FUTURE_S)
            if h["stamps"] and rng.random() < 0.4:
                stage = rng.choice(sorted(h["stamps"]))
                h["stamps"][stage] = h["capture_time"] + ahead
                return f"header.stamps.{stage} +{ahead} s"
            h["capture_time"] += ahead
            if rng.random() < 0.5:
                h["stamps"] = {k: v + ahead for k, v in h["stamps"].items()}
            return f"header.capture_time +{ahead} s"
        if kind is Mutation.ZERO_TIME:
            h = plain["header"]
            choice = rng.randrange(4)
            if choice == 0:
                del plain["header"]
                return "header removed"
            if choice == 1:
                h["capture_time"] = 0.0
                return "header.capture_time=0"
            if choice == 2 and h["stamps"]:
                h["stamps"][rng.choice(sorted(h["stamps"]))] = 0.0
                return "a stamp at 0"
            del h["capture_time"]
            return "header.capture_time removed"
        if kind is Mutation.SCHEMA_VERSION:
            value = rng.choice([0, 2, 99, -1, 2**63 - 1, "1", None, 1.0, True, [1], {"v": 1}])
            if rng.random() < 0.15:
                del plain["header"]["version"]
                return "header.version (removed)"
            plain["header"]["version"] = value
            return f"header.version={value!r}"
        if kind is Mutation.NON_FINITE:
            floats = [p for p, v in leaves if isinstance(v, float)]
            float_arrays = [(p, v) for p, v in arrays if v["dtype"] in _FLOAT_DTYPES and v["data"]]
            value = rng.choice(NON_FINITE)
            if float_arrays and (not floats or rng.random() < 0.4):
                p, arr = rng.choice(float_arrays)
                fmt = _FLOAT_DTYPES[arr["dtype"]]
                size = struct.calcsize(fmt)
                data = bytearray(arr["data"])
                for _ in range(rng.randrange(1, 6)):
                    at = rng.randrange(len(data) // size) * size
                    data[at : at + size] = struct.pack(fmt, value)
                arr["data"] = bytes(data)
                return f"{_name(p)}.data <- {value}"
            if floats:
                p = rng.choice(floats)
                _set(plain, p, value)
                return f"{_name(p)}={value}"
            kind = Mutation.WRONG_TYPE  # no float anywhere: fall through to another mutation
        if kind in (Mutation.ARRAY_SHAPE, Mutation.ARRAY_DTYPE, Mutation.HUGE_ARRAY) and not arrays:
            # a message without arrays: put one where a scalar or list is expected
            p = rng.choice([p for p, _ in leaves if p[0] != "header"] or [("header",)])
            _set(plain, p, {"data": rng.randbytes(64), "shape": [8, 8], "dtype": "|u1"})
            return f"{_name(p)} <- an array"
        if kind is Mutation.ARRAY_SHAPE:
            p, arr = rng.choice(arrays)
            arr["shape"] = rng.choice([[], [0], [-1, 2], [1, 2, 3, 4, 5], [2**31, 2**31], [len(arr["data"])],
                                       [rng.randrange(0, 64), rng.randrange(0, 64)], list(reversed(arr["shape"])),
                                       ["21", 2], [2.5, 2], None, 7])
            return f"{_name(p)}.shape={arr['shape']!r}"
        if kind is Mutation.ARRAY_DTYPE:
            p, arr = rng.choice(arrays)
            arr["dtype"] = rng.choice([d for d in _OTHER_DTYPES if d != arr["dtype"]] + [None, 4])
            return f"{_name(p)}.dtype={arr['dtype']!r}"
        if kind is Mutation.HUGE_ARRAY:
            p, arr = rng.choice(arrays)
            arr["data"] = rng.randbytes(HUGE_BYTES) if rng.random() < 0.3 else bytes(HUGE_BYTES)
            if rng.random() < 0.5:  # consistent with its own shape, wrong for the message
                arr["shape"], arr["dtype"] = [1024, 1024, 3], "|u1"
            return f"{_name(p)}: {HUGE_BYTES} bytes, shape {arr['shape']}"
        if kind is Mutation.WRONG_TYPE:
            p, old = rng.choice(leaves)
            value = rng.choice(_wrong_values(old))
            _set(plain, p, value)
            return f"{_name(p)}={_short(value)}"
        if kind is Mutation.MISSING_FIELD:
            p = rng.choice([p for p, _ in leaves])
            _delete(plain, p)
            return f"{_name(p)} removed"
        if kind is Mutation.EXTRA_FIELD:
            dicts = [(p, v) for p, v in [((), plain), *leaves] if isinstance(v, dict)]
            p, d = rng.choice(dicts)
            name = rng.choice(["extra", "__proto__", "header", "x" * 1000, ""])
            d.setdefault(name, rng.choice([1, "x", None, [1, 2], {"a": math.nan}, b"\x00" * 100]))
            return f"{_name(p)}.{name[:20]} added"
        raise AssertionError(kind)


def _with_entry(encoded_map: bytes, entry: bytes) -> bytes:
    """An encoded msgpack map with one more (already encoded) key and value at its end."""
    first = encoded_map[0]
    if 0x80 <= first < 0x8F:  # fixmap
        return bytes([first + 1]) + encoded_map[1:] + entry
    if first == 0xDE:  # map 16
        (n,) = struct.unpack(">H", encoded_map[1:3])
        return b"\xde" + struct.pack(">H", n + 1) + encoded_map[3:] + entry
    raise AssertionError(f"not a small msgpack map: {first:#x}")


def _wrong_values(old: Any) -> list[Any]:
    values: list[Any] = [None, "", "x" * 10_000, -1, 2**63 - 1, -(2**63), 1e308, math.nan, True, [], {}, b"\xff" * 16,
                         [None] * 3, {"deep": [[[[[]]]]]}]
    return [v for v in values if type(v) is not type(old)]


def _name(path: Path) -> str:
    return ".".join(str(p) for p in path) or "<root>"


def _short(v: Any) -> str:
    r = repr(v)
    return r if len(r) <= 40 else r[:37] + "..."


def _accepted(data: bytes, cls: type[Message]) -> bool:
    try:
        msg = decode(data, cls)
    except MessageError:
        return False
    return not untimely(msg.header, time.time(), _SKEW)


def fuzz_payloads(valid: Message, n: int, seed: int = 0) -> list[Fuzzed]:
    """`n` mutated payloads of `valid`'s type, every `Mutation` kind in turn; deterministic for a seed."""
    return Fuzzer(seed).payloads(valid, n)


def _float_paths(plain: Any) -> list[Path]:
    return [p for p, v in _leaves(plain) if isinstance(v, float) and p[0] != "header"]


def hostile_payloads(valid: Message) -> list[Fuzzed]:
    """The payloads measured to break a subscriber, derived from `valid`: a 1 kB of nested arrays, a header nested
    100 000 deep, a 5 MB string, NaN and infinity in a physical quantity, a header a day ahead, no header at all."""
    cls = type(valid)
    base = encode(valid)
    out: list[tuple[Mutation, bytes, str]] = [
        (Mutation.DEEP, b"\x81\xa3zzz" + b"\x91" * 1000 + b"\xc0", "1 kB nested 1000 deep"),
        (Mutation.DEEP, b"\x81\xa6header\x81\xa3zzz" + b"\x91" * 100_000 + b"\xc0", "header nested 100000 deep"),
    ]
    plain = msgspec.msgpack.decode(base)
    strings = [p for p, v in _leaves(plain) if isinstance(v, str) and p[0] != "header"]
    big = msgspec.msgpack.decode(base)
    if strings:
        _set(big, strings[0], "x" * (5 * 1024 * 1024))
    else:
        big["header"]["stamps"]["x" * 5000] = big["header"]["capture_time"]
    out.append((Mutation.HUGE_STRING, msgspec.msgpack.encode(big), f"{_name(strings[0]) if strings else 'stamp'}: 5 MB"))
    for value in (math.nan, math.inf):
        floats = _float_paths(plain)
        if floats:
            bad = msgspec.msgpack.decode(base)
            _set(bad, floats[0], value)
            out.append((Mutation.NON_FINITE, msgspec.msgpack.encode(bad), f"{_name(floats[0])}={value}"))
    ahead = msgspec.msgpack.decode(base)
    ahead["header"]["capture_time"] += 86400.0
    ahead["header"]["stamps"] = {k: v + 86400.0 for k, v in ahead["header"]["stamps"].items()}
    out.append((Mutation.FUTURE_TIME, msgspec.msgpack.encode(ahead), "dated a day ahead"))
    headless = msgspec.msgpack.decode(base)
    headless["header"] = {"version": headless["header"]["version"]}  # a default Header(): time 0
    out.append((Mutation.ZERO_TIME, msgspec.msgpack.encode(headless), "capture_time 0"))
    return [Fuzzed(kind, data, _accepted(data, cls), what) for kind, data, what in out]
