"""The companion's decision core: from own and neighbour states to a role, a setpoint and mode wishes.

Pure: no sockets, no Zenoh, no clock reads. The daemon feeds it the own autopilot's state, the
neighbours' states with their receive times (both on the own autopilot's time base, seconds),
presence events and swarm commands, and asks `step(t_s)` what to do. The same object runs in
the daemon, in tests with a fake clock, and in the batch engine.

Engagement (when a follower's autopilot should be in GUIDED, and the leader's in AUTO):
- a START command (from the ground station, or `autostart`) engages the swarm; HOLD and RTL
  disengage it (the daemon asks the autopilot for LOITER / RTL);
- a companion that starts while the swarm is already flying (the acting leader's state says
  armed and AUTO) engages by itself: that is how a restarted companion rejoins its slot;
- when the autopilot leaves the mode the companion put it in (an operator took over), the core
  disengages and stays out until the next START;
- a follower promoted to leader (the leader is lost) holds course and altitude (CRUISE) unless
  told to fly the leader's mission (`new_leader_wish=ModeWish.AUTO`): if the swarm splits, every
  part gets a leader, and several leaders flying one mission would converge on one line.

Isolation (`IsolationFallback`): a follower that hears no one at all, while the UAV it
followed went silent (lost by the state timeout, its liveliness token not seen to go), is
more likely cut off itself than the last one alive; so it does not take the lead. It stays in
GUIDED and keeps flying its slot off its frontal UAV's last state carried along its last
velocity (dead reckoning); ``dead_reckon_s`` (3 s) after that state its slot is raised by
``layer_m`` (20 m) per priority rank, so that it flies straight on above the formation, at a
height no other follower's fallback shares, without talking to anyone. When it hears the swarm
again it takes its place in the hierarchy as before and the raise comes back down at
``return_mps``. A follower whose frontal UAV's token went (its process ended: the link
works) is promoted as before.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from swarm_companion.control import (
    ControlState,
    ScalarControlState,
    ScalarSetpoint,
    SetpointController,
)
from swarm_companion.formation import Formation
from swarm_companion.frames import GeoOrigin
from swarm_companion.guard import GuardState, guard_step_one, layer_share
from swarm_companion.guidance import (
    GuidanceConfig,
    GuidanceState,
    SlotFrame,
    euler_yaw_rate_radps,
    follower_guidance_floats,
    guidance_step,
    layered_offset,
    widened_offset,
)
from swarm_companion.hierarchy import (
    DEFAULT_STATE_TIMEOUT_S,
    Assignment,
    HierarchyMonitor,
    HierarchyUpdate,
    PeerState,
    TransitionCause,
)
from swarm_companion.kinematics import KinematicState, ScalarKinematics, Vec3, scalar_kinematics
from swarm_companion.laws import FLOAT_LAWS, PurePursuit, law_accel_floats
from swarm_companion.modes import FLYING_LEADER_MODES, ModeWish, SwarmCommand, wish_mode_number
from swarm_companion.reference import ReferenceState, on_leader_course, reference_step
from swarm_companion.state import Role, VehicleState


@dataclass(frozen=True)
class OwnSample:
    """The own autopilot's state at `time_s` (own time base)."""

    time_s: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    vel_ned_mps: tuple[float, float, float]
    q_body_to_ned: tuple[float, float, float, float]
    omega_body_radps: tuple[float, float, float]
    airspeed_mps: float
    armed: bool
    mode: int


@dataclass(frozen=True)
class Decision:
    """The outcome of one `CompanionCore.step`.

    ``setpoint`` is in plain floats (what the daemon sends; `ScalarSetpoint.to_setpoint` gives
    arrays); ``slot_ned_m`` is the slot (virtual leader) position in local NED.
    """

    time_s: float
    role: Role
    frontal_id: int | None
    engaged: bool
    mode_wish: ModeWish
    setpoint: ScalarSetpoint | None
    slot_error_m: float | None
    slot_ned_m: tuple[float, float, float] | None = None
    reason: str = ""


@dataclass
class CoreCounters:
    decisions: int = 0
    setpoints: int = 0
    no_frontal_state: int = 0
    stale_frontal: int = 0
    commands: dict[str, int] = field(default_factory=dict)
    events_dropped: int = 0  # hierarchy events pushed out of a full queue, unread
    guard_yields: int = 0  # separation-guard yields begun (`swarm_companion.guard`)
    guard_yield_s: float = (
        0.0  # time spent yielding, s (cycles yielding x their dt; not the return)
    )


EVENT_QUEUE = 1024
"""Hierarchy events a core keeps until they are read (`CompanionCore.take_events`)."""


@dataclass(frozen=True)
class IsolationFallback:
    """What a follower does when it hears no one at all (`CompanionCore`, module docstring).

    ``dead_reckon_s``: how long after its frontal UAV's last state it keeps flying its slot
    off that state carried along its last velocity; ``layer_m``: then its slot is raised by
    this many metres per priority rank (rank 1 the first follower); ``return_mps``: the rate
    at which the raise is taken back once it hears the swarm again.
    """

    dead_reckon_s: float = 3.0
    layer_m: float = 20.0
    return_mps: float = 1.5

    def __post_init__(self) -> None:
        values = (self.dead_reckon_s, self.layer_m, self.return_mps)
        if not all(math.isfinite(v) for v in values) or min(values) < 0.0:
            raise ValueError("IsolationFallback: every setting must be finite and >= 0")
        if self.return_mps <= 0.0:
            raise ValueError("IsolationFallback: return_mps must be > 0")


@dataclass(frozen=True)
class RejoinRule:
    """When a UAV back from a loss leads others again (`swarm_companion.hierarchy`, returning).

    Each core judges every returning peer from the states it hears: settled once it is within
    ``radius_m`` of its slot (its frontal UAV's position and the slot offset turned by that
    UAV's course, in 3-D), or ``timeout_s`` after it was heard again, whatever its place (so
    that a returning planned leader flying a course of its own cannot keep the lead from
    itself for ever).
    """

    radius_m: float = 5.0
    timeout_s: float = 120.0

    def __post_init__(self) -> None:
        values = (self.radius_m, self.timeout_s)
        if not all(math.isfinite(v) and v > 0.0 for v in values):
            raise ValueError("RejoinRule: radius_m and timeout_s must be finite and > 0")


class CompanionCore:
    """One UAV's hierarchy + guidance + control, stepped on the own autopilot's clock."""

    def __init__(
        self,
        uav_id: int,
        formation: Formation,
        guidance: GuidanceConfig | None = None,
        controller: SetpointController | None = None,
        state_timeout_s: float = DEFAULT_STATE_TIMEOUT_S,
        autostart: bool = False,
        new_leader_wish: ModeWish | None = None,
        guidance_overrides: Mapping[str, Any] | None = None,
        fallback: IsolationFallback | None = None,
        rejoin: RejoinRule | None = None,
    ) -> None:
        """``guidance`` fixes the guidance whatever the formation says (tests, the batch
        engine); without it the core flies the formation's ``[guidance]`` with
        ``guidance_overrides`` (the companion's own ``[guidance]`` table) laid over it, and
        follows a new formation's. ``controller`` likewise fixes the setpoint controller;
        without it the core flies the stock one with the guidance's ``[guidance.throttle]``
        gains. Raises `GuidanceSpecError` for overrides that cannot be flown."""
        self.uav_id = uav_id
        self.monitor = HierarchyMonitor(formation, uav_id, state_timeout_s)
        self._fixed_guidance = guidance
        self._guidance_overrides: Mapping[str, Any] = dict(guidance_overrides or {})
        self.guidance_spec = formation.guidance.merged(self._guidance_overrides, "[guidance]")
        self.guidance = guidance if guidance is not None else self.guidance_spec.config()
        self._fixed_controller = controller
        self.controller = controller if controller is not None else self.guidance_spec.controller()
        self.state_timeout_s = state_timeout_s
        # a follower that takes the lead holds course and altitude by default: if the swarm is
        # partitioned every piece gets a leader, and leaders flying one mission would converge
        self.new_leader_wish = ModeWish.CRUISE if new_leader_wish is None else new_leader_wish
        self.counters = CoreCounters()
        self._events: deque[dict[str, Any]] = deque()
        self._own: OwnSample | None = None
        self._peers: dict[int, tuple[VehicleState, float]] = {}
        self._origin: GeoOrigin | None = None
        self._gstate: GuidanceState | None = None
        self._cstate: ControlState | None = None
        # the float path's memory (any of laws.FLOAT_LAWS): speed-loop integral, filtered
        # frontal Euler rates, control state, and the PID law's integral
        self._fstate: tuple[float, Vec3, ScalarControlState, Vec3] | None = None
        self._rstate: ReferenceState | None = None  # the frontal UAV's smoothed motion
        # the acting leader's smoothed motion (the FORMATION slot frame), and whose it is
        self._lstate: tuple[int, ReferenceState] | None = None
        # each UAV's place in the acting leader's frame, for the assignment it was worked from
        self._places: tuple[Assignment, dict[int, Vec3]] | None = None
        self._last_step_s: float | None = None
        self._engaged = False
        self._start_pending = autostart
        self._was_in_wished_mode = False
        self._wished_number: int | None = None
        self._hold_wish = ModeWish.NONE
        self._last_role: Role | None = None
        self._leader_seen = False  # a follower takes the lead only from a leader it has seen
        self._guard = GuardState.zeros(1)
        self._guard_threat: int | None = None  # the UAV the guard yields to
        self.fallback = fallback if fallback is not None else IsolationFallback()
        self.rejoin = rejoin if rejoin is not None else RejoinRule()
        # the isolation fallback: the last place followed (frontal, offset, rank), the peers
        # that went silent (lost by state timeout, not by a token that went), since when
        # this UAV hears no one, and how far its slot is raised now
        self._last_follow: tuple[int, tuple[float, float, float], int] | None = None
        self._silent: set[int] = set()
        self._isolated_since: float | None = None
        self._fallback_started = False
        self._raise_m = 0.0

    # --- inputs ---------------------------------------------------------------------------
    def set_formation(self, formation: Formation) -> None:
        """Fly a new formation plan, and its guidance (raises `GuidanceSpecError`, keeping the
        old plan, when its guidance and this companion's overrides cannot be flown together)."""
        spec = formation.guidance.merged(self._guidance_overrides, "[guidance]")
        self._note(self.monitor.set_formation(formation), self._last_step_s)
        if spec != self.guidance_spec:
            self.guidance_spec = spec
            if self._fixed_guidance is None:
                self.guidance = spec.config()
                self._gstate = None  # a new law: restart its memory and the filters
                self._fstate = None
                self._rstate = None
                self._lstate = None
            controller = spec.controller()
            if self._fixed_controller is None and controller != self.controller:
                self.controller = controller  # new throttle gains: restart the control memory
                self._cstate = None
                self._fstate = None

    def on_own(self, s: OwnSample) -> None:
        self._own = s
        if self._origin is None:
            self._origin = GeoOrigin(s.lat_deg, s.lon_deg, 0.0)

    def on_peer_state(self, s: VehicleState, rx_time_s: float) -> None:
        """A neighbour's state, received at `rx_time_s` on the own time base."""
        if s.uav_id == self.uav_id:
            return
        if s.uav_id == self.monitor.formation.leader_id:
            self._leader_seen = True
        self._peers[s.uav_id] = (s, rx_time_s)
        self._note(self.monitor.on_state(s.uav_id, rx_time_s), rx_time_s)

    def resume(self, t_s: float) -> None:
        """The daemon did not run until ``t_s``: its peers get a state timeout to be heard
        again before they are judged (`HierarchyMonitor.resume`)."""
        self.monitor.resume(t_s)

    def on_presence(self, uav_id: int, alive: bool, t_s: float) -> None:
        if uav_id != self.uav_id:
            self._note(self.monitor.on_liveliness(uav_id, alive, t_s), t_s)

    def _note(self, update: HierarchyUpdate, t_s: float | None) -> None:
        """Keep what an input changed as events (`take_events`): every peer transition, and
        this UAV's own new place when it moved."""
        for tr in update.transitions:
            if tr.new is PeerState.LOST and tr.cause is TransitionCause.STATE_TIMEOUT:
                self._silent.add(tr.uav_id)
            else:
                self._silent.discard(tr.uav_id)
            self._event(
                {
                    "t_s": tr.t_s,
                    "kind": "peer",
                    "uav": tr.uav_id,
                    "from": tr.old.value,
                    "to": tr.new.value,
                    "cause": tr.cause.value,
                    "last_sample_t_s": tr.last_sample_t_s,
                }
            )
        if self.uav_id in update.changed_ids:
            own = update.assignment.get(self.uav_id)
            if own is not None:
                self._event(
                    {
                        "t_s": t_s,
                        "kind": "assignment",
                        "uav": self.uav_id,
                        "role": own.role.name.lower(),
                        "frontal_id": own.frontal_id,
                        "leader_id": update.assignment.leader_id,
                        "offset_frd_m": list(own.offset_frd_m),
                        "reattached": own.reattached,
                    }
                )

    def _event(self, event: dict[str, Any]) -> None:
        if len(self._events) >= EVENT_QUEUE:
            self._events.popleft()
            self.counters.events_dropped += 1
        self._events.append(event)

    def take_events(self) -> list[dict[str, Any]]:
        """The hierarchy events since the last call, oldest first: ``{"t_s", "kind": "peer",
        "uav", "from", "to", "cause", "last_sample_t_s"}`` for a peer's transition (states
        ``unknown``, ``alive``, ``lost``), ``{"t_s", "kind": "assignment", "uav", "role",
        "frontal_id", "leader_id", "offset_frd_m", "reattached"}`` when this UAV's own place
        changed; ``{"t_s", "kind": "settled", "uav", "peer", "slot_distance_m", "after_s",
        "by"}`` when a peer back from a loss is taken to be in its slot again (`RejoinRule`);
        times on the core's clock (the own autopilot's, s)."""
        out = list(self._events)
        self._events.clear()
        return out

    def on_command(self, cmd: SwarmCommand) -> None:
        self.counters.commands[cmd.value] = self.counters.commands.get(cmd.value, 0) + 1
        if cmd is SwarmCommand.START:
            self._start_pending = True
            self._hold_wish = ModeWish.NONE
        else:
            self._engaged = False
            self._start_pending = False
            self._hold_wish = ModeWish.LOITER if cmd is SwarmCommand.HOLD else ModeWish.RTL

    # --- decisions ------------------------------------------------------------------------
    @property
    def engaged(self) -> bool:
        return self._engaged

    def frontal_state(self) -> tuple[VehicleState, float] | None:
        own = self.monitor.own()
        if own is None or own.frontal_id is None:
            return None
        return self._peers.get(own.frontal_id)

    def step(self, t_s: float) -> Decision:
        """Decide at own-autopilot time `t_s`: role, mode wish and (for an engaged follower) a setpoint."""
        self.counters.decisions += 1
        self._note(self.monitor.tick(t_s), t_s)
        if self.monitor.any_returning:
            self._settle_returning(t_s)
        own_a = self.monitor.own()
        role = own_a.role if own_a is not None else Role.UNKNOWN
        frontal_id = own_a.frontal_id if own_a is not None else None
        dt = 0.02 if self._last_step_s is None else min(0.1, max(1e-3, t_s - self._last_step_s))
        self._last_step_s = t_s
        isolated = self._isolation(t_s, role)
        if isolated is not None:
            role, frontal_id = Role.FOLLOWER, isolated[0]
        own = self._own
        if own is None:
            return Decision(
                t_s, role, frontal_id, False, ModeWish.NONE, None, None, reason="no own state"
            )
        self._update_engagement(own, role)
        wish = self._mode_wish(role)
        if role != self._last_role:
            self._gstate = None  # a new frontal UAV or role: restart the filters
            self._fstate = None
            self._rstate = None
            self._lstate = None
            self._last_role = role
        if not self._engaged or role is not Role.FOLLOWER:
            return Decision(t_s, role, frontal_id, self._engaged, wish, None, None)
        fs = self.frontal_state() if isolated is None else self._peers.get(isolated[0])
        if fs is None:
            self.counters.no_frontal_state += 1
            return Decision(
                t_s, role, frontal_id, True, wish, None, None, reason="no frontal state"
            )
        frontal, rx_s = fs
        if isolated is None and t_s - rx_s > self.state_timeout_s:
            self.counters.stale_frontal += 1
            return Decision(
                t_s, role, frontal_id, True, wish, None, None, reason="frontal state stale"
            )
        if isolated is None:
            offset = own_a.offset_frd_m if own_a is not None else (0.0, 0.0, 0.0)
            rank = list(self.monitor.assignment.uavs).index(self.uav_id)
            assert frontal_id is not None
            self._last_follow = (frontal_id, offset, rank)
            max_age = self.state_timeout_s
        else:
            _, offset, rank = isolated
            max_age = math.inf  # dead reckoning: the frontal's last state carried on
        own_k, frontal_k = self._scalar_kinematics(own, frontal, rx_s, t_s, max_age)
        frontal_k, self._rstate = reference_step(
            frontal_k, self._rstate, self.guidance.reference, dt
        )
        if self.guidance.slot_frame is SlotFrame.FORMATION:
            frontal_k = self._in_formation_frame(frontal_k, frontal_id, t_s, dt)
        join = self.guidance.join
        offset = widened_offset(own_k.pos_ned_m, frontal_k, self.guidance.slot_frame, offset, join)
        guard = self.guidance.guard
        dz = self._guarded(own_k, t_s, dt) if guard.enabled else 0.0
        if join.layer_m > 0.0:  # (a follower yielding down gives its layer up: `layer_share`)
            share = layer_share(guard, dz) if dz > 0.0 else 1.0
            offset = layered_offset(
                own_k.pos_ned_m, frontal_k, self.guidance.slot_frame, offset, join, rank * share
            )
        offset = self._raised(offset, t_s, rx_s, rank, isolated is not None, dt)
        if dz != 0.0:
            offset = (offset[0], offset[1], offset[2] + dz)
        if type(self.guidance.law) in FLOAT_LAWS and type(self.controller) is SetpointController:
            cmd, slot_error, slot = self._follow_floats(own_k, frontal_k, offset, dt)
        else:
            cmd, slot_error, slot = self._follow_arrays(own_k, frontal_k, offset, dt)
        self.counters.setpoints += 1
        return Decision(
            t_s,
            role,
            frontal_id,
            True,
            wish,
            cmd,
            slot_error,
            slot_ned_m=slot,
            reason="" if isolated is None else "isolated",
        )

    def _settle_returning(self, t_s: float) -> None:
        """Settle each returning peer that is back within `RejoinRule.radius_m` of its slot,
        or whose `RejoinRule.timeout_s` is up (event ``settled``)."""
        if self._origin is None:
            return
        for uav_id, since in list(self.monitor.returning.items()):
            distance = self._slot_distance(uav_id, t_s)
            timed_out = t_s - since >= self.rejoin.timeout_s
            if not (timed_out or (distance is not None and distance <= self.rejoin.radius_m)):
                continue
            self._event(
                {
                    "t_s": t_s,
                    "kind": "settled",
                    "uav": self.uav_id,
                    "peer": uav_id,
                    "slot_distance_m": distance,
                    "after_s": t_s - since,
                    "by": "timeout" if timed_out else "radius",
                }
            )
            self._note(self.monitor.settle(uav_id), t_s)

    def _slot_distance(self, uav_id: int, t_s: float) -> float | None:
        """How far a peer is from its slot in the current assignment (its frontal UAV's
        position plus the slot offset turned by that UAV's course), m; None unheard."""
        entry = self.monitor.assignment.get(uav_id)
        peer = self._peers.get(uav_id)
        if entry is None or entry.frontal_id is None or peer is None:
            return None
        if entry.frontal_id == self.uav_id:
            if self._own is None:
                return None
            f_pos, v = self._own_position(self._own, t_s), self._own.vel_ned_mps
        else:
            frontal = self._peers.get(entry.frontal_id)
            if frontal is None:
                return None
            fk = self._peer_kinematics(frontal[0], frontal[1], t_s)
            f_pos, v = fk.pos_ned_m, fk.vel_ned_mps
        rk = self._peer_kinematics(peer[0], peer[1], t_s)
        chi = math.atan2(v[1], v[0])
        x, y, z = entry.offset_frd_m
        slot = (
            f_pos[0] + x * math.cos(chi) - y * math.sin(chi),
            f_pos[1] + x * math.sin(chi) + y * math.cos(chi),
            f_pos[2] + z,
        )
        return math.dist(rk.pos_ned_m, slot)

    @property
    def rank(self) -> int | None:
        """This UAV's rank in the formation's priority order (0 the planned leader, 1 the first
        follower, ...: `UavAssignment.rank`, the same whoever else is lost); None if it is not
        a live member."""
        own = self.monitor.own()
        return None if own is None else own.rank

    def _isolation(
        self, t_s: float, role: Role
    ) -> tuple[int, tuple[float, float, float], int] | None:
        """The place to keep flying (frontal, offset, rank) if this UAV is an engaged follower
        that hears no one at all, while the UAV it followed went silent (lost by the state
        timeout: a token that went says the UAV is gone and the link works); None otherwise,
        logging when isolation begins and ends."""
        last = self._last_follow
        iso = (
            last is not None
            and self._engaged
            and role is Role.LEADER
            and self.monitor.assignment.new_leader
            and not self.monitor.tracker.alive_ids()
            and last[0] in self._silent
            and last[0] in self._peers
        )
        if iso and self._isolated_since is None:
            assert last is not None
            self._isolated_since = t_s
            self._fallback_started = False
            self._event({"t_s": t_s, "kind": "isolated", "uav": self.uav_id, "frontal_id": last[0]})
        elif not iso and self._isolated_since is not None:
            self._isolated_since = None
            self._event({"t_s": t_s, "kind": "rejoined", "uav": self.uav_id})
        return last if iso else None

    def _raised(
        self,
        offset: tuple[float, float, float],
        t_s: float,
        rx_s: float,
        rank: int,
        isolated: bool,
        dt: float,
    ) -> tuple[float, float, float]:
        """The slot offset raised by the isolation fallback (`IsolationFallback`): once the
        frontal's last state is older than ``dead_reckon_s``, ``rank × layer_m`` up at once;
        back down at ``return_mps`` when the swarm is heard again."""
        fb = self.fallback
        target = 0.0
        if isolated and t_s - rx_s > fb.dead_reckon_s:
            target = rank * fb.layer_m
            if not self._fallback_started:
                self._fallback_started = True
                self._event(
                    {
                        "t_s": t_s,
                        "kind": "fallback",
                        "uav": self.uav_id,
                        "raise_m": target,
                        "frontal_age_s": t_s - rx_s,
                    }
                )
        if target >= self._raise_m:
            self._raise_m = target
        else:
            self._raise_m = max(target, self._raise_m - fb.return_mps * dt)
        if self._raise_m == 0.0:
            return offset
        return (offset[0], offset[1], offset[2] - self._raise_m)

    def _guarded(self, own_k: ScalarKinematics, t_s: float, dt: float) -> float:
        """The separation guard's yield (`swarm_companion.guard`), m down of the slot, from
        every live neighbour heard within the state timeout (dead-reckoned to ``t_s``)."""
        order = list(self.monitor.assignment.uavs)
        ids = [
            uid
            for uid, (_, rx) in sorted(self._peers.items())
            if uid in order and t_s - rx <= self.state_timeout_s
        ]
        peers = []
        for uid in ids:
            peer, rx = self._peers[uid]
            pk = self._peer_kinematics(peer, rx, t_s)
            peers.append((pk.pos_ned_m, pk.vel_ned_mps, float(order.index(uid))))
        st = self._guard
        st.threat[0] = ids.index(self._guard_threat) if self._guard_threat in ids else -1
        out = guard_step_one(
            self.guidance.guard,
            st,
            t_s,
            dt,
            own_k.pos_ned_m,
            own_k.vel_ned_mps,
            float(order.index(self.uav_id)),
            peers,
        )
        if out.started:
            self._guard_threat = ids[int(st.threat[0])]
            self.counters.guard_yields += 1
            self._event(
                {
                    "t_s": t_s,
                    "kind": "guard",
                    "uav": self.uav_id,
                    "action": "yield",
                    "threat": self._guard_threat,
                    "sense": "up" if st.sense[0] > 0 else "down",
                    "closest_m": out.closest_m,
                    "in_s": out.closest_in_s,
                }
            )
        elif out.ended:
            self._event(
                {
                    "t_s": t_s,
                    "kind": "guard",
                    "uav": self.uav_id,
                    "action": "clear",
                    "threat": self._guard_threat,
                }
            )
            self._guard_threat = None
        if out.yielding:
            self.counters.guard_yield_s += dt
        return out.offset_down_m

    def _in_formation_frame(
        self,
        frontal_k: ScalarKinematics,
        frontal_id: int | None,
        t_s: float,
        dt: float,
    ) -> ScalarKinematics:
        """The frontal UAV carried onto the acting leader's filtered course (`SlotFrame.
        FORMATION`); unchanged when it is the leader, or while the leader's state is missing
        or stale (the frontal's own course then)."""
        leader_id = self.monitor.assignment.leader_id
        if leader_id is None or leader_id == frontal_id or leader_id == self.uav_id:
            self._lstate = None
            return frontal_k
        got = self._peers.get(leader_id)
        if got is None or t_s - got[1] > self.state_timeout_s:
            self._lstate = None
            return frontal_k
        leader, rx_s = got
        leader_k = self._peer_kinematics(leader, rx_s, t_s)
        previous = self._lstate[1] if self._lstate and self._lstate[0] == leader_id else None
        ref = self.guidance.reference
        if ref.enabled:
            _, state = reference_step(leader_k, previous, ref, dt)
            assert state is not None
        else:  # raw velocity, and the turn from the leader's yaw rate (a = r x v)
            v, w = leader_k.vel_ned_mps, leader_k.omega_body_radps
            r = 0.0 if w is None else euler_yaw_rate_radps(leader_k.euler_rad, w)
            state = ReferenceState(v, (-r * v[1], r * v[0], 0.0))
        self._lstate = (leader_id, state)
        place = None
        if ref.leader_velocity and frontal_id is not None:
            a = self.monitor.assignment
            if self._places is None or self._places[0] is not a:
                self._places = (a, a.positions_leader_frd_m())
            place = self._places[1].get(frontal_id)
        return on_leader_course(frontal_k, state, place)

    def _follow_floats(
        self,
        own_k: ScalarKinematics,
        frontal_k: ScalarKinematics,
        offset: tuple[float, float, float],
        dt: float,
    ) -> tuple[ScalarSetpoint, float, tuple[float, float, float]]:
        """One follower step in floats (the daemon's path: no numpy per cycle)."""
        if self._fstate is None:
            zero = (0.0, 0.0, 0.0)
            self._fstate = (0.0, zero, ScalarControlState.initial(own_k), zero)
        speed_integral, filt, cstate, law_integral = self._fstate
        law = self.guidance.law
        law_accel = None
        if type(law) is not PurePursuit:

            def law_accel(aim: Vec3) -> Vec3:
                nonlocal law_integral
                accel, law_integral = law_accel_floats(
                    law,
                    own_k.pos_ned_m,
                    own_k.vel_ned_mps,
                    frontal_k.vel_ned_mps,
                    aim,
                    dt,
                    law_integral,
                )
                return accel

        g = follower_guidance_floats(
            own_k, frontal_k, offset, self.guidance, speed_integral, filt, dt, law_accel
        )
        vl = frontal_k.vel_ned_mps
        gamma_ref = math.atan2(-vl[2], math.hypot(vl[0], vl[1]))
        sp, cstate = self.controller.step_floats(
            g.accel_ned_mps2,
            own_k,
            g.airspeed_cmd_mps,
            dt,
            cstate,
            turn_rate_ff_radps=g.turn_rate_ff_radps,
            gamma_ref_rad=gamma_ref,
            euler_rate_cmd_radps=g.euler_rate_cmd_radps if self._coordinating else None,
            along_error_m=g.along_error_m,
        )
        self._fstate = (g.speed_integral_m_s, g.frontal_euler_rate_radps, cstate, law_integral)
        return sp, g.slot_error_m, g.slot_ned_m

    def _follow_arrays(
        self,
        own_s: ScalarKinematics,
        frontal_s: ScalarKinematics,
        offset: tuple[float, float, float],
        dt: float,
    ) -> tuple[ScalarSetpoint, float, tuple[float, float, float]]:
        """One follower step through the array API (any law or controller)."""
        own_k, frontal_k = KinematicState.from_scalar(own_s), KinematicState.from_scalar(frontal_s)
        if self._gstate is None or self._cstate is None:
            self._gstate = GuidanceState.zeros()
            self._cstate = ControlState.initial(own_k)
        out, self._gstate = guidance_step(
            own_k, frontal_k, np.asarray(offset), self.guidance, self._gstate, dt
        )
        gamma_ref = math.atan2(-frontal_k.vel_ned_mps[2], math.hypot(*frontal_k.vel_ned_mps[:2]))
        sp, self._cstate = self.controller.step(
            out.accel_ned_mps2,
            own_k,
            out.airspeed_cmd_mps,
            dt,
            self._cstate,
            turn_rate_ff_radps=out.turn_rate_ff_radps,
            gamma_ref_rad=gamma_ref,
            euler_rate_cmd_radps=out.euler_rate_cmd_radps if self._coordinating else None,
            along_error_m=out.along_error_m,
        )
        s0, s1, s2 = np.asarray(out.slot_ned_m, dtype=float).tolist()
        return ScalarSetpoint.from_setpoint(sp), float(out.slot_error_m), (s0, s1, s2)

    # --- internals ------------------------------------------------------------------------
    @property
    def _coordinating(self) -> bool:
        """Attitude coordination on: its rate command reaches the autopilot as body rates."""
        return self.guidance.coordination.enabled

    def _update_engagement(self, own: OwnSample, role: Role) -> None:
        wished = wish_mode_number(self._mode_wish(role))
        if wished != self._wished_number:
            self._wished_number = wished  # the wish changed (new role): wait for the new mode
            self._was_in_wished_mode = False
        if self._engaged:
            in_mode = wished is not None and own.mode == wished
            if self._was_in_wished_mode and not in_mode and wished is not None:
                # the autopilot left the mode we put it in: an operator (or a failsafe) took over
                self._engaged = False
                self._was_in_wished_mode = False
                return
            self._was_in_wished_mode = self._was_in_wished_mode or in_mode
            return
        if self._start_pending or self._swarm_is_flying():
            self._engaged = True
            self._start_pending = False
            self._was_in_wished_mode = False

    def _swarm_is_flying(self) -> bool:
        """Is the acting leader (not this UAV) armed and flying on (AUTO, or CRUISE as a promoted
        leader)? Then a (re)started companion joins in without a new START."""
        leader = self.monitor.assignment.leader_id
        if leader is None or leader == self.uav_id or self._hold_wish is not ModeWish.NONE:
            return False
        entry = self._peers.get(leader)
        return entry is not None and entry[0].armed and entry[0].mode in FLYING_LEADER_MODES

    def _mode_wish(self, role: Role) -> ModeWish:
        if self._hold_wish is not ModeWish.NONE:
            return self._hold_wish
        if not self._engaged:
            return ModeWish.NONE
        if role is Role.FOLLOWER:
            return ModeWish.GUIDED
        if role is Role.LEADER:
            if not self.monitor.assignment.new_leader:
                return ModeWish.AUTO
            # at start-up the planned leader may simply not be heard yet: promotion is for a
            # leader that was there and went
            return self.new_leader_wish if self._leader_seen else ModeWish.NONE
        return ModeWish.NONE

    def _scalar_kinematics(
        self,
        own: OwnSample,
        frontal: VehicleState,
        rx_s: float,
        t_s: float,
        max_age_s: float | None = None,
    ) -> tuple[ScalarKinematics, ScalarKinematics]:
        """Own and frontal state in local NED at `t_s`: each extrapolated along its velocity from
        its time (the frontal UAV's by its receive age, `_peer_kinematics`); checked."""
        own_k = scalar_kinematics(
            self._own_position(own, t_s),
            own.vel_ned_mps,
            own.q_body_to_ned,
            own.airspeed_mps,
            own.omega_body_radps,
        )
        return own_k, self._peer_kinematics(frontal, rx_s, t_s, max_age_s)

    def _own_position(self, own: OwnSample, t_s: float) -> Vec3:
        """The own position in local NED at `t_s`, carried along the own velocity."""
        assert self._origin is not None
        pn, pe, pd = self._origin.point_to_ned(own.lat_deg, own.lon_deg, own.alt_m)
        vo = own.vel_ned_mps
        dt = max(0.0, t_s - own.time_s)
        return (pn + vo[0] * dt, pe + vo[1] * dt, pd + vo[2] * dt)

    def _peer_kinematics(
        self, peer: VehicleState, rx_s: float, t_s: float, max_age_s: float | None = None
    ) -> ScalarKinematics:
        """A peer's state in local NED at `t_s`, extrapolated along its velocity by its receive
        age (at most ``max_age_s``, default the state timeout); checked."""
        assert self._origin is not None
        fn, fe, fd = self._origin.point_to_ned(peer.lat_deg, peer.lon_deg, peer.alt_m)
        vl = peer.vel_ned_mps
        cap = self.state_timeout_s if max_age_s is None else max_age_s
        age_s = min(max(t_s - rx_s, 0.0), cap)
        return scalar_kinematics(
            (fn + vl[0] * age_s, fe + vl[1] * age_s, fd + vl[2] * age_s),
            vl,
            peer.q_body_to_ned,
            peer.airspeed_mps,
            peer.omega_body_radps,
        )
