"""The command line as a new user meets it: each mistake or missing piece gives one line and a non-zero exit,
never a traceback, a hang or a silent success.

Real processes throughout: `omnirace` run as a user runs it, real Zenoh sessions (a real router for the refused
credentials), real listeners holding the ports.
"""

from __future__ import annotations

import importlib.metadata
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from common.bus import NODE_SLOTS, Bus, find_free_port_base
from common.keys import Stream
from common.messages import LinkState, Telemetry
from tests.support import REPO, Mesh

OMNIRACE = [sys.executable, "-m", "tools.cli"]
# a core-only installation, as far as the commands can tell: importing these fails as it does without the extras
HIDE_EXTRAS = """
import sys
HIDDEN = {hidden!r}
class Hide:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in HIDDEN:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
        return None
sys.meta_path.insert(0, Hide())
from tools.cli import main
sys.exit(main(sys.argv[1:]))
"""


def omnirace(*args: str, env: dict[str, str] | None = None, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([*OMNIRACE, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)


def lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip()]


def down_router() -> str:
    """An endpoint where nothing listens (a free port, not taken again while the test runs)."""
    return f"tcp/127.0.0.1:{find_free_port_base(1)}"


# --- omnirace run: what it needs is checked before anything starts


def test_run_next_to_a_running_mesh_says_so_in_one_line_and_starts_nothing(mesh: Mesh):
    mesh.start("arbiter")  # as another `omnirace run` holds its services' ports
    t0 = time.monotonic()
    out = omnirace("run", "--only", "gesture", "arbiter", env=mesh.env(), timeout=60)
    assert out.returncode == 1, out.stdout + out.stderr
    err = lines(out.stderr)
    assert len(err) == 1 and err[0].startswith("omnirace run: not started: the mesh's ports ")
    assert f"{mesh.port_base + NODE_SLOTS.index('arbiter')} (arbiter)" in err[0] and "another `omnirace run`" in err[0], err
    assert "Traceback" not in out.stdout + out.stderr and "gesture    |" not in out.stdout
    assert time.monotonic() - t0 < 20  # no service was started and waited for


def test_run_with_the_simulators_port_taken_says_so_in_one_line(mesh: Mesh):
    with socket.socket() as stranger:
        stranger.bind(("127.0.0.1", 0))
        stranger.listen()
        port = stranger.getsockname()[1]
        out = omnirace("run", "--only", "sim", "flightlink", "--sim-port", str(port), env=mesh.env())
    assert out.returncode == 1, out.stdout + out.stderr
    err = lines(out.stderr)
    assert err == [f"omnirace run: not started: port {port} (the simulator's MAVLink) is in use: another "
                   f"simulator or SITL? (--sim-port 0 picks a free one; --link tcp:127.0.0.1:{port} flies what "
                   "is there)"]
    assert "sim        |" not in out.stdout


def test_run_with_the_dashboards_port_taken_says_so_in_one_line(mesh: Mesh):
    pytest.importorskip("aiohttp", reason="the dashboard's web server needs aiohttp (omnirace[dashboard])")
    with socket.socket() as stranger:
        stranger.bind(("127.0.0.1", 0))
        stranger.listen()
        port = stranger.getsockname()[1]
        out = omnirace("run", "--only", "arbiter", "dashboard", "--dashboard-port", str(port), env=mesh.env())
    assert out.returncode == 1, out.stdout + out.stderr
    assert lines(out.stderr) == [f"omnirace run: not started: port {port} on 127.0.0.1 (the dashboard's web page) "
                                 "is in use, or 127.0.0.1 is not this machine's: another dashboard? "
                                 "(--dashboard-port moves it; 0 = any free port)"]


def test_run_flies_its_own_simulator_never_what_holds_5760(mesh: Mesh):
    """The usual SITL port held by a stranger: flightlink links to the run's own simulator (the sim's heartbeat
    reaches Telemetry), and the stranger is never connected to."""
    stranger = socket.socket()
    try:
        stranger.bind(("127.0.0.1", 5760))
    except OSError:
        stranger.close()
        pytest.skip("port 5760 is in use on this machine (a SITL?): cannot play the stranger on it")
    stranger.listen()
    stranger.setblocking(False)
    launcher = subprocess.Popen([*OMNIRACE, "run", "--only", "sim", "flightlink"], cwd=REPO, env=mesh.env(),
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    output: list[str] = []
    reader = threading.Thread(target=lambda: output.extend(launcher.stdout), daemon=True)
    reader.start()
    connected = threading.Event()
    try:
        with mesh.session() as s:
            bus = Bus(s, mesh.cfg)

            def on_telemetry(t: Telemetry) -> None:
                if t.link is LinkState.CONNECTED:
                    connected.set()

            bus.subscribe(Stream.TELEMETRY, on_telemetry)
            assert connected.wait(60), "".join(output)
        with pytest.raises(BlockingIOError):
            stranger.accept()  # nobody came to the stranger
    finally:
        launcher.send_signal(signal.SIGINT)
        code = launcher.wait(20)
        stranger.close()
    reader.join(5)
    assert code == 0, "".join(output)


def test_run_stops_when_a_service_fails_at_start_and_exits_with_its_reason(mesh: Mesh, tmp_path: Path):
    pytest.importorskip("cv2", reason="the capture service needs OpenCV (omnirace[vision])")
    missing = tmp_path / "missing.mp4"
    out = omnirace("run", "--only", "arbiter", "capture", "--source", f"video:{missing}", env=mesh.env(),
                   timeout=90)
    assert out.returncode == 1, out.stdout + out.stderr
    assert lines(out.stderr) == [f"omnirace run: capture failed (exit 1): video {missing}: no such file"]
    # the others were stopped, by the launcher (their own exit code 0), not left running
    assert "run        | arbiter exited with code 0" in out.stdout, out.stdout


def test_run_connect_to_a_router_that_is_down_says_so_and_starts_nothing(mesh: Mesh):
    endpoint = down_router()
    t0 = time.monotonic()
    out = omnirace("run", "--connect", endpoint, "--connect-timeout", "2", env=mesh.env())
    assert out.returncode == 1, out.stdout + out.stderr
    assert time.monotonic() - t0 < 20
    err = lines(out.stderr)
    assert err[-1] == (f"omnirace run: not started: no router at {endpoint} within 2 s: none listening there, or "
                       f"it refused the credentials of user omnirace"), err
    assert err[:-1] == [f"waiting up to 2 s for the router at {endpoint} (as user omnirace)"]
    assert "|" not in out.stdout  # no service said anything: none was started


# --- the tools with --connect: a connect timeout, the --timeout given, Ctrl-C


@pytest.mark.parametrize("args, code, stream", [
    (["status", "--timeout", "2"], 1, "stderr"),
    (["spy", "--timeout", "2"], 1, "stderr"),
    (["record", "--out", "{tmp}/r.mcap", "--duration", "2"], 1, "stderr"),
    (["command", "hover", "--timeout", "2"], 3, "stdout"),
])
def test_tools_give_up_on_a_router_that_is_down_within_their_timeout(args, code, stream, mesh: Mesh, tmp_path):
    endpoint = down_router()
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    t0 = time.monotonic()
    out = omnirace(*args, "--connect", endpoint, env=mesh.env(), timeout=30)
    took = time.monotonic() - t0
    assert out.returncode == code, out.stdout + out.stderr
    said = lines(getattr(out, stream))
    assert said[-1].endswith(f"no router at {endpoint} within 2 s: none listening there, or it refused the "
                             "credentials of user omnirace" + ("; nothing recorded" if args[0] == "record" else ""))
    assert f"waiting up to 2 s for the router at {endpoint} (as user omnirace)" in out.stderr
    assert "Traceback" not in out.stdout + out.stderr
    assert took < 12, took  # 2 s and the interpreter's start, not Zenoh's forever
    assert not (tmp_path / "r.mcap").exists()  # an empty recording would look like a quiet bus


def test_a_router_refusing_the_credentials_is_said_in_one_line(mesh: Mesh, tmp_path: Path):
    port = find_free_port_base(1)
    router = subprocess.Popen([*OMNIRACE, "router", "--listen", f"tcp/127.0.0.1:{port}"], cwd=REPO,
                              env=mesh.env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        for line in router.stdout:
            if "listening on" in line:
                break
        ok = omnirace("status", "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "5", env=mesh.env())
        assert ok.returncode == 0 and "no live services" in ok.stdout, ok.stdout + ok.stderr
        wrong = tmp_path / "wrong-secret"
        wrong.write_text("notthemeshsecret\n")
        wrong.chmod(0o600)
        out = omnirace("status", "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "2", "--secret-file",
                       str(wrong), env=mesh.env())
    finally:
        router.send_signal(signal.SIGTERM)
        router.wait(10)
    assert out.returncode == 1, out.stdout + out.stderr
    assert lines(out.stderr)[-1] == (f"omnirace status: no router at tcp/127.0.0.1:{port} within 2 s: none "
                                     "listening there, or it refused the credentials of user omnirace")


def test_ctrl_c_ends_the_wait_for_a_router_at_once(mesh: Mesh):
    proc = subprocess.Popen([*OMNIRACE, "spy", "--connect", down_router()], cwd=REPO, env=mesh.env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    said: list[str] = []
    first = threading.Thread(target=lambda: said.append(proc.stderr.readline()), daemon=True)
    first.start()
    try:
        first.join(10)  # a tool that waits silently would keep this thread reading
        assert said and "waiting up to 10 s for the router" in said[0], said
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        proc.wait(5)
        assert time.monotonic() - t0 < 3
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "Traceback" not in proc.stderr.read()


# --- one line instead of a traceback


def test_replay_of_a_file_that_is_not_a_recording():
    out = omnirace("replay", "README.md")
    assert out.returncode == 1
    assert lines(out.stderr) == ["omnirace replay: README.md: not an MCAP recording"]


def test_hand_detect_with_a_file_that_is_not_a_model():
    pytest.importorskip("mediapipe", reason="hand detect needs MediaPipe (omnirace[vision])")
    out = omnirace("hand", "detect", "--hand-model", "README.md", "README.md")
    assert out.returncode == 1
    assert lines(out.stderr) == ["omnirace hand detect: README.md: not a hand landmarker model (Unable to open "
                                 "zip archive.)"]


@pytest.mark.parametrize("args, what, extra", [
    (["capture", "--source", "synthetic"], "OpenCV", "vision"),
    (["handpose"], "OpenCV", "vision"),
    (["hand", "detect", "README.md"], "OpenCV", "vision"),
    (["bench", "handpose"], "OpenCV", "vision"),
    (["demo", "--out", "{tmp}/report"], "matplotlib", "report"),
])
def test_a_command_of_a_missing_extra_says_what_to_install(args, what, extra, tmp_path):
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    hide = HIDE_EXTRAS.format(hidden=("cv2", "matplotlib", "mediapipe"))
    out = subprocess.run([sys.executable, "-c", hide, *args], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stdout + out.stderr
    err = lines(out.stderr)
    assert len(err) == 1 and "Traceback" not in out.stderr, out.stderr
    assert f"needs {what}" in err[0] and f"pip install 'omnirace[{extra}]'" in err[0]
    assert f"pip install -e '.[{extra}]'" in err[0]
    assert not (tmp_path / "report").exists()  # the demo said it before flying


def test_a_service_failing_at_start_says_why_once(mesh: Mesh, tmp_path: Path):
    pytest.importorskip("cv2", reason="the capture service needs OpenCV (omnirace[vision])")
    missing = tmp_path / "missing.mp4"
    out = omnirace("capture", "--source", f"video:{missing}", env=mesh.env())
    assert out.returncode == 1
    assert out.stderr.count("no such file") == 1, out.stderr


def test_a_service_whose_mesh_port_is_taken_says_so_in_one_line(mesh: Mesh):
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", mesh.port_base + NODE_SLOTS.index("arbiter")))
        holder.listen()
        out = omnirace("arbiter", env=mesh.env())
    assert out.returncode == 1
    assert "Traceback" not in out.stderr
    said = [line for line in lines(out.stderr) if "ERROR" in line]
    assert len(said) == 1 and "cannot join the bus" in said[0] and "Address already in use" in said[0], out.stderr


# --- names and versions


def test_version():
    out = omnirace("--version")
    assert out.returncode == 0
    assert out.stdout == f"omnirace {importlib.metadata.version('omnirace')}\n"


def test_spy_and_record_take_both_names_of_their_time_limit(mesh: Mesh, tmp_path: Path):
    for args in (["spy", "--duration", "1"], ["spy", "--timeout", "1"]):
        t0 = time.monotonic()
        out = omnirace(*args, env=mesh.env())
        assert out.returncode == 0 and 1 <= time.monotonic() - t0 < 15, (args, out.stderr)
    for flag in ("--duration", "--timeout"):
        path = tmp_path / f"{flag[2:]}.mcap"
        out = omnirace("record", "--out", str(path), flag, "1", env=mesh.env())
        assert out.returncode == 0, out.stderr
        assert lines(out.stderr)[-1] == f"recorded 0 messages to {path}" and path.stat().st_size > 0
    for tool in ("spy", "record"):
        assert "--duration" in omnirace(tool, "--help").stdout and "--timeout" in omnirace(tool, "--help").stdout


def test_native_library_lines_stay_out_of_the_handpose_log(mesh: Mesh, hand_model: Path, shared: Path):
    """MediaPipe Tasks prints absl and TFLite lines of its own at its first frames; the service's output is its
    log only (an error line of the library would still come through)."""
    video = shared / "videos" / "samples_hand_landmarker_test_video.mp4"
    if not video.is_file():
        pytest.skip(f"no test video at {video}")
    hp = mesh.start("handpose", "--model-backend", "tasks", "--hand-model", str(hand_model))
    got = threading.Event()
    with mesh.session() as s:
        bus = Bus(s, mesh.cfg)
        bus.subscribe(Stream.HAND, lambda h: got.set() if h.detected else None)
        capture = mesh.start("capture", "--source", f"video:{video}", "--loop")
        assert got.wait(60), hp.output
    capture.terminate()
    hp.terminate()
    # until it stops: a frame still in its handler when the service closes is another matter
    running = hp.lines[:next(i for i, line in enumerate(hp.lines) if "omnirace.handpose: stopping" in line)]
    assert any("running on omnirace/" in line for line in running)
    stray = [line for line in running if " omnirace." not in line]
    assert stray == [], "\n".join(hp.lines)


def test_tool_timeouts_are_checked(mesh: Mesh):
    out = omnirace("status", "--timeout", "0", env=mesh.env())
    assert out.returncode == 2 and lines(out.stderr) == ["omnirace status: bad config: --timeout 0.0 must be "
                                                         "positive"]
    out = omnirace("command", "hover", "--timeout", "0", env=mesh.env())
    assert out.returncode == 2 and lines(out.stderr) == ["omnirace command: --timeout must be > 0"]

