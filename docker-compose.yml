# OmniRace, full deployment: a Zenoh router, the five services and the simulated ArduCopter.
#   docker compose up                          # simulated ArduCopter (the default profile, see .env)
#   COMPOSE_PROFILES=sitl,camera docker compose up    # an ArduPilot SITL container instead of the simulator
#   COMPOSE_PROFILES=sim,realsense docker compose up  # capture from a RealSense camera (USB passthrough)
# Every service is configured by OMNIRACE_* variables (see `omnirace <service> --help`); deploy/DEPLOYMENT.md
# explains what runs where and how to point flightlink at a real flight controller.
#
# Make the secrets first, once: deploy/zenoh/make-credentials.sh (into deploy/zenoh/credentials, gitignored).
# The router admits only a service that logs in with its own password (mounted read-only from there), and every
# published port is bound to this host's loopback: nothing here is reachable from another machine. For links
# between machines use deploy/compose.secure.yml (TLS with client certificates and access rules).
name: omnirace

x-core: &core
  image: omnirace/core:0.1.0
  build: { context: ., dockerfile: deploy/Dockerfile, target: core }
  restart: unless-stopped
  init: true
  depends_on: [router]

x-vision: &vision
  image: omnirace/vision:0.1.0
  build: { context: ., dockerfile: deploy/Dockerfile, target: vision }
  restart: unless-stopped
  init: true
  depends_on: [router]
  # frames go through Zenoh shared memory between capture and handpose
  ipc: host

x-env: &env
  OMNIRACE_CONNECT: tcp/router:7447
  OMNIRACE_VEHICLE: ${OMNIRACE_VEHICLE:-drone1}
  OMNIRACE_LOG_LEVEL: ${OMNIRACE_LOG_LEVEL:-INFO}
  # each service's own password, mounted from deploy/zenoh/credentials/passwords/<user>; OMNIRACE_USER names it
  OMNIRACE_SECRET_FILE: /run/secrets/omnirace-password

services:
  router:
    image: eclipse/zenoh:1.10.2
    init: true
    restart: unless-stopped
    # no REST plugin (deploy/zenoh/router.json5 says why): zenohd would start one on 8000 unless told not to
    command: ["-c", "/etc/zenoh/router.json5", "--rest-http-port", "none"]
    volumes:
      - "./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro"
      - "./deploy/zenoh/credentials/dictionary.txt:/etc/zenoh/credentials/dictionary.txt:ro"
    # tools on this host (`omnirace spy`, `omnirace command`) connect here with --connect tcp/127.0.0.1:7447
    ports: ["127.0.0.1:7447:7447"]

  capture:
    <<: *vision
    command: ["capture"]
    environment:
      <<: *env
      OMNIRACE_USER: capture
      OMNIRACE_SOURCE: ${OMNIRACE_SOURCE:-auto}
    volumes: ["./deploy/zenoh/credentials/passwords/capture:/run/secrets/omnirace-password:ro"]
    # a webcam: add `devices: ["/dev/video0:/dev/video0"]`; with no camera it falls back to the synthetic source
    profiles: ["camera"]

  handpose:
    <<: *vision
    command: ["handpose"]
    # the models run on LiteRT with one thread per core; OMNIRACE_LANDMARK_MODEL=lite halves the time per frame
    environment: { <<: *env, OMNIRACE_USER: handpose }
    volumes: ["./deploy/zenoh/credentials/passwords/handpose:/run/secrets/omnirace-password:ro"]

  gesture:
    <<: *core
    command: ["gesture"]
    environment: { <<: *env, OMNIRACE_USER: gesture }
    volumes: ["./deploy/zenoh/credentials/passwords/gesture:/run/secrets/omnirace-password:ro"]

  arbiter:
    <<: *core
    command: ["arbiter"]
    environment: { <<: *env, OMNIRACE_USER: arbiter }
    volumes: ["./deploy/zenoh/credentials/passwords/arbiter:/run/secrets/omnirace-password:ro"]

  flightlink:
    <<: *core
    command: ["flightlink"]
    environment:
      <<: *env
      OMNIRACE_USER: flightlink
      # tcp:sim:5760 (simulator), tcp:sitl:5760 (SITL profile), /dev/ttyACM0,921600 (a flight controller)
      OMNIRACE_LINK: ${OMNIRACE_LINK:-tcp:sim:5760}
      OMNIRACE_SIGNING_KEY: ${OMNIRACE_SIGNING_KEY:-}
    volumes: ["./deploy/zenoh/credentials/passwords/flightlink:/run/secrets/omnirace-password:ro"]
    # ground-station forwarding writes what it receives to the autopilot: this host only
    ports: ["127.0.0.1:14550:14550/udp"]

  sim:
    <<: *core
    # the recommended GCS failsafe (common.autopilot.RECOMMENDED_FAILSAFE): flightlink does not arm without one
    command: ["sim", "--mavlink", "tcp:0.0.0.0:5760", "--param", "FS_GCS_ENABLE=5", "--param", "FS_GCS_TIMEOUT=3"]
    environment: { <<: *env, OMNIRACE_USER: sim }
    volumes: ["./deploy/zenoh/credentials/passwords/sim:/run/secrets/omnirace-password:ro"]
    profiles: ["sim"]

  # ArduPilot's own SITL in a container; set OMNIRACE_LINK=tcp:sitl:5760 for flightlink.
  sitl:
    image: ${SITL_IMAGE:-radarku/ardupilot-sitl}
    restart: unless-stopped
    profiles: ["sitl"]
    # its MAVLink accepts any command from whoever connects: this host only
    ports: ["127.0.0.1:5760:5760"]

  # capture from a RealSense D435 attached to this host (USB passthrough), instead of the `camera` profile
  capture-realsense:
    <<: *vision
    command: ["capture", "--source", "realsense"]
    environment: { <<: *env, OMNIRACE_USER: capture }
    volumes: ["./deploy/zenoh/credentials/passwords/capture:/run/secrets/omnirace-password:ro"]
    privileged: true
    devices: ["/dev/bus/usb:/dev/bus/usb"]
    profiles: ["realsense"]
