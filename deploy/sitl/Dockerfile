# ArduPilot's own SITL: ArduCopter built from a pinned release tag of github.com/ArduPilot/ardupilot (GPL-3.0;
# nothing of it is copied into OmniRace, the image compiles it), for the `sitl` profile of docker-compose.yml.
#   docker compose build sitl                                   # Copter-4.6.2, a first build takes minutes
#   ARDUPILOT_TAG=Copter-4.6.3 docker compose build sitl         # another release tag
# It serves MAVLink like a SITL started by hand: serial0 on tcp:5760 (one client: flightlink), a quad "+" frame,
# real time, ArduPilot's SITL defaults plus the GCS failsafe flightlink requires (omnirace.parm), EEPROM wiped at
# every start so that each run begins from those. The build needs github.com and the package registry.
ARG ARDUPILOT_TAG=Copter-4.6.2

FROM python:3.11-slim AS build
ARG ARDUPILOT_TAG
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore
RUN apt-get update \
 && apt-get install -y --no-install-recommends git ca-certificates g++ make pkg-config libxml2-dev libxslt1-dev \
 && rm -rf /var/lib/apt/lists/*
# what ArduPilot's waf build runs: the MAVLink and DroneCAN generators (empy 3, not 4)
RUN pip install empy==3.3.4 pexpect==4.9.0 future==1.0.0 lxml==5.3.0 dronecan==1.0.27
RUN git clone --depth 1 --branch "$ARDUPILOT_TAG" --recurse-submodules --shallow-submodules \
      https://github.com/ArduPilot/ardupilot.git /ardupilot
WORKDIR /ardupilot
RUN ./waf configure --board sitl && ./waf copter

FROM python:3.11-slim AS sitl
ARG ARDUPILOT_TAG
RUN apt-get update && apt-get install -y --no-install-recommends libstdc++6 && rm -rf /var/lib/apt/lists/*
COPY --from=build /ardupilot/build/sitl/bin/arducopter /usr/local/bin/arducopter
COPY --from=build /ardupilot/Tools/autotest/default_params/copter.parm /sitl/copter.parm
COPY omnirace.parm /sitl/omnirace.parm
LABEL org.opencontainers.image.title="ArduCopter SITL" org.opencontainers.image.version="$ARDUPILOT_TAG" \
      org.opencontainers.image.licenses="GPL-3.0-or-later"
WORKDIR /sitl
EXPOSE 5760
# -I0: serial0 on 5760; the home of the ArduCopter recordings the simulator is fitted to (CMAC, Canberra)
ENTRYPOINT ["arducopter", "--model", "+", "--speedup", "1", "-I0", "-w", \
            "--home", "-35.363261,149.165230,584,353", "--defaults", "/sitl/copter.parm,/sitl/omnirace.parm"]
