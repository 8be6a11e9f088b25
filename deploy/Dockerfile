# One image per kind of service, from one file:
#   core   - flightlink, arbiter, gesture, sim and the CLI tools (no OpenCV, no MediaPipe, no torch)
#   vision - capture and handpose (OpenCV headless, MediaPipe, LiteRT, the hand models built at image build time)
# docker-compose.yml builds each once (`docker compose build`); every service runs `omnirace <service>`.
#
# Layers are ordered by how often they change, so that the build cache carries most of a rebuild: the pinned
# dependencies (from pyproject.toml only) first, the hand models next, the code last. A change of code reinstalls
# only OmniRace itself (--no-deps, then `pip check` proves the pinned dependencies are all there). No BuildKit-only
# syntax: the classic builder, which Compose falls back to without buildx, builds it as well.
FROM python:3.11-slim AS base
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore
WORKDIR /app
COPY pyproject.toml deploy/requirements.py /build/
RUN python /build/requirements.py /build/pyproject.toml > /build/core.txt && pip install -r /build/core.txt

FROM base AS core
COPY pyproject.toml README.md ./
COPY common common
COPY services services
COPY tools tools
RUN pip install --no-deps . && pip check && rm -rf build *.egg-info
ENTRYPOINT ["omnirace"]
CMD ["--help"]

FROM base AS vision
# libusb for pyrealsense2 (RealSense cameras); GL/EGL and glib for MediaPipe's native library
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libgl1 libegl1 libgles2 libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/*
RUN python /build/requirements.py /build/pyproject.toml vision realsense > /build/vision.txt \
 && pip install -r /build/vision.txt
# The hand models, from the mediapipe wheel `omnirace models fetch` names, built with only the code that builds
# them: a change of code elsewhere keeps this layer (and does not download the wheel again). Both landmark models:
# handpose takes full unless OMNIRACE_LANDMARK_MODEL=lite (about half the time per frame).
COPY common common
COPY services/__init__.py services/
COPY services/handpose services/handpose
ENV OMNIRACE_MODEL_DIR=/models
RUN python -c "from services.handpose.models import main; raise SystemExit(main(['fetch']) or main(['fetch', '--lite']))"
COPY pyproject.toml README.md ./
COPY common common
COPY services services
COPY tools tools
RUN pip install --no-deps . && pip check && rm -rf build *.egg-info
ENTRYPOINT ["omnirace"]
CMD ["--help"]
