# One image per kind of service, from one file:
#   core   - flightlink, arbiter, gesture, sim and the CLI tools (no OpenCV, no MediaPipe, no torch)
#   vision - capture and handpose (OpenCV headless, MediaPipe, the hand model built at image build time)
# The compose file builds both; each service runs `omnirace <service>`.
FROM python:3.11-slim AS core
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app
COPY pyproject.toml README.md ./
COPY common common
COPY services services
COPY tools tools
RUN pip install .
ENTRYPOINT ["omnirace"]
CMD ["--help"]

FROM core AS vision
# libusb for pyrealsense2 (RealSense cameras); GL/EGL and glib for MediaPipe's native library
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libgl1 libegl1 libgles2 libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/*
RUN pip install '.[vision,realsense]'
ENV OMNIRACE_MODEL_DIR=/models
# both landmark models: handpose takes full unless OMNIRACE_LANDMARK_MODEL=lite (about half the time per frame)
RUN omnirace models fetch && omnirace models fetch --lite
