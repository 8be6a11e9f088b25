"""Frozen config dataclasses filled from CLI flags, then `OMNIRACE_*` environment variables, then defaults.

A service declares one frozen dataclass whose fields carry their help text (`option(...)`); nested dataclass
fields (the bus settings every service shares) are flattened into the same flags. `load()` parses, converts,
validates (a `validate()` method may raise `ConfigError`) and returns the config; a bad value is one line
naming the flag and the variable it came from.
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import os
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

ENV_PREFIX = "OMNIRACE_"
C = TypeVar("C")


class ConfigError(ValueError):
    """A configuration value that cannot be used; the message says which and where it came from."""


def option(default: Any = dataclasses.MISSING, help: str = "", *, choices: Any = None, factory: Any = None) -> Any:
    meta = {"help": help, "choices": choices}
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def env_name(field_name: str) -> str:
    return ENV_PREFIX + field_name.upper()


def flag_name(field_name: str) -> str:
    return "--" + field_name.replace("_", "-")


def leaf_fields(cls: type) -> list[tuple[dataclasses.Field, Any]]:
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        t = hints[f.name]
        if dataclasses.is_dataclass(t):
            out.extend(leaf_fields(t))
        else:
            out.append((f, t))
    return out


def _unwrap_optional(t: Any) -> tuple[Any, bool]:
    if typing.get_origin(t) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(t) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return t, False


def _convert(raw: str, t: Any) -> Any:
    t, optional = _unwrap_optional(t)
    if optional and raw.strip().lower() in ("", "none"):
        return None
    origin = typing.get_origin(t)
    if origin is tuple:
        (elem, *_rest) = typing.get_args(t)
        return tuple(_convert(p.strip(), elem) for p in raw.split(",") if p.strip())
    if t is bool:
        low = raw.strip().lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"expected true or false, got {raw!r}")
    if t is int:
        return int(raw)
    if t is float:
        return float(raw)
    if t is Path:
        return Path(raw).expanduser()
    if isinstance(t, type) and issubclass(t, enum.Enum):
        try:
            return t(raw)
        except ValueError:
            raise ValueError(f"expected one of {[m.value for m in t]}, got {raw!r}") from None
    return raw


def _default_text(f: dataclasses.Field) -> str:
    if f.default is not dataclasses.MISSING:
        d = f.default
    elif f.default_factory is not dataclasses.MISSING:
        d = f.default_factory()
    else:
        return "required"
    if isinstance(d, enum.Enum):
        d = d.value
    if isinstance(d, tuple):
        d = ",".join(map(str, d)) or "none"
    return str(d)


def add_arguments(parser: argparse.ArgumentParser, cls: type) -> None:
    """One flag per leaf field; the help names the environment variable and the default."""
    for f, t in leaf_fields(cls):
        help_text = f"{f.metadata.get('help', '')} [env {env_name(f.name)}; default {_default_text(f)}]"
        inner, _ = _unwrap_optional(t)
        if inner is bool:
            parser.add_argument(flag_name(f.name), dest=f.name, action=argparse.BooleanOptionalAction, default=None, help=help_text)
        elif typing.get_origin(inner) is tuple:
            parser.add_argument(flag_name(f.name), dest=f.name, action="append", default=None, metavar="VALUE",
                                help=help_text + " (repeatable or comma-separated)")
        else:
            choices = f.metadata.get("choices")
            if choices is None and isinstance(inner, type) and issubclass(inner, enum.Enum):
                choices = [m.value for m in inner]
            parser.add_argument(flag_name(f.name), dest=f.name, default=None, metavar=f.name.upper(),
                                choices=choices, help=help_text)


def from_namespace(cls: type[C], ns: argparse.Namespace | None = None, environ: typing.Mapping[str, str] | None = None) -> C:
    """Build `cls` from parsed flags (highest), environment, defaults; then validate."""
    environ = os.environ if environ is None else environ
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        t = hints[f.name]
        if dataclasses.is_dataclass(t):
            kwargs[f.name] = from_namespace(t, ns, environ)
            continue
        cli = getattr(ns, f.name, None) if ns is not None else None
        if cli is not None:
            where = flag_name(f.name)
            raw = ",".join(cli) if isinstance(cli, list) else cli
        elif env_name(f.name) in environ:
            where = f"{env_name(f.name)}"
            raw = environ[env_name(f.name)]
        else:
            continue
        if isinstance(raw, bool):
            kwargs[f.name] = raw
            continue
        try:
            kwargs[f.name] = _convert(raw, t)
        except ValueError as e:
            raise ConfigError(f"{where}={raw!r}: {e}") from None
    try:
        cfg = cls(**kwargs)
    except TypeError as e:
        raise ConfigError(str(e)) from None
    validate = getattr(cfg, "validate", None)
    if validate is not None:
        validate()
    return cfg


def _env_text(v: Any) -> str:
    if v is None:
        return "none"
    if isinstance(v, enum.Enum):
        return str(v.value)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, tuple):
        return ",".join(_env_text(x) for x in v)
    return str(v)


def to_environ(cfg: Any, changed_only: bool = False) -> dict[str, str]:
    """The `OMNIRACE_*` variables that make `from_namespace` build `cfg` again: how a launcher hands its
    configuration to a child process. `changed_only`: only the settings that differ from their defaults."""
    out: dict[str, str] = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out.update(to_environ(v, changed_only))
            continue
        if changed_only:
            default = f.default if f.default is not dataclasses.MISSING else (
                f.default_factory() if f.default_factory is not dataclasses.MISSING else dataclasses.MISSING)
            if v == default:
                continue
        out[env_name(f.name)] = _env_text(v)
    return out


def parser_for(cls: type, prog: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p, cls)
    return p


def load(cls: type[C], argv: list[str] | None, prog: str, description: str) -> C:
    """Parse argv into `cls`; on a bad value exit 2 with one line saying what and where."""
    p = parser_for(cls, prog, description)
    ns = p.parse_args(argv)
    try:
        return from_namespace(cls, ns)
    except ConfigError as e:
        p.exit(2, f"{prog}: bad config: {e}\n")


def describe(cfg: Any) -> str:
    """One line with every setting, for the log at start; secrets are masked."""
    parts = []
    for f, _t in leaf_fields(type(cfg)):
        v = _find(cfg, f.name)
        if "secret" in f.name or f.name.endswith("_key"):
            v = "***" if v else v
        if isinstance(v, enum.Enum):
            v = v.value
        parts.append(f"{f.name}={v}")
    return " ".join(parts)


def _find(cfg: Any, name: str) -> Any:
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if f.name == name:
            return v
        if dataclasses.is_dataclass(v):
            try:
                return _find(v, name)
            except KeyError:
                pass
    raise KeyError(name)

