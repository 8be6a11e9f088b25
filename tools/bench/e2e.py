"""`omnirace bench e2e`: glass-to-MAVLink latency through every service, each its own process.

Frames of a real video go through capture -> handpose -> gesture -> arbiter -> flightlink -> MAVLink bytes to
the simulated ArduCopter. The copter is first flown into CONTROL by the scripted operator hand (arm, take off,
rock -> thumbs_up); then the video's open hand flies it. The arbiter runs with no dead zone so that every frame
changes the demand: each frame's set-point then goes out at once and can be found on the wire by its value.

Where the times come from: each message's `Header.stamps` (the time each stage finished), and for "written to
the autopilot" a TCP tap between flightlink and the sim that matches each SET_POSITION_TARGET_LOCAL_NED to its
Command by value, timed by the kernel's receive stamp on the tap's socket (not by the tap's thread, which
would add the bench process's own scheduling to both figures). The same stages are then run in one process
with direct calls as the baseline: no bus, each service's own code (flightlink's shell included: its gate,
its MAVLink reader and its set-point and Telemetry loops), the same video at the same rate, set-points written
to the same simulated copter through the same tap once the services have stopped (the autopilot's stand-in
shares the machine in both runs, as it must: on a real flight it has its own). Both run handpose and
flightlink as OMNIRACE_* says (e.g. OMNIRACE_LANDMARK_MODEL=lite for the lite model).

A run is several rounds of pipeline then baseline, each round with freshly started services; the ratio is the
median of the rounds' ratios, so that a burst of load from outside (a shared machine) that lands on one half of
one round does not decide it. The pooled medians are printed beside it.

`--dashboard` asks another question: does the operator's dashboard, running with a page open, cost the pipeline
anything? Each round then flies once and measures three windows: without the dashboard, with it and a page open
(headless Chromium through Playwright when both are installed, else a WebSocket client that acknowledges each
image as the page does), and without it again. The two windows without it give the round's noise; the ratio is
the window with it over the two without, the median of the rounds'. No one-process baseline is run then.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import importlib.util
import itertools
import json
import logging
import math
import os
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.autopilot import RECOMMENDED_FAILSAFE
from common.bus import Counters
from common.config import ConfigError, option
from common.keys import PIPELINE, Service, Stream
from common.messages import Command, Telemetry
from common.process import ServiceStartError
from common.stats import percentile, summary
from tools.bench.flying import MavlinkTap, SetpointWrite, arm_and_take_off, enter_control
from tools.bench.rig import BenchMesh, Rig
from tools.options import needs, parse

log = logging.getLogger("omnirace.bench.e2e")


def say(text: str = "") -> None:
    """A result line for the user (this is a CLI tool)."""
    sys.stdout.write(text + "\n")
    sys.stdout.flush()

SHARED = Path(os.environ.get("OMNIRACE_SHARED", Path(__file__).resolve().parents[3] / "shared"))
DEFAULT_VIDEO = SHARED / "data" / "videos" / "samples_hand_landmarker_test_video.mp4"
TARGET_P99_MS = 35.0
# the pipeline's flightlink stops and the baseline's connects: the copter hears no ground station for a few
# seconds meanwhile, which the recommended 3 s GCS failsafe would take for flightlink's death and land
HANDOVER_FAILSAFE = {**RECOMMENDED_FAILSAFE, "FS_GCS_TIMEOUT": 30.0}
TARGET_RATIO = 1.15
# The bench's arbiter: no dead zone (every frame changes the demand) and timeouts long enough to switch from
# the scripted hand to the camera without leaving CONTROL.
ARBITER_ARGS = ("--dead-zone-deg", "0", "--dead-zone-depth-m", "0", "--control-timeout-s", "120",
                "--stale-land-s", "300", "--lost-land-s", "300", "--takeoff-height", "4")


# ---------------------------------------------------------------------------------------------------------
# figures


def summary_ms(values: list[float]) -> dict[str, float]:
    """n, median, p99, max of seconds, in milliseconds."""
    s = summary(values, 1000.0, 2)
    return {k: s[k] for k in ("n", "median", "p99", "max") if k in s}


def fmt(s: dict[str, float]) -> str:
    if not s.get("n"):
        return "no samples"
    return f"median {s['median']:7.2f} ms   p99 {s['p99']:7.2f} ms   max {s['max']:7.2f} ms   (n={s['n']})"


def extract_frames(video: Path, out: Path, limit: int = 0) -> int:
    """The video's frames as BMP files for capture's image-folder source at any rate: lossless like PNG, but
    decoded in about 1 ms instead of 8 (at 848x480 here), so capture's reading of the next frame does not
    take a core from handpose the way a storage format would and a camera does not."""
    import cv2

    cap = cv2.VideoCapture(str(video))
    n = 0
    while True:
        ok, img = cap.read()
        if not ok or (limit and n >= limit):
            break
        cv2.imwrite(str(out / f"{n:05d}.bmp"), img)
        n += 1
    cap.release()
    if n == 0:
        raise RuntimeError(f"no frames in {video}")
    return n


def value_key(forward: float, right: float, down: float, yaw_rate: float) -> tuple[float, ...]:
    """A set-point as the float32 values MAVLink carries."""
    return tuple(float(np.float32(v)) for v in (forward, right, down, yaw_rate))


@dataclass
class Trace:
    """One Command traced from its frame's capture to its set-point on the wire."""

    capture: float
    stamps: dict[str, float]
    written: float


def match_writes(commands: list[Command], writes: list[SetpointWrite], max_wait: float = 0.5) -> list[Trace]:
    """Each frame that set a CONTROL demand, paired with the first write of that demand's values after the
    command that carried it (float32 on the wire)."""
    from services.flightlink.setpoints import Limits, clamp_setpoint

    by_value: dict[tuple[float, ...], list[SetpointWrite]] = {}
    for w in writes:
        by_value.setdefault(value_key(w.forward, w.right, w.down, w.yaw_rate), []).append(w)
    out = []
    for c in commands:
        st = c.header.stamps
        if c.state != "CONTROL" or c.setpoint.is_zero() or "capture" not in st or "arbiter" not in st:
            continue
        sp = clamp_setpoint(c.setpoint, Limits())
        cands = by_value.get(value_key(sp.forward, sp.right, sp.down, sp.yaw_rate), [])
        t_pub = st["arbiter"]
        hit = next((w for w in cands if t_pub - 0.002 <= w.t <= t_pub + max_wait), None)
        if hit is not None:
            out.append(Trace(c.header.capture_time, dict(st), hit.t))
    # a frame's lineage may ride on several commands (the arbiter's steady tick repeats the latest one): the
    # frame reached the autopilot with the first of them
    first: dict[float, Trace] = {}
    for t in out:
        if t.capture not in first or t.written < first[t.capture].written:
            first[t.capture] = t
    return sorted(first.values(), key=lambda t: t.capture)


@dataclass
class PipelineResult:
    traces: list[Trace]
    seconds: float
    frames_published: int
    commands: int
    statuses: dict[str, Any] = field(default_factory=dict)
    rss_mb: dict[str, list[tuple[float, float]]] = field(default_factory=dict)
    cpu: dict[str, float] = field(default_factory=dict)  # share of one core each service used while measured
    vehicle: str = ""
    load: float = float("nan")  # the machine's 1-minute load average at the end of the run


def merge_results(parts: list[PipelineResult]) -> PipelineResult:
    """Several rounds' pipeline figures as one: samples and counts pooled, CPU shares averaged, the state
    (statuses, memory, vehicle, load) of the last round."""
    last = parts[-1]
    cpu = {s: statistics.fmean(p.cpu[s] for p in parts if s in p.cpu) for s in last.cpu}
    return PipelineResult([t for p in parts for t in p.traces], sum(p.seconds for p in parts),
                          sum(p.frames_published for p in parts), sum(p.commands for p in parts),
                          statuses=last.statuses, rss_mb=last.rss_mb, cpu=cpu, vehicle=last.vehicle, load=last.load)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far, seconds (Linux /proc)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


def descendants(root: int) -> list[int]:
    """The processes under `root`, children of children included (Linux /proc)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue  # gone meanwhile
        children.setdefault(ppid, []).append(int(entry.name))
    out, todo = [], [root]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def rss_mb(pid: int) -> float:
    """Resident memory of a process, MB (Linux /proc)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


# the processes of the rig, the simulated copter last: the baseline keeps it flying when the others go
SERVICES: tuple[Service, ...] = (*PIPELINE, Service.SIM)


def bench_grammar(folder: Path, min_confidence: float) -> Path:
    """The shipped grammar with another `min_confidence` (the camera's hand must count as `five`)."""
    from services.arbiter.grammar import DEFAULT_GRAMMAR

    text = DEFAULT_GRAMMAR.read_text()
    if "min_confidence = " not in text:
        raise RuntimeError(f"{DEFAULT_GRAMMAR} has no min_confidence to change")
    lines = [f"min_confidence = {min_confidence}" if ln.startswith("min_confidence = ") else ln
             for ln in text.splitlines()]
    path = folder / "grammar.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


@contextlib.contextmanager
def pipeline(frames_dir: Path, fps: float, min_confidence: float = 0.5, say=say) -> Iterator[tuple[Rig, Any, Any]]:
    """All six services on a private mesh, flown into CONTROL, with capture playing `frames_dir` at `fps`.

    The gesture threshold and the grammar's `min_confidence` are lowered to `min_confidence`: with the
    current gesture model the videos' open hand is `five` at 0.6-0.7, under the shipped 0.8, and a bench that
    hovers measures nothing.
    """
    mesh = BenchMesh()
    grammar = bench_grammar(frames_dir.parent, min_confidence)
    rig = Rig(mesh, arbiter_args=(*ARBITER_ARGS, "--grammar", str(grammar)),
              gesture_args=("--gesture-threshold", f"{min_confidence:g}"), sim_params=HANDOVER_FAILSAFE)
    try:
        say("starting sim, flightlink, gesture, arbiter, handpose ...")
        rig.start_core()
        hp = rig.start(Service.HANDPOSE, wait=False)
        mesh.wait_alive(Service.HANDPOSE, 60, hp)
        with rig.flying() as (op, watch):
            say("flying into CONTROL with the scripted hand (arm, take off, rock -> thumbs_up) ...")
            arm_and_take_off(op, watch, height=4.0)
            enter_control(op, watch, show_five=False)
            op.paused.set()  # from here on the camera's hand flies
            say(f"capture: {frames_dir} at {fps:g} fps, looping")
            rig.start(Service.CAPTURE, "--source", f"images:{frames_dir}", "--fps", f"{fps:g}", "--loop")
            watch.until("the camera's hand flying in CONTROL",
                        lambda t, c: c is not None and c.state == "CONTROL" and "capture" in c.header.stamps
                        and not c.setpoint.is_zero(), 30)
            yield rig, op, watch
    finally:
        mesh.close()


def measure(rig: Rig, watch: Any, seconds: float, sample_every: float = 5.0, say=say) -> PipelineResult:
    """Record Commands and wire writes for `seconds` after a short warm-up."""
    time.sleep(2.0)  # warm-up: filters settled, MediaPipe tracking
    t0 = time.time()
    rss: dict[str, list[tuple[float, float]]] = {s: [] for s in SERVICES}
    pub0 = _published(rig, "capture")
    cpu0 = {s: cpu_seconds(rig.procs[s].proc.pid) for s in SERVICES}
    next_sample = 0.0
    while (now := time.time()) < t0 + seconds:
        if now >= next_sample:
            for s in SERVICES:
                rss[s].append((now - t0, rss_mb(rig.procs[s].proc.pid)))
            next_sample = now + sample_every
            if seconds > 60:
                say(f"  {now - t0:5.0f} s: " + "  ".join(f"{s} {rss[s][-1][1]:.0f} MB" for s in SERVICES))
        time.sleep(min(0.5, max(0.0, t0 + seconds - now)))
    t1 = time.time()
    cpu = {s: (cpu_seconds(rig.procs[s].proc.pid) - cpu0[s]) / (t1 - t0) for s in SERVICES}
    for s in SERVICES:
        rss[s].append((t1 - t0, rss_mb(rig.procs[s].proc.pid)))
    pub1 = _published(rig, "capture")
    cmds = [c for c in watch.commands_since(t0) if c.header.capture_time >= t0]
    assert rig.tap is not None
    traces = match_writes(cmds, rig.tap.since(t0))
    statuses = {}
    for s in SERVICES:
        st = rig.status(s)
        statuses[s] = {"received": st.received, "published": st.published, "rejected": st.rejected,
                       "details": st.details} if st is not None else None
    tele: Telemetry | None = watch.tele
    vehicle = (f"armed={tele.armed} mode={tele.mode} airborne={tele.airborne} altitude={-tele.position_ned[2]:.1f} m"
               if tele is not None else "no telemetry")
    return PipelineResult(traces, t1 - t0, pub1 - pub0, len(cmds), statuses=statuses, rss_mb=rss, cpu=cpu,
                          vehicle=vehicle, load=os.getloadavg()[0])


def _published(rig: Rig, service: str) -> int:
    st = rig.status(service)
    return st.published if st is not None else 0


# ---------------------------------------------------------------------------------------------------------
# the single-process baseline


class _InProcess:
    """What flightlink's shell needs of its service context, with direct calls in place of the bus: its
    Telemetry goes straight to `on_telemetry` (the one-process arbiter)."""

    def __init__(self, on_telemetry: Callable[[Telemetry], None]) -> None:
        self.log = logging.getLogger("omnirace.bench.e2e.flightlink")
        self.stop = threading.Event()
        self.counters = Counters()
        self._seq = itertools.count(1)
        self._on_telemetry = on_telemetry

    def next_seq(self) -> int:
        return next(self._seq)

    def publisher(self, stream: Stream) -> _InProcess:
        if stream is not Stream.TELEMETRY:
            raise ValueError(f"the one-process flightlink publishes Telemetry only, not {stream.value}")
        return self

    def put(self, msg: Telemetry) -> None:
        self._on_telemetry(msg)


@dataclass
class Baseline:
    glass_s: list[float]  # glass-to-MAVLink of each frame that set a demand
    models_s: list[float]  # the hand models' time per frame
    flightlink: dict[str, Any] = field(default_factory=dict)  # the one-process flightlink's status details


def merge_baselines(parts: list[Baseline]) -> Baseline:
    return Baseline([v for p in parts for v in p.glass_s], [v for p in parts for v in p.models_s],
                    parts[-1].flightlink)


def round_ratio(res: PipelineResult, base: Baseline) -> float:
    """One round's glass-to-MAVLink median over its baseline's."""
    g = summary_ms([t.written - t.capture for t in res.traces])
    b = summary_ms(base.glass_s)
    return g["median"] / b["median"] if g.get("n") and b.get("n") else float("nan")


def baseline(frames_dir: Path, fps: float, seconds: float, tap: MavlinkTap, min_confidence: float = 0.5) -> Baseline:
    """The same stages with direct calls in one process; glass-to-MAVLink of each frame that set a demand.

    Each stage is the service's own code: capture's frame building, handpose's tracker, the arbiter and the
    gesture core, and flightlink's shell (its gate, the vehicle state from its MAVLink reader, its set-point
    and Telemetry loops) with Telemetry handed to the arbiter by a call. Its link goes through `tap` (the
    rig's, relaying to the simulated copter the pipeline flew, once the services have gone), so the autopilot's
    stand-in shares the machine in both runs and both figures end at the same point: the bytes reaching the
    autopilot's link. The copter must be flying in GUIDED.
    """
    import cv2

    from common.config import load
    from common.mavlink import CopterMode
    from common.messages import Gesture, GestureLabel, LinkState
    from services.arbiter.control import ControlMapping
    from services.arbiter.core import Arbiter, SafetyRules
    from services.arbiter.grammar import load_grammar
    from services.capture.core import resolve_intrinsics
    from services.flightlink.main import Flightlink, FlightlinkConfig
    from services.flightlink.setpoints import clamp_setpoint

    images = [cv2.imread(str(p)) for p in sorted(frames_dir.glob("*.bmp"))]
    h, w = images[0].shape[:2]
    intr = resolve_intrinsics(w, h, 0.0, 0.0, -1.0, -1.0, 69.0)
    offset = [0.0]

    def clock() -> float:
        return time.monotonic() + offset[0]

    arb = Arbiter(load_grammar(bench_grammar(frames_dir.parent, min_confidence)),
                  ControlMapping(dead_zone_deg=0.0, dead_zone_depth_m=0.0),
                  SafetyRules(control_timeout_s=120, stale_land_s=300, lost_land_s=300), clock=clock)
    lock = threading.Lock()  # the arbiter: the loop and flightlink's Telemetry timer both call it

    last_telemetry: list[Telemetry] = []

    def on_telemetry(t: Telemetry) -> None:
        with lock:
            last_telemetry[:] = [t]
            arb.on_telemetry(t)

    # flightlink as the pipeline's runs it: its defaults and the OMNIRACE_* environment, linked through the tap
    fcfg = load(FlightlinkConfig, ["--link", tap.link], "omnirace bench e2e (baseline flightlink)", "")
    ctx = _InProcess(on_telemetry)
    fl = Flightlink(ctx, fcfg)  # type: ignore[arg-type]  # the context's Telemetry is a call, not the bus
    fl.ap.start()
    loops = [threading.Thread(target=fl.setpoint_thread, name="setpoints", daemon=True)]
    try:
        if not fl.ap.wait_until(lambda s: s.link is LinkState.CONNECTED and s.armed and s.airborne
                                and s.mode == CopterMode.GUIDED, 15.0):
            s = fl.ap.snapshot()
            raise RuntimeError(f"baseline: the copter is not flying in GUIDED (link {s.link.value}, armed "
                               f"{s.armed}, airborne {s.airborne}, mode {s.mode!r})")
        fl.publish_telemetry()  # the vehicle's state, to the arbiter (a call that takes the lock)
        with lock:
            arb.service_alive("flightlink", True)
            # rock -> thumbs_up, each held past the grammar's hold on the arbiter's clock (no waiting in real time)
            for label in (GestureLabel.ROCK, GestureLabel.THUMBS_UP):
                for _ in range(20):
                    offset[0] += 1 / 30
                    arb.on_telemetry(last_telemetry[-1])  # the vehicle state stays fresh on the arbiter's clock
                    arb.on_gesture(Gesture(label=label, confidence=0.99, hand_detected=True))
            if arb.phase.name != "CONTROL":
                raise RuntimeError(f"baseline arbiter not in CONTROL: {arb.phase.name} ({arb.note})")
            first = arb.command(0)
        # a command before flightlink's loops start: with none, its silence rule would take the flying copter
        # for one whose arbiter had gone and land it
        fl.on_command(first)

        def telemetry() -> None:
            period = 1.0 / fcfg.telemetry_hz
            next_t = time.monotonic()
            while not ctx.stop.wait(max(0.0, next_t - time.monotonic())):
                fl.publish_telemetry()
                next_t += period

        def heartbeat() -> None:  # as flightlink's, or the autopilot's GCS failsafe lands the copter
            while not ctx.stop.wait(1.0):
                fl.ap.send_heartbeat()

        loops.append(threading.Thread(target=telemetry, name="telemetry", daemon=True))
        loops.append(threading.Thread(target=heartbeat, name="gcs-heartbeat", daemon=True))
        for t in loops:
            t.start()
        sent, models_s = _fly(images, intr, fps, seconds, arb, lock, fl, min_confidence,
                              lambda sp: clamp_setpoint(sp, fcfg.limits))
        if sent:  # the last set-point reaches the tap
            last_t, last_key = sent[-1]
            tap.until("the baseline's last set-point", lambda w: value_key(w.forward, w.right, w.down, w.yaw_rate)
                      == last_key, after=last_t, timeout=2.0)
    finally:
        ctx.stop.set()
        for t in loops:
            if t.is_alive():
                t.join(2.0)
        details = fl.details()
        fl.stop()
    writes = tap.since(sent[0][0] if sent else 0.0)
    out: list[float] = []
    i = 0
    for capture_time, key in sent:  # in order: each frame's first write of its values after its capture
        while i < len(writes) and (writes[i].t < capture_time or
                                   value_key(writes[i].forward, writes[i].right, writes[i].down,
                                             writes[i].yaw_rate) != key):
            i += 1
        if i < len(writes):
            out.append(writes[i].t - capture_time)
            i += 1
    return Baseline(out, models_s, details)


def _fly(images: list[Any], intr: Any, fps: float, seconds: float, arb: Any, lock: threading.Lock, fl: Any,
         min_confidence: float, clamp: Callable[[Any], Any]) -> tuple[list[tuple[float, tuple[float, ...]]], list[float]]:
    """The baseline's loop: each frame through the stages at `fps` for `seconds` after a 2 s warm-up;
    returns (capture time, set-point values) of each frame that set a CONTROL demand, and the models' times."""
    from common.config import load
    from services.capture.core import build_frame
    from services.gesture.core import Classifier, GestureCore
    from services.handpose.main import HandposeConfig, HandTracker, open_landmarker
    from services.handpose.models import resolve_model_path

    gcore = GestureCore(Classifier.load(), min_confidence)
    sent: list[tuple[float, tuple[float, ...]]] = []
    models_s: list[float] = []
    period = 1.0 / fps
    # the settings the pipeline's handpose process runs with: its defaults and the OMNIRACE_* environment
    cfg = load(HandposeConfig, [], "omnirace bench e2e (baseline handpose)", "")
    with open_landmarker(cfg, resolve_model_path(cfg.hand_model, cfg.landmark_model.value)) as lm:
        tracker = HandTracker(cfg, lm)
        seq = 0
        t_end = time.monotonic() + seconds + 2.0
        warm_until = time.monotonic() + 2.0
        next_t = time.monotonic()
        while time.monotonic() < t_end:
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            next_t += period
            img = images[seq % len(images)]
            seq += 1
            capture_time = time.time()
            frame = build_frame("baseline", seq, bgr=img, intrinsics=intr, capture_time=capture_time)
            hand = tracker.process(frame)
            warm = time.monotonic() > warm_until
            if warm:
                models_s.append(lm.last_call_s)
            with lock:
                changed = arb.on_hand(hand)
                cmd = arb.command(seq) if changed else None
            if cmd is not None:
                fl.on_command(cmd)
                if warm and cmd.state == "CONTROL" and not cmd.setpoint.is_zero():
                    sp = clamp(cmd.setpoint)
                    sent.append((capture_time, value_key(sp.forward, sp.right, sp.down, sp.yaw_rate)))
            gesture = gcore.on_hand(hand)
            with lock:
                cmd = arb.command(seq) if arb.on_gesture(gesture) else None
            if cmd is not None:
                fl.on_command(cmd)
    return sent, models_s


# ---------------------------------------------------------------------------------------------------------
# report


def stage_figures(traces: list[Trace]) -> dict[str, dict[str, float]]:
    def delta(a: str, b: str) -> list[float]:
        return [t.stamps[b] - t.stamps[a] for t in traces if a in t.stamps and b in t.stamps]

    figs = {
        "capture -> handpose": summary_ms(delta("capture", "handpose")),
        "handpose -> arbiter": summary_ms([t.stamps["arbiter"] - t.stamps["handpose"] for t in traces
                                           if "gesture" not in t.stamps and "handpose" in t.stamps]),
        "handpose -> gesture": summary_ms(delta("handpose", "gesture")),
        "gesture -> arbiter": summary_ms(delta("gesture", "arbiter")),
        "arbiter -> MAVLink written": summary_ms([t.written - t.stamps["arbiter"] for t in traces]),
    }
    return figs


def report(res: PipelineResult, base: Baseline | None, fps: float, base_load: float = float("nan"),
           say=say, round_ratios: list[float] | None = None) -> dict[str, Any]:
    """The figures of a run; with `round_ratios` (several rounds, each pipeline then baseline) the ratio that
    counts is their median: a burst of load from outside that hits one round's pipeline or baseline moves
    that round's ratio, not the verdict."""
    glass = [t.written - t.capture for t in res.traces]
    g = summary_ms(glass)
    b = summary_ms(base.glass_s if base is not None else [])
    pooled = (g["median"] / b["median"]) if g.get("n") and b.get("n") else float("nan")
    finite = [r for r in (round_ratios or []) if math.isfinite(r)]
    ratio = statistics.median(finite) if len(finite) > 1 else pooled
    frames_traced = len({t.capture for t in res.traces})
    # frames captured after this one while it was still on its way: 0 means nothing waited behind it
    in_flight = [math.floor((t.written - t.capture) * fps) for t in res.traces]
    thirds = len(glass) // 3
    early = summary_ms(glass[:thirds]) if thirds else {"n": 0}
    late = summary_ms(glass[-thirds:]) if thirds else {"n": 0}
    stages = stage_figures(res.traces)
    hp = (res.statuses.get("handpose") or {}).get("details", {})
    fl = (res.statuses.get("flightlink") or {}).get("details", {})
    say("")
    rounds = f" in {len(finite)} rounds" if len(finite) > 1 else ""
    say(f"omnirace bench e2e: {res.seconds:.0f} s{rounds} at {fps:g} fps, 6 processes "
        "(capture -> handpose -> gesture -> arbiter -> flightlink -> sim)")
    say(f"  glass-to-MAVLink, pipeline     {fmt(g)}")
    say(f"  glass-to-MAVLink, one process  {fmt(b)}   (the same sim)")
    if len(finite) > 1:
        say(f"  ratio at the median            {ratio:.2f}x, the median of {len(finite)} rounds' "
            f"({', '.join(f'{r:.2f}' for r in finite)}); pooled medians {pooled:.2f}x")
    else:
        say(f"  ratio at the median            {ratio:.2f}x")
    say("  per stage (pipeline; the set-point follows the hand, the gesture joins from the side):")
    for k, v in stages.items():
        say(f"    {k:28s} {fmt(v)}")
    if isinstance(fl.get("cmd_to_mavlink_ms"), dict):
        c = fl["cmd_to_mavlink_ms"]
        one = (base.flightlink.get("cmd_to_mavlink_ms") or {}) if base is not None else {}
        one_s = f"; one process: median {one['median']} ms" if one.get("n") else ""
        say(f"    flightlink's own probe: command -> MAVLink write median {c.get('median', float('nan'))} ms, "
            f"p99 {c.get('p99', float('nan'))} ms (n={c.get('n', 0)}){one_s}")
    base_models = summary_ms(base.models_s if base is not None else [])
    if hp:
        one = f"; one process: models {base_models['median']} ms" if base_models.get("n") else ""
        say(f"    handpose: models {hp.get('ms_mediapipe_median')} ms, ours {hp.get('ms_ours_median')} ms (median){one}")
    if res.cpu:
        say("  CPU (share of one core): " + "  ".join(f"{k} {100 * v:.0f}%" for k, v in res.cpu.items()))
    say(f"  sustained: {res.frames_published / res.seconds:.1f} frames/s captured, "
        f"{frames_traced / res.seconds:.1f} frames/s traced to a set-point on the wire, "
        f"{res.commands / res.seconds:.1f} commands/s")
    say(f"  frames queued: frames captured while one was in flight: max {max(in_flight, default=0)}, "
        f"p99 {percentile(in_flight, 0.99) if in_flight else 0}; "
        f"latency first third {early.get('median', float('nan'))} ms, last third {late.get('median', float('nan'))} "
        "ms (median)")
    say(f"  vehicle at the end: {res.vehicle}")
    say(f"  machine: {os.cpu_count()} cores, load average {res.load:.2f} after the pipeline run, "
        f"{base_load:.2f} after the baseline (other processes share these cores)")
    verdicts = {
        f"p99 <= {TARGET_P99_MS:g} ms": bool(g.get("n")) and g["p99"] <= TARGET_P99_MS,
        f"median <= {TARGET_RATIO:g}x one process": math.isfinite(ratio) and ratio <= TARGET_RATIO,
        "zero frames queued": bool(in_flight) and max(in_flight) <= 1 and (late.get("median", 0) <= 1.5 * early.get("median", 1)),
    }
    say("  targets: " + "; ".join(f"{k}: {'met' if v else 'NOT met'}" for k, v in verdicts.items()))
    return {"fps": fps, "seconds": res.seconds, "glass_to_mavlink_ms": g, "baseline_ms": b, "baseline_models_ms": base_models, "ratio_median": ratio,
            "ratio_pooled": pooled, "round_ratios": finite,
            "stages_ms": stages, "frames_captured_per_s": res.frames_published / res.seconds,
            "frames_traced_per_s": frames_traced / res.seconds, "commands_per_s": res.commands / res.seconds,
            "max_frames_in_flight": max(in_flight, default=0), "targets": verdicts, "statuses": res.statuses,
            "rss_mb": res.rss_mb, "cpu_share": res.cpu, "vehicle": res.vehicle, "load_pipeline": res.load, "load_baseline": base_load}


# ---------------------------------------------------------------------------------------------------------
# the dashboard's cost (--dashboard)


class PageKind(enum.StrEnum):
    """What holds the dashboard's page open during the window with it."""

    AUTO = "auto"  # Chromium when it can be driven here, else the WebSocket client
    CHROMIUM = "chromium"
    WEBSOCKET = "websocket"


CHROMIUM = Path("/usr/bin/chromium")  # Debian's chromium package; never a browser downloaded at run time
CHROMIUM_ARGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run")
PAGE_READY_S = 30.0  # the page must have drawn a camera image by then
IMAGE_DRAWN = "() => Number(document.getElementById('camera').dataset.imageId) > 0"


def chromium_missing() -> str:
    """Why a headless Chromium cannot be driven here ("" when it can)."""
    if not CHROMIUM.is_file():
        return f"no Chromium at {CHROMIUM} (Debian's chromium package)"
    if importlib.util.find_spec("playwright") is None:
        return "no playwright package (pip install 'omnirace[test]')"
    return ""


class OpenPage:
    """The dashboard's page at `url`, open while the block runs, on a thread of its own: a headless Chromium
    (the real page: its script draws every image and state) or a WebSocket client that acknowledges each image
    the moment it arrives, as the page does once it drew it. Entering returns once a camera image got there."""

    def __init__(self, url: str, kind: PageKind):
        if kind is PageKind.AUTO:
            kind = PageKind.WEBSOCKET if chromium_missing() else PageKind.CHROMIUM
        self.url, self.kind = url, kind
        self.ready = threading.Event()
        self.stop = threading.Event()
        self.error = ""
        self.thread = threading.Thread(target=self._run, name=f"page-{kind.value}", daemon=True)

    def __enter__(self) -> OpenPage:
        self.thread.start()
        if not self.ready.wait(PAGE_READY_S) or self.error:
            self.stop.set()
            raise RuntimeError(f"the dashboard's page ({self.kind.value}) showed no camera image within "
                               f"{PAGE_READY_S:g} s{': ' + self.error if self.error else ''}")
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop.set()
        self.thread.join(15.0)
        if self.error and exc[0] is None:
            raise RuntimeError(f"the dashboard's page failed while it was measured: {self.error}")

    def cpu_seconds(self) -> float:
        """CPU time so far of the browser's processes and Playwright's driver (NaN for the WebSocket client,
        which runs in this process)."""
        if self.kind is not PageKind.CHROMIUM:
            return float("nan")
        total = 0.0
        for pid in descendants(os.getpid()):
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
            except OSError:
                continue
            if b"chromium" in cmd or b"playwright" in cmd:
                total += cpu_seconds(pid)
        return total

    def _run(self) -> None:
        try:
            if self.kind is PageKind.CHROMIUM:
                self._chromium()
            else:
                asyncio.run(self._websocket())
        except Exception as e:  # said by the measuring thread
            self.error = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
            self.ready.set()

    def _chromium(self) -> None:
        from playwright.sync_api import sync_playwright

        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=list(CHROMIUM_ARGS))
            try:
                page = browser.new_page(viewport={"width": 1400, "height": 1000})
                errors: list[str] = []
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.goto(self.url)
                page.wait_for_function(IMAGE_DRAWN, timeout=PAGE_READY_S * 1000)
                self.ready.set()
                while not self.stop.is_set():
                    page.wait_for_timeout(250)  # Playwright reads the browser's messages meanwhile
                if errors:
                    raise RuntimeError(f"errors on the page: {errors[:3]}")
            finally:
                browser.close()

    async def _websocket(self) -> None:
        import aiohttp

        async with aiohttp.ClientSession() as http, http.ws_connect(self.url + "ws") as ws:
            while not self.stop.is_set():
                try:
                    msg = await ws.receive(timeout=0.25)
                except TimeoutError:
                    continue
                if msg.type is aiohttp.WSMsgType.BINARY:
                    await ws.send_str('{"type": "ack"}')
                    self.ready.set()
                elif msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.ERROR):
                    raise RuntimeError("the dashboard closed the page's WebSocket")


@dataclass
class DashboardRound:
    """One flight's three windows: without the dashboard, with it and a page open, without it again."""

    before: list[float]  # glass-to-MAVLink, seconds
    with_page: list[float]
    after: list[float]
    page: str = ""
    images_per_s: float = float("nan")  # what the dashboard sent its page
    states_per_s: float = float("nan")
    dashboard_cpu: float = float("nan")  # share of one core
    page_cpu: float = float("nan")  # the browser's, share of one core
    load: tuple[float, float, float] = (float("nan"),) * 3  # the machine's, at the end of the round
    traced_per_s: tuple[float, float, float] = (float("nan"),) * 3  # frames traced to the wire, each window


def _median(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def dashboard_figures(rounds: list[DashboardRound]) -> dict[str, Any]:
    """The verdict of `--dashboard` runs: per round, the window with the page over the two without (pooled) and
    the second window without over the first (the round's noise); the medians of both over the rounds, and
    whether the dashboard's effect stays within the largest deviation the windows without it showed."""
    ratios, noise = [], []
    for r in rounds:
        off = _median(r.before + r.after)
        ratios.append(_median(r.with_page) / off if off > 0 else float("nan"))
        first = _median(r.before)
        noise.append(_median(r.after) / first if first > 0 else float("nan"))
    finite = [x for x in ratios if math.isfinite(x)]
    finite_noise = [x for x in noise if math.isfinite(x)]
    ratio = statistics.median(finite) if finite else float("nan")
    spread = max((abs(x - 1.0) for x in finite_noise), default=float("nan"))
    without = summary_ms([v for r in rounds for v in r.before + r.after])
    with_page = summary_ms([v for r in rounds for v in r.with_page])
    pooled = with_page["median"] / without["median"] if with_page.get("n") and without.get("n") else float("nan")
    return {"rounds": len(rounds), "without_ms": without, "with_page_ms": with_page, "round_ratios": ratios,
            "ratio_median": ratio, "ratio_pooled": pooled, "noise_ratios": noise, "noise_max_deviation": spread,
            "within_noise": math.isfinite(ratio) and math.isfinite(spread) and abs(ratio - 1.0) <= spread,
            "pages": sorted({r.page for r in rounds}),
            "images_per_s": [r.images_per_s for r in rounds], "states_per_s": [r.states_per_s for r in rounds],
            "dashboard_cpu_share": [r.dashboard_cpu for r in rounds], "page_cpu_share": [r.page_cpu for r in rounds],
            "load": [list(r.load) for r in rounds],
            "traced_per_s": [list(r.traced_per_s) for r in rounds]}


def _glass(res: PipelineResult) -> list[float]:
    return [t.written - t.capture for t in res.traces]


def _sent(rig: Rig) -> tuple[float, int, int]:
    st = rig.status(Service.DASHBOARD)
    if st is None:
        raise RuntimeError("the dashboard gave no status")
    return time.monotonic(), int(st.details.get("images_sent", 0)), int(st.details.get("states_sent", 0))


def dashboard_round(frames_dir: Path, fps: float, seconds: float, min_confidence: float, page: PageKind,
                    say=say) -> DashboardRound:
    with pipeline(frames_dir, fps, min_confidence, say=say) as (rig, _op, watch):
        say(f"without the dashboard: measuring {seconds:g} s ...")
        before = measure(rig, watch, seconds, say=say)
        dash = rig.start(Service.DASHBOARD, "--port", "0")
        st = rig.status(Service.DASHBOARD)
        url = st.details.get("url", "") if st is not None else ""
        if not url:
            raise RuntimeError("the dashboard did not say its address")
        with OpenPage(url, page) as open_page:
            say(f"with the dashboard at {url} and a page open ({open_page.kind.value}): measuring {seconds:g} s ...")
            t0, images0, states0 = _sent(rig)
            cpu0, page0 = cpu_seconds(dash.proc.pid), open_page.cpu_seconds()
            during = measure(rig, watch, seconds, say=say)
            t1, images1, states1 = _sent(rig)
            cpu = (cpu_seconds(dash.proc.pid) - cpu0) / (t1 - t0)
            page_cpu = (open_page.cpu_seconds() - page0) / (t1 - t0)
        dash.terminate()
        del rig.procs[Service.DASHBOARD]
        say(f"without the dashboard again: measuring {seconds:g} s ...")
        after = measure(rig, watch, seconds, say=say)
    traced = tuple(len({t.capture for t in res.traces}) / res.seconds for res in (before, during, after))
    return DashboardRound(_glass(before), _glass(during), _glass(after), open_page.kind.value,
                          (images1 - images0) / (t1 - t0), (states1 - states0) / (t1 - t0), cpu, page_cpu,
                          os.getloadavg(), traced)  # type: ignore[arg-type]


def report_dashboard(figs: dict[str, Any], fps: float, seconds: float, load_start: tuple[float, ...],
                     say=say) -> None:
    def listed(values: list[float], digits: int = 2) -> str:
        return ", ".join(f"{v:.{digits}f}" for v in values)

    say("")
    n = figs["rounds"]
    say(f"omnirace bench e2e --dashboard: {n} round{'s' if n != 1 else ''} at {fps:g} fps, each a flight with three "
        f"{seconds:g} s windows (without, with the dashboard and a page open, without again)")
    say(f"  page: {', '.join(figs['pages'])}")
    say("  frames traced to a set-point on the wire, per second (without, with, without): "
        + "; ".join(" ".join(f"{v:.1f}" for v in r) for r in figs["traced_per_s"]))
    say(f"  glass-to-MAVLink without the dashboard   {fmt(figs['without_ms'])}")
    say(f"  glass-to-MAVLink with it and a page      {fmt(figs['with_page_ms'])}")
    say(f"  ratio with / without at the median       {figs['ratio_median']:.3f}x, the median of the rounds' "
        f"({listed(figs['round_ratios'], 3)}); pooled medians {figs['ratio_pooled']:.3f}x")
    say(f"  noise: each round's second window without over its first: {listed(figs['noise_ratios'], 3)} "
        f"(largest deviation {100 * figs['noise_max_deviation']:.1f} %)")
    browser = [c for c in figs["page_cpu_share"] if math.isfinite(c)]
    say(f"  the page got {listed(figs['images_per_s'], 1)} images/s and {listed(figs['states_per_s'], 1)} "
        f"states/s; the dashboard used {', '.join(f'{100 * c:.0f}%' for c in figs['dashboard_cpu_share'])} of "
        "one core" + (f", the browser {', '.join(f'{100 * c:.0f}%' for c in browser)}" if browser else ""))
    loads = "; ".join(" ".join(f"{v:.2f}" for v in la) for la in figs["load"])
    say(f"  machine: {os.cpu_count()} cores, load average (1, 5, 15 min) {' '.join(f'{v:.2f}' for v in load_start)} "
        f"at the start, after each round {loads} (other processes share these cores)")
    verdict = "within" if figs["within_noise"] else "NOT within"
    say(f"  verdict: the dashboard's effect ({100 * (figs['ratio_median'] - 1):+.1f} %) is {verdict} the noise "
        f"of the runs without it ({100 * figs['noise_max_deviation']:.1f} %)")


def run_dashboard(frames: Path, ns: Any) -> int:
    load_start = os.getloadavg()
    rounds: list[DashboardRound] = []
    failure = ""
    try:
        for r in range(ns.rounds):
            say(f"round {r + 1} of {ns.rounds}")
            rounds.append(dashboard_round(frames, ns.fps, ns.seconds, ns.min_confidence, ns.page))
    except (AssertionError, ServiceStartError) as e:
        failure = f"the pipeline did not fly: {e}"
    except RuntimeError as e:  # the dashboard or its page
        failure = str(e)
    if rounds:  # the rounds measured are reported even when a later one failed
        figs = dashboard_figures(rounds)
        report_dashboard(figs, ns.fps, ns.seconds, load_start)
        if ns.json is not None:
            ns.json.write_text(json.dumps({"fps": ns.fps, "seconds": ns.seconds, "failure": failure, **figs},
                                          indent=2, default=str))
    if failure:
        sys.stderr.write(f"omnirace bench e2e: round {len(rounds) + 1} of {ns.rounds}: {failure}\n")
        return 1
    return 0


@dataclass(frozen=True)
class E2eConfig:
    video: Path = option(DEFAULT_VIDEO, "a video with one hand")
    fps: float = option(30.0, "capture rate (the video's frames replayed at it)")
    seconds: float = option(10.0, "measured time of each round's pipeline and baseline (after a 2 s warm-up each)")
    rounds: int = option(3, "rounds of pipeline then baseline, each with freshly started services; the ratio is the "
                            "median of the rounds' (robust to a burst of load from outside hitting one of them)")
    min_confidence: float = option(0.5, "gesture threshold and grammar min_confidence for the run (the shipped 0.8 "
                                        "hovers on the videos' hand with the current model)")
    no_baseline: bool = option(False, "skip the single-process baseline")
    dashboard: bool = option(False, "measure the dashboard's cost instead of the one-process baseline: each round "
                                    "flies once, without the dashboard, with it and a page open, without it again")
    page: PageKind = option(PageKind.AUTO, "with --dashboard, what opens the page: headless Chromium (Debian's, "
                                           "through Playwright), a WebSocket client that acknowledges images as "
                                           "the page does, or auto (Chromium when it can be driven here)")
    json: Path | None = option(None, "also write the figures to this JSON file")

    def validate(self) -> None:
        if not self.video.is_file():
            raise ConfigError(f"--video {self.video}: no such file")
        if not 1 <= self.fps <= 120 or self.seconds <= 0 or not 1 <= self.rounds <= 20:
            raise ConfigError("--fps must be 1..120, --seconds positive and --rounds 1..20")
        if self.dashboard and importlib.util.find_spec("aiohttp") is None:
            raise ConfigError(f"--dashboard {needs('aiohttp')}")
        if self.dashboard and self.page is PageKind.CHROMIUM and chromium_missing():
            raise ConfigError(f"--page chromium: {chromium_missing()}")


def main(argv: list[str] | None = None) -> int:
    _p, ns = parse(E2eConfig, "bench e2e", argv, __doc__, raw_description=True)
    logging.basicConfig(level=logging.WARNING)
    with tempfile.TemporaryDirectory(prefix="omnirace-e2e-") as tmp:
        frames = Path(tmp) / "frames"
        frames.mkdir()
        n = extract_frames(ns.video, frames)
        say(f"{n} frames of {ns.video.name}")
        if ns.dashboard:
            return run_dashboard(frames, ns)
        parts: list[tuple[PipelineResult, Baseline | None]] = []
        base_load = float("nan")
        try:
            for r in range(ns.rounds):
                if ns.rounds > 1:
                    say(f"round {r + 1} of {ns.rounds}")
                with pipeline(frames, ns.fps, ns.min_confidence) as (rig, _op, watch):
                    say(f"measuring {ns.seconds:g} s ...")
                    res = measure(rig, watch, ns.seconds)
                    base: Baseline | None = None
                    if not ns.no_baseline:
                        # the services go; the simulated copter stays in the air for the baseline to fly
                        for name in SERVICES[:-1]:
                            rig.procs[name].terminate()
                        say(f"baseline: the same stages in one process, flying the same sim, {ns.seconds:g} s ...")
                        assert rig.tap is not None
                        base = baseline(frames, ns.fps, ns.seconds, rig.tap, ns.min_confidence)
                        base_load = os.getloadavg()[0]
                    parts.append((res, base))
        except (AssertionError, ServiceStartError) as e:
            sys.stderr.write(f"omnirace bench e2e: the pipeline did not fly: {e}\n")
            return 1
        except RuntimeError as e:  # the baseline's: its copter or arbiter not where the pipeline left them
            sys.stderr.write(f"omnirace bench e2e: {e}\n")
            return 1
    bases = [b for _, b in parts if b is not None]
    figures = report(merge_results([r for r, _ in parts]), merge_baselines(bases) if bases else None, ns.fps,
                     base_load, round_ratios=[round_ratio(r, b) for r, b in parts if b is not None])
    if ns.json is not None:
        ns.json.write_text(json.dumps(figures, indent=2, default=str))
    return 0
