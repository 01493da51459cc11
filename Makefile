# Two entry points for a fresh machine: `make demo` and `make test`. Both create .venv on first use.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: demo test test-quick lint results clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	@# bytecode once: with PYTHONDONTWRITEBYTECODE set, every process would compile the sources
	@# again at each start (~0.1 s of each of the three processes)
	$(BIN)/python -m compileall -q teleop master_site slave_site netem dashboards > /dev/null
	touch $@

demo: $(BIN)/.installed
	@# the bytecode of what changed since (a pull, an edit): cheap when nothing did
	@$(BIN)/python -m compileall -q teleop master_site slave_site netem dashboards
	$(BIN)/teleop run scenarios/demo.toml

test: $(BIN)/.installed lint
	$(BIN)/python -m pytest

test-quick: $(BIN)/.installed
	$(BIN)/python -m pytest -m 'not slow'

results: $(BIN)/.installed
	$(BIN)/python -m experiments --jobs 2

lint: $(BIN)/.installed
	$(BIN)/ruff check .
	$(BIN)/mypy --strict

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
