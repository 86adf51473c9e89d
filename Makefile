# One source of truth for how Hullwatch is installed, checked, tested and benchmarked.
# README and .ci/run call these targets.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
PY := $(BIN)/python
STAMP := $(VENV)/.hullwatch-installed
DEMO_STAMP := $(VENV)/.hullwatch-gcs-installed

.PHONY: install install-gcs demo paper lint typecheck test test-fast test-integration test-slow test-faults test-autopilots bench clean

# What the demo and the paper run need: Hullwatch with the ground station's extra (rich,
# matplotlib). A companion computer needs only `pip install .`.
$(DEMO_STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[gcs]"
	touch $(DEMO_STAMP)

install-gcs: $(DEMO_STAMP)

# Everything the checks and tests need: the gcs extra, the test and bench tools, and MAVProxy
# without its GUI stack (~1.7 GB; tests/sitl). MAVProxy's runtime needs go in first and MAVProxy
# itself last with --no-deps, which skips pip's dependency check (it would report the GUI
# packages left out as conflicts).
$(STAMP): pyproject.toml $(DEMO_STAMP)
	$(PY) -m pip install --quiet -e ".[gcs,test,bench,cluster]"
	$(PY) -m pip install --quiet pyserial defusedxml pynmeagps
	$(PY) -m pip install --quiet --no-deps "mavproxy==1.8.75"
	touch $(STAMP)

install: $(STAMP)

# The main job: simulator (3 UAVs, 3 vessels) + 3 companions + the live monitor, 200 s of
# fleet time in lockstep; leaves runs/<timestamp>/ (tlog, records, metrics.json, figures).
demo: install-gcs
	$(BIN)/hullwatch-gcs up --lockstep --duration 200

# The paper's Section IV in seconds (in-process batch, 50 seeds).
paper: install-gcs
	$(BIN)/hullwatch-gcs batch --paper --out runs/paper

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: install
	$(BIN)/mypy

FAST := not integration and not sitl and not slow and not faults
INTEGRATION := integration and not sitl and not slow and not faults
SLOW := (sitl or slow) and not autopilot and not faults
FAULTS := faults and not autopilot
AUTOPILOT := autopilot

# Real ArduCopter SITL / PX4 SIH (tests/sitl/autopilots) open ports on every interface and PX4
# may broadcast: they run only in a private network namespace with loopback up. The namespace
# also gets a private /tmp (PX4's machine-wide /tmp/px4_lock-i and /tmp/px4-sock-i never clash
# with another PX4 on this machine); pytest's temporary folders go to /var/tmp (TMPDIR), where
# they outlive the namespace, and the unpacked PX4 lives in ~/.cache/hullwatch. Needs root.
NETNS := unshare --net --mount
NETNS_SETUP := ip link set lo up && mount -t tmpfs hullwatch-tmp /tmp
NETNS_PYTEST := TMPDIR=/var/tmp exec $(PY) -m pytest -q -p no:cacheprovider

# Two pytest workers (pytest-xdist): most tests wait on processes and sockets; each test file
# stays on one worker so its module-scoped fleet runs once. The real-autopilot stage runs one
# worker per stack (xdist groups): the ArduCopter fleets beside the PX4 fleets, never two fleets
# of one stack at once.
XDIST := -n 2 --dist loadfile
XDIST_AUTOPILOT := -n 2 --dist loadgroup

# The test command of the README: five timed stages (pytest's exit 5, "no tests collected",
# fails a stage like any error). The autopilot stage runs in the private namespace when it can
# be made (root); otherwise its tests run outside it and skip, with the reason.
test: install
	@for stage in fast integration slow faults autopilot; do \
	  case $$stage in fast) m="$(FAST)"; x="$(XDIST)";; integration) m="$(INTEGRATION)"; x="$(XDIST)";; \
	    slow) m="$(SLOW)"; x="$(XDIST)";; faults) m="$(FAULTS)"; x="$(XDIST)";; autopilot) m="$(AUTOPILOT)"; x="$(XDIST_AUTOPILOT)";; esac; \
	  start=$$(date +%s); \
	  if [ $$stage != autopilot ]; then \
	    $(PY) -m pytest -q -p no:cacheprovider $$x -m "$$m"; rc=$$?; \
	  elif $(NETNS) sh -c '$(NETNS_SETUP)' 2>/dev/null; then \
	    $(NETNS) sh -c '$(NETNS_SETUP) && $(NETNS_PYTEST) $(XDIST_AUTOPILOT) -m "$(AUTOPILOT)"'; rc=$$?; \
	  else \
	    echo "== stage test-autopilot: no private network namespace here ($(NETNS) needs root): its tests skip"; \
	    $(PY) -m pytest -q -p no:cacheprovider -m "$$m"; rc=$$?; \
	  fi; \
	  echo "== stage test-$$stage: $$(( $$(date +%s) - start )) s (exit $$rc)"; \
	  [ $$rc -eq 0 ] || exit $$rc; \
	done

test-fast: install
	$(PY) -m pytest -q $(XDIST) -m "$(FAST)"

test-integration: install
	$(PY) -m pytest -q $(XDIST) -m "$(INTEGRATION)"

test-slow: install
	$(PY) -m pytest -q $(XDIST) -m "$(SLOW)"

test-faults: install
	$(PY) -m pytest -q $(XDIST) -m "$(FAULTS)"

# The real-autopilot tests alone, in their private network namespace (root: unshare --net).
test-autopilots: install
	$(NETNS) sh -c '$(NETNS_SETUP) && $(NETNS_PYTEST) $(XDIST_AUTOPILOT) -m "$(AUTOPILOT)"'

bench: install
	$(PY) benchmarks/bench_dekf.py
	$(PY) benchmarks/bench_batch.py

clean:
	rm -rf $(VENV) .mypy_cache .ruff_cache .pytest_cache .hypothesis
