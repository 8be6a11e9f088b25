"""`omnirace rc` as a user starts it: without a joystick it stops with one line and exit code 1; a recorded
stick log plays back on its own times; a bad option is a one-line error."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import pytest

from services.rc.core import Button, Sticks
from services.rc.devices import Recorded, write_stick_log
from tests.support import REPO


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools.cli", "rc", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=60, env={"PATH": "/usr/bin:/bin", "SDL_JOYSTICK_DEVICE": "/nonexistent",
                                                      "HOME": str(REPO)})


def test_no_joystick_is_one_line_and_exit_1():
    if importlib.util.find_spec("pygame") is None:
        pytest.skip("the study extra (pygame-ce) is not installed")
    r = run("--device", "joystick:7", "--port-base", "27450")
    assert r.returncode == 1
    # the runtime says why a service cannot start once, on its log
    errors = [line for line in r.stderr.splitlines() if " ERROR " in line]
    assert len(errors) == 1 and "omnirace.rc: no joystick 7: 0 found" in errors[0]
    assert "Traceback" not in r.stderr


def test_a_bad_option_names_itself():
    r = run("--axes", "0,1")
    assert r.returncode == 2
    assert "--axes" in r.stderr.strip().splitlines()[-1]
    assert "Traceback" not in r.stderr


def test_a_missing_stick_log_is_one_line(tmp_path):
    r = run("--device", f"recorded:{tmp_path / 'none.csv'}", "--port-base", "27470")
    assert r.returncode == 1
    errors = [line for line in r.stderr.splitlines() if " ERROR " in line]
    assert len(errors) == 1 and "none.csv" in errors[0]


def test_a_recorded_stick_log_plays_on_its_times(tmp_path):
    path = tmp_path / "sticks.csv"
    write_stick_log(path, [(0.0, Sticks(left_y=-1.0, left_x=1.0)), (2.5, Sticks(right_y=0.5)),
                           (4.0, Sticks(buttons=frozenset({Button.LAND})))])
    dev = Recorded(path)
    assert dev.read(0.1) == Sticks(left_y=-1.0, left_x=1.0)
    assert dev.read(2.49).left_x == 1.0
    assert dev.read(3.0) == Sticks(right_y=0.5)
    assert dev.read(4.5).buttons == {Button.LAND}
    assert dev.read(5.5) is None  # the log has ended: the device is gone
