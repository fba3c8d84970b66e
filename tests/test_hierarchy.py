"""Peer loss state machine on a fake clock, and re-planning of the hierarchy on loss and return."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from swarm_companion.formation import Formation, Slot, TrackingMode, load, v_formation
from swarm_companion.hierarchy import (
    DEFAULT_STATE_TIMEOUT_S,
    RETURN_MIN_OUTAGE_S,
    Assignment,
    HierarchyMonitor,
    PeerState,
    PeerTracker,
    PeerTransition,
    TransitionCause,
    UavAssignment,
    assignment,
)
from swarm_companion.state import Role

ALIVE, LOST, UNKNOWN = PeerState.ALIVE, PeerState.LOST, PeerState.UNKNOWN

# --- the peer state machine --------------------------------------------------------------------


def test_default_timeout_is_half_a_second() -> None:
    assert DEFAULT_STATE_TIMEOUT_S == 0.5
    assert PeerTracker().state_timeout_s == 0.5


def test_stale_state_is_lost_just_after_the_timeout() -> None:
    tracker = PeerTracker()
    assert tracker.on_state(2, 0.0) == [
        PeerTransition(2, 0.0, UNKNOWN, ALIVE, TransitionCause.STATE_SAMPLE, 0.0)
    ]
    assert tracker.tick(0.49) == []
    assert tracker.state_of(2) is ALIVE
    assert tracker.tick(0.5) == []  # an age of exactly the timeout is still fresh
    assert tracker.state_of(2) is ALIVE
    assert tracker.tick(0.51) == [
        PeerTransition(2, 0.51, ALIVE, LOST, TransitionCause.STATE_TIMEOUT, 0.0)
    ]
    assert tracker.state_of(2) is LOST
    assert tracker.tick(0.6) == []  # reported once
    assert tracker.alive_ids() == frozenset()


def test_after_its_own_stall_a_uav_gives_its_peers_one_timeout_to_be_heard() -> None:
    # this UAV's daemon stopped until 3.0 s: without resume its peers would be lost at the first
    # tick after it; with it, each ALIVE one is judged only from 3.0 s on
    tracker = PeerTracker()
    tracker.on_state(2, 0.0)
    tracker.on_state(3, 0.0)
    assert tracker.tick(0.6) == [
        PeerTransition(2, 0.6, ALIVE, LOST, TransitionCause.STATE_TIMEOUT, 0.0),
        PeerTransition(3, 0.6, ALIVE, LOST, TransitionCause.STATE_TIMEOUT, 0.0),
    ]  # both lost
    tracker.on_state(2, 0.7)  # 2 back; 3 stays lost
    tracker.resume(3.0)
    assert tracker.tick(3.0) == [] and tracker.tick(3.5) == []
    assert tracker.states() == {2: ALIVE, 3: LOST}  # a lost peer is not revived by it
    assert tracker.on_state(2, 3.2) == []  # heard again within the grace: never lost
    assert tracker.tick(3.7) == []
    assert tracker.tick(3.71) == [
        PeerTransition(2, 3.71, ALIVE, LOST, TransitionCause.STATE_TIMEOUT, 3.2)
    ]  # silent from its last sample on, it is lost a timeout later as ever
    quiet = PeerTracker()
    quiet.on_state(5, 0.0)
    quiet.resume(3.0)
    assert quiet.tick(3.5) == [] and quiet.state_of(5) is ALIVE
    assert quiet.tick(3.51) == [
        PeerTransition(5, 3.51, ALIVE, LOST, TransitionCause.STATE_TIMEOUT, 3.0)
    ]  # never heard after the stall: lost one timeout after it


def test_a_sample_after_loss_makes_the_peer_alive_again() -> None:
    tracker = PeerTracker()
    tracker.on_state(4, 10.0)
    tracker.tick(10.51)
    assert tracker.on_state(4, 12.0) == [
        PeerTransition(4, 12.0, LOST, ALIVE, TransitionCause.STATE_SAMPLE, 12.0)
    ]
    assert tracker.alive_ids() == frozenset({4})


def test_samples_at_50_hz_keep_the_peer_alive() -> None:
    tracker = PeerTracker()
    events: list[PeerTransition] = []
    for k in range(500):  # 10 s of samples at 50 Hz, ticks in between
        t_s = k * 0.02
        events += tracker.on_state(3, t_s)
        events += tracker.tick(t_s + 0.01)
    assert [(e.new, e.t_s) for e in events] == [(ALIVE, 0.0)]


def test_liveliness_delete_loses_immediately_and_put_brings_back() -> None:
    tracker = PeerTracker()
    assert tracker.on_liveliness(3, True, 0.9) == []  # a token alone is no state to follow
    assert tracker.state_of(3) is UNKNOWN
    tracker.on_state(3, 1.0)
    assert tracker.on_liveliness(3, False, 1.01) == [
        PeerTransition(3, 1.01, ALIVE, LOST, TransitionCause.TOKEN_DELETE, 1.0)
    ]
    # A sample still in flight when the token went does not revive the peer...
    assert tracker.on_state(3, 1.02) == []
    assert tracker.state_of(3) is LOST
    # ...the token coming back does, while the last sample is fresh.
    assert tracker.on_liveliness(3, True, 1.1) == [
        PeerTransition(3, 1.1, LOST, ALIVE, TransitionCause.TOKEN_PUT, 1.02)
    ]


def test_token_back_with_stale_state_waits_for_a_sample() -> None:
    tracker = PeerTracker()
    tracker.on_state(5, 0.0)
    tracker.on_liveliness(5, False, 0.1)
    assert tracker.on_liveliness(5, True, 2.0) == []
    assert tracker.state_of(5) is LOST
    assert tracker.on_state(5, 2.05) == [
        PeerTransition(5, 2.05, LOST, ALIVE, TransitionCause.STATE_SAMPLE, 2.05)
    ]


def test_delete_of_a_never_seen_peer_is_no_transition() -> None:
    tracker = PeerTracker()
    assert tracker.on_liveliness(7, False, 0.0) == []
    assert tracker.state_of(7) is UNKNOWN
    assert tracker.on_state(7, 0.1) == []  # its token is gone: stays UNKNOWN
    assert tracker.states() == {7: UNKNOWN}


def test_timeout_is_configurable_like_ardupilots_three_seconds() -> None:
    tracker = PeerTracker(state_timeout_s=3.0)
    tracker.on_state(2, 100.0)
    assert tracker.tick(102.99) == []
    assert [e.new for e in tracker.tick(103.01)] == [LOST]


def test_tick_reports_every_timed_out_peer_in_id_order() -> None:
    tracker = PeerTracker()
    for uav, t_s in ((5, 0.0), (2, 0.1), (9, 0.3), (3, 0.2)):
        tracker.on_state(uav, t_s)
    events = tracker.tick(0.65)
    assert [(e.uav_id, e.last_sample_t_s) for e in events] == [(2, 0.1), (5, 0.0)]
    assert tracker.states() == {2: LOST, 3: ALIVE, 5: LOST, 9: ALIVE}
    assert tracker.alive_ids() == frozenset({3, 9})


def test_out_of_order_sample_times_do_not_age_the_peer() -> None:
    tracker = PeerTracker()
    tracker.on_state(2, 1.0)
    tracker.on_state(2, 0.7)  # older arrival stamp: the newest one is kept
    assert tracker.tick(1.5) == []
    assert [e.last_sample_t_s for e in tracker.tick(1.51)] == [1.0]


@pytest.mark.parametrize("bad_id", [0, -3, True, "2", 2.0])
def test_bad_ids_are_refused_with_the_value(bad_id: object) -> None:
    tracker = PeerTracker()
    with pytest.raises(ValueError, match=r"uav_id must be a positive integer, got"):
        tracker.on_state(bad_id, 0.0)  # type: ignore[arg-type]


@pytest.mark.parametrize("bad_t", [float("nan"), float("inf"), "1.0", None])
def test_bad_times_are_refused(bad_t: object) -> None:
    with pytest.raises(ValueError, match=r"t_s must be a finite time"):
        PeerTracker().tick(bad_t)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"t_s must be a finite time"):
        PeerTracker().on_liveliness(2, True, bad_t)  # type: ignore[arg-type]


def test_bad_timeout_and_alive_flag_are_refused() -> None:
    with pytest.raises(ValueError, match="state_timeout_s must be positive"):
        PeerTracker(0.0)
    with pytest.raises(ValueError, match="alive must be a bool"):
        PeerTracker().on_liveliness(2, 1, 0.0)  # type: ignore[arg-type]


# --- assignment --------------------------------------------------------------------------------

V5 = v_formation(5, 30.0, 30.0, "alpha")
V9 = v_formation(9, 30.0, 30.0, "alpha")


def table(a: Assignment) -> dict[int, tuple[Role, int | None, tuple[float, float, float]]]:
    return {u: (e.role, e.frontal_id, e.offset_frd_m) for u, e in a.uavs.items()}


def test_all_live_is_the_plan() -> None:
    a = assignment(V5, {1, 2, 3, 4, 5})
    assert a.leader_id == 1
    assert a.new_leader is False
    assert a.lost_ids == frozenset()
    assert table(a) == {
        1: (Role.LEADER, None, (0.0, 0.0, 0.0)),
        2: (Role.FOLLOWER, 1, (-30.0, -30.0, 0.0)),
        3: (Role.FOLLOWER, 1, (-30.0, 30.0, 0.0)),
        4: (Role.FOLLOWER, 2, (-30.0, -30.0, 0.0)),
        5: (Role.FOLLOWER, 3, (-30.0, 30.0, 0.0)),
    }
    assert not any(e.reattached for e in a.uavs.values())
    assert [e.rank for e in a.uavs.values()] == [0, 1, 2, 3, 4]
    assert a.positions_leader_frd_m() == V5.positions_leader_frd_m()


def test_follower_of_a_lost_uav_reattaches_up_its_chain_keeping_its_slot() -> None:
    a = assignment(V5, {1, 3, 4, 5})
    assert table(a)[4] == (Role.FOLLOWER, 1, (-60.0, -60.0, 0.0))
    assert a.uavs[4].reattached is True
    assert a.uavs[5].reattached is False
    assert a.lost_ids == frozenset({2})
    planned = V5.positions_leader_frd_m()
    assert a.positions_leader_frd_m() == {u: planned[u] for u in (1, 3, 4, 5)}


def test_two_lost_in_a_row_are_skipped_together() -> None:
    a = assignment(V9, {1, 2, 3, 5, 7, 8, 9})  # 4 and 6 lost on the left arm
    assert table(a)[8] == (Role.FOLLOWER, 2, (-90.0, -90.0, 0.0))
    planned = V9.positions_leader_frd_m()
    assert a.positions_leader_frd_m() == {u: planned[u] for u in a.uavs}


def test_reattached_slot_is_exact_for_offsets_that_do_not_add_exactly() -> None:
    slots = {
        2: Slot(2, 1, (-30.1, -29.7, 0.3)),
        3: Slot(3, 2, (-30.3, -30.2, -0.1)),
        4: Slot(4, 3, (-29.9, -30.7, 0.7)),
    }
    f = Formation("alpha", (1, 2, 3, 4), slots)
    a = assignment(f, {1, 4})
    assert a.uavs[4].frontal_id == 1
    assert_allclose(a.uavs[4].offset_frd_m, f.offset_from_leader_frd_m(4), rtol=0, atol=1e-12)
    assert_allclose(a.uavs[4].offset_frd_m, (-90.3, -90.6, 0.9), rtol=0, atol=1e-12)


def test_leader_loss_promotes_the_highest_priority_follower() -> None:
    a = assignment(V5, {2, 3, 4, 5})
    assert a.leader_id == 2
    assert a.new_leader is True
    assert table(a) == {
        2: (Role.LEADER, None, (0.0, 0.0, 0.0)),
        3: (Role.FOLLOWER, 2, (0.0, 60.0, 0.0)),  # abreast of the new leader, 60 m right
        4: (Role.FOLLOWER, 2, (-30.0, -30.0, 0.0)),
        5: (Role.FOLLOWER, 3, (-30.0, 30.0, 0.0)),
    }
    assert a.uavs[2].reattached and a.uavs[3].reattached
    assert not a.uavs[4].reattached and not a.uavs[5].reattached
    # The shape is the planned one, translated to the new leader.
    planned = V5.positions_leader_frd_m()
    expected = {u: tuple(np.subtract(planned[u], planned[2])) for u in (2, 3, 4, 5)}
    assert a.positions_leader_frd_m() == expected


def test_leader_and_row_one_left_lost_promote_row_one_right() -> None:
    a = assignment(V5, {3, 4, 5})
    assert (a.leader_id, a.new_leader) == (3, True)
    assert table(a) == {
        3: (Role.LEADER, None, (0.0, 0.0, 0.0)),
        4: (Role.FOLLOWER, 3, (-30.0, -90.0, 0.0)),
        5: (Role.FOLLOWER, 3, (-30.0, 30.0, 0.0)),
    }


def test_leader_tracking_mode_shifts_everyone_to_the_new_leader() -> None:
    f = v_formation(5, 30.0, 30.0, "alpha", TrackingMode.LEADER)
    a = assignment(f, {2, 3, 4, 5})
    assert table(a) == {
        2: (Role.LEADER, None, (0.0, 0.0, 0.0)),
        3: (Role.FOLLOWER, 2, (0.0, 60.0, 0.0)),
        4: (Role.FOLLOWER, 2, (-30.0, -30.0, 0.0)),
        5: (Role.FOLLOWER, 2, (-30.0, 90.0, 0.0)),
    }


def test_rejoin_restores_the_original_assignment_step_by_step() -> None:
    everyone = {1, 2, 3, 4, 5}
    original = assignment(V5, everyone)
    live = set(everyone)
    history = [original]
    for change in (-1, -3, +1, -4, +3, +4):
        if change < 0:
            live.discard(-change)
        else:
            live.add(change)
        history.append(assignment(V5, live))
    assert history[-1] == original
    assert [a.leader_id for a in history] == [1, 2, 2, 1, 1, 1, 1]
    assert history[3].uavs[5].frontal_id == 1  # 3 still lost: 5 rides on the returned leader
    assert history[5].uavs[5].frontal_id == 3  # 3 back: 5 follows it again
    assert history[6].changed_ids(history[5]) == (4,)
    assert original.changed_ids(None) == (1, 2, 3, 4, 5)


def test_nobody_live_and_strangers() -> None:
    empty = assignment(V5, set())
    assert (empty.leader_id, empty.new_leader, dict(empty.uavs)) == (None, False, {})
    assert empty.lost_ids == frozenset({1, 2, 3, 4, 5})
    a = assignment(V5, {5, 42})
    assert a.ignored_ids == frozenset({42})
    assert table(a) == {5: (Role.LEADER, None, (0.0, 0.0, 0.0))}
    assert a.get(42) is None


def test_tracker_and_assignment_together_on_a_fake_clock() -> None:
    """Leader 1 goes silent from 1.0 s to 3.0 s; UAV 2 takes the lead, then hands it back."""
    own_id = 4
    tracker = PeerTracker()
    plan = load_v5()
    current = assignment(plan, {own_id})
    leaders: list[tuple[float, int | None, bool]] = []
    for k in range(250):  # 5 s at 50 Hz
        t_s = round(k * 0.02, 10)
        for peer in (1, 2, 3, 5):
            if peer == 1 and 1.0 < t_s < 3.0:
                continue
            tracker.on_state(peer, t_s)
        events = tracker.tick(t_s)
        new = assignment(plan, tracker.alive_ids() | {own_id})
        if new != current or events:
            leaders.append((t_s, new.leader_id, new.new_leader))
        current = new
    assert leaders == [(0.0, 1, False), (1.52, 2, True), (3.0, 1, False)]
    assert current == assignment(plan, {1, 2, 3, 4, 5})


def load_v5() -> Formation:
    return load(Path(__file__).resolve().parents[1] / "mission_files" / "formations" / "v5.toml")


# --- properties over any subset of live UAVs ----------------------------------------------------


def check_invariants(f: Formation, live: set[int]) -> None:
    a = assignment(f, live)
    members = [u for u in f.priority if u in live]
    assert list(a.uavs) == members
    if not members:
        assert a.leader_id is None
        return
    leader = members[0]
    assert a.leader_id == leader
    assert a.new_leader == (leader != f.leader_id)
    assert [u for u, e in a.uavs.items() if e.role is Role.LEADER] == [leader]
    for uav, entry in a.uavs.items():
        if uav == leader:
            continue
        assert entry.frontal_id is not None
        assert entry.frontal_id in a.uavs  # follows a live UAV
        assert f.rank_of(entry.frontal_id) < f.rank_of(uav)  # of higher priority
        hops, current = 0, uav
        while current != leader:
            frontal = a.uavs[current].frontal_id
            assert frontal is not None
            current = frontal
            hops += 1
            assert hops <= len(members)
    planned = f.positions_leader_frd_m()
    got = a.positions_leader_frd_m()
    for uav in members:
        assert_allclose(got[uav], np.subtract(planned[uav], planned[leader]), rtol=0, atol=1e-9)
    if len(members) > 1:
        pos = np.array([got[u] for u in members])
        gaps = [np.linalg.norm(p - q) for p, q in itertools.combinations(pos, 2)]
        assert min(gaps) >= f.min_separation_m - 1e-9


@settings(max_examples=300, deadline=None)
@given(
    count=st.integers(1, 16),
    back_m=st.floats(10.0, 80.0),
    side_m=st.floats(10.0, 80.0),
    mode=st.sampled_from(list(TrackingMode)),
    data=st.data(),
)
def test_any_live_subset_of_a_v_keeps_chains_and_positions(
    count: int, back_m: float, side_m: float, mode: TrackingMode, data: st.DataObject
) -> None:
    f = v_formation(count, back_m, side_m, "alpha", mode)
    live = set(data.draw(st.sets(st.sampled_from(f.priority))))
    check_invariants(f, live)


@st.composite
def tree_formations(draw: st.DrawFn) -> Formation:
    """Random hierarchies: distinct grid cells 12 m apart, any higher-priority frontal UAV."""
    n = draw(st.integers(1, 12))
    ids = draw(st.lists(st.integers(1, 200), min_size=n, max_size=n, unique=True))
    cells = draw(
        st.lists(
            st.tuples(st.integers(-6, 0), st.integers(-6, 6), st.integers(-1, 1)),
            min_size=n,
            max_size=n,
            unique=True,
        )
    )
    pos = {u: (12.0 * c[0], 12.0 * c[1], 12.0 * c[2]) for u, c in zip(ids, cells, strict=True)}
    slots: dict[int, Slot] = {}
    for k in range(1, n):
        frontal = ids[draw(st.integers(0, k - 1))]
        (x, y, z), (fx, fy, fz) = pos[ids[k]], pos[frontal]
        slots[ids[k]] = Slot(ids[k], frontal, (x - fx, y - fy, z - fz))
    return Formation("alpha", tuple(ids), slots)


@settings(max_examples=300, deadline=None)
@given(f=tree_formations(), data=st.data())
def test_any_live_subset_of_any_hierarchy_keeps_chains_and_positions(
    f: Formation, data: st.DataObject
) -> None:
    live = set(data.draw(st.sets(st.sampled_from(f.priority))))
    check_invariants(f, live)


def test_every_subset_of_the_v5_is_consistent() -> None:
    subsets = [set(c) for r in range(6) for c in itertools.combinations(range(1, 6), r)]
    assert len(subsets) == 32
    for live in subsets:
        check_invariants(V5, live)


# --- the monitor: tracker and assignment for one UAV ------------------------------------------


def test_monitor_replans_on_loss_and_return_of_the_frontal_uav() -> None:
    monitor = HierarchyMonitor(V5, own_id=4)
    own = monitor.own()
    assert own is not None and own.role is Role.LEADER  # alone so far
    first = monitor.on_state(2, 0.0)
    assert first.changed_ids == (2, 4)
    assert monitor.own() == UavAssignment(4, Role.FOLLOWER, 2, (-30.0, -30.0, 0.0), 3, False)
    monitor.on_state(1, 0.0)
    assert monitor.assignment.leader_id == 1
    assert monitor.on_state(1, 0.3).changed_ids == ()
    # 2 goes: its token is deleted, 4 re-attaches to the leader at once.
    update = monitor.on_liveliness(2, False, 0.31)
    assert [t.new for t in update.transitions] == [LOST]
    assert update.changed_ids == (4,)
    assert monitor.own() == UavAssignment(4, Role.FOLLOWER, 1, (-60.0, -60.0, 0.0), 3, True)
    # Nothing new until the leader's samples go stale too.
    assert monitor.tick(0.8).changed_ids == ()
    stale = monitor.tick(0.81)
    assert [(t.uav_id, t.cause) for t in stale.transitions] == [(1, TransitionCause.STATE_TIMEOUT)]
    assert stale.assignment.leader_id == 4 and stale.assignment.new_leader
    # Both come back: the plan is restored.
    monitor.on_liveliness(2, True, 1.0)
    monitor.on_state(2, 1.0)
    back = monitor.on_state(1, 1.02)
    assert back.assignment == assignment(V5, {1, 2, 4})
    assert monitor.own() == UavAssignment(4, Role.FOLLOWER, 2, (-30.0, -30.0, 0.0), 3, False)


def test_monitor_takes_a_new_plan_and_keeps_peer_states() -> None:
    monitor = HierarchyMonitor(V5, own_id=6)
    assert monitor.own() is None  # not in the five-UAV plan
    for peer in (1, 2, 4):
        monitor.on_state(peer, 0.0)
    update = monitor.set_formation(V9)
    assert update.transitions == ()
    assert monitor.formation is V9
    assert monitor.own() == UavAssignment(6, Role.FOLLOWER, 4, (-30.0, -30.0, 0.0), 5, False)
    assert update.assignment.lost_ids == frozenset({3, 5, 7, 8, 9})


# --- a UAV back from a loss leads no one until it is in its slot ---------------------------------


def test_a_returning_middle_uav_is_skipped_by_the_one_behind_it() -> None:
    """V5 (30 m back, 30 m out per row): UAV 2 back but not yet in its slot. It follows the
    leader at its own slot; UAV 4, planned behind it, follows the leader at the two rows'
    offsets summed, as while 2 was lost; priority order and ranks are kept."""
    a = assignment(V5, {1, 2, 3, 4, 5}, returning_ids={2})
    assert list(a.uavs) == [1, 2, 3, 4, 5] and (a.leader_id, a.new_leader) == (1, False)
    assert a.uavs[2] == UavAssignment(2, Role.FOLLOWER, 1, (-30.0, -30.0, 0.0), 1, True)
    assert a.uavs[4] == UavAssignment(4, Role.FOLLOWER, 1, (-60.0, -60.0, 0.0), 3, True)
    assert a.uavs[5] == assignment(V5, {1, 2, 3, 4, 5}).uavs[5]
    assert a.lost_ids == frozenset()
    # settled: the plan
    assert assignment(V5, {1, 2, 3, 4, 5}, returning_ids=()) == assignment(V5, {1, 2, 3, 4, 5})


def test_a_returning_planned_leader_follows_the_acting_one_until_it_is_back() -> None:
    """UAV 1 back: UAV 2 keeps the lead; 1 flies to where its place is in 2's frame, 30 m
    ahead and 30 m to the right (the V's offsets of 2, negated); 3, planned behind 1, follows
    2 at 60 m to its right; 4 behind 2 as planned."""
    a = assignment(V5, {1, 2, 3, 4, 5}, returning_ids={1})
    assert (a.leader_id, a.new_leader) == (2, True)
    assert a.uavs[1] == UavAssignment(1, Role.FOLLOWER, 2, (30.0, 30.0, 0.0), 0, True)
    assert a.uavs[2].role is Role.LEADER
    assert a.uavs[3] == UavAssignment(3, Role.FOLLOWER, 2, (0.0, 60.0, 0.0), 2, True)
    assert a.uavs[4] == UavAssignment(4, Role.FOLLOWER, 2, (-30.0, -30.0, 0.0), 3, False)
    assert a.positions_leader_frd_m()[1] == (30.0, 30.0, 0.0)
    # nobody settled (all returning): none is taken as returning
    assert assignment(V5, {1, 2}, returning_ids={1, 2}) == assignment(V5, {1, 2})


@settings(max_examples=300, deadline=None)
@given(f=tree_formations(), data=st.data())
def test_returning_uavs_are_in_no_chain_and_every_slot_stays_put(
    f: Formation, data: st.DataObject
) -> None:
    """Any hierarchy, any live set, any returning subset of it: chains of settled UAVs pass
    through settled UAVs only, returning UAVs follow a settled one, and every live UAV's place
    in the acting leader's frame is its planned one, moved with the acting leader."""
    live = set(data.draw(st.sets(st.sampled_from(f.priority))))
    back = set(data.draw(st.sets(st.sampled_from(sorted(live)))) if live else set())
    a = assignment(f, live, back)
    if not live or not live - back:
        assert a == assignment(f, live)
        return
    assert list(a.uavs) == [u for u in f.priority if u in live]
    assert a.leader_id not in back
    for uav, entry in a.uavs.items():
        if uav != a.leader_id:
            assert entry.role is Role.FOLLOWER and entry.frontal_id not in back
    planned = f.positions_leader_frd_m()
    got = a.positions_leader_frd_m()
    for uav in live:
        assert_allclose(got[uav], np.subtract(planned[uav], planned[a.leader_id]), atol=1e-9)


def test_the_monitor_marks_a_peer_back_from_a_loss_as_returning_until_settled() -> None:
    monitor = HierarchyMonitor(V5, own_id=4)
    for peer in (1, 2, 3, 5):
        monitor.on_state(peer, 0.0)
    assert monitor.returning == {}  # first seen: settled at once (the gathering)
    monitor.on_liveliness(2, False, 0.1)  # 2's companion ends; 4 re-attaches to 1
    assert monitor.own() == UavAssignment(4, Role.FOLLOWER, 1, (-60.0, -60.0, 0.0), 3, True)
    monitor.on_liveliness(2, True, 5.0)
    back = monitor.on_state(2, 5.0)
    assert monitor.returning == {2: 5.0}
    assert back.changed_ids == (2,)  # 4 stays on the leader
    assert monitor.own() == UavAssignment(4, Role.FOLLOWER, 1, (-60.0, -60.0, 0.0), 3, True)
    settled = monitor.settle(2)
    assert settled.changed_ids == (2, 4) and monitor.returning == {}
    assert monitor.own() == UavAssignment(4, Role.FOLLOWER, 2, (-30.0, -30.0, 0.0), 3, False)
    assert monitor.settle(2).changed_ids == ()  # not returning: nothing to do
    # lost again while returning: no longer returning
    monitor.on_liveliness(2, False, 6.0)
    monitor.on_liveliness(2, True, 7.0)
    monitor.on_state(2, 7.0)
    assert monitor.returning == {2: 7.0}
    monitor.on_liveliness(2, False, 7.5)
    assert monitor.returning == {}


def test_peers_heard_again_by_a_uav_that_heard_no_one_are_not_returning() -> None:
    """UAV 4 cut off (everyone lost by the state timeout at 0.51 s): when it hears them again
    it was the one away, so those heard within a state timeout of the first are settled."""
    monitor = HierarchyMonitor(V5, own_id=4)
    for peer in (1, 2, 3, 5):
        monitor.on_state(peer, 0.0)
    assert len(monitor.tick(0.51).transitions) == 4
    monitor.on_state(2, 3.0)
    monitor.on_state(1, 3.1)
    monitor.on_state(3, 3.5)  # a state timeout after the first: settled too
    assert monitor.returning == {}
    monitor.on_state(5, 3.51)  # later than that: the others were here, 5 was the one away
    assert monitor.returning == {5: 3.51}
    assert monitor.own() == UavAssignment(4, Role.FOLLOWER, 2, (-30.0, -30.0, 0.0), 3, False)


def test_a_peer_lost_for_less_than_a_second_is_not_returning() -> None:
    """As once at a SITL start-up: the leader's states stall past the 0.5 s timeout (lost at
    0.51 s) and come again 0.05 s later. It never left its place, so it leads at once; lost
    for 1.0 s (RETURN_MIN_OUTAGE_S) or more, it would be returning (and a planned leader kept
    from the lead until the rule's time limit)."""
    monitor = HierarchyMonitor(V5, own_id=2)
    for peer in (1, 3, 4, 5):
        monitor.on_state(peer, 0.0)
    for peer in (3, 4, 5):
        monitor.on_state(peer, 0.5)
    lost = monitor.tick(0.51)
    assert [(tr.uav_id, tr.new) for tr in lost.transitions] == [(1, PeerState.LOST)]
    assert monitor.own() is not None and monitor.own().role is Role.LEADER  # promoted
    monitor.on_state(1, 0.56)
    assert monitor.returning == {}
    assert monitor.own() == UavAssignment(2, Role.FOLLOWER, 1, (-30.0, -30.0, 0.0), 1, False)
    # lost again and back after exactly RETURN_MIN_OUTAGE_S: returning this time
    for peer in (3, 4, 5):
        monitor.on_state(peer, 1.0)
    assert [tr.uav_id for tr in monitor.tick(1.07).transitions] == [1]
    monitor.on_state(1, 1.07 + RETURN_MIN_OUTAGE_S)
    assert monitor.returning == {1: pytest.approx(2.07)}


def test_a_returning_peer_that_stalls_again_is_still_returning() -> None:
    """As in a clean-clone SITL run: UAV 2's restarted companion is heard at 35.29 s, its
    states stall past the state timeout (lost at 35.80 s) and come again at 35.90 s. A gap of
    0.1 s alone would not make it returning (RETURN_MIN_OUTAGE_S), but it had not been back in
    its slot: it stays returning, since 35.29 s (its time limit runs on), and UAV 4 keeps
    following the leader until it is settled."""
    monitor = HierarchyMonitor(V5, own_id=4)
    for peer in (1, 2, 3, 5):
        monitor.on_state(peer, 0.0)
    monitor.on_liveliness(2, False, 15.0)  # the companion killed
    monitor.on_liveliness(2, True, 35.29)
    monitor.on_state(2, 35.29)
    assert monitor.returning == {2: 35.29}
    for peer in (1, 3, 5):
        monitor.on_state(peer, 35.79)
    lost = monitor.tick(35.80)  # 0.51 s after 2's last state
    assert [(tr.uav_id, tr.new) for tr in lost.transitions] == [(2, PeerState.LOST)]
    assert monitor.returning == {}
    monitor.on_state(2, 35.90)
    assert monitor.returning == {2: 35.29}
    assert monitor.own() == UavAssignment(4, Role.FOLLOWER, 1, (-60.0, -60.0, 0.0), 3, True)
    monitor.settle(2)
    assert monitor.own() == UavAssignment(4, Role.FOLLOWER, 2, (-30.0, -30.0, 0.0), 3, False)
    # settled, then a short stall: not returning (RETURN_MIN_OUTAGE_S), it is where it was
    for peer in (1, 3, 5):
        monitor.on_state(peer, 36.40)
    monitor.tick(36.41)
    monitor.on_state(2, 36.50)
    assert monitor.returning == {}
    assert monitor.own() == UavAssignment(4, Role.FOLLOWER, 2, (-30.0, -30.0, 0.0), 3, False)
    # back from a real loss, then lost again while returning for 60 s (not a stall): returning
    # since its new return, so its time limit is not already used up by the first one
    monitor.on_liveliness(2, False, 40.0)
    monitor.on_liveliness(2, True, 45.0)
    monitor.on_state(2, 45.0)
    assert monitor.returning == {2: 45.0}
    monitor.on_liveliness(2, False, 46.0)
    monitor.on_liveliness(2, True, 106.0)
    monitor.on_state(2, 106.0)
    assert monitor.returning == {2: 106.0}
