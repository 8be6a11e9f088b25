"""`omnirace bench e2e --dashboard`: its verdict from the rounds' windows, the page it holds open (a real
headless Chromium, or the WebSocket client) against a real dashboard web server, and its bad options."""

from __future__ import annotations

import logging
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from tests.support import REPO
from tools.bench.e2e import DashboardRound, OpenPage, PageKind, chromium_missing, dashboard_figures

log = logging.getLogger("test.dashboard.bench")


def test_the_ratio_is_the_window_with_the_page_over_the_two_without_and_the_noise_their_disagreement():
    ms = 0.001
    rounds = [
        # without: 20 ms then 22 ms (the second window 10 % slower); with the page 21 ms
        DashboardRound(before=[20 * ms] * 5, with_page=[21 * ms] * 5, after=[22 * ms] * 5, page="chromium"),
        # without: 30 ms both times; with the page 33 ms
        DashboardRound(before=[30 * ms] * 3, with_page=[33 * ms] * 3, after=[30 * ms] * 3, page="chromium"),
        # without: 25 ms then 24 ms; with the page 24 ms
        DashboardRound(before=[25 * ms] * 4, with_page=[24 * ms] * 4, after=[24 * ms] * 4, page="chromium"),
    ]
    f = dashboard_figures(rounds)
    # the pooled median of 20,20,20,20,20,22,22,22,22,22 is 21 ms: 21 / 21 = 1.0; 33 / 30 = 1.1; 24 / 24.5
    assert f["round_ratios"] == pytest.approx([1.0, 1.1, 24 / 24.5])
    assert f["ratio_median"] == pytest.approx(1.0)
    assert f["noise_ratios"] == pytest.approx([1.1, 1.0, 0.96])
    assert f["noise_max_deviation"] == pytest.approx(0.1)
    assert f["within_noise"] and f["pages"] == ["chromium"]
    worse = dashboard_figures([DashboardRound([20 * ms], [26 * ms], [21 * ms])])
    assert worse["ratio_median"] == pytest.approx(26 / 20.5) and not worse["within_noise"]


aiohttp = pytest.importorskip("aiohttp", reason="the dashboard's web server needs aiohttp (omnirace[dashboard])")


@pytest.mark.parametrize("kind", [PageKind.WEBSOCKET, PageKind.CHROMIUM])
def test_the_page_is_open_once_a_camera_image_reached_it_and_acknowledges_the_images(kind):
    if kind is PageKind.CHROMIUM and chromium_missing():
        pytest.skip(chromium_missing())
    cv2 = pytest.importorskip("cv2", reason="the test's camera image is made with OpenCV (omnirace[vision])")
    from common.bus import Counters
    from services.dashboard.core import DashboardState
    from services.dashboard.main import WebServer

    state = DashboardState("v1")
    server = WebServer("127.0.0.1", 0, state, threading.Lock(), update_hz=20.0, image_hz=50.0,
                       on_request=lambda: None, counters=Counters(), log=log)
    server.start()
    try:
        ok, buf = cv2.imencode(".jpg", np.full((24, 32, 3), 128, np.uint8))  # one the browser really draws
        jpeg = buf.tobytes()
        with server.lock:
            state.on_image(jpeg, 32, 24, 1)
        with OpenPage(server.url, kind) as page:
            assert page.kind is kind and page.ready.is_set() and not page.error
            with server.lock:
                state.on_image(jpeg, 32, 24, 2)  # sent once the first was acknowledged
            server.notify()
            assert _wait(lambda: server.images_sent >= 2), \
                f"the page never acknowledged the first image ({server.images_sent} sent)"
    finally:
        server.stop()


def _wait(pred, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)  # polling a counter the server's thread raises
    return True


def test_bad_options_are_one_line_before_anything_starts():
    proc = subprocess.run([sys.executable, "-m", "tools.cli", "bench", "e2e", "--dashboard", "--page", "firefox"],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "firefox" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
