"""Faults in the in-process engine (`swarm-sim run`): the SITL harness's faults done to
in-process vehicles and companion cores, at the first 50 Hz cycle at or after their time. The
cores see what the daemons would (a token that goes, states that stop), so the times worked
out below are exact to a cycle: with one cycle of delivery delay, a state produced at cycle k
arrives at cycle k + 1, and a peer last heard at t is lost by the 0.5 s state timeout at the
first cycle later than t + 0.5 s."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sim_autopilot.modes import FlightMode
from sim_autopilot.params import ParamStore
from sim_autopilot.swarm import cli
from sim_autopilot.swarm.engine import EngineOptions, InProcessRun
from sim_autopilot.swarm.faults import Fault
from sim_autopilot.swarm.metrics import slot_errors
from sim_autopilot.swarm.scenario import load_scenario
from swarm_companion.modes import ArduPlaneMode

SCENARIOS = Path(__file__).resolve().parent.parent / "mission_files" / "scenarios"
GUIDED_TIMEOUT_S = ParamStore()["GUIDED_TIMEOUT_S"]


def _fly(name: str, duration_s: float, *faults: Fault) -> tuple[InProcessRun, dict[str, Any]]:
    run = InProcessRun(
        load_scenario(SCENARIOS / name), EngineOptions(duration_s=duration_s, faults=faults)
    )
    return run, run.run()


def _at(report: dict[str, Any], kind: str, uav: int, about: str = "") -> list[float]:
    return [
        e["t_s"]
        for e in report["events"]
        if e["kind"] == kind and e["uav"] == uav and about in e["detail"]
    ]


def test_a_middle_uav_and_then_the_leader_lost_in_process() -> None:
    """v5_formed, UAV 2 lost at 15 s, the leader at 40 s: their tokens go at once, so UAV 4
    re-attaches to the leader in the same cycle, and UAV 3 leads from 40 s with 4 and 5
    behind it; the dead are dead in the tracks from their loss."""
    run, report = _fly("v5_formed.toml", 85.0, Fault(15.0, "kill", 2), Fault(40.0, "kill", 1))
    assert _at(report, "reassigned", 4, "follower, frontal 1, leader 1")[-1] == 15.0
    assert _at(report, "reassigned", 3, "leader, frontal None, leader 3") == [40.0]
    for uav in (3, 4, 5):
        assert _at(report, "peer_lost", uav, "UAV 1 (token_delete)") == [40.0]
    r = report["replanned"]
    assert (r["leader_id"], r["frontal_ids"], r["from_s"]) == (3, {"4": 3, "5": 3}, 70.0)
    assert r["slot_error_rms_m"] <= 2.0
    lost_at = {v["id"]: v["lost_at_s"] for v in report["vehicles"]}
    assert (lost_at[1], lost_at[2], lost_at[3]) == (40.0, 15.0, None)
    tracks = run.tracks
    assert tracks is not None and tracks.alive is not None
    t, alive = tracks.t_s, tracks.alive[tracks.index(2)]
    assert alive[t < 15.0].all() and not alive[t >= 15.0].any()
    assert (report["collisions"], report["near_misses"]) == (0, 0)
    assert [e["t_s"] for e in report["events"] if e["kind"] == "kill"] == [15.0, 40.0]


def test_a_companion_killed_and_restarted_in_process() -> None:
    """UAV 2's core stops at 15 s: its last setpoint went at 14.98 s, so its autopilot leaves
    GUIDED once GUIDED_TIMEOUT_S (1 s) has passed, at 16.0 s (to a cycle); a new core at 25 s
    finds the swarm flying, engages by itself, and UAV 4 follows UAV 2 again only once the
    others take it to be within 5 m of its slot."""
    run, report = _fly(
        "v5_formed.toml",
        60.0,
        Fault(15.0, "kill_companion", 2),
        Fault(25.0, "restart_companion", 2),
    )
    tracks = run.tracks
    assert tracks is not None and tracks.alive is None  # nobody died
    t, mode = tracks.t_s, tracks.mode[tracks.index(2)]
    loiter = t[(t > 15.0) & (mode == ArduPlaneMode.LOITER)]
    assert loiter[0] == pytest.approx(14.98 + GUIDED_TIMEOUT_S, abs=0.03)
    assert _at(report, "reassigned", 4, "frontal 1,")[-1] == 15.0
    (settled,) = _at(report, "settled", 4, "UAV 2 (radius")
    back = _at(report, "reassigned", 4, "frontal 2,")
    assert back[-1] == settled > 25.0
    err = slot_errors(tracks, run.sc.formation)
    assert 4.0 <= err[2][np.searchsorted(t, settled)] <= 5.5
    assert err[2][t > settled + 10.0].max() < 2.0
    assert (mode[t > settled] == ArduPlaneMode.GUIDED).all()
    assert (report["collisions"], report["near_misses"]) == (0, 0)


def test_a_partition_in_process_isolates_then_rejoins() -> None:
    """v2_formed, UAV 2 cut off from 10 s to 20 s: the last state it got arrived at 9.98 s
    (sent at 9.96 s), so it takes the leader for lost at 10.5 s, the first cycle past
    9.98 + 0.5; it dead-reckons, falls back 3 s after that last state (13.0 s) and rejoins when
    the link heals; the leader sees it lost at the same cycle."""
    run, report = _fly("v2_formed.toml", 40.0, Fault(10.0, "partition", 2, 10.0))
    assert _at(report, "peer_lost", 2, "UAV 1 (state_timeout)") == [10.5]
    assert _at(report, "peer_lost", 1, "UAV 2 (state_timeout)") == [10.5]
    assert _at(report, "isolated", 2) == [10.5]
    (fallback,) = _at(report, "fallback", 2)
    assert fallback == pytest.approx(13.0, abs=0.021)
    assert _at(report, "heal", 2) == [20.0]
    assert _at(report, "rejoined", 2)[0] == pytest.approx(20.02, abs=0.021)
    # on paper the lone UAV 2 leads (its hierarchy has only itself), but it never took the
    # lead: it stayed in GUIDED on its slot
    assert _at(report, "reassigned", 2, "leader, frontal None, leader 2") == [10.5]
    tracks = run.tracks
    assert tracks is not None
    assert (tracks.mode[tracks.index(2)][tracks.t_s > 1.0] == ArduPlaneMode.GUIDED).all()
    assert (report["collisions"], report["near_misses"]) == (0, 0)


def test_a_frozen_companion_in_process_loses_guided_and_takes_it_back() -> None:
    """UAV 2's core not stepped from 10 s to 13 s: its last state, sent at 9.98 s, still
    arrives at 10.0 s (a freeze stops the sender; a partition cuts what is on the way too),
    so the leader loses it at 10.52 s; its autopilot leaves GUIDED at 11.0 s (last setpoint
    9.98 s + 1 s); continued, the core takes GUIDED back."""
    run, report = _fly("v2_formed.toml", 30.0, Fault(10.0, "freeze", 2, 3.0))
    assert _at(report, "peer_lost", 1, "UAV 2 (state_timeout)") == [10.52]
    tracks = run.tracks
    assert tracks is not None
    t, mode = tracks.t_s, tracks.mode[tracks.index(2)]
    left = t[(t > 10.0) & (mode != ArduPlaneMode.GUIDED)]
    assert left[0] == pytest.approx(9.98 + GUIDED_TIMEOUT_S, abs=0.03)
    assert (mode[(t > 11.1) & (t < 13.0)] == ArduPlaneMode.LOITER).all()
    again = t[(t > 13.0) & (mode == ArduPlaneMode.GUIDED)]
    assert again.size and again[0] - 13.0 <= 0.1
    assert (mode[t > again[0]] == ArduPlaneMode.GUIDED).all()


def test_swarm_sim_run_takes_fault_flags_and_refuses_bad_ones(
    capsys: pytest.CaptureFixture[str],
) -> None:
    base = [str(SCENARIOS / "v2_formed.toml"), "--duration-s", "5", "--no-progress"]
    for extra, message in [
        (["--kill", "9@2"], "kill of UAV 9: no such UAV"),
        (["--kill", "2@7"], "after the run's end (5 s)"),
        (["--freeze", "2@1"], "--freeze: a freeze needs duration_s"),
    ]:
        with pytest.raises(SystemExit) as exc:
            cli.main(["run", *base, *extra])
        assert exc.value.code == 2
        assert message in capsys.readouterr().err
    assert cli.main(["run", *base, "--kill", "2@2"]) == 0
    assert "lost: UAV 2 at 2.00 s" in capsys.readouterr().out


@pytest.mark.parametrize("scenario", ["v5_level_turn.toml", "v5_helical.toml"])
def test_an_invisible_leader_in_the_turns_is_not_flown_into(scenario: str) -> None:
    """The leader's companion killed at 150 s into the paper's 4 km turns: its autopilot flies
    its mission on (AUTO, turning), unseen; UAV 2 leads at once and holds its course and
    height (CRUISE), so the V behind it flies straight out of the turn while the aircraft it
    can no longer see keeps turning (measured: UAV 3, beside it in row 1, came within 29.0 m
    of it in the level turn and 31.2 m in the helical turn after the kill, from 42.5 m in the
    V; no other pair came closer)."""
    run, report = _fly(scenario, 240.0, Fault(150.0, "kill_companion", 1))
    assert _at(report, "reassigned", 2, "leader, frontal None, leader 2") == [150.0]
    tracks = run.tracks
    assert tracks is not None
    t = tracks.t_s
    after = t > 151.0
    assert (tracks.mode[tracks.index(1)][after] == ArduPlaneMode.AUTO).all()
    assert (tracks.mode[tracks.index(2)][after] == ArduPlaneMode.CRUISE).all()
    pos = tracks.pos_ned_m
    lead = tracks.index(1)
    gap = [np.linalg.norm(pos[i, after] - pos[lead, after], axis=-1).min() for i in range(5)]
    assert min(g for i, g in enumerate(gap) if i != lead) >= 25.0, gap
    assert (report["collisions"], report["near_misses"]) == (0, 0)
    assert report["min_separation_m"] >= 25.0


def _arduplane(name: str) -> Any:
    sc = load_scenario(SCENARIOS / name)
    return dataclasses.replace(sc, params={**sc.params, "FS_GUIDED_ACT": 1.0})


def test_in_process_followers_keep_their_escape_points_as_the_daemon_does() -> None:
    """v5_formed flying east at 20 m/s, every autopilot as ArduPlane (FS_GUIDED_ACT = 1): each
    follower's guided waypoint is its escape point, set within the last second, worked by
    hand as 20 m/s × (rank × 20 m / 2 m/s + 10 s) + 2 × 100 m ahead and rank × 20 m up:
    UAV 2 (rank 1) 600 m, 20 m; UAV 3 (2) 800 m, 40 m; UAV 4 (3) 1000 m, 60 m; UAV 5 (4)
    1200 m, 80 m. The leader (AUTO) keeps none."""
    run = InProcessRun(_arduplane("v5_formed.toml"), EngineOptions(duration_s=10.0))
    run.run()
    for uav, rank in ((2, 1), (3, 2), (4, 3), (5, 4)):
        v = run.vehicles[uav]
        s = v.snapshot()
        n, e, d = v.guided_waypoint_ned
        ahead = 20.0 * (rank * 20.0 / 2.0 + 10.0) + 200.0
        # set from a state at most 1 s old: up to 20 m of the way there flown since
        assert ahead - 21.0 <= e - s.pos_ned_m[1] <= ahead + 0.5, uav
        assert abs(n - s.pos_ned_m[0]) < 5.0, uav
        assert -d - s.alt_rel_m == pytest.approx(rank * 20.0, abs=1.0), uav
    lead = run.vehicles[1]
    assert lead.mode == FlightMode.AUTO


def test_in_process_a_dead_companion_on_arduplane_flies_on_to_its_escape_point() -> None:
    """UAV 2's core stops at 15 s: its autopilot stays in GUIDED and, once its last setpoint
    has expired, climbs straight on over its slot's track to 20 m up; a new core at 25 s
    takes it back from GUIDED, and UAV 4 follows it again once it is in its slot."""
    run = InProcessRun(
        _arduplane("v5_formed.toml"),
        EngineOptions(
            duration_s=70.0,
            faults=(Fault(15.0, "kill_companion", 2), Fault(25.0, "restart_companion", 2)),
        ),
    )
    report = run.run()
    tracks = run.tracks
    assert tracks is not None
    t, mode = tracks.t_s, tracks.mode[tracks.index(2)]
    assert (mode[t > 1.0] == ArduPlaneMode.GUIDED).all()
    i2, i1 = tracks.index(2), tracks.index(1)
    up = -(tracks.pos_ned_m[i2, :, 2] - tracks.pos_ned_m[i1, :, 2])
    away = (t > 15.0) & (t < 25.0)
    side = tracks.pos_ned_m[i2, away, 0] - tracks.pos_ned_m[i1, away, 0]
    assert abs(side - 30.0).max() < 2.0
    # the last setpoint expires at 15.98 s; then the climb at 2 m/s: 18 m by 25 s at most
    assert up[t < 16.0].max() < 1.0
    assert 15.0 <= up[(t > 24.5) & (t < 25.0)].min() and up[away].max() <= 20.0 + 1.5
    settled = _at(report, "settled", 4, "UAV 2 (radius")
    back = _at(report, "reassigned", 4, "frontal 2,")
    assert settled and back and back[-1] == settled[-1] > 25.0
    assert (report["collisions"], report["near_misses"]) == (0, 0)
    assert report["min_separation_m"] >= 25.0
