# CoilPilot: everything a newcomer needs from a fresh clone is `make run` and `make test`.
# Both create the virtual environment and install what they need on first use.

PYTHON ?= python3.11
VENV   ?= .venv
BIN    := $(VENV)/bin
PIP    := $(BIN)/python -m pip --disable-pip-version-check --quiet

.PHONY: run test lint typecheck contracts pytest bench clean

# The stamp files re-run the install when pyproject.toml changes.
$(BIN)/python:
	@command -v $(PYTHON) >/dev/null || { echo "CoilPilot needs Python 3.11 ($(PYTHON) not found); set PYTHON=/path/to/python3.11" >&2; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --upgrade pip

$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(PIP) install -e .
	@touch $@

$(VENV)/.installed-dev: $(BIN)/python pyproject.toml
	$(PIP) install -e '.[dev]'
	@touch $@ $(VENV)/.installed

## make run: start the console on the simulator (MuJoCo twin); open the URL it prints
run: $(VENV)/.installed
	$(BIN)/coilpilot serve

## make test: every check: ruff lint + format, mypy (strict), import-linter, pytest
test: lint typecheck contracts pytest

lint: $(VENV)/.installed-dev
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: $(VENV)/.installed-dev
	$(BIN)/mypy

contracts: $(VENV)/.installed-dev
	$(BIN)/lint-imports --no-cache

# pytest exits 5 when it collects no test: that is a failure here, never hidden.
pytest: $(VENV)/.installed-dev
	$(BIN)/pytest

## make bench: the benchmarks (JSON figures on stdout)
bench: $(VENV)/.installed-dev
	$(BIN)/python -m bench.calibration
	$(BIN)/python -m bench.control_step
	$(BIN)/python -m bench.twin
	$(BIN)/python -m bench.loop

clean:
	rm -rf $(VENV) .mypy_cache .ruff_cache .pytest_cache .hypothesis
