# Two commands: `make demo` and `make test`. Both create .venv on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# test processes (pytest-xdist): one per core; each test file stays in one process (tests/conftest.py)
TEST_WORKERS ?= logical
# the slowest tests are listed at the end of every run, so that the suite's ~15-minute budget stays visible
TEST_DURATIONS ?= 25

.PHONY: demo test install bench clean

$(STAMP): pyproject.toml
	test -d $(VENV) || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,ray]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/curator demo --out demo_out --fresh

test: $(STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadgroup --durations=$(TEST_DURATIONS)

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_storage.py

clean:
	rm -rf $(VENV) demo_out .pytest_cache
