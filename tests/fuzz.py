"""A deterministic payload mutator for fuzzing the services' input keys.

`fuzz_payloads(valid, n, seed)` turns one valid message into `n` hostile payloads, cycling through every
`Mutation` so that each kind appears: random bytes, bit flips, truncation, wrong schema versions, NaN/inf in a
float field (including the raw bytes of float arrays), wrong array shapes and dtypes, huge arrays, wrong types,
missing fields, extra fields. Mutations work on the plain msgpack map, so they reach the decoder exactly as
bytes from a foreign or broken publisher would. Each payload says whether this build's decoder accepts it
(`accepted`): a mutation can by chance leave a valid message, and a NaN in an unchecked field is valid by
design; those reach the service's handler, which is where robustness matters most.
"""

from __future__ import annotations

import enum
import math
import random
import struct
from dataclasses import dataclass
from typing import Any

import msgspec

from common.messages import Message, MessageError, decode, encode

HUGE_BYTES = 3 * 1024 * 1024  # "a few MB": more than a camera frame of the deployment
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
        what = self._mutate_plain(kind, plain)
        return msgspec.msgpack.encode(plain), what

    def _mutate_plain(self, kind: Mutation, plain: dict[str, Any]) -> str:
        rng = self.rng
        leaves = _leaves(plain)
        arrays = [(p, v) for p, v in leaves if _is_array(v)]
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
        decode(data, cls)
    except MessageError:
        return False
    return True


def fuzz_payloads(valid: Message, n: int, seed: int = 0) -> list[Fuzzed]:
    """`n` mutated payloads of `valid`'s type, every `Mutation` kind in turn; deterministic for a seed."""
    return Fuzzer(seed).payloads(valid, n)
