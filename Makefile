# Quick start: `make demo` and `make test`. Both bootstrap .venv from pyproject.toml.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test lint typecheck warm demo demo-single bench fmt clean

# MAVProxy is the independent ground station of the interoperability test; installed without
# its GUI dependencies (OpenCV, VTK: hundreds of MB the headless test never loads).
MAVPROXY := mavproxy==1.8.75 pynmeagps defusedxml

# openssl makes the Zenoh TLS certificates (deploy/zenoh/make-certs.sh and its tests); Debian
# ships it, and a machine without it gets it from apt.
$(STAMP): pyproject.toml
	@command -v openssl > /dev/null || { apt-get install -y -q openssl || sudo apt-get install -y -q openssl; }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[sim,test,bench,plot,cluster]'
	$(BIN)/python -m pip install --quiet --no-deps $(MAVPROXY)
	touch $(STAMP)

install: $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: $(STAMP)
	$(BIN)/mypy

# numba compiles the batch engine's kernels on their first call (about 50 s on one core) and
# caches them beside the sources: `warm` does it once, so that the test workers do not each
# compile them; `test` runs it on one core while mypy runs on the other.
WARM_SCENARIO := mission_files/scenarios/v5_straight_east_light.toml
warm: $(STAMP)
	$(BIN)/swarm-sim batch $(WARM_SCENARIO) --runs 2 --duration-s 2 --no-progress > /dev/null
	$(BIN)/swarm-sim run $(WARM_SCENARIO) --duration-s 2 --no-progress > /dev/null

# Three passes: the tests that start no real-time process, on both cores at once
# (pytest-xdist; one numba thread per worker, as two workers with a thread per core each would
# contend for the cores: 179 s against 316 s here); those that start one (marked process: an
# autopilot, MAVProxy), two at a time; then the swarms and the timed daemons (marked sitl) one
# by one, alone on the machine.
test: lint
	$(MAKE) --no-print-directory -j2 typecheck warm
	NUMBA_NUM_THREADS=1 $(BIN)/pytest -q -n 2 -m "not sitl and not process"
	NUMBA_NUM_THREADS=1 $(BIN)/pytest -q -n 2 -m process
	$(BIN)/pytest -q -m sitl

fmt: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

# The main job: five Aerosondes from the scattered starts of the paper's Table 4 gather into a V
# and fly the helical turn; real processes (5 sim-autopilot + 5 swarm-companion), summary + plots.
DEMO_SCENARIO ?= mission_files/scenarios/v5_helical.toml
DEMO_SPEEDUP ?= 3
demo: $(STAMP)
	$(BIN)/swarm-sim sitl $(DEMO_SCENARIO) --speedup $(DEMO_SPEEDUP) --report out/demo_report.json --plot out --tlog out/tlogs

# One aircraft, one ground station, a 4-waypoint AUTO mission.
demo-single: $(STAMP)
	$(BIN)/python -m sim_autopilot.demo

bench: $(STAMP)
	$(BIN)/swarm-sim bench --json out/bench.json

clean:
	rm -rf $(VENV) build *.egg-info
