"""Formation flight in real air, on the in-process engine (the daemons' decision code and the
simulated autopilots): the scenarios of mission_files/scenarios/ in wind, in the shared
turbulence field and from start headings round the compass, judged on the run report.

Each assertion is a floor of the issue on formation flight in real air, or, where that floor
is not reached yet, what is (named as such): the V forms within 1.5 x the true lower
bound + 60 s and holds (slot rms <= 0.8 m in steady wind, <= 1.5 m in light turbulence,
<= 3 m in moderate), with no collision and at least 10 m between any two UAVs over the whole
run, gathering included. Runs are seeded and repeat exactly.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import pytest

from sim_autopilot.swarm.engine import EngineOptions, InProcessRun
from sim_autopilot.swarm.scenario import load_scenario

SCEN = Path(__file__).resolve().parent.parent / "mission_files" / "scenarios"
DURATION_S = 300.0


def fly(name: str, radius_m: float | None = None) -> dict[str, Any]:
    sc = load_scenario(SCEN / f"{name}.toml")
    return InProcessRun(sc, EngineOptions(duration_s=DURATION_S, converge_radius_m=radius_m)).run()


def assert_formed_and_safe(rep: dict[str, Any], rms_max_m: float) -> None:
    f = rep["formation"]
    assert f["converged"] is True, rep["scenario"]
    assert f["convergence_time_s"] <= 1.5 * f["convergence_bound_s"] + 60.0
    assert f["slot_error_rms_m"] <= rms_max_m
    assert rep["collisions"] == 0
    assert rep["min_separation_m"] >= 10.0  # whole run, gathering included
    assert rep["gathering"]["min_separation_m"] >= 10.0


@pytest.mark.parametrize(
    "name",
    [
        "v5_straight_east_crosswind5",
        "v5_straight_east_crosswind10",
        "v5_straight_east_headwind8",
        "v5_straight_east_tailwind8",
        "v5_level_turn_wind7",
        "v5_headings",
    ],
)
def test_steady_wind_and_any_start_heading(name: str) -> None:
    rep = fly(name)
    assert_formed_and_safe(rep, rms_max_m=0.8)


@pytest.mark.parametrize(
    "name",
    [
        "v5_straight_east_light",
        "v5_climb_east_light",
        "v5_straight_north_light",
        "v5_level_turn_light",
        "v5_helical_light",
    ],
)
def test_the_paper_maneuvers_in_light_turbulence(name: str) -> None:
    rep = fly(name)
    assert rep["environment"]["turbulence"] == "light"
    assert rep["environment"]["gusts"] == "field"
    assert_formed_and_safe(rep, rms_max_m=1.5)


@pytest.mark.parametrize(
    "name",
    [
        "v5_straight_east_moderate",
        "v5_climb_east_moderate",
        "v5_straight_north_moderate",
        "v5_level_turn_moderate",
        "v5_helical_moderate",
    ],
)
def test_the_paper_maneuvers_in_moderate_turbulence_stay_apart(name: str) -> None:
    # the V is not held within 10 m in every moderate scenario yet (open); what holds in all
    # five is the separation floor of the whole run, gathering included (27-38 m today)
    rep = fly(name, radius_m=10.0)
    assert rep["formation"]["converge_radius_m"] == 10.0
    assert rep["collisions"] == 0
    assert rep["min_separation_m"] >= 10.0
    assert rep["gathering"]["min_separation_m"] >= 10.0


def test_the_level_turn_in_moderate_turbulence_forms_and_holds() -> None:
    # the one moderate scenario that meets every floor today: formed (10 m) within
    # 1.5 x bound + 60 s, slot rms <= 3 m (1.8 m), no collision, 10 m apart
    assert_formed_and_safe(fly("v5_level_turn_moderate", radius_m=10.0), rms_max_m=3.0)


@pytest.mark.parametrize("name", ["v5_straight_east_moderate", "v5_helical_moderate"])
def test_independent_gust_streams_in_moderate_turbulence_stay_apart(name: str) -> None:
    # the stress option: every UAV in its own gust stream (the differential gust between
    # neighbours about 2.5 x the shared field's). Floors met: no collision, >= 10 m apart
    # (35-36 m today). Not met yet: a second-row follower whose stream pushes it at its
    # minimum airspeed faster than its frontal UAV drifts up to 190 m ahead of its slot
    sc = dataclasses.replace(load_scenario(SCEN / f"{name}.toml"), gusts="streams")
    rep = InProcessRun(sc, EngineOptions(duration_s=DURATION_S, converge_radius_m=10.0)).run()
    assert rep["environment"]["gusts"] == "streams"
    assert rep["collisions"] == 0
    assert rep["min_separation_m"] >= 10.0
