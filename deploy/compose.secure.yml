# OmniRace with access control: an override of docker-compose.yml (deploy/DEPLOYMENT.md, "Access control").
#   docker compose -f docker-compose.yml -f deploy/compose.secure.yml up
# - the router enforces deploy/zenoh/acl/router-acl.json5: every service logs in with its own user, and only
#   the arbiter and the console (`omnirace command`) may put on omnirace/*/command;
# - MAVLink lives on a network of its own (`mavlink`, internal: no route out, nothing published on the host)
#   where only flightlink and the autopilot (sim or SITL) are attached; the sim serves MAVLink on that network's
#   address only, so no other container can reach it.
# The credentials shipped in deploy/zenoh/acl are DEV-ONLY placeholders: replace them (and the client files)
# before a vehicle flies with this.

x-acl-client: &acl-client
  volumes: ["./deploy/zenoh/acl/clients:/etc/omnirace/zenoh:ro"]

services:
  router:
    command: ["-c", "/etc/zenoh/acl/router-acl.json5"]
    volumes: !override
      - "./deploy/zenoh/acl/router-acl.json5:/etc/zenoh/acl/router-acl.json5:ro"
      - "./deploy/zenoh/acl/credentials.txt:/etc/zenoh/acl/credentials.txt:ro"
    # no REST plugin here: it would write into the router without passing the access rules
    ports: !override ["7447:7447"]

  capture:
    <<: *acl-client
    environment: { OMNIRACE_ZENOH_CONFIG: /etc/omnirace/zenoh/capture.json5 }
  capture-realsense:
    <<: *acl-client
    environment: { OMNIRACE_ZENOH_CONFIG: /etc/omnirace/zenoh/capture.json5 }
  handpose:
    <<: *acl-client
    environment: { OMNIRACE_ZENOH_CONFIG: /etc/omnirace/zenoh/handpose.json5 }
  gesture:
    <<: *acl-client
    environment: { OMNIRACE_ZENOH_CONFIG: /etc/omnirace/zenoh/gesture.json5 }
  arbiter:
    <<: *acl-client
    environment: { OMNIRACE_ZENOH_CONFIG: /etc/omnirace/zenoh/arbiter.json5 }

  flightlink:
    <<: *acl-client
    environment:
      OMNIRACE_ZENOH_CONFIG: /etc/omnirace/zenoh/flightlink.json5
      # tcp:172.31.57.10:5760 = the sim on the mavlink network; SITL: tcp:sitl:5760
      OMNIRACE_LINK: ${OMNIRACE_LINK:-tcp:172.31.57.10:5760}
    networks: [default, mavlink]
    # ground-station forwarding writes what it receives to the autopilot: not reachable from outside here
    ports: !reset []

  sim:
    <<: *acl-client
    environment: { OMNIRACE_ZENOH_CONFIG: /etc/omnirace/zenoh/sim.json5 }
    command: !override ["sim", "--mavlink", "tcp:172.31.57.10:5760", "--param", "FS_GCS_ENABLE=5", "--param",
                        "FS_GCS_TIMEOUT=3"]
    networks:
      default: {}
      mavlink: { ipv4_address: 172.31.57.10 }

  sitl:
    # the autopilot needs no Zenoh: it is on the mavlink network only, and its port is not published
    networks: !override [mavlink]
    ports: !reset []

networks:
  mavlink:
    internal: true
    ipam:
      config: [{ subnet: 172.31.57.0/24 }]
