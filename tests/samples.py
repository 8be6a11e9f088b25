"""One deterministic, fully populated instance of every message type (no clocks, no randomness)."""

from __future__ import annotations

import numpy as np

from common.messages import (
    Action,
    Array,
    ColorFormat,
    Command,
    CommandSource,
    DepthSource,
    Frame,
    Gesture,
    GestureLabel,
    Hand,
    Handedness,
    Header,
    Intrinsics,
    LinkState,
    Message,
    Outcome,
    PalmPose,
    ServiceState,
    ServiceStatus,
    Setpoint,
    Telemetry,
)


def header(seq: int = 7) -> Header:
    return Header(seq=seq, capture_time=1_700_000_000.25, stamps={"capture": 1_700_000_000.26, "handpose": 1_700_000_000.27})


def samples() -> list[Message]:
    w, h = 64, 48
    color = (np.arange(h * w * 3) % 251).astype(np.uint8).reshape(h, w, 3)
    depth = (np.arange(h * w) % 4000).astype(np.uint16).reshape(h, w)
    px = np.linspace(0, 40, 42, dtype=np.float32).reshape(21, 2)
    m = np.linspace(-0.1, 0.5, 63, dtype=np.float32).reshape(21, 3)
    return [
        Frame(header=header(), source="synthetic", width=w, height=h, color_format=ColorFormat.BGR8, color=Array.of(color),
              depth=Array.of(depth), depth_scale=0.001,
              intrinsics=Intrinsics(width=w, height=h, fx=50.0, fy=50.0, cx=32.0, cy=24.0)),
        Frame(header=header(8), source="video:x.mp4", width=w, height=h, color_format=ColorFormat.JPEG, jpeg=b"\xff\xd8 jpeg"),
        Hand(header=header(), detected=True, handedness=Handedness.RIGHT, score=0.93, image_width=w, image_height=h,
             landmarks_px=Array.of(px), landmarks_m=Array.of(m), valid=Array.of(np.arange(21) % 3 > 0),
             depth_source=DepthSource.DEPTH,
             pose=PalmPose(valid=True, quaternion=[0.5, 0.5, 0.5, 0.5], roll=0.1, pitch=-0.2, yaw=0.3,
                           position=[0.01, -0.02, 0.45])),
        Hand(header=header(9), detected=False),
        Gesture(header=header(), label=GestureLabel.THUMBS_UP, confidence=0.875,
                probabilities={GestureLabel.THUMBS_UP: 0.875, GestureLabel.NONE: 0.125}, handedness=Handedness.LEFT),
        Command(header=header(), source=CommandSource.ARBITER, action=Action.TAKEOFF, command_id=3,
                setpoint=Setpoint(forward=1.5, right=-0.5, down=0.25, yaw_rate=0.125), height=2.0, speed=3,
                state="CONTROL", note="speed 3"),
        Telemetry(header=header(), link=LinkState.CONNECTED, armed=True, mode="GUIDED", mode_number=4, airborne=True,
                  has_position=True, position_ned=[1.0, 2.0, -2.0], velocity_ned=[0.5, 0.0, 0.0],
                  attitude=[0.0, 0.1, 1.5], battery_voltage=12.5, battery_remaining=87, heartbeat_age=0.25,
                  status_text="Arming motors", following="arbiter",
                  outcomes=[Outcome(command_id=3, source=CommandSource.ARBITER, action=Action.TAKEOFF, ok=False,
                                    message="takeoff refused: Need Position Estimate", time=1_700_000_001.5)]),
        ServiceStatus(header=header(), service="gesture", vehicle="drone1", state=ServiceState.RUNNING, pid=1234,
                      uptime=12.5, received=10, published=9, rejected=1, last_error="bad payload",
                      details={"model": "mlp", "fps": 29.5}),
    ]
