# OmniRace with access control: an override of docker-compose.yml (deploy/DEPLOYMENT.md, "Access control").
#   deploy/zenoh/make-credentials.sh [ROUTER_NAME_OR_IP ...]
#   docker compose -f docker-compose.yml -f deploy/compose.secure.yml up
# - the router (deploy/zenoh/acl/router-acl.json5) listens on TLS only and admits only a client that presents a
#   certificate of this deployment's CA; every service presents its own (common name = the service), mounted
#   read-only with nothing else from deploy/zenoh/credentials, and may do only what that name is allowed: the
#   arbiter puts only on omnirace/*/command/arbiter, the console (`omnirace command`) only on .../command/console;
# - only that TLS port is published, on this host's loopback: to reach it from another machine (flightlink on a
#   companion computer), see DEPLOYMENT.md, "Companion computer";
# - MAVLink lives on a network of its own (`mavlink`, internal: no route out, nothing published on the host)
#   where only flightlink and the autopilot (sim or SITL) are attached; the sim serves MAVLink on that network's
#   address only, so no other container can reach it.

x-tls-env: &tls-env
  OMNIRACE_CONNECT: tls/router:7448

services:
  router:
    command: !override ["-c", "/etc/zenoh/acl/router-acl.json5", "--rest-http-port", "none"]
    volumes: !override
      - "./deploy/zenoh/acl/router-acl.json5:/etc/zenoh/acl/router-acl.json5:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/ca.pem:/etc/zenoh/tls/ca.pem:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/router.pem:/etc/zenoh/tls/router.pem:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/router.key:/etc/zenoh/tls/router.key:ro"
    # ROUTER_BIND=0.0.0.0 (or one interface's address) publishes it to other machines, still TLS-only
    ports: !override ["${ROUTER_BIND:-127.0.0.1}:7448:7448"]

  capture:
    environment: { <<: *tls-env, OMNIRACE_ZENOH_CONFIG: /etc/omnirace/zenoh/capture.json5 }
    volumes:
      - "./deploy/zenoh/acl/clients:/etc/omnirace/zenoh:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/ca.pem:/etc/omnirace/tls/ca.pem:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/capture.pem:/etc/omnirace/tls/capture.pem:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/capture.key:/etc/omnirace/tls/capture.key:ro"
  capture-realsense:
    environment: { <<: *tls-env, OMNIRACE_ZENOH_CONFIG: /etc/omnirace/zenoh/capture.json5 }
    volumes:
      - "./deploy/zenoh/acl/clients:/etc/omnirace/zenoh:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/ca.pem:/etc/omnirace/tls/ca.pem:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/capture.pem:/etc/omnirace/tls/capture.pem:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/capture.key:/etc/omnirace/tls/capture.key:ro"
  handpose:
    environment: { <<: *tls-env, OMNIRACE_ZENOH_CONFIG: /etc/omnirace/zenoh/handpose.json5 }
    volumes:
      - "./deploy/zenoh/acl/clients:/etc/omnirace/zenoh:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/ca.pem:/etc/omnirace/tls/ca.pem:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/handpose.pem:/etc/omnirace/tls/handpose.pem:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/handpose.key:/etc/omnirace/tls/handpose.key:ro"
  gesture:
    environment: { <<: *tls-env, OMNIRACE_ZENOH_CONFIG: /etc/omnirace/zenoh/gesture.json5 }
    volumes:
      - "./deploy/zenoh/acl/clients:/etc/omnirace/zenoh:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/ca.pem:/etc/omnirace/tls/ca.pem:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/gesture.pem:/etc/omnirace/tls/gesture.pem:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/gesture.key:/etc/omnirace/tls/gesture.key:ro"
  arbiter:
    environment: { <<: *tls-env, OMNIRACE_ZENOH_CONFIG: /etc/omnirace/zenoh/arbiter.json5 }
    volumes:
      - "./deploy/zenoh/acl/clients:/etc/omnirace/zenoh:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/ca.pem:/etc/omnirace/tls/ca.pem:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/arbiter.pem:/etc/omnirace/tls/arbiter.pem:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/arbiter.key:/etc/omnirace/tls/arbiter.key:ro"

  flightlink:
    environment:
      <<: *tls-env
      OMNIRACE_ZENOH_CONFIG: /etc/omnirace/zenoh/flightlink.json5
      # 172.31.57.10 = the autopilot on the mavlink network: the sim or the SITL, whichever profile runs
      OMNIRACE_LINK: ${OMNIRACE_LINK:-tcp:172.31.57.10:5760}
    volumes:
      - "./deploy/zenoh/acl/clients:/etc/omnirace/zenoh:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/ca.pem:/etc/omnirace/tls/ca.pem:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/flightlink.pem:/etc/omnirace/tls/flightlink.pem:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/flightlink.key:/etc/omnirace/tls/flightlink.key:ro"
    networks: [default, mavlink]
    # ground-station forwarding writes what it receives to the autopilot: not reachable from outside here
    ports: !reset []

  sim:
    environment: { <<: *tls-env, OMNIRACE_ZENOH_CONFIG: /etc/omnirace/zenoh/sim.json5 }
    volumes:
      - "./deploy/zenoh/acl/clients:/etc/omnirace/zenoh:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/ca.pem:/etc/omnirace/tls/ca.pem:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/sim.pem:/etc/omnirace/tls/sim.pem:ro"
      - "${OMNIRACE_CREDENTIALS_DIR:-./deploy/zenoh/credentials}/tls/sim.key:/etc/omnirace/tls/sim.key:ro"
    command: !override ["sim", "--mavlink", "tcp:172.31.57.10:5760", "--param", "FS_GCS_ENABLE=5", "--param",
                        "FS_GCS_TIMEOUT=3"]
    networks:
      default: {}
      mavlink: { ipv4_address: 172.31.57.10 }

  sitl:
    # the autopilot needs no Zenoh: it is on the mavlink network only, at the sim's address (one of the two runs),
    # and its port is not published
    networks: !override
      mavlink: { ipv4_address: 172.31.57.10 }
    ports: !reset []

networks:
  mavlink:
    internal: true
    ipam:
      config: [{ subnet: 172.31.57.0/24 }]
