"""The shared schedule of never-silent streams and the one percentile formula."""

from __future__ import annotations

import math

import pytest

from common.pacing import Steady
from common.stats import RateMeter, Window, percentile, summary


def test_nearest_rank_percentile():
    assert percentile(range(1, 101), 0.99) == 99
    assert percentile(range(1, 11), 0.99) == 10
    assert percentile([5.0], 0.5) == 5.0
    assert percentile([3, 1, 2], 0.5) == 2
    assert math.isnan(percentile([], 0.99))
    with pytest.raises(ValueError):
        percentile([1], 0)


def test_summary_scales_and_counts():
    s = summary([0.001, 0.002, 0.003], scale=1000)
    assert s == {"n": 3, "median": 2.0, "p99": 3.0, "max": 3.0, "mean": 2.0, "std": pytest.approx(0.816, abs=1e-3)}
    assert summary([]) == {"n": 0}


def test_window_forgets_old_samples_and_meter_measures_rate():
    w = Window(window_s=1.0)
    w.add(0.5, now=0.0)
    w.add(0.010, now=5.0)
    assert w.summary(now=5.5)["n"] == 1 and w.summary(now=5.5)["median"] == 10.0
    m = RateMeter(window_s=10.0)
    for i in range(11):
        m.tick(now=i * 0.05)
    assert m.summary(now=0.5)["rate_hz"] == pytest.approx(20.0)


def test_steady_sends_changes_at_once_within_the_cap_and_fills_silence():
    s = Steady(period_s=0.05, max_hz=100.0, burst=2)
    assert s.change(0.0) and s.change(0.001)  # the burst
    assert not s.change(0.002) and s.pending and s.held_back == 1
    assert not s.change(0.003) and s.held_back == 1  # one held change, however many replace it
    due = s.due(0.003)
    assert 0.003 < due <= 0.012
    assert not s.poll(due - 0.002)
    assert s.poll(due) and not s.pending
    # nothing changes: one send a period after the last, however long the silence
    assert not s.poll(due + 0.049)
    assert s.poll(due + 0.05)
    assert s.due(due + 0.05) == pytest.approx(due + 0.10)
    assert s.poll(due + 0.2, period_s=0.1) and not s.poll(due + 0.29, period_s=0.1)


def test_steady_rejects_nonsense():
    with pytest.raises(ValueError):
        Steady(0.0, 10.0)


def test_to_environ_is_the_inverse_of_from_namespace(tmp_path):
    import dataclasses

    from common.bus import BusConfig
    from common.config import from_namespace, to_environ

    cfg = dataclasses.replace(BusConfig(), vehicle="car7", connect=("tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"),
                              secret_file=tmp_path / "s", port_base=12000, lease_s=3.5)
    env = to_environ(cfg)
    assert env["OMNIRACE_VEHICLE"] == "car7" and env["OMNIRACE_CONNECT"] == "tcp/10.0.0.1:7447,tcp/10.0.0.2:7447"
    back = from_namespace(BusConfig, None, env)
    assert back == cfg
    assert to_environ(cfg, changed_only=True) == {
        "OMNIRACE_VEHICLE": "car7", "OMNIRACE_CONNECT": "tcp/10.0.0.1:7447,tcp/10.0.0.2:7447",
        "OMNIRACE_SECRET_FILE": str(tmp_path / "s"), "OMNIRACE_PORT_BASE": "12000", "OMNIRACE_LEASE_S": "3.5"}
    assert from_namespace(BusConfig, None, to_environ(BusConfig())) == BusConfig()
