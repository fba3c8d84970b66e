"""The separation guard on hand-worked encounters: who yields, which way, for how long."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from sim_autopilot.swarm import follow_kernel
from sim_autopilot.swarm.batch import BatchOptions, BatchRun
from sim_autopilot.swarm.engine import EngineOptions, InProcessRun
from sim_autopilot.swarm.scenario import load_scenario
from sim_autopilot.swarm.sitl import guard_summary
from swarm_companion.companion import CompanionCore, OwnSample
from swarm_companion.formation import TrackingMode, v_formation
from swarm_companion.frames import GeoOrigin
from swarm_companion.guard import (
    GuardState,
    SeparationGuard,
    closest_approach,
    guard_step,
    guard_step_one,
    layer_share,
)
from swarm_companion.guidance_config import GuidanceSpec, GuidanceSpecError
from swarm_companion.state import VehicleState

G = SeparationGuard(enabled=True)  # radius 15 m, horizon 10 s, yield 25 m, hold 5 s


def test_closest_approach_worked_by_hand() -> None:
    r = np.array(
        [
            [100.0, 0.0, 0.0],
            [100.0, 10.0, 0.0],
            [100.0, 0.0, 0.0],
            [300.0, 0.0, 0.0],
            [30.0, 40.0, 0.0],
        ]
    )
    v = np.array(
        [[-20.0, 0.0, 0.0], [-20.0, 0.0, 0.0], [5.0, 0.0, 0.0], [-20.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    )
    t, d = closest_approach(r, v, 10.0)
    # head on: meet at 5 s; 10 m abeam: 10 m at 5 s; opening: now; beyond the horizon: the
    # distance at 10 s (300 - 200); no relative motion: now (3-4-5)
    np.testing.assert_allclose(t, [5.0, 5.0, 0.0, 10.0, 0.0])
    np.testing.assert_allclose(d, [0.0, 10.0, 100.0, 100.0, 50.0])
    # in the horizontal plane only (the vertical gap ignored)
    t2, d2 = closest_approach(np.array([[40.0, 0.0]]), np.array([[-10.0, 3.0]]), 10.0)
    # t = 400 / 109, the miss = 40 * 3 / sqrt(109)
    assert t2[0] == pytest.approx(400.0 / 109.0)
    assert d2[0] == pytest.approx(120.0 / math.sqrt(109.0))


def _one(
    own_pos: tuple[float, float, float],
    peers: list[tuple[tuple[float, float, float], tuple[float, float, float], int]],
    state: GuardState,
    t_s: float,
    own_rank: int = 2,
    own_vel: tuple[float, float, float] = (20.0, 0.0, 0.0),
    guard: SeparationGuard = G,
    enabled: bool = True,
):
    pos = np.array([[p for p, _, _ in peers]]).reshape(1, len(peers), 3)
    vel = np.array([[v for _, v, _ in peers]]).reshape(1, len(peers), 3)
    rank = np.array([[k for _, _, k in peers]], dtype=float)
    return guard_step(
        guard,
        state,
        t_s,
        0.02,
        np.array([own_pos]),
        np.array([own_vel]),
        np.array([float(own_rank)]),
        pos,
        vel,
        rank,
        np.ones((1, len(peers)), dtype=bool),
        enabled=np.array([enabled]),
    )


# a UAV of higher priority (rank 1) 60 m ahead and 5 m to the right, flying 10 m/s slower: the
# own UAV (rank 2) would pass it 5 m abeam in 6 s
SLOWER_AHEAD = ((60.0, 5.0, -1000.0), (10.0, 0.0, 0.0), 1)


def test_the_lower_priority_uav_yields_up_and_the_other_flies_on() -> None:
    st = GuardState.zeros(1)
    out = _one((0.0, 0.0, -1000.0), [SLOWER_AHEAD], st, 0.0)
    assert out.started[0] and not out.ended[0]
    assert out.offset_down_m[0] == -25.0  # the slot 25 m up
    assert (st.sense[0], st.threat[0], st.until_s[0]) == (1.0, 0, 5.0)
    assert out.closest_m[0] == pytest.approx(5.0)
    assert out.closest_in_s[0] == pytest.approx(6.0)
    # the same encounter seen by the UAV of higher priority (rank 1 meeting rank 2): nothing
    st_high = GuardState.zeros(1)
    out = _one(
        (0.0, 0.0, -1000.0), [((60.0, 5.0, -1000.0), (10.0, 0.0, 0.0), 2)], st_high, 0.0, own_rank=1
    )
    assert not out.started[0] and out.offset_down_m[0] == 0.0 and st_high.sense[0] == 0.0
    # and the leader (rank 0) yields to no one
    out = _one((0.0, 0.0, -1000.0), [SLOWER_AHEAD], GuardState.zeros(1), 0.0, own_rank=0)
    assert not out.started[0]
    # nor a follower whose guard is off
    out = _one((0.0, 0.0, -1000.0), [SLOWER_AHEAD], GuardState.zeros(1), 0.0, enabled=False)
    assert not out.started[0] and out.offset_down_m[0] == 0.0


def test_a_miss_just_outside_the_radius_is_no_conflict() -> None:
    # 15.5 m abeam at the closest: outside the 15 m protection radius
    out = _one(
        (0.0, 0.0, -1000.0),
        [((60.0, 15.5, -1000.0), (10.0, 0.0, 0.0), 1)],
        GuardState.zeros(1),
        0.0,
    )
    assert not out.started[0]
    # 14.5 m: a conflict; beyond the horizon (a closest approach at 12 s, 0 m): none yet
    assert _one(
        (0.0, 0.0, -1000.0),
        [((60.0, 14.5, -1000.0), (10.0, 0.0, 0.0), 1)],
        GuardState.zeros(1),
        0.0,
    ).started[0]
    far = _one(
        (0.0, 0.0, -1000.0),
        [((120.0, 0.0, -1000.0), (10.0, 0.0, 0.0), 1)],
        GuardState.zeros(1),
        0.0,
    )
    assert not far.started[0]  # at 10 s still 20 m apart


def test_a_uav_well_below_yields_down() -> None:
    st = GuardState.zeros(1)
    # 3 m below the UAV it meets (more than the 1 m level band): away from it, down
    out = _one((0.0, 0.0, -997.0), [SLOWER_AHEAD], st, 0.0)
    assert out.started[0] and st.sense[0] == -1.0 and out.offset_down_m[0] == 25.0
    # 0.5 m below: within the band, up as from level
    st = GuardState.zeros(1)
    _one((0.0, 0.0, -999.5), [SLOWER_AHEAD], st, 0.0)
    assert st.sense[0] == 1.0


def test_never_into_a_third_uav() -> None:
    # a third UAV (rank 4, lower priority) 5 m ahead and 20 m above, flying along: climbing at
    # 2.5 m/s the own UAV would be level with it, 5 m from it, at 8 s; descending it stays at
    # least sqrt(5² + 20²) = 20.6 m from it (now), and passes under the slower UAV ahead no
    # closer than 15.46 m (at 5.5 s on the path's 0.5 s grid: 5² + 5² + 13.75²), both outside
    # the radius: it yields down
    third = ((5.0, 0.0, -1020.0), (20.0, 0.0, 0.0), 4)
    st = GuardState.zeros(1)
    out = _one((0.0, 0.0, -1000.0), [SLOWER_AHEAD, third], st, 0.0)
    assert out.started[0] and st.sense[0] == -1.0 and st.threat[0] == 0
    # a third UAV as close below as above: both senses blocked alike, the preferred one (up)
    below = ((5.0, 0.0, -980.0), (20.0, 0.0, 0.0), 4)
    st = GuardState.zeros(1)
    _one((0.0, 0.0, -1000.0), [SLOWER_AHEAD, third, below], st, 0.0)
    assert st.sense[0] == 1.0


def test_the_yield_lasts_while_the_tracks_cross_and_hold_s_after() -> None:
    st = GuardState.zeros(1)
    _one((0.0, 0.0, -1000.0), [SLOWER_AHEAD], st, 0.0)
    # 4 s on, 16 m higher: the miss in 3D is now sqrt(5² + 16²) = 16.8 m, outside the radius,
    # but the tracks still pass 5 m apart horizontally (in 2 s): the yield goes on, held
    # until 4 + 5 s
    out = _one((80.0, 0.0, -1016.0), [((100.0, 5.0, -1000.0), (10.0, 0.0, 0.0), 1)], st, 4.0)
    assert not out.ended[0] and out.offset_down_m[0] == -25.0 and st.until_s[0] == 9.0
    # 8 s: passed, 15 m ahead of it and opening: no conflict; still held (until 9 s)
    clear = [((120.0, 5.0, -1000.0), (10.0, 0.0, 0.0), 1)]
    out = _one((135.0, 0.0, -1025.0), clear, st, 8.0)
    assert not out.ended[0] and out.offset_down_m[0] == -25.0 and st.until_s[0] == 9.0
    out = _one((135.0, 0.0, -1025.0), clear, st, 8.99)
    assert not out.ended[0]
    out = _one((135.0, 0.0, -1025.0), clear, st, 9.0)
    assert out.ended[0] and not out.yielding[0] and st.threat[0] == -1
    # ... and the slot goes back at 1.5 m/s: 0.03 m per 0.02 s cycle, 25 m in 16.67 s
    assert out.offset_down_m[0] == pytest.approx(-25.0 + 0.03)
    for k in range(1, 833):
        out = _one((135.0, 0.0, -1025.0), clear, st, 9.0 + 0.02 * k)
    assert out.offset_down_m[0] == pytest.approx(-25.0 + 0.03 * 833) and st.sense[0] == 1.0
    out = _one((135.0, 0.0, -1025.0), clear, st, 9.0 + 0.02 * 833)
    assert out.offset_down_m[0] == 0.0 and st.sense[0] == 0.0 and not out.ended[0]


def test_a_conflict_on_the_way_back_yields_again_in_the_same_sense() -> None:
    st = GuardState.zeros(1)
    _one((0.0, 0.0, -1000.0), [SLOWER_AHEAD], st, 0.0)
    clear = [((300.0, 5.0, -1000.0), (10.0, 0.0, 0.0), 1)]
    _one((0.0, 0.0, -1020.0), clear, st, 5.0)  # ended: on the way back, 0.03 m down
    assert not st.active[0] and st.level_m[0] == pytest.approx(24.97)
    # 1 s later it meets a UAV of higher priority 5 m above it (which alone would send it
    # down): it goes back up, the slot out again by the whole 25 m
    above_ahead = ((60.0, 5.0, -1005.0), (10.0, 0.0, 0.0), 1)
    assert (
        _one((0.0, 0.0, -1000.0), [above_ahead], GuardState.zeros(1), 6.0).offset_down_m[0] == 25.0
    )
    out = _one((0.0, 0.0, -1000.0), [above_ahead], st, 6.0)
    assert out.started[0] and st.sense[0] == 1.0 and out.offset_down_m[0] == -25.0


def test_settings_are_checked_and_read_from_a_guidance_table() -> None:
    with pytest.raises(ValueError, match="radius_m"):
        SeparationGuard(radius_m=0.0)
    with pytest.raises(ValueError, match="hold_s"):
        SeparationGuard(hold_s=-1.0)
    spec = GuidanceSpec.from_table({"guard": {"enabled": True, "radius_m": 20.0}})
    assert spec.config().guard == SeparationGuard(enabled=True, radius_m=20.0)
    assert GuidanceSpec().config().guard.enabled is False
    with pytest.raises(GuidanceSpecError, match=r"\[guidance\]\.guard: enabled must be true"):
        GuidanceSpec.from_table({"guard": {"enabled": 1}})
    with pytest.raises(GuidanceSpecError, match=r"guard: unknown key 'radius'"):
        GuidanceSpec.from_table({"guard": {"radius": 20.0}})


# --- the guard in the companion's core ------------------------------------------------------
ORIGIN = GeoOrigin(-35.363262, 149.165237, 0.0)
V5 = v_formation(5, 30.0, 30.0, "alpha", TrackingMode.PRIORITY)  # 1; 2, 3; 4 behind 2; 5 behind 3
Q_EAST = (math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4))
V_EAST = (0.0, 20.0, 0.0)


def _geo(n: float, e: float) -> tuple[float, float, float]:
    lat, lon, h = ORIGIN.to_geodetic(np.array([n, e, -1000.0]))
    return float(lat), float(lon), float(h)


def _core(
    uid: int,
    guard: bool,
    n: float,
    e: float,
    others: dict[int, tuple[float, float]],
    up_m: float = 0.0,
):
    core = CompanionCore(uid, V5, autostart=True, guidance_overrides={"guard": {"enabled": guard}})
    lat, lon, h = _geo(n, e)
    h += up_m
    core.on_own(OwnSample(1.0, lat, lon, h, V_EAST, Q_EAST, (0.0, 0.0, 0.0), 20.0, True, 15))
    for pid, (pn, pe) in others.items():
        la, lo, hh = _geo(pn, pe)
        s = VehicleState(pid, 1, 1.0, la, lo, hh, V_EAST, Q_EAST, (0, 0, 0), 20.0, True, 10)
        core.on_peer_state(s, 1.0)
    return core


def test_the_core_raises_the_slot_of_the_lower_priority_uav_and_logs_it() -> None:
    # UAV 4 (rank 3) 10 m behind UAV 2 (its frontal, rank 1), all flying east at 20 m/s: no
    # relative motion, so the closest approach is now, 10 m
    others = {1: (0.0, 100.0), 2: (50.0, 50.0), 3: (-50.0, 50.0)}
    plain = _core(4, False, 50.0, 40.0, others).step(1.0)
    core = _core(4, True, 50.0, 40.0, others)
    d = core.step(1.0)
    assert plain.slot_ned_m is not None and d.slot_ned_m is not None
    assert d.slot_ned_m[2] - plain.slot_ned_m[2] == pytest.approx(-25.0, abs=1e-9)
    np.testing.assert_allclose(d.slot_ned_m[:2], plain.slot_ned_m[:2], atol=1e-9)
    (ev,) = [e for e in core.take_events() if e["kind"] == "guard"]
    assert (ev["action"], ev["threat"], ev["sense"]) == ("yield", 2, "up")
    assert ev["closest_m"] == pytest.approx(10.0, abs=0.01) and ev["in_s"] == 0.0
    assert core.counters.guard_yields == 1
    # UAV 2 meeting UAV 4 10 m behind it: UAV 2 has the higher priority and flies on
    high = _core(2, True, 50.0, 50.0, {1: (0.0, 100.0), 4: (50.0, 40.0), 3: (-50.0, 50.0)})
    low = _core(2, False, 50.0, 50.0, {1: (0.0, 100.0), 4: (50.0, 40.0), 3: (-50.0, 50.0)})
    dh, dl = high.step(1.0), low.step(1.0)
    assert dh.slot_ned_m == dl.slot_ned_m
    assert [e for e in high.take_events() if e["kind"] == "guard"] == []


def test_a_follower_yielding_down_gives_up_its_join_layer() -> None:
    """The share of its join layer a follower keeps: all of it unless it yields down, none at
    the full 25 m down, half at 12.5 m on the way back."""
    g = SeparationGuard(enabled=True)
    assert [layer_share(g, dz) for dz in (0.0, -25.0, 12.5, 25.0, 40.0)] == [1, 1, 0.5, 0, 0]
    np.testing.assert_allclose(layer_share(g, np.array([0.0, 12.5, 25.0])), [1.0, 0.5, 0.0])
    # UAV 5 some 560 m from its slot behind UAV 3 (its layer whole: third in line among the
    # UAVs heard, 1, 2, 3 and itself, so 3 x 10 m up), 10 m behind and 5 m below UAV 2:
    # 11.2 m, inside the radius; it yields down, and its slot is 25 m below the plain slot
    # with the layer given up: 30 + 25 m lower
    others = {1: (0.0, 600.0), 2: (50.0, 50.0), 3: (-50.0, 600.0)}
    plain = _core(5, False, 50.0, 40.0, others, up_m=-5.0).step(1.0)
    core = _core(5, True, 50.0, 40.0, others, up_m=-5.0)
    d = core.step(1.0)
    (ev,) = [e for e in core.take_events() if e["kind"] == "guard"]
    assert (ev["threat"], ev["sense"]) == (2, "down")
    assert plain.slot_ned_m is not None and d.slot_ned_m is not None
    assert d.slot_ned_m[2] - plain.slot_ned_m[2] == pytest.approx(30.0 + 25.0, abs=1e-6)


# --- the guard in the batch engine ----------------------------------------------------------
SCENARIOS = Path(__file__).resolve().parent.parent / "mission_files" / "scenarios"


def test_the_batch_engine_yields_the_same_uav_the_same_way() -> None:
    """Two runs of one batch, the guard on in the first only, on hand-placed states: in each,
    UAV 4 (rank 3) 10 m behind UAV 2 (rank 1), all flying east at 20 m/s."""
    sc = load_scenario(SCENARIOS / "v5_straight_east.toml")
    on = dataclasses.replace(
        sc,
        formation=dataclasses.replace(
            sc.formation,
            guidance=sc.formation.guidance.merged({"guard": {"enabled": True}}),
        ),
    )
    run = BatchRun([on, sc], BatchOptions(duration_s=1.0))
    states = np.zeros((10, follow_kernel.STATE_COLS))
    place = {1: (0.0, 100.0), 2: (50.0, 50.0), 3: (-50.0, 50.0), 4: (50.0, 40.0), 5: (-50.0, -40.0)}
    for r in range(2):
        for j, uid in enumerate(sc.ids):
            row = states[r * 5 + j]
            row[0:3] = (*place[uid], -1000.0)
            row[3:6] = (0.0, 20.0, 0.0)
    offsets = run._guarded(1.0, states, states, 0.02)
    dz = offsets[:, 2] - run._offsets[:, 2]
    followers = [sc.ids[i % 5] for i in run._followers]
    assert followers == [2, 3, 4, 5, 2, 3, 4, 5]
    np.testing.assert_array_equal(dz, [0.0, 0.0, -25.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(offsets[:, :2], run._offsets[:, :2])
    assert run.guard_yields.tolist() == [1, 0]
    assert run.guard_yield_s.tolist() == [0.02, 0.0]


def test_the_overtaking_follower_passes_above_in_both_engines() -> None:
    """`v2_overtake`: the follower of a trail pair starts 45 m straight behind its leader,
    15 m/s faster. Without the guard it overshoots its slot (20 m behind) to under 10 m from
    the leader; with it, it yields up once, at its first cycle, and keeps 15 m or more, in
    the in-process engine (the companion's own core) and in the batch engine alike."""
    sc = load_scenario(SCENARIOS / "v2_overtake.toml")
    assert sc.formation.guidance.config().guard.enabled
    off = dataclasses.replace(
        sc,
        formation=dataclasses.replace(
            sc.formation,
            guidance=sc.formation.guidance.merged({"guard": {"enabled": False}}),
        ),
    )
    one = InProcessRun(sc, EngineOptions(duration_s=60.0))
    rep = one.run()
    (bat, bat_off) = BatchRun([sc, off], BatchOptions(duration_s=60.0)).run()
    plain = InProcessRun(off, EngineOptions(duration_s=60.0)).run()
    for r in (rep, bat):
        assert r["guard"]["enabled"] and r["guard"]["yields"] == 1
        assert 5.0 <= r["guard"]["yield_s"] <= 12.0
        assert r["min_separation_m"] >= 15.0
        assert (r["collisions"], r["near_misses"]) == (0, 0)
        assert r["vehicles"][1]["convergence_time_s"] is not None
    assert bat["min_separation_m"] == pytest.approx(rep["min_separation_m"], abs=0.5)
    assert bat["guard"]["yield_s"] == pytest.approx(rep["guard"]["yield_s"], abs=0.1)
    (ev, *_) = [e for e in one.cores[2].take_events() if e["kind"] == "guard"]
    assert (ev["action"], ev["threat"], ev["sense"], ev["t_s"]) == ("yield", 1, "up", 0.02)
    for r in (plain, bat_off):
        assert not r["guard"]["enabled"] and r["guard"]["yields"] == 0
        assert r["min_separation_m"] < 10.0 and r["near_misses"] == 1


def test_the_sitl_report_sums_the_yields_from_the_event_logs() -> None:
    events = [
        {"t_s": 1.0, "kind": "guard_yield", "uav": 2, "detail": ""},
        {"t_s": 3.0, "kind": "peer_lost", "uav": 2, "detail": ""},
        {"t_s": 7.5, "kind": "guard_clear", "uav": 2, "detail": ""},
        {"t_s": 10.0, "kind": "guard_yield", "uav": 3, "detail": ""},
        {"t_s": 12.0, "kind": "guard_clear", "uav": 4, "detail": ""},  # no yield: ignored
    ]
    # UAV 2 yielded 6.5 s; UAV 3 from 10 s to the end, 20 s
    assert guard_summary(events, True, 20.0) == {"enabled": True, "yields": 2, "yield_s": 16.5}
    assert guard_summary([], False, 20.0) == {"enabled": False, "yields": 0, "yield_s": 0.0}


def test_the_float_path_decides_as_the_array_path() -> None:
    """`guard_step_one` (the daemon's) against `guard_step` (the batch engine's) on 200 random
    encounters of 40 cycles each: the same yields, senses, offsets and closest approaches."""
    rng = np.random.default_rng(7)
    yields = 0
    for _ in range(200):
        k = int(rng.integers(1, 6))
        a, b = GuardState.zeros(1), GuardState.zeros(1)
        own = rng.normal(0.0, 30.0, 3)
        vel = np.array([20.0, 0.0, 0.0]) + rng.normal(0.0, 3.0, 3)
        ppos = own + rng.normal(0.0, 25.0, (k, 3))
        pvel = np.array([20.0, 0.0, 0.0]) + rng.normal(0.0, 5.0, (k, 3))
        rank = rng.permutation(6)[: k + 1].astype(float)
        for c in range(40):
            t = 0.1 * c
            pos_now, own_now = ppos + pvel * t, own + vel * t
            arr = guard_step(
                G, a, t, 0.1, own_now[None], vel[None], rank[:1], pos_now[None], pvel[None],
                rank[None, 1:], np.ones((1, k), dtype=bool),
            )  # fmt: skip
            one = guard_step_one(
                G, b, t, 0.1, tuple(own_now), tuple(vel), float(rank[0]),
                [(tuple(p), tuple(v), float(r)) for p, v, r in zip(pos_now, pvel, rank[1:], strict=True)],
            )  # fmt: skip
            for f in ("offset_down_m", "yielding", "started", "ended"):
                assert getattr(one, f) == getattr(arr, f)[0], f
            for f in ("closest_m", "closest_in_s"):
                np.testing.assert_allclose(
                    getattr(one, f), getattr(arr, f)[0], rtol=1e-12, atol=1e-9
                )
            assert (b.sense[0], b.threat[0], b.until_s[0]) == (
                a.sense[0],
                a.threat[0],
                a.until_s[0],
            )
            yields += int(one.started)
    assert yields >= 30  # the encounters do make the guard work
