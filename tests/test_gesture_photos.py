"""Real MediaPipe on real photos: classify, record from an image folder, and the end-to-end photo target."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from common.messages import GestureLabel
from services.gesture.core import DEFAULT_WEIGHTS
from services.gesture.datasets import read_omnirace_csv
from tools.gesture import classify, eval_, record


@pytest.fixture(scope="module", autouse=True)
def weights() -> None:
    if not DEFAULT_WEIGHTS.is_file():
        pytest.skip("no trained gesture weights in the package")


def test_classify_prints_one_json_object_per_image(shared: Path, hand_model: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    photos = sorted((shared / "hands" / "thumbs_up").iterdir())[:2]
    blank = shared.parent / "does-not-exist.png"
    code = classify([*map(str, photos), str(blank), "--hand-model", str(hand_model), "--threshold", "0"])
    lines = capsys.readouterr().out.strip().splitlines()
    objs = [json.loads(line) for line in lines]
    assert len(objs) == 3 and code == 1  # the missing file is reported, the others classified
    assert "error" in objs[2] and "does-not-exist.png" in objs[2]["error"]
    for obj in objs[:2]:
        assert obj["hand_detected"] is True
        assert obj["label"] == GestureLabel.THUMBS_UP.value
        assert obj["handedness"] in ("left", "right")
        assert obj["probabilities"][obj["label"]] == obj["confidence"]


def test_record_from_an_image_folder(shared: Path, hand_model: Path, tmp_path: Path) -> None:
    src = shared / "hands" / "rock"
    assert record(["--label", "rock", "--images", str(src), "--out", str(tmp_path), "--hand-model", str(hand_model),
                   "--min-score", "0"]) == 0
    rows = read_omnirace_csv(tmp_path)
    n_images = len([p for p in src.iterdir() if p.suffix.lower() in (".png", ".jpg")])
    assert 1 <= len(rows) <= n_images and set(rows.labels) == {GestureLabel.ROCK}
    assert rows.px is not None and np.all(rows.px >= -1e4)
    # appending, never overwriting: a second run doubles the rows
    record(["--label", "rock", "--images", str(src), "--out", str(tmp_path), "--hand-model", str(hand_model),
            "--min-score", "0"])
    assert len(read_omnirace_csv(tmp_path)) == 2 * len(rows)


@pytest.fixture(scope="module")
def photo_report(shared: Path, hand_model: Path) -> list[str]:
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert eval_(["--data", str(shared / "hands"), "--format", "images", "--hand-model", str(hand_model)]) == 0
    lines = buf.getvalue().strip().splitlines()
    print("\n".join(lines[-4:]))
    return lines


def test_none_photos_never_become_command_gestures(photo_report: list[str]) -> None:
    """ISSUE 6 target: no `none` photo is taken for okay, rock or thumbs_up (they start or confirm commands)."""
    as_command = next(line for line in photo_report if line.startswith("none photos recognised as"))
    assert as_command.endswith(": 0")


def test_photos_end_to_end_target(photo_report: list[str]) -> None:
    """ISSUE 6 target: >= 90 % of the scored photos right, end to end (photo -> MediaPipe -> classifier)."""
    assert float(photo_report[-1].split()[2]) >= 90.0


def test_photos_use_the_lower_still_photo_detection_threshold(photo_report: list[str]) -> None:
    """At MediaPipe's 0.5 default the `four` photo that fills its frame has no hand; `eval` detects at 0.2."""
    missed = next(line for line in photo_report if line.startswith("no hand detected:"))
    assert int(missed.split()[3]) <= 1, missed
    assert not any("mpraw_four__07a5" in line and "no hand detected" in line for line in photo_report)
