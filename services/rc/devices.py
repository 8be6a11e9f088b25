"""Where the sticks come from, behind one small protocol: a real joystick (pygame's SDL joystick layer: a
gamepad, or an RC transmitter in USB joystick mode), a recorded stick log (CSV), or a synthetic script.

A device that needs to watch the vehicle (the virtual RC pilot in tools/study) also has `observe(telemetry)`.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from common.service import StartupError
from services.rc.core import Button, Sticks

STICK_LOG_COLUMNS = ("time", "left_x", "left_y", "right_x", "right_y", "buttons")


class StickDevice(Protocol):
    def read(self, now: float) -> Sticks | None:
        """The sticks now (seconds since the device opened); None when the device has gone."""
        ...

    def close(self) -> None: ...


def parse_axes(text: str) -> tuple[int, int, int, int]:
    """'0,1,3,4': the joystick's axis numbers for left x, left y, right x, right y."""
    try:
        axes = tuple(int(a) for a in text.split(","))
    except ValueError:
        axes = ()
    if len(axes) != 4 or min(axes) < 0:
        raise ValueError(f"--axes {text!r}: expected four axis numbers, left x, left y, right x, right y")
    return axes  # type: ignore[return-value]


def parse_buttons(text: str) -> dict[int, Button]:
    """'arm=0,land=1': joystick button numbers for the actions."""
    out: dict[int, Button] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, _, num = part.partition("=")
        try:
            out[int(num)] = Button(name.strip())
        except ValueError:
            raise ValueError(f"--buttons {text!r}: expected ACTION=NUMBER, actions "
                             f"{', '.join(b.value for b in Button)}") from None
    return out


class Joystick:
    """The first (or `index`th) joystick SDL sees. SDL reports a stick pushed up as negative: y is flipped."""

    def __init__(self, index: int, axes: tuple[int, int, int, int], buttons: dict[int, Button]):
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # no window: joysticks need no display
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        try:
            import pygame
        except ImportError:
            raise StartupError("no joystick support: install the study extra (pip install -e '.[study]')") from None
        self._pg = pygame
        pygame.joystick.init()
        count = pygame.joystick.get_count()
        if count <= index:
            raise StartupError(f"no joystick {index}: {count} found (plug in a gamepad, or an RC transmitter in "
                               "USB joystick mode)")
        self._js = pygame.joystick.Joystick(index)
        if self._js.get_numaxes() <= max(axes):
            raise StartupError(f"joystick {self._js.get_name()!r} has {self._js.get_numaxes()} axes; --axes "
                               f"asks for axis {max(axes)}")
        self.name = self._js.get_name()
        self._axes, self._buttons = axes, buttons

    def read(self, now: float) -> Sticks | None:
        pg = self._pg
        for event in pg.event.get():
            if event.type == pg.JOYDEVICEREMOVED:
                return None
        a = [self._js.get_axis(i) for i in self._axes]
        held = frozenset(b for num, b in self._buttons.items() if num < self._js.get_numbuttons()
                         and self._js.get_button(num))
        return Sticks(left_x=a[0], left_y=-a[1], right_x=a[2], right_y=-a[3], buttons=held)

    def close(self) -> None:
        self._pg.joystick.quit()


@dataclass(frozen=True)
class _Row:
    t: float
    sticks: Sticks


def load_stick_log(path: Path) -> list[_Row]:
    """A stick log: CSV with time (s from the start), the four axes and the buttons held (space-separated)."""
    try:
        with path.open(newline="") as fh:
            reader = csv.DictReader(fh)
            if reader.fieldnames is None or not set(STICK_LOG_COLUMNS[:5]) <= set(reader.fieldnames):
                raise StartupError(f"{path}: a stick log needs the columns {', '.join(STICK_LOG_COLUMNS)}")
            rows = []
            for n, r in enumerate(reader, start=2):
                try:
                    vals = [float(r[c]) for c in STICK_LOG_COLUMNS[:5]]
                    held = frozenset(Button(b) for b in (r.get("buttons") or "").split())
                except ValueError as e:
                    raise StartupError(f"{path}: line {n}: {e}") from None
                if not all(map(math.isfinite, vals)):
                    raise StartupError(f"{path}: line {n}: not a finite number")
                rows.append(_Row(vals[0], Sticks(*vals[1:], buttons=held)))
    except OSError as e:
        raise StartupError(f"{path}: {e.strerror}") from None
    if not rows:
        raise StartupError(f"{path}: no rows")
    return rows


def write_stick_log(path: Path, rows: list[tuple[float, Sticks]]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(STICK_LOG_COLUMNS)
        for t, s in rows:
            w.writerow([f"{t:.3f}", s.left_x, s.left_y, s.right_x, s.right_y,
                        " ".join(sorted(b.value for b in s.buttons))])


class Recorded:
    """A stick log played back on its own times; it ends (None) after the last row."""

    def __init__(self, path: Path):
        self.rows = load_stick_log(path)
        self._i = 0

    def read(self, now: float) -> Sticks | None:
        while self._i + 1 < len(self.rows) and self.rows[self._i + 1].t <= now:
            self._i += 1
        if now > self.rows[-1].t + 1.0:
            return None
        return self.rows[self._i].sticks

    def close(self) -> None:
        pass


class Synthetic:
    """A fixed script, for trying the service without hardware: arm, take off, fly a slow square, land."""

    def __init__(self, script: Callable[[float], Sticks] | None = None):
        self.script = script or synthetic_script

    def read(self, now: float) -> Sticks | None:
        return self.script(now)

    def close(self) -> None:
        pass


def synthetic_script(t: float) -> Sticks:
    if t < 3.0:  # throttle down, yaw right: arm
        return Sticks(left_y=-1.0, left_x=1.0)
    if t < 4.0:
        return Sticks(left_y=-1.0)
    if t < 5.0:  # throttle up: take off
        return Sticks(left_y=1.0)
    if t < 12.0:
        return Sticks()
    leg = int((t - 12.0) // 4.0)
    if leg < 4:
        x, y = ((0.0, 0.4), (0.4, 0.0), (0.0, -0.4), (-0.4, 0.0))[leg]
        return Sticks(right_x=x, right_y=y)
    return Sticks(buttons=frozenset({Button.LAND}))


def open_device(spec: str, axes: str, buttons: str) -> StickDevice:
    """'joystick[:N]', 'recorded:FILE' or 'synthetic'."""
    kind, _, arg = spec.partition(":")
    if kind == "joystick":
        try:
            index = int(arg or 0)
            return Joystick(index, parse_axes(axes), parse_buttons(buttons))
        except ValueError as e:
            raise StartupError(str(e)) from None
    if kind == "recorded":
        return Recorded(Path(arg))
    if kind == "synthetic":
        return Synthetic()
    raise StartupError(f"--device {spec!r}: expected joystick[:N], recorded:FILE or synthetic")
