"""Links that fail mid-flight: flightlink restarted, and a Zenoh router restarted under
services in client mode. Real processes; what is asserted is what reached the vehicle and the bus."""

from __future__ import annotations

import math
import threading
import time

import pytest
import zenoh

from common.autopilot import RECOMMENDED_FAILSAFE
from common.bus import Bus, BusConfig, open_session
from common.keys import Stream
from common.messages import Gesture, LinkState
from common.process import ServiceProcess
from services.pilot.core import REST
from tools.bench.flying import (
    G,
    Operator,
    Watch,
    arm_and_take_off,
    enter_control,
    fly_forward,
    free_port,
    missing_models,
    practised_synth,
)
from tools.bench.rig import Rig

RECONNECT_WITHIN_S = 2.0


@pytest.fixture(autouse=True)
def _models():
    why = missing_models(handpose=False)
    if why:
        pytest.skip(why)


@pytest.mark.slow
def test_flightlink_restarted_mid_flight_reads_the_vehicle_and_sends_no_stale_setpoint(mesh):
    # the autopilot's GCS failsafe is not under test here: a restart slowed by a loaded machine must not trip it
    rig = Rig(mesh, arbiter_args=("--takeoff-height", "1.0"),
              sim_params={**RECOMMENDED_FAILSAFE, "FS_GCS_TIMEOUT": 10.0})
    rig.start_core()
    with rig.flying() as (op, watch):
        tap = rig.tap
        assert tap is not None
        arm_and_take_off(op, watch, height=1.0)
        enter_control(op, watch)
        fly_forward(op, watch, tap)
        stale = [w for w in tap.writes if w.connection == 1 and not w.is_zero()]
        assert stale, "forward set-points were written before the restart"

        t_kill = time.time()
        rig.procs["flightlink"].kill9()
        # the operator's hand closes (no gesture): every fresh command is a hover from now on
        op.show(REST)
        watch.until("hover commands", lambda t, c: c is not None and c.setpoint.is_zero()
                    and c.header.stamps.get("arbiter", 0.0) > t_kill, 3)
        t_alive = rig.restart("flightlink")

        # it reconnects and reads the vehicle's state before anything else
        watch.until("telemetry of the new flightlink connected to the vehicle",
                    lambda t, c: t is not None and t.header.stamps.get("flightlink", 0.0) > t_alive
                    and t.link is LinkState.CONNECTED and t.mode != "", 15)
        tele = watch.tele
        assert tele is not None
        assert tele.armed and tele.airborne and tele.mode == "GUIDED", f"vehicle state not read: {tele}"
        # it never reports a state it has not read: the vehicle flew all along
        wrong = [s.msg for s in watch.telemetry_since(t_kill) if s.msg.link is LinkState.CONNECTED
                 and s.msg.header.stamps.get("flightlink", 0.0) > t_kill and not (s.msg.armed and s.msg.airborne)]
        assert not wrong, (f"the new flightlink reported the flying vehicle as armed={wrong[0].armed} "
                           f"airborne={wrong[0].airborne} mode={wrong[0].mode!r} position={wrong[0].position_ned} "
                           f"has_position={wrong[0].has_position} (seq {wrong[0].header.seq}) in {len(wrong)} "
                           "Telemetry message(s): the arbiter believes what telemetry says and drops CONTROL")

        sim = rig.status("sim")
        assert sim is not None
        assert math.dist(sim.details["position_ned"], tele.position_ned) < 0.5, "position differs from the sim's"

        # no stale set-point: what the new connection writes is the fresh hover, never the old forward demand
        first = tap.until("a set-point from the new flightlink", lambda w: w.connection == 2, after=t_alive, timeout=5)
        tap.until("1 s of set-points from the new flightlink", lambda w: w.connection == 2 and w.t > first.t + 1.0,
                  after=first.t, timeout=5)
        fresh = [w for w in tap.writes if w.connection == 2]
        assert all(w.is_zero() for w in fresh), f"a non-zero (stale) set-point after the restart: {fresh[:3]}"
        assert watch.tele is not None and watch.tele.airborne and watch.tele.mode == "GUIDED", "still flying"
        grounded = [c for c in watch.commands_since(t_kill) if c.state in ("ARMED", "DISARMED")]
        assert not grounded, f"the arbiter was told the flying vehicle is on the ground: {grounded[0].note!r}"

        # the arbiter left CONTROL when flightlink went and never resumes it by itself: the operator re-enters it,
        # and the fresh demand gets through the new link
        enter_control(op, watch)
        op.fly(pitch_deg=25.0)
        tap.until("the fresh forward demand on the new link", lambda w: w.connection == 2 and w.forward > 0.3,
                  after=time.time(), timeout=5)


class _Flow:
    """Times of Gesture and Command samples arriving at a client tool session."""

    def __init__(self, bus: Bus, session: zenoh.Session, cfg: BusConfig):
        self.cond = threading.Condition()
        self.gestures: list[tuple[float, Gesture]] = []
        self.commands: list[tuple[float, float]] = []  # (arrived, arbiter stamp)
        self.alive: list[tuple[float, str]] = []
        bus.subscribe(Stream.GESTURE, self._on_gesture)
        bus.subscribe(Stream.COMMAND, lambda c: self._add(self.commands, c.header.stamps.get("arbiter", 0.0)))
        self._alive_sub = session.liveliness().declare_subscriber(cfg.keys.all_alive, self._on_alive)

    def _add(self, where: list, item) -> None:
        with self.cond:
            where.append((time.time(), item))
            self.cond.notify_all()

    def _on_gesture(self, g: Gesture) -> None:
        self._add(self.gestures, g)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._add(self.alive, str(sample.key_expr).rsplit("/", 1)[-1])

    def until(self, what: str, pred, timeout: float) -> float:
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                t = pred()
                if t is not None:
                    return t
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
                self.cond.wait(left)


@pytest.mark.slow
def test_router_restarted_under_client_mode_services_they_reconnect_within_2_s(mesh):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = mesh.env(OMNIRACE_CONNECT=endpoint)
    router_args = ["router", "--listen", endpoint]
    router = ServiceProcess("router", router_args, env, module="tools.cli")
    procs = [router]
    try:
        router.wait_line("listening", 20)
        for name in ("gesture", "arbiter"):
            procs.append(ServiceProcess(name, [], env))
        cfg = BusConfig(vehicle=mesh.vehicle, connect=(endpoint,))
        synth = practised_synth()
        with open_session(cfg, None) as session:
            bus = Bus(session, cfg)
            flow = _Flow(bus, session, cfg)
            Watch(bus)
            op = Operator(bus, synth)
            op.show(G.FIVE)
            try:
                t0 = time.time()
                flow.until("gestures through the router",
                           lambda: next((t for t, g in flow.gestures if g.header.capture_time > t0 + 0.5), None), 30)
                flow.until("commands through the router", lambda: next((t for t, s in flow.commands if s > t0), None), 10)

                router.kill9()
                t_dead = time.time()
                time.sleep(0.6)  # the outage: the router stays dead this long
                with flow.cond:
                    during = [t for t, _ in flow.commands if t > t_dead + 0.1]
                assert not during, "commands kept flowing without the router: the services are not its clients"
                router = ServiceProcess("router", router_args, env, module="tools.cli")
                procs.append(router)
                t_up = router.wait_line("listening", 20)

                def gesture_back():
                    return next((t for t, g in flow.gestures if g.header.capture_time > t_dead), None)

                def command_back():
                    return next((t for t, s in flow.commands if s > t_dead), None)

                def alive_back(name):
                    return lambda: next((t for t, n in flow.alive if n == name and t > t_dead), None)

                t_g = flow.until("a gesture from a hand published after the restart", gesture_back, 10)
                t_c = flow.until("a command published after the restart", command_back, 10)
                t_a = max(flow.until(f"{n} alive again", alive_back(n), 10) for n in ("gesture", "arbiter"))
                # The router accepts clients inside zenoh.open(), before it logs "listening": its process start
                # is the conservative reference (it includes the router's own start-up).
                t_start = router.started
                print(f"router restart: after the new router process started (its 'listening' line "
                      f"{t_up - t_start:.2f} s later): hand->gesture flows again {t_g - t_start:.2f} s, "
                      f"commands {t_c - t_start:.2f} s, liveliness tokens {t_a - t_start:.2f} s")
                for what, t in (("hand -> gesture", t_g), ("commands", t_c), ("liveliness", t_a)):
                    assert t - t_start <= RECONNECT_WITHIN_S, f"{what} back {t - t_start:.2f} s after the router restarted"
            finally:
                op.close()
    except AssertionError:
        for p in procs:
            print(f"--- {p.name} ---\n{p.output[-3000:]}")
        raise
    finally:
        for p in reversed(procs):
            p.terminate()
