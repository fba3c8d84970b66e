"""Formation flight in real air, on the batch engine (the simulated autopilots and the
companions' decision code, checked against the in-process engine and the SITL processes in
tests/test_batch.py and tests/test_sitl_maneuvers.py): the scenarios of mission_files/scenarios/
in wind, in the shared turbulence field and from start headings round the compass, judged on
the run report. The scenarios of one group (wind, light, moderate, independent streams) fly
together in one batch, each as it would alone.

Each assertion is a floor of the issue on formation flight in real air, or, where that floor
is not reached yet, what is (named as such): the V forms within 1.5 x the true lower
bound + 60 s and holds (slot rms <= 0.8 m in steady wind, <= 1.5 m in light turbulence,
<= 3 m in moderate), with no collision and at least 10 m between any two UAVs over the whole
run, gathering included. Runs are seeded and repeat exactly.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

import pytest

from sim_autopilot.swarm.batch import BatchOptions, BatchRun
from sim_autopilot.swarm.scenario import load_scenario

SCEN = Path(__file__).resolve().parent.parent / "mission_files" / "scenarios"
DURATION_S = None  # each scenario's own (330 s)

WIND = (
    "v5_straight_east_crosswind5",
    "v5_straight_east_crosswind10",
    "v5_straight_east_headwind8",
    "v5_straight_east_tailwind8",
    "v5_level_turn_wind7",
    "v5_headings",
)
LIGHT = (
    "v5_straight_east_light",
    "v5_climb_east_light",
    "v5_straight_north_light",
    "v5_level_turn_light",
    "v5_helical_light",
)
MODERATE = (
    "v5_straight_east_moderate",
    "v5_climb_east_moderate",
    "v5_straight_north_moderate",
    "v5_level_turn_moderate",
    "v5_helical_moderate",
)
STREAMS = MODERATE


@functools.cache
def _group(names: tuple[str, ...], radius_m: float | None, gusts: str | None) -> dict[str, Any]:
    """The reports of a group's scenarios, flown in one batch (each as alone: tests/
    test_batch.py), by name."""
    scs = [load_scenario(SCEN / f"{n}.toml") for n in names]
    if gusts is not None:
        scs = [dataclasses.replace(sc, gusts=gusts) for sc in scs]
    reports = BatchRun(scs, BatchOptions(duration_s=DURATION_S, converge_radius_m=radius_m)).run()
    return dict(zip(names, reports, strict=True))


def fly(name: str, radius_m: float | None = None) -> dict[str, Any]:
    group = next(g for g in (WIND, LIGHT, MODERATE) if name in g)
    return _group(group, radius_m, None)[name]


def assert_formed_and_safe(rep: dict[str, Any], rms_max_m: float) -> None:
    f = rep["formation"]
    assert f["converged"] is True, rep["scenario"]
    assert f["convergence_time_s"] <= 1.5 * f["convergence_bound_s"] + 60.0
    assert f["slot_error_rms_m"] <= rms_max_m
    assert rep["collisions"] == 0
    assert rep["min_separation_m"] >= 10.0  # whole run, gathering included
    assert rep["gathering"]["min_separation_m"] >= 10.0


@pytest.mark.parametrize("name", WIND)
def test_steady_wind_and_any_start_heading(name: str) -> None:
    rep = fly(name)
    assert_formed_and_safe(rep, rms_max_m=0.8)


@pytest.mark.parametrize("name", LIGHT)
def test_the_paper_maneuvers_in_light_turbulence(name: str) -> None:
    rep = fly(name)
    assert rep["environment"]["turbulence"] == "light"
    assert rep["environment"]["gusts"] == "field"
    assert_formed_and_safe(rep, rms_max_m=1.5)


@pytest.mark.parametrize("name", MODERATE)
def test_the_paper_maneuvers_in_moderate_turbulence_form_in_time_and_hold(name: str) -> None:
    # flown at 25 m/s (the scenarios' ARSPD_CRUISE) with the leader's throttle floored at
    # 0.55 (README rule 14): formed (10 m) at 189-275 s against bounds of 110-211 s, slot
    # rms 1.09-1.46 m, 41-42 m apart at the closest. Without the floor the straight line was
    # not held (a first-row follower 10.3 m from its slot at 326 s) and the climb held at
    # 3.2 m over its last 16 s
    rep = fly(name, radius_m=10.0)
    assert rep["formation"]["converge_radius_m"] == 10.0
    assert rep["environment"]["turbulence"] == "moderate"
    assert rep["environment"]["gusts"] == "field"
    assert_formed_and_safe(rep, rms_max_m=3.0)


@pytest.mark.parametrize("name", STREAMS)
def test_independent_gust_streams_in_moderate_turbulence_stay_apart(name: str) -> None:
    # the stress option: every UAV in its own gust stream (the differential gust between
    # neighbours about 2.5 x the shared field's). The floors: no collision, >= 10 m apart
    # (31-39 m), and no follower farther than 100 m from its slot once it had reached it:
    # 22-31 m at this seed. Not at every seed yet: 85-114 m at seed 3, where a first-row
    # follower 25-30 m ahead of its slot, slowed to 17-22 m/s and at idle, rises with an
    # updraft of its own stream of 5-7 m/s for 30 s (at 20 m/s the Aerosonde sinks
    # about 3 m/s at idle)
    rep = _group(STREAMS, 10.0, "streams")[name]
    assert rep["environment"]["gusts"] == "streams"
    assert rep["collisions"] == 0
    assert rep["min_separation_m"] >= 10.0
    assert rep["formation"]["slot_error_max_since_reached_m"] <= 100.0


def test_the_braking_curve_asks_no_more_than_drag_gives_at_idle() -> None:
    # the speed loop's default brake_mps2 must not exceed what the Aerosonde sheds at zero
    # throttle, held about level (pitch on the vertical speed): measured over the first 2 s,
    # 22 -> 19.7 m/s (1.16 m/s^2) and 36 -> 29.3 m/s (3.4 m/s^2: drag grows as V^2)
    from sim_autopilot.modes import FlightMode
    from sim_autopilot.vehicle import SimVehicle, VehicleConfig
    from swarm_companion.frames import euler_to_unit_quat
    from swarm_companion.guidance import SpeedLoop

    def mean_decel(v0: float) -> float:
        v = SimVehicle(VehicleConfig(airspeed_mps=v0))
        v.arm(True)
        assert v.set_mode(FlightMode.GUIDED)
        for _ in range(100):  # 2 s in 20 ms setpoints
            s = v.snapshot()
            pitch = max(-0.3, min(0.4, 0.02 + 0.05 * s.vel_ned_mps[2]))
            v.set_attitude_target(euler_to_unit_quat(0.0, pitch, s.yaw_rad), None, 0.0)
            v.step(2)
        return (v0 - v.snapshot().airspeed_mps) / 2.0

    brake = SpeedLoop().brake_mps2
    assert brake <= mean_decel(22.0) <= 1.4
    assert 3.0 <= mean_decel(36.0) <= 3.8
