"""The secure deployment's router built from its own files, with the secrets its own script makes.

deploy/zenoh/acl/router-acl.json5 runs as a real router core (a Python session in mode "router", the same core as
zenohd) on a free loopback port, with the certificates and passwords deploy/zenoh/make-credentials.sh makes into a
temporary directory, placed where deploy/compose.secure.yml mounts them. Clients load the shipped per-identity
client files the same way. Proven: plain TCP, a certificate of another CA and no certificate get no session, a
right client does; under the access rules the arbiter's identity cannot command as the console (its
put on the console's key is denied by the router, a console-claiming Command on its own key is refused by
flightlink), so the simulated copter stays disarmed until the console's own ARM arms it.
"""

from __future__ import annotations

import csv
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from common.autopilot import sim_args
from common.bus import Bus, BusConfig, find_free_port_base
from common.keys import Keys, Stream
from common.messages import (
    Action,
    Command,
    CommandSource,
    LinkState,
    ServiceStatus,
    Telemetry,
    decode,
    encode,
    new_header,
    new_session_id,
)
from services.flightlink.console import Console
from tests.secure_deployment import client_config, make_deployment, refused, running_router, wait_matched
from tests.support import ServiceProcess, service_env
from tools.status import query_status

VEHICLE = "securetest"
KEYS = Keys(VEHICLE)


@pytest.fixture(scope="module")
def deployment(tmp_path_factory) -> dict:
    return make_deployment(tmp_path_factory.mktemp("secure"))


@pytest.fixture
def router(deployment) -> Iterator[int]:
    with running_router(deployment) as port:
        yield port


def test_only_a_client_with_a_certificate_of_the_deployment_gets_a_session(deployment, router):
    with zenoh.open(client_config(deployment, "arbiter", router)) as arbiter:
        assert list(arbiter.info.routers_zid()), "the router did not admit its own arbiter"
    assert refused(client_config(deployment, "arbiter", router, scheme="tcp")), "plain TCP got a session"
    assert refused(client_config(deployment, "arbiter", router, certs="other")), "another CA's certificate got one"
    assert refused(client_config(deployment, "arbiter", router, certificate=False)), "no certificate got one"


def _status(session: zenoh.Session, name: str, pred, what: str, timeout: float = 30) -> ServiceStatus:
    deadline = time.monotonic() + timeout
    while True:
        st = query_status(session, KEYS, name, timeout=2)
        if isinstance(st, ServiceStatus) and pred(st):
            return st
        assert time.monotonic() < deadline, f"{what}: {st}"


def _first_armed(trajectory: Path) -> float | None:
    """The wall time of the simulated copter's first armed trajectory row, None if it never armed."""
    with trajectory.open() as f:
        rows = [r for r in csv.DictReader(f) if r["time"] and r["armed"] == "1"]
    return float(rows[0]["time"]) if rows else None


def test_the_arbiter_cannot_command_as_the_console_and_the_console_can(deployment, router, tmp_path):
    def service(identity: str, *args: str) -> ServiceProcess:
        path = tmp_path / f"{identity}.json5"
        path.write_text(str(client_config(deployment, identity, router)))
        return ServiceProcess(identity, ["--zenoh-config", str(path), *args],
                              service_env(find_free_port_base(), VEHICLE))

    mavlink = find_free_port_base(1)
    trajectory = tmp_path / "trajectory.csv"
    sim = service("sim", "--mavlink", f"tcp:127.0.0.1:{mavlink}", "--position-estimate-s", "0", "--trajectory",
                  str(trajectory), *sim_args())
    flightlink = service("flightlink", "--link", f"tcp:127.0.0.1:{mavlink}")
    try:
        with zenoh.open(client_config(deployment, "observer", router)) as obs, \
                zenoh.open(client_config(deployment, "console", router)) as console_session, \
                zenoh.open(client_config(deployment, "arbiter", router)) as impostor:
            seen: list[Telemetry] = []
            connected = threading.Event()

            def on_telemetry(sample: zenoh.Sample) -> None:
                t = decode(sample.payload.to_bytes(), Telemetry)
                seen.append(t)
                if t.link is LinkState.CONNECTED and t.has_position:
                    connected.set()

            obs.declare_subscriber(KEYS.stream(Stream.TELEMETRY), on_telemetry)
            console = Console(Bus(console_session, BusConfig(vehicle=VEHICLE)))
            deadline = time.monotonic() + 60
            while not connected.wait(0.5):
                assert flightlink.proc.poll() is None and sim.proc.poll() is None, flightlink.output + sim.output
                assert time.monotonic() < deadline, f"flightlink never connected to the sim:\n{flightlink.output[-3000:]}"
            epoch = seen[-1].control_epoch  # the vehicle's current epoch: the impostor has everything but the identity

            session = new_session_id()
            as_console = [Command(header=new_header("console", seq), source=CommandSource.CONSOLE, session=session,
                                  control_epoch=epoch, action=Action.ARM, command_id=cid)
                          for seq, cid in ((1, 7001), (2, 7002))]
            # the console's own key: the router denies the arbiter's identity any put there
            wait_matched(impostor, KEYS.publication(Stream.COMMAND, CommandSource.CONSOLE)).put(encode(as_console[0]))
            # its own key, claiming to be the console: flightlink refuses it, and counts it
            before = _status(obs, "flightlink", lambda st: True, "no status from flightlink").rejected
            wait_matched(impostor, KEYS.publication(Stream.COMMAND, CommandSource.ARBITER)).put(encode(as_console[1]))
            rejection = _status(obs, "flightlink", lambda st: st.rejected > before, "the impostor was never refused")
            assert "published on the key of 'arbiter'" in rejection.last_error, rejection.last_error
            # the first put left the same session on the same priority before the second: had the router let it
            # through, flightlink had taken it by now (its outcome and the copter's arming are checked below)
            assert _status(obs, "sim", lambda st: True, "no status from the sim").details["armed"] is False

            console.until("telemetry", lambda t: True, 10)
            console.consent()
            arm_asked = time.time()
            outcome = console.run_discrete(console.command(Action.ARM, 7003), time.monotonic() + 60)
            assert outcome is not None and outcome.ok, f"{outcome}\n{flightlink.output[-3000:]}"
            assert _status(obs, "sim", lambda st: st.details["armed"], "the console's ARM did not arm the copter")
            executed = {o.command_id for t in seen for o in t.outcomes}
        assert executed.isdisjoint({7001, 7002}), executed
    finally:
        flightlink.terminate()
        sim.terminate()  # flushes the trajectory
    first_armed = _first_armed(trajectory)
    assert first_armed is not None and first_armed >= arm_asked - 0.01, (first_armed, arm_asked)
