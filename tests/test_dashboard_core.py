"""The dashboard's pure core on a fake clock: what the page shows, when each page gets it, the console's Commands."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from common.geometry import matrix_to_quaternion, rot_z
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
    HandLandmark,
    Header,
    LinkState,
    Outcome,
    PalmPose,
    ServiceState,
    ServiceStatus,
    Setpoint,
    Telemetry,
    decode,
    encode,
)
from common.track import Gate, Track
from services.dashboard.core import (
    ACK_TIMEOUT_S,
    COMMAND_RATE_HZ,
    REFRESH_S,
    ClientFeed,
    ConsoleRequests,
    DashboardState,
    Trajectory,
    palm_overlay,
)

WALL = 1_700_000_000.0


class Clock:
    def __init__(self, t: float = 100.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


def hdr(seq: int) -> Header:
    return Header(seq=seq, capture_time=WALL + seq, stamps={"x": WALL + seq})


def hand(seq: int = 1, quaternion=(1.0, 0.0, 0.0, 0.0), z: float = 0.45) -> Hand:
    px = np.zeros((21, 2), dtype=np.float32)
    px[:] = (300.0, 200.0)
    px[HandLandmark.WRIST] = (300.0, 300.0)
    px[HandLandmark.INDEX_MCP] = (270.0, 240.0)  # 60 px from the wrist's... roughly
    px[HandLandmark.PINKY_MCP] = (330.0, 240.0)
    return Hand(header=hdr(seq), detected=True, handedness=Handedness.RIGHT, score=0.9, image_width=640,
                image_height=480, landmarks_px=Array.of(px), depth_source=DepthSource.PALM_SIZE,
                pose=PalmPose(valid=True, quaternion=list(quaternion), roll=0.1, pitch=0.2, yaw=-0.3,
                              position=[0.01, 0.02, z]))


def telemetry(seq: int = 1, *, down: float = -2.0, outcomes=(), epoch: int = 77, has_position: bool = True,
              north: float = 1.0, east: float = 2.0) -> Telemetry:
    return Telemetry(header=hdr(seq), link=LinkState.CONNECTED, armed=True, mode="GUIDED", airborne=True,
                     has_position=has_position, position_ned=[north, east, down], velocity_ned=[3.0, 4.0, -1.0],
                     attitude=[0.0, 0.0, math.radians(-90)], battery_voltage=12.4, battery_remaining=81,
                     heartbeat_age=0.1, following="arbiter", outcomes=list(outcomes), control_epoch=epoch)


def arbiter_cmd(seq: int, state: str = "CONTROL", note: str = "flying") -> Command:
    return Command(header=hdr(seq), source=CommandSource.ARBITER, session=5, state=state, note=note, speed=3,
                   setpoint=Setpoint(forward=1.25, right=-0.5, down=0.25, yaw_rate=0.125))


def status(service: str, received: int, published: int, pid: int = 10, state=ServiceState.RUNNING,
           **details) -> ServiceStatus:
    return ServiceStatus(header=hdr(1), service=service, vehicle="v", state=state, pid=pid, uptime=5.0,
                         received=received, published=published, rejected=2, errors=0, last_error="bad payload",
                         details=details)


def outcome(cid: int, ok: bool, source=CommandSource.ARBITER, action=Action.TAKEOFF, message="m", t=WALL):
    return Outcome(command_id=cid, source=source, action=action, ok=ok, message=message, time=t)


# ---------------------------------------------------------------------------------------------------------
# What the page shows


def test_view_shows_gesture_arbiter_demand_and_vehicle_from_the_latest_messages():
    clock = Clock()
    s = DashboardState("v1", clock=clock)
    s.on_gesture(Gesture(header=hdr(4), label=GestureLabel.FIVE, confidence=0.93,
                         probabilities={GestureLabel.FIVE: 0.93, GestureLabel.FOUR: 0.05}))
    s.on_command(arbiter_cmd(8))
    s.on_telemetry(telemetry(3, down=-2.346))
    clock.t += 0.25
    v = s.view()
    json.dumps(v, allow_nan=False)  # what the server sends
    assert v["vehicle_id"] == "v1"
    assert v["gesture"]["label"] == "five" and v["gesture"]["confidence"] == 0.93 and v["gesture"]["seq"] == 4
    assert v["gesture"]["probabilities"][0] == ["five", 0.93]
    assert v["gesture"]["age_s"] == 0.25
    a = v["arbiter"]
    assert (a["state"], a["note"], a["speed"], a["seq"]) == ("CONTROL", "flying", 3, 8)
    assert a["demand"] == {"vx": 1.25, "vy": -0.5, "vz": 0.25, "yaw_rate": 0.125}
    veh = v["vehicle"]
    assert veh["altitude_m"] == 2.35 and veh["seq"] == 3  # up is minus down
    assert veh["speed_ms"] == pytest.approx(math.sqrt(26), abs=0.01) and veh["ground_speed_ms"] == 5.0
    assert veh["climb_ms"] == 1.0 and veh["heading_deg"] == 270.0
    assert (veh["link"], veh["mode"], veh["armed"], veh["battery_v"], veh["battery_pct"]) == \
        ("connected", "GUIDED", True, 12.4, 81)


def test_altitude_is_unknown_without_a_position_estimate():
    s = DashboardState(clock=Clock())
    s.on_telemetry(telemetry(has_position=False))
    v = s.view()["vehicle"]
    assert v["altitude_m"] is None and v["position_ned"] is None


def test_outcomes_are_kept_once_each_newest_first_and_the_arbiters_last_refusal_is_named():
    s = DashboardState(clock=Clock())
    first = outcome(1, True, message="armed")
    refused = outcome(2, False, message="takeoff refused: Need Position Estimate", t=WALL + 1)
    s.on_telemetry(telemetry(1, outcomes=[first]))
    s.on_telemetry(telemetry(2, outcomes=[first, refused]))  # flightlink repeats its latest few
    s.on_telemetry(telemetry(3, outcomes=[first, refused, outcome(9, False, CommandSource.CONSOLE, t=WALL + 2)]))
    v = s.view()
    assert [o["command_id"] for o in v["vehicle"]["outcomes"]] == [9, 2, 1]
    assert v["arbiter"] is None  # no arbiter Command and no arbiter status yet
    s.on_command(arbiter_cmd(1))
    assert s.view()["arbiter"]["last_refusal"] == {"action": "takeoff",
                                                   "message": "takeoff refused: Need Position Estimate",
                                                   "at": WALL + 1}


def test_the_arbiters_reasons_are_listed_when_they_change():
    s = DashboardState(clock=Clock())
    for seq, (state, note) in enumerate([("FLYING", "ready"), ("FLYING", "ready"), ("CONTROL", "flying"),
                                         ("FLYING", "hover: gesture okay")], 1):
        s.on_command(arbiter_cmd(seq, state, note))
    notes = s.view()["arbiter"]["notes"]
    assert [(n["state"], n["note"]) for n in notes] == [("FLYING", "hover: gesture okay"), ("CONTROL", "flying"),
                                                        ("FLYING", "ready")]


def test_arbiter_status_details_add_the_last_action_and_the_grammar_progress_when_reported():
    s = DashboardState(clock=Clock())
    assert s.view()["arbiter"] is None
    s.on_status(status("arbiter", 1, 1, last_action="takeoff", last_action_why="okay -> one",
                       pending_action="", grammar={"sequence": ["okay"], "next": {"two": "land"},
                                                   "cooldown_s": float("nan")}))
    a = s.view()["arbiter"]
    assert a["last_action"] == "takeoff" and a["last_action_why"] == "okay -> one"
    assert a["grammar"] == {"sequence": ["okay"], "next": {"two": "land"}, "cooldown_s": None, "age_s": 0.0}
    json.dumps(a, allow_nan=False)


def test_the_grammars_cooldown_and_window_count_down_between_two_status_replies():
    clock = Clock()
    s = DashboardState(clock=clock)
    s.on_status(status("arbiter", 1, 1, grammar={"sequence": ["rock"], "next": {"one": "speed 1"},
                                                 "cooldown_s": 0.5, "window_s": 1.5, "holding": None}))
    clock.t += 0.3
    g = s.view()["arbiter"]["grammar"]
    assert (g["cooldown_s"], g["window_s"], g["age_s"]) == (0.2, 1.2, 0.3)
    clock.t += 0.5
    g = s.view()["arbiter"]["grammar"]
    assert (g["cooldown_s"], g["window_s"]) == (0.0, 0.7)  # never below zero
    assert g["sequence"] == ["rock"] and g["next"] == {"one": "speed 1"}


def test_a_tracks_gates_are_in_the_view_numbered_with_the_ends_of_their_opening():
    track = Track("two", "a test track", (Gate((6.0, 0.0, -2.0), 0.0, 2.0, 2.0), Gate((12.0, 3.0, -2.5), 90.0, 4.0, 1.5)))
    v = DashboardState(track=track, clock=Clock()).view()["track"]
    assert v["name"] == "two" and [g["number"] for g in v["gates"]] == [1, 2]
    first, second = v["gates"]
    # flown through northwards, the opening spans west to east; eastwards, north to south
    assert first["centre"] == [6.0, 0.0] and first["ends"] == [[6.0, -1.0], [6.0, 1.0]]
    assert second["ends"] == [[14.0, 3.0], [10.0, 3.0]]
    assert (second["yaw_deg"], second["width"], second["height"], second["down"]) == (90.0, 4.0, 1.5, -2.5)
    assert DashboardState(clock=Clock()).view()["track"] is None


def test_hand_view_has_landmarks_palm_axes_and_distance():
    s = DashboardState(clock=Clock())
    s.on_hand(hand(z=0.4567))
    h = s.view()["hand"]
    assert len(h["landmarks"]) == 21 and h["landmarks"][HandLandmark.WRIST] == [300.0, 300.0]
    assert h["distance_m"] == 0.457 and h["depth_source"] == "palm_size" and (h["width"], h["height"]) == (640, 480)
    assert h["palm"]["centre"] == [300.0, 260.0]
    s.on_hand(Hand(header=hdr(2), detected=False))
    h = s.view()["hand"]
    assert not h["detected"] and h["landmarks"] is None and h["palm"] is None and h["distance_m"] is None


def test_palm_axes_are_the_rotations_columns_in_the_image_plane_scaled_to_the_palm():
    # the palm's size in the image: the mean of wrist->index MCP and wrist->pinky MCP, here both sqrt(30²+60²)
    size = math.hypot(30, 60)
    flat = palm_overlay(hand(quaternion=(1.0, 0.0, 0.0, 0.0)))
    assert flat is not None
    cx, cy = flat["centre"]
    (xx, xy), (yx, yy), (zx, zy) = flat["axes"]
    assert (xx - cx, xy - cy) == pytest.approx((0.8 * size, 0.0), abs=0.1)  # X: image right
    assert (yx - cx, yy - cy) == pytest.approx((0.0, 0.8 * size), abs=0.1)  # Y: image down
    assert (zx, zy) == pytest.approx((cx, cy), abs=0.1)  # Z: straight into the image, no length on screen
    turned = palm_overlay(hand(quaternion=tuple(matrix_to_quaternion(rot_z(math.pi / 2)))))
    assert turned is not None
    (xx, xy), _, _ = turned["axes"]
    assert (xx - cx, xy - cy) == pytest.approx((0.0, 0.8 * size), abs=0.1)  # X turned onto image down
    invalid = Hand(header=hdr(3), detected=True, landmarks_px=Array.of(np.zeros((21, 2), np.float32)),
                   pose=PalmPose(valid=False, reason="no depth at wrist"))
    assert palm_overlay(invalid) is None


def test_trajectory_is_bounded_spaced_and_given_to_each_page_from_its_cursor():
    t = Trajectory(max_points=5, min_step_m=0.1)
    assert t.add(0.0, 0.0) and not t.add(0.05, 0.0)  # closer than the step: not a new point
    for i in range(1, 4):
        t.add(float(i), 0.0)
    pts, cursor, reset = t.since(0)
    assert pts == [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]] and cursor == 4 and not reset
    t.add(4.0, 0.0)
    t.add(5.0, 0.0)
    pts, cursor2, reset = t.since(cursor)
    assert pts == [[4.0, 0.0], [5.0, 0.0]] and cursor2 == 6 and not reset
    for i in range(6, 12):
        t.add(float(i), 0.0)
    pts, cursor3, reset = t.since(cursor2)  # the page's points were dropped meanwhile: it starts again
    assert reset and len(pts) == 5 and pts[0] == [7.0, 0.0] and cursor3 == 12
    assert t.since(99)[2]  # a cursor from a previous run of the dashboard


def test_telemetry_positions_feed_the_trajectory():
    s = DashboardState(clock=Clock(), trajectory_step_m=0.5)
    for i, north in enumerate([0.0, 0.1, 1.0, 2.0]):
        s.on_telemetry(telemetry(i + 1, north=north, east=0.0))
    s.on_telemetry(telemetry(9, has_position=False, north=50.0))
    pts, _, _ = s.trajectory.since(0)
    assert pts == [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]


def test_a_service_that_disappears_is_gone_and_rates_come_from_its_counters():
    clock = Clock()
    s = DashboardState(services=["capture", "gesture"], clock=clock)
    by_name = lambda: {x["name"]: x for x in s.view()["services"]}  # noqa: E731
    assert by_name()["capture"]["health"] == "absent" and by_name()["capture"]["alive"] is None
    s.service_alive("gesture", True)
    s.on_status(status("gesture", 100, 50))
    clock.t += 2.0
    s.on_status(status("gesture", 160, 80))
    g = by_name()["gesture"]
    assert g["health"] == "ok" and g["rx_hz"] == 30.0 and g["tx_hz"] == 15.0
    assert (g["rejected"], g["last_error"], g["state"]) == (2, "bad payload", "running")
    clock.t += 1.0
    s.service_alive("gesture", False)
    clock.t += 0.5
    g = by_name()["gesture"]
    assert g["health"] == "gone" and g["alive"] is False and g["since_s"] == 0.5
    s.service_alive("gesture", True)
    s.on_status(status("gesture", 5, 1, pid=11))  # a new process: its counters start again
    g = by_name()["gesture"]
    assert g["health"] == "ok" and g["rx_hz"] is None
    s.on_status(status("gesture", 6, 1, pid=11, state=ServiceState.DEGRADED))
    assert by_name()["gesture"]["health"] == "degraded"
    clock.t += 1.0
    s.on_status(status("gesture", 35, 11, pid=11))  # a second after its first reply (5 in, 1 out)
    clock.t += 0.2  # a reply soon after (the arbiter's is asked for five times a second): the rates stay
    s.on_status(status("gesture", 37, 11, pid=11))
    g = by_name()["gesture"]
    assert (g["rx_hz"], g["tx_hz"], g["received"]) == (30.0, 10.0, 37)
    s.service_alive("recorder", True)  # not listed at start, shown once seen
    s.service_alive("dashboard", True)  # itself: the page is its proof of life
    assert [x["name"] for x in s.view()["services"]] == ["capture", "gesture", "recorder"]


def test_stream_rates_fall_to_zero_when_a_stream_stops():
    clock = Clock()
    s = DashboardState(clock=clock)
    for _ in range(31):
        s.on_hand(hand())
        clock.t += 1 / 30
    assert s.view()["rates"]["hand"] == pytest.approx(30.0, abs=0.5)
    clock.t += 1.5
    assert s.view()["rates"]["hand"] == 0.0


def test_an_image_is_made_only_for_a_watching_page_and_at_most_image_hz():
    clock = Clock()
    s = DashboardState(image_hz=5.0, clock=clock)
    frame = Frame(header=hdr(1), source="synthetic", width=4, height=2, color_format=ColorFormat.JPEG,
                  jpeg=b"\xff\xd8...")
    s.on_frame(frame)
    assert not s.want_image()  # nobody watches
    s.viewers = 1
    assert s.want_image()
    s.on_image(b"jpeg", 4, 2, frame.header.seq)
    clock.t += 0.1
    assert not s.want_image()
    clock.t += 0.1
    assert s.want_image()
    v = s.view()
    assert v["image"]["id"] == 1 and v["image"]["bytes"] == 4 and v["frame"]["format"] == "jpeg"


def test_every_change_raises_the_version():
    s = DashboardState(clock=Clock())
    versions = [s.version]
    for feed in (lambda: s.on_hand(hand()), lambda: s.on_command(arbiter_cmd(1)), lambda: s.on_telemetry(telemetry()),
                 lambda: s.service_alive("gesture", True), lambda: s.on_status(status("gesture", 1, 1))):
        feed()
        versions.append(s.version)
    assert versions == sorted(set(versions))
    s.service_alive("gesture", True)  # no change
    assert s.version == versions[-1]


# ---------------------------------------------------------------------------------------------------------
# Each page's feed


def test_state_goes_at_most_update_hz_only_when_changed_and_at_least_once_a_refresh():
    f = ClientFeed(update_hz=10.0, image_hz=5.0)
    assert f.state_due(0.0, 1)
    f.sent_state(0.0, 1, 0)
    assert not f.state_due(0.05, 2)  # changed, but too soon
    assert f.wait_s(0.05, 2, 0) == pytest.approx(0.05)
    assert f.state_due(0.1, 2)
    f.sent_state(0.1, 2, 0)
    assert not f.state_due(0.5, 2)  # nothing changed
    assert f.state_due(0.1 + REFRESH_S, 2)  # but the page hears from us once a refresh period


def test_an_image_waits_for_the_pages_acknowledgement_of_the_last_one():
    f = ClientFeed(update_hz=20.0, image_hz=10.0)
    assert not f.image_due(0.0, 0)  # no image yet
    assert f.image_due(0.0, 1)
    f.sent_image(0.0, 1)
    assert not f.image_due(0.5, 1)  # the same image is never sent twice
    assert not f.image_due(0.5, 2)  # a slow page: not acknowledged yet
    f.ack()
    assert f.image_due(0.5, 2)
    f.sent_image(0.5, 2)
    f.ack()
    assert not f.image_due(0.55, 3)  # acknowledged at once, but image_hz caps it
    assert f.image_due(0.6, 3)
    f.sent_image(0.6, 3)
    assert f.image_due(0.6 + ACK_TIMEOUT_S, 4)  # an acknowledgement that never came holds nothing back for ever


# ---------------------------------------------------------------------------------------------------------
# The console


def console(clock: Clock, wall: Clock) -> ConsoleRequests:
    return ConsoleRequests(timeout_s=5.0, clock=clock, wall=wall, session=1234, first_command_id=500)


def test_hover_is_a_fresh_console_command_repeated_with_one_id_until_flightlink_answers():
    clock, wall = Clock(10.0), Clock(WALL)
    c = console(clock, wall)
    c.on_telemetry(telemetry(epoch=4242))
    ok, text = c.request(Action.HOVER)
    assert ok and "#500" in text
    sent = []
    for _ in range(6):
        cmd = c.due()
        if cmd is not None:
            sent.append(cmd)
        clock.t += 0.025
        wall.t += 0.025
    assert len(sent) == 3  # 20 Hz, polled at 40 Hz
    for cmd in sent:
        again = decode(encode(cmd), Command)  # valid on the wire
        assert again.source is CommandSource.CONSOLE and again.session == 1234 and again.action is Action.HOVER
        assert again.command_id == 500 and again.control_epoch == 4242
        assert again.header.capture_time == max(again.header.stamps.values())  # published now: fresh
    assert [c.header.seq for c in sent] == [1, 2, 3]
    assert sent[1].header.capture_time - sent[0].header.capture_time == pytest.approx(1 / COMMAND_RATE_HZ, abs=1e-6)
    ok, text = c.request(Action.LAND, confirmed=True)
    assert not ok and "still waiting" in text
    assert not c.on_telemetry(telemetry(outcomes=[outcome(500, True, CommandSource.ARBITER, Action.HOVER)]))
    assert c.on_telemetry(telemetry(outcomes=[outcome(500, True, CommandSource.CONSOLE, Action.HOVER,
                                                      message="hovering in GUIDED")]))
    assert c.pending is None and c.due() is None
    v = c.view()
    assert v["pending"] is None
    assert v["answers"][0] | {"at": None} == {"action": "hover", "command_id": 500, "ok": True,
                                              "message": "hovering in GUIDED", "at": None}


def test_land_needs_confirmation_and_the_console_sends_nothing_else():
    c = console(Clock(), Clock(WALL))
    ok, text = c.request(Action.LAND)
    assert not ok and "confirmation" in text and c.pending is None
    ok, text = c.request(Action.ARM, confirmed=True)
    assert not ok and c.pending is None
    ok, _ = c.request(Action.LAND, confirmed=True)
    assert ok
    cmd = c.due()
    assert cmd is not None and cmd.action is Action.LAND and cmd.command_id == 500


def test_a_request_without_an_answer_ends_after_the_timeout_saying_so():
    clock = Clock()
    s = DashboardState(clock=clock, console=console(clock, Clock(WALL)))
    assert s.console_request(Action.HOVER)[0]
    assert s.console_due() is not None
    clock.t += 5.01
    before = s.version
    assert s.console_due() is None
    assert s.version > before  # the page is told
    answer = s.view()["console"]["answers"][0]
    assert not answer["ok"] and "no answer from flightlink within 5 s" in answer["message"]
    ok, _ = s.console_request(Action.HOVER)
    assert ok and s.console.pending is not None and s.console.pending.command_id == 501


def test_the_answer_reaches_the_view_through_telemetry():
    clock = Clock()
    s = DashboardState(clock=clock, console=console(clock, Clock(WALL)))
    s.console_request(Action.HOVER)
    assert s.view()["console"]["pending"]["action"] == "hover"
    s.on_telemetry(telemetry(outcomes=[outcome(500, False, CommandSource.CONSOLE, Action.HOVER,
                                               message="hover: not switching back from LOITER")]))
    v = s.view()["console"]
    assert v["pending"] is None and v["answers"][0]["message"] == "hover: not switching back from LOITER"
