"""What the e2e bench, the soak and the fault tests share to fly the simulated copter through the real services.

- `Operator`: the operator's right hand as `Hand` messages (the gesture package's parametric hand, via the
  virtual pilot's `HandSynth`), published at 30 fps from its own thread, so the real gesture service sees the
  shape of each gesture and the arbiter its palm pose.
- `Watch`: the latest Telemetry and Command with their history, and waits on a condition the subscribers signal.
- `MavlinkTap`: a TCP relay between flightlink and the sim that time-stamps every velocity set-point on the wire,
  the one place where "the autopilot got it" can be observed from outside both processes.
- `arm_and_take_off`, `enter_control`: the grammar's sequences, shown by the operator.
"""

from __future__ import annotations

import contextlib
import math
import select
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # MAVLink 2 by name: MAVLINK20 is mavutil's only

from common.bus import Bus, find_free_port_base
from common.keys import Stream
from common.messages import (
    Action,
    Command,
    GestureLabel,
    Handedness,
    LinkState,
    Telemetry,
)
from services.arbiter.control import ControlMapping
from services.gesture.handmodel import Shape
from services.pilot.core import REST, HandSynth, PoseChange

G = GestureLabel
HOLD_S = 0.75  # longer than the grammar's hold (0.4 s) with a margin for a loaded machine


def practised_synth(log: Callable[[str], None] | None = None) -> HandSynth:
    """A `HandSynth` that shows each gesture the way the installed classifier recognises best (like the pilot)."""
    from services.gesture.core import Classifier

    synth = HandSynth()
    clf = Classifier.load()

    def score(px, hand: Handedness, label: GestureLabel) -> float:
        return float(clf.predict(px, hand).probabilities.get(label, 0.0))

    conf = synth.calibrate(score, [G.OKAY, G.THUMBS_UP, G.ONE, G.TWO, G.ROCK, G.FIVE], mapping=ControlMapping())
    if log is not None:
        log("operator practised: " + ", ".join(f"{k}={v:.2f}" for k, v in conf.items()))
    return synth


class Operator:
    """Publishes what the operator's hand does now at `fps`; `shape` None is no hand in view."""

    def __init__(self, bus: Bus, synth: HandSynth | None = None, fps: float = 30.0):
        self.pub = bus.publisher(Stream.HAND)
        self.synth = synth or practised_synth()
        self.period = 1.0 / fps
        self.shape: Shape | None = REST
        self.change: PoseChange | None = None  # None: the shape in its display pose; else the flying pose
        self.paused = threading.Event()
        self.published = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="operator", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        seq = 0
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += self.period
            if not self.paused.is_set():
                seq += 1
                self.pub.put(self.synth.hand(seq, self.shape, self.change))
                self.published += 1
            delay = next_t - time.monotonic()
            if delay < -self.period:
                next_t = time.monotonic()  # fell behind (a loaded machine): do not burst
            elif self._stop.wait(max(0.0, delay)):
                return

    def show(self, shape: Shape | None, seconds: float = 0.0, change: PoseChange | None = None) -> None:
        """Show `shape` (in the flying pose `change` if given) and hold it `seconds`: the scripted input."""
        self.shape, self.change = shape, change
        if seconds > 0:
            time.sleep(seconds)

    def fly(self, pitch_deg: float = 0.0, roll_deg: float = 0.0, yaw_deg: float = 0.0, depth_m: float = 0.0) -> None:
        """Show five tilted from the neutral pose (CONTROL flying)."""
        self.show(G.FIVE, change=PoseChange(math.radians(roll_deg), math.radians(pitch_deg), math.radians(yaw_deg),
                                            depth_m))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)


@dataclass
class Stamped:
    t: float  # wall-clock time it arrived here
    msg: object


class Watch:
    """The latest Telemetry and Command and their history; `until` waits on the subscribers' condition."""

    def __init__(self, bus: Bus):
        self.cond = threading.Condition()
        self.tele: Telemetry | None = None
        self.cmd: Command | None = None
        self.teles: list[Stamped] = []
        self.cmds: list[Stamped] = []
        bus.subscribe(Stream.TELEMETRY, self._on_tele, name="watch-telemetry")
        bus.subscribe(Stream.COMMAND, self._on_cmd, name="watch-command")

    def _on_tele(self, t: Telemetry) -> None:
        with self.cond:
            self.tele = t
            self.teles.append(Stamped(time.time(), t))
            self.cond.notify_all()

    def _on_cmd(self, c: Command) -> None:
        with self.cond:
            self.cmd = c
            self.cmds.append(Stamped(time.time(), c))
            self.cond.notify_all()

    def until(self, what: str, pred: Callable[[Telemetry | None, Command | None], bool], timeout: float) -> float:
        """Wait until `pred(telemetry, command)` holds; returns the wall time it did; AssertionError on timeout."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while not pred(self.tele, self.cmd):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}; "
                                         f"telemetry {brief_telemetry(self.tele)}; command {brief_command(self.cmd)}")
                self.cond.wait(left)
            return time.time()

    def commands_since(self, t: float) -> list[Command]:
        with self.cond:
            return [s.msg for s in self.cmds if s.t >= t]  # type: ignore[misc]

    def telemetry_since(self, t: float) -> list[Stamped]:
        with self.cond:
            return [s for s in self.teles if s.t >= t]


def brief_telemetry(t: Telemetry | None) -> str:
    if t is None:
        return "none"
    v = horizontal_speed(t)
    return (f"{t.link.value} armed={t.armed} mode={t.mode} airborne={t.airborne} alt={-t.position_ned[2]:.2f} "
            f"speed={v:.2f} following={t.following!r} outcomes={[(o.action.value, o.ok, o.message) for o in t.outcomes[-2:]]}")


def brief_command(c: Command | None) -> str:
    if c is None:
        return "none"
    sp = c.setpoint
    return (f"{c.state} {c.action.value} sp=({sp.forward:.2f},{sp.right:.2f},{sp.down:.2f},{sp.yaw_rate:.2f}) "
            f"note={c.note!r}")


def horizontal_speed(t: Telemetry) -> float:
    return math.hypot(t.velocity_ned[0], t.velocity_ned[1])


def forward_speed(t: Telemetry) -> float:
    vn, ve, _ = t.velocity_ned
    yaw = t.attitude[2]
    return vn * math.cos(yaw) + ve * math.sin(yaw)


def link_ready(t: Telemetry | None, _c: Command | None) -> bool:
    return t is not None and t.link is LinkState.CONNECTED and t.has_position


# ---------------------------------------------------------------------------------------------------------
# The grammar's sequences


def perform(op: Operator, watch: Watch, first: Shape, second: Shape, what: str,
            pred: Callable[[Telemetry | None, Command | None], bool], timeout: float = 6.0,
            margin_s: float = 0.0) -> float:
    """Show `first` then `second` (a two-gesture sequence) until `pred`, `second` for `margin_s` more; then rest.

    Returns when `pred` held. A closed-loop operator lets go as soon as the system responds, so its recorded
    `second` is held just long enough; `margin_s` gives an open-loop replay of the recording room for a
    slower machine.
    """
    op.show(REST, 0.3)
    op.show(first, HOLD_S)
    op.show(second)
    t = watch.until(what, pred, timeout)
    if margin_s > 0:
        time.sleep(margin_s)
    op.show(REST, 1.2)  # past the grammar's cool-down
    return t


def arm_and_take_off(op: Operator, watch: Watch, height: float = 1.0, margin_s: float = 0.0) -> None:
    """okay -> thumbs_up arms; okay -> one takes off; returns once airborne near `height` (`margin_s`: see
    `perform`)."""
    watch.until("the autopilot link and a position estimate", link_ready, 30)
    watch.until("the arbiter commanding", lambda t, c: c is not None, 10)
    perform(op, watch, G.OKAY, G.THUMBS_UP, "armed", lambda t, c: t is not None and t.armed, 10, margin_s)
    perform(op, watch, G.OKAY, G.ONE, "take-off sent", lambda t, c: c is not None and c.action is Action.TAKEOFF,
            margin_s=margin_s)
    watch.until("airborne at the take-off height",
                lambda t, c: t is not None and t.airborne and -t.position_ned[2] > 0.85 * height
                and c is not None and c.state == "FLYING", 30)


def enter_control(op: Operator, watch: Watch, show_five: bool = True, margin_s: float = 0.0) -> None:
    """rock -> thumbs_up enters CONTROL; then five held level becomes the neutral pose (`margin_s`: see
    `perform`)."""
    perform(op, watch, G.ROCK, G.THUMBS_UP, "CONTROL", lambda t, c: c is not None and c.state == "CONTROL",
            margin_s=margin_s)
    if show_five:
        op.fly()
        watch.until("flying (neutral) in CONTROL", lambda t, c: c is not None and c.state == "CONTROL"
                    and c.note.startswith("flying"), 3)


# ---------------------------------------------------------------------------------------------------------
# The MAVLink tap


@dataclass(frozen=True)
class SetpointWrite:
    t: float  # wall time the bytes reached the tap (the kernel's receive stamp)
    connection: int  # 1 for the first flightlink session, 2 after a reconnection, ...
    forward: float
    right: float
    down: float
    yaw_rate: float

    def is_zero(self) -> bool:
        return self.forward == 0.0 and self.right == 0.0 and self.down == 0.0 and self.yaw_rate == 0.0


def free_port(avoid: range = range(0)) -> int:
    """A free loopback port outside the ephemeral range and outside `avoid` (a mesh whose services have not
    bound their ports yet: a round of the e2e bench once failed with a service's port taken by the sim)."""
    while True:
        port = find_free_port_base(1)
        if port not in avoid:
            return port


SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux; Python's socket module does not name it
_TIMESPEC = struct.Struct("@qq")


def stamp_arrivals(sock: socket.socket) -> None:
    """Have the kernel time-stamp each packet as it reaches `sock` (read with `recv_stamped`)."""
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)


def recv_stamped(sock: socket.socket, size: int = 65536) -> tuple[bytes, float]:
    """Bytes from a socket and the wall time they arrived: the kernel's receive stamp when `stamp_arrivals`
    is on, else the time of the read.

    A tap's thread that reads the time itself reads it late whenever it waits for the GIL (in the e2e
    baseline the loop classifying the gesture right after its write held it for ~0.1 ms), so its figures
    would end at the bench's scheduling, not at the bytes reaching the autopilot's link. Packets that
    arrive together are read together and carry the last one's stamp."""
    data, anc, _flags, _addr = sock.recvmsg(size, socket.CMSG_SPACE(_TIMESPEC.size))
    for level, kind, payload in anc:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(payload) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(payload)
            return data, sec + nsec * 1e-9
    return data, time.time()


class MavlinkTap:
    """Relays one TCP client (flightlink) to the sim's MAVLink port and records each velocity set-point it sends.

    A new client after a disconnect gets a new upstream connection (a restarted flightlink).
    """

    def __init__(self, upstream_port: int, listen_port: int | None = None):
        self.upstream = ("127.0.0.1", upstream_port)
        self.server = socket.socket()
        self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.server.bind(("127.0.0.1", listen_port or 0))
        self.server.listen(1)
        self.port = self.server.getsockname()[1]
        self.cond = threading.Condition()
        self.writes: list[SetpointWrite] = []
        self.connections = 0
        self.bytes_up = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="mavlink-tap", daemon=True)
        self._thread.start()

    @property
    def link(self) -> str:
        return f"tcp:127.0.0.1:{self.port}"

    def _serve(self) -> None:
        while not self._stop.is_set():
            r, _, _ = select.select([self.server], [], [], 0.2)
            if not r:
                continue
            try:
                client, _ = self.server.accept()
            except OSError:
                return
            try:
                up = socket.create_connection(self.upstream, timeout=2.0)
            except OSError:
                client.close()
                continue
            with self.cond:
                self.connections += 1
                n = self.connections
            stamp_arrivals(client)
            self._relay(client, up, n)

    def _relay(self, client: socket.socket, up: socket.socket, n: int) -> None:
        parser = mavlink2.MAVLink(None)
        parser.robust_parsing = True
        socks = [client, up]
        try:
            while not self._stop.is_set():
                r, _, _ = select.select(socks, [], [], 0.2)
                for s in r:
                    if s is client:
                        data, now = recv_stamped(client)
                        if not data:
                            return
                        up.sendall(data)
                        self._parse(parser, data, now, n)
                        continue
                    data = s.recv(65536)
                    if not data:
                        return
                    client.sendall(data)
        except OSError:
            return
        finally:
            client.close()
            up.close()

    def _parse(self, parser: mavlink2.MAVLink, data: bytes, now: float, n: int) -> None:
        with self.cond:
            self.bytes_up += len(data)
        try:
            msgs = parser.parse_buffer(data) or []
        except mavlink2.MAVError:
            return
        got = [SetpointWrite(now, n, m.vx, m.vy, m.vz, m.yaw_rate) for m in msgs
               if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
        if got:
            with self.cond:
                self.writes.extend(got)
                self.cond.notify_all()

    def since(self, t: float) -> list[SetpointWrite]:
        with self.cond:
            return [w for w in self.writes if w.t >= t]

    def until(self, what: str, pred: Callable[[SetpointWrite], bool], after: float, timeout: float) -> SetpointWrite:
        """The first set-point written at or after wall time `after` that satisfies `pred` (waits for it)."""
        deadline = time.monotonic() + timeout
        with self.cond:
            i = 0
            while True:
                for w in self.writes[i:]:
                    if w.t >= after and pred(w):
                        return w
                i = len(self.writes)
                left = deadline - time.monotonic()
                if left <= 0:
                    last = self.writes[-1] if self.writes else None
                    raise AssertionError(f"timed out after {timeout:g} s waiting for a set-point: {what}; last {last}")
                self.cond.wait(left)

    def close(self) -> None:
        self._stop.set()
        self.server.close()
        self._thread.join(1.0)


def fly_forward(op: Operator, watch: Watch, tap: MavlinkTap, pitch_deg: float = 25.0) -> None:
    """In CONTROL: tilt the hand forward until the set-point is on the wire and the vehicle moves forward."""
    op.fly(pitch_deg=pitch_deg)
    watch.until("a forward set-point", lambda t, c: c is not None and c.state == "CONTROL"
                and c.setpoint.forward > 0.3, 3)
    tap.until("a forward set-point on the wire", lambda w: w.forward > 0.3, after=time.time() - 1.0, timeout=2)
    watch.until("the vehicle flying forward", lambda t, c: t is not None and forward_speed(t) > 0.3, 10)


def missing_models(handpose: bool = False) -> str:
    """Why the system cannot fly here (no gesture model, no hand model), or ''."""
    from services.gesture.core import Classifier, ModelError

    try:
        Classifier.load()
    except (ModelError, OSError) as e:
        return f"no gesture model: {e}"
    if handpose:
        from services.handpose.models import ModelMissingError, resolve_model_path

        try:
            resolve_model_path(None)
        except ModelMissingError as e:
            return f"no hand model (omnirace models fetch): {e}"
    return ""
