"""The soak and e2e benches as short smoke runs (the 10-minute soak is `omnirace bench soak`), and the pairing of
Commands with the set-points seen on the MAVLink wire that both benches rely on."""

from __future__ import annotations

import numpy as np
import pytest

from common.messages import Command, CommandSource, Header, Setpoint
from tools.bench.e2e import SERVICES, Trace, match_writes, stage_figures
from tools.bench.flying import SetpointWrite, missing_models


def _cmd(t_capture: float, t_arbiter: float, forward: float, state: str = "CONTROL") -> Command:
    header = Header(seq=1, capture_time=t_capture, stamps={"capture": t_capture, "handpose": t_capture + 0.010,
                                                          "arbiter": t_arbiter})
    return Command(header=header, source=CommandSource.ARBITER, setpoint=Setpoint(forward=forward, down=0.1),
                   state=state)


def _write(t: float, forward: float) -> SetpointWrite:
    # what MAVLink carries: float32
    return SetpointWrite(t, 1, float(np.float32(forward)), 0.0, float(np.float32(0.1)), 0.0)


def test_commands_are_paired_with_the_first_write_of_their_value_after_publication():
    cmds = [_cmd(100.0, 100.020, 0.5), _cmd(100.033, 100.050, 0.6), _cmd(100.066, 100.080, 0.6),
            _cmd(100.1, 100.12, 0.7, state="FLYING"), _cmd(100.2, 100.22, 0.0)]
    writes = [_write(99.0, 0.6),  # the same value long before: not this command's
              _write(100.021, 0.5), _write(100.051, 0.6), _write(100.081, 0.6), _write(100.121, 0.7)]
    traces = match_writes(cmds, writes)
    got = [(round(t.capture, 3), round(t.written, 3)) for t in traces]
    # FLYING and zero set-points are not CONTROL demands; the repeated 0.6 pairs with the write after each command
    assert got == [(100.0, 100.021), (100.033, 100.051), (100.066, 100.081)]
    figs = stage_figures(traces)
    assert figs["capture -> handpose"]["median"] == pytest.approx(10.0, abs=0.01)
    assert figs["arbiter -> MAVLink written"]["max"] == pytest.approx(1.0, abs=0.01)


def test_a_frame_repeated_by_the_arbiter_tick_counts_once_with_its_first_write():
    first = _cmd(100.0, 100.020, 0.5)
    repeat = _cmd(100.0, 100.045, 0.5)  # the steady tick publishes the same lineage again
    traces = match_writes([first, repeat], [_write(100.021, 0.5), _write(100.046, 0.5)])
    assert [(t.capture, round(t.written, 3)) for t in traces] == [(100.0, 100.021)]


def test_a_command_whose_value_never_reaches_the_wire_is_not_traced():
    assert match_writes([_cmd(100.0, 100.02, 0.5)], [_write(100.021, 0.4), _write(100.9, 0.5)]) == []


def test_trace_stage_figures_skip_stages_a_lineage_did_not_pass():
    t = Trace(capture=1.0, stamps={"capture": 1.0, "handpose": 1.01, "gesture": 1.011, "arbiter": 1.012}, written=1.013)
    figs = stage_figures([t])
    assert figs["handpose -> arbiter"] == {"n": 0}  # this lineage came through the gesture service
    assert figs["gesture -> arbiter"]["median"] == pytest.approx(1.0, abs=0.01)


@pytest.mark.slow
def test_soak_smoke_every_service_survives_and_frames_reach_the_wire():
    why = missing_models(handpose=True)
    if why:
        pytest.skip(why)
    from tools.bench.soak import run

    fig = run(minutes=10 / 60, fps=30.0, sample_every=2.0)
    assert all(fig["alive_at_end"].values()), f"a service died: {fig['alive_at_end']}"
    for s in SERVICES:
        m = fig["memory"][s]
        assert m["n"] >= 3 and m["start_mb"] > 10, f"memory of {s} not sampled: {m}"
        st = fig["statuses"][s]
        assert st is not None, f"{s} did not answer its status query"
        assert st["rejected"] == 0, f"{s} rejected {st['rejected']} payloads in normal operation: {st}"
    assert fig["captured_per_s"] > 0
    g = fig["glass_to_mavlink_ms"]
    assert g["n"] > 0, "no frame traced from capture to a set-point on the MAVLink wire"
    assert fig["out_of_order"] == 0, "a trace whose stage times are not in causal order"
    assert fig["latency_windows"], "latency per window"


@pytest.mark.slow
def test_the_baseline_flies_the_pipelines_sim_once_the_services_have_gone(tmp_path, shared, mesh):
    why = missing_models(handpose=True)
    if why:
        pytest.skip(why)
    import time

    from tools.bench.e2e import ARBITER_ARGS, HANDOVER_FAILSAFE, baseline, extract_frames
    from tools.bench.flying import arm_and_take_off
    from tools.bench.rig import Rig

    frames = tmp_path / "frames"
    frames.mkdir()
    extract_frames(shared / "videos" / "samples_hand_landmarker_test_video.mp4", frames, limit=60)
    rig = Rig(mesh, arbiter_args=ARBITER_ARGS, sim_params=HANDOVER_FAILSAFE)
    rig.start_core()
    with rig.flying() as (op, watch):
        tap = rig.tap
        assert tap is not None
        arm_and_take_off(op, watch, height=2.0)
        for name in ("gesture", "arbiter", "flightlink"):
            rig.procs[name].terminate()
        t0 = time.time()
        out = baseline(frames, 30.0, 3.0, tap)
        assert out.glass_s, "the baseline wrote no set-point"
        assert all(0 < v < 1.0 for v in out.glass_s)
        # the 3 s after the warm-up at 30 fps, each frame's models timed
        assert len(out.models_s) >= 60 and all(0 < v < 1.0 for v in out.models_s)
        writes = tap.since(t0)
        # a second connection through the rig's tap: the bytes went to the same simulated copter
        assert writes and {w.connection for w in writes} == {2}, {w.connection for w in writes}
        assert sum(not w.is_zero() for w in writes) >= len(out.glass_s)
        assert rig.procs["sim"].proc.poll() is None, "the sim died under the baseline's link"
        # flightlink's own shell wrote them: its counters saw every one, its probe timed them
        assert out.flightlink["mavlink"]["sent"] >= len(out.glass_s)
        assert out.flightlink["cmd_to_mavlink_ms"]["n"] >= len(out.glass_s)


def test_with_rounds_the_ratio_is_the_median_of_the_rounds_and_one_burst_does_not_decide():
    from tools.bench.e2e import (
        Baseline,
        PipelineResult,
        merge_baselines,
        merge_results,
        report,
        round_ratio,
    )

    def run(glass_ms: float, n: int = 30) -> PipelineResult:
        t0 = [100.0 + i / 30 for i in range(n)]
        traces = [Trace(capture=t, stamps={"capture": t, "handpose": t + 0.012, "arbiter": t + 0.013},
                        written=t + glass_ms / 1000) for t in t0]
        return PipelineResult(traces, 1.0, n, n, cpu={"handpose": 0.8})

    # round 2's pipeline was hit by someone else's load: its ratio alone would fail the target
    rounds = [(run(16.0), Baseline([0.0140] * 30, [0.012] * 30)), (run(30.0), Baseline([0.0141] * 30, [0.012] * 30)),
              (run(16.1), Baseline([0.0142] * 30, [0.012] * 30))]
    ratios = [round_ratio(r, b) for r, b in rounds]
    assert ratios[1] > 2 and all(abs(r - 1.14) < 0.01 for r in (ratios[0], ratios[2]))
    lines: list[str] = []
    fig = report(merge_results([r for r, _ in rounds]), merge_baselines([b for _, b in rounds]), 30.0,
                 say=lines.append, round_ratios=ratios)
    assert fig["ratio_median"] == pytest.approx(sorted(ratios)[1])
    assert fig["targets"]["median <= 1.15x one process"] is True
    assert fig["ratio_pooled"] == pytest.approx(16.1 / 14.1, abs=0.01)  # pooled medians, printed beside it
    assert any("median of 3 rounds" in ln for ln in lines)
    # one round: the plain ratio of its medians
    one = report(rounds[1][0], rounds[1][1], 30.0, say=lines.append, round_ratios=ratios[1:2])
    assert one["ratio_median"] == pytest.approx(ratios[1]) and one["targets"]["median <= 1.15x one process"] is False


def test_the_tap_times_set_points_by_their_arrival_not_by_when_its_thread_reads_them():
    """A tap thread that waits for the GIL reads late; the set-point's time must not move with it."""
    import socket
    import time

    from tools.bench.flying import recv_stamped, stamp_arrivals

    def late_read(stamped: bool) -> tuple[float, float, float]:
        with socket.create_server(("127.0.0.1", 0)) as server:
            client = socket.create_connection(server.getsockname())
            peer, _ = server.accept()
            with client, peer:
                if stamped:
                    stamp_arrivals(peer)
                t_sent = time.time()
                client.sendall(b"set-point")
                time.sleep(0.05)  # the reader is busy elsewhere while the bytes wait in its socket
                t_read = time.time()
                data, t = recv_stamped(peer)
                assert data == b"set-point"
                return t_sent, t, t_read

    # Linux turns receive stamps on for the whole machine a moment after the first socket asks (a deferred work
    # item, late on a loaded machine); until then a packet gets the time it is read. A socket that keeps asking
    # holds them on, and the probe waits until a packet shows its arrival time.
    keeper = socket.socket()
    stamp_arrivals(keeper)
    deadline = time.monotonic() + 5.0
    with keeper:
        while True:
            t_sent, t, t_read = late_read(stamped=True)
            if t < t_read - 0.02 or time.monotonic() > deadline:
                break
    assert t_sent - 0.001 <= t <= t_sent + 0.02 < t_read, (t - t_sent, t_read - t_sent)
    # without the kernel's stamp all it can tell is when it read them
    t_sent, t, t_read = late_read(stamped=False)
    assert t >= t_read


def test_the_sims_port_is_never_one_of_the_meshs_ports(monkeypatch):
    """The mesh's ports are checked free before its services bind them; the sim's pick must skip them."""
    import tools.bench.flying as flying

    picks = iter([61273, 61272, 61290])
    monkeypatch.setattr(flying, "find_free_port_base", lambda span=1: next(picks))
    assert flying.free_port(avoid=range(61272, 61286)) == 61290
