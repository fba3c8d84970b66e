"""The separation guard in SITL (real processes): the trail pair of `v2_overtake`, 60 s at
speed-up 3. In SITL the aircraft fly for several seconds before START (booting, the mission
upload), so the scenario's faster follower would pass its leader before the swarm engages;
here it starts 60 m behind at the leader's speed instead. Engaged, it speeds up to close on its
slot 20 m behind, straight at the leader's tail: its companion predicts the closest approach
within 15 m, yields up, passes above and comes back down to its slot. (The scenario itself, in
the in-process and batch engines: tests/test_guard.py.)"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from sim_autopilot.swarm.scenario import UavStart, load_scenario
from sim_autopilot.swarm.sitl import SitlOptions, SitlRun

SCENARIO = (
    Path(__file__).resolve().parent.parent / "mission_files" / "scenarios" / "v2_overtake.toml"
)

pytestmark = pytest.mark.sitl


def test_the_closing_follower_yields_up_and_keeps_15_m(tmp_path: Path) -> None:
    sc = load_scenario(SCENARIO)
    lead, follower = sc.uavs
    behind = UavStart(follower.uav_id, (-60.0, 0.0, 1025.0), 90.0, lead.airspeed_mps)
    sc = dataclasses.replace(sc, uavs=(lead, behind))
    run = SitlRun(sc, SitlOptions(duration_s=60.0, progress=False, log_dir=tmp_path))
    report = run.run()
    yields = [e for e in report["events"] if e["kind"] == "guard_yield"]
    clears = [e for e in report["events"] if e["kind"] == "guard_clear"]
    assert [(e["uav"], e["detail"].split(":")[0]) for e in yields] == [(2, "to UAV 1, up")]
    assert 0.0 <= yields[0]["t_s"] <= 10.0
    assert [e["uav"] for e in clears] == [2] and clears[0]["t_s"] > yields[0]["t_s"]
    g = report["guard"]
    assert g["enabled"] and g["yields"] == 1 and 5.0 <= g["yield_s"] <= 30.0
    tracks = run.tracks
    assert tracks is not None
    t = tracks.t_s
    up = -(tracks.pos_ned_m[1, :, 2] - tracks.pos_ned_m[0, :, 2])
    # above the leader from 6 s into the yield to its clear, or over the last 0.5 s before the
    # clear if that comes sooner: its slot is raised 25 m and it climbs there (measured
    # 16.4-18.6 m up after 5-6 s).
    # How long it yields depends on how far it has closed in the seconds before START, which
    # vary: yields of 5.8 s (it was 21.7 m behind at START) to 9.6 s were seen in CI runs
    t_yield, t_clear = yields[0]["t_s"], clears[0]["t_s"]
    window = (t >= min(t_yield + 6.0, t_clear - 0.5)) & (t <= t_clear)
    assert window.any(), (yields, clears)
    assert up[window].min() >= 15.0
    assert report["min_separation_m"] >= 15.0
    assert (report["collisions"], report["near_misses"]) == (0, 0)
    follower_report = {v["id"]: v for v in report["vehicles"]}[2]
    assert follower_report["convergence_time_s"] is not None
