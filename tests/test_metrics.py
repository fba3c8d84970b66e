"""The run report's metrics on synthetic tracks whose answers are worked out by hand.

Every expected number carries its hand calculation in a comment. Times are multiples of 1/4 s or
1/64 s, so they are exact in binary floating point and the counts are exact.
"""

from __future__ import annotations

import cmath
import math
from typing import Any

import numpy as np
import pytest

from sim_autopilot.swarm.metrics import (
    Tracks,
    build_report,
    convergence_bound_s,
    convergence_time,
    guided_start_s,
    pair_distances,
    separation_summary,
    setpoint_stats,
    shape_errors,
    shape_slot_positions,
    slot_errors,
    slot_positions,
)
from swarm_companion.formation import Formation, Slot
from swarm_companion.guidance import SlotFrame
from swarm_companion.modes import ArduPlaneMode

GUIDED, AUTO, LOITER = int(ArduPlaneMode.GUIDED), int(ArduPlaneMode.AUTO), int(ArduPlaneMode.LOITER)


def make_tracks(
    t: np.ndarray,
    pos: dict[int, np.ndarray],
    *,
    yaw: dict[int, np.ndarray | float] | None = None,
    vel: dict[int, np.ndarray] | None = None,
    mode: dict[int, np.ndarray] | None = None,
    roll: dict[int, float] | None = None,
    pitch: dict[int, float] | None = None,
) -> Tracks:
    """Tracks of the vehicles in `pos` (id -> (T, 3)); yaw 0, velocity 0, GUIDED by default."""
    ids = tuple(pos)
    nt = len(t)

    def per_uav(values: dict[int, Any] | None, default: float) -> np.ndarray:
        return np.stack(
            [np.broadcast_to(np.asarray((values or {}).get(u, default), float), (nt,)) for u in ids]
        )

    return Tracks(
        ids=ids,
        t_s=np.asarray(t, dtype=float),
        pos_ned_m=np.stack([np.asarray(pos[u], float) for u in ids]),
        vel_ned_mps=np.stack(
            [np.asarray((vel or {}).get(u, np.zeros((nt, 3))), float) for u in ids]
        ),
        yaw_rad=per_uav(yaw, 0.0),
        airspeed_mps=np.full((len(ids), nt), 25.0),
        mode=per_uav(mode, GUIDED).astype(int),
        roll_rad=None if roll is None else per_uav(roll, 0.0),
        pitch_rad=None if pitch is None else per_uav(pitch, 0.0),
    )


def two_uav_formation(offset: tuple[float, float, float] = (-30.0, 30.0, 0.0)) -> Formation:
    return Formation("t", (1, 2), {2: Slot(2, 1, offset)})


# --------------------------------------------------------------------------- separation


def _pass(t: np.ndarray, miss_m: float, t_closest: float) -> Tracks:
    """A flies east at 10 m/s, B west at 10 m/s miss_m further north; closest at t_closest."""
    a = np.stack([np.zeros_like(t), 10.0 * (t - t_closest), np.zeros_like(t)], axis=-1)
    b = np.stack([np.full_like(t, miss_m), -10.0 * (t - t_closest), np.zeros_like(t)], axis=-1)
    return make_tracks(t, {1: a, 2: b})


def test_pass_at_2m_on_a_sample_is_one_collision_and_one_near_miss() -> None:
    t = np.arange(11.0)  # 0, 1, ..., 10 s
    s = separation_summary(_pass(t, 2.0, 5.0), None)
    # relative position (2, -20 (t - 5)): 2 m at t = 5, a sample
    assert s["min_separation_m"] == pytest.approx(2.0, abs=1e-12)
    assert (s["collisions"], s["near_misses"]) == (1, 1)
    starts = {e["kind"]: e["t_s"] for e in s["episodes"]}
    # below 3 m once 20 |t - 5| < sqrt(9 - 4): t = 5 - sqrt(5)/20 = 4.88820 s
    assert starts["collision"] == pytest.approx(5.0 - math.sqrt(5.0) / 20.0, abs=1e-12)
    # below 10 m once 20 |t - 5| < sqrt(100 - 4): t = 5 - sqrt(96)/20 = 4.51010 s
    assert starts["near_miss"] == pytest.approx(5.0 - math.sqrt(96.0) / 20.0, abs=1e-12)


def test_the_closest_approach_between_samples_is_placed_in_time() -> None:
    # samples every 1 s, closest at 2.5 s (between them): 3 m apart, sqrt(9 + 10²) = 10.4 m
    # on the samples either side
    s = separation_summary(_pass(np.arange(6.0), 3.0, 2.5), split_s=None)
    assert s["min_separation_m"] == pytest.approx(3.0, abs=1e-12)
    assert s["closest"] == {"uav": 1, "other": 2, "t_s": pytest.approx(2.5, abs=1e-12)}


def test_pass_at_2m_between_samples_10m_apart_counts_as_2m() -> None:
    t = np.arange(11.0)
    tracks = _pass(t, 2.0, 5.5)
    # at the samples 5 and 6 s the pair is |(2, ±10)| = sqrt(104) = 10.198 m apart: a
    # sample-only instrument would see not even a near miss
    _, d = pair_distances(tracks)
    assert float(d.min()) == pytest.approx(math.sqrt(104.0), abs=1e-12)
    # the straight line between them passes at 2 m (at t = 5.5 s)
    s = separation_summary(tracks, None)
    assert s["min_separation_m"] == pytest.approx(2.0, abs=1e-12)
    assert (s["collisions"], s["near_misses"]) == (1, 1)
    collision = next(e for e in s["episodes"] if e["kind"] == "collision")
    assert collision["min_t_s"] == pytest.approx(5.5, abs=1e-12)
    assert collision["min_m"] == pytest.approx(2.0, abs=1e-12)


def test_pass_at_5m_is_a_near_miss_and_no_collision() -> None:
    s = separation_summary(_pass(np.arange(11.0), 5.0, 5.0), None)
    assert s["min_separation_m"] == pytest.approx(5.0, abs=1e-12)  # |(5, 0)| at t = 5
    assert (s["collisions"], s["near_misses"]) == (0, 1)


def _distance_series(d_m: list[float]) -> Tracks:
    """Vehicle 1 at the origin, vehicle 2 d_m[k] m north of it at t = k s."""
    t = np.arange(float(len(d_m)))
    b = np.stack([np.asarray(d_m), np.zeros(len(d_m)), np.zeros(len(d_m))], axis=-1)
    return make_tracks(t, {1: np.zeros((len(d_m), 3)), 2: b})


def test_two_dips_below_3m_are_two_episodes() -> None:
    # segments 10→2, 2→10 | 10→10 | 10→2, 2→10: the 10 m segment (not < 10) separates them
    s = separation_summary(_distance_series([10, 2, 10, 10, 2, 10]), None)
    assert (s["collisions"], s["near_misses"]) == (2, 2)
    assert s["min_separation_m"] == 2.0
    # first dip: 10 - 8 s < 3 from s = 7/8, t = 0.875 s; second: t = 3.875 s
    assert [e["t_s"] for e in s["episodes"] if e["kind"] == "collision"] == [0.875, 3.875]


def test_episodes_split_into_gathering_and_holding_by_their_start() -> None:
    # split at 3 s: segments starting at 0, 1, 2 s gather, those at 3, 4 s hold
    s = separation_summary(_distance_series([10, 2, 10, 10, 2, 10]), 3.0)
    g, h = s["gathering"], s["holding"]
    assert (g["collisions"], g["near_misses"], g["min_separation_m"]) == (1, 1, 2.0)
    assert (h["collisions"], h["near_misses"], h["min_separation_m"]) == (1, 1, 2.0)
    assert (g["duration_s"], h["duration_s"]) == (3.0, 2.0)  # 0..3 s and 3..5 s
    assert (s["collisions"], s["near_misses"]) == (2, 2)  # the whole run
    # one episode over segments 1→2→3 s (10→2, 2→2, 2→10 m) spans the split: it starts at
    # 1.875 s (10 - 8 s = 3), so it is gathering's; holding still sees its 2 m in its minimum
    s = separation_summary(_distance_series([10, 10, 2, 2, 10]), 3.0)
    g, h = s["gathering"], s["holding"]
    assert (g["collisions"], g["near_misses"]) == (1, 1)
    assert (h["collisions"], h["near_misses"], h["min_separation_m"]) == (0, 0, 2.0)
    assert [e["phase"] for e in s["episodes"]] == ["gathering", "gathering"]
    # the near miss starts as soon as the distance leaves 10 m: t = 1.0 s
    assert [(e["kind"], e["t_s"]) for e in s["episodes"]] == [
        ("near_miss", 1.0),
        ("collision", 1.875),
    ]


def test_no_split_means_everything_is_gathering() -> None:
    s = separation_summary(_distance_series([10, 2, 10]), None)
    assert s["gathering"] == {
        "min_separation_m": 2.0,
        "collisions": 1,
        "near_misses": 1,
        "duration_s": 2.0,
    }
    assert s["holding"] == {
        "min_separation_m": None,
        "collisions": 0,
        "near_misses": 0,
        "duration_s": 0.0,
    }


# --------------------------------------------------------------------------- convergence


T300 = np.arange(0.0, 300.5, 0.5)  # 0 .. 300 s


def _err(*inside: tuple[float, float]) -> np.ndarray:
    """50 m off the slot except 0 m within each [t0, t1]."""
    e = np.full(len(T300), 50.0)
    for t0, t1 in inside:
        e[(T300 >= t0) & (T300 <= t1)] = 0.0
    return e


def test_a_follower_that_leaves_its_slot_has_not_converged() -> None:
    # at the slot from 100 to 150 s of a 300 s run: not at the end, so no convergence
    assert convergence_time(T300, _err((100.0, 150.0)), 5.0, 10.0) is None


def test_a_follower_that_stays_converges_when_it_arrived() -> None:
    assert convergence_time(T300, _err((100.0, 300.0)), 5.0, 10.0) == 100.0
    # a first visit (100..150 s) does not count, only the final stay from 280 s (20 s >= 10 s)
    assert convergence_time(T300, _err((100.0, 150.0), (280.0, 300.0)), 5.0, 10.0) == 280.0


def test_arriving_5s_before_the_end_is_too_short_a_hold() -> None:
    # 300 - 295 = 5 s < 10 s
    assert convergence_time(T300, _err((295.0, 300.0)), 5.0, 10.0) is None
    # 300 - 290 = 10 s >= 10 s: just enough
    assert convergence_time(T300, _err((290.0, 300.0)), 5.0, 10.0) == 290.0


# --------------------------------------------------------------------------- bound


def _east(t: np.ndarray, start_m: float, speed_mps: float) -> np.ndarray:
    return np.stack([np.zeros_like(t), start_m + speed_mps * t, np.zeros_like(t)], axis=-1)


def test_bound_of_a_straight_chase_is_the_closing_time() -> None:
    t = np.arange(0.0, 20.25, 0.25)
    # leader east at v_L = 20 m/s, slot D = 100 m ahead of the follower, V = 36 m/s, R = 5 m:
    # 100 + 20 t - 5 = 36 t -> t = (D - R)/(V - v_L) = 95/16 = 5.9375 s
    b = convergence_bound_s(t, _east(t, 100.0, 20.0), np.zeros(3), 36.0, 5.0)
    assert b == pytest.approx(95.0 / 16.0, abs=1e-9)


def test_bound_with_a_lateral_offset_is_the_root_of_the_quadratic() -> None:
    t = np.arange(0.0, 20.25, 0.25)
    slot = _east(t, 80.0, 20.0)
    slot[:, 0] = 60.0  # 60 m to the side, 80 m ahead: 100 m away at the start
    # |(60, 80 + 20 t)| = 5 + 36 t  ->  3600 + 6400 + 3200 t + 400 t² = 25 + 360 t + 1296 t²
    #   -> 896 t² - 2840 t - 9975 = 0 -> t = (2840 + sqrt(2840² + 4·896·9975)) / 1792
    #   = (2840 + sqrt(43 816 000)) / 1792 = 5.27866 s
    want = (2840.0 + math.sqrt(43_816_000.0)) / 1792.0
    assert convergence_bound_s(t, slot, np.zeros(3), 36.0, 5.0) == pytest.approx(want, abs=1e-9)
    # the old distance / (V - v_L) = (100 - 5)/16 = 5.9375 s overstated the minimum
    assert want < 95.0 / 16.0


def test_bound_of_a_slot_that_comes_back_is_shorter_than_the_chase() -> None:
    t = np.arange(0.0, 20.25, 0.25)
    # the leader flies away at 20 m/s for 2 s, then turns back at 20 m/s:
    # slot 100 + 20 t for t <= 2, then 140 - 20 (t - 2) = 180 - 20 t
    east = np.where(t <= 2.0, 100.0 + 20.0 * t, 180.0 - 20.0 * t)
    slot = np.stack([np.zeros_like(t), east, np.zeros_like(t)], axis=-1)
    # before 2 s: 95 + 20 t <= 36 t needs t >= 5.9 (not there); after: 175 - 20 t <= 36 t
    #   -> t = 175/56 = 3.125 s < (100 - 5)/(36 - 20) = 5.9375 s
    b = convergence_bound_s(t, slot, np.zeros(3), 36.0, 5.0)
    assert b == pytest.approx(175.0 / 56.0, abs=1e-9)
    assert b is not None and b < 95.0 / 16.0


def test_bound_edge_cases() -> None:
    t = np.arange(0.0, 10.25, 0.25)
    # within the radius at t0 already: t0
    assert convergence_bound_s(t + 2.0, _east(t, 4.0, 0.0), np.zeros(3), 36.0, 5.0) == 2.0
    # a slot running away at 40 m/s > V: never
    assert convergence_bound_s(t, _east(t, 100.0, 40.0), np.zeros(3), 36.0, 5.0) is None
    # a slot closing at exactly V (the quadratic degenerates to a line): |100 - 36 t| - 5 = 36 t
    #   -> 95 = 72 t -> t = 95/72 = 1.31944 s
    b = convergence_bound_s(t, _east(t, 100.0, -36.0), np.zeros(3), 36.0, 5.0)
    assert b == pytest.approx(95.0 / 72.0, abs=1e-9)
    with pytest.raises(ValueError, match="slot_ned_m"):
        convergence_bound_s(t, np.zeros((3, 3)), np.zeros(3), 36.0, 5.0)


def test_bound_is_never_later_than_an_actual_flight_at_top_speed() -> None:
    dt, v, r = 0.05, 36.0, 5.0
    t = np.arange(0.0, 60.0, dt)
    # the slot circles: a leader on a 300 m radius turn at 20 m/s, the slot 30 m behind it
    w = 20.0 / 300.0
    slot = np.stack([300.0 * np.sin(w * t), 300.0 * (1 - np.cos(w * t)) - 30.0, 0 * t], axis=-1)
    p = np.array([-250.0, -400.0, 0.0])
    start = p.copy()
    reached = None
    for k in range(len(t)):  # pure pursuit of the slot at top speed, step by step
        if np.linalg.norm(slot[k] - p) <= r:
            reached = float(t[k])
            break
        step = slot[min(k + 1, len(t) - 1)] - p
        p = p + min(v * dt, float(np.linalg.norm(step))) * step / np.linalg.norm(step)
    assert reached is not None
    b = convergence_bound_s(t, slot, start, v, r)
    assert b is not None and 0.0 < b <= reached


# --------------------------------------------------------------------------- slot frames


def test_heading_and_course_frames_in_a_crosswind() -> None:
    t = np.array([0.0, 1.0])
    leader = np.array([[100.0, 50.0, -80.0], [140.0, 80.0, -80.0]])
    # nose north (yaw 0) but the wind drifts the leader: ground velocity (40, 30) m/s, a crab of
    # atan2(30, 40) = 36.87°; cos = 0.8, sin = 0.6
    vel = np.array([[40.0, 30.0, 0.0]] * 2)
    tracks = make_tracks(t, {1: leader, 2: leader + 50.0}, vel={1: vel})
    f = two_uav_formation((-30.0, 30.0, 0.0))
    heading = slot_positions(tracks, f, SlotFrame.HEADING)[2]
    # HEADING, yaw 0: offset as is, (-30, 30, 0)
    np.testing.assert_allclose(heading - leader, [[-30.0, 30.0, 0.0]] * 2, atol=1e-9)
    course = slot_positions(tracks, f, SlotFrame.COURSE)[2]
    # COURSE: n = 0.8·(-30) - 0.6·30 = -42, e = 0.6·(-30) + 0.8·30 = 6
    np.testing.assert_allclose(course - leader, [[-42.0, 6.0, 0.0]] * 2, atol=1e-9)
    # below 1 m/s of horizontal ground speed COURSE falls back to the heading:
    # |(0.6, 0.7)| = 0.92 m/s
    slow = make_tracks(t, {1: leader, 2: leader}, vel={1: np.array([[0.6, 0.7, 5.0]] * 2)})
    np.testing.assert_allclose(
        slot_positions(slow, f, SlotFrame.COURSE)[2] - leader, [[-30.0, 30.0, 0.0]] * 2, atol=1e-9
    )


def test_body_frame_in_a_bank_and_a_climb() -> None:
    t = np.array([0.0])
    leader = np.array([[0.0, 0.0, -100.0]])
    f = two_uav_formation((-30.0, 30.0, 0.0))
    p = {1: leader, 2: leader}
    # roll 30°, yaw 0: the right wing dips, the slot 30 m to the right drops 30 sin 30° = 15 m
    # and comes in to 30 cos 30° = 25.981 m: offset (-30, 25.981, 15)
    bank = make_tracks(t, p, roll={1: math.radians(30.0)}, pitch={})
    want = [[-30.0, 30.0 * math.cos(math.radians(30.0)), 15.0]]
    np.testing.assert_allclose(slot_positions(bank, f, SlotFrame.BODY)[2] - leader, want, atol=1e-9)
    # HEADING ignores the bank: (-30, 30, 0)
    np.testing.assert_allclose(
        slot_positions(bank, f, SlotFrame.HEADING)[2] - leader, [[-30.0, 30.0, 0.0]], atol=1e-9
    )
    # the same bank heading east (yaw 90°): behind = west, right = south:
    # (n, e) = (-25.981, -30), still 15 m down
    east = make_tracks(t, p, yaw={1: math.pi / 2}, roll={1: math.radians(30.0)}, pitch={})
    want = [[-30.0 * math.cos(math.radians(30.0)), -30.0, 15.0]]
    np.testing.assert_allclose(slot_positions(east, f, SlotFrame.BODY)[2] - leader, want, atol=1e-9)
    # pitch 10° nose up: the point 30 m behind drops 30 sin 10° = 5.209 m and comes in to
    # 30 cos 10° = 29.544 m
    climb = make_tracks(t, p, roll={}, pitch={1: math.radians(10.0)})
    c, s = math.cos(math.radians(10.0)), math.sin(math.radians(10.0))
    np.testing.assert_allclose(
        slot_positions(climb, f, SlotFrame.BODY)[2] - leader,
        [[-30.0 * c, 30.0, 30.0 * s]],
        atol=1e-9,
    )


def test_body_frame_without_roll_and_pitch_is_an_error() -> None:
    tracks = make_tracks(np.array([0.0]), {1: np.zeros((1, 3)), 2: np.zeros((1, 3))})
    with pytest.raises(ValueError, match=r"roll_rad.*pitch_rad"):
        slot_positions(tracks, two_uav_formation(), SlotFrame.BODY)


# --------------------------------------------------------------------------- shape of the V


def test_shape_error_grows_down_a_9_uav_chain() -> None:
    # nine UAVs in file, each 30 m behind the one before it (its frontal UAV); UAV at depth i
    # (0 = leader) has yaw i·δ, δ = 2°, and sits exactly at its frontal-referenced slot
    delta = math.radians(2.0)
    ids = tuple(range(1, 10))
    f = Formation("chain", ids, {u: Slot(u, u - 1, (-30.0, 0.0, 0.0)) for u in ids[1:]})
    t = np.array([0.0, 1.0])
    pos: dict[int, np.ndarray] = {}
    yaw: dict[int, float] = {}
    p = np.array([0.0, 0.0, -100.0])
    for depth, u in enumerate(ids):
        pos[u], yaw[u] = np.array([p, p]), depth * delta
        p = p + 30.0 * np.array([-math.cos(depth * delta), -math.sin(depth * delta), 0.0])
    tracks = make_tracks(t, pos, yaw=yaw)
    slot = slot_errors(tracks, f)
    shape = shape_errors(tracks, f)
    for depth, u in enumerate(ids[1:], start=1):
        assert slot[u] == pytest.approx([0.0, 0.0], abs=1e-9)  # every slot is flown exactly
        # the V wants depth d at 30 d m behind the leader; the chain put it at
        # 30·Σ_{i<d} e^{jiδ} behind (complex n + je): error 30·|Σ_{i<d} e^{jiδ} - d|, and
        # Σ_{i<d} e^{jiδ} = e^{j(d-1)δ/2} sin(dδ/2)/sin(δ/2).
        # d = 2: 30·|e^{jδ} - 1| = 60 sin 1° = 1.0471 m; d = 3: 3.1410; d = 4: 6.2807;
        # d = 5: 10.4651; d = 6: 15.6923; d = 7: 21.9603; d = 8: 29.2665 m
        geo = cmath.exp(0.5j * (depth - 1) * delta) * math.sin(depth * delta / 2)
        want = 30.0 * abs(geo / math.sin(delta / 2) - depth)
        assert shape[u] == pytest.approx([want, want], abs=1e-9)
    assert shape[3][0] == pytest.approx(60.0 * math.sin(math.radians(1.0)), abs=1e-9)
    assert shape[9][0] == pytest.approx(29.2665, abs=1e-4)
    depths = [float(shape[u][0]) for u in ids[1:]]
    assert depths == sorted(depths) and depths[0] == pytest.approx(0.0, abs=1e-9)
    # the report says so too: slot error 0 everywhere, shape error up to 29.27 m
    r = build_report(
        tracks, f, scenario="x", mode="unit", seed=0, wall_time_s=1.0, top_speed_mps=36.0,
        converge_hold_s=1.0,
    )  # fmt: skip
    assert r["formation"]["slot_error_max_m"] == pytest.approx(0.0, abs=1e-9)
    assert r["formation"]["shape_error_max_m"] == pytest.approx(depths[-1], abs=1e-9)


def test_an_untracked_frontal_or_leader_is_an_error_naming_it() -> None:
    f = Formation(
        "t", (1, 2, 3), {2: Slot(2, 1, (-30.0, -30.0, 0.0)), 3: Slot(3, 2, (-30.0, -30.0, 0.0))}
    )
    z = np.zeros((1, 3))
    t = np.array([0.0])
    with pytest.raises(ValueError, match=r"follower 3.* frontal UAV 2 has no track"):
        slot_positions(make_tracks(t, {1: z, 3: z}), f)
    with pytest.raises(ValueError, match=r"leader UAV 1 has no track"):
        shape_slot_positions(make_tracks(t, {2: z, 3: z}), f)
    with pytest.raises(ValueError, match=r"follower 3 has no track"):
        slot_errors(make_tracks(t, {1: z, 2: z}), f)
    with pytest.raises(ValueError, match=r"frontal UAV 2 has no track"):
        build_report(
            make_tracks(t, {1: z, 3: z}), f, scenario="x", mode="unit", seed=0,
            wall_time_s=1.0, top_speed_mps=36.0,
        )  # fmt: skip


def test_tracks_are_checked_and_since_slices_roll_and_pitch() -> None:
    t = np.arange(4.0)
    tracks = make_tracks(t, {1: np.zeros((4, 3))}, roll={1: 0.1}, pitch={1: 0.2})
    later = tracks.since(2.0)
    assert later.t_s.tolist() == [2.0, 3.0]
    assert later.roll_rad is not None and later.roll_rad.shape == (1, 2)
    assert later.pitch_rad is not None and later.pitch_rad.shape == (1, 2)
    with pytest.raises(ValueError, match="roll_rad"):
        Tracks(
            ids=(1,), t_s=t, pos_ned_m=np.zeros((1, 4, 3)), vel_ned_mps=np.zeros((1, 4, 3)),
            yaw_rad=np.zeros((1, 4)), airspeed_mps=np.zeros((1, 4)),
            mode=np.zeros((1, 4), dtype=int), roll_rad=np.zeros((1, 3)),
        )  # fmt: skip


# --------------------------------------------------------------------------- setpoint stream

P64 = 1.0 / 64.0  # a 64 Hz stream: every time below is a multiple of 1/128 s, exact


def _stream(t0: float, t1: float) -> np.ndarray:
    """Arrivals at (k + 0.5)/64 s within [t0, t1)."""
    k = np.arange(math.ceil(t0 * 64 - 0.5), math.ceil(t1 * 64 - 0.5))
    return (k + 0.5) * P64


def test_a_perfect_stream() -> None:
    s = setpoint_stats(_stream(0.0, 10.0), 0.0, 10.0, P64)
    assert s == {
        "setpoints_received": 640,  # 64 a second for 10 s
        "setpoint_rate_hz": 64.0,  # 640 / 10 s
        "setpoint_rate_min_1s_hz": 64.0,  # every 1 s window holds 64
        "setpoint_gap_max_s": P64,  # 1/64 s between arrivals, 1/128 s at both ends
        "setpoint_deadline_misses": 0,  # ceil(1 - 1.5) = 0
    }


def test_a_half_second_outage() -> None:
    arr = np.concatenate([_stream(0.0, 4.0), _stream(4.5, 10.0)])
    s = setpoint_stats(arr, 0.0, 10.0, P64)
    # the 32 arrivals of [4, 4.5) are missing: 640 - 32 = 608
    assert s["setpoints_received"] == 608
    assert s["setpoint_rate_hz"] == 60.8  # 608 / 10 s
    # a 1 s window over the whole outage holds 64 - 32 = 32
    assert s["setpoint_rate_min_1s_hz"] == 32.0
    # from 3.9921875 (255.5/64) to 4.5078125 (288.5/64): 33/64 = 0.515625 s
    assert s["setpoint_gap_max_s"] == 33.0 / 64.0
    # ceil(33 - 1.5) = 32 missed deadlines
    assert s["setpoint_deadline_misses"] == 32


def test_a_stream_that_stops_before_the_end() -> None:
    s = setpoint_stats(_stream(0.0, 8.0), 0.0, 10.0, P64)
    assert s["setpoints_received"] == 512  # 8 s · 64
    assert s["setpoint_rate_hz"] == 51.2  # 512 / 10 s
    assert s["setpoint_rate_min_1s_hz"] == 0.0  # [9, 10) is empty
    # the last arrival at 511.5/64 = 7.9921875 s; 10 - 7.9921875 = 2.0078125 s = 128.5 periods
    assert s["setpoint_gap_max_s"] == 2.0078125
    assert s["setpoint_deadline_misses"] == 127  # ceil(128.5 - 1.5)


def test_an_interval_shorter_than_1s_and_arrivals_outside_it() -> None:
    arr = np.concatenate([_stream(0.0, 0.5), [-3.0, 7.0]])  # two arrivals outside [0, 0.5]
    s = setpoint_stats(arr, 0.0, 0.5, P64)
    assert s["setpoints_received"] == 32  # 0.5 s · 64
    assert s["setpoint_rate_hz"] == 64.0  # 32 / 0.5 s
    assert s["setpoint_rate_min_1s_hz"] is None  # no 1 s window fits in 0.5 s
    assert s["setpoint_gap_max_s"] == P64
    assert s["setpoint_deadline_misses"] == 0
    # nothing at all over 1 s: one gap of 64 periods, ceil(64 - 1.5) = 63 misses
    s = setpoint_stats(np.zeros(0), 2.0, 3.0, P64)
    assert (s["setpoint_rate_hz"], s["setpoint_rate_min_1s_hz"]) == (0.0, 0.0)
    assert (s["setpoint_gap_max_s"], s["setpoint_deadline_misses"]) == (1.0, 63)


# --------------------------------------------------------------------------- build_report

# A 3-UAV echelon: leader 1 flies north at 20 m/s (yaw 0 for everyone); 2 follows 1 at
# (-30, -30, 0), 3 follows 2 at (-30, -30, 0), so 3 belongs at (-60, -60, 0) from the leader.
# Positions relative to the leader (n, e), samples every 0.25 s from -1 s to 20 s:
#   UAV 3: (-60, -60) throughout (its place in the V);
#   UAV 2: (-2, 32.5 - 10 t) for t <= 6.25 s (crossing 2 m behind the leader at t = 3.25 s),
#          then (-2 - 14 (t - 6.25), -30) until 8.25 s, then (-30, -30) (its slot).
ECHELON = Formation(
    "e", (1, 2, 3), {2: Slot(2, 1, (-30.0, -30.0, 0.0)), 3: Slot(3, 2, (-30.0, -30.0, 0.0))}
)
T_E2E = np.arange(-4, 81) * 0.25


def _flight() -> Tracks:
    t = T_E2E
    zero = np.zeros_like(t)
    leader = np.stack([20.0 * t, zero, zero - 100.0], axis=-1)
    leg2 = np.clip(t - 6.25, 0.0, 2.0)
    rel2 = np.stack(
        [-2.0 - 14.0 * leg2, np.where(t <= 6.25, 32.5 - 10.0 * t, -30.0), zero], axis=-1
    )
    v2 = np.where(
        (t < 6.25)[:, None],
        [20.0, -10.0, 0.0],
        np.where(((t >= 6.25) & (t < 8.25))[:, None], [6.0, 0.0, 0.0], [20.0, 0.0, 0.0]),
    )
    mode2 = np.where((t >= 0.0) & (t < 1.0), AUTO, GUIDED)  # GUIDED from 1 s (at t >= 0)
    mode3 = np.where((t >= 10.0) & (t < 12.0), LOITER, GUIDED)  # one fall to LOITER
    return make_tracks(
        t,
        {1: leader, 2: leader + rel2, 3: leader + np.array([-60.0, -60.0, 0.0])},
        vel={
            1: np.tile([20.0, 0.0, 0.0], (len(t), 1)),
            2: v2,
            3: np.tile([20.0, 0, 0], (len(t), 1)),
        },
        mode={1: np.full(len(t), AUTO), 2: mode2, 3: mode3},
    )


def _arrivals() -> dict[int, np.ndarray]:
    k = np.arange(0, 1281)  # k/64 s, 0 .. 20 s
    every = k * P64
    return {
        1: every,  # the leader's are ignored
        2: every,  # from 0 s, but only those from 1 s (GUIDED) count
        3: every[(every < 10.0) | (every >= 12.0)],  # none while in LOITER
    }


def _report(**kw: Any) -> dict[str, Any]:
    return build_report(
        _flight(),
        ECHELON,
        scenario="echelon3",
        mode="unit",
        seed=7,
        wall_time_s=10.0,
        top_speed_mps=36.0,
        setpoint_arrivals_s=_arrivals(),
        setpoint_period_s=P64,
        guidance={"law": "pure_pursuit", "lead_time_s": 2.0},
        per_vehicle={2: {"companion_setpoints_sent": 1234}},
        events=[{"t_s": 5.0, "kind": "kill_companion", "uav": 3, "detail": ""}],
        **kw,
    )


# UAV 2's slot error: |(-2, 32.5 - 10 t) - (-30, -30)| = |(28, 62.5 - 10 t)| on the first leg,
# 28 - 14 (t - 6.25) on the second (7 m at 7.75 s, 3.5 m at 8 s), 0 from 8.25 s. UAV 3's slot is
# UAV 2 + (-30, -30), so its error is |(-60, -60) - rel2 - (-30, -30)|: the same numbers.
# Both are within 5 m from 8 s to the end (12 s >= 10 s): converged at 8 s.
# UAV 2's shape slot is its slot; UAV 3 sits on its shape slot: shape error 0.
# Samples t >= 8 s: 49 (8, 8.25, ..., 20), errors 3.5 m then 48 zeros: rms 3.5/sqrt(49) = 0.5 m.
# Bound of UAV 2: shape slot - p2(0) = (20 t - 30, -30) - (-2, 32.5) = (20 t - 28, -62.5);
#   |.| - 5 = 36 t -> (20 t - 28)² + 62.5² = (5 + 36 t)² -> 896 t² + 1480 t - 4665.25 = 0
#   -> t = (-1480 + sqrt(18 910 656)) / 1792 = 1.600803 s. UAV 3 starts on its shape slot: 0 s.
BOUND2 = (-1480.0 + math.sqrt(18_910_656.0)) / 1792.0
# Separation: 1-2 is |(-2, 32.5 - 10 t)| on the first leg: 2 m at 3.25 s; below 3 m from
# 3.25 - sqrt(5)/10 = 3.02639 s, below 10 m from 3.25 - sqrt(96)/10 = 2.27020 s. Every other
# distance is >= 30 m. From 8 s on: 1-2 from |(-26.5, -30)| = sqrt(1602.25) = 40.028 m to
# |(-30, -30)| = 42.43 m (closest at 8 s), 2-3 (33.5, 30) -> (30, 30), 1-3 84.85 m.


def test_report_of_a_converging_flight() -> None:
    r = _report()
    assert r["scenario"] == "echelon3" and r["mode"] == "unit" and r["seed"] == 7
    assert r["sim_time_s"] == 20.0  # t >= 0 only: 0 .. 20 s
    assert (r["wall_time_s"], r["realtime_factor"]) == (10.0, 2.0)
    assert r["min_separation_m"] == pytest.approx(2.0, abs=1e-12)
    # 1-2 pass 2 m apart at 3.25 s, on a sample
    assert r["closest_approach"] == {"uav": 1, "other": 2, "t_s": 3.25}
    assert (r["collisions"], r["near_misses"]) == (1, 1)
    assert (r["collision_radius_m"], r["near_miss_m"]) == (3.0, 10.0)
    assert r["gathering"] == {
        "min_separation_m": pytest.approx(2.0, abs=1e-12),
        "collisions": 1,
        "near_misses": 1,
        "duration_s": 8.0,  # 0 .. 8 s
    }
    assert r["holding"] == {
        "min_separation_m": pytest.approx(math.sqrt(1602.25), abs=1e-9),
        "collisions": 0,
        "near_misses": 0,
        "duration_s": 12.0,  # 8 .. 20 s
    }
    f = r["formation"]
    assert f == {
        "converged": True,
        "convergence_time_s": 8.0,
        "convergence_bound_s": pytest.approx(BOUND2, abs=1e-9),  # max(1.6008, 0)
        "convergence_ratio": pytest.approx(8.0 / BOUND2, abs=1e-9),  # 4.9975
        "converge_radius_m": 5.0,
        "converge_hold_s": 10.0,
        "slot_error_rms_m": pytest.approx(0.5, abs=1e-12),  # sqrt(2·3.5² / 98)
        "slot_error_max_m": 3.5,
        "slot_error_p95_m": 0.0,  # 96 zeros, two 3.5: index 0.95·97 = 92.15 is a zero
        "shape_error_rms_m": pytest.approx(math.sqrt(0.125), abs=1e-12),  # sqrt(3.5² / 98)
        "shape_error_max_m": 3.5,
        "slot_error_max_since_reached_m": 3.5,
        "min_separation_after_convergence_m": pytest.approx(math.sqrt(1602.25), abs=1e-9),
        "first_held_s": 8.0,  # the one hold: every follower within 5 m from 8 s to the end
        "held_s": 12.0,
        "breaks": 0,
        "tracking": "priority",
        "slot_frame": "heading",
        "guidance": {"law": "pure_pursuit", "lead_time_s": 2.0},
    }
    v1, v2, v3 = r["vehicles"]
    # the leader has the same keys, None where only a follower has a value (its arrivals,
    # given, are not measured)
    assert v1 == {
        "id": 1,
        "role": "leader",
        "frontal_id": None,
        "convergence_time_s": None,
        "convergence_bound_s": None,
        "convergence_ratio": None,
        "slot_error_rms_m": None,
        "slot_error_max_m": None,
        "shape_error_rms_m": None,
        "shape_error_max_m": None,
        "initial_slot_distance_m": None,
        "reached_slot_s": None,
        "slot_error_max_since_reached_m": None,
        "guided_from_s": None,
        "setpoints_received": None,
        "setpoint_rate_hz": None,
        "setpoint_rate_min_1s_hz": None,
        "setpoint_gap_max_s": None,
        "setpoint_deadline_misses": None,
        "failsafes": 0,
        "lost_at_s": None,
    }
    initial = math.sqrt(28.0**2 + 62.5**2)  # |(28, 62.5)| = 68.485 m
    assert v2 == {
        "id": 2,
        "role": "follower",
        "frontal_id": 1,
        "convergence_time_s": 8.0,
        "convergence_bound_s": pytest.approx(BOUND2, abs=1e-9),
        "convergence_ratio": pytest.approx(8.0 / BOUND2, abs=1e-9),
        "slot_error_rms_m": pytest.approx(0.5, abs=1e-12),
        "slot_error_max_m": 3.5,
        "shape_error_rms_m": pytest.approx(0.5, abs=1e-12),
        "shape_error_max_m": 3.5,
        "initial_slot_distance_m": pytest.approx(initial, abs=1e-9),
        "reached_slot_s": 8.0,  # 7 m at 7.75 s, 3.5 m at 8 s
        "slot_error_max_since_reached_m": 3.5,
        "guided_from_s": 1.0,  # first GUIDED sample at t >= 0
        "setpoints_received": 1217,  # 1 + k/64 for k = 0 .. 1216
        "setpoint_rate_hz": pytest.approx(1217.0 / 19.0, abs=1e-12),  # over 1 .. 20 s
        "setpoint_rate_min_1s_hz": 64.0,
        "setpoint_gap_max_s": P64,
        "setpoint_deadline_misses": 0,
        "failsafes": 0,
        "lost_at_s": None,
        "companion_setpoints_sent": 1234,
    }
    assert v3 == {
        "id": 3,
        "role": "follower",
        "frontal_id": 2,
        "convergence_time_s": 8.0,
        "convergence_bound_s": 0.0,
        "convergence_ratio": None,  # bound 0
        "slot_error_rms_m": pytest.approx(0.5, abs=1e-12),
        "slot_error_max_m": 3.5,
        "shape_error_rms_m": 0.0,
        "shape_error_max_m": 0.0,
        "initial_slot_distance_m": pytest.approx(initial, abs=1e-9),
        "reached_slot_s": 8.0,
        "slot_error_max_since_reached_m": 3.5,
        "guided_from_s": 0.0,  # GUIDED before START too, but counted from t = 0
        # 0 .. 10 s: k = 0 .. 639 (640), 12 .. 20 s: k = 768 .. 1280 (513): 1153 in 20 s
        "setpoints_received": 1153,
        "setpoint_rate_hz": pytest.approx(1153.0 / 20.0, abs=1e-12),  # 57.65
        "setpoint_rate_min_1s_hz": 0.0,  # [10, 11) is empty
        "setpoint_gap_max_s": 129.0 / 64.0,  # 639/64 -> 768/64: 2.015625 s
        "setpoint_deadline_misses": 128,  # ceil(129 - 1.5)
        "failsafes": 1,  # one LOITER episode
        "lost_at_s": None,
    }
    assert [(e["kind"], e["uav"]) for e in r["events"]] == [
        ("near_miss", 1),
        ("collision", 1),
        ("kill_companion", 3),
        ("converged", 2),
        ("converged", 3),
    ]
    times = [e["t_s"] for e in r["events"]]
    assert times[0] == pytest.approx(3.25 - math.sqrt(96.0) / 10.0, abs=1e-9)  # 2.27020
    assert times[1] == pytest.approx(3.25 - math.sqrt(5.0) / 10.0, abs=1e-9)  # 3.02639
    assert times[2:] == [5.0, 8.0, 8.0]
    assert "with 2" in r["events"][1]["detail"]


def test_report_of_a_flight_that_never_converges() -> None:
    # a 15 s hold: the final 8 .. 20 s stretch is 12 s, too short; the V never forms
    r = _report(converge_hold_s=15.0)
    assert (r["min_separation_m"], r["collisions"], r["near_misses"]) == (
        pytest.approx(2.0, abs=1e-12),
        1,
        1,
    )
    assert r["gathering"] == {
        "min_separation_m": pytest.approx(2.0, abs=1e-12),
        "collisions": 1,
        "near_misses": 1,
        "duration_s": 20.0,  # all of it
    }
    assert r["holding"] == {
        "min_separation_m": None,
        "collisions": 0,
        "near_misses": 0,
        "duration_s": 0.0,
    }
    f = r["formation"]
    assert (f["converged"], f["convergence_time_s"], f["convergence_ratio"]) == (False, None, None)
    assert f["convergence_bound_s"] == pytest.approx(BOUND2, abs=1e-9)  # still defined
    for key in ("slot_error_rms_m", "slot_error_max_m", "slot_error_p95_m"):
        assert f[key] is None
    assert (f["shape_error_rms_m"], f["shape_error_max_m"]) == (None, None)
    assert f["min_separation_after_convergence_m"] is None
    for v in r["vehicles"][1:]:
        assert (v["convergence_time_s"], v["convergence_ratio"]) == (None, None)
        assert (v["slot_error_rms_m"], v["shape_error_max_m"]) == (None, None)
    assert r["vehicles"][2]["setpoint_deadline_misses"] == 128  # the stream is measured anyway
    assert [e["kind"] for e in r["events"]] == ["near_miss", "collision", "kill_companion"]


def test_report_guided_from_override_and_missing_arrivals() -> None:
    flight = _flight()
    assert guided_start_s(flight, 2) == 1.0
    r = build_report(
        flight, ECHELON, scenario="x", mode="unit", seed=0, wall_time_s=0.0, top_speed_mps=36.0,
        setpoint_arrivals_s={2: _arrivals()[2]}, setpoint_period_s=P64, guided_from_s={2: 0.0},
    )  # fmt: skip
    assert r["realtime_factor"] is None  # no wall time
    v2, v3 = r["vehicles"][1], r["vehicles"][2]
    # from 0 s: all 1281 arrivals k/64, k = 0 .. 1280, over 20 s
    assert (v2["guided_from_s"], v2["setpoints_received"]) == (0.0, 1281)
    assert v2["setpoint_rate_hz"] == pytest.approx(1281.0 / 20.0, abs=1e-12)
    # no arrivals given for UAV 3: not measured
    assert v3["setpoint_rate_hz"] is None and v3["setpoint_deadline_misses"] is None


def test_per_vehicle_extras_may_not_replace_computed_fields() -> None:
    with pytest.raises(ValueError, match="setpoint_rate_hz"):
        build_report(
            _flight(), ECHELON, scenario="x", mode="unit", seed=0, wall_time_s=1.0,
            top_speed_mps=36.0, per_vehicle={2: {"setpoint_rate_hz": 50.0}},
        )  # fmt: skip


def test_formation_frame_turns_every_slot_by_the_leader_course() -> None:
    """A 1-2-3 chain: 2 follows 1, 3 follows 2 (offset (-30, 30, 0)). The leader flies east;
    UAV 2 weaves, its ground velocity north-east. COURSE turns 3's slot by 2's course (45°);
    FORMATION by the leader's (90°): n = −30·0 − 30·1 = −30, e = −30·1 + 30·0 = −30 from 2."""
    t = np.array([0.0, 1.0])
    p1 = np.array([[0.0, 100.0, -80.0], [0.0, 120.0, -80.0]])
    p2 = np.array([[30.0, 70.0, -80.0], [44.0, 84.0, -80.0]])
    vel = {1: np.array([[0.0, 20.0, 0.0]] * 2), 2: np.array([[14.0, 14.0, 0.0]] * 2)}
    tracks = make_tracks(t, {1: p1, 2: p2, 3: p2 - 30.0}, vel=vel)
    f = Formation(
        "chain", (1, 2, 3), {2: Slot(2, 1, (-30.0, -30.0, 0.0)), 3: Slot(3, 2, (-30.0, 30.0, 0.0))}
    )
    formation = slot_positions(tracks, f, SlotFrame.FORMATION)
    np.testing.assert_allclose(formation[3] - p2, [[-30.0, -30.0, 0.0]] * 2, atol=1e-9)
    r = math.sqrt(0.5)
    course = slot_positions(tracks, f, SlotFrame.COURSE)
    np.testing.assert_allclose(
        course[3] - p2, [[r * (-30.0) - r * 30.0, r * (-30.0) + r * 30.0, 0.0]] * 2, atol=1e-9
    )
    # for a follower of the leader both frames are the leader's course: n = 30, e = −30
    np.testing.assert_allclose(formation[2] - p1, [[30.0, -30.0, 0.0]] * 2, atol=1e-9)
    np.testing.assert_allclose(course[2], formation[2], atol=1e-9)
