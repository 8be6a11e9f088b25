"""flightlink does not arm a vehicle that would fly on after flightlink's death, and `omnirace autopilot setup` is
the one command that fixes that. Real processes: the simulated ArduCopter started as ArduCopter comes (no GCS
failsafe, FS_GCS_ENABLE 0), flightlink, and the operator's `omnirace command` and `omnirace autopilot` as the user
runs them. Whether the vehicle armed is asked of the simulated copter itself (its status).
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from collections.abc import Callable

from common.messages import ServiceStatus
from tests.support import REPO, Mesh
from tools.bench.rig import query_status


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def omnirace(mesh: Mesh, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools.cli", *args], env=mesh.env(), cwd=str(REPO),
                          capture_output=True, text=True, timeout=timeout)


def status_until(mesh: Mesh, name: str, what: str, pred: Callable[[ServiceStatus], bool],
                 timeout: float = 20.0) -> ServiceStatus:
    deadline = time.monotonic() + timeout
    last = None
    with mesh.session() as s:
        while time.monotonic() < deadline:
            last = query_status(s, mesh.cfg, name)
            if last is not None and pred(last):
                return last
            time.sleep(0.1)  # polling another process's status: no event to await
    raise AssertionError(f"{name}: timed out waiting for {what}; last status {last}")


def lines(out: str) -> list[str]:
    return [ln for ln in out.splitlines() if ln.strip()]


def test_arm_is_refused_without_a_gcs_failsafe_until_autopilot_setup_sets_one(mesh: Mesh) -> None:
    link = f"tcp:127.0.0.1:{free_tcp_port()}"
    mesh.start("sim", "--mavlink", link, "--position-estimate-s", "0")  # ArduCopter's defaults: no GCS failsafe
    mesh.start("flightlink", "--link", link)
    status_until(mesh, "flightlink", "the autopilot link", lambda st: st.details.get("link") == "connected")

    arm = omnirace(mesh, "command", "arm")
    assert arm.returncode == 1, arm.stdout + arm.stderr
    out = lines(arm.stdout)
    assert len(out) == 1, out
    assert out[0].startswith(f"arm: REFUSED: arm refused: FS_GCS_ENABLE is 0 (no GCS failsafe): run "
                             f"`omnirace autopilot setup --link {link}`"), out[0]
    sim = status_until(mesh, "sim", "its status", lambda st: True)
    assert sim.details["armed"] is False and sim.details["mode"] != "GUIDED", \
        "the refused ARM reached the vehicle (armed, or put in GUIDED for it)"
    st = status_until(mesh, "flightlink", "its status", lambda st: True)
    assert st.details["gcs_failsafe"] == "none: FS_GCS_ENABLE is 0 (no GCS failsafe)"

    # the sim's TCP port takes one client: flightlink goes, the tool talks to the autopilot, flightlink comes back
    next(p for p in mesh.procs if p.name == "flightlink").terminate()
    setup = omnirace(mesh, "autopilot", "setup", "--link", link)
    assert setup.returncode == 0, setup.stdout + setup.stderr
    table = {ln.split()[0]: ln.split()[1:] for ln in lines(setup.stdout)[1:] if "->" in ln}
    assert table["FS_GCS_ENABLE"] == ["0", "->", "5", "confirmed"], setup.stdout
    assert table["FS_GCS_TIMEOUT"] == ["5", "->", "3", "confirmed"], setup.stdout
    # the fence just outside flightlink's 30 m ceiling (ArduCopter's FENCE_MARGIN is 2 m)
    assert table["FENCE_ALT_MAX"] == ["100", "->", "32", "confirmed"], setup.stdout
    assert table["FENCE_ENABLE"] == ["0", "->", "1", "confirmed"], setup.stdout

    mesh.start("flightlink", "--link", link)
    flightlink = status_until(mesh, "flightlink", "the new parameters read",
                              lambda st: (st.details.get("autopilot_params") or {}).get("FS_GCS_ENABLE") == 5.0)
    assert flightlink.details["gcs_failsafe"] == "LAND after 3 s without our heartbeat"
    arm = omnirace(mesh, "command", "arm")
    assert arm.returncode == 0, arm.stdout + arm.stderr
    status_until(mesh, "sim", "the vehicle armed", lambda st: st.details["armed"] is True, 10)


def test_setup_without_an_autopilot_fails_with_one_line(mesh: Mesh) -> None:
    link = f"tcp:127.0.0.1:{free_tcp_port()}"  # nothing listens there
    setup = omnirace(mesh, "autopilot", "setup", "--link", link, "--heartbeat-timeout", "1")
    assert setup.returncode == 1
    assert lines(setup.stdout) == [f"autopilot: no heartbeat from {link} within 1 s"]


def test_allow_no_gcs_failsafe_arms_anyway_and_says_so_at_start(mesh: Mesh) -> None:
    link = f"tcp:127.0.0.1:{free_tcp_port()}"
    mesh.start("sim", "--mavlink", link, "--position-estimate-s", "0")  # no GCS failsafe
    fl = mesh.start("flightlink", "--link", link, "--allow-no-gcs-failsafe")
    fl.wait_line("--allow-no-gcs-failsafe: arming even without the autopilot's GCS failsafe", 10)
    status_until(mesh, "flightlink", "the autopilot link", lambda st: st.details.get("link") == "connected")
    arm = omnirace(mesh, "command", "arm")
    assert arm.returncode == 0, arm.stdout + arm.stderr
    status_until(mesh, "sim", "the vehicle armed", lambda st: st.details["armed"] is True, 10)
