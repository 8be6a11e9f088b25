"""The embedded mesh admits only the operator's own processes: every session authenticates with the user's secret.

The attack measured before: a plain Zenoh peer with no credentials, connected to the mesh's loopback ports,
published a console Command and the vehicle armed 0.15 s later. Here such a peer, and one of our own processes
pointed at another secret, get no link at all: they see nothing and move nothing (the simulated copter's own
trajectory says so), while the operator's console, holding the secret, still arms.
"""

from __future__ import annotations

import csv
import json
import os
import random
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from common import autopilot
from common.bus import Bus, BusConfig, zenoh_config
from common.config import ConfigError, from_namespace
from common.messages import (
    Action,
    Command,
    CommandSource,
    LinkState,
    MessageError,
    decode,
    encode,
    new_header,
    new_session_id,
)
from services.flightlink.console import Console
from tests.support import REPO, Mesh, ServiceProcess

LISTEN_S = 2.0  # how long an intruder listens and keeps trying: the old mesh armed the copter within 0.15 s


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_vehicle(mesh: Mesh, trajectory: Path) -> ServiceProcess:
    """The simulated copter (its trajectory written to `trajectory`) and flightlink on it; returns the sim."""
    mavlink = f"tcp:127.0.0.1:{free_tcp_port()}"
    sim = mesh.start("sim", "--mavlink", mavlink, "--position-estimate-s", "0", "--trajectory", str(trajectory),
                     *autopilot.sim_args())
    mesh.start("flightlink", "--link", mavlink, "--link-timeout", "1.0")
    return sim


def armed_rows(sim: ServiceProcess, trajectory: Path) -> tuple[int, list[float]]:
    """Stop the sim (its trajectory is complete once it has closed) and return (rows, wall times it was armed)."""
    assert sim.terminate() == 0, sim.output
    with trajectory.open(newline="") as f:
        rows = list(csv.DictReader(f))
    return len(rows), [float(r["time"]) for r in rows if r["armed"] == "1"]


class Operator:
    """The test's own console, on an authenticated session: it sees Telemetry, so it knows the control epoch."""

    def __init__(self, session: zenoh.Session, cfg: BusConfig):
        self.console = Console(Bus(session, cfg))

    def epoch(self, timeout: float = 30.0) -> int:
        t = self.console.until("flightlink linked to the sim", lambda t: t.link is LinkState.CONNECTED, timeout)
        assert t.control_epoch != 0
        return t.control_epoch

    @property
    def command_key(self) -> str:
        return self.console.pub.key


class Intruder:
    """Someone else's session: listens to everything and puts well-formed, fresh ARM Commands, as the console would."""

    def __init__(self, session: zenoh.Session, command_key: str, epoch: int):
        self.samples: list[str] = []
        self._lock = threading.Lock()
        self.key = command_key
        self.epoch = epoch
        self.sender = new_session_id()
        self.seq = 0
        session.declare_subscriber("omnirace/**", self._on_sample)
        self.pub = session.declare_publisher(command_key)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if str(sample.key_expr) == self.key:
            try:
                if decode(sample.payload.to_bytes(), Command).session == self.sender:
                    return  # its own put, delivered to its own subscriber
            except MessageError:
                pass
        with self._lock:
            self.samples.append(str(sample.key_expr))

    def attack(self, duration: float) -> None:
        """ARM at 20 Hz for `duration`: each one a fresh header, a rising seq, the vehicle's current epoch."""
        cid = random.randrange(1, 2**31)
        end = time.monotonic() + duration
        while time.monotonic() < end:
            self.seq += 1
            cmd = Command(header=new_header(CommandSource.CONSOLE.value, self.seq), source=CommandSource.CONSOLE,
                          session=self.sender, control_epoch=self.epoch, action=Action.ARM, command_id=cid)
            self.pub.put(encode(cmd))
            time.sleep(0.05)  # the send rate of a console, not a synchronisation

    def heard(self) -> list[str]:
        with self._lock:
            return list(self.samples)


def plain_peer_config(mesh: Mesh) -> zenoh.Config:
    """What the measured attack used: a default Zenoh peer pointed at the mesh's loopback ports, no credentials."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(mesh.cfg.mesh_endpoints()))
    return conf


def other_secret(tmp_path: Path, user: str) -> Path:
    """Another user's secret (random, private): the right shape, the wrong value."""
    path = tmp_path / user / "mesh-secret"
    path.parent.mkdir(mode=0o700)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(os.urandom(32).hex() + "\n")
    return path


def test_a_peer_without_credentials_sees_nothing_and_cannot_arm(mesh: Mesh, tmp_path: Path) -> None:
    trajectory = tmp_path / "trajectory.csv"
    sim = start_vehicle(mesh, trajectory)
    with mesh.session() as own:
        operator = Operator(own, mesh.cfg)
        epoch = operator.epoch()  # what the intruder could not see, handed to it as if it had learnt it otherwise
        with zenoh.open(plain_peer_config(mesh)) as s:
            intruder = Intruder(s, operator.command_key, epoch)
            t0 = time.time()
            intruder.attack(LISTEN_S)
            heard = intruder.heard()
            linked = list(s.info.peers_zid())
        # the mesh itself kept working meanwhile: the operator still hears flightlink
        operator.console.until("telemetry after the attack", lambda t: t.header.capture_time > t0 + LISTEN_S, 5)
    rows, armed = armed_rows(sim, trajectory)
    assert not heard, f"a peer without credentials received {len(heard)} samples, e.g. {heard[:3]}"
    assert not linked, f"a peer without credentials got links to {linked}"
    assert rows > 0 and not armed, f"the copter armed at {armed[:1]} on an unauthenticated Command"


def test_a_process_with_another_secret_is_refused_and_the_operators_console_still_arms(mesh: Mesh, tmp_path: Path) -> None:
    trajectory = tmp_path / "trajectory.csv"
    sim = start_vehicle(mesh, trajectory)
    # two other users (else the spy would hear the intruding session: they would share a secret, a mesh of their own)
    wrong_env = mesh.env(OMNIRACE_SECRET_FILE=str(other_secret(tmp_path, "other-user")))
    spy_env = mesh.env(OMNIRACE_SECRET_FILE=str(other_secret(tmp_path, "third-user")))
    # one of our own configurations, loaded the way every process loads it, only with another user's secret
    wrong_cfg = from_namespace(BusConfig, None, {k: v for k, v in wrong_env.items() if k.startswith("OMNIRACE_")})
    with mesh.session() as own:
        operator = Operator(own, mesh.cfg)
        epoch = operator.epoch()
        spy = subprocess.Popen([sys.executable, "-m", "tools.cli", "spy", "**", "--timeout", str(LISTEN_S)],
                               env=spy_env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        with zenoh.open(zenoh_config(wrong_cfg, None)) as s:
            intruder = Intruder(s, operator.command_key, epoch)
            intruder.attack(LISTEN_S)
            heard = intruder.heard()
            linked = list(s.info.peers_zid())
        spied, spy_err = spy.communicate(timeout=30)
        wrong_console = subprocess.run([sys.executable, "-m", "tools.cli", "command", "arm", "--timeout", "3"],
                                       env=wrong_env, cwd=REPO, capture_output=True, text=True, timeout=60)
        t_right = time.time()
        right_console = subprocess.run([sys.executable, "-m", "tools.cli", "command", "arm", "--timeout", "15"],
                                       env=mesh.env(), cwd=REPO, capture_output=True, text=True, timeout=60)
        operator.console.until("the copter armed", lambda t: t.armed, 10)
    rows, armed = armed_rows(sim, trajectory)
    assert not heard and not linked, f"another secret's session heard {len(heard)} samples, linked to {linked}"
    assert spied == "", f"`omnirace spy` with another secret printed: {spied[:300]!r} {spy_err[-300:]}"
    assert wrong_console.returncode == 3 and "no telemetry" in wrong_console.stdout, wrong_console
    assert right_console.returncode == 0 and "armed" in right_console.stdout, right_console
    assert rows > 0 and armed, "the operator's console did not arm the copter"
    assert min(armed) >= t_right, f"the copter armed at {min(armed):.2f}, before the operator's console ({t_right:.2f})"


# ---------------------------------------------------------------------------------------------------------
# the secret file itself


def test_the_secret_is_created_private_on_first_use_and_never_overwritten(tmp_path: Path, monkeypatch) -> None:
    from common import credentials

    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "cfg"))
    first = credentials.ensure_secret()
    path = tmp_path / "cfg" / "omnirace" / "mesh-secret"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert len(first) == 64 and int(first, 16) >= 0
    assert credentials.ensure_secret() == first
    assert credentials.create_private(path, "replaced") is False and path.read_text().strip() == first


def test_processes_racing_to_create_the_secret_all_get_the_winners(tmp_path: Path) -> None:
    path = tmp_path / "race" / "mesh-secret"
    code = ("import sys, time; from pathlib import Path; from common.credentials import ensure_secret; "
            "t = float(sys.argv[2]); time.sleep(max(0.0, t - time.time())); print(ensure_secret(Path(sys.argv[1])))")
    start = time.time() + 1.0  # every process past its imports, then all at once
    procs = [subprocess.Popen([sys.executable, "-c", code, str(path), str(start)], cwd=REPO, stdout=subprocess.PIPE,
                              text=True) for _ in range(6)]
    outs = [p.communicate(timeout=30)[0].strip() for p in procs]
    assert all(p.returncode == 0 for p in procs)
    assert len(set(outs)) == 1 and outs[0] == path.read_text().strip()
    assert sorted(p.name for p in path.parent.iterdir()) == ["mesh-secret"]  # no temporary file left behind


def test_a_secret_other_users_can_read_is_refused_in_one_line(tmp_path: Path) -> None:
    from common import credentials

    path = tmp_path / "mesh-secret"
    credentials.create_private(path, "abc\n")
    path.chmod(0o640)
    with pytest.raises(credentials.CredentialsError) as e:
        credentials.read_private(path)
    assert str(path) in str(e.value) and f"chmod 600 {path}" in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ConfigError, match=r"--secret-file.*chmod 600"):
        from_namespace(BusConfig, None, {"OMNIRACE_SECRET_FILE": str(path)})
    with pytest.raises(credentials.CredentialsError, match="no such file"):
        credentials.read_private(tmp_path / "missing")


def test_every_embedded_session_authenticates_and_a_peer_checks_who_links_to_it(tmp_path: Path) -> None:
    from common import credentials

    secret_file = tmp_path / "s" / "mesh-secret"
    cfg = BusConfig(vehicle="t", port_base=20000, secret_file=secret_file, user="pilot1")
    peer = json.loads(zenoh_config(cfg, "arbiter").get_json("transport/auth/usrpwd"))
    secret = secret_file.read_text().strip()
    assert peer["user"] == "pilot1" and peer["password"] == secret
    dictionary = Path(peer["dictionary_file"])
    assert dictionary.parent == secret_file.parent and stat.S_IMODE(dictionary.stat().st_mode) == 0o600
    assert dictionary.read_text() == f"pilot1:{secret}\n"
    client = json.loads(zenoh_config(BusConfig(connect=("tcp/10.1.2.3:7447",), secret_file=secret_file),
                                     None).get_json("transport/auth/usrpwd"))
    assert client["user"] == "omnirace" and client["password"] == secret
    assert client.get("dictionary_file") is None  # a client accepts no links: the router holds the dictionary
    # a stale dictionary (the secret was replaced by hand) is brought back in step at the next start
    dictionary.write_text("pilot1:old\n")
    zenoh_config(cfg, None)
    assert dictionary.read_text() == f"pilot1:{secret}\n" and credentials.read_private(dictionary)
