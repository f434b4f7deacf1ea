# The doors into the project. `make run` and `make test` each build the environment first.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install run test lint bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

run: install
	$(BIN)/riso serve

test: install
	bash scripts/test-prereqs.sh
	$(BIN)/python -m pytest -q -rs

lint: install
	$(BIN)/ruff check riso_control server studies tests
	$(BIN)/ruff format --check riso_control server studies tests
	$(BIN)/mypy riso_control server

bench: install
	$(BIN)/riso bench

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
