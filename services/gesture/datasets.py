"""Landmark datasets on disk: read and write them, with errors that name the file and the line.

Formats:
- omnirace-csv: a folder of `gesture_<label>.csv`, one hand per row, 21 cells `[x y]` in pixels, no header; the
  label comes from the file name (the OmniRace paper's labels one two three four five ok rock thumbs_up, plus
  none and okay for this project's own files). Rows written here are canonical right hands (a left hand is
  mirrored about its wrist before it is written).
- keypoint-csv: class id, then 42 values x0, y0, ... x20, y20 relative to the wrist and scaled, with a
  `<name>_labels.csv` next to `<name>_keypoint.csv` giving the class names, one per line, and a mapping from
  those names to this project's labels.
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.messages import NUM_LANDMARKS, GestureLabel

_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_CELL = re.compile(rf"^\[\s*({_NUM})\s*[,\s]\s*({_NUM})\s*\]$")
FILE_LABELS = {**{g.value: g for g in GestureLabel}, "ok": GestureLabel.OKAY}
DEFAULT_KEYPOINT_MAP = {"open": GestureLabel.FIVE, "pointer": GestureLabel.ONE, "ok": GestureLabel.OKAY,
                        "close": GestureLabel.NONE}


class DataError(ValueError):
    """A dataset that cannot be read; the message names the file and the line."""


@dataclass
class LandmarkSet:
    """Hands with labels: either pixel landmarks (N,21,2) or ready features (N,42), and where each came from."""

    labels: list[GestureLabel]
    px: np.ndarray | None = None
    features: np.ndarray | None = None
    sources: list[str] | None = None

    def __len__(self) -> int:
        return len(self.labels)


def label_from_filename(path: Path) -> GestureLabel:
    m = re.fullmatch(r"gesture_(.+)\.csv", path.name)
    if not m or m.group(1).lower() not in FILE_LABELS:
        raise DataError(f"{path}: file name must be gesture_<label>.csv with label one of {sorted(FILE_LABELS)}")
    return FILE_LABELS[m.group(1).lower()]


def read_omnirace_file(path: Path) -> np.ndarray:
    """(N, 21, 2) pixel landmarks of one gesture_<label>.csv."""
    rows = []
    with open(path, newline="", encoding="utf-8-sig") as f:
        for lineno, row in enumerate(csv.reader(f), start=1):
            cells = [c.strip() for c in row]
            if not any(cells):
                continue
            if len(cells) != NUM_LANDMARKS:
                raise DataError(f"{path}:{lineno}: expected {NUM_LANDMARKS} cells '[x y]', got {len(cells)}")
            pts = []
            for col, cell in enumerate(cells, start=1):
                m = _CELL.match(cell)
                if not m:
                    raise DataError(f"{path}:{lineno}: cell {col} is {cell[:30]!r}, expected '[x y]' in pixels")
                pts.append((float(m.group(1)), float(m.group(2))))
            arr = np.array(pts)
            if not np.all(np.isfinite(arr)):
                raise DataError(f"{path}:{lineno}: non-finite coordinate")
            rows.append(arr)
    return np.array(rows, dtype=np.float64).reshape(-1, NUM_LANDMARKS, 2)


def read_omnirace_csv(folder: Path) -> LandmarkSet:
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: not a folder of gesture_<label>.csv files")
    files = sorted(folder.glob("gesture_*.csv"))
    if not files:
        raise DataError(f"{folder}: no gesture_<label>.csv files")
    pxs, labels, sources = [], [], []
    for p in files:
        label = label_from_filename(p)
        px = read_omnirace_file(p)
        pxs.append(px)
        labels += [label] * len(px)
        sources += [f"{p.name}:{i + 1}" for i in range(len(px))]
    return LandmarkSet(labels=labels, px=np.concatenate(pxs), sources=sources)


def write_omnirace_rows(folder: Path, label: GestureLabel, px: np.ndarray) -> Path:
    """Append rows (N,21,2) to folder/gesture_<label>.csv; returns the file."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"gesture_{GestureLabel(label).value}.csv"
    with open(path, "a", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        for hand in np.asarray(px).reshape(-1, NUM_LANDMARKS, 2):
            w.writerow([f"[{x:.2f} {y:.2f}]" for x, y in hand])
    return path


def canonical_right(px: np.ndarray, is_left: bool) -> np.ndarray:
    """A left hand mirrored about its wrist, so that stored rows need no handedness column."""
    p = np.array(px, dtype=np.float64, copy=True)
    if is_left:
        p[..., 0] = 2 * p[..., :1, 0] - p[..., 0]
    return p


def parse_label_map(text: str | None) -> dict[str, GestureLabel]:
    """'Open=five,Pointer=one' (or a file of such lines) -> {'open': five, ...}; None: the default mapping."""
    if not text:
        return dict(DEFAULT_KEYPOINT_MAP)
    p = Path(text)
    if p.is_file():
        text = ",".join(line.strip() for line in p.read_text(encoding="utf-8-sig").splitlines() if line.strip())
    out = {}
    for part in text.split(","):
        if not part.strip():
            continue
        if "=" not in part:
            raise DataError(f"--labels: {part!r} must look like Name=label")
        name, label = (s.strip() for s in part.split("=", 1))
        try:
            out[name.lower()] = FILE_LABELS[label.lower()]
        except KeyError:
            raise DataError(f"--labels: {label!r} is not one of {sorted(FILE_LABELS)}") from None
    return out


def _labels_file_for(path: Path) -> Path:
    stem = path.name.removesuffix(".csv").removesuffix("_keypoint")
    return path.with_name(f"{stem}_labels.csv")


def read_keypoint_file(path: Path, mapping: dict[str, GestureLabel]) -> LandmarkSet:
    """Rows of one keypoint CSV; class names from its labels file, mapped; unmapped classes are an error."""
    path = Path(path)
    lab_path = _labels_file_for(path)
    if not lab_path.is_file():
        raise DataError(f"{path}: no class-name file {lab_path.name} next to it")
    names = [ln.strip() for ln in lab_path.read_text(encoding="utf-8-sig").splitlines() if ln.strip()]
    feats, labels, sources = [], [], []
    with open(path, newline="", encoding="utf-8-sig") as f:
        for lineno, row in enumerate(csv.reader(f), start=1):
            if not any(c.strip() for c in row):
                continue
            if len(row) != 1 + 2 * NUM_LANDMARKS:
                raise DataError(f"{path}:{lineno}: expected a class id and {2 * NUM_LANDMARKS} values, got {len(row)} cells")
            try:
                cid = int(row[0])
                vals = np.array([float(v) for v in row[1:]])
            except ValueError:
                raise DataError(f"{path}:{lineno}: not numbers: {','.join(row)[:60]!r}") from None
            if not 0 <= cid < len(names):
                raise DataError(f"{path}:{lineno}: class id {cid} not in {lab_path.name} ({len(names)} classes)")
            if not np.all(np.isfinite(vals)):
                raise DataError(f"{path}:{lineno}: non-finite value")
            name = names[cid]
            if name.lower() not in mapping:
                raise DataError(f"{path}:{lineno}: class {name!r} has no mapping (give --labels {name}=LABEL)")
            feats.append(vals)
            labels.append(mapping[name.lower()])
            sources.append(f"{path.name}:{lineno}")
    if not feats:
        raise DataError(f"{path}: no rows")
    return LandmarkSet(labels=labels, features=np.array(feats), sources=sources)


def read_keypoint_csv(path: Path, mapping: dict[str, GestureLabel]) -> dict[str, LandmarkSet]:
    """One keypoint CSV, or every `*_keypoint.csv` in a folder: {file name: rows}."""
    path = Path(path)
    if path.is_dir():
        files = sorted(path.glob("*_keypoint.csv"))
        if not files:
            raise DataError(f"{path}: no *_keypoint.csv files")
    elif path.is_file():
        files = [path]
    else:
        raise DataError(f"{path}: no such file or folder")
    return {p.name: read_keypoint_file(p, mapping) for p in files}


def keypoint_rows_to_px(features: np.ndarray) -> np.ndarray:
    """Keypoint rows are wrist-relative landmarks up to a scale: as (N,21,2) 'pixels' they give the same features."""
    return np.asarray(features, dtype=np.float64).reshape(-1, NUM_LANDMARKS, 2)
