# The doors into the project. `make run` and `make test` each build the environment first.
# The interpreter .venv is built on: the distribution's CPython 3.11 where the machine has one
# with venv (Debian's /usr/bin/python3.11, built with profile-guided and link-time optimisation
# and linked statically: a simulated study runs about 17 % faster on it than on a plain source
# build such as pyenv's, with the same results to the last bit), else python3 from PATH.
# `make PYTHON=...` picks another; an existing .venv keeps its interpreter until `make clean`.
DISTRO_PYTHON := /usr/bin/python3.11
PYTHON ?= $(or $(shell $(DISTRO_PYTHON) -c 'import ensurepip, venv' 2>/dev/null && echo $(DISTRO_PYTHON)),python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install run test test-markers lint bench clean lock

# The versions in constraints.txt, exactly: the study's numbers depend on them to the last bit.
$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet --constraint=constraints.txt -e '.[dev]'
	touch $(STAMP)

# The per-tick modules compiled with mypyc (riso_control/_native.py); it does nothing when the
# extensions were built from the sources on disk.
install: $(STAMP)
	$(BIN)/python scripts/build_native.py

run: install
	$(BIN)/riso serve

# Random order (pytest-randomly, named with -p so a missing plugin fails instead of running in
# file order); the seed is printed at the end: `--randomly-seed=N` replays that order.
PYTEST := $(BIN)/python -m pytest -p randomly -q -rs
# A test that outruns twice its timeout ends the run (tests/conftest.py) and leaves every
# thread's stack in this file: printed when pytest fails.
HANG_STACKS := artifacts/hang-stacks.txt
SAY_HANG := { test -s $(HANG_STACKS) && cat $(HANG_STACKS); true; }
# The markers registered in pyproject.toml, each a device family or service.
MARKERS = $(shell $(BIN)/python -c "import tomllib; print(' '.join(m.split(':')[0] for m in tomllib.load(open('pyproject.toml', 'rb'))['tool']['pytest']['ini_options']['markers']))")

test: install
	bash scripts/test-prereqs.sh
	$(PYTEST) || { rc=$$?; $(SAY_HANG); exit $$rc; }

# Each marker's tests on their own (`pytest -m franky_sim` must not lean on what other tests
# left behind), every marker run even after a failure. pytest exits 5 when a marker selects
# nothing: said, not failed.
test-markers: install
	bash scripts/test-prereqs.sh
	@failed=""; for marker in $(MARKERS); do \
		echo "== pytest -m $$marker"; \
		$(PYTEST) -m $$marker; rc=$$?; [ $$rc -eq 0 ] || $(SAY_HANG); \
		if [ $$rc -eq 5 ]; then echo "== no test carries the marker $$marker"; \
		elif [ $$rc -ne 0 ]; then failed="$$failed $$marker"; fi; \
	done; \
	if [ -n "$$failed" ]; then echo "== failed markers:$$failed"; exit 1; fi

# A deliberate upgrade: the newest versions pyproject.toml allows of its own dependencies, written
# back to constraints.txt (its comment kept). Then re-run the golden study and the fit (README).
lock: install
	$(BIN)/python -m pip install --quiet --upgrade -e '.[dev]'
	{ sed '/^[^#]/,$$d' constraints.txt; $(BIN)/python -m pip freeze --exclude-editable; } \
		> constraints.txt.new
	mv constraints.txt.new constraints.txt
	touch $(STAMP)

lint: install
	$(BIN)/ruff check riso_control server studies tests
	$(BIN)/ruff format --check riso_control server studies tests
	$(BIN)/mypy riso_control server

bench: install
	$(BIN)/riso bench

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache build riso_control/_native_build.json
	find riso_control studies -name '*.so' -delete
