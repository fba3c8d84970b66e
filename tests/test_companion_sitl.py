"""The companion daemon against real sim-autopilot processes: join, hold, crash, rejoin.

Two autopilots and two companions on loopback: the follower starts 500 m behind and 200 m to the
side of a leader flying a straight AUTO mission at 20 m/s, reaches its 30 m x 30 m slot and holds
it; its companion is then killed (its autopilot must fall back to LOITER within
GUIDED_TIMEOUT_S + 0.2 s of simulated time) and restarted (it must rejoin the slot).
Everything is measured from the recorded autopilot telemetry, in simulated time.
"""

from __future__ import annotations

import json
import math
import threading
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mavlink_helpers import GCS_COMPID, GCS_SYSID, free_udp_port

from sim_autopilot.mav import mavutil
from sim_autopilot.swarm.metrics import slot_errors
from sim_autopilot.swarm.scenario import load_scenario
from sim_autopilot.swarm.sitl import SitlOptions, SitlRun
from sim_autopilot.swarm.trackfile import load_tracks
from swarm_companion.modes import ArduPlaneMode

SCENARIO = Path(__file__).resolve().parent.parent / "mission_files" / "scenarios" / "v2_join.toml"
KILL_AT_S = 110.0
RESTART_AT_S = 125.0
LOITER = ArduPlaneMode.LOITER
GUIDED = ArduPlaneMode.GUIDED

pytestmark = pytest.mark.sitl


class GroundStation(threading.Thread):
    """A pymavlink ground station on one UDP port, as QGroundControl listens on 14550: counts
    what each vehicle streams to it and asks each, once heard, for a parameter."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.conn: Any = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=GCS_SYSID, source_component=GCS_COMPID
        )
        self.stopping = threading.Event()
        self.heartbeats: Counter[int] = Counter()
        self.positions: Counter[int] = Counter()
        self.params: dict[int, tuple[str, float]] = {}

    def run(self) -> None:
        asked: set[int] = set()
        while not self.stopping.is_set():
            m = self.conn.recv_match(blocking=True, timeout=0.2)
            if m is None:
                continue
            sysid, kind = m.get_srcSystem(), m.get_type()
            if kind == "HEARTBEAT":
                self.heartbeats[sysid] += 1
                if sysid not in asked:  # replies go to the address just heard from
                    self.conn.mav.param_request_read_send(sysid, 1, b"NAV_ROLL_DEG", -1)
                    asked.add(sysid)
            elif kind == "GLOBAL_POSITION_INT":
                self.positions[sysid] += 1
            elif kind == "PARAM_VALUE":
                self.params[sysid] = (m.param_id, float(m.param_value))

    def close(self) -> None:
        self.stopping.set()
        self.join(timeout=5.0)
        self.conn.close()


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> SitlRun:
    sc = load_scenario(SCENARIO)
    port = free_udp_port()
    r = SitlRun(
        sc,
        SitlOptions(
            speedup=3.0,
            duration_s=200.0,
            progress=False,
            log_dir=tmp_path_factory.mktemp("v2logs"),
            actions=((KILL_AT_S, "kill_companion", 2), (RESTART_AT_S, "start_companion", 2)),
            gcs=(("127.0.0.1", port),),
            report=tmp_path_factory.mktemp("v2report") / "v2.json",
        ),
    )
    gcs = GroundStation(port)  # after SitlRun, whose construction may raise
    gcs.start()
    try:
        r.report = r.run()  # type: ignore[attr-defined]
    finally:
        gcs.close()
    r.gcs = gcs  # type: ignore[attr-defined]
    return r


def test_the_report_names_its_tracks_for_swarm_sim_plot(run: SitlRun) -> None:
    report = run.opt.report
    assert report is not None
    doc = json.loads(report.read_text())
    tracks, formation = load_tracks(report.parent / doc["tracks_file"])
    assert tracks.ids == (1, 2) and formation.slots == run.sc.formation.slots
    assert tracks.t_s[-1] == pytest.approx(200.0, abs=1.0)  # the flight after START, to the end
    assert np.all(np.diff(tracks.t_s) >= 0.1 - 1e-9)  # decimated to 10 Hz


def test_a_ground_station_on_the_gcs_port_sees_and_reaches_every_vehicle(run: SitlRun) -> None:
    gcs: GroundStation = run.gcs  # type: ignore[attr-defined]
    # 200 s of flight after START (and the start-up before it): heartbeats at 1 Hz and
    # positions at 50 Hz of autopilot time, from both autopilots (a 30 s run gave 42-44 and
    # 2000); a loaded loopback may drop a few datagrams
    assert set(gcs.heartbeats) == {1, 2}
    assert min(gcs.heartbeats.values()) >= 180
    assert min(gcs.positions[s] for s in (1, 2)) >= 8000
    assert gcs.params == {1: ("NAV_ROLL_DEG", 30.0), 2: ("NAV_ROLL_DEG", 30.0)}


def test_follower_reaches_slot_and_holds_it_within_1_5m_rms(run: SitlRun) -> None:
    tracks = run.tracks
    assert tracks is not None
    err = slot_errors(tracks, run.sc.formation)[2]
    t = tracks.t_s
    inside = err < 5.0
    assert inside[t < KILL_AT_S].any(), "never within 5 m of its slot before the kill"
    first_in = t[np.flatnonzero(inside)[0]]
    veh = {v["id"]: v for v in run.report["vehicles"]}  # type: ignore[attr-defined]
    bound = veh[2]["convergence_bound_s"]
    assert err[0] > 400.0  # it really started ~500 m away
    assert 0.0 < bound <= first_in <= 1.5 * bound
    hold = (t >= first_in + 10.0) & (t < KILL_AT_S)
    assert hold.sum() > 20 * 40  # at least 40 s of holding
    rms = float(np.sqrt(np.mean(err[hold] ** 2)))
    assert rms <= 1.5, f"rms slot error {rms:.2f} m"


def test_killed_companion_means_loiter_then_restart_rejoins(run: SitlRun) -> None:
    tracks = run.tracks
    assert tracks is not None
    t = tracks.t_s
    mode = tracks.mode[tracks.index(2)]
    assert mode[(t > 60.0) & (t < KILL_AT_S)].tolist().count(GUIDED) == int(
        ((t > 60.0) & (t < KILL_AT_S)).sum()
    )
    after_kill = (t >= KILL_AT_S) & (t < RESTART_AT_S)
    loiter_t = t[after_kill & (mode == LOITER)]
    assert loiter_t.size > 0
    # the last setpoint left just before the kill; 20 Hz samples add up to 0.05 s
    assert loiter_t[0] - KILL_AT_S <= 1.0 + 0.2 + 0.1
    rejoined = (t > RESTART_AT_S) & (mode == GUIDED)
    assert rejoined.any()
    err = slot_errors(tracks, run.sc.formation)[2]
    assert err[t > 190.0].max() < 5.0  # back in its slot before the end
    events = {(e["kind"], e["uav"]) for e in run.report["events"]}  # type: ignore[attr-defined]
    assert ("converged", 2) in events
    assert ("kill_companion", 2) in events and ("start_companion", 2) in events


def test_the_leader_notices_the_lost_follower_from_its_event_log(run: SitlRun) -> None:
    """The leader's companion logs UAV 2 lost within the state timeout + 0.1 s of the kill
    (its Zenoh link drops at once, or its states stop for 0.5 s), and alive again after the
    restart; the restarted companion logs its own place behind the leader."""
    events = run.report["events"]  # type: ignore[attr-defined]

    def seen(kind: str, uav: int, about: str, after: float) -> list[float]:
        return [
            e["t_s"]
            for e in events
            if e["kind"] == kind and e["uav"] == uav and about in e["detail"] and e["t_s"] > after
        ]

    lost = seen("peer_lost", 1, "UAV 2 (", KILL_AT_S - 1.0)
    assert lost and 0.0 <= lost[0] - KILL_AT_S <= 0.5 + 0.1, lost
    assert seen("peer_alive", 1, "UAV 2 (", RESTART_AT_S)
    placed = seen("reassigned", 2, "follower, frontal 1, leader 1", RESTART_AT_S)
    assert placed and placed[0] - RESTART_AT_S < 30.0  # its start-up, at speed-up 3


def test_the_setpoint_instrument_sees_the_outage(run: SitlRun) -> None:
    """As its autopilot received them: nothing from the kill until the restarted companion's
    first setpoint (its start-up and a START-free rejoin take a few simulated seconds)."""
    veh = {v["id"]: v for v in run.report["vehicles"]}  # type: ignore[attr-defined]
    v = veh[2]
    assert RESTART_AT_S - KILL_AT_S <= v["setpoint_gap_max_s"] <= RESTART_AT_S - KILL_AT_S + 15.0
    assert v["setpoint_rate_min_1s_hz"] == 0.0
    # 50 Hz due for every period of the gap, less the 1.5 periods of slack
    assert v["setpoint_deadline_misses"] >= math.ceil(v["setpoint_gap_max_s"] * 50.0 - 1.5)
    assert 40.0 <= v["setpoint_rate_hz"] < 50.0 * (1.0 - 15.0 / 200.0) + 1.0
