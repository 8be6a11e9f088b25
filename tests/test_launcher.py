"""`omnirace run`: services as separate processes, output prefixed by service, Ctrl-C stops them all."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from tests.support import REPO, Mesh

SUBSET = ["gesture", "arbiter"]


def test_run_starts_each_service_as_a_process_and_ctrl_c_stops_them_all(mesh: Mesh):
    lines: list[str] = []
    launcher = subprocess.Popen([sys.executable, "-m", "tools.cli", "run", "--only", *SUBSET],
                                env=mesh.env(), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    reader = threading.Thread(target=lambda: lines.extend(line.rstrip("\n") for line in launcher.stdout), daemon=True)
    reader.start()
    try:
        for name in SUBSET:
            mesh.wait_alive(name, timeout=60)
        status = subprocess.run([sys.executable, "-m", "tools.cli", "status", "--json"], env=mesh.env(), cwd=REPO,
                                capture_output=True, text=True, timeout=60)
        rows = {r["service"]: r for r in map(json.loads, status.stdout.splitlines())}
        assert set(SUBSET) <= set(rows)
        pids = {rows[n]["pid"] for n in SUBSET}
        assert launcher.pid not in pids and len(pids) == len(SUBSET)  # one process each, not the launcher
        t0 = time.monotonic()
        launcher.send_signal(signal.SIGINT)
        assert launcher.wait(15) == 0
        stop_s = time.monotonic() - t0
    finally:
        if launcher.poll() is None:
            launcher.kill()
    reader.join(5)
    for pid in pids:
        try:
            os.kill(pid, 0)
            raise AssertionError(f"service pid {pid} still running after the launcher stopped")
        except ProcessLookupError:
            pass
    for name in SUBSET:
        assert any(line.startswith(f"{name:<10} | ") for line in lines), f"no output prefixed by {name}"
        assert any(line.startswith("run") and f"{name} exited with code 0" in line for line in lines), "\n".join(lines)
    assert stop_s < 5


def test_run_rejects_an_unknown_service(mesh: Mesh):
    out = subprocess.run([sys.executable, "-m", "tools.cli", "run", "--only", "camera"], env=mesh.env(), cwd=REPO,
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "invalid choice" in out.stderr


def test_run_loop_plays_a_recorded_source_again(mesh: Mesh, tmp_path):
    """`omnirace run --source images:DIR --loop` hands the loop to capture: the folder plays more than once."""
    cv2 = pytest.importorskip("cv2", reason="the capture service needs OpenCV (omnirace[vision])")
    import numpy as np

    from common.bus import Bus
    from common.keys import Stream

    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{i}.png"), np.full((48, 64, 3), 60 * i, np.uint8))
    seen: list[int] = []
    again = threading.Event()
    launcher = subprocess.Popen([sys.executable, "-m", "tools.cli", "run", "--only", "capture", "--source",
                                 f"images:{tmp_path}", "--loop"], env=mesh.env(OMNIRACE_FPS="20"), cwd=REPO,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    output: list[str] = []
    reader = threading.Thread(target=lambda: output.extend(launcher.stdout), daemon=True)
    reader.start()
    try:
        with mesh.session() as s:
            bus = Bus(s, mesh.cfg)

            def on_frame(frame) -> None:
                seen.append(int(frame.color.numpy().mean()))
                if len(seen) > 3 * 2:
                    again.set()

            bus.subscribe(Stream.FRAME, on_frame)
            assert again.wait(60), "".join(output)
    finally:
        launcher.send_signal(signal.SIGINT)
        code = launcher.wait(20)
    reader.join(5)
    assert code == 0, "".join(output)
    assert sorted(set(seen)) == [0, 60, 120]  # the three images, each more than once
