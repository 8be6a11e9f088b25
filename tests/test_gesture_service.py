"""The gesture service end to end over Zenoh: real process, real sessions, typed Hand in, Gesture out."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from common.bus import Bus
from common.keys import Stream
from common.messages import (
    Array,
    Gesture,
    GestureLabel,
    Hand,
    Handedness,
    Intrinsics,
    ServiceStatus,
    decode,
    new_header,
)
from services.gesture import handmodel as hm
from services.gesture.core import DEFAULT_WEIGHTS, Classifier, GestureCore, features
from tests.support import Mesh

pytestmark = pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="no trained gesture weights in the package")


def _hand(label: GestureLabel, seq: int) -> Hand:
    k = Intrinsics.from_fov(848, 480, 69.0)
    r = hm.render(label, hm.PersonParams(), hm.HandPose(roll=0.1, position=(0.0, 0.0, 0.5)), k,
                  handedness=Handedness.RIGHT)
    return Hand(header=new_header("test", seq), detected=True, handedness=Handedness.RIGHT, score=0.95,
                image_width=k.width, image_height=k.height, landmarks_px=Array.of(r.landmarks_px))


def test_core_threshold_and_lost_hand() -> None:
    clf = Classifier.load()
    hand = _hand(GestureLabel.FIVE, 1)
    g = GestureCore(clf, threshold=0.5).on_hand(hand)
    assert g.label is GestureLabel.FIVE and g.hand_detected
    assert set(g.probabilities) == set(GestureLabel)
    assert sum(g.probabilities.values()) == pytest.approx(1.0, abs=1e-4)
    assert g.header.capture_time == hand.header.capture_time and "gesture" in g.header.stamps
    # nothing reaches a threshold of 1: every verdict becomes none, the probabilities are kept
    strict = GestureCore(clf, threshold=1.0).on_hand(hand)
    assert strict.label is GestureLabel.NONE and strict.probabilities[GestureLabel.FIVE] == g.probabilities[GestureLabel.FIVE]
    lost = GestureCore(clf).on_hand(Hand(header=new_header("test", 2), detected=False))
    assert lost.label is GestureLabel.NONE and not lost.hand_detected and lost.confidence == 0.0


def test_the_core_and_the_service_have_one_threshold_default() -> None:
    from services.gesture.main import GestureConfig

    assert GestureCore(Classifier.load()).threshold == GestureConfig().gesture_threshold


def test_the_bus_settings_are_validated_once(monkeypatch: pytest.MonkeyPatch) -> None:
    from common.bus import BusConfig
    from common.config import from_namespace
    from services.gesture.main import GestureConfig

    checked = []
    original = BusConfig.validate
    monkeypatch.setattr(BusConfig, "validate", lambda self: (checked.append(self), original(self))[1])
    from_namespace(GestureConfig, environ={})
    assert len(checked) == 1


def test_single_hand_fast_path_matches_the_batch_path() -> None:
    clf = Classifier.load()
    data = hm.synthesize_dataset(300, np.random.default_rng(5))
    batch = clf.probabilities(features(data["px"], data["handedness"]))
    for i in range(len(batch)):
        pred = clf.predict(data["px"][i], Handedness(data["handedness"][i]))
        assert np.allclose(list(pred.probabilities.values()), batch[i], atol=1e-5)
        assert pred.label is clf.labels[int(batch[i].argmax())]


def test_fast_path_keeps_no_state_between_hands() -> None:
    """predict reuses its working memory: one hand's numbers must not leak into the next verdict."""
    clf = Classifier.load()
    data = hm.synthesize_dataset(40, np.random.default_rng(8))
    first = [clf.predict(px, Handedness(h)) for px, h in zip(data["px"], data["handedness"], strict=True)]
    again = [clf.predict(px, Handedness(h)) for px, h in zip(data["px"][::-1], data["handedness"][::-1], strict=True)]
    assert [p.probabilities for p in first] == [p.probabilities for p in again[::-1]]
    # the input is not modified, and a degenerate hand (all landmarks on one pixel) gives finite numbers
    px = data["px"][0].copy()
    clf.predict(px, Handedness.LEFT)
    assert np.array_equal(px, data["px"][0])
    flat = clf.predict(np.full((21, 2), 7.0, np.float32))
    assert all(np.isfinite(list(flat.probabilities.values())))
    # a left hand is the mirror image of a right one
    mirrored = px.copy()
    mirrored[:, 0] = -mirrored[:, 0]
    assert np.allclose(list(clf.predict(px, Handedness.LEFT).probabilities.values()),
                       list(clf.predict(mirrored, Handedness.RIGHT).probabilities.values()), atol=1e-5)


def test_service_over_zenoh(mesh: Mesh) -> None:
    mesh.start("gesture", "--gesture-threshold", "0.5")
    got: dict[str, Gesture] = {}
    events = {"five": threading.Event(), "lost": threading.Event()}
    with mesh.session() as session:
        bus = Bus(session, mesh.cfg)

        def on_gesture(g: Gesture) -> None:
            key = "lost" if not g.hand_detected else g.label.value
            got[key] = g
            if key in events:
                events[key].set()

        bus.subscribe(Stream.GESTURE, on_gesture)
        pub = bus.publisher(Stream.HAND)
        five = _hand(GestureLabel.FIVE, 7)
        # latest-only stream: keep sending (as a camera would) until the verdict arrives
        deadline = time.monotonic() + 20
        while not events["five"].wait(0.1):
            assert time.monotonic() < deadline, f"no gesture for a five; got {got}"
            pub.put(five)
        g = got["five"]
        assert g.confidence >= 0.5 and g.probabilities[GestureLabel.FIVE] == g.confidence
        assert g.header.capture_time == five.header.capture_time
        assert set(g.header.stamps) == {"test", "gesture"}
        assert g.handedness is Handedness.RIGHT

        lost = Hand(header=new_header("test", 8), detected=False)
        deadline = time.monotonic() + 20
        while not events["lost"].wait(0.1):
            assert time.monotonic() < deadline
            pub.put(lost)
        assert got["lost"].label is GestureLabel.NONE and got["lost"].probabilities == {}

        # a malformed payload is counted and dropped; the service keeps answering
        session.put(mesh.cfg.keys.stream(Stream.HAND), b"\x93not a hand")
        status = None
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            replies = list(session.get(mesh.cfg.keys.status("gesture"), timeout=2.0))
            oks = [r.ok for r in replies if r.ok is not None]
            if oks:
                status = decode(oks[0].payload.to_bytes(), ServiceStatus)
                if status.rejected >= 1:
                    break
        assert status is not None and status.rejected >= 1
        assert status.details["layers"][0] == 42 and status.details["layers"][-1] == len(GestureLabel)


def test_benchmark_inference() -> None:
    """Prints the numpy forward pass time per hand (target <= 50 us); asserts only that it gives answers."""
    clf = Classifier.load()
    px = hm.synthesize_dataset(2000, np.random.default_rng(0))["px"]
    n = len(px)
    t = time.perf_counter()
    for i in range(n):
        clf.predict(px[i], Handedness.RIGHT)
    single = (time.perf_counter() - t) / n
    t = time.perf_counter()
    clf.predict_batch(px)
    batch = (time.perf_counter() - t) / len(px)
    print(f"\ngesture inference: {single * 1e6:.1f} us per hand one at a time (features + MLP + dict), "
          f"{batch * 1e6:.2f} us per hand in a batch; layers {clf.layer_sizes}")
    assert clf.predict(px[0]).label in GestureLabel


def test_bench_gesture_prints_the_median(capsys: pytest.CaptureFixture[str]) -> None:
    """`omnirace bench gesture` (tools.bench.gesture:main) checks its fast path against the batch path, then
    prints figures; the median per hand is its last line."""
    from tools.bench.gesture import main as bench_main

    assert bench_main(["--calls", "200", "--runs", "3"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    print("\n".join(lines))
    assert lines[-1].startswith("median per hand: ") and lines[-1].endswith(" us")
    assert float(lines[-1].split()[3]) > 0
    assert bench_main(["--model", "/nonexistent/weights.npz"]) == 2


def test_record_from_the_live_hand_stream(mesh: Mesh, tmp_path) -> None:
    """`gesture record` subscribes to `hand` on the mesh and writes canonical rows until --count."""
    from services.gesture.datasets import read_omnirace_csv
    from tools.gesture import record

    result: dict[str, int] = {}

    def run() -> None:
        result["code"] = record(["--label", "three", "--out", str(tmp_path), "--count", "3", "--vehicle", mesh.vehicle,
                                 "--port-base", str(mesh.port_base), "--timeout", "30"])

    t = threading.Thread(target=run, daemon=True)
    with mesh.session() as session:
        bus = Bus(session, mesh.cfg)
        pub = bus.publisher(Stream.HAND)
        hand = _hand(GestureLabel.THREE, 1)
        left = Hand(header=new_header("test", 2), detected=True, handedness=Handedness.LEFT, score=0.9,
                    landmarks_px=hand.landmarks_px)
        t.start()
        deadline = time.monotonic() + 30
        while t.is_alive():
            assert time.monotonic() < deadline, "record did not finish"
            pub.put(left)
            t.join(0.05)
    assert result["code"] == 0
    rows = read_omnirace_csv(tmp_path)
    assert len(rows) == 3 and rows.labels == [GestureLabel.THREE] * 3
    # a left hand is stored mirrored about its wrist: same features as the right hand it mirrors
    px = hand.landmarks_px.numpy()
    assert np.allclose(rows.px[0, :, 0] - rows.px[0, 0, 0], -(px[:, 0] - px[0, 0]), atol=0.01)
    assert np.allclose(rows.px[0, :, 1], px[:, 1], atol=0.01)
