"""Access control on the secure deployment: a real Zenoh router core with deploy/zenoh/acl/router-acl.json5.

The router and its clients are built from the shipped files with the certificates deploy/zenoh/make-credentials.sh
makes (tests/secure_deployment.py). What is proven: each identity's rights follow its certificate's common name:
the arbiter puts only on its own command key, the console only on its own, an identity without the right puts on
none; a real service runs normally under the rules; the secure compose override wires every service to its own
certificate and publishes nothing but the router's TLS port on loopback.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from common.autopilot import sim_args
from common.bus import find_free_port_base
from common.keys import Keys, Stream
from common.messages import Command, CommandSource, ServiceStatus, decode
from tests.secure_deployment import (
    ZENOH,
    client_config,
    compose_services,
    make_deployment,
    running_router,
    wait_matched,
)
from tests.support import ServiceProcess, service_env
from tools.status import live_services, query_status

CLIENTS = ZENOH / "acl" / "clients"
VEHICLE = "acltest"
KEYS = Keys(VEHICLE)
COMMANDS = KEYS.stream(Stream.COMMAND)  # every source's
ARBITER_KEY = KEYS.publication(Stream.COMMAND, CommandSource.ARBITER)
CONSOLE_KEY = KEYS.publication(Stream.COMMAND, CommandSource.CONSOLE)
GESTURE = KEYS.stream(Stream.GESTURE)
IDENTITIES = ("capture", "handpose", "gesture", "arbiter", "flightlink", "sim", "console", "observer")


@pytest.fixture(scope="module")
def deployment(tmp_path_factory) -> dict:
    return make_deployment(tmp_path_factory.mktemp("acl"))


@pytest.fixture
def router(deployment) -> Iterator[int]:
    with running_router(deployment) as port:
        yield port


class Inbox:
    """Payloads received on one key, with an event per awaited payload."""

    def __init__(self) -> None:
        self.got: list[bytes] = []
        self._waiting: dict[bytes, threading.Event] = {}
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        with self._lock:
            self.got.append(payload)
            ev = self._waiting.get(payload)
        if ev is not None:
            ev.set()

    def expect(self, payload: bytes) -> threading.Event:
        with self._lock:
            ev = self._waiting.setdefault(payload, threading.Event())
            if payload in self.got:
                ev.set()
        return ev


def test_shipped_client_files_present_their_own_certificate_and_hold_no_secret():
    for identity in IDENTITIES:
        conf = zenoh.Config.from_file(str(CLIENTS / f"{identity}.json5"))
        assert all(ep.startswith("tls/") for ep in json.loads(conf.get_json("connect/endpoints"))), identity
        tls = json.loads(conf.get_json("transport/link/tls"))
        assert tls["enable_mtls"] and tls["verify_name_on_connect"], identity
        assert Path(tls["connect_certificate"]).name == f"{identity}.pem", identity
        assert Path(tls["connect_private_key"]).name == f"{identity}.key", identity
        assert json.loads(conf.get_json("transport/auth/usrpwd/password")) is None, f"{identity}: a secret in git"


def test_each_commander_may_put_only_on_its_own_command_key(deployment, router):
    commands, gestures = Inbox(), Inbox()

    def client(identity: str) -> zenoh.Session:
        return zenoh.open(client_config(deployment, identity, router))

    with client("flightlink") as fl, client("observer") as obs:
        fl.declare_subscriber(COMMANDS, commands)
        obs.declare_subscriber(GESTURE, gestures)
        with client("arbiter") as arbiter, client("console") as console:
            for session, key in ((arbiter, ARBITER_KEY), (console, CONSOLE_KEY), (arbiter, CONSOLE_KEY),
                                 (console, ARBITER_KEY)):
                wait_matched(session, key)
            arbiter.put(ARBITER_KEY, b"arbiter as itself")
            console.put(CONSOLE_KEY, b"console as itself")
            assert commands.expect(b"arbiter as itself").wait(5), "the arbiter's command never arrived"
            assert commands.expect(b"console as itself").wait(5), "the console's command never arrived"

            # Each on the other's key: dropped at the router. The same session then puts on its own key: once that
            # later put has arrived, the refused one cannot merely be late.
            arbiter.put(CONSOLE_KEY, b"arbiter as the console")
            arbiter.put(ARBITER_KEY, b"arbiter after posing")
            console.put(ARBITER_KEY, b"console as the arbiter")
            console.put(CONSOLE_KEY, b"console after posing")
            assert commands.expect(b"arbiter after posing").wait(5)
            assert commands.expect(b"console after posing").wait(5)

            # identities without any command right: not even on a key named after themselves
            with client("gesture") as gesture:
                assert list(gesture.info.routers_zid()), "the gesture identity could not even connect"
                wait_matched(gesture, GESTURE)
                gesture.put(ARBITER_KEY, b"from gesture")
                gesture.put(KEYS.publication(Stream.COMMAND, "gesture"), b"gesture on its own command key")
                gesture.put(GESTURE, b"gesture after its commands")
                assert gestures.expect(b"gesture after its commands").wait(5), "the gesture identity's stream is blocked"
                arbiter.put(ARBITER_KEY, b"arbiter after gesture")
                assert commands.expect(b"arbiter after gesture").wait(5)
            with client("observer") as observer:
                assert list(observer.info.routers_zid())
                observer.put(CONSOLE_KEY, b"from observer")
                observer.put(GESTURE, b"observer's gesture")
                console.put(CONSOLE_KEY, b"console after observer")
                assert commands.expect(b"console after observer").wait(5)

    # two senders' puts may interleave: what matters is which arrived
    assert sorted(commands.got) == sorted([b"arbiter as itself", b"console as itself", b"arbiter after posing",
                                           b"console after posing", b"arbiter after gesture", b"console after observer"])
    assert b"observer's gesture" not in gestures.got  # the observer publishes nothing at all


def test_a_real_service_runs_under_the_rules(deployment, router, tmp_path: Path):
    """The arbiter as a client of the secure router: its liveliness, status and commands reach an observer."""
    config = tmp_path / "arbiter.json5"
    config.write_text(str(client_config(deployment, "arbiter", router)))
    arbiter = ServiceProcess("arbiter", ["--zenoh-config", str(config)], service_env(find_free_port_base(), VEHICLE))
    try:
        commands: list[Command] = []
        got_command = threading.Event()
        alive = threading.Event()
        with zenoh.open(client_config(deployment, "flightlink", router)) as fl, \
                zenoh.open(client_config(deployment, "observer", router)) as obs:
            def on_command(sample: zenoh.Sample) -> None:
                commands.append(decode(sample.payload.to_bytes(), Command))
                got_command.set()

            def on_alive(sample: zenoh.Sample) -> None:
                if sample.kind == zenoh.SampleKind.PUT and str(sample.key_expr) == KEYS.alive("arbiter"):
                    alive.set()

            fl.declare_subscriber(COMMANDS, on_command)
            obs.liveliness().declare_subscriber(KEYS.alive("arbiter"), on_alive, history=True)
            deadline = time.monotonic() + 60
            while not alive.wait(0.2):
                assert arbiter.proc.poll() is None, arbiter.output
                assert time.monotonic() < deadline, f"the arbiter's liveliness never seen:\n{arbiter.output}"
            assert got_command.wait(10), f"no command from the real arbiter:\n{arbiter.output}"
            assert commands[0].source is CommandSource.ARBITER
            deadline = time.monotonic() + 20  # a query can time out on a loaded machine: ask again
            while not isinstance(status := query_status(obs, KEYS, "arbiter", timeout=2), ServiceStatus):
                assert time.monotonic() < deadline, f"no status from the arbiter: {status}"
            assert status.service == "arbiter" and status.pid == arbiter.proc.pid and status.published > 0
            # what `omnirace status` lists, found by a liveliness query
            while "arbiter" not in (names := live_services(obs, KEYS, timeout=2)):
                assert time.monotonic() < deadline, f"the liveliness query lists {names}"
    finally:
        arbiter.terminate()


def test_the_secure_compose_override_gives_every_service_its_own_certificate_and_isolates_mavlink():
    for profiles in ("sim,camera", "sitl,camera", "sim,realsense"):
        services = compose_services(profiles)
        router = services["router"]
        assert router["command"] == ["-c", "/etc/zenoh/acl/router-acl.json5", "--rest-http-port", "none"]
        # only the TLS port, on loopback: no plain TCP, no REST plugin, nothing on another interface by default
        assert [(p["host_ip"], p["target"]) for p in router.get("ports", [])] == [("127.0.0.1", 7448)]
        for name, svc in services.items():
            if name in ("router", "sitl"):
                continue
            identity = name.removesuffix("-realsense")
            assert svc["environment"]["OMNIRACE_ZENOH_CONFIG"] == f"/etc/omnirace/zenoh/{identity}.json5", name
            assert svc["environment"]["OMNIRACE_CONNECT"].startswith("tls/"), name
            mounts = {v["target"]: Path(v["source"]) for v in svc["volumes"]}
            assert (mounts["/etc/omnirace/zenoh"] / f"{identity}.json5").is_file()
            # its own certificate and key and the CA's certificate: no other identity's key, not the CA's key
            tls = {t: src for t, src in mounts.items() if t.startswith("/etc/omnirace/tls/")}
            assert sorted(src.name for src in tls.values()) == sorted(["ca.pem", f"{identity}.pem", f"{identity}.key"])
        on_mavlink = {n for n, s in services.items() if "mavlink" in (s.get("networks") or {})}
        assert on_mavlink == {"flightlink"} | ({"sim"} if "sim" in profiles else {"sitl"})
        if "sitl" in services:
            assert not services["sitl"].get("ports"), "the autopilot's MAVLink port must not be published"
        assert not services["flightlink"].get("ports"), "ground-station forwarding must not be reachable from outside"
        if "sim" in services:
            address = services["sim"]["networks"]["mavlink"]["ipv4_address"]
            assert services["sim"]["command"] == ["sim", "--mavlink", f"tcp:{address}:5760", *sim_args()]
