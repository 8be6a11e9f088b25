# Set-up and go. `make run` and `make test` create the virtual environment on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo run test lint models schemas bench clean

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

test: models lint
	$(BIN)/omnirace schemas --check
	$(BIN)/pytest -q

schemas: $(STAMP)
	$(BIN)/omnirace schemas --write

bench: models
	$(BIN)/omnirace bench bus

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
