"""Peer loss detection and re-planning of the hierarchy when UAVs are lost or come back.

Two pure pieces, no I/O and no clock reads (every time is passed in, on the daemon's time base,
which follows the autopilot's clock so it scales with the simulator's speed-up):

* :class:`PeerTracker`, an explicit per-peer state machine fed with state-sample arrivals,
  Zenoh liveliness PUT/DELETE and clock ticks, emitting typed :class:`PeerTransition` events;
* :func:`assignment`, which maps a :class:`~swarm_companion.formation.Formation` and the set of
  live UAVs to each live UAV's role, effective frontal UAV and effective slot offset.
* :class:`HierarchyMonitor`, the two together for one UAV: feed it what arrives, read the
  current assignment and what each input changed.

Peer state machine
------------------
A peer is ALIVE when (a) a state sample arrived no longer than ``state_timeout_s`` ago and (b) its
liveliness token is not known to be gone. It is UNKNOWN until it is first ALIVE, and LOST whenever
it stops being ALIVE after that. Every input re-evaluates the rule for the peer it concerns, and
:meth:`PeerTracker.tick` re-evaluates every peer:

========  ==========================================  ========  ==================
from      input                                       to        cause
========  ==========================================  ========  ==================
UNKNOWN   state sample, token not gone                ALIVE     STATE_SAMPLE
LOST      state sample, token not gone                ALIVE     STATE_SAMPLE
LOST      token PUT, last sample still fresh          ALIVE     TOKEN_PUT
ALIVE     token DELETE                                LOST      TOKEN_DELETE
ALIVE     tick with last sample older than timeout    LOST      STATE_TIMEOUT
========  ==========================================  ========  ==================

When the own daemon has not run for a while (a stopped process, a suspended computer), the
peers' silence over that time says nothing about them: `PeerTracker.resume` gives every ALIVE
peer one state timeout from then to be heard again.

A sample is fresh while ``t_s - last_sample_t_s <= state_timeout_s`` (so with the 0.5 s default a
peer last heard at 0.0 s is ALIVE at 0.5 s and LOST at any later tick). After a token DELETE,
samples alone do not revive the peer (a late sample in flight must not flap it back): the token has
to come back. The token lease alone is not enough either, as Zenoh detects a silent peer only after
its transport lease, hence the state timeout. The 0.5 s default is 25 missed samples at 50 Hz;
ArduPilot's GCS failsafe uses 3 s (FS_GCS_TIMEOUT) and Paparazzi's formation module 2 s, both for
slower links than a formation needs.

Re-planning
-----------
A follower whose frontal UAV is lost re-attaches to the next live UAV up its chain, with the
offsets along the skipped part of the chain summed, so its slot stays where it was in the leader
frame. When the leader is lost, the highest-priority live UAV leads (``new_leader``) and every
follower left without a live UAV up its chain attaches to it with an offset equal to the
difference of their leader-frame positions, so the whole shape is kept, translated to the new
leader. When a UAV comes back it takes its original rank and flies to its slot behind its
planned frontal UAV again (or the first live one up its chain).

A UAV that comes back after being lost (LOST to ALIVE: a restarted companion, a healed link) may be
far from its slot, and a follower that re-attached to it at once would be pulled out of the
formation after it. So a *returning* UAV leads no one until it is back: the others' chains skip it,
as they did while it was lost, and its own frontal is its first settled ancestor (the acting leader,
with the difference of the two leader-frame positions, when it is the planned leader). The monitor
marks a peer returning on its LOST to ALIVE transition (unless the own UAV heard no one until a
state timeout before: then it was the one cut off, and the others come back as they were; or unless
it was lost for less than `RETURN_MIN_OUTAGE_S`: a peer whose states only stalled that briefly, its
companion flying on, is where it was, and a planned leader so marked would be kept from the lead
until the rule's time limit, as one that flapped at start-up once was, for two minutes; but a peer
lost again while it was returning, as a restarted companion's first states may stall on a loaded
computer, is returning again however short the gap, since its first return (since the new one after
a real outage): it has not been seen in its slot); the caller, who knows where the aircraft are,
says when it is *settled* (back within a radius of its slot, or after a time limit) with
:meth:`HierarchyMonitor.settle`. Every UAV judges this from the same broadcast states, so they agree
without talking, up to a sample's delay. The own UAV is always settled in its own view. A UAV seen
for the first time (UNKNOWN to ALIVE, as at the start, when the formation is still to be gathered)
is settled at once.
"""

from __future__ import annotations

import enum
import math
import types
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from swarm_companion.formation import Formation, Vec3
from swarm_companion.state import Role

DEFAULT_STATE_TIMEOUT_S = 0.5
"""Default state staleness timeout, s (ArduPilot uses 3 s, Paparazzi 2 s; see module doc)."""
RETURN_MIN_OUTAGE_S = 1.0
"""A peer lost for less than this (from its loss to its return, s) is not *returning*. A
companion restarted, a frozen computer or a cut link silence a UAV for longer; a link that only
stalls (a burst of loss, a slow start-up) does not move it from its slot."""


class PeerState(enum.Enum):
    """What this UAV believes about a peer."""

    UNKNOWN = "unknown"
    """Never seen alive."""
    ALIVE = "alive"
    """Fresh state and liveliness token not gone."""
    LOST = "lost"
    """Was alive, then its token went or its state went stale."""


class TransitionCause(enum.Enum):
    """The input that caused a peer transition."""

    STATE_SAMPLE = "state_sample"
    TOKEN_PUT = "token_put"
    TOKEN_DELETE = "token_delete"
    STATE_TIMEOUT = "state_timeout"


class _Token(enum.Enum):
    UNSEEN = "unseen"
    PRESENT = "present"
    GONE = "gone"


@dataclass(frozen=True)
class PeerTransition:
    """One peer state change at ``t_s`` (daemon time base, s)."""

    uav_id: int
    t_s: float
    old: PeerState
    new: PeerState
    cause: TransitionCause
    last_sample_t_s: float | None
    """Arrival time of the peer's latest state sample, s, or None if none arrived yet."""


@dataclass
class _Peer:
    state: PeerState = PeerState.UNKNOWN
    last_sample_t_s: float | None = None
    token: _Token = _Token.UNSEEN


def _check_id(uav_id: object) -> int:
    if isinstance(uav_id, bool) or not isinstance(uav_id, int) or uav_id <= 0:
        raise ValueError(f"uav_id must be a positive integer, got {uav_id!r}")
    return uav_id


def _check_time(t_s: object) -> float:
    if isinstance(t_s, bool) or not isinstance(t_s, int | float) or not math.isfinite(t_s):
        raise ValueError(f"t_s must be a finite time in seconds, got {t_s!r}")
    return float(t_s)


class PeerTracker:
    """Per-peer UNKNOWN / ALIVE / LOST state machine on a caller-supplied clock.

    Each method returns the transitions it caused, in order, and never reads a clock. Times are
    arrival times on the receiver's time base (not the sender's stamps: aircraft clocks differ).
    """

    def __init__(self, state_timeout_s: float = DEFAULT_STATE_TIMEOUT_S) -> None:
        timeout = _check_time(state_timeout_s)
        if timeout <= 0.0:
            raise ValueError(f"state_timeout_s must be positive, got {state_timeout_s!r}")
        self._timeout_s = timeout
        self._peers: dict[int, _Peer] = {}

    @property
    def state_timeout_s(self) -> float:
        """Staleness timeout, s."""
        return self._timeout_s

    def _evaluate(
        self, uav_id: int, peer: _Peer, t_s: float, cause: TransitionCause
    ) -> list[PeerTransition]:
        fresh = peer.last_sample_t_s is not None and t_s - peer.last_sample_t_s <= self._timeout_s
        if fresh and peer.token is not _Token.GONE:
            target = PeerState.ALIVE
        elif peer.state is PeerState.UNKNOWN:
            target = PeerState.UNKNOWN
        else:
            target = PeerState.LOST
        if target is peer.state:
            return []
        transition = PeerTransition(uav_id, t_s, peer.state, target, cause, peer.last_sample_t_s)
        peer.state = target
        return [transition]

    def on_state(self, uav_id: int, t_s: float) -> list[PeerTransition]:
        """A state sample from ``uav_id`` arrived at ``t_s``, s."""
        uav_id, t_s = _check_id(uav_id), _check_time(t_s)
        peer = self._peers.setdefault(uav_id, _Peer())
        if peer.last_sample_t_s is None or t_s > peer.last_sample_t_s:
            peer.last_sample_t_s = t_s
        return self._evaluate(uav_id, peer, t_s, TransitionCause.STATE_SAMPLE)

    def on_liveliness(self, uav_id: int, alive: bool, t_s: float) -> list[PeerTransition]:
        """The liveliness token of ``uav_id`` appeared (``alive``) or went, at ``t_s``, s."""
        uav_id, t_s = _check_id(uav_id), _check_time(t_s)
        if not isinstance(alive, bool):
            raise ValueError(f"alive must be a bool, got {alive!r}")
        peer = self._peers.setdefault(uav_id, _Peer())
        peer.token = _Token.PRESENT if alive else _Token.GONE
        cause = TransitionCause.TOKEN_PUT if alive else TransitionCause.TOKEN_DELETE
        return self._evaluate(uav_id, peer, t_s, cause)

    def tick(self, t_s: float) -> list[PeerTransition]:
        """Advance the clock to ``t_s``, s: peers whose last sample is too old become LOST."""
        t_s = _check_time(t_s)
        events: list[PeerTransition] = []
        for uav_id in sorted(self._peers):
            events += self._evaluate(
                uav_id, self._peers[uav_id], t_s, TransitionCause.STATE_TIMEOUT
            )
        return events

    def resume(self, t_s: float) -> None:
        """This UAV's own daemon did not run until ``t_s`` (stopped, suspended): a peer's silence
        over that time is no evidence, since nothing could be heard. Every ALIVE peer's last
        arrival moves up to ``t_s``, so it is judged only if it stays silent for a state timeout
        from now. No transitions."""
        t_s = _check_time(t_s)
        for peer in self._peers.values():
            if peer.state is PeerState.ALIVE and peer.last_sample_t_s is not None:
                peer.last_sample_t_s = max(peer.last_sample_t_s, t_s)

    def state_of(self, uav_id: int) -> PeerState:
        """Current state of a peer (UNKNOWN if never heard of)."""
        peer = self._peers.get(_check_id(uav_id))
        return PeerState.UNKNOWN if peer is None else peer.state

    def states(self) -> dict[int, PeerState]:
        """Current state of every peer heard of."""
        return {u: p.state for u, p in sorted(self._peers.items())}

    def alive_ids(self) -> frozenset[int]:
        """Ids of the peers currently ALIVE."""
        return frozenset(u for u, p in self._peers.items() if p.state is PeerState.ALIVE)


@dataclass(frozen=True)
class UavAssignment:
    """One live UAV's effective place in the hierarchy."""

    uav_id: int
    role: Role
    """LEADER or FOLLOWER (the wire enum of :mod:`swarm_companion.state`)."""
    frontal_id: int | None
    """The UAV to follow, or None for the leader."""
    offset_frd_m: Vec3
    """Slot offset in the frontal UAV's FRD frame (x fwd, y right, z down), m; zeros for the leader."""
    rank: int
    """Rank in the formation's priority order (0 = the planned leader)."""
    reattached: bool
    """True when ``frontal_id`` or ``role`` differs from the formation plan."""


@dataclass(frozen=True)
class Assignment:
    """Roles, frontal UAVs and slot offsets of the live members of a formation."""

    swarm: str
    leader_id: int | None
    """The acting leader, or None when no member is live."""
    new_leader: bool
    """True when the planned leader is lost and ``leader_id`` took over (it must fly on: AUTO on
    the leader's mission, or hold course and altitude)."""
    uavs: Mapping[int, UavAssignment]
    """Live members by id, in priority order."""
    lost_ids: frozenset[int]
    """Members of the formation that are not live."""
    ignored_ids: frozenset[int] = field(default_factory=frozenset)
    """Live ids given that are not in the formation."""

    def __hash__(self) -> int:
        return hash((self.leader_id, tuple(self.uavs.values()), self.lost_ids))

    def get(self, uav_id: int) -> UavAssignment | None:
        """The assignment of ``uav_id``, or None if it is not a live member."""
        return self.uavs.get(uav_id)

    def positions_leader_frd_m(self) -> dict[int, Vec3]:
        """Each live UAV's slot in the acting leader's FRD frame, m, along the effective chains."""
        positions: dict[int, Vec3] = {}

        def place(uav_id: int) -> Vec3:
            # a returning planned leader follows a lower-priority UAV: not priority order
            if uav_id not in positions:
                entry = self.uavs[uav_id]
                if entry.frontal_id is None:
                    positions[uav_id] = (0.0, 0.0, 0.0)
                else:
                    base = place(entry.frontal_id)
                    positions[uav_id] = (
                        base[0] + entry.offset_frd_m[0],
                        base[1] + entry.offset_frd_m[1],
                        base[2] + entry.offset_frd_m[2],
                    )
            return positions[uav_id]

        for uav_id in self.uavs:
            place(uav_id)
        return positions

    def changed_ids(self, previous: Assignment | None) -> tuple[int, ...]:
        """Live UAVs whose role, frontal UAV or offset differ from ``previous``."""
        if previous is None:
            return tuple(self.uavs)
        return tuple(u for u, a in self.uavs.items() if previous.uavs.get(u) != a)


def assignment(
    formation: Formation, live_ids: Iterable[int], returning_ids: Iterable[int] = ()
) -> Assignment:
    """Effective hierarchy for the live members of ``formation``.

    ``live_ids`` are the UAVs to plan for (the daemon passes its own id plus the ALIVE peers).
    Each live follower's frontal UAV is its first live ancestor in the planned chain, with the
    planned offsets summed along the skipped links; if no ancestor is live (the planned leader and
    everyone between are lost) it follows the acting leader with the difference of the two
    leader-frame positions. The acting leader is the highest-priority live member.

    ``returning_ids`` (live UAVs back from a loss, not yet in their slots) are skipped in every
    chain as if lost, and each follows its own first settled ancestor the same way, as a
    follower, the planned leader included; ``uavs`` stays in priority order. If no live member
    is settled, none is taken as returning.
    """
    live = frozenset(live_ids)
    back = frozenset(u for u in returning_ids if u in live and u in formation)
    if back and not any(u in live and u not in back for u in formation.priority):
        back = frozenset()
    if back:
        return _with_returning(formation, live, back)
    members = [u for u in formation.priority if u in live]
    ignored = frozenset(u for u in live if u not in formation)
    lost = frozenset(u for u in formation.priority if u not in live)
    if not members:
        return Assignment(formation.swarm, None, False, types.MappingProxyType({}), lost, ignored)
    acting = members[0]
    entries: dict[int, UavAssignment] = {
        acting: UavAssignment(
            acting,
            Role.LEADER,
            None,
            (0.0, 0.0, 0.0),
            formation.rank_of(acting),
            acting != formation.leader_id,
        )
    }
    for uav in members[1:]:
        slot = formation.slots[uav]
        frontal, offset = _first_live_above(formation, uav, live, acting)
        entries[uav] = UavAssignment(
            uav,
            Role.FOLLOWER,
            frontal,
            offset,
            formation.rank_of(uav),
            frontal != slot.frontal_id,
        )
    return Assignment(
        formation.swarm,
        acting,
        acting != formation.leader_id,
        types.MappingProxyType(entries),
        lost,
        ignored,
    )


def _first_live_above(
    formation: Formation, uav: int, live: frozenset[int], acting: int
) -> tuple[int, Vec3]:
    """The first UAV of ``live`` up ``uav``'s planned chain and the planned offsets summed
    along the way; if there is none (the planned leader and everyone between are not in
    ``live``, or ``uav`` is the planned leader), ``acting`` and the difference of the two
    leader-frame positions."""
    current, offset = uav, (0.0, 0.0, 0.0)
    while current != formation.leader_id:
        up = formation.slots[current]
        offset = (
            offset[0] + up.offset_frd_m[0],
            offset[1] + up.offset_frd_m[1],
            offset[2] + up.offset_frd_m[2],
        )
        current = up.frontal_id
        if current in live:
            return current, offset
    own = formation.offset_from_leader_frd_m(uav)
    top = formation.offset_from_leader_frd_m(acting)
    return acting, (own[0] - top[0], own[1] - top[1], own[2] - top[2])


def _with_returning(formation: Formation, live: frozenset[int], back: frozenset[int]) -> Assignment:
    """`assignment` with the returning UAVs ``back`` out of everyone's chain."""
    settled = assignment(formation, live - back)
    acting = settled.leader_id
    assert acting is not None
    entries = dict(settled.uavs)
    for uav in back:
        current, offset = _first_live_above(formation, uav, frozenset(settled.uavs), acting)
        entries[uav] = UavAssignment(
            uav, Role.FOLLOWER, current, offset, formation.rank_of(uav), True
        )
    ordered = {u: entries[u] for u in formation.priority if u in entries}
    return Assignment(
        formation.swarm,
        acting,
        acting != formation.leader_id,
        types.MappingProxyType(ordered),
        settled.lost_ids - back,
        settled.ignored_ids,
    )


@dataclass(frozen=True)
class HierarchyUpdate:
    """What one input changed: peer transitions and, if it moved, the new assignment."""

    transitions: tuple[PeerTransition, ...]
    assignment: Assignment
    """The assignment after this input (the same object as before when nothing moved)."""
    changed_ids: tuple[int, ...]
    """Live UAVs whose role, frontal UAV or offset changed with this input (empty if none)."""


class HierarchyMonitor:
    """A :class:`PeerTracker` and the assignment it implies, for one UAV of the formation.

    The own UAV (``own_id``) always counts as live; its own state samples need not be fed.
    """

    def __init__(
        self,
        formation: Formation,
        own_id: int,
        state_timeout_s: float = DEFAULT_STATE_TIMEOUT_S,
    ) -> None:
        self._own_id = _check_id(own_id)
        self._tracker = PeerTracker(state_timeout_s)
        self._formation = formation
        self._assignment = assignment(formation, {self._own_id})
        self._returning: dict[int, float] = {}  # peers back from a loss: since when, s
        self._lost_at: dict[int, float] = {}  # peers lost: when, s
        self._lost_returning: dict[int, float] = {}  # peers lost while returning: since when, s
        self._alive: set[int] = set()  # the ALIVE peers after the last input
        self._alone_end_s = -math.inf  # when this UAV last began to hear someone again, s

    @property
    def formation(self) -> Formation:
        """The plan in use."""
        return self._formation

    @property
    def assignment(self) -> Assignment:
        """The current assignment."""
        return self._assignment

    @property
    def tracker(self) -> PeerTracker:
        """The peer state machine (read its states; feed it through this monitor)."""
        return self._tracker

    def own(self) -> UavAssignment | None:
        """The own UAV's place, or None when it is not in the formation."""
        return self._assignment.get(self._own_id)

    @property
    def returning(self) -> Mapping[int, float]:
        """Peers back from a loss and not yet settled in their slots: since when, s."""
        return types.MappingProxyType(self._returning)

    @property
    def any_returning(self) -> bool:
        """Whether any peer is returning (the per-cycle check: no mapping built)."""
        return bool(self._returning)

    def settle(self, uav_id: int) -> HierarchyUpdate:
        """A returning peer is back in its slot (the caller judges it): it leads again."""
        if self._returning.pop(uav_id, None) is None:
            return HierarchyUpdate((), self._assignment, ())
        return self._update([], replan=True)

    def _update(self, transitions: list[PeerTransition], replan: bool = False) -> HierarchyUpdate:
        if not transitions and not replan:  # nobody came or went: the assignment stands
            return HierarchyUpdate((), self._assignment, ())
        for tr in transitions:
            if tr.new is PeerState.ALIVE:
                if not self._alive:  # it heard no one: it was the one cut off, most likely
                    self._alone_end_s = tr.t_s
                self._alive.add(tr.uav_id)
                recent = tr.t_s - self._alone_end_s <= self._tracker.state_timeout_s
                outage = tr.t_s - self._lost_at.pop(tr.uav_id, -math.inf)
                since = self._lost_returning.pop(tr.uav_id, None)
                if tr.old is PeerState.LOST and tr.uav_id in self._formation:
                    if since is not None:
                        # lost again before it was back in its slot: returning however short
                        # the gap; after a short one its time limit runs on from its first
                        # return, after a real outage from this one
                        short = outage < RETURN_MIN_OUTAGE_S
                        self._returning[tr.uav_id] = since if short else tr.t_s
                    elif not recent and outage >= RETURN_MIN_OUTAGE_S:
                        self._returning[tr.uav_id] = tr.t_s
            else:
                self._alive.discard(tr.uav_id)
                since = self._returning.pop(tr.uav_id, None)
                if tr.new is PeerState.LOST:
                    self._lost_at[tr.uav_id] = tr.t_s
                    if since is not None:
                        self._lost_returning[tr.uav_id] = since
        new = assignment(
            self._formation, self._tracker.alive_ids() | {self._own_id}, self._returning
        )
        changed = new.changed_ids(self._assignment)
        if new != self._assignment:
            self._assignment = new
        return HierarchyUpdate(tuple(transitions), self._assignment, changed)

    def on_state(self, uav_id: int, t_s: float) -> HierarchyUpdate:
        """A peer's state sample arrived at ``t_s``, s."""
        return self._update(self._tracker.on_state(uav_id, t_s))

    def on_liveliness(self, uav_id: int, alive: bool, t_s: float) -> HierarchyUpdate:
        """A peer's liveliness token appeared or went at ``t_s``, s."""
        return self._update(self._tracker.on_liveliness(uav_id, alive, t_s))

    def resume(self, t_s: float) -> None:
        """The own daemon did not run until ``t_s``: `PeerTracker.resume`."""
        self._tracker.resume(t_s)

    def tick(self, t_s: float) -> HierarchyUpdate:
        """Advance the clock to ``t_s``, s (call at the control rate)."""
        return self._update(self._tracker.tick(t_s))

    def set_formation(self, formation: Formation) -> HierarchyUpdate:
        """Switch to a new plan (e.g. one pushed by the ground station); peer states carry over."""
        self._formation = formation
        return self._update([], replan=True)
