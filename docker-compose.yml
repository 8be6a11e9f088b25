# OmniRace, full deployment: a Zenoh router, the five services and the simulated ArduCopter.
#   docker compose up                          # simulated ArduCopter (the default profile, see .env)
#   COMPOSE_PROFILES=sitl,camera docker compose up    # ArduPilot's own SITL instead of the simulator
#   COMPOSE_PROFILES=sim,realsense docker compose up  # capture from a RealSense camera (USB passthrough)
# Every service is configured by OMNIRACE_* variables (see `omnirace <service> --help`); deploy/DEPLOYMENT.md
# explains what runs where and how to point flightlink at a real flight controller.
#
# Make the secrets first, once: deploy/zenoh/make-credentials.sh (into deploy/zenoh/credentials, gitignored;
# OMNIRACE_CREDENTIALS_DIR=DIR mounts them from DIR instead). The router admits only a service that logs in with
# its own password (mounted read-only from there), and every published port is bound to this host's loopback:
# nothing here is reachable from another machine. For links between machines use deploy/compose.secure.yml (TLS
# with client certificates and access rules).
#
# Images: two, built from deploy/Dockerfile, each by one service (gesture builds omnirace/core, handpose
# omnirace/vision; the others run what they built and never pull). `up` builds them every time, from the build
# cache when nothing changed, so the containers run this checkout's code and never an image of the same name from
# a registry. Starting only some services (`up router capture`) needs the images first: `docker compose build`.
name: omnirace

x-core: &core
  image: omnirace/core:0.1.0
  pull_policy: never
  restart: unless-stopped
  init: true
  depends_on: [router]

x-vision: &vision
  image: omnirace/vision:0.1.0
  pull_policy: never
  restart: unless-stopped
  init: true
  depends_on: [router]
  # Frames go through Zenoh shared memory: every message passes the router (the services are its clients), so
  # the router, capture and handpose share one IPC namespace, the router's, with its own /dev/shm (nothing of it
  # in the host's; it goes with the router's container). A link whose two ends do not share it copies each frame
  # over TCP instead. Zenoh locks its 16 MiB pools in memory, which a container may not do without IPC_LOCK:
  # without it the pool is not made, and each frame is copied through the router as well.
  ipc: "service:router"
  cap_add: [IPC_LOCK]

x-env: &env
  OMNIRACE_CONNECT: tcp/router:7447
  OMNIRACE_VEHICLE: ${OMNIRACE_VEHICLE:-drone1}
  OMNIRACE_LOG_LEVEL: ${OMNIRACE_LOG_LEVEL:-INFO}
  # each service's own password, mounted from deploy/zenoh/credentials/passwords/<user>; OMNIRACE_USER names it
  OMNIRACE_SECRET_FILE: /run/secrets/omnirace-password

# The autopilot's MAVLink port is listening: read from /proc, since a TCP probe would take the one client place
# that ArduPilot's serial0 (and the simulator, like it) has, and flightlink would be refused.
x-mavlink-listening: &mavlink-listening
  test: ["CMD-SHELL", "grep -Eq '^ *[0-9]+: [0-9A-F]+:1680 [0-9A-F]+:0000 0A ' /proc/net/tcp /proc/net/tcp6"]
  interval: 2s
  timeout: 5s
  retries: 5
  start_period: 120s

services:
  router:
    image: eclipse/zenoh:1.10.2
    init: true
    restart: unless-stopped
    # no REST plugin (deploy/zenoh/router.json5 says why): zenohd would start one on 8000 unless told not to
    command: ["-c", "/etc/zenoh/router.json5", "--rest-http-port", "none"]
    volumes:
      - "./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/dictionary.txt:/etc/zenoh/credentials/dictionary.txt:ro"
    # the IPC namespace (and /dev/shm) capture and handpose join; Zenoh's pools are 16 MiB each, locked in memory
    # (IPC_LOCK: with capture and handpose holding it and the router not, handpose stopped getting frames after a
    # few dozen)
    ipc: shareable
    shm_size: 256m
    cap_add: [IPC_LOCK]
    # tools on this host (`omnirace spy`, `omnirace command`) connect here with --connect tcp/127.0.0.1:7447
    ports: ["127.0.0.1:7447:7447"]

  capture:
    <<: *vision
    command: ["capture"]
    environment:
      <<: *env
      OMNIRACE_USER: capture
      OMNIRACE_SOURCE: ${OMNIRACE_SOURCE:-auto}
    volumes: ["${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/passwords/capture:/run/secrets/omnirace-password:ro"]
    # a webcam: add `devices: ["/dev/video0:/dev/video0"]`; with no camera it falls back to the synthetic source
    profiles: ["camera"]

  handpose:
    <<: *vision
    build: { context: ., dockerfile: deploy/Dockerfile, target: vision }
    pull_policy: build
    command: ["handpose"]
    # the models run on LiteRT with one thread per core; OMNIRACE_LANDMARK_MODEL=lite halves the time per frame
    environment: { <<: *env, OMNIRACE_USER: handpose }
    volumes: ["${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/passwords/handpose:/run/secrets/omnirace-password:ro"]

  gesture:
    <<: *core
    build: { context: ., dockerfile: deploy/Dockerfile, target: core }
    pull_policy: build
    command: ["gesture"]
    environment: { <<: *env, OMNIRACE_USER: gesture }
    volumes: ["${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/passwords/gesture:/run/secrets/omnirace-password:ro"]

  arbiter:
    <<: *core
    command: ["arbiter"]
    environment: { <<: *env, OMNIRACE_USER: arbiter }
    volumes: ["${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/passwords/arbiter:/run/secrets/omnirace-password:ro"]

  flightlink:
    <<: *core
    command: ["flightlink"]
    environment:
      <<: *env
      OMNIRACE_USER: flightlink
      # `autopilot` is the simulator (sim profile) or the SITL (sitl profile), whichever runs; a flight
      # controller: OMNIRACE_LINK=/dev/ttyACM0,921600 (and its `devices:`)
      OMNIRACE_LINK: ${OMNIRACE_LINK:-tcp:autopilot:5760}
      OMNIRACE_SIGNING_KEY: ${OMNIRACE_SIGNING_KEY:-}
    volumes: ["${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/passwords/flightlink:/run/secrets/omnirace-password:ro"]
    # its first connection finds the autopilot listening; without a sim or SITL (a flight controller) it starts
    # with the router alone
    depends_on:
      router: { condition: service_started }
      sim: { condition: service_healthy, required: false }
      sitl: { condition: service_healthy, required: false }
    # ground-station forwarding writes what it receives to the autopilot: this host only
    ports: ["127.0.0.1:14550:14550/udp"]

  sim:
    <<: *core
    # the recommended GCS failsafe (common.autopilot.RECOMMENDED_FAILSAFE): flightlink does not arm without one
    command: ["sim", "--mavlink", "tcp:0.0.0.0:5760", "--param", "FS_GCS_ENABLE=5", "--param", "FS_GCS_TIMEOUT=3"]
    environment: { <<: *env, OMNIRACE_USER: sim }
    volumes: ["${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/passwords/sim:/run/secrets/omnirace-password:ro"]
    healthcheck: *mavlink-listening
    networks:
      default: { aliases: [autopilot] }
    profiles: ["sim"]

  # ArduPilot's own SITL (ArduCopter, built from a pinned release tag by deploy/sitl/Dockerfile: a first build
  # compiles it, several minutes), with the same GCS failsafe as the simulator. Run one of `sim` and `sitl`.
  sitl:
    image: ardupilot-sitl:${ARDUPILOT_TAG:-Copter-4.6.2}
    build:
      context: deploy/sitl
      target: sitl
      args: { ARDUPILOT_TAG: "${ARDUPILOT_TAG:-Copter-4.6.2}" }
    pull_policy: build
    init: true
    restart: unless-stopped
    healthcheck: *mavlink-listening
    networks:
      default: { aliases: [autopilot] }
    profiles: ["sitl"]
    # its MAVLink accepts any command from whoever connects: this host only (and flightlink holds its one client
    # place while it runs)
    ports: ["127.0.0.1:5760:5760"]

  # capture from a RealSense D435 attached to this host (USB passthrough), instead of the `camera` profile
  capture-realsense:
    <<: *vision
    command: ["capture", "--source", "realsense"]
    environment: { <<: *env, OMNIRACE_USER: capture }
    volumes: ["${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/passwords/capture:/run/secrets/omnirace-password:ro"]
    privileged: true
    devices: ["/dev/bus/usb:/dev/bus/usb"]
    profiles: ["realsense"]
