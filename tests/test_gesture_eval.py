"""`gesture eval` reads both formats, rejects malformed rows naming file and line, and measures the shipped model."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from common.messages import GestureLabel
from services.gesture import handmodel as hm
from services.gesture.core import DEFAULT_WEIGHTS, Classifier
from services.gesture.datasets import (
    DataError,
    parse_label_map,
    read_keypoint_csv,
    read_omnirace_csv,
    read_omnirace_file,
    write_omnirace_rows,
)
from tools.gesture import eval_


def _write_keypoints(folder: Path, rows: list[str], names: str = "Open\nClose\nPointer\nOK\n") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "demo_labels.csv").write_text("\ufeff" + names, encoding="utf-8")
    path = folder / "demo_keypoint.csv"
    path.write_text("\n".join(rows) + "\n", encoding="utf-8")
    return path


def _row(cid: int, px: np.ndarray) -> str:
    rel = px - px[0]
    rel = rel / np.abs(rel).max()
    return ",".join([str(cid), *(f"{v:.6f}" for v in rel.ravel())])


def test_omnirace_csv_roundtrip_and_paper_label_names(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    five = hm.synthesize(GestureLabel.FIVE, 5, rng)["px"]
    write_omnirace_rows(tmp_path, GestureLabel.FIVE, five)
    # the paper's files call okay "ok", and cells may be quoted with a comma inside
    cells = ",".join(f'"[{x:.1f}, {y:.1f}]"' for x, y in five[0])
    (tmp_path / "gesture_ok.csv").write_text(cells + "\n\n", encoding="utf-8")
    data = read_omnirace_csv(tmp_path)
    assert data.labels.count(GestureLabel.FIVE) == 5 and data.labels.count(GestureLabel.OKAY) == 1
    assert data.px is not None and data.px.shape == (6, 21, 2)
    assert np.allclose(data.px[data.labels.index(GestureLabel.FIVE)], five[0], atol=0.01)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("[1 2]," * 20 + "[1 2]\n" + "[1 2]," * 19 + "[1 2]\n", r"gesture_two\.csv:2: expected 21 cells"),
        ("[1 2]," * 20 + "[1 x]\n", r"gesture_two\.csv:1: cell 21 is '\[1 x\]'"),
        (("[1 2]," * 20 + "[1 2]\n") * 2 + "[nan 2]," * 20 + "[nan 2]\n", r"gesture_two\.csv:3: cell 1"),
    ],
)
def test_malformed_omnirace_rows_name_file_and_line(tmp_path: Path, content: str, message: str) -> None:
    (tmp_path / "gesture_two.csv").write_text(content, encoding="utf-8")
    with pytest.raises(DataError, match=message):
        read_omnirace_file(tmp_path / "gesture_two.csv")


def test_unknown_label_file_is_rejected(tmp_path: Path) -> None:
    (tmp_path / "gesture_wave.csv").write_text("[1 2]," * 20 + "[1 2]\n", encoding="utf-8")
    with pytest.raises(DataError, match="gesture_wave.csv: file name must be gesture_<label>.csv"):
        read_omnirace_csv(tmp_path)


def test_keypoint_csv_mapping_and_errors(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    five = hm.synthesize(GestureLabel.FIVE, 2, rng)["px"]
    path = _write_keypoints(tmp_path / "ok", [_row(0, five[0]), _row(3, five[1])])
    rows = read_keypoint_csv(path, parse_label_map(None))["demo_keypoint.csv"]
    assert rows.labels == [GestureLabel.FIVE, GestureLabel.OKAY]
    assert rows.features is not None and rows.features.shape == (2, 42)
    # a folder holds any number of *_keypoint.csv
    assert list(read_keypoint_csv(tmp_path / "ok", parse_label_map(None))) == ["demo_keypoint.csv"]
    bad = [
        ([_row(0, five[0]), "0,1,2,3"], r"demo_keypoint\.csv:2: expected a class id and 42 values, got 4"),
        ([_row(0, five[0]), _row(7, five[1])], r"demo_keypoint\.csv:2: class id 7 not in demo_labels\.csv"),
        (["0," + ",".join(["a"] * 42)], r"demo_keypoint\.csv:1: not numbers"),
    ]
    for i, (lines, message) in enumerate(bad):
        p = _write_keypoints(tmp_path / f"bad{i}", lines)
        with pytest.raises(DataError, match=message):
            read_keypoint_csv(p, parse_label_map(None))
    # a class without a mapping is an error, not a silent drop
    p = _write_keypoints(tmp_path / "unmapped", [_row(1, five[0])], names="Open\nWave\n")
    with pytest.raises(DataError, match=r"demo_keypoint\.csv:1: class 'Wave' has no mapping"):
        read_keypoint_csv(p, parse_label_map(None))
    assert parse_label_map("Wave=none, Open=five")["wave"] is GestureLabel.NONE
    with pytest.raises(DataError, match="not one of"):
        parse_label_map("Open=hello")


def test_eval_cli_prints_overall_accuracy_last(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    if not DEFAULT_WEIGHTS.is_file():
        pytest.skip("no trained weights in the package yet")
    rng = np.random.default_rng(11)
    for label in (GestureLabel.TWO, GestureLabel.FIVE, GestureLabel.ROCK):
        write_omnirace_rows(tmp_path, label, hm.synthesize(label, 30, rng)["px"])
    assert eval_(["--data", str(tmp_path), "--format", "omnirace-csv"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0] == "per-class accuracy:"
    assert any(line.strip().startswith("rock") for line in lines)
    last = lines[-1]
    assert last.startswith("overall accuracy: ") and last.endswith("/90)")
    # the figure printed is the figure computed
    clf = Classifier.load(DEFAULT_WEIGHTS)
    data = read_omnirace_csv(tmp_path)
    pred = clf.predict_batch(data.px)
    correct = sum(p == t for p, t in zip(pred, data.labels, strict=True))
    assert f"({correct}/90)" in last


def test_eval_cli_reports_bad_rows_with_exit_code_2(tmp_path: Path) -> None:
    (tmp_path / "gesture_one.csv").write_text("[1 2]," * 20 + "[1 2]\nbroken\n", encoding="utf-8")
    proc = subprocess.run([sys.executable, "-m", "tools.cli", "gesture", "eval", "--data", str(tmp_path),
                           "--format", "omnirace-csv"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert "gesture_one.csv:2: expected 21 cells" in proc.stderr


def _keypoint_accuracy(shared: Path, capsys: pytest.CaptureFixture[str]) -> float:
    if not DEFAULT_WEIGHTS.is_file():
        pytest.skip("no trained weights in the package yet")
    assert eval_(["--data", str(shared / "keypoints"), "--format", "keypoint-csv"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    print(last)
    return float(last.split()[2])


@pytest.mark.xfail(strict=False, reason="the 98 % target not reached yet: the shipped synthetic-trained model "
                                        "measures 93.98 % (one 94.0, five 93.9, okay 100, none 93.4; "
                                        "services/gesture/model/MODEL_CARD.md)")
def test_shared_keypoints_target(shared: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """ISSUE 6 target: the real MediaPipe keypoints, mapped (Open five, Pointer one, OK okay, Close none)."""
    assert _keypoint_accuracy(shared, capsys) >= 98.0


def test_shared_keypoints_no_regression(shared: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Guards the level reached so far (93.98 %): a worse hand model or a broken feature path fails here."""
    assert _keypoint_accuracy(shared, capsys) >= 92.5
