"""The dashboard in a real headless Chromium, with the virtual pilot flying.

sim, flightlink, arbiter, gesture, the virtual pilot, a synthetic camera and the dashboard run as real processes
on a private mesh; Debian's Chromium, driven by Playwright, opens the page. The test subscribes to the bus itself
and checks that what the page shows (gesture, arbiter state, altitude) is what was on the bus a moment before,
checks the grammar's progress against the arbiter's status and the track's gates on the trajectory, presses
HOVER and finds flightlink's answer on the page, kills a service to see it turn red, and lands with LAND after
its confirmation. Screenshots go
to the test's tmp_path (and, with OMNIRACE_UPDATE_SCREENSHOTS=1, to docs/img/dashboard.png for the README).

Needs /usr/bin/chromium (Debian's `chromium` package: `make browser` installs it) and the `playwright` Python
package; never downloads a browser.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import threading
import time
from pathlib import Path

import pytest

from common.autopilot import sim_args
from common.bus import Bus, find_free_port_base
from common.keys import Service, Stream
from common.messages import Command, CommandSource, Gesture, Telemetry
from common.track import load_track
from services.gesture.core import DEFAULT_WEIGHTS
from tests.support import REPO

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
FRESH_S = 1.0  # what the page shows was on the bus at most this long before it is read
RED_WITHIN_S = 2.0  # a killed service's card turns red within this long

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not CHROMIUM.is_file(), reason=f"no Chromium at {CHROMIUM}: install Debian's chromium "
                                                      "package (`make browser` does, as root)"),
]
sync_api = pytest.importorskip("playwright.sync_api", reason="the browser test needs the playwright package "
                                                            "(pip install 'omnirace[test]')")


class BusRecord:
    """What the test itself saw on the bus, by sequence number, with the time each arrived."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.gestures: dict[int, tuple[Gesture, float]] = {}
        self.commands: dict[int, tuple[Command, float]] = {}  # the arbiter's
        self.telemetry: dict[int, tuple[Telemetry, float]] = {}

    def on_gesture(self, g: Gesture) -> None:
        with self.lock:
            self.gestures[g.header.seq] = (g, time.time())

    def on_command(self, c: Command) -> None:
        if c.source is CommandSource.ARBITER:
            with self.lock:
                self.commands[c.header.seq] = (c, time.time())

    def on_telemetry(self, t: Telemetry) -> None:
        with self.lock:
            self.telemetry[t.header.seq] = (t, time.time())

    def console_outcome(self, command_id: int):
        with self.lock:
            for t, _ in self.telemetry.values():
                for o in t.outcomes:
                    if o.source is CommandSource.CONSOLE and o.command_id == command_id:
                        return o
        return None


READ_PAGE = """() => {
  const g = document.getElementById('gesture-label'), a = document.getElementById('arbiter-state'),
        alt = document.getElementById('altitude');
  return {label: g.dataset.label, gesture_text: g.textContent, gesture_seq: Number(g.dataset.seq),
          state: a.textContent, state_seq: Number(a.dataset.seq),
          altitude: alt.textContent, telemetry_seq: Number(alt.dataset.seq)};
}"""


def test_the_dashboard_shows_the_bus_sends_hover_and_turns_a_killed_service_red(mesh, tmp_path):
    if not DEFAULT_WEIGHTS.is_file():
        pytest.skip(f"no gesture model at {DEFAULT_WEIGHTS}")
    t0 = time.monotonic()
    link = f"tcp:127.0.0.1:{find_free_port_base(1)}"
    dash = mesh.start(Service.DASHBOARD, "--port", "0", "--track", "short", wait_alive=False)
    procs = [
        mesh.start(Service.SIM, "--mavlink", link, "--position-estimate-s", "0", *sim_args(), wait_alive=False),
        mesh.start(Service.FLIGHTLINK, "--link", link, wait_alive=False),
        mesh.start(Service.ARBITER, wait_alive=False),
        mesh.start(Service.GESTURE, wait_alive=False),
        mesh.start(Service.PILOT, "--track", "short", wait_alive=False),
        mesh.start(Service.CAPTURE, "--source", "synthetic", "--fps", "5", "--jpeg", "--width", "640",
                   "--height", "360", wait_alive=False),
    ]
    gesture = procs[3]
    record = BusRecord()
    with mesh.session() as session:
        bus = Bus(session, mesh.cfg)
        bus.subscribe(Stream.GESTURE, record.on_gesture)
        bus.subscribe(Stream.COMMAND, record.on_command)
        bus.subscribe(Stream.TELEMETRY, record.on_telemetry)
        dash.wait_line("dashboard at", 30)
        url = re.search(r"dashboard at (\S+)", dash.output).group(1)
        for p in [dash, *procs]:
            mesh.wait_alive(p.name, 30, p)

        with sync_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport={"width": 1400, "height": 1000})
                errors: list[str] = []
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.goto(url)

                # live data: the pilot has armed, taken off and races in CONTROL (a few metres of trajectory
                # drawn); a camera image is drawn
                page.wait_for_function("() => document.getElementById('arbiter-state').textContent === 'CONTROL' "
                                       "&& Number(document.getElementById('altitude').dataset.value) > 1.0 "
                                       "&& Number(document.getElementById('trajectory').dataset.points) > 60",
                                       timeout=40_000)
                page.wait_for_function("() => Number(document.getElementById('camera').dataset.imageId) > 0",
                                       timeout=10_000)
                shown = page.evaluate(READ_PAGE)
                read_at = time.time()
                with record.lock:
                    g, g_at = record.gestures[shown["gesture_seq"]]
                    c, c_at = record.commands[shown["state_seq"]]
                    t, t_at = record.telemetry[shown["telemetry_seq"]]
                assert shown["label"] == g.label.value
                assert shown["gesture_text"] == (g.label.value if g.hand_detected else "no hand")
                assert shown["state"] == c.state
                assert shown["altitude"] == f"{-t.position_ned[2]:.2f} m"
                for what, at in (("gesture", g_at), ("arbiter state", c_at), ("altitude", t_at)):
                    assert read_at - at <= FRESH_S, f"the page showed a {what} {read_at - at:.2f} s old"

                # the grammar's progress as the arbiter reports it (in CONTROL only an exit gesture counts), and
                # the track's gates, numbered, on the trajectory
                arbiter = bus.query_status(Service.ARBITER, 2.0)
                assert arbiter is not None
                shown_next = json.loads(page.get_attribute("#arbiter-next", "data-next"))
                assert shown_next == arbiter.details["grammar"]["next"] == {"okay": "leave CONTROL",
                                                                            "rock": "leave CONTROL"}
                assert page.get_attribute("#trajectory", "data-gates") == str(len(load_track("short").gates))
                assert page.text_content("#trajectory-info").startswith("track short, 3 gates")

                # HOVER: the page shows flightlink's answer, the Outcome of that command on the bus
                page.click("#hover-btn")
                page.wait_for_selector("#console-answer[data-state=answered]", timeout=10_000)
                answer = page.text_content("#console-answer")
                command_id = int(page.get_attribute("#console-answer", "data-command-id"))
                outcome = record.console_outcome(command_id)
                assert outcome is not None, f"no console outcome #{command_id} on the bus; the page says {answer}"
                assert answer == f"HOVER #{command_id}: {'ok' if outcome.ok else 'REFUSED'}: {outcome.message}"
                assert outcome.ok and "hovering" in outcome.message
                page.screenshot(path=str(tmp_path / "dashboard.png"), full_page=True)

                # kill -9 a service: its card turns red
                assert page.get_attribute("#svc-gesture", "data-health") == "ok"
                killed_at = time.monotonic()
                gesture.kill9()
                page.wait_for_function("() => document.getElementById('svc-gesture').dataset.health === 'gone'",
                                       timeout=RED_WITHIN_S * 1000)
                red_after = time.monotonic() - killed_at
                assert "GONE" in page.text_content("#svc-gesture .health")
                page.screenshot(path=str(tmp_path / "dashboard_gesture_gone.png"), full_page=True)

                # LAND asks first: nothing is sent until the operator confirms
                page.click("#land-btn")
                assert page.is_visible("#land-confirm")
                assert page.get_attribute("#console-answer", "data-command-id") == str(command_id)
                page.click("#land-yes")
                page.wait_for_function("() => { const a = document.getElementById('console-answer'); return "
                                       f"a.dataset.state === 'answered' && a.dataset.commandId !== '{command_id}'; }}",
                                       timeout=10_000)
                land_id = int(page.get_attribute("#console-answer", "data-command-id"))
                landing = record.console_outcome(land_id)
                assert landing is not None and landing.action.value == "land"
                assert page.text_content("#console-answer") == \
                    f"LAND #{land_id}: {'ok' if landing.ok else 'REFUSED'}: {landing.message}"
                assert not errors, f"errors on the page: {errors}"
            finally:
                browser.close()
    print(f"gesture red on the page {red_after * 1000:.0f} ms after kill -9; whole test {time.monotonic() - t0:.1f} s")
    for name in ("dashboard.png", "dashboard_gesture_gone.png"):
        assert (tmp_path / name).stat().st_size > 10_000
    if os.environ.get("OMNIRACE_UPDATE_SCREENSHOTS"):  # the README's picture, renewed on request only
        copy = REPO / "docs" / "img" / "dashboard.png"
        copy.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(tmp_path / "dashboard.png", copy)
