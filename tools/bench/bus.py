"""`omnirace bench bus`: one-way latency and rate of the bus between two processes, with a socket baseline.

A child process publishes real `Hand` and 848x480 RGB + depth `Frame` messages through the product's own
publisher (QoS of the key, msgpack encoding); this process receives them through the product's latest-only
subscriber and measures capture_time -> decoded. The baseline sends the same encoded bytes over a plain UDP
socket (Hand) and a plain TCP socket (Frame: 2 MB does not fit a datagram) between the same two processes.
"""

from __future__ import annotations

import argparse
import json
import socket
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

from common.bus import Bus, BusConfig, find_free_port_base, open_session
from common.config import ConfigError, option
from common.keys import Stream
from common.messages import (
    Array,
    ColorFormat,
    Frame,
    Hand,
    Handedness,
    Intrinsics,
    PalmPose,
    decode,
    encode,
    new_header,
)
from common.stats import summary
from tools.options import parse

W, H = 848, 480


def sample_hand(seq: int) -> Hand:
    rng = np.random.default_rng(seq)
    return Hand(
        header=new_header("bench", seq),
        detected=True,
        handedness=Handedness.RIGHT,
        score=0.97,
        image_width=W,
        image_height=H,
        landmarks_px=Array.of(rng.uniform(0, 480, (21, 2)).astype(np.float32)),
        landmarks_m=Array.of(rng.uniform(-0.1, 0.6, (21, 3)).astype(np.float32)),
        valid=Array.of(np.ones(21, dtype=bool)),
        pose=PalmPose(valid=True, roll=0.1, pitch=0.2, yaw=0.3, position=[0.0, 0.0, 0.45]),
    )


def sample_frame(seq: int, color: np.ndarray, depth: np.ndarray) -> Frame:
    return Frame(
        header=new_header("bench", seq),
        source="bench",
        width=W,
        height=H,
        color_format=ColorFormat.BGR8,
        color=Array.of(color),
        depth=Array.of(depth),
        intrinsics=Intrinsics(width=W, height=H, fx=615.0, fy=615.0, cx=424.0, cy=240.0),
    )


def _frame_arrays() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    return rng.integers(0, 255, (H, W, 3), dtype=np.uint8), rng.integers(300, 3000, (H, W), dtype=np.uint16)


# ---------------------------------------------------------------------------------------------------------
# child side


def _child(ns: argparse.Namespace) -> int:
    cfg = BusConfig.of_this_user(vehicle="bench", port_base=ns.port_base)
    color, depth = _frame_arrays()
    make = (lambda i: sample_hand(i)) if ns.kind == "hand" else (lambda i: sample_frame(i, color, depth))
    if ns.transport == "zenoh":
        with open_session(cfg, "capture") as session:
            bus = Bus(session, cfg)
            pub = bus.publisher(Stream.HAND if ns.kind == "hand" else Stream.FRAME)
            pub.wait_matched(20)
            _pace(ns, lambda i: pub.put(_restamp(make(i))))
            time.sleep(0.3)  # let the last samples drain before the session closes
        return 0
    host, port = "127.0.0.1", ns.port
    if ns.kind == "hand":
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        _pace(ns, lambda i: sock.sendto(encode(_restamp(make(i))), (host, port)))
    else:
        sock = socket.create_connection((host, port))

        def send(i: int) -> None:
            data = encode(_restamp(make(i)))
            sock.sendall(struct.pack("<I", len(data)) + data)

        _pace(ns, send)
    sock.close()
    return 0


def _restamp(msg):  # the clock starts when the message is handed to the transport, encode included
    msg.header.capture_time = time.time()
    return msg


def _pace(ns: argparse.Namespace, send) -> None:
    period = 1.0 / ns.rate if ns.rate > 0 else 0.0
    t_next = time.perf_counter()
    end = time.perf_counter() + ns.seconds if ns.seconds > 0 else None
    i = 0
    while (end is None and i < ns.n) or (end is not None and time.perf_counter() < end):
        send(i)
        i += 1
        if period:
            t_next += period
            delay = t_next - time.perf_counter()
            if delay > 0:
                time.sleep(delay)


# ---------------------------------------------------------------------------------------------------------
# parent side


@dataclass
class Result:
    name: str
    transport: str
    latencies_ms: list[float]
    received: int
    seconds: float

    def row(self) -> dict:
        s = summary(self.latencies_ms)
        return {
            "message": self.name,
            "transport": self.transport,
            "n": s["n"],
            "median_ms": s.get("median"),
            "p99_ms": s.get("p99"),
            "msgs_per_s": round(self.received / self.seconds, 1) if self.seconds else None,
        }


def _spawn(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "tools.bench.bus", "_child", *args])


def _zenoh_run(kind: str, n: int, rate: float, seconds: float) -> tuple[list[float], int]:
    base = find_free_port_base()
    cfg = BusConfig.of_this_user(vehicle="bench", port_base=base)
    lat: list[float] = []
    count = [0]
    done = threading.Event()
    target = n if seconds == 0 else None
    with open_session(cfg, None) as session:
        bus = Bus(session, cfg)

        def on_msg(msg) -> None:
            count[0] += 1
            lat.append((time.time() - msg.header.capture_time) * 1000)
            if target is not None and count[0] >= target:
                done.set()

        bus.subscribe(Stream.HAND if kind == "hand" else Stream.FRAME, on_msg)
        child = _spawn(["--kind", kind, "--transport", "zenoh", "--port-base", str(base), "--n", str(n),
                        "--rate", str(rate), "--seconds", str(seconds)])
        done.wait(60 if seconds == 0 else seconds + 30)
        child.wait(60)
    return lat, count[0]


def _socket_run(kind: str, n: int, rate: float, seconds: float) -> tuple[list[float], int]:
    lat: list[float] = []
    if kind == "hand":
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(3.0)
        child = _spawn(["--kind", kind, "--transport", "socket", "--port", str(sock.getsockname()[1]), "--n", str(n),
                        "--rate", str(rate), "--seconds", str(seconds)])
        decoder = Hand
        try:
            while True:
                data, _ = sock.recvfrom(1 << 16)
                msg = decode(data, decoder)
                lat.append((time.time() - msg.header.capture_time) * 1000)
                if seconds == 0 and len(lat) >= n:
                    break
        except TimeoutError:
            pass
        child.wait(30)
        sock.close()
        return lat, len(lat)
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    child = _spawn(["--kind", kind, "--transport", "socket", "--port", str(srv.getsockname()[1]), "--n", str(n),
                    "--rate", str(rate), "--seconds", str(seconds)])
    conn, _ = srv.accept()
    f = conn.makefile("rb")
    while True:
        head = f.read(4)
        if len(head) < 4:
            break
        data = f.read(struct.unpack("<I", head)[0])
        msg = decode(data, Frame)
        lat.append((time.time() - msg.header.capture_time) * 1000)
    child.wait(30)
    conn.close()
    srv.close()
    return lat, len(lat)


def run_bench(n_hand: int, n_frame: int, flood_s: float) -> list[dict]:
    rows = []
    for kind, n, rate in (("hand", n_hand, 200.0), ("frame", n_frame, 30.0)):
        for transport, fn in (("zenoh", _zenoh_run), ("socket", _socket_run)):
            label = transport if transport == "zenoh" else ("udp" if kind == "hand" else "tcp")
            sys.stderr.write(f"bench bus: {kind} over {label}: latency at {rate:.0f} Hz ...\n")
            lat, _ = fn(kind, n, rate, 0)
            sys.stderr.write(f"bench bus: {kind} over {label}: rate, {flood_s:.0f} s flood ...\n")
            _, received = fn(kind, n, 0, flood_s)
            rows.append(Result(kind, label, lat, received, flood_s).row())
    return rows


@dataclass(frozen=True)
class BusBenchConfig:
    n_hand: int = option(2000, "Hand messages for the latency run (at 200 Hz)")
    n_frame: int = option(300, "Frame messages for the latency run (at 30 Hz)")
    flood: float = option(2.0, "seconds of sending as fast as possible, for msgs/s")
    json: bool = option(False, "print JSON lines instead of a table")

    def validate(self) -> None:
        if self.n_hand < 1 or self.n_frame < 1 or self.flood <= 0:
            raise ConfigError("--n-hand and --n-frame must be at least 1, --flood positive")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "_child":
        p = argparse.ArgumentParser()
        p.add_argument("--kind", choices=("hand", "frame"))
        p.add_argument("--transport", choices=("zenoh", "socket"))
        p.add_argument("--port-base", type=int, default=0)
        p.add_argument("--port", type=int, default=0)
        p.add_argument("--n", type=int, default=100)
        p.add_argument("--rate", type=float, default=0)
        p.add_argument("--seconds", type=float, default=0)
        return _child(p.parse_args(argv[1:]))
    _p, ns = parse(BusBenchConfig, "bench bus", argv, __doc__, raw_description=True)
    rows = run_bench(ns.n_hand, ns.n_frame, ns.flood)
    if ns.json:
        for r in rows:
            print(json.dumps(r))
        return 0
    print(f"{'message':<7} {'transport':<9} {'n':>6} {'median ms':>10} {'p99 ms':>8} {'msgs/s':>9}")
    for r in rows:
        print(f"{r['message']:<7} {r['transport']:<9} {r['n']:>6} {r['median_ms']:>10} {r['p99_ms']:>8} {r['msgs_per_s']:>9}")
    by = {(r["message"], r["transport"]): r for r in rows}
    for kind, base in (("hand", "udp"), ("frame", "tcp")):
        z, b = by[(kind, "zenoh")], by[(kind, base)]
        if z["median_ms"] and b["median_ms"]:
            print(f"{kind}: zenoh median is {z['median_ms'] / b['median_ms']:.2f}x the plain {base} socket's")
    return 0


if __name__ == "__main__":
    sys.exit(main())
