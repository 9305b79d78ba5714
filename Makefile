# The two set-up commands of the README: `make demo` and `make test`.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
RUNTIME := $(VENV)/.installed-runtime
DEV := $(VENV)/.installed-dev

.PHONY: demo test lint bench clean

# The runtime set (`pip install -e .`): all `make demo` needs.
$(RUNTIME): pyproject.toml
	@command -v apt-get >/dev/null && ! ldconfig -p | grep -q libusb-1.0 && \
		{ (apt-get update -qq && apt-get install -y -qq libusb-1.0-0) || sudo apt-get install -y -qq libusb-1.0-0; } || true
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e .
	@touch $(RUNTIME)

# The dev extra on top (pytest, ruff, evo, the optional extras the tests exercise).
$(DEV): $(RUNTIME)
	$(BIN)/python -m pip install -q -e '.[dev]'
	@touch $(DEV)

demo: $(RUNTIME)
	$(BIN)/fildslam demo --out runs/demo --overwrite

# One pytest-xdist worker per core (each pinned to its core: tests/conftest.py), a test file
# per worker at a time so that module fixtures are built once.
test: $(DEV)
	$(BIN)/python -m pytest -q -n auto --dist loadfile

lint: $(DEV)
	$(BIN)/ruff check slam loopclosure odometry tests benchmarks examples

clean:
	rm -rf $(VENV) runs
