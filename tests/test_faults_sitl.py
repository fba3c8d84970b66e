"""Faults injected into SITL flights of real processes, the formed pair of v2_formed, 40 s at
speed-up 4: its follower's companion frozen (SIGSTOP) at 10 s for 3 s, then the leader lost
(both its processes SIGKILLed) at 25 s; and, in a second flight, the follower's Zenoh links cut
for 10 s at 10 s (its companion's fault layer). Then the formed V5 of v5_formed (85 s at its
speed-up, 2.75): a middle UAV lost at 15 s, the leader at 40 s; the leader's companion
killed at 15 s while its autopilot flies on; a middle UAV's companion killed and restarted;
and 20 % loss in bursts on both transports for a minute.

The run must fly on to its end without the leader (simulated time is no one vehicle's clock);
the lost leader is dead in the tracks from its last report on; the freeze costs the follower its
GUIDED stream (its autopilot falls back by itself) and is seen by the leader's companion as a
stale peer within the state timeout + 0.1 s; the leader's loss is seen by the follower within
the same. Times are simulated seconds after START, from the report (events, tracks).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sim_autopilot.params import ParamStore
from sim_autopilot.swarm.faults import Fault
from sim_autopilot.swarm.metrics import replanned_formation, slot_errors
from sim_autopilot.swarm.scenario import load_scenario
from sim_autopilot.swarm.sitl import SitlOptions, SitlRun
from swarm_companion.hierarchy import DEFAULT_STATE_TIMEOUT_S as STATE_TIMEOUT_S
from swarm_companion.modes import ArduPlaneMode

SCENARIO = Path(__file__).resolve().parent.parent / "mission_files" / "scenarios" / "v2_formed.toml"
FREEZE_AT_S, FREEZE_S, KILL_AT_S, DURATION_S = 10.0, 3.0, 25.0, 40.0
GUIDED_TIMEOUT_S = ParamStore()["GUIDED_TIMEOUT_S"]  # setpoints lost this long: LOITER
GUIDED, LOITER = ArduPlaneMode.GUIDED, ArduPlaneMode.LOITER

pytestmark = pytest.mark.sitl


@pytest.fixture(scope="module")
def flown(tmp_path_factory: pytest.TempPathFactory) -> tuple[SitlRun, dict[str, Any]]:
    faults = (Fault(FREEZE_AT_S, "freeze", 2, FREEZE_S), Fault(KILL_AT_S, "kill", 1))
    return _fly(SCENARIO, tmp_path_factory.mktemp("faultlogs"), faults, 4.0, DURATION_S)


def _fly(
    scenario: Path, logs: Path, faults: tuple[Fault, ...], speedup: float | None, duration_s: float
) -> tuple[SitlRun, dict[str, Any]]:
    run = SitlRun(
        load_scenario(scenario),
        SitlOptions(
            speedup=speedup,
            duration_s=duration_s,
            progress=False,
            log_dir=logs,
            faults=faults,
        ),
    )
    return run, run.run()


def _event(report: dict[str, Any], kind: str, uav: int, about: str = "") -> list[float]:
    return [
        e["t_s"]
        for e in report["events"]
        if e["kind"] == kind and e["uav"] == uav and about in e["detail"]
    ]


def test_the_run_flies_on_to_its_end_without_the_leader(
    flown: tuple[SitlRun, dict[str, Any]],
) -> None:
    run, report = flown
    (kill_t,) = _event(report, "kill", 1)
    assert KILL_AT_S <= kill_t <= KILL_AT_S + 0.1  # the harness wakes for it
    assert report["sim_time_s"] == pytest.approx(DURATION_S, abs=0.5)
    procs = {p.name: p.popen.returncode for p in run._procs}
    assert procs["autopilot-1"] == procs["companion-1"] == -9  # SIGKILLed
    assert procs["autopilot-2"] == procs["companion-2"] == 0  # stopped at the end, SIGTERM
    lead = {v["id"]: v for v in report["vehicles"]}[1]
    # its last position report left within a sample of the kill
    assert lead["lost_at_s"] == pytest.approx(kill_t, abs=0.3)
    tracks = run.tracks
    assert tracks is not None and tracks.alive is not None
    t = tracks.t_s
    assert tracks.alive[tracks.index(2)].all()
    assert not tracks.alive[tracks.index(1)][t >= kill_t + 0.3].any()
    assert tracks.alive[tracks.index(1)][t < kill_t - 0.3].all()


def test_the_follower_notices_the_lost_leader_within_the_state_timeout(
    flown: tuple[SitlRun, dict[str, Any]],
) -> None:
    _, report = flown
    (kill_t,) = _event(report, "kill", 1)
    lost = [t for t in _event(report, "peer_lost", 2, "UAV 1 (") if t > kill_t - 1.0]
    assert lost and 0.0 <= lost[0] - kill_t <= STATE_TIMEOUT_S + 0.1, lost


def test_a_frozen_companion_goes_stale_and_its_autopilot_falls_back(
    flown: tuple[SitlRun, dict[str, Any]],
) -> None:
    run, report = flown
    (freeze_t,) = _event(report, "freeze", 2)
    (thaw_t,) = _event(report, "thaw", 2)
    assert thaw_t - freeze_t == pytest.approx(FREEZE_S, abs=0.5)
    # alive to Zenoh but silent: the leader's companion marks it lost once its states stop
    lost = [t for t in _event(report, "peer_lost", 1, "UAV 2 (") if t > freeze_t - 1.0]
    assert lost and 0.0 <= lost[0] - freeze_t <= STATE_TIMEOUT_S + 0.1, lost
    back = [t for t in _event(report, "peer_alive", 1, "UAV 2 (") if t > freeze_t]
    assert back and thaw_t - 0.05 <= back[0] <= thaw_t + 1.0, back
    # the frozen companion itself, continued, does not take its own stop for its leader's
    # silence (it gives its peers a state timeout to be heard again): no loss, no promotion
    (kill_t,) = _event(report, "kill", 1)
    assert [t for t in _event(report, "peer_lost", 2) if freeze_t < t < kill_t] == []
    assert [t for t in _event(report, "reassigned", 2) if freeze_t < t < kill_t] == []
    tracks = run.tracks
    assert tracks is not None
    t, mode = tracks.t_s, tracks.mode[tracks.index(2)]
    assert (mode[(t > 5.0) & (t < freeze_t)] == GUIDED).all()
    loiter = t[(t >= freeze_t) & (mode == LOITER)]
    assert loiter.size and loiter[0] - freeze_t <= GUIDED_TIMEOUT_S + 0.2 + 0.1
    # continued, the companion takes GUIDED back (its mode worker retries once a wall second)
    regained = t[(t > thaw_t) & (mode == GUIDED)]
    assert regained.size and regained[0] < KILL_AT_S


PARTITION_AT_S, PARTITION_S = 10.0, 10.0
DEAD_RECKON_S, LAYER_M = 3.0, 20.0  # companion.IsolationFallback's defaults


@pytest.fixture(scope="module")
def partitioned(tmp_path_factory: pytest.TempPathFactory) -> tuple[SitlRun, dict[str, Any]]:
    faults = (Fault(PARTITION_AT_S, "partition", 2, PARTITION_S),)
    return _fly(SCENARIO, tmp_path_factory.mktemp("partitionlogs"), faults, 4.0, DURATION_S)


def test_a_partition_is_seen_from_both_sides_and_healed(
    partitioned: tuple[SitlRun, dict[str, Any]],
) -> None:
    """UAV 2's Zenoh links cut for 10 s by its companion's fault layer: each side loses the
    other within the state timeout + 0.1 s and has it back within 1 s of the links' return."""
    _, report = partitioned
    (cut_t,) = _event(report, "partition", 2)
    (heal_t,) = _event(report, "heal", 2)
    assert PARTITION_AT_S <= cut_t <= PARTITION_AT_S + 0.1
    assert heal_t - cut_t == pytest.approx(PARTITION_S, abs=0.2)
    for seer, seen in ((1, 2), (2, 1)):
        lost = [t for t in _event(report, "peer_lost", seer, f"UAV {seen} (") if t > cut_t - 1.0]
        assert lost and 0.0 <= lost[0] - cut_t <= STATE_TIMEOUT_S + 0.1, (seer, lost)
        back = [t for t in _event(report, "peer_alive", seer, f"UAV {seen} (") if t > cut_t]
        # (the harness's clock and the event logs' common time differ by a few ms)
        assert back and heal_t - 0.05 <= back[0] <= heal_t + 1.0, (seer, back)


def test_a_partitioned_follower_dead_reckons_then_climbs_clear_and_rejoins(
    partitioned: tuple[SitlRun, dict[str, Any]],
) -> None:
    """Cut off, UAV 2 does not take the lead: it flies its slot off its leader's last state
    carried on, stays in GUIDED, 3 s after that state climbs 20 m (its layer, rank 1) and,
    heard again, comes back down into its slot."""
    run, report = partitioned
    (cut_t,) = _event(report, "partition", 2)
    (heal_t,) = _event(report, "heal", 2)
    (iso_t,) = _event(report, "isolated", 2, "UAV 1")
    assert 0.0 <= iso_t - cut_t <= STATE_TIMEOUT_S + 0.1
    (fb_t,) = _event(report, "fallback", 2, "raised 20 m")
    # the leader's last state left at the cut, at most a 20 ms cycle before it
    assert cut_t + DEAD_RECKON_S - 0.1 <= fb_t <= cut_t + DEAD_RECKON_S + 0.15
    (back_t,) = _event(report, "rejoined", 2)
    assert heal_t - 0.05 <= back_t <= heal_t + 1.0
    # made leader on paper as it heard no one, it flew on as a follower (GUIDED, below)
    assert _event(report, "reassigned", 2, "leader,")[0] == pytest.approx(iso_t, abs=0.05)
    tracks = run.tracks
    assert tracks is not None
    t, mode = tracks.t_s, tracks.mode[tracks.index(2)]
    assert (mode[(t > PARTITION_AT_S - 5.0) & (t < heal_t + 5.0)] == GUIDED).all()
    up = -(tracks.pos_ned_m[tracks.index(2), :, 2] - tracks.pos_ned_m[tracks.index(1), :, 2])
    # dead reckoning a leader flying straight: as close to its slot until the fallback as in
    # the second before the cut (measured: 0.1-0.3 m both)
    err = slot_errors(tracks, run.sc.formation)[2]
    before = err[(t > cut_t - 1.0) & (t < cut_t)].max()
    assert err[(t >= cut_t) & (t < fb_t)].max() <= before + 1.0
    # then clear of the formation's height, climbing to 20 m up (measured: 17 m by the heal,
    # 7 s after the fallback began)
    assert up[(t > fb_t - 0.5) & (t < fb_t)].max() < 1.0
    assert up[(t > heal_t - 1.0) & (t < heal_t)].min() >= LAYER_M - 5.0
    assert up.max() <= LAYER_M + 3.0
    # in its slot by the end (20 m back down at 1.5 m/s: 13 s)
    assert err[t > DURATION_S - 5.0].max() < 5.0
    assert (report["collisions"], report["near_misses"]) == (0, 0)


V5_FORMED = SCENARIO.with_name("v5_formed.toml")
MIDDLE_AT_S, LEADER_AT_S, V5_DURATION_S = 15.0, 40.0, 85.0


@pytest.fixture(scope="module")
def losses(tmp_path_factory: pytest.TempPathFactory) -> tuple[SitlRun, dict[str, Any]]:
    """The formed V5 at its speed-up: UAV 2 (row 1 left, UAV 4's frontal) lost at 15 s, the
    leader at 40 s."""
    faults = (Fault(MIDDLE_AT_S, "kill", 2), Fault(LEADER_AT_S, "kill", 1))
    return _fly(V5_FORMED, tmp_path_factory.mktemp("losslogs"), faults, None, V5_DURATION_S)


def test_the_uav_behind_a_lost_middle_uav_reattaches_at_once(
    losses: tuple[SitlRun, dict[str, Any]],
) -> None:
    _, report = losses
    (kill_t,) = _event(report, "kill", 2)
    moved = [
        t
        for t in _event(report, "reassigned", 4, "follower, frontal 1, leader 1")
        if t > kill_t - 1.0
    ]
    assert moved and 0.0 <= moved[0] - kill_t <= STATE_TIMEOUT_S + 0.1, moved


def test_a_lost_leader_is_noticed_by_all_and_the_v_reforms_behind_the_next(
    losses: tuple[SitlRun, dict[str, Any]],
) -> None:
    _, report = losses
    (kill_t,) = _event(report, "kill", 1)
    for uav in (3, 4, 5):
        lost = [t for t in _event(report, "peer_lost", uav, "UAV 1 (") if t > kill_t - 1.0]
        assert lost and 0.0 <= lost[0] - kill_t <= STATE_TIMEOUT_S + 0.1, (uav, lost)
    r = report["replanned"]
    # UAV 3 leads; 4, which followed 2 and then 1, now flies behind 3 with the offsets of the
    # V summed (60 m to its left); 5 still follows 3
    assert (r["leader_id"], r["frontal_ids"]) == (3, {"4": 3, "5": 3})
    # (from the leader's last position report, within a sample of the kill)
    assert r["from_s"] == pytest.approx(kill_t + 30.0, abs=0.3)
    assert r["duration_s"] >= 10.0
    assert r["slot_error_rms_m"] <= 2.0
    assert (report["collisions"], report["near_misses"]) == (0, 0)
    lost_at = {v["id"]: v["lost_at_s"] for v in report["vehicles"]}
    assert lost_at[2] == pytest.approx(MIDDLE_AT_S, abs=0.3)
    assert lost_at[1] == pytest.approx(kill_t, abs=0.3)
    assert lost_at[3] is lost_at[4] is lost_at[5] is None
    # UAV 3, promoted, is judged on its setpoint stream up to its promotion only
    v3 = {v["id"]: v for v in report["vehicles"]}[3]
    assert v3["setpoint_rate_hz"] >= 45.0 and v3["setpoint_gap_max_s"] < 1.0, v3


LEADER_COMPANION_AT_S, INVISIBLE_DURATION_S = 15.0, 60.0


@pytest.fixture(scope="module")
def invisible(tmp_path_factory: pytest.TempPathFactory) -> tuple[SitlRun, dict[str, Any]]:
    """The formed V5 at its speed-up, the leader's companion killed at 15 s: its autopilot
    flies its mission on, unseen by the swarm."""
    faults = (Fault(LEADER_COMPANION_AT_S, "kill_companion", 1),)
    logs = tmp_path_factory.mktemp("invisiblelogs")
    return _fly(V5_FORMED, logs, faults, None, INVISIBLE_DURATION_S)


def test_an_invisible_leader_flying_on_is_not_flown_into(
    invisible: tuple[SitlRun, dict[str, Any]],
) -> None:
    run, report = invisible
    (kill_t,) = _event(report, "kill_companion", 1)
    for uav in (2, 3, 4, 5):  # its token goes with its companion
        lost = [t for t in _event(report, "peer_lost", uav, "UAV 1 (") if t > kill_t - 1.0]
        assert lost and 0.0 <= lost[0] - kill_t <= STATE_TIMEOUT_S + 0.1, (uav, lost)
    promoted = [t for t in _event(report, "reassigned", 2, "leader,") if t > kill_t - 1.0]
    assert promoted and promoted[0] - kill_t <= STATE_TIMEOUT_S + 0.1
    tracks = run.tracks
    assert tracks is not None and tracks.alive is None  # nobody lost: UAV 1 still flies
    t, mode = tracks.t_s, tracks.mode[tracks.index(1)]
    assert (mode[t > kill_t + 1.0] == ArduPlaneMode.AUTO).all()  # on its mission, unseen
    assert (report["collisions"], report["near_misses"]) == (0, 0)
    assert report["min_separation_m"] >= 10.0


MIDDLE_COMPANION_AT_S, MIDDLE_RESTART_AT_S, MIDDLE_DURATION_S = 15.0, 25.0, 105.0


@pytest.fixture(scope="module")
def companion_lost(tmp_path_factory: pytest.TempPathFactory) -> tuple[SitlRun, dict[str, Any]]:
    """The formed V5 at its speed-up: UAV 2's companion (row 1 left, UAV 4's frontal) killed at
    15 s and started again at 25 s."""
    faults = (
        Fault(MIDDLE_COMPANION_AT_S, "kill_companion", 2),
        Fault(MIDDLE_RESTART_AT_S, "restart_companion", 2),
    )
    logs = tmp_path_factory.mktemp("companionlogs")
    return _fly(V5_FORMED, logs, faults, None, MIDDLE_DURATION_S)


def _closest_to_2(run: SitlRun, when: np.ndarray) -> float:
    """The closest any other UAV of the V came to UAV 2 at the samples ``when``, m."""
    tracks = run.tracks
    assert tracks is not None
    others = [tracks.index(u) for u in (1, 3, 4, 5)]
    pos = tracks.pos_ned_m
    return float(np.linalg.norm(pos[others][:, when] - pos[tracks.index(2), when], axis=-1).min())


def _uav_2_back(
    report: dict[str, Any], restart_t: float
) -> tuple[list[float], list[float], list[float]]:
    """After UAV 2's companion restarted, as UAV 4 saw it: heard again, settled in its slot,
    and followed again (each list non-empty)."""
    heard = [t for t in _event(report, "peer_alive", 4, "UAV 2 (") if t > restart_t]
    settled = [t for t in _event(report, "settled", 4, "UAV 2 (radius") if t > restart_t]
    back = [t for t in _event(report, "reassigned", 4, "frontal 2,") if t > restart_t]
    assert heard and settled and back, (heard, settled, back)
    return heard, settled, back


def test_a_middle_uav_whose_companion_dies_climbs_clear_and_rejoins_at_its_rank(
    companion_lost: tuple[SitlRun, dict[str, Any]],
) -> None:
    """UAV 2's autopilot leaves GUIDED for LOITER within GUIDED_TIMEOUT_S + 0.2 s and climbs
    FS_GUIDED_ALT_M (20 m, rank 1, as the harness sets it) straight on before it circles, clear
    of the UAVs behind it; UAV 4 re-attaches up the chain. Restarted, the companion takes UAV 2
    back to its slot, and UAV 4 follows it again only once it is there (measured: 60 s after
    it was heard again, 4.9-5.0 m from its slot by each UAV's judgement)."""
    run, report = companion_lost
    (kill_t,) = _event(report, "kill_companion", 2)
    (restart_t,) = _event(report, "start_companion", 2)
    tracks = run.tracks
    assert tracks is not None
    t, mode = tracks.t_s, tracks.mode[tracks.index(2)]
    loiter = t[(t > kill_t) & (mode == LOITER)]
    assert loiter.size and loiter[0] - kill_t <= GUIDED_TIMEOUT_S + 0.2 + 0.1
    moved = [t for t in _event(report, "reassigned", 4, "frontal 1,") if t > kill_t - 1.0]
    assert moved and moved[0] - kill_t <= STATE_TIMEOUT_S + 0.1
    i2, i1 = tracks.index(2), tracks.index(1)
    up = -(tracks.pos_ned_m[i2, :, 2] - tracks.pos_ned_m[i1, :, 2])
    # straight on while it climbs (10 s at 2 m/s): within 2 m of its slot's track sideways
    climbing = (t > loiter[0]) & (t < loiter[0] + 8.0)
    side = tracks.pos_ned_m[i2, climbing, 0] - tracks.pos_ned_m[i1, climbing, 0]
    assert abs(side - 30.0).max() < 2.0  # 30 m north (left) of the leader, as in its slot
    assert up[(t > restart_t - 1.0) & (t < restart_t)].min() >= 15.0  # on its way to 20 m
    # the closest it came to any other UAV while its companion was away (measured 29.0 m, to
    # UAV 5, 20 m above it as its circle began)
    assert _closest_to_2(run, (t > kill_t) & (t < restart_t + 15.0)) >= 25.0
    # restarted: it is heard again, and UAV 4 stays on the leader until 2 is in its slot
    heard, settled, back = _uav_2_back(report, restart_t)
    assert back[0] == settled[0] > heard[0] + 20.0
    err = slot_errors(tracks, run.sc.formation)
    assert 4.0 <= err[2][np.searchsorted(t, settled[0])] <= 6.0
    # meanwhile UAV 4 held its slot off the leader, the two rows' offsets summed
    off_leader = slot_errors(tracks, replanned_formation(run.sc.formation, {1, 3, 4, 5}))
    assert off_leader[4][(t > kill_t + 5.0) & (t < settled[0])].max() < 2.0
    # and at the end both are in their slots
    for uav in (2, 4):
        assert err[uav][t > settled[0] + 3.0].max() < 3.0, uav
    assert (report["collisions"], report["near_misses"]) == (0, 0)
    assert (mode[t > settled[0]] == GUIDED).all()


@pytest.fixture(scope="module")
def companion_lost_arduplane(
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[SitlRun, dict[str, Any]]:
    """The flight of `companion_lost` with every autopilot set as ArduPlane behaves when the
    setpoints stop (FS_GUIDED_ACT = 1: it stays in GUIDED and flies to the guided waypoint),
    so that only the companions' escape points (`swarm_companion.escape`) keep it clear."""
    sc = load_scenario(V5_FORMED)
    sc = dataclasses.replace(sc, params={**sc.params, "FS_GUIDED_ACT": 1.0})
    faults = (
        Fault(MIDDLE_COMPANION_AT_S, "kill_companion", 2),
        Fault(MIDDLE_RESTART_AT_S, "restart_companion", 2),
    )
    options = SitlOptions(
        duration_s=MIDDLE_DURATION_S,
        progress=False,
        log_dir=tmp_path_factory.mktemp("arduplanelogs"),
        faults=faults,
    )
    run = SitlRun(sc, options)
    return run, run.run()


def test_on_arduplane_a_middle_uav_whose_companion_dies_flies_on_to_its_escape_point(
    companion_lost_arduplane: tuple[SitlRun, dict[str, Any]],
) -> None:
    """UAV 2 stays in GUIDED and, once its last setpoint has expired (GUIDED_TIMEOUT_S), flies
    to the escape point its companion last set: straight on along its slot's track, 20 m up
    (rank 1) in 10 s, 600 m ahead (20 m/s × (10 s + 10 s) + 2 × 100 m), so the loiter there
    begins 20 s after the loss (measured: within 0.3 m of its slot's track sideways and 18.2 m
    up at the restart, 29.6-32.3 m from the closest other UAV). Restarted, the companion
    takes the aircraft back from GUIDED (the request that arms its take-over watch, accepted
    without a mode change) and keeps its escape point again; UAV 4 follows 2 again only once
    it is in its slot."""
    run, report = companion_lost_arduplane
    (kill_t,) = _event(report, "kill_companion", 2)
    (restart_t,) = _event(report, "start_companion", 2)
    tracks = run.tracks
    assert tracks is not None
    t, mode = tracks.t_s, tracks.mode[tracks.index(2)]
    assert (mode[t > 1.0] == GUIDED).all()  # never a mode change: ArduPlane's way
    moved = [t for t in _event(report, "reassigned", 4, "frontal 1,") if t > kill_t - 1.0]
    assert moved and moved[0] - kill_t <= STATE_TIMEOUT_S + 0.1
    i2, i1 = tracks.index(2), tracks.index(1)
    up = -(tracks.pos_ned_m[i2, :, 2] - tracks.pos_ned_m[i1, :, 2])
    # straight on from the loss to the restart (and the companion's start-up after it)
    straight = (t > kill_t) & (t < restart_t + 5.0)
    side = tracks.pos_ned_m[i2, straight, 0] - tracks.pos_ned_m[i1, straight, 0]
    assert abs(side - 30.0).max() < 2.0  # 30 m north (left) of the leader, as in its slot
    # climbing from the timeout on at CLIMB_RATE_MPS (2 m/s) to 20 m
    assert up[(t > restart_t - 1.0) & (t < restart_t)].min() >= 15.0
    assert up[(t > kill_t) & (t < restart_t + 10.0)].max() <= 20.0 + 1.5
    assert _closest_to_2(run, (t > kill_t) & (t < restart_t + 20.0)) >= 25.0
    # restarted: heard again, back in its slot, and only then UAV 4's frontal again
    heard, settled, back = _uav_2_back(report, restart_t)
    assert back[0] == settled[0] > heard[0]
    err = slot_errors(tracks, run.sc.formation)
    for uav in (2, 4):
        assert err[uav][t > settled[0] + 3.0].max() < 3.0, uav
    assert (report["collisions"], report["near_misses"]) == (0, 0)
    # the restarted companion asked for the GUIDED its autopilot was in, once, and then kept
    # its escape point (about once a wall second: 25 in the measured run)
    c = run.daemon_counters[2]
    assert c["mode_requests"] == {"GUIDED": 1}
    assert c["escape_points"].get("ACCEPTED", 0) >= 10
    assert set(c["escape_points"]) <= {"ACCEPTED", "TIMEOUT"}


LOSS, LOSS_DURATION_S, LOSS_TIMEOUT_S = "0.2:3", 60.0, 1.0


@pytest.fixture(scope="module")
def lossy(tmp_path_factory: pytest.TempPathFactory) -> tuple[SitlRun, dict[str, Any]]:
    """The formed V5 at its speed-up for 60 s, every companion losing 20 % of the states it
    receives (each link apart) and 20 % of its MAVLink frames both ways, in bursts of 3 on the
    mean, with a state timeout of 1 s."""
    run = SitlRun(
        load_scenario(V5_FORMED),
        SitlOptions(
            duration_s=LOSS_DURATION_S,
            progress=False,
            log_dir=tmp_path_factory.mktemp("losslinks"),
            zenoh_loss=LOSS,
            mavlink_loss=LOSS,
            state_timeout_s=LOSS_TIMEOUT_S,
        ),
    )
    return run, run.run()


def test_the_v_holds_through_twenty_percent_loss_in_bursts(
    lossy: tuple[SitlRun, dict[str, Any]],
) -> None:
    """Slot rms within 3 m (measured 0.25-0.91 m), no peer taken for lost before the end, the
    companions' setpoint streams running and the autopilots getting what the lossy link lets
    through (20 % less than the companion sent: 38-40 Hz measured); every loss the fault
    layer's own."""
    run, report = lossy
    end = report["sim_time_s"]
    assert [e for e in report["events"] if e["kind"] == "peer_lost" and e["t_s"] < end - 1.0] == []
    assert (report["collisions"], report["near_misses"]) == (0, 0)
    tracks = run.tracks
    assert tracks is not None
    err = slot_errors(tracks, run.sc.formation)
    t = tracks.t_s
    for uav in (2, 3, 4, 5):
        e = err[uav][t > 5.0]
        assert float(np.sqrt(np.mean(e**2))) <= 3.0, uav
    for v in report["vehicles"]:
        if v["id"] == 1:
            continue
        c = run.daemon_counters[v["id"]]
        sent, lost = c["setpoints_sent"], c["setpoints_lost"]
        # the companion's own rate, lost setpoints included, is the machine's more than the
        # code's: at this speed-up ten processes share two cores, and a cycle the loop could
        # not run is one setpoint fewer, with or without loss (45.7-50 Hz measured, 42 Hz on
        # a loaded clean-clone run). Only a loop that stopped running fails the floor; the
        # link is judged against the rate the loop had
        rate = (sent + lost) / LOSS_DURATION_S
        assert rate >= 25.0, v["id"]
        share = lost / (sent + lost)
        assert 0.15 <= share <= 0.25, (v["id"], share)
        # what reached the autopilot is what the link let through: 20 % fewer, at most 25 %
        # (the report counts from START to the end, the companion until it is stopped, a
        # second or so longer: 2 % more of its rate is allowed for)
        assert v["setpoints_received"] <= sent, v["id"]
        assert v["setpoint_rate_hz"] >= (1.0 - 0.25) * 0.98 * rate, v["id"]
    for uid, c in run.daemon_counters.items():
        f = c["faults"]
        states = c["states_received"] + f["zenoh_in_dropped"]
        assert 0.15 <= f["zenoh_in_dropped"] / states <= 0.25, uid
        assert f["zenoh_out_dropped"] == 0, uid  # drawn on arrival only
