"""`omnirace models`: build, cache and locate the `hand_landmarker.task` bundle.

mediapipe >= 0.10.30 ships no model files. The mediapipe 0.10.21 wheel on PyPI carries Apache-2.0 palm
detection and hand landmark models that together make a working bundle; `fetch` downloads that wheel (no
dependencies, so nothing is installed), takes the two files and stores them as an uncompressed zip, which is
what the Tasks runtime requires (it memory-maps the members).
"""

from __future__ import annotations

import argparse
import logging
import os
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

from services.handpose.errors import ModelMissingError
from services.handpose.landmarker import Landmarker

WHEEL_REQUIREMENT = "mediapipe==0.10.21"
BUNDLE_NAME = "hand_landmarker.task"
DETECTOR_SOURCE = "mediapipe/modules/palm_detection/palm_detection_full.tflite"  # the lite one has no metadata
log = logging.getLogger("omnirace.handpose.models")

# landmark model variant -> (cached bundle name, path inside the wheel); full is the default and the accurate one,
# lite about halves the per-frame time on a slow CPU
VARIANTS = {
    "full": (BUNDLE_NAME, "mediapipe/modules/hand_landmark/hand_landmark_full.tflite"),
    "lite": ("hand_landmarker_lite.task", "mediapipe/modules/hand_landmark/hand_landmark_lite.tflite"),
}


def bundle_members(variant: str = "full") -> dict[str, str]:
    """Bundle member name -> path inside the wheel."""
    return {"hand_detector.tflite": DETECTOR_SOURCE, "hand_landmarks_detector.tflite": VARIANTS[variant][1]}
MODEL_DIR_ENV = "OMNIRACE_MODEL_DIR"
HAND_MODEL_ENV = "OMNIRACE_HAND_MODEL"
HOW_TO_GET = "run `omnirace models fetch` (downloads it from PyPI once) or pass --hand-model PATH to an official hand_landmarker.task"


class FetchError(RuntimeError):
    """The download or the bundle build failed; the message says at which step."""


def cache_dir() -> Path:
    raw = os.environ.get(MODEL_DIR_ENV, "").strip()
    return Path(raw).expanduser() if raw else Path.home() / ".cache" / "omnirace" / "models"


def cached_model_path(variant: str = "full") -> Path:
    return cache_dir() / VARIANTS[variant][0]


def resolve_model_path(explicit: Path | None = None, variant: str = "full") -> Path:
    """The bundle to load: `explicit`, else $OMNIRACE_HAND_MODEL, else the cache's bundle of `variant` (full or
    lite); ModelMissingError if absent."""
    if explicit is not None:
        where, path = "--hand-model", Path(explicit).expanduser()
    elif os.environ.get(HAND_MODEL_ENV, "").strip():
        where, path = HAND_MODEL_ENV, Path(os.environ[HAND_MODEL_ENV].strip()).expanduser()
    else:
        where, path = "the model cache", cached_model_path(variant)
    if not path.is_file():
        how = HOW_TO_GET if variant == "full" else HOW_TO_GET.replace("models fetch`", "models fetch --lite`")
        raise ModelMissingError(f"no hand landmarker model at {path} ({where}): {how}")
    return path


def build_bundle(wheel: Path, out: Path, variant: str = "full") -> Path:
    """Write the uncompressed bundle from the two model files of a mediapipe wheel (atomically)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + f".{os.getpid()}.part")
    try:
        with zipfile.ZipFile(wheel) as whl, zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as task:
            names = set(whl.namelist())
            for member, source in bundle_members(variant).items():
                if source not in names:
                    raise FetchError(f"{wheel.name} has no {source}")
                task.writestr(zipfile.ZipInfo(member, date_time=(2025, 1, 1, 0, 0, 0)), whl.read(source),
                              compress_type=zipfile.ZIP_STORED)
        tmp.replace(out)
    except zipfile.BadZipFile as e:
        raise FetchError(f"{wheel.name} is not a readable wheel: {e}") from None
    finally:
        tmp.unlink(missing_ok=True)
    return out


def check_loads(path: Path) -> None:
    """Open (and close) a HandLandmarker on the bundle; raises FetchError if the runtime rejects it."""
    try:
        with Landmarker(path, video=False):
            pass
    except Exception as e:
        raise FetchError(f"{path} does not load as a hand landmarker: {e}") from None


def download_wheel(dest: Path) -> Path:
    cmd = [sys.executable, "-m", "pip", "download", WHEEL_REQUIREMENT, "--no-deps", "--only-binary=:all:",
           "--disable-pip-version-check", "-q", "-d", str(dest)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        raise FetchError(f"`pip download {WHEEL_REQUIREMENT}` failed: {tail[0]}")
    wheels = sorted(dest.glob("mediapipe-*.whl"))
    if not wheels:
        raise FetchError(f"`pip download {WHEEL_REQUIREMENT}` produced no wheel")
    return wheels[0]


def fetch(force: bool = False, variant: str = "full") -> Path:
    """The cached bundle, built from the PyPI wheel unless it is already there and loads."""
    out = cached_model_path(variant)
    if out.is_file() and not force:
        try:
            check_loads(out)
            return out
        except FetchError:
            pass  # a damaged cache entry is rebuilt below
    with tempfile.TemporaryDirectory(prefix="omnirace-models-") as tmp:
        wheel = download_wheel(Path(tmp))
        build_bundle(wheel, out, variant)
        check_loads(out)
        # the wheel carries every variant: cache the missing ones now rather than download it again for them
        for other in VARIANTS:
            extra = cached_model_path(other)
            if other == variant or extra.is_file():
                continue
            try:
                build_bundle(wheel, extra, other)
                check_loads(extra)
            except FetchError as e:
                log.warning("the %s model was not cached as well: %s", other, e)
                extra.unlink(missing_ok=True)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="omnirace models",
        description="Provision the MediaPipe hand landmarker bundle. The cache directory is "
                    f"${MODEL_DIR_ENV} (default ~/.cache/omnirace/models).",
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("fetch", help=f"build {BUNDLE_NAME} from the {WHEEL_REQUIREMENT} wheel on PyPI, cache it, check "
                                     "that it loads, print its path (no download when cached; a download "
                                     "caches the other landmark variant too)")
    f.add_argument("--force", action="store_true", help="rebuild even when a cached bundle loads")
    f.add_argument("--lite", action="store_true", help="use the lite landmark model (faster, a little less accurate); "
                                                       "cached as hand_landmarker_lite.task; handpose loads it with "
                                                       "--landmark-model lite")
    sub.add_parser("path", help="print the path of the model the services would use (exit 1 if there is none)")
    args = p.parse_args(argv)
    if args.cmd == "fetch":
        try:
            print(fetch(force=args.force, variant="lite" if args.lite else "full"))
        except FetchError as e:
            print(f"omnirace models fetch: {e}", file=sys.stderr)
            return 1
        return 0
    try:
        print(resolve_model_path())
    except ModelMissingError as e:
        print(f"omnirace models path: {e}", file=sys.stderr)
        return 1
    return 0


def ensure_model(explicit: Path | None = None) -> Path:
    """The model the services would use, fetching it into the cache first if there is none (the set-up step)."""
    try:
        return resolve_model_path(explicit)
    except ModelMissingError:
        if explicit is not None or os.environ.get(HAND_MODEL_ENV, "").strip():
            raise
    return fetch()
