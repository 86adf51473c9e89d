# One source of truth for how Hullwatch is installed, checked, tested and benchmarked.
# README and .ci/run call these targets.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
PY := $(BIN)/python
STAMP := $(VENV)/.hullwatch-installed

.PHONY: install demo lint typecheck test test-fast test-slow bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test,bench]"
	# MAVProxy without its GUI stack (~1.7 GB); these are its runtime needs (tests/sitl).
	$(PY) -m pip install --quiet --no-deps "mavproxy==1.8.75"
	$(PY) -m pip install --quiet pyserial defusedxml pynmeagps
	touch $(STAMP)

install: $(STAMP)

demo: install
	$(BIN)/hullwatch-gcs batch --paper --out runs/paper

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: install
	$(BIN)/mypy

# The test command of the README: the fast suite, then the slow/SITL stage, each timed.
test: install
	@start=$$(date +%s); \
	$(PY) -m pytest -q -m "not slow and not sitl" -p no:cacheprovider; \
	rc=$$?; echo "== stage test-fast: $$(( $$(date +%s) - start )) s (exit $$rc)"; \
	[ $$rc -eq 0 ] || exit $$rc; \
	start=$$(date +%s); \
	$(PY) -m pytest -q -m "slow or sitl" -p no:cacheprovider; \
	rc=$$?; echo "== stage test-slow: $$(( $$(date +%s) - start )) s (exit $$rc)"; \
	exit $$rc

test-fast: install
	$(PY) -m pytest -q -m "not slow and not sitl"

test-slow: install
	$(PY) -m pytest -q -m "slow or sitl"

bench: install
	$(PY) benchmarks/bench_dekf.py
	$(PY) benchmarks/bench_batch.py

clean:
	rm -rf $(VENV) .mypy_cache .ruff_cache .pytest_cache .hypothesis
