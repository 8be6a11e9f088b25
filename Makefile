# Set-up and go. `make run` and `make test` create the virtual environment on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo run test lint models schemas bench clean browser

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade --quiet pip
	# torch==2.13.0 is pinned so pip takes the CPU wheel instead of a multi-GB CUDA build
	$(BIN)/python -m pip install --quiet -e '.[all,test]'
	touch $(STAMP)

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

test: models lint browser
	$(BIN)/omnirace schemas --check
	$(BIN)/pytest -q -n $(TEST_WORKERS) --dist worksteal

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
