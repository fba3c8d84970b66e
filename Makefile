# Quick start: `make demo` and `make test`. Both bootstrap .venv from pyproject.toml.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test lint typecheck demo demo-single bench fmt clean

# MAVProxy is the independent ground station of the interoperability test; installed without
# its GUI dependencies (OpenCV, VTK: hundreds of MB the headless test never loads).
MAVPROXY := mavproxy==1.8.75 pynmeagps defusedxml

$(STAMP): pyproject.toml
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

# Two passes: the tests that start no real-time processes on both cores at once (pytest-xdist),
# then the ones that do (marked sitl: autopilots and companions flying in wall-clock time) one
# by one, alone on the machine.
test: lint typecheck
	$(BIN)/pytest -q -n 2 -m "not sitl"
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
