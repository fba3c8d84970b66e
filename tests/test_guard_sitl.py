"""The separation guard in SITL (real processes): `v2_overtake`, the follower of a trail pair
starting 45 m straight behind its leader and 15 m/s faster, 60 s at speed-up 3. Its companion
sees the conflict at its first cycles, yields up, passes above and comes back to its slot; the
in-process and batch engines fly the same (tests/test_guard.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim_autopilot.swarm.scenario import load_scenario
from sim_autopilot.swarm.sitl import SitlOptions, SitlRun

SCENARIO = (
    Path(__file__).resolve().parent.parent / "mission_files" / "scenarios" / "v2_overtake.toml"
)

pytestmark = pytest.mark.sitl


def test_the_overtaking_follower_yields_up_and_keeps_15_m(tmp_path: Path) -> None:
    run = SitlRun(
        load_scenario(SCENARIO),
        SitlOptions(duration_s=60.0, progress=False, log_dir=tmp_path),
    )
    report = run.run()
    yields = [e for e in report["events"] if e["kind"] == "guard_yield"]
    clears = [e for e in report["events"] if e["kind"] == "guard_clear"]
    assert [(e["uav"], e["detail"].split(":")[0]) for e in yields] == [(2, "to UAV 1, up")]
    assert 0.0 <= yields[0]["t_s"] <= 0.5  # at its first cycles in GUIDED
    assert [e["uav"] for e in clears] == [2]
    g = report["guard"]
    assert g["enabled"] and g["yields"] == 1 and 5.0 <= g["yield_s"] <= 12.0
    assert report["min_separation_m"] >= 15.0
    assert (report["collisions"], report["near_misses"]) == (0, 0)
    follower = {v["id"]: v for v in report["vehicles"]}[2]
    assert follower["convergence_time_s"] is not None and follower["convergence_time_s"] <= 40.0
