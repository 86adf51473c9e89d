# One source of truth for how Hullwatch is installed, checked, tested and benchmarked.
# README and .ci/run call these targets.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
PY := $(BIN)/python
STAMP := $(VENV)/.hullwatch-installed

.PHONY: install demo paper lint typecheck test test-fast test-integration test-slow bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test,bench]"
	# MAVProxy without its GUI stack (~1.7 GB); these are its runtime needs (tests/sitl).
	$(PY) -m pip install --quiet --no-deps "mavproxy==1.8.75"
	$(PY) -m pip install --quiet pyserial defusedxml pynmeagps
	touch $(STAMP)

install: $(STAMP)

# The main job: simulator (3 UAVs, 3 vessels) + 3 companions + the live monitor, 200 s of
# fleet time in lockstep; leaves runs/<timestamp>/ (tlog, records, metrics.json, figures).
demo: install
	$(BIN)/hullwatch-gcs up --lockstep --duration 200

# The paper's Section IV in seconds (in-process batch, 50 seeds).
paper: install
	$(BIN)/hullwatch-gcs batch --paper --out runs/paper

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: install
	$(BIN)/mypy

FAST := not integration and not sitl and not slow
INTEGRATION := integration and not sitl and not slow
SLOW := sitl or slow

# The test command of the README: three timed stages (pytest's exit 5, "no tests collected",
# fails a stage like any error).
test: install
	@for stage in fast integration slow; do \
	  case $$stage in fast) m="$(FAST)";; integration) m="$(INTEGRATION)";; slow) m="$(SLOW)";; esac; \
	  start=$$(date +%s); \
	  $(PY) -m pytest -q -p no:cacheprovider -m "$$m"; rc=$$?; \
	  echo "== stage test-$$stage: $$(( $$(date +%s) - start )) s (exit $$rc)"; \
	  [ $$rc -eq 0 ] || exit $$rc; \
	done

test-fast: install
	$(PY) -m pytest -q -m "$(FAST)"

test-integration: install
	$(PY) -m pytest -q -m "$(INTEGRATION)"

test-slow: install
	$(PY) -m pytest -q -m "$(SLOW)"

bench: install
	$(PY) benchmarks/bench_dekf.py
	$(PY) benchmarks/bench_batch.py

clean:
	rm -rf $(VENV) .mypy_cache .ruff_cache .pytest_cache .hypothesis
