"""The options of a command-line tool: one frozen config dataclass, as a service has, read from flags, then the
environment, then defaults, and validated.

A tool's own settings are named after the tool in the environment (`omnirace spy --count` is
OMNIRACE_SPY_COUNT), because tools and services share a shell or a compose file: OMNIRACE_LINK is flightlink's
link and must not also steer `omnirace run --link`, nor OMNIRACE_OUT of one tool the output of another. The bus
settings (a nested `BusConfig`) keep the names every service reads, so a tool joins the mesh the services use.
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import importlib.util
import os
import re
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from common.config import ENV_PREFIX, ConfigError, add_arguments, flag_name, from_namespace
from common.config import env_name as service_env_name

C = TypeVar("C")

# a module of an optional extra -> what it is and the extra of pyproject.toml that brings it
EXTRAS: dict[str, tuple[str, str]] = {
    "cv2": ("OpenCV", "vision"),
    "mediapipe": ("MediaPipe", "vision"),
    "ai_edge_litert": ("LiteRT", "vision"),
    "pyrealsense2": ("the RealSense library", "realsense"),
    "matplotlib": ("matplotlib", "report"),
    "aiohttp": ("aiohttp", "dashboard"),
    "foxglove": ("the Foxglove SDK", "foxglove"),
    "torch": ("PyTorch", "train"),
}


def installed(module: str) -> bool:
    """Whether `module` can be imported here (without importing it)."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def needs(module: str) -> str:
    """One line saying what a command needs when `module` (of an extra) is not installed, and how to get it."""
    top = module.split(".")[0]
    what, extra = EXTRAS.get(top, (top, "all"))
    return f"needs {what}: pip install 'omnirace[{extra}]' (from the repository: pip install -e '.[{extra}]')"


def env_name(tool: str, field_name: str) -> str:
    return f"{ENV_PREFIX}{tool.upper().replace('-', '_').replace(' ', '_')}_{field_name.upper()}"


def _own_fields(cls: type) -> list[tuple[dataclasses.Field, Any]]:
    """The tool's own settings: its fields that are not a nested config."""
    hints = typing.get_type_hints(cls)
    return [(f, hints[f.name]) for f in dataclasses.fields(cls) if not dataclasses.is_dataclass(hints[f.name])]


def _nested(cls: type) -> list[type]:
    hints = typing.get_type_hints(cls)
    return [hints[f.name] for f in dataclasses.fields(cls) if dataclasses.is_dataclass(hints[f.name])]


def _inner(t: Any) -> Any:
    """`X` of an `X | None`."""
    args = [a for a in typing.get_args(t) if a is not type(None)]
    return args[0] if typing.get_origin(t) in (typing.Union, types.UnionType) and len(args) == 1 else t


def _default_text(f: dataclasses.Field) -> str:
    if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
        return "required"
    d = f.default if f.default is not dataclasses.MISSING else f.default_factory()
    if isinstance(d, enum.Enum):
        d = d.value
    if isinstance(d, tuple):
        d = ",".join(map(str, d)) or "none"
    return str(d)


def parser(cls: type, tool: str, description: str, positional: tuple[str, ...] = (),
           raw_description: bool = False, aliases: Mapping[str, tuple[str, ...]] | None = None
           ) -> argparse.ArgumentParser:
    """`omnirace TOOL`'s parser: the nested configs' flags as the services have them, then one flag per own
    setting (a positional argument for those named in `positional`); each help names its variable. `aliases`:
    more flags for a setting (field name -> flags), where two tools name the same thing differently."""
    aliases = aliases or {}
    p = argparse.ArgumentParser(prog=f"omnirace {tool}", description=description,
                                formatter_class=argparse.RawDescriptionHelpFormatter if raw_description
                                else argparse.HelpFormatter)
    for nested in _nested(cls):
        add_arguments(p, nested)
    for f, t in _own_fields(cls):
        help_text = f"{f.metadata.get('help', '')} [env {env_name(tool, f.name)}; default {_default_text(f)}]"
        inner = _inner(t)
        choices = f.metadata.get("choices")
        if typing.get_origin(inner) is tuple:
            # `--only a b` and `--only a --only b` alike; each value checked against the choices
            kind: dict[str, Any] = {"action": "extend", "nargs": "+", "choices": choices}
        elif inner is bool:
            kind = {"action": argparse.BooleanOptionalAction}
        else:
            if choices is None and isinstance(inner, type) and issubclass(inner, enum.Enum):
                choices = [m.value for m in inner]
            kind = {"choices": choices}
        if f.name in positional:
            many = kind.pop("nargs", None) is not None
            kind.pop("action", None)
            p.add_argument(f.name, nargs="*" if many else "?", default=None, help=help_text, **kind)
        else:
            metavar = {} if inner is bool else {"metavar": f.name.upper()}
            also = aliases.get(f.name, ())
            if also:
                help_text = f"{help_text} (also {', '.join(also)})"
            p.add_argument(flag_name(f.name), *also, dest=f.name, default=None, help=help_text, **kind, **metavar)
    return p


def tool_environ(cls: type, tool: str, environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """`environ` as `from_namespace` must read it for this tool: its own settings under their service-style
    names, taken only from the tool's names (a service's variable of the same name is not the tool's)."""
    environ = os.environ if environ is None else environ
    out = dict(environ)
    for f, _t in _own_fields(cls):
        out.pop(service_env_name(f.name), None)
        if env_name(tool, f.name) in environ:
            out[service_env_name(f.name)] = environ[env_name(tool, f.name)]
    return out


def build(cls: type[C], tool: str, ns: argparse.Namespace | None = None,
          environ: Mapping[str, str] | None = None, positional: tuple[str, ...] = ()) -> C:
    """The tool's config from parsed flags, the environment and the defaults; ConfigError naming the tool's own
    flag or variable."""
    env = tool_environ(cls, tool, environ)
    for name in positional:
        if ns is not None and getattr(ns, name, None) == []:
            setattr(ns, name, None)  # a list positional given no word: not set here, so the variable may set it
    for f, _t in _own_fields(cls):
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if required and getattr(ns, f.name, None) is None and service_env_name(f.name) not in env:
            given_as = f.name.upper() if f.name in positional else flag_name(f.name)
            raise ConfigError(f"{given_as} (or {env_name(tool, f.name)}) is required")
    try:
        return from_namespace(cls, ns, env)
    except ConfigError as e:
        text = str(e)
        for f, _t in _own_fields(cls):
            text = re.sub(rf"\b{service_env_name(f.name)}\b", env_name(tool, f.name), text)
        raise ConfigError(text) from None


def parse(cls: type[C], tool: str, argv: list[str] | None, description: str, positional: tuple[str, ...] = (),
          raw_description: bool = False, aliases: Mapping[str, tuple[str, ...]] | None = None
          ) -> tuple[argparse.ArgumentParser, C]:
    """Parse argv into the tool's config; on a bad value exit 2 with one line saying what and where. The parser
    is returned too, for the tool's own usage errors."""
    p = parser(cls, tool, description, positional, raw_description, aliases)
    ns = p.parse_args(argv)
    try:
        return p, build(cls, tool, ns, positional=positional)
    except ConfigError as e:
        p.exit(2, f"{p.prog}: bad config: {e}\n")
