"""The run report measured while the runs fly (`online.OnlineMetrics`), against worked
answers and against `metrics.build_report` on the same samples, field for field.

The hand cases use times that are multiples of 1/4 s, exact in binary floating point.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_metrics import ECHELON, P64, _arrivals, _flight, make_tracks, two_uav_formation

from sim_autopilot.swarm.batch import BatchOptions, BatchRun
from sim_autopilot.swarm.engine import environment, report_radii
from sim_autopilot.swarm.metrics import (
    build_report,
    frontal_in_camera,
    frontal_out_of_view,
    hold_figures,
    setpoint_stats,
    slot_errors,
)
from sim_autopilot.swarm.online import HIST_BINS, OnlineMetrics, RunPlan, Window, report_from_tracks
from sim_autopilot.swarm.scenario import load_scenario, top_speed_mps
from swarm_companion.formation import Formation, Slot

SCENARIOS = Path(__file__).resolve().parents[1] / "mission_files" / "scenarios"
P95_WIDTH = 5.0 / HIST_BINS  # the p95's resolution at the default 5 m radius


def assert_same_report(a: Any, b: Any, path: str = "report", p95_m: float = P95_WIDTH) -> None:
    """``a`` and ``b`` have the same keys and values: floats within 1e-9 (the p95 within
    ``p95_m``), everything else equal."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), (path, set(a) ^ set(b))
        for k in a:
            assert_same_report(a[k], b[k], f"{path}.{k}", p95_m)
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), (path, a, b)
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same_report(x, y, f"{path}[{i}]", p95_m)
    elif isinstance(a, float) and isinstance(b, float):
        tol = p95_m if path.endswith("slot_error_p95_m") else 1e-9
        assert b == pytest.approx(a, abs=tol, rel=1e-9), path
    else:
        assert a == b, (path, a, b)


_KW: dict[str, Any] = {
    "scenario": "echelon3",
    "mode": "unit",
    "seed": 7,
    "wall_time_s": 10.0,
    "guidance": {"law": "pure_pursuit"},
    "per_vehicle": {2: {"companion_setpoints_sent": 1234}},
    "events": [{"t_s": 5.0, "kind": "kill_companion", "uav": 3, "detail": ""}],
}


@pytest.mark.parametrize("hold_s", [10.0, 15.0])
def test_the_echelon_flight_gives_build_reports_report(hold_s: float) -> None:
    """`test_metrics`'s 3-UAV echelon (every figure of it worked by hand there): converged at
    8 s with a 10 s hold, never with 15 s; a collision and a near miss in the gathering; UAV 3's
    setpoints stop for 2 s in LOITER."""
    args = {
        "top_speed_mps": 36.0,
        "setpoint_arrivals_s": _arrivals(),
        "setpoint_period_s": P64,
        "converge_hold_s": hold_s,
    }
    mine, _ = report_from_tracks(_flight(), ECHELON, **args, **_KW)
    assert_same_report(build_report(_flight(), ECHELON, **args, **_KW), mine)
    # and the hand-worked values themselves (test_metrics.test_report_of_a_converging_flight)
    f = mine["formation"]
    if hold_s == 10.0:
        assert (f["convergence_time_s"], mine["gathering"]["collisions"]) == (8.0, 1)
        assert f["slot_error_rms_m"] == pytest.approx(0.5, abs=1e-12)
        assert 0.0 <= f["slot_error_p95_m"] <= P95_WIDTH  # 96 zeros and two 3.5 m: 0
        v3 = mine["vehicles"][2]
        assert (v3["setpoints_received"], v3["setpoint_deadline_misses"]) == (1153, 128)
        assert (v3["setpoint_rate_min_1s_hz"], v3["setpoint_gap_max_s"]) == (0.0, 129.0 / 64.0)
        assert v3["failsafes"] == 1
    else:
        assert (f["converged"], mine["holding"]["min_separation_m"]) == (False, None)


def _leave_and_return() -> Any:
    """Leader 1 north at 20 m/s, follower 2 at slot (-30, 0, 0); samples every 0.25 s, 0..20 s.
    2's error is 1 m (behind its slot) to 4.75 s, 8 m at 5 .. 5.75 s, 2 m from 6 s on."""
    t = np.arange(0, 81) * 0.25
    lead = np.stack([20.0 * t, np.zeros_like(t), np.full_like(t, -100.0)], axis=-1)
    err = np.where(t < 5.0, 1.0, np.where(t < 6.0, 8.0, 2.0))
    two = lead + np.stack([-30.0 - err, np.zeros_like(t), np.zeros_like(t)], axis=-1)
    return make_tracks(t, {1: lead, 2: two})


def test_a_follower_that_leaves_its_radius_starts_its_sums_again() -> None:
    # converged at 6 s (the last 8 m sample is 5.75 s; 6 .. 20 s is 14 s >= 10 s); from 6 s
    # on every error is 2 m: rms 2, max 2; the first stretch (1 m) counts nowhere
    rep, _ = report_from_tracks(
        _leave_and_return(), two_uav_formation((-30.0, 0.0, 0.0)), top_speed_mps=36.0, **_KW_2
    )
    v2 = rep["vehicles"][1]
    assert v2["convergence_time_s"] == 6.0
    assert (v2["slot_error_rms_m"], v2["slot_error_max_m"]) == (2.0, 2.0)
    assert v2["initial_slot_distance_m"] == 1.0
    f = rep["formation"]
    assert (f["convergence_time_s"], f["slot_error_rms_m"], f["slot_error_max_m"]) == (
        6.0,
        2.0,
        2.0,
    )
    assert f["slot_error_p95_m"] == pytest.approx(2.0, abs=P95_WIDTH)
    # the pair: 31 m apart until 5 s, 38 m, then 32 m; gathering is 0 .. 6 s, holding after
    assert rep["gathering"]["min_separation_m"] == pytest.approx(31.0, abs=1e-12)
    assert rep["holding"]["min_separation_m"] == pytest.approx(32.0, abs=1e-12)
    assert (rep["gathering"]["duration_s"], rep["holding"]["duration_s"]) == (6.0, 14.0)


_KW_2: dict[str, Any] = {"scenario": "x", "mode": "unit", "seed": 0, "wall_time_s": 1.0}


def _thrown_out() -> Any:
    """Leader 1 north at 20 m/s; 2 follows 1 and 3 follows 2, each 30 m behind (offset
    (-30, 0, 0)); samples every 0.25 s, 0 .. 20 s. 2's slot error: 50 m to 1.75 s, exactly 5 m
    (the radius) at 2 .. 4.75 s, 120 m at 5 .. 7.75 s (thrown out), 1 m from 8 s. 3 sits 6 m
    behind its slot throughout (its slot moves with 2)."""
    t = np.arange(0, 81) * 0.25
    lead = np.stack([20.0 * t, np.zeros_like(t), np.full_like(t, -100.0)], axis=-1)
    err = np.select([t < 2.0, t < 5.0, t < 8.0], [50.0, 5.0, 120.0], 1.0)
    two = lead + np.stack([-30.0 - err, np.zeros_like(t), np.zeros_like(t)], axis=-1)
    three = two + np.array([-36.0, 0.0, 0.0])
    return make_tracks(t, {1: lead, 2: two, 3: three})


THROWN = Formation(
    "c", (1, 2, 3), {2: Slot(2, 1, (-30.0, 0.0, 0.0)), 3: Slot(3, 2, (-30.0, 0.0, 0.0))}
)


@pytest.mark.parametrize("engine", ["tracks", "online"])
def test_how_far_a_follower_is_thrown_once_it_had_its_slot(engine: str) -> None:
    """2 first reaches its slot at 2 s (an error of exactly the 5 m radius counts), is thrown
    120 m from it at 5 s, and converges at 8 s: reached 2 s, max since 120 m (its max after
    convergence is 1 m). 3, always 6 m off, never reaches its slot: None, None. The
    formation's figure is the largest of those that reached: 120 m."""
    args: dict[str, Any] = {"top_speed_mps": 36.0, **_KW_2}
    if engine == "tracks":
        rep = build_report(_thrown_out(), THROWN, **args)
    else:
        rep, _ = report_from_tracks(_thrown_out(), THROWN, **args)
    v1, v2, v3 = rep["vehicles"]
    assert (v1["reached_slot_s"], v1["slot_error_max_since_reached_m"]) == (None, None)
    assert (v2["reached_slot_s"], v2["slot_error_max_since_reached_m"]) == (2.0, 120.0)
    assert (v2["convergence_time_s"], v2["slot_error_max_m"]) == (8.0, 1.0)
    assert (v3["reached_slot_s"], v3["slot_error_max_since_reached_m"]) == (None, None)
    assert rep["formation"]["slot_error_max_since_reached_m"] == 120.0
    # a 4.9 m radius: 2 first within it at 8 s, and never more than 1 m off since
    rep = build_report(_thrown_out(), THROWN, converge_radius_m=4.9, **args)
    assert (
        rep["vehicles"][1]["reached_slot_s"],
        rep["formation"]["slot_error_max_since_reached_m"],
    ) == (8.0, 1.0)
    # no follower ever within 0.5 m: the formation has no such figure
    rep = build_report(_thrown_out(), THROWN, converge_radius_m=0.5, **args)
    assert rep["formation"]["slot_error_max_since_reached_m"] is None


def _breaking() -> Any:
    """Leader 1 north at 20 m/s, follower 2 at slot (-30, 0, 0); samples every 0.25 s,
    0 .. 60 s. 2's error is 1 m except 8 m at 12 .. 12.75 s, 20 .. 20.75 s and 40 .. 40.75 s:
    within the 5 m radius from 0 to 11.75 s (11.75 s long), 13 to 19.75 s (6.75 s), 21 to
    39.75 s (18.75 s) and 41 to 60 s (19 s)."""
    t = np.arange(0, 241) * 0.25
    lead = np.stack([20.0 * t, np.zeros_like(t), np.full_like(t, -100.0)], axis=-1)
    out = ((t >= 12) & (t < 13)) | ((t >= 20) & (t < 21)) | ((t >= 40) & (t < 41))
    err = np.where(out, 8.0, 1.0)
    two = lead + np.stack([-30.0 - err, np.zeros_like(t), np.zeros_like(t)], axis=-1)
    return make_tracks(t, {1: lead, 2: two})


@pytest.mark.parametrize("engine", ["tracks", "online"])
@pytest.mark.parametrize(
    ("hold_s", "first", "held", "breaks"),
    [
        # 10 s: the 11.75 s and 18.75 s stretches are holds that broke, 6.75 s is too short,
        # the last 19 s is the converged hold (no break): 11.75 + 18.75 + 19 = 49.5 s
        (10.0, 0.0, 49.5, 2),
        # 11.75 s exactly still holds (first to last sample)
        (11.75, 0.0, 49.5, 2),
        # 12 s: the first stretch is too short; 18.75 + 19 = 37.75 s, one break, from 21 s
        (12.0, 21.0, 37.75, 1),
        # 19 s: only the last stretch; it never broke
        (19.0, 41.0, 19.0, 0),
        # 20 s: no stretch that long; never converged either
        (20.0, None, 0.0, 0),
    ],
)
def test_how_often_the_formed_v_breaks(
    engine: str, hold_s: float, first: float | None, held: float, breaks: int
) -> None:
    args: dict[str, Any] = {"top_speed_mps": 36.0, "converge_hold_s": hold_s, **_KW_2}
    form = two_uav_formation((-30.0, 0.0, 0.0))
    if engine == "tracks":
        rep = build_report(_breaking(), form, **args)
    else:
        rep, _ = report_from_tracks(_breaking(), form, **args)
    f = rep["formation"]
    assert (f["first_held_s"], f["breaks"]) == (first, breaks)
    assert f["held_s"] == pytest.approx(held, abs=1e-9)
    assert f["convergence_time_s"] == (41.0 if hold_s <= 19.0 else None)


def test_hold_figures_refuse_mismatched_lengths() -> None:
    with pytest.raises(ValueError, match="3 times but 2 flags"):
        hold_figures(np.zeros(3), np.ones(2, dtype=bool), 10.0)
    # no sample inside: no hold
    assert hold_figures(np.arange(5.0), np.zeros(5, dtype=bool), 1.0) == (None, 0.0, 0)


def test_the_p95_of_evenly_spread_errors_is_read_from_the_histogram() -> None:
    """Follower 2's error grows from 0 to 4 m in 101 samples (0.04 m apart, t = 0 .. 25 s):
    always within 5 m, so converged at 0 with all 101 errors after it. numpy's 95th
    percentile of 0, 0.04, .., 4 is the 95th value: 3.8 m; rms sqrt(sum (0.04 k)^2 / 101) =
    0.04 sqrt(100·101·201 / 6 / 101) = 2.3151 m."""
    t = np.arange(0, 101) * 0.25
    lead = np.stack([20.0 * t, np.zeros_like(t), np.full_like(t, -100.0)], axis=-1)
    err = 0.04 * np.arange(101)
    two = lead + np.stack([-30.0 - err, np.zeros_like(t), np.zeros_like(t)], axis=-1)
    rep, _ = report_from_tracks(
        make_tracks(t, {1: lead, 2: two}),
        two_uav_formation((-30.0, 0.0, 0.0)),
        top_speed_mps=36.0,
        **_KW_2,
    )
    f = rep["formation"]
    assert f["convergence_time_s"] == 0.0
    assert f["slot_error_p95_m"] == pytest.approx(3.8, abs=P95_WIDTH)
    assert f["slot_error_rms_m"] == pytest.approx(0.04 * math.sqrt(100 * 201 / 6), abs=1e-9)
    assert f["slot_error_max_m"] == pytest.approx(4.0, abs=1e-9)


def test_an_episode_open_at_the_end_is_counted() -> None:
    """B closes on A at 1 m/s from 12 m: below 10 m from 2 s, below 3 m from 9 s, 1 m at the
    last sample (11 s): one near miss and one collision, both still open at the end."""
    t = np.arange(0, 45) * 0.25
    a = np.zeros((len(t), 3))
    b = np.stack([12.0 - t, np.zeros_like(t), np.zeros_like(t)], axis=-1)
    tracks = make_tracks(t, {1: a, 2: b})
    rep, _ = report_from_tracks(tracks, two_uav_formation(), top_speed_mps=36.0, **_KW_2)
    assert (rep["collisions"], rep["near_misses"]) == (1, 1)
    assert rep["min_separation_m"] == pytest.approx(1.0, abs=1e-12)
    starts = {e["kind"]: e["t_s"] for e in rep["events"]}
    assert starts == {"near_miss": pytest.approx(2.0), "collision": pytest.approx(9.0)}


def test_the_window_figures_of_a_frontal_uav_seen_from_the_nose() -> None:
    """Follower 2 at the origin, level, nose north; its frontal UAV 1 at (30, 30), (30, -30),
    (-5, 30), (30, 10) m: azimuths 45, -45, 99.46, 18.43 degrees. With a 120 x 70 camera one
    sample in four is out of view (99.46 > 60); from t = 0.25 s on, one in three. Azimuth SD
    of the last three: numpy.std of (-45, 99.4623, 18.4349) degrees."""
    t = np.arange(4) * 0.25
    frontal = np.array(
        [[30.0, 30.0, 0.0], [30.0, -30.0, 0.0], [-5.0, 30.0, 0.0], [30.0, 10.0, 0.0]]
    )
    tracks = make_tracks(t, {1: frontal, 2: np.zeros((4, 3))}, roll={}, pitch={})
    formation = Formation("w", (1, 2), {2: Slot(2, 1, (-30.0, 0.0, 0.0))})
    for from_s, share, az in (
        (0.0, 0.25, [45.0, -45.0, 99.4623, 18.4349]),
        (0.25, 1 / 3, [-45.0, 99.4623, 18.4349]),
    ):
        _, om = report_from_tracks(
            tracks, formation, top_speed_mps=36.0, window=Window(from_s, 120.0, 70.0), **_KW_2
        )
        (w,) = om.window_figures(0).values()
        assert w["samples"] == len(az)
        assert w["out_of_view_share"] == pytest.approx(share)
        assert math.degrees(w["frontal_azimuth_sd_rad"]) == pytest.approx(np.std(az), abs=1e-3)


def test_bad_settings_and_samples_are_refused_naming_them() -> None:
    plan = RunPlan(two_uav_formation(), (0, 1), (1, 2), ECHELON.guidance.slot_frame, 36.0)
    with pytest.raises(ValueError, match="converge_radius_m"):
        OnlineMetrics([plan], 2, converge_radius_m=0.0)
    with pytest.raises(ValueError, match="fov_h_deg"):
        OnlineMetrics([plan], 2, window=Window(0.0, 0.0, 70.0))
    with pytest.raises(ValueError, match="UAV 1 is not among"):
        OnlineMetrics([dataclasses.replace(plan, rows=(0,), ids=(2,))], 2)
    om = OnlineMetrics([plan], 2)
    z = np.zeros((2, 3))
    om.update(0.0, z, z, z, np.zeros(2, dtype=np.int64))
    with pytest.raises(ValueError, match="does not increase"):
        om.update(0.0, z, z, z, np.zeros(2, dtype=np.int64))


def test_a_batch_reports_what_build_report_finds_in_its_tracks() -> None:
    """Two 5-UAV runs of 240 s in light turbulence, gathering from Table 4 (one tracking the
    frontal UAV, one the leader; radii of 39 and 43 m about the V's 42.4 m spacing, so that
    episodes occur in both phases): each
    batch report, measured online, against `build_report` of the same run's tracks kept at
    every cycle, field for field. The setpoint streams, not kept, are `setpoint_stats` of what
    a lossless run sends: one setpoint per cycle from the first GUIDED sample to the end."""
    base = load_scenario(SCENARIOS / "v5_straight_east_light.toml")
    leader = dataclasses.replace(base, formation=base.formation.to_leader_tracking(), seed=3)
    opts = BatchOptions(duration_s=240.0, track_hz=50.0, collision_radius_m=39.0, near_miss_m=43.0)
    run = BatchRun([base, leader], opts, window=Window(100.0, 60.0, 40.0))
    reports = run.run()
    phases: set[str] = set()
    converged = 0
    for sc, mine, tracks in zip([base, leader], reports, run.tracks, strict=True):
        spec = sc.formation.guidance
        theirs = build_report(
            tracks,
            sc.formation,
            scenario=sc.name,
            mode="batch",
            seed=sc.seed,
            wall_time_s=mine["wall_time_s"],
            top_speed_mps=top_speed_mps(sc),
            slot_frame=spec.slot_frame,
            guidance=spec.describe(),
            per_vehicle={v["id"]: {"guidance": v["guidance"]} for v in mine["vehicles"]},
            **report_radii(opts),
        )
        theirs["realtime_factor"] = mine["realtime_factor"]  # of the unrounded wall time
        theirs["environment"] = environment(sc)
        theirs["transport"] = mine["transport"]
        assert mine["guard"] == {"enabled": False, "yields": 0, "yield_s": 0.0}
        theirs["guard"] = mine["guard"]  # the engine's own count, not the tracks'
        for v, w in zip(mine["vehicles"], theirs["vehicles"], strict=True):
            if v["role"] != "follower":
                continue
            g0 = v["guided_from_s"]
            cycles = np.arange(12001) * 0.02  # the cycle times, as the batch counts them
            want = setpoint_stats(cycles[round(g0 * 50) :], g0, 240.0, 0.02)
            assert v["setpoints_received"] == round((240.0 - g0) * 50) + 1
            assert {k: v[k] for k in _STREAM} == pytest.approx(want, abs=1e-9)
            w.update({k: v[k] for k in _STREAM})  # build_report had no arrivals
        assert_same_report(theirs, mine)
        # the window (the noise study's figures) against `metrics` on the tracks from 100 s
        since = tracks.since(100.0)
        errors = slot_errors(since, sc.formation, spec.slot_frame)
        hidden = frontal_out_of_view(since, sc.formation, 60.0, 40.0)
        seen = frontal_in_camera(since, sc.formation)
        for fid, w in run.window_figures[1 if sc is leader else 0].items():
            assert w["samples"] == len(since.t_s) == 7001
            assert w["slot_error_rms_m"] == pytest.approx(np.sqrt(np.mean(errors[fid] ** 2)))
            assert w["slot_error_max_m"] == pytest.approx(errors[fid].max())
            assert w["out_of_view_share"] == pytest.approx(np.mean(hidden[fid]))
            assert w["frontal_azimuth_sd_rad"] == pytest.approx(np.std(seen[fid][0]))
        phases |= {p for p in ("gathering", "holding") if mine[p]["near_misses"]}
        phases |= {p for p in ("gathering", "holding") if mine[p]["collisions"]}
        converged += mine["formation"]["converged"]
    # the comparison saw episodes in both phases, and converged runs
    assert phases == {"gathering", "holding"} and converged == 2


_STREAM = (
    "setpoints_received",
    "setpoint_rate_hz",
    "setpoint_rate_min_1s_hz",
    "setpoint_gap_max_s",
    "setpoint_deadline_misses",
)
