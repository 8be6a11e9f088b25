"""Child process for the contract tests: publish every sample message on its key, through the product's publishers."""

from __future__ import annotations

import sys
import threading

from common.bus import Bus, BusConfig, open_session
from common.keys import STREAMS
from common.messages import CommandSource, Message
from tests.samples import samples


def main() -> int:
    cfg = BusConfig(vehicle=sys.argv[1], port_base=int(sys.argv[2]))
    with open_session(cfg, "capture") as session:
        bus = Bus(session, cfg)
        # the sample Command is the arbiter's: it goes on the arbiter's command key
        pubs = {spec.payload: bus.publisher(spec.stream, CommandSource.ARBITER) for spec in STREAMS.values()}
        for pub in pubs.values():
            if not pub.wait_matched(20):
                sys.stderr.write(f"nobody subscribed to {pub.key}\n")
                return 1
        sent: list[Message] = [m for m in samples() if type(m) in pubs]
        # latest-only keys may drop a sample under load (congestion DROP), as a camera stream would: repeat
        # the set, like a periodic publisher, until the parent has seen everything and closes our stdin
        done = threading.Event()
        threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
        while not done.is_set():
            for msg in sent:
                pubs[type(msg)].put(msg)
            done.wait(0.05)
    return 0


if __name__ == "__main__":
    sys.exit(main())
