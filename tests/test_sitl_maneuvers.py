"""SITL integration: five UAVs from the scattered starts of paper Table 4 gather into a V and fly
each of the paper's maneuvers, with real sim-autopilot and swarm-companion processes.

Bounds (issue 4): every follower within 5 m of its slot within 1.5 x its convergence bound;
after convergence RMS slot error <= 2 m, max <= 6 m, minimum separation >= 10 m; no collision;
every follower's setpoint rate >= 45 Hz. The report must agree with the recorded tracks and the
tlogs (read back with pymavlink's own log reader).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d
import pytest

from sim_autopilot.mav import mavutil
from sim_autopilot.swarm.metrics import build_report, pair_distances, slot_errors
from sim_autopilot.swarm.scenario import load_scenario
from sim_autopilot.swarm.sitl import SitlOptions, SitlRun

SCENARIOS = Path(__file__).resolve().parent.parent / "mission_files" / "scenarios"
MANEUVERS = [
    "v5_straight_east",
    "v5_climb_east",
    "v5_straight_north",
    "v5_level_turn",
    "v5_helical",
]
SPEEDUP = 3.0

pytestmark = pytest.mark.sitl


def _fly(name: str, tmp: Path) -> tuple[SitlRun, dict[str, Any]]:
    sc = load_scenario(SCENARIOS / f"{name}.toml")
    run = SitlRun(
        sc,
        SitlOptions(
            speedup=SPEEDUP,
            progress=False,
            log_dir=tmp / "logs",
            tlog_dir=tmp / "tlogs",
            report=tmp / "report.json",
        ),
    )
    return run, run.run()


@pytest.fixture(scope="module", params=MANEUVERS)
def flown(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> tuple[SitlRun, dict[str, Any], Path]:
    tmp = tmp_path_factory.mktemp(request.param)
    run, report = _fly(request.param, tmp)
    return run, report, tmp


def test_formation_bounds(flown: tuple[SitlRun, dict[str, Any], Path]) -> None:
    _run, report, _ = flown
    f = report["formation"]
    assert f["converged"], report["vehicles"]
    followers = [v for v in report["vehicles"] if v["role"] == "follower"]
    assert len(followers) == 4
    for v in followers:
        assert v["convergence_time_s"] <= 1.5 * v["convergence_bound_s"], v
        assert v["setpoint_rate_hz"] >= 45.0, v
        assert v["failsafes"] == 0, v
    assert f["slot_error_rms_m"] <= 2.0
    assert f["slot_error_max_m"] <= 6.0
    assert f["min_separation_after_convergence_m"] >= 10.0
    assert report["collisions"] == 0
    # there was time to hold the V after it formed
    assert report["sim_time_s"] - f["convergence_time_s"] >= 60.0


def test_report_agrees_with_tracks_and_tlogs(flown: tuple[SitlRun, dict[str, Any], Path]) -> None:
    run, report, tmp = flown
    tracks = run.tracks
    assert tracks is not None
    again = build_report(
        tracks,
        run.sc.formation,
        scenario=report["scenario"],
        mode="sitl",
        seed=report["seed"],
        wall_time_s=report["wall_time_s"],
        top_speed_mps=36.0,
    )
    assert again["formation"]["slot_error_rms_m"] == pytest.approx(
        report["formation"]["slot_error_rms_m"], rel=1e-12
    )
    assert again["min_separation_m"] == pytest.approx(report["min_separation_m"], rel=1e-12)
    errs = slot_errors(tracks, run.sc.formation)
    t_conv = report["formation"]["convergence_time_s"]
    after = np.concatenate([e[tracks.t_s >= t_conv] for e in errs.values()])
    assert math.sqrt(float(np.mean(after**2))) == pytest.approx(
        report["formation"]["slot_error_rms_m"], rel=1e-9
    )
    _, dist = pair_distances(tracks)
    assert float(dist.min()) == pytest.approx(report["min_separation_m"], abs=1e-3)
    # every vehicle's tlog reads back with pymavlink and holds the same flight
    h = run.sc.home
    for uid in run.sc.ids:
        log = mavutil.mavlink_connection(str(tmp / "tlogs" / f"uav{uid}.tlog"))
        n_pos = 0
        last = None
        try:
            while (m := log.recv_match(type="GLOBAL_POSITION_INT")) is not None:
                n_pos += 1
                last = m
        finally:
            log.close()
        assert last is not None
        assert n_pos >= 50 * report["sim_time_s"] * 0.9  # 50 Hz for the whole flight
        n, e, _ = pymap3d.geodetic2ned(last.lat * 1e-7, last.lon * 1e-7, h[2], *h)
        # the tlog runs a little past the end of the tracks (the shutdown): within 3 s of flight
        end = tracks.pos_ned_m[tracks.index(uid), -1]
        assert math.hypot(n - end[0], e - end[1]) < 3.0 * 36.0
