"""`omnirace bench soak`: the whole pipeline for minutes at 30 fps; memory and queue growth of each service.

The same rig as `omnirace bench e2e` (six processes, the copter flown into CONTROL, then a real video's hand
flying it, looped). Every few seconds the resident memory of each service is read from /proc; the glass-to-
MAVLink latency is kept per minute. A queue anywhere shows as latency that grows from one minute to the next
and as frames reaching the set-points at a lower rate than they are captured; a leak as memory that grows.
Targets: growth under 20 MB per service over 10 minutes, no queue growth.
"""

from __future__ import annotations

import json
import logging
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.config import ConfigError, option
from tools.bench.e2e import (
    DEFAULT_VIDEO,
    SERVICES,
    PipelineResult,
    extract_frames,
    fmt,
    measure,
    pipeline,
    say,
    summary_ms,
)
from tools.options import parse

MEMORY_TARGET_MB = 20.0


def analyse(res: PipelineResult, fps: float, window_s: float = 60.0) -> dict[str, Any]:
    """Memory growth per service and latency per window, from one measured run."""
    memory = {}
    for s in SERVICES:
        samples = [(t, m) for t, m in res.rss_mb.get(s, []) if math.isfinite(m)]
        if not samples:
            memory[s] = {"n": 0}
            continue
        first, last = samples[0][1], samples[-1][1]
        memory[s] = {"n": len(samples), "start_mb": round(first, 1), "end_mb": round(last, 1),
                     "max_mb": round(max(m for _, m in samples), 1), "growth_mb": round(last - first, 1)}
    t0 = min((t.capture for t in res.traces), default=0.0)
    windows: dict[int, list[float]] = {}
    for t in res.traces:
        windows.setdefault(int((t.capture - t0) // window_s), []).append(t.written - t.capture)
    per_window = [{"window": i, **summary_ms(v), "traced_per_s": round(len(v) / window_s, 1)}
                  for i, v in sorted(windows.items())]
    medians = [w["median"] for w in per_window if w.get("n")]
    growth = (medians[-1] - medians[0]) if len(medians) >= 2 else 0.0
    frames_traced = len({t.capture for t in res.traces})
    order = ("capture", "handpose", "arbiter")
    out_of_order = sum(1 for t in res.traces
                       if not t.capture <= t.stamps[order[0]] <= t.stamps[order[1]] <= t.stamps[order[2]] <= t.written)
    return {
        "out_of_order": out_of_order,
        "seconds": res.seconds, "fps": fps, "memory": memory, "latency_windows": per_window,
        "latency_median_growth_ms": round(growth, 2),
        "captured_per_s": round(res.frames_published / res.seconds, 2) if res.seconds else 0.0,
        "traced_per_s": round(frames_traced / res.seconds, 2) if res.seconds else 0.0,
        "glass_to_mavlink_ms": summary_ms([t.written - t.capture for t in res.traces]),
        "statuses": res.statuses, "vehicle": res.vehicle,
    }


def run(minutes: float, fps: float = 30.0, video: Path = DEFAULT_VIDEO, min_confidence: float = 0.5,
        sample_every: float = 10.0) -> dict[str, Any]:
    """One soak; returns the figures of `analyse` (raises AssertionError if the pipeline does not fly)."""
    with tempfile.TemporaryDirectory(prefix="omnirace-soak-") as tmp:
        frames = Path(tmp) / "frames"
        frames.mkdir()
        n = extract_frames(video, frames)
        say(f"{n} frames of {video.name}, looped at {fps:g} fps for {minutes:g} min")
        with pipeline(frames, fps, min_confidence) as (rig, _op, watch):
            res = measure(rig, watch, minutes * 60.0, sample_every=sample_every)
            alive = {s: rig.procs[s].proc.poll() is None for s in SERVICES}
    out = analyse(res, fps, window_s=60.0 if minutes >= 2 else max(5.0, minutes * 60 / 3))
    out["alive_at_end"] = alive
    return out


def report(fig: dict[str, Any]) -> bool:
    say("")
    say(f"omnirace bench soak: {fig['seconds'] / 60:.1f} min at {fig['fps']:g} fps, 6 processes")
    say("  resident memory (MB): start -> end (growth), max")
    ok_mem = True
    for s, m in fig["memory"].items():
        if not m.get("n"):
            say(f"    {s:11s} no samples")
            ok_mem = False
            continue
        flag = "" if m["growth_mb"] < MEMORY_TARGET_MB else "   <-- over the target"
        ok_mem &= m["growth_mb"] < MEMORY_TARGET_MB
        say(f"    {s:11s} {m['start_mb']:7.1f} -> {m['end_mb']:7.1f} ({m['growth_mb']:+6.1f}), max {m['max_mb']:7.1f}{flag}")
    say("  glass-to-MAVLink per window:")
    for w in fig["latency_windows"]:
        say(f"    window {w['window']:2d}: {fmt(w)}, {w['traced_per_s']} frames/s traced")
    say(f"  overall: {fmt(fig['glass_to_mavlink_ms'])}")
    say(f"  frames: {fig['captured_per_s']} /s captured, {fig['traced_per_s']} /s traced to a set-point on the wire")
    say(f"  median latency change first -> last window: {fig['latency_median_growth_ms']:+.2f} ms")
    say(f"  services alive at the end: {', '.join(s for s, a in fig['alive_at_end'].items() if a) or 'none'}")
    say(f"  vehicle at the end: {fig['vehicle']}")
    # a queue that grows makes each window slower than all before it; a shared machine makes them wander
    wins = [w for w in fig["latency_windows"] if w.get("n")]
    no_queue = len(wins) < 2 or (wins[-1]["median"] <= max(w["median"] for w in wins[:-1]) + 10.0
                                 and wins[-1]["traced_per_s"] >= 0.9 * wins[0]["traced_per_s"])
    all_alive = all(fig["alive_at_end"].values())
    say(f"  targets: memory growth < {MEMORY_TARGET_MB:g} MB each: {'met' if ok_mem else 'NOT met'}; "
        f"no queue growth (last window's median within 10 ms of the earlier windows' worst, its traced rate "
        f">= 90 % of the first's): {'met' if no_queue else 'NOT met'}; "
        f"all services alive: {'yes' if all_alive else 'NO'}")
    return ok_mem and no_queue and all_alive


@dataclass(frozen=True)
class SoakConfig:
    minutes: float = option(10.0, "measured duration (after a 2 s warm-up)")
    fps: float = option(30.0, "capture rate")
    video: Path = option(DEFAULT_VIDEO, "a video with one hand, looped")
    min_confidence: float = option(0.5, "gesture threshold and grammar min_confidence for the run (see omnirace "
                                        "bench e2e)")
    sample_every: float = option(10.0, "seconds between memory samples")
    json: Path | None = option(None, "also write the figures to this JSON file")

    def validate(self) -> None:
        if not self.video.is_file():
            raise ConfigError(f"--video {self.video}: no such file")
        if self.minutes <= 0 or not 1 <= self.fps <= 120 or self.sample_every <= 0:
            raise ConfigError("--minutes and --sample-every must be positive, --fps 1..120")


def main(argv: list[str] | None = None) -> int:
    _p, ns = parse(SoakConfig, "bench soak", argv, __doc__, raw_description=True)
    logging.basicConfig(level=logging.WARNING)
    try:
        fig = run(ns.minutes, ns.fps, ns.video, ns.min_confidence, ns.sample_every)
    except AssertionError as e:
        say(f"omnirace bench soak: the pipeline did not fly: {e}")
        return 1
    report(fig)
    if ns.json is not None:
        ns.json.write_text(json.dumps(fig, indent=2, default=str))
    return 0
