"""Model provisioning: the uncompressed bundle, where it is looked for, idempotent fetch, the no-model error."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from common.service import StartupError
from services.handpose import models
from services.handpose.landmarker import Landmarker
from services.handpose.models import (
    FetchError,
    ModelMissingError,
    build_bundle,
    resolve_model_path,
)
from tests.support import REPO, Mesh


def fake_wheel(path: Path, members: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for name, data in members.items():
            z.writestr(name, data)
    return path


def test_bundle_is_stored_uncompressed_with_the_two_models(tmp_path: Path) -> None:
    det, lm = b"D" * 5000, b"L" * 7000
    wheel = fake_wheel(tmp_path / "mediapipe-0.10.21-x.whl", {
        "mediapipe/modules/palm_detection/palm_detection_full.tflite": det,
        "mediapipe/modules/palm_detection/palm_detection_lite.tflite": b"wrong",
        "mediapipe/modules/hand_landmark/hand_landmark_full.tflite": lm,
        "mediapipe/modules/hand_landmark/hand_landmark_lite.tflite": b"lite",
        "mediapipe/__init__.py": b"",
    })
    out = build_bundle(wheel, tmp_path / "cache" / "hand_landmarker.task")
    with zipfile.ZipFile(out) as z:
        infos = {i.filename: i for i in z.infolist()}
        assert set(infos) == {"hand_detector.tflite", "hand_landmarks_detector.tflite"}
        assert all(i.compress_type == zipfile.ZIP_STORED for i in infos.values())
        assert z.read("hand_detector.tflite") == det and z.read("hand_landmarks_detector.tflite") == lm
    lite = build_bundle(wheel, tmp_path / "lite.task", "lite")
    with zipfile.ZipFile(lite) as z:
        assert z.read("hand_landmarks_detector.tflite") == b"lite"
    assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == ["hand_landmarker.task"]  # no leftovers


def test_bundle_from_a_bad_wheel_says_why(tmp_path: Path) -> None:
    wheel = fake_wheel(tmp_path / "w.whl", {"mediapipe/modules/hand_landmark/hand_landmark_full.tflite": b"x"})
    with pytest.raises(FetchError, match="palm_detection_full"):
        build_bundle(wheel, tmp_path / "out.task")
    junk = tmp_path / "junk.whl"
    junk.write_bytes(b"not a zip")
    with pytest.raises(FetchError, match="not a readable wheel"):
        build_bundle(junk, tmp_path / "out.task")
    assert not (tmp_path / "out.task").exists()


def test_the_real_bundle_is_uncompressed_and_loads(hand_model: Path) -> None:
    with zipfile.ZipFile(hand_model) as z:
        names = {i.filename: i.compress_type for i in z.infolist()}
    assert names == {"hand_detector.tflite": zipfile.ZIP_STORED, "hand_landmarks_detector.tflite": zipfile.ZIP_STORED}
    with Landmarker(hand_model, video=True) as lm:
        assert lm.video


def test_resolution_order_and_the_missing_model_message(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cache = tmp_path / "cache"
    monkeypatch.setenv("OMNIRACE_MODEL_DIR", str(cache))
    monkeypatch.delenv("OMNIRACE_HAND_MODEL", raising=False)
    with pytest.raises(ModelMissingError) as e:
        resolve_model_path()
    assert isinstance(e.value, StartupError)
    assert "omnirace models fetch" in str(e.value) and "--hand-model" in str(e.value) and "\n" not in str(e.value)
    cache.mkdir()
    (cache / "hand_landmarker.task").write_bytes(b"x")
    assert resolve_model_path() == cache / "hand_landmarker.task"
    env_model = tmp_path / "env.task"
    env_model.write_bytes(b"x")
    monkeypatch.setenv("OMNIRACE_HAND_MODEL", str(env_model))
    assert resolve_model_path() == env_model
    explicit = tmp_path / "explicit.task"
    with pytest.raises(ModelMissingError, match="--hand-model"):
        resolve_model_path(explicit)
    explicit.write_bytes(b"x")
    assert resolve_model_path(explicit) == explicit


def test_fetch_is_idempotent_when_cached(tmp_path: Path, hand_model: Path, monkeypatch: pytest.MonkeyPatch,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("OMNIRACE_MODEL_DIR", str(tmp_path))
    monkeypatch.delenv("OMNIRACE_HAND_MODEL", raising=False)
    shutil.copy(hand_model, tmp_path / "hand_landmarker.task")

    def no_download(dest: Path) -> Path:
        raise AssertionError("fetch downloaded although the bundle was cached")

    monkeypatch.setattr(models, "download_wheel", no_download)
    assert models.main(["fetch"]) == 0
    assert capsys.readouterr().out.strip() == str(tmp_path / "hand_landmarker.task")
    assert models.main(["path"]) == 0
    assert capsys.readouterr().out.strip() == str(tmp_path / "hand_landmarker.task")


def test_one_download_caches_every_variant(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("OMNIRACE_MODEL_DIR", str(tmp_path / "models"))
    downloads = []

    def download(dest: Path) -> Path:
        downloads.append(dest)
        return fake_wheel(dest / "mediapipe-0.10.21-x.whl", {
            "mediapipe/modules/palm_detection/palm_detection_full.tflite": b"D",
            "mediapipe/modules/hand_landmark/hand_landmark_full.tflite": b"F",
            "mediapipe/modules/hand_landmark/hand_landmark_lite.tflite": b"L",
        })

    monkeypatch.setattr(models, "download_wheel", download)
    monkeypatch.setattr(models, "check_loads", lambda path: None)  # the fake models would not load
    full = models.fetch(variant="full")
    lite = models.fetch(variant="lite")
    assert len(downloads) == 1, "the lite model needed a second download"
    with zipfile.ZipFile(full) as zf, zipfile.ZipFile(lite) as zl:
        assert zf.read("hand_landmarks_detector.tflite") == b"F" and zl.read("hand_landmarks_detector.tflite") == b"L"


def test_a_variant_that_fails_to_build_alongside_does_not_fail_the_fetch(tmp_path: Path,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("OMNIRACE_MODEL_DIR", str(tmp_path / "models"))
    monkeypatch.setattr(models, "download_wheel", lambda dest: fake_wheel(dest / "mediapipe-0.10.21-x.whl", {
        "mediapipe/modules/palm_detection/palm_detection_full.tflite": b"D",
        "mediapipe/modules/hand_landmark/hand_landmark_full.tflite": b"F",
    }))  # no lite model in this wheel
    monkeypatch.setattr(models, "check_loads", lambda path: None)
    assert models.fetch(variant="full").is_file()
    assert not models.cached_model_path("lite").exists()


def test_fetch_from_pypi_into_an_empty_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("OMNIRACE_MODEL_DIR", str(tmp_path / "models"))
    try:
        out = models.fetch()
    except FetchError as e:
        if "pip download" in str(e):
            pytest.skip(f"PyPI not reachable: {e}")
        raise
    assert out == tmp_path / "models" / "hand_landmarker.task" and out.stat().st_size > 5_000_000


def test_services_without_a_model_exit_with_one_line(tmp_path: Path, mesh: Mesh) -> None:
    env = mesh.env(OMNIRACE_MODEL_DIR=str(tmp_path))
    env.pop("OMNIRACE_HAND_MODEL", None)
    r = subprocess.run([sys.executable, "-m", "services.handpose"], cwd=REPO, env=env, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 1
    lines = [line for line in r.stderr.splitlines() if " ERROR " in line and "omnirace.handpose: " in line]
    assert len(lines) == 1 and "omnirace models fetch" in lines[0], r.stderr
    r = subprocess.run([sys.executable, "-c", "import sys; from services.handpose.models import main; "
                        "sys.exit(main(['path']))"], cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "omnirace models fetch" in r.stderr
