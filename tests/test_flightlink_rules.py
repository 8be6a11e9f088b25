"""flightlink's safety rules on a fake clock: Commands that expire and cannot be replayed, the control epoch and
the interruptions that change it, not fighting whoever else took the vehicle, the silence clock from the start,
and the bounded set-point rate."""

from __future__ import annotations

import threading

from common.mavlink import CopterMode
from common.messages import Action, Header, LinkState
from services.flightlink import procedures
from services.flightlink.controller import RateCap
from services.flightlink.gate import BurstLog, Gate, Refusal, Silence, needs_consent
from services.flightlink.procedures import Requesting
from services.flightlink.setpoints import Limits
from services.flightlink.vehicle import Authority, VehicleState
from services.sim.core import Copter
from tests.test_flightlink_core import ARB, CON, EPOCH, GATE, WALL0, CoreAutopilot, Sender, feed, gate, send

GUIDED_N, LOITER_N, LAND_N = CopterMode.GUIDED.number, CopterMode.LOITER.number, CopterMode.LAND.number


# ---------------------------------------------------------------------------------------------------------
# Commands that expire and cannot be replayed


def test_a_replayed_command_is_refused_and_refreshes_nothing() -> None:
    g, arb = gate(hover_after_s=0.3, land_after_s=5.0), Sender(ARB)
    first = arb(at=0.0, forward=1.0)
    assert feed(g, first, 0.0).refused is None
    # the very same bytes again, 0.1 s later (within the age limit): a repeat, not a new demand
    assert feed(g, first, 0.1).refused is Refusal.NOT_NEWER
    assert g.last_command_age(0.1) == 0.1  # the silence clock still runs from the first one
    assert g.refused[Refusal.NOT_NEWER] == 1


def test_a_reordered_command_is_refused() -> None:
    g, arb = gate(), Sender(ARB)
    older, newer = arb(at=0.0, forward=1.0), arb(at=0.01, forward=2.0)
    assert feed(g, newer, 0.02).refused is None
    assert feed(g, older, 0.03).refused is Refusal.NOT_NEWER
    assert g.setpoint(0.04).forward == 2.0  # the newer demand stands


def test_an_older_session_is_superseded_by_the_restarted_sender() -> None:
    g = gate()
    old, new = Sender(ARB, session=11), Sender(ARB, session=22)
    assert send(g, old, 0.0, forward=1.0).refused is None
    assert send(g, new, 0.1, forward=0.5).refused is None  # the arbiter restarted
    # the old process (or a replay of its traffic), fresh and with a higher seq than ever: still refused
    old.seq += 100
    assert send(g, old, 0.2, forward=3.0).refused is Refusal.SUPERSEDED
    assert g.setpoint(0.21).forward == 0.5
    # another source's sessions are its own
    assert send(g, Sender(CON, session=11), 0.3, Action.HOVER, 1).refused is None


def test_a_command_without_session_is_refused() -> None:
    g = gate()
    anonymous = Sender(ARB)
    anonymous.session = 0
    assert send(g, anonymous, 0.0, forward=1.0).refused is Refusal.NO_SESSION
    assert g.following is None and g.setpoint(0.01).is_zero()


def test_a_stale_command_is_refused_and_does_not_hold_off_the_silence_land() -> None:
    g, arb = gate(hover_after_s=0.3, land_after_s=5.0, max_age_s=0.25), Sender(ARB)
    assert send(g, arb, 0.0, forward=1.0).refused is None
    # a backlog delivered late (a suspended process, a congested link): published 0.3 s before it arrives
    for i in range(1, 100):
        t = i * 0.05
        assert feed(g, arb(at=t - 0.3, forward=1.0), t).refused is Refusal.STALE
    assert g.setpoint(4.96).is_zero()
    assert g.check_silence(5.01, True) is Silence.LAND  # 5 s after the last fresh Command
    # just within the limit counts
    assert feed(g, arb(at=5.0, forward=1.0), 5.24).refused is None


def test_a_command_from_the_future_is_refused() -> None:
    g, arb = gate(future_skew_s=0.5), Sender(ARB)
    assert feed(g, arb(at=1.0 + 0.6, forward=1.0), 1.0).refused is Refusal.FUTURE
    assert feed(g, arb(at=1.0 + 0.4, forward=1.0), 1.0).refused is None  # clocks a little apart


def test_the_latest_stamp_dates_the_command() -> None:
    """The arbiter's header keeps the frame's capture time; it published the Command at its own stamp."""
    g, arb = gate(max_age_s=0.25), Sender(ARB)
    c = arb(at=1.0, forward=1.0)
    c.header = Header(seq=c.header.seq, capture_time=WALL0 + 0.5, stamps={"capture": WALL0 + 0.5, "arbiter": WALL0 + 1.0})
    assert feed(g, c, 1.05).refused is None


# ---------------------------------------------------------------------------------------------------------
# The control epoch


def test_under_another_epoch_the_setpoint_is_zero_and_only_safe_actions_run() -> None:
    g, arb = gate(), Sender(ARB)
    assert g.epoch == EPOCH and g.interruption == "flightlink started"
    send(g, arb, 0.0, forward=1.0)
    assert g.setpoint(0.01).forward == 1.0
    g.interrupt("link lost at 12:00:00 UTC")
    assert g.epoch != EPOCH
    send(g, arb, 0.05, forward=1.0)  # the hand still demands forward, under the old consent
    assert g.setpoint(0.06).is_zero()
    for action, cid, kw in ((Action.ARM, 1, {}), (Action.TAKEOFF, 2, {}), (Action.SET_MODE, 3, {"mode": "GUIDED"})):
        d = send(g, arb, 0.1, action, cid, **kw)
        assert d.execute is None and d.ignored == (f"{action.value} refused: interrupted: link lost at "
                                                   "12:00:00 UTC; re-enter CONTROL"), d
    for action, cid, kw in ((Action.HOVER, 4, {}), (Action.LAND, 5, {}), (Action.DISARM, 6, {}),
                            (Action.SET_MODE, 7, {"mode": "land"})):
        assert send(g, arb, 0.15, action, cid, **kw).execute is not None, action
    # the operator consents again (the arbiter adopts the new epoch on re-entering CONTROL)
    arb.epoch = g.epoch
    send(g, arb, 0.2, forward=1.0)
    assert g.setpoint(0.21).forward == 1.0
    assert send(g, arb, 0.25, Action.TAKEOFF, 8).execute is not None


def test_epoch_mismatched_commands_still_prove_the_sender_alive() -> None:
    """A sender under the old epoch is alive: the vehicle hovers, it is not landed by the silence rule."""
    g, arb = gate(hover_after_s=0.3, land_after_s=2.0), Sender(ARB, epoch=EPOCH - 1)
    for i in range(100):
        send(g, arb, i * 0.05, forward=1.0)
        assert g.check_silence(i * 0.05 + 0.01, True) is Silence.NONE
    assert g.setpoint(5.0).is_zero()


def _state(link: LinkState = LinkState.CONNECTED, mode: str = "GUIDED", number: int = GUIDED_N,
           armed: bool = True) -> VehicleState:
    return VehicleState(link=link, mode=mode, mode_number=number, armed=armed)


def test_interruptions_link_lost_and_back() -> None:
    a = Authority()
    assert a.observe(_state(LinkState.CONNECTING), 0.0, WALL0) == ""
    assert a.observe(_state(), 1.0, WALL0 + 1) == ""  # the first connection is the baseline
    assert a.observe(_state(), 1.1, WALL0 + 1.1) == ""
    lost = a.observe(_state(LinkState.LOST), 2.0, WALL0 + 2)
    assert lost.startswith("link lost at ") and lost.endswith(" UTC")
    assert a.observe(_state(LinkState.LOST), 3.0, WALL0 + 3) == ""  # once
    assert a.observe(_state(LinkState.CONNECTING), 4.0, WALL0 + 4) == ""
    assert a.observe(_state(), 5.0, WALL0 + 5).startswith("link back at ")
    assert a.observe(_state(), 5.1, WALL0 + 5.1) == "" and a.foreign_mode == ""
    # back in another mode than it was lost in: someone else set it meanwhile
    a.observe(_state(LinkState.LOST), 6.0, WALL0 + 6)
    back = a.observe(_state(mode="LOITER", number=LOITER_N), 8.0, WALL0 + 8)
    assert "link back" in back and "LOITER" in back and a.foreign_mode == "LOITER"


def test_interruptions_mode_and_disarm_by_another_but_not_our_own() -> None:
    a = Authority(grace_s=6.0)
    a.observe(_state(mode="STABILIZE", number=0, armed=False), 0.0, WALL0)
    a.asked_mode(GUIDED_N, 0.1)
    assert a.observe(_state(armed=False), 0.5, WALL0 + 0.5) == ""  # our GUIDED
    assert a.observe(_state(), 1.0, WALL0 + 1) == ""  # arming is nobody's interruption
    why = a.observe(_state(mode="LOITER", number=LOITER_N), 2.0, WALL0 + 2)  # the RC pilot's switch
    assert "mode LOITER set by another" in why and a.foreign_mode == "LOITER"
    a.take_back()  # the operator acts through flightlink again
    assert a.foreign_mode == ""
    a.asked_mode(LAND_N, 3.0)
    assert a.observe(_state(mode="LAND", number=LAND_N), 3.5, WALL0 + 3.5) == ""
    # ArduPilot's auto-disarm after the landing: flightlink did not ask for it
    assert "disarmed by the autopilot" in a.observe(_state(mode="LAND", number=LAND_N, armed=False), 9.0, WALL0 + 9)
    a.observe(_state(mode="LAND", number=LAND_N), 10.0, WALL0 + 10)
    a.asked_disarm(10.1)
    assert a.observe(_state(mode="LAND", number=LAND_N, armed=False), 10.5, WALL0 + 10.5) == ""


def test_an_asked_mode_that_shows_after_the_grace_window_is_someone_elses() -> None:
    a = Authority(grace_s=6.0)
    a.observe(_state(), 0.0, WALL0)
    a.asked_mode(LOITER_N, 0.0)
    assert "LOITER" in a.observe(_state(mode="LOITER", number=LOITER_N), 6.5, WALL0 + 6.5)
    a.asked_mode(GUIDED_N, 7.0)
    assert a.observe(_state(), 7.2, WALL0 + 7.2) == ""  # seen: the expectation is used up
    a.observe(_state(mode="LOITER", number=LOITER_N), 8.0, WALL0 + 8)
    assert "GUIDED" in a.observe(_state(), 8.5, WALL0 + 8.5)  # GUIDED again within 6 s, but not asked again


class NumberedAutopilot(CoreAutopilot):
    """The sim core's vehicle with the heartbeat's mode number and a connected link, as MAVLink shows it."""

    def snapshot(self) -> VehicleState:
        s = super().snapshot()
        s.mode_number = self.MODES.get(s.mode, -1)
        s.link = LinkState.CONNECTED
        return s


def test_flightlinks_own_procedures_are_not_interruptions_but_the_autopilots_acts_are() -> None:
    ap = NumberedAutopilot(Copter())
    a = Authority()
    req = Requesting(ap, a, lambda: ap.t, threading.Lock())
    reasons: list[str] = []

    def look() -> None:
        r = a.observe(ap.snapshot(), ap.t, WALL0 + ap.t)
        if r:
            reasons.append(r)

    original = ap._advance

    def advance(dt: float) -> None:  # observe the vehicle as often as flightlink's set-point loop does
        end = ap.t + dt
        while ap.t < end - 1e-9:
            original(min(0.05, end - ap.t))
            look()

    ap._advance = advance
    look()
    cfg = procedures.ActionConfig()
    assert procedures.arm(req, cfg)[0] and procedures.takeoff(req, cfg, 1.0, Limits())[0]
    assert procedures.set_mode(req, cfg, "LOITER")[0] and procedures.set_mode(req, cfg, "GUIDED")[0]
    assert reasons == [] and a.foreign_mode == ""
    # the RC pilot flips to LOITER: not ours
    ap.c.set_mode("LOITER", LOITER_N)
    advance(0.2)
    assert len(reasons) == 1 and "mode LOITER set by another" in reasons[0] and a.foreign_mode == "LOITER"
    a.take_back()
    assert procedures.land(req, cfg)[0]
    ap.wait_until(lambda s: not s.armed, 15.0)
    assert len(reasons) == 2 and "disarmed by the autopilot" in reasons[1]  # the auto-disarm after touchdown


# ---------------------------------------------------------------------------------------------------------
# Never fight; silence from the start


def test_no_silence_land_while_someone_else_has_the_vehicle() -> None:
    g, arb = gate(hover_after_s=0.3, land_after_s=2.0), Sender(ARB)
    send(g, arb, 0.0)
    assert g.check_silence(2.5, True, pilot_has_it=True) is Silence.HOVER
    assert g.check_silence(3.0, True, pilot_has_it=False) is Silence.LAND  # taken back and still silent


def test_the_silence_clock_starts_at_flightlinks_start() -> None:
    """A restarted flightlink reconnecting to a flying vehicle before any Command arrives must not land it."""
    g = gate(hover_after_s=0.3, land_after_s=5.0, start=100.0)
    assert g.last_command_age(100.002) < 0.01
    assert g.check_silence(100.002, True) is Silence.NONE
    assert g.check_silence(104.9, True) is Silence.HOVER
    assert g.check_silence(105.01, False) is Silence.HOVER  # on the ground: nothing to land
    assert g.check_silence(105.02, True) is Silence.LAND  # nobody spoke for land_after while it flies


def test_the_silence_rule_before_any_command_with_the_default_start() -> None:
    g = Gate(**{**GATE, "hover_after_s": 0.3, "land_after_s": 5.0})  # start defaults to 0 on the caller's clock
    assert g.check_silence(0.01, True) is Silence.NONE


# ---------------------------------------------------------------------------------------------------------
# Bounded output


def test_rate_cap_merges_a_storm_and_adds_no_delay_at_the_usual_rate() -> None:
    cap = RateCap(50.0)
    written = [t for t in (i * 0.0005 for i in range(20000)) if cap.take(t)]  # 2000 Commands/s for 10 s
    assert 490 <= len(written) <= 501
    assert all(b - a >= 0.02 - 1e-9 for a, b in zip(written, written[1:], strict=False))
    assert cap.pending or cap.next_at() > 9.99
    cap = RateCap(50.0)
    arbiter = [i / 30.0 for i in range(300)]  # the arbiter's ~30 Hz goes out as it comes
    assert all(cap.take(t) for t in arbiter) and not cap.pending
    cap = RateCap(50.0)
    assert cap.take(0.0) and not cap.take(0.005) and cap.pending and abs(cap.next_at() - 0.02) < 1e-12
    assert cap.take(0.02) and not cap.pending


def test_burst_log_says_once_per_burst_and_how_many_it_kept_quiet() -> None:
    b = BurstLog(quiet_s=5.0)
    assert b.note("stale", 0.0) == 0
    assert all(b.note("stale", 0.001 * i) is None for i in range(1, 1000))
    assert b.note("future", 0.5) == 0  # another reason has its own line
    assert b.note("stale", 7.0) == 999  # the next burst's first line counts the last burst's quiet ones
    assert b.note("stale", 20.0) == 0


def test_consent_needed_by_the_right_actions() -> None:
    s = Sender(ARB)
    assert needs_consent(s(Action.ARM, 1)) and needs_consent(s(Action.TAKEOFF, 2))
    assert needs_consent(s(Action.SET_MODE, 3, mode="LOITER"))
    assert not needs_consent(s(Action.SET_MODE, 4, mode="LAND"))
    assert not any(needs_consent(s(a, 5)) for a in (Action.HOVER, Action.LAND, Action.DISARM, Action.NONE))


# ---------------------------------------------------------------------------------------------------------
# The console as a command sender


class _FakeBus:
    def __init__(self) -> None:
        self.subscribers = []

    def publisher(self, stream, sender=""):
        return self

    def put(self, msg) -> None:
        pass

    def subscribe(self, stream, callback) -> None:
        self.subscribers.append(callback)


def test_the_console_has_a_session_fresh_headers_and_consents_only_when_told() -> None:
    from common.messages import Telemetry, new_header
    from services.flightlink.console import Console

    bus = _FakeBus()
    a, b = Console(bus), Console(bus)
    assert a.session and b.session and a.session != b.session  # one session per invocation
    first = a.command(Action.ARM, 42)
    again = a.fresh(first)
    assert again.command_id == 42 and again.session == first.session
    assert again.header.seq > first.header.seq and again.header is not first.header
    assert first.control_epoch == 0  # no Telemetry heard: nothing consented to
    for deliver in bus.subscribers:
        deliver(Telemetry(header=new_header("flightlink", 1), link=LinkState.CONNECTED, control_epoch=77))
    assert a.command(Action.NONE, 0).control_epoch == 0  # hearing the epoch is not consenting to it
    assert a.consent() == 77 and a.command(Action.TAKEOFF, 43).control_epoch == 77
    g = gate()
    c1, c2 = a.command(Action.NONE, 0), a.command(Action.NONE, 0)
    assert g.admit(c2, c2.header.capture_time) is None and g.on_command(c2, 0.0, c2.header.capture_time).refused is None
    assert g.on_command(c1, 0.01, c2.header.capture_time).refused is Refusal.NOT_NEWER
