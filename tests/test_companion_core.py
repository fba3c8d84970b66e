"""The companion's decision core with a fake clock: engagement, take-over, loss, promotion."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

import swarm_companion.companion as companion_module
from swarm_companion.companion import CompanionCore, OwnSample
from swarm_companion.control import AttitudeSetpoint, ControlState, SetpointController
from swarm_companion.formation import TrackingMode, v_formation
from swarm_companion.frames import GeoOrigin
from swarm_companion.guidance import (
    AttitudeCoordination,
    CoordinationState,
    GuidanceConfig,
    GuidanceOutput,
    GuidanceState,
    SlotFrame,
    SpeedLoopState,
    guidance_step,
)
from swarm_companion.kinematics import KinematicState
from swarm_companion.laws import LawState, NonlinearGuidance, ProportionalNavigation, SlotPid
from swarm_companion.modes import ModeWish, SwarmCommand
from swarm_companion.state import Role, VehicleState

ORIGIN = GeoOrigin(-35.363262, 149.165237, 0.0)
V5 = v_formation(5, 30.0, 30.0, "alpha", TrackingMode.PRIORITY)
Q_EAST = (math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4))  # heading 90°
V_EAST = (0.0, 20.0, 0.0)


def _geo(n: float, e: float, alt: float) -> tuple[float, float, float]:
    lat, lon, h = ORIGIN.to_geodetic(np.array([n, e, -alt]))
    return float(lat), float(lon), float(h)


def own(t: float, n: float, e: float, mode: int = 7, armed: bool = False) -> OwnSample:
    lat, lon, h = _geo(n, e, 1000.0)
    return OwnSample(t, lat, lon, h, V_EAST, Q_EAST, (0.0, 0.0, 0.0), 20.0, armed, mode)


def peer(
    uid: int, seq: int, t: float, n: float, e: float, mode: int = 7, armed: bool = False
) -> VehicleState:
    lat, lon, h = _geo(n, e, 1000.0)
    return VehicleState(
        uid, seq, t, lat, lon, h, V_EAST, Q_EAST, (0.0, 0.0, 0.0), 20.0, armed, mode
    )


def test_command_payloads_parse_and_garbage_is_none() -> None:
    assert SwarmCommand.parse(b"start") is SwarmCommand.START
    assert SwarmCommand.parse(b" HOLD\n") is SwarmCommand.HOLD
    assert SwarmCommand.parse(b"\xff\xfe") is None
    assert SwarmCommand.parse(b"launch") is None


def test_follower_waits_for_start_then_guided_with_a_setpoint() -> None:
    core = CompanionCore(2, V5)  # uav 2 follows the leader at (-30, -30, 0)
    core.on_own(own(0.0, 0.0, -100.0))
    core.on_peer_state(peer(1, 1, 0.0, 0.0, 0.0), 0.0)
    d = core.step(0.02)
    assert (d.role, d.frontal_id, d.engaged, d.mode_wish, d.setpoint) == (
        Role.FOLLOWER,
        1,
        False,
        ModeWish.NONE,
        None,
    )
    core.on_command(SwarmCommand.START)
    d = core.step(0.04)
    assert d.engaged and d.mode_wish is ModeWish.GUIDED
    assert d.setpoint is not None
    assert (
        np.isfinite(d.setpoint.q_body_to_ned).all()
        and abs(np.linalg.norm(d.setpoint.q_body_to_ned) - 1) < 1e-9
    )
    # the slot is 30 m behind and 30 m left (north, flying east) of the leader: (30, -30);
    # the core's local frame is centred where its own UAV first reported, (0, -100)
    assert d.slot_ned_m is not None
    # ... and the leader's 0.04 s old state is carried forward 20 m/s x 0.04 s = 0.8 m
    np.testing.assert_allclose(d.slot_ned_m[:2], [30.0, -30.0 + 100.0 + 0.8], atol=0.01)
    assert d.slot_error_m == pytest.approx(math.hypot(30.0, 70.0), abs=0.05)  # own also moved 0.8 m


def test_leader_wants_auto_after_start() -> None:
    core = CompanionCore(1, V5, autostart=True)
    core.on_own(own(0.0, 0.0, 0.0))
    d = core.step(0.02)
    assert (d.role, d.engaged, d.mode_wish, d.setpoint) == (Role.LEADER, True, ModeWish.AUTO, None)


def test_operator_takeover_disengages_until_next_start() -> None:
    core = CompanionCore(2, V5, autostart=True)
    core.on_peer_state(peer(1, 1, 0.0, 0.0, 0.0), 0.0)
    core.on_own(own(0.0, 0.0, -100.0, mode=7, armed=True))
    assert core.step(0.02).mode_wish is ModeWish.GUIDED
    core.on_own(own(0.04, 0.0, -99.0, mode=15, armed=True))  # the autopilot went GUIDED
    core.on_peer_state(peer(1, 2, 0.04, 0.0, 0.8), 0.04)
    assert core.step(0.04).setpoint is not None
    core.on_own(own(0.06, 0.0, -98.0, mode=12, armed=True))  # someone switched it to LOITER
    d = core.step(0.06)
    assert (d.engaged, d.mode_wish, d.setpoint) == (False, ModeWish.NONE, None)
    core.on_peer_state(peer(1, 3, 0.08, 0.0, 1.6), 0.08)
    assert core.step(0.08).engaged is False  # stays out (the leader is not flying AUTO)
    core.on_command(SwarmCommand.START)
    assert core.step(0.1).mode_wish is ModeWish.GUIDED


def test_restarted_companion_joins_a_flying_swarm_by_itself() -> None:
    core = CompanionCore(3, V5)  # no START ever seen by this process
    core.on_own(own(10.0, 0.0, -100.0, mode=12, armed=True))  # its autopilot fell back to LOITER
    core.on_peer_state(peer(1, 50, 10.0, 0.0, 0.0, mode=10, armed=True), 10.0)
    d = core.step(10.02)
    assert d.engaged and d.mode_wish is ModeWish.GUIDED and d.setpoint is not None


def test_lost_frontal_uav_reattaches_up_the_chain_keeping_the_slot() -> None:
    core = CompanionCore(
        4, V5, autostart=True
    )  # uav 4 follows uav 2 at (-30, -30) -> leader at (-60, -60)
    core.on_own(own(0.0, 0.0, -200.0))
    core.on_peer_state(peer(1, 1, 0.0, 0.0, 0.0), 0.0)
    core.on_peer_state(peer(2, 1, 0.0, 30.0, -30.0), 0.0)
    d = core.step(0.02)
    assert d.frontal_id == 2
    # the core's frame is centred at its own first position (0, -200)
    np.testing.assert_allclose(d.slot_ned_m[:2], [60.0, -60.0 + 200.0], atol=0.5)  # type: ignore[index]
    # uav 2 falls silent; the leader keeps talking
    for k in range(1, 40):
        t = 0.02 * k
        core.on_peer_state(peer(1, 1 + k, t, 0.0, 0.0), t)
        d = core.step(t)
    assert d.frontal_id == 1  # 0.78 s > 0.5 s timeout
    np.testing.assert_allclose(d.slot_ned_m[:2], [60.0, -60.0 + 200.0], atol=0.5)  # type: ignore[index]
    core.on_presence(2, False, 0.8)
    assert core.step(0.8).frontal_id == 1


def test_peer_transitions_and_reassignments_become_events_on_the_core_clock() -> None:
    """UAV 4 (behind 2, V5) hears 1 and 2 at 0 s, then only 1. 2's last state is 0 s old
    until 0.5 s (the timeout, still fresh); the step at 0.52 s finds it stale: 2 lost
    (state_timeout, last sample 0 s) and 4 re-attached to the leader at (-60, -60, 0)."""
    core = CompanionCore(4, V5, autostart=True)
    core.on_own(own(0.0, 0.0, -200.0))
    core.on_peer_state(peer(1, 1, 0.0, 0.0, 0.0), 0.0)
    core.on_peer_state(peer(2, 1, 0.0, 30.0, -30.0), 0.0)
    core.step(0.02)
    first = core.take_events()
    assert [(e["kind"], e.get("from"), e.get("to"), e["t_s"]) for e in first] == [
        ("peer", "unknown", "alive", 0.0),  # UAV 1
        ("assignment", None, None, 0.0),  # follower of 1 while 2 is unheard
        ("peer", "unknown", "alive", 0.0),  # UAV 2
        ("assignment", None, None, 0.0),  # behind 2, as planned
    ]
    assert first[3] | {"t_s": 0.0} == {
        "t_s": 0.0,
        "kind": "assignment",
        "uav": 4,
        "role": "follower",
        "frontal_id": 2,
        "leader_id": 1,
        "offset_frd_m": [-30.0, -30.0, 0.0],
        "reattached": False,
    }
    assert core.take_events() == []  # each event is taken once
    for k in range(2, 30):
        t = 0.02 * k
        core.on_peer_state(peer(1, k, t, 0.0, 0.0), t)
        core.step(t)
        if k < 26:
            assert core.take_events() == [], t
        elif k == 26:
            lost, moved = core.take_events()
    assert lost == {
        "t_s": pytest.approx(0.52),
        "kind": "peer",
        "uav": 2,
        "from": "alive",
        "to": "lost",
        "cause": "state_timeout",
        "last_sample_t_s": 0.0,
    }
    assert (moved["frontal_id"], moved["offset_frd_m"], moved["reattached"]) == (
        1,
        [-60.0, -60.0, 0.0],
        True,
    )
    assert moved["t_s"] == pytest.approx(0.52)
    assert core.counters.events_dropped == 0


def test_a_full_event_queue_drops_the_oldest_and_counts_them(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(companion_module, "EVENT_QUEUE", 2)
    core = CompanionCore(4, V5, autostart=True)
    # three peers heard: three transitions, and UAV 4 placed twice (behind 1 while 2 is
    # unheard, then behind 2; UAV 3 does not move it): five events, the oldest three dropped
    for uid in (1, 2, 3):
        core.on_peer_state(peer(uid, 1, 0.0, 0.0, 0.0), 0.0)
    kept = core.take_events()
    assert [(e["kind"], e["uav"]) for e in kept] == [("assignment", 4), ("peer", 3)]
    assert kept[0]["frontal_id"] == 2
    assert core.counters.events_dropped == 3


@pytest.mark.parametrize(
    ("wish", "expected"), [(None, ModeWish.CRUISE), (ModeWish.AUTO, ModeWish.AUTO)]
)
def test_leader_loss_promotes_the_highest_priority_follower(
    wish: ModeWish | None, expected: ModeWish
) -> None:
    core = CompanionCore(2, V5, autostart=True, new_leader_wish=wish)
    core.on_own(own(0.0, 0.0, -100.0, armed=True))
    core.on_peer_state(peer(1, 1, 0.0, 0.0, 0.0, mode=10, armed=True), 0.0)
    assert core.step(0.02).role is Role.FOLLOWER
    core.on_presence(1, False, 0.1)  # the leader's liveliness token went
    d = core.step(0.12)
    assert (d.role, d.frontal_id, d.mode_wish, d.setpoint) == (Role.LEADER, None, expected, None)
    core.on_presence(1, True, 0.3)  # it comes back: uav 2 rejoins at its rank
    core.on_peer_state(peer(1, 2, 0.3, 0.0, 6.0, mode=10, armed=True), 0.3)
    d = core.step(0.32)
    assert (d.role, d.frontal_id, d.mode_wish) == (Role.FOLLOWER, 1, ModeWish.GUIDED)


def test_hold_and_rtl_override_and_stop_setpoints() -> None:
    core = CompanionCore(2, V5, autostart=True)
    core.on_own(own(0.0, 0.0, -100.0))
    core.on_peer_state(peer(1, 1, 0.0, 0.0, 0.0), 0.0)
    assert core.step(0.02).setpoint is not None
    core.on_command(SwarmCommand.HOLD)
    d = core.step(0.04)
    assert (d.mode_wish, d.setpoint, d.engaged) == (ModeWish.LOITER, None, False)
    core.on_command(SwarmCommand.RTL)
    assert core.step(0.06).mode_wish is ModeWish.RTL
    core.on_command(SwarmCommand.START)
    assert core.step(0.08).mode_wish is ModeWish.GUIDED
    assert core.counters.commands == {"hold": 1, "rtl": 1, "start": 1}


def test_a_leader_whose_token_went_is_replaced_and_gives_no_setpoint() -> None:
    core = CompanionCore(2, V5, autostart=True, state_timeout_s=0.5)
    core.on_own(own(0.0, 0.0, -100.0))
    core.on_peer_state(peer(1, 1, 0.0, 0.0, 0.0), 0.0)
    core.on_presence(1, True, 0.0)
    assert core.step(0.4).setpoint is not None
    # its token goes (its process ended): the link works, the leader is gone; uav 2 leads
    core.on_presence(1, False, 0.45)
    d = core.step(0.6)
    assert d.setpoint is None and d.role is Role.LEADER
    assert [e["kind"] for e in core.take_events() if e["kind"] in ("isolated", "fallback")] == []


def test_a_follower_that_hears_no_one_dead_reckons_then_climbs_to_its_layer() -> None:
    """UAV 2 (rank 1) hears its leader, then nothing: the leader's last state (t = 0, 20 m/s
    east) is carried on; 3 s after it the slot is raised 20 m (rank 1 x 20 m); heard again,
    the raise comes back down at 1.5 m/s."""
    core = CompanionCore(2, V5, autostart=True, state_timeout_s=0.5)
    core.on_own(own(0.0, 0.0, -100.0))
    core.on_peer_state(peer(1, 1, 0.0, 0.0, 0.0), 0.0)
    core.on_presence(1, True, 0.0)
    z0 = core.step(0.4).slot_ned_m[2]  # type: ignore[index]
    d = core.step(0.6)  # the leader's state is 0.6 s old: lost by the state timeout
    assert (d.role, d.frontal_id, d.mode_wish, d.reason) == (
        Role.FOLLOWER,
        1,
        ModeWish.GUIDED,
        "isolated",
    )
    assert d.setpoint is not None and d.slot_ned_m is not None
    # the slot off the leader carried 0.6 s x 20 m/s east: (30, -30 + 100 + 12) (the local
    # frame centred on the own UAV's first report, (0, -100)); own and slot both move east at
    # 20 m/s, so the join layer's share of the height stays the same
    np.testing.assert_allclose(d.slot_ned_m[:2], [30.0, 82.0], atol=0.01)
    assert d.slot_ned_m[2] == pytest.approx(z0, abs=1e-6)
    assert core.step(2.98).slot_ned_m[2] == pytest.approx(z0, abs=1e-6)  # type: ignore[index]
    d = core.step(3.02)
    assert d.slot_ned_m[2] == pytest.approx(z0 - 20.0, abs=1e-6)  # type: ignore[index]
    np.testing.assert_allclose(d.slot_ned_m[:2], [30.0, 70.0 + 60.4], atol=0.01)  # type: ignore[index]
    events = [e for e in core.take_events() if e["kind"] in ("isolated", "fallback", "rejoined")]
    assert [(e["kind"], e["t_s"]) for e in events] == [("isolated", 0.6), ("fallback", 3.02)]
    assert events[1]["raise_m"] == 20.0
    # heard again at 4 s: a plain follower, the raise going back at 1.5 m/s
    core.on_peer_state(peer(1, 2, 4.0, 0.0, 80.0), 4.0)
    d = core.step(4.0)
    assert (d.role, d.reason) == (Role.FOLLOWER, "")
    # (a 0.1 s step at most: 20 - 0.15 m; within 1 cm, the Earth's curvature over 80 m)
    assert d.slot_ned_m[2] == pytest.approx(z0 - 20.0 + 1.5 * 0.1, abs=0.01)  # type: ignore[index]
    assert [e["kind"] for e in core.take_events() if e["kind"] == "rejoined"] == ["rejoined"]


def test_a_follower_does_not_take_the_lead_from_a_leader_it_never_heard() -> None:
    core = CompanionCore(2, V5, autostart=True)
    core.on_own(own(0.0, 0.0, -100.0, armed=True))
    d = core.step(1.0)  # nobody heard yet: acting leader on paper, but no mode change
    assert (d.role, d.mode_wish) == (Role.LEADER, ModeWish.NONE)
    core.on_peer_state(peer(1, 1, 1.0, 0.0, 0.0, mode=10, armed=True), 1.0)
    assert core.step(1.02).mode_wish is ModeWish.GUIDED


def _batch(k: KinematicState) -> KinematicState:
    """``k`` as a batch of one vehicle (a leading axis of length 1)."""
    return KinematicState(
        pos_ned_m=k.pos_ned_m[None],
        vel_ned_mps=k.vel_ned_mps[None],
        q_body_to_ned=k.q_body_to_ned[None],
        airspeed_mps=np.asarray(k.airspeed_mps)[None],
        omega_body_radps=None if k.omega_body_radps is None else k.omega_body_radps[None],
    )


def _add_axis(a: Any, unbatched_ndim: int) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    return a[None] if a.ndim == unbatched_ndim else a


def _batched_guidance_state(g: GuidanceState) -> GuidanceState:
    return GuidanceState(
        law=LawState(integral_m_s=_add_axis(g.law.integral_m_s, 1)),
        speed=SpeedLoopState(integral_m_s=_add_axis(g.speed.integral_m_s, 0)),
        coordination=CoordinationState(
            frontal_euler_rate_radps=_add_axis(g.coordination.frontal_euler_rate_radps, 1)
        ),
    )


def _batched_control_state(c: ControlState) -> ControlState:
    return ControlState(*(_add_axis(getattr(c, f.name), 0) for f in dataclasses.fields(c)))


def _first(obj: Any) -> Any:
    """A batch-of-one dataclass of arrays (GuidanceOutput, AttitudeSetpoint) unbatched."""
    return type(obj)(
        *(None if (v := getattr(obj, f.name)) is None else v[0] for f in dataclasses.fields(obj))
    )


class _BatchedController(SetpointController):
    """`SetpointController` on a batch of one: its numpy array code, not the per-vehicle
    float code that an unbatched call delegates to (`step_floats`). Being a subclass, it also
    sends `CompanionCore` down its array path."""

    calls = 0

    def step(  # type: ignore[override]
        self,
        accel_ned_mps2: Any,
        own: KinematicState,
        airspeed_cmd_mps: Any,
        dt_s: float,
        state: ControlState,
        *,
        turn_rate_ff_radps: Any = None,
        gamma_ref_rad: Any = None,
        euler_rate_cmd_radps: Any = None,
        along_error_m: Any = None,
    ) -> tuple[AttitudeSetpoint, ControlState]:
        def batch(x: Any, ndim: int) -> Any:
            return None if x is None else _add_axis(x, ndim)

        sp, nxt = super().step(
            batch(accel_ned_mps2, 1),
            _batch(own),
            batch(airspeed_cmd_mps, 0),
            dt_s,
            _batched_control_state(state),
            turn_rate_ff_radps=batch(turn_rate_ff_radps, 0),
            gamma_ref_rad=batch(gamma_ref_rad, 0),
            euler_rate_cmd_radps=batch(euler_rate_cmd_radps, 1),
            along_error_m=batch(along_error_m, 0),
        )
        assert sp.q_body_to_ned.shape == (1, 4) and nxt.bank_rad.shape == (1,)
        type(self).calls += 1
        return _first(sp), nxt  # the state stays batched between calls


_COORDINATION_ON = AttitudeCoordination(enabled=True)
_COORDINATION_OFF = AttitudeCoordination(enabled=False)


@pytest.mark.parametrize(
    "config",
    [
        GuidanceConfig(coordination=_COORDINATION_ON),
        GuidanceConfig(coordination=_COORDINATION_OFF),
        GuidanceConfig(slot_frame=SlotFrame.BODY, coordination=_COORDINATION_ON),
        GuidanceConfig(slot_frame=SlotFrame.COURSE, coordination=_COORDINATION_OFF),
        GuidanceConfig(law=ProportionalNavigation(), coordination=_COORDINATION_OFF),
        GuidanceConfig(law=NonlinearGuidance(), coordination=_COORDINATION_ON),
        GuidanceConfig(law=SlotPid(), coordination=_COORDINATION_OFF),
    ],
    ids=["heading-coordinated", "heading", "body-coordinated", "course", "pn", "ngl", "pid"],
)
def test_float_path_equals_array_path_through_a_turn_and_climb(
    config: GuidanceConfig, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The daemon's per-cycle path (floats: `follower_guidance_floats`, `step_floats`) gives
    the numbers of the array code (`guidance_step`, `SetpointController.step` on arrays).

    An unbatched call of the array API delegates to the float code itself, so the reference
    core runs both on a batch of one: `guidance_step` through a wrapper that adds the batch
    axis (the module's name, which only `CompanionCore._follow_arrays` calls), the controller
    through `_BatchedController`. The two cores see the same inputs at the same times.
    """
    guidance_calls = 0

    def batched_guidance_step(
        own: KinematicState,
        frontal: KinematicState,
        offset: Any,
        cfg: GuidanceConfig,
        state: GuidanceState,
        dt_s: float,
    ) -> tuple[GuidanceOutput, GuidanceState]:
        nonlocal guidance_calls
        out, nxt = guidance_step(
            _batch(own),
            _batch(frontal),
            _add_axis(offset, 1),
            cfg,
            _batched_guidance_state(state),
            dt_s,
        )
        assert out.slot_ned_m.shape == (1, 3)
        guidance_calls += 1
        return _first(out), nxt

    monkeypatch.setattr(companion_module, "guidance_step", batched_guidance_step)
    monkeypatch.setattr(_BatchedController, "calls", 0)
    fast = CompanionCore(2, V5, guidance=config, autostart=True)
    ref = CompanionCore(2, V5, guidance=config, controller=_BatchedController(), autostart=True)
    keys = ("q", "angles", "thrust", "body_rates", "airspeed", "slot", "slot_error")
    worst = dict.fromkeys(keys, 0.0)
    n_checked = rates_sent = 0
    for i in range(300):
        t = i * 0.02
        yaw = math.pi / 2 + 0.05 * t  # the frontal UAV turns right and climbs
        v = (-20.0 * math.sin(yaw - math.pi / 2), 20.0 * math.cos(yaw - math.pi / 2), -1.0)
        q = (math.cos(yaw / 2), 0.02, -0.01, math.sin(yaw / 2))
        lat, lon, h = _geo(10.0 * math.sin(0.1 * t), 20.0 * t, 1000.0 + t)
        front = VehicleState(1, i, t, lat, lon, h, v, q, (0.01, 0.0, 0.05), 21.0, True, 10)
        mine = own(t, 8.0, 20.0 * t - 60.0, mode=15, armed=True)
        for core in (fast, ref):
            core.on_own(mine)
            core.on_peer_state(front, t)
        a, b = fast.step(t + 0.005), ref.step(t + 0.005)
        assert (a.role, a.frontal_id, a.engaged, a.mode_wish) == (
            b.role,
            b.frontal_id,
            b.engaged,
            b.mode_wish,
        )
        assert a.setpoint is not None and b.setpoint is not None
        assert a.slot_ned_m is not None and b.slot_ned_m is not None
        assert a.slot_error_m is not None and b.slot_error_m is not None
        n_checked += 1
        sa, sb = a.setpoint, b.setpoint
        assert sa.thrust is not None and sb.thrust is not None
        # body rates: the coordination command when it is sent, none on either path otherwise
        assert (sa.body_rates_radps is None) == (sb.body_rates_radps is None)
        rates_a = (0.0, 0.0, 0.0) if sa.body_rates_radps is None else sa.body_rates_radps
        rates_b = (0.0, 0.0, 0.0) if sb.body_rates_radps is None else sb.body_rates_radps
        rates_sent += sa.body_rates_radps is not None
        for key, x, y in (
            ("q", sa.q_body_to_ned, sb.q_body_to_ned),
            (
                "angles",
                (sa.roll_rad, sa.pitch_rad, sa.yaw_rad),
                (sb.roll_rad, sb.pitch_rad, sb.yaw_rad),
            ),
            ("thrust", (sa.thrust,), (sb.thrust,)),
            ("body_rates", rates_a, rates_b),
            ("airspeed", (sa.airspeed_cmd_mps,), (sb.airspeed_cmd_mps,)),
            ("slot", a.slot_ned_m, b.slot_ned_m),
            ("slot_error", (a.slot_error_m,), (b.slot_error_m,)),
        ):
            worst[key] = max(worst[key], float(np.max(np.abs(np.subtract(x, y)))))
    # every one of the 300 decisions was a setpoint, and only the reference took the arrays
    assert n_checked == guidance_calls == _BatchedController.calls == 300
    # body rates go out with every setpoint or with none; never without coordination
    assert rates_sent in (0, 300)
    if not config.coordination.enabled:
        assert rates_sent == 0
    # quaternion, radians, throttle (0..1), m/s and metres: rounding apart, to 1e-9
    assert all(v <= 1e-9 for v in worst.values()), worst


def test_formation_frame_turns_a_second_row_slot_with_the_leader_not_the_frontal() -> None:
    """UAV 4 follows UAV 2 at (-30, -30, 0). The leader flies east; UAV 2 weaves north-east
    (14.14, 14.14) m/s. In the default FORMATION frame the slot is turned by the leader's
    course: 30 m north and 30 m west of UAV 2, (60, -60) for UAV 2 at (30, -30). In COURSE it
    turns with UAV 2's course (45°): -30·(r, r) - 30·(-r, r) = (0, -42.43) from UAV 2. Without
    the leader's state the FORMATION frame falls back to the frontal's course."""
    r = math.sqrt(0.5)
    lat, lon, h = _geo(30.0, -30.0, 1000.0)
    weave = VehicleState(
        2, 1, 0.0, lat, lon, h, (20.0 * r, 20.0 * r, 0.0), Q_EAST, (0.0, 0.0, 0.0), 20.0, False, 7
    )

    def slot(core: CompanionCore, with_leader: bool = True) -> np.ndarray:
        core.on_own(own(0.0, 0.0, -200.0))
        if with_leader:
            core.on_peer_state(peer(1, 1, 0.0, 0.0, 0.0), 0.0)
        core.on_peer_state(weave, 0.0)
        d = core.step(0.02)
        assert d.frontal_id == 2 and d.slot_ned_m is not None
        # the core's frame is centred at its own first position (0, -200); the states are
        # 0.02 s old and moved on along their velocity (0.28 m); the local frame of the
        # geodetic states agrees to a few mm
        return np.array(d.slot_ned_m[:2]) - [0.02 * 20 * r, 0.02 * 20 * r + 200.0]

    np.testing.assert_allclose(slot(CompanionCore(4, V5, autostart=True)), [60.0, -60.0], atol=0.01)
    course = CompanionCore(4, V5, autostart=True, guidance_overrides={"slot_frame": "course"})
    np.testing.assert_allclose(slot(course), [30.0, -30.0 - 60.0 * r], atol=0.01)
    alone = CompanionCore(4, V5, autostart=True)
    alone.on_own(own(0.0, 0.0, -200.0))
    np.testing.assert_allclose(slot(alone, with_leader=False), [30.0, -30.0 - 60.0 * r], atol=0.01)


def _hear(core: CompanionCore, t: float, where: dict[int, tuple[float, float]]) -> None:
    for uid, (n, e) in where.items():
        core.on_peer_state(peer(uid, int(t * 50) + 1, t, n, e), t)


def test_a_returning_uav_leads_the_one_behind_it_only_once_back_in_its_slot() -> None:
    """UAV 4's core, the V flying east (x forward = east, y right = south): UAV 2's slot is
    30 m back (west) and 30 m left (north) of the leader at (0, 0), so at (30, -30). UAV 2's
    companion ends and comes back 270 m behind its slot: 4 keeps following the leader at the
    two rows' offsets summed; 6 m from the slot it still does; at 4.9 m (under the 5 m radius)
    2 is settled and 4 follows it again. (States 0.4 s apart, within the state timeout.)"""
    core = CompanionCore(4, V5, autostart=True)
    core.on_own(own(0.0, 60.0, -60.0))
    formed = {1: (0.0, 0.0), 2: (30.0, -30.0), 3: (-30.0, -30.0), 5: (-60.0, -60.0)}
    _hear(core, 0.0, formed)
    assert core.step(0.02).frontal_id == 2
    core.on_presence(2, False, 0.1)
    assert core.step(0.12).frontal_id == 1
    others = {u: p for u, p in formed.items() if u != 2}
    core.on_presence(2, True, 5.0)
    for k, (n2, e2) in enumerate([(30.0, -300.0), (30.0, -36.0), (30.0, -34.9)]):
        t = 5.0 + 0.4 * k
        _hear(core, t, {**others, 2: (n2, e2)})
        d = core.step(t)
        assert d.frontal_id == (1 if k < 2 else 2), k
    settled = [e for e in core.take_events() if e["kind"] == "settled"]
    assert [(e["peer"], e["by"], e["t_s"]) for e in settled] == [(2, "radius", 5.8)]
    assert settled[0]["after_s"] == pytest.approx(0.8, abs=1e-9)
    assert settled[0]["slot_distance_m"] == pytest.approx(4.9, abs=0.01)


def test_a_returning_uav_is_settled_by_the_timeout_wherever_it_is() -> None:
    from swarm_companion.companion import RejoinRule

    core = CompanionCore(4, V5, autostart=True, rejoin=RejoinRule(timeout_s=2.0))
    core.on_own(own(0.0, 60.0, -60.0))
    formed = {1: (0.0, 0.0), 2: (30.0, -30.0), 3: (-30.0, -30.0), 5: (-60.0, -60.0)}
    _hear(core, 0.0, formed)
    core.on_presence(2, False, 0.1)
    far = {**formed, 2: (30.0, -300.0)}
    frontals = []
    core.on_presence(2, True, 5.0)
    for k in range(5):  # 5 s to 7 s, every 0.5 s
        t = 5.0 + 0.5 * k
        _hear(core, t, far)
        frontals.append(core.step(t).frontal_id)
    assert frontals == [1, 1, 1, 1, 2]  # 2 s after it was heard again
    (e,) = [e for e in core.take_events() if e["kind"] == "settled"]
    assert (e["by"], e["after_s"]) == ("timeout", 2.0)
    assert e["slot_distance_m"] == pytest.approx(270.0, abs=0.1)
    with pytest.raises(ValueError, match="radius_m"):
        RejoinRule(radius_m=0.0)
