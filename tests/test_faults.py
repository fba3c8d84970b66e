"""Injected faults: their command-line and scenario-file forms, refused with the reason when
wrong, and a lost vehicle in the metrics (`Tracks.alive`): no obstacle once lost, cases worked
by hand, including the ones where the instrument must fire."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from test_metrics import _pass, make_tracks, two_uav_formation

from sim_autopilot.swarm.cli import main
from sim_autopilot.swarm.faults import Fault, FaultError, check_faults, parse_fault_arg
from sim_autopilot.swarm.metrics import build_report, separation_summary
from sim_autopilot.swarm.scenario import ScenarioError, load_scenario
from swarm_companion.formation import Formation, Slot

SCENARIOS = Path(__file__).resolve().parent.parent / "mission_files" / "scenarios"


# --------------------------------------------------------------------------- forms


def test_command_line_faults_parse_to_what_they_say() -> None:
    assert parse_fault_arg("--kill", "kill", "3@40") == Fault(40.0, "kill", 3)
    assert parse_fault_arg("--kill-companion", "kill_companion", " 2 @ 12.5 ") == Fault(
        12.5, "kill_companion", 2
    )
    freeze = parse_fault_arg("--freeze", "freeze", "2@30:10")
    assert freeze == Fault(30.0, "freeze", 2, 10.0)
    assert freeze.actions() == [(30.0, "freeze", 2), (40.0, "thaw", 2)]
    cut = parse_fault_arg("--partition", "partition", "4@60:10")
    assert cut.actions() == [(60.0, "partition", 4), (70.0, "heal", 4)]
    restart = parse_fault_arg("--restart-companion", "restart_companion", "4@70")
    assert restart.actions() == [(70.0, "start_companion", 4)]


@pytest.mark.parametrize(
    ("flag", "kind", "text", "message"),
    [
        ("--kill", "kill", "3", "--kill: expected UAV@T (e.g. 3@40), got '3'"),
        ("--kill", "kill", "x@40", "--kill: expected UAV@T"),
        ("--kill", "kill", "3@soon", "--kill: expected UAV@T with numbers, got '3@soon'"),
        ("--kill", "kill", "3@40:5", "a duration is for --freeze and --partition"),
        ("--kill", "kill", "0@40", "--kill: uav must be a UAV id 1..250, got 0"),
        ("--kill", "kill", "3@-1", "--kill: at_s must be a number of seconds >= 0, got -1.0"),
        ("--kill", "kill", "3@nan", "--kill: at_s must be a number of seconds >= 0, got nan"),
        ("--freeze", "freeze", "2@30", "--freeze: a freeze needs duration_s"),
        ("--freeze", "freeze", "2@30:0", "--freeze: duration_s must be positive, got 0.0"),
    ],
)
def test_bad_command_line_faults_are_refused_naming_the_flag(
    flag: str, kind: str, text: str, message: str
) -> None:
    with pytest.raises(FaultError) as e:
        parse_fault_arg(flag, kind, text)
    assert message in str(e.value)


def test_faults_are_put_in_time_order_and_checked_against_the_run() -> None:
    kill, frz = Fault(40.0, "kill", 3), Fault(10.0, "freeze", 2, 5.0)
    assert check_faults("w", [kill, frz], (1, 2, 3), 60.0) == (frz, kill)
    with pytest.raises(FaultError, match=r"w: kill of UAV 9: no such UAV \(ids \[1, 2, 3\]\)"):
        check_faults("w", [Fault(1.0, "kill", 9)], (1, 2, 3))
    with pytest.raises(FaultError, match=r"kill of UAV 3 at 60 s: after the run's end \(60 s\)"):
        check_faults("w", [Fault(60.0, "kill", 3)], (1, 2, 3), 60.0)
    with pytest.raises(FaultError, match="freeze of UAV 3 at 50 s: it was killed at 40 s"):
        check_faults("w", [kill, Fault(50.0, "freeze", 3, 1.0)], (1, 2, 3))


def _scenario_with(tmp_path: Path, faults: str) -> Path:
    text = (SCENARIOS / "v2_formed.toml").read_text()
    text = text.replace('mission = "../missions/', f'mission = "{SCENARIOS.parent}/missions/')
    p = tmp_path / "faulty.toml"
    p.write_text(text + "\n" + faults)
    return p


def test_a_scenario_file_carries_its_faults(tmp_path: Path) -> None:
    p = _scenario_with(
        tmp_path,
        '[[fault]]\nkind = "freeze"\nuav = 2\nat_s = 20\nduration_s = 3.5\n'
        '[[fault]]\nkind = "kill"\nuav = 1\nat_s = 10\n',
    )
    sc = load_scenario(p)
    assert sc.faults == (Fault(10.0, "kill", 1), Fault(20.0, "freeze", 2, 3.5))
    assert load_scenario(SCENARIOS / "v2_formed.toml").faults == ()


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ('kind = "explode"\nuav = 2\nat_s = 1', "fault #1: kind must be one of kill, "),
        ('kind = "kill"\nuav = 2\nat_s = 1\nwhen = 3', "fault #1: unknown key 'when'"),
        ('kind = "kill"\nuav = 2', "fault #1: at_s is missing"),
        ('kind = "kill"\nuav = 7\nat_s = 1', "kill of UAV 7: no such UAV (ids [1, 2])"),
        ('kind = "kill"\nuav = 2\nat_s = 61', "after the run's end (60 s)"),
        ('kind = "kill"\nuav = 2\nat_s = 1\nduration_s = 2', "for a freeze or a partition, not"),
    ],
)
def test_bad_fault_tables_are_refused_naming_file_and_entry(
    tmp_path: Path, table: str, message: str
) -> None:
    p = _scenario_with(tmp_path, "[[fault]]\n" + table + "\n")
    with pytest.raises(ScenarioError) as e:
        load_scenario(p)
    assert str(e.value).startswith(str(p)) and message in str(e.value)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--kill", "9@10"], "swarm-sim sitl: error: swarm-sim sitl: kill of UAV 9: no such UAV"),
        (["--freeze", "2@10"], "--freeze: a freeze needs duration_s"),
        (["--duration-s", "30", "--kill", "2@30"], "after the run's end (30 s)"),
    ],
)
def test_swarm_sim_sitl_refuses_bad_faults_before_starting_anything(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as e:
        main(["sitl", str(SCENARIOS / "v2_formed.toml"), *argv])
    assert e.value.code == 2
    assert message in capsys.readouterr().err


# --------------------------------------------------------------------------- a lost vehicle


def _lost_from(tracks_t: np.ndarray, n: int, who: int, t_lost: float) -> np.ndarray:
    alive = np.ones((n, len(tracks_t)), dtype=bool)
    alive[who] = tracks_t < t_lost
    return alive


def test_a_vehicle_lost_before_the_pass_is_no_collision() -> None:
    t = np.arange(11.0)
    alive_pass = _pass(t, 2.0, 5.0)  # 2 m apart at t = 5 s: a collision while both fly
    s = separation_summary(alive_pass, None)
    assert (s["collisions"], s["near_misses"]) == (1, 1)
    # vehicle 2 lost at t = 3 s: its last state is held in the arrays, but only the intervals
    # [0, 1], [1, 2] count (both alive at both ends); at t = 2 s they are
    # |(2, -20·3)| = sqrt(4 + 3600) m apart, the least over those intervals
    lost = dataclasses.replace(alive_pass, alive=_lost_from(t, 2, 1, 3.0))
    s = separation_summary(lost, None)
    assert (s["collisions"], s["near_misses"], s["episodes"]) == (0, 0, [])
    assert s["min_separation_m"] == pytest.approx(math.sqrt(3604.0), abs=1e-9)
    assert s["closest"] == {"uav": 1, "other": 2, "t_s": pytest.approx(2.0, abs=1e-12)}
    assert lost.lost_at_s() == {2: 3.0}


def test_a_vehicle_lost_after_the_pass_still_collided() -> None:
    t = np.arange(11.0)
    late = dataclasses.replace(_pass(t, 2.0, 5.0), alive=_lost_from(t, 2, 1, 8.0))
    s = separation_summary(late, None)
    assert (s["collisions"], s["near_misses"]) == (1, 1)
    assert s["min_separation_m"] == pytest.approx(2.0, abs=1e-12)


def test_a_pair_with_no_interval_alive_has_no_separation() -> None:
    t = np.arange(5.0)
    gone = dataclasses.replace(_pass(t, 2.0, 2.0), alive=_lost_from(t, 2, 1, 0.5))
    s = separation_summary(gone, None)
    assert s["min_separation_m"] is None and s["closest"] is None and s["collisions"] == 0


def test_the_formation_figures_stop_at_the_first_loss() -> None:
    # a follower exactly in its slot, 30 m back and 30 m left (north), of a leader flying east
    # at 20 m/s for 40 s; the leader is lost at 25 s and its last state held, so the follower,
    # flying on, is 20 m/s·(t − 24.9 s) beyond the held leader's slot: the figures, of the V as
    # planned, are measured only up to 25 s (0 m from the slot), separation over the whole run
    # among the vehicles alive
    t = np.round(np.arange(0.0, 40.0 + 1e-9, 0.1), 10)
    east = 20.0 * t
    lead = np.stack([np.zeros_like(t), east, np.zeros_like(t)], axis=-1)
    fol = np.stack([np.full_like(t, 30.0), east - 30.0, np.zeros_like(t)], axis=-1)
    held = lead.copy()
    k = int(np.searchsorted(t, 25.0))
    held[k:] = lead[k - 1]
    tracks = make_tracks(t, {1: held, 2: fol}, yaw={1: math.pi / 2, 2: math.pi / 2})
    form = two_uav_formation((-30.0, -30.0, 0.0))  # x forward, y right: back and left
    kw = {"scenario": "t", "mode": "test", "seed": 0, "wall_time_s": 1.0, "top_speed_mps": 30.0}
    # without the mask, the held point is an obstacle the follower passes 30 m to its side,
    # and its slot error grows to 20 m/s x 15.1 s = 302 m: the V would not have converged
    blind = build_report(tracks, form, **kw)  # type: ignore[arg-type]
    assert blind["min_separation_m"] == pytest.approx(30.0, abs=1e-9)
    assert blind["formation"]["converged"] is False
    lost = dataclasses.replace(tracks, alive=_lost_from(t, 2, 0, 25.0))
    rep = build_report(lost, form, **kw)  # type: ignore[arg-type]
    v = {e["id"]: e for e in rep["vehicles"]}
    assert v[1]["lost_at_s"] == pytest.approx(25.0) and v[2]["lost_at_s"] is None
    assert rep["formation"]["converged"] is True
    assert rep["formation"]["convergence_time_s"] == pytest.approx(0.0)
    assert rep["formation"]["slot_error_max_m"] == pytest.approx(0.0, abs=1e-9)
    assert rep["sim_time_s"] == pytest.approx(40.0)
    # alive, the pair was never closer than the slot: |(30, 30)| = 42.43 m
    assert rep["min_separation_m"] == pytest.approx(math.hypot(30.0, 30.0), abs=1e-9)
    assert rep["collisions"] == 0


def test_the_survivors_v_is_judged_as_the_companions_replan_it() -> None:
    # leader 1 east at 20 m/s, UAV 2 in its slot 30 m back and 30 m left, UAV 3 30 m back and
    # 30 m right; the leader is lost at 10 s. The companions re-plan: UAV 2 leads, UAV 3
    # follows it 60 m to its right (the difference of their places in the old leader's frame)
    t = np.round(np.arange(0.0, 60.0 + 1e-9, 0.1), 10)
    east = 20.0 * t
    z = np.zeros_like(t)
    lead = np.stack([z, east, z], axis=-1)
    k = int(np.searchsorted(t, 10.0))
    lead[k:] = lead[k - 1]  # held after the loss
    left = np.stack([z + 30.0, east - 30.0, z], axis=-1)
    right = np.stack([z - 30.0, east - 30.0, z], axis=-1)
    drift = right.copy()
    drift[:, 0] -= np.where(t >= 40.0, 5.0, 0.0)  # 5 m further right (south) from 40 s on
    form = Formation(
        "t", (1, 2, 3), {2: Slot(2, 1, (-30.0, -30.0, 0.0)), 3: Slot(3, 1, (-30.0, 30.0, 0.0))}
    )
    yaw = {u: math.pi / 2 for u in (1, 2, 3)}
    kw = {"scenario": "t", "mode": "test", "seed": 0, "wall_time_s": 1.0, "top_speed_mps": 30.0}
    for pos3, want in ((right, 0.0), (drift, 5.0)):
        tracks = make_tracks(t, {1: lead, 2: left, 3: pos3}, yaw=yaw)
        tracks = dataclasses.replace(tracks, alive=_lost_from(t, 3, 0, 10.0))
        rep = build_report(tracks, form, **kw)  # type: ignore[arg-type]
        r = rep["replanned"]
        assert (r["from_s"], r["leader_id"], r["frontal_ids"]) == (40.0, 2, {"3": 2})
        assert r["duration_s"] == pytest.approx(20.0)
        assert r["slot_error_rms_m"] == pytest.approx(want, abs=1e-9)
        assert r["slot_error_max_m"] == pytest.approx(want, abs=1e-9)
    no_loss = build_report(make_tracks(t, {1: lead, 2: left, 3: right}, yaw=yaw), form, **kw)  # type: ignore[arg-type]
    assert no_loss["replanned"] is None


def test_a_follower_promoted_for_good_is_judged_on_its_stream_until_then() -> None:
    # setpoints at 50 Hz from 0 to 20 s, when the follower took the lead for good; the run
    # goes on to 40 s. Judged to 40 s its stream has a 20 s gap; to 20 s none.
    t = np.round(np.arange(0.0, 40.0 + 1e-9, 0.1), 10)
    z = np.zeros_like(t)
    tracks = make_tracks(
        t, {1: np.stack([z, 20.0 * t, z], -1), 2: np.stack([z + 30.0, 20.0 * t - 30.0, z], -1)}
    )
    arrivals = {2: np.arange(0.0, 20.0, 0.02)}
    kw = {"scenario": "t", "mode": "test", "seed": 0, "wall_time_s": 1.0, "top_speed_mps": 30.0}
    form = two_uav_formation((-30.0, -30.0, 0.0))
    whole = build_report(tracks, form, setpoint_arrivals_s=arrivals, **kw)  # type: ignore[arg-type]
    until = build_report(
        tracks,
        form,
        setpoint_arrivals_s=arrivals,
        guided_until_s={2: 20.0},
        **kw,  # type: ignore[arg-type]
    )
    v_whole, v_until = whole["vehicles"][1], until["vehicles"][1]
    assert v_whole["setpoint_gap_max_s"] == pytest.approx(20.02, abs=1e-6)
    assert v_until["setpoint_gap_max_s"] == pytest.approx(0.02, abs=1e-6)
    assert v_until["setpoint_rate_hz"] == pytest.approx(50.0, abs=1e-6)
    assert v_whole["setpoint_rate_hz"] == pytest.approx(25.0, abs=1e-6)


def test_a_follower_made_leader_as_it_heard_no_one_is_not_promoted() -> None:
    from sim_autopilot.swarm.sitl import promoted_at

    events = [
        {"t_s": 10.48, "kind": "reassigned", "uav": 2, "detail": "leader, frontal None, leader 2"},
        {"t_s": 10.48, "kind": "isolated", "uav": 2, "detail": "dead-reckoning UAV 1"},
        {"t_s": 40.0, "kind": "reassigned", "uav": 3, "detail": "leader, frontal None, leader 3"},
        {"t_s": 12.0, "kind": "reassigned", "uav": 4, "detail": "leader, frontal None, leader 4"},
        {"t_s": 12.5, "kind": "isolated", "uav": 4, "detail": "dead-reckoning UAV 2"},
    ]
    # UAV 3 took the lead at 40 s; UAV 4's isolation came 0.5 s after its promotion: promoted
    assert promoted_at(events) == {3: 40.0, 4: 12.0}
