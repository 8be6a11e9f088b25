# Set-up and go. `make run` and `make test` create the virtual environment on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo run test lint models schemas bench clean browser train-deps

$(STAMP): pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade --quiet pip
	# what the demo, the services and the tests need; no torch (training only: make train-deps)
	$(BIN)/python -m pip install --quiet -e '.[vision,report,dashboard,study,foxglove,test]'
	touch $(STAMP)

# torch for `omnirace gesture train`, the CPU build: from PyPI alone, Linux x86-64 resolves torch to the CUDA
# build (several GB); PyTorch's CPU index has the pinned version as +cpu, which pip then prefers
train-deps: $(STAMP)
	$(BIN)/python -m pip install --quiet --extra-index-url https://download.pytorch.org/whl/cpu -e '.[train]'

# the MediaPipe hand model, built once from the mediapipe 0.10.21 wheel on PyPI and cached
models: $(STAMP)
	$(BIN)/omnirace models fetch

# the demo race on the embedded default: peer mode on loopback, simulated ArduCopter, virtual pilot -> report/
demo: $(STAMP)
	$(BIN)/omnirace demo

# the full pipeline on the embedded default: peer mode on loopback, simulated ArduCopter, no camera needed
run: models
	$(BIN)/omnirace run

lint: $(STAMP)
	$(BIN)/ruff check .

# the tests mostly wait on processes and timers, so more workers than cores finish sooner
TEST_WORKERS ?= 4

test: models lint browser docker-engine
	$(BIN)/omnirace schemas --check
	$(BIN)/pytest -q -n $(TEST_WORKERS) --dist worksteal

# A Docker engine for the compose test (tests/test_compose.py, which skips without one), started with the shared
# script where it can be (root, ../shared/tools/docker-engine.sh); the engine keeps its images and build cache in
# /var/tmp/omnirace-docker between runs. An engine already reachable (DOCKER_HOST, the default socket) is used
# as it is; elsewhere one line says why the test will be skipped.
DOCKER_ENGINE ?= ../shared/tools/docker-engine.sh
.PHONY: docker-engine
docker-engine: $(STAMP)
	@if [ -n "$$DOCKER_HOST" ] || docker info >/dev/null 2>&1; then :; \
	elif [ "$$(id -u)" = 0 ] && [ -f $(DOCKER_ENGINE) ]; then \
	  PATH="$(CURDIR)/$(BIN):$$PATH" bash $(DOCKER_ENGINE) start || \
	  echo "docker-engine: $(DOCKER_ENGINE) could not start an engine: the compose test will be skipped"; \
	else echo "docker-engine: no Docker engine, and $(DOCKER_ENGINE) needs root: the compose test will be skipped"; fi

# Debian's Chromium for the dashboard's browser test (tests/test_dashboard_browser.py, which skips without it).
# Installed with apt-get where that is possible (root, apt available); elsewhere one line says how, and the
# tests run without it.
browser:
	@if [ -x /usr/bin/chromium ]; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	  apt-get install -y --no-install-recommends chromium || \
	  { apt-get update && apt-get install -y --no-install-recommends chromium; } || \
	  echo "browser: apt-get could not install chromium: the browser test will be skipped"; \
	else echo "browser: no /usr/bin/chromium (Debian: sudo apt-get install chromium): the browser test will be skipped"; fi

schemas: $(STAMP)
	$(BIN)/omnirace schemas --write

bench: models
	$(BIN)/omnirace bench bus

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
