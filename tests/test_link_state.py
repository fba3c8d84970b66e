"""The link's message state on its own: messages in, own state, modes and counters out, no socket."""

from __future__ import annotations

import math
from typing import Any

from swarm_companion.link_state import Engagement, LinkState, PendingCommand
from swarm_companion.link_types import CommandResult, LinkConfig, ModeEventKind
from swarm_companion.mav import mavlink
from swarm_companion.modes import AutopilotKind, FlightMode


def _from(msg: Any, sysid: int = 3, compid: int = 1) -> Any:
    """A message as the parser hands it over: packed and decoded from (sysid, compid)."""
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return mav.decode(bytearray(msg.pack(mav)))


def _heartbeat(custom_mode: int, armed: bool = False, sysid: int = 3) -> Any:
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
        mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
    )
    hb = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base, custom_mode, 4, 3
    )
    return _from(hb, sysid)


def test_messages_become_the_own_state_and_the_clock() -> None:
    s = LinkState(LinkConfig("udpout:127.0.0.1:9", system_id=3))
    assert s.own_state() is None
    s.handle(_heartbeat(7), 10.0)
    assert (s.kind, s.f["mode"]) == (AutopilotKind.ARDUPILOT, FlightMode.CRUISE)
    q = (math.cos(0.5), 0.0, 0.0, math.sin(0.5))
    s.handle(_from(mavlink.MAVLink_attitude_quaternion_message(2000, *q, 0.1, 0.0, 0.0)), 10.01)
    assert s.own_state() is None  # no position yet
    s.handle(
        _from(
            mavlink.MAVLink_global_position_int_message(
                2000, -353632620, 1491652370, 1000000, 975000, 2000, -100, 50, 9000
            )
        ),
        10.02,
    )
    own = s.own_state()
    assert own is not None and s.position_count == 1
    assert (own.lat_deg, own.lon_deg, own.alt_amsl_m, own.alt_rel_m) == (
        -35.363262,
        149.165237,
        1000.0,
        975.0,
    )
    assert own.vel_ned_mps == (20.0, -1.0, 0.5)  # cm/s, while no LOCAL_POSITION_NED came
    # float32 on the wire: to 1e-7
    assert max(abs(a - b) for a, b in zip(own.q_body_to_ned, q, strict=True)) < 1e-7
    assert abs(own.omega_body_radps[0] - 0.1) < 1e-7 and own.omega_body_radps[1:] == (0.0, 0.0)
    assert (own.time_boot_s, own.global_rx_s) == (2.0, 10.02)
    assert s.own_state() is own  # built once per message
    assert s.rx_by_type == {"HEARTBEAT": 1, "ATTITUDE_QUATERNION": 1, "GLOBAL_POSITION_INT": 1}


def test_the_velocity_of_a_local_position_is_used_only_while_it_is_fresh() -> None:
    """A few LOCAL_POSITION_NED at start (an autopilot's default streams, before the daemon
    turns them off) must not freeze the velocity: GLOBAL_POSITION_INT's takes over once the
    local one is more than 0.25 s of autopilot time older."""
    s = LinkState(LinkConfig("udpout:127.0.0.1:9", system_id=3))
    s.handle(_heartbeat(7), 10.0)
    q = (1.0, 0.0, 0.0, 0.0)
    s.handle(_from(mavlink.MAVLink_attitude_quaternion_message(1000, *q, 0.0, 0.0, 0.0)), 10.0)

    def gpi(ms: int, vn_cmps: int) -> Any:
        return _from(
            mavlink.MAVLink_global_position_int_message(
                ms, -353632620, 1491652370, 1000000, 975000, vn_cmps, 0, 0, 9000
            )
        )

    s.handle(_from(mavlink.MAVLink_local_position_ned_message(1000, 0, 0, 0, 1.5, 2.5, 0.5)), 10.0)
    s.handle(gpi(1250, 2000), 10.25)  # 0.25 s after the local one: still the local velocity
    own = s.own_state()
    assert own is not None and own.vel_ned_mps == (1.5, 2.5, 0.5)
    s.handle(gpi(1260, 2000), 10.26)  # 0.26 s: the global one's, 20 m/s north
    own = s.own_state()
    assert own is not None and own.vel_ned_mps == (20.0, 0.0, 0.0)
    s.handle(gpi(5000, -700), 14.0)
    own = s.own_state()
    assert own is not None and own.vel_ned_mps == (-7.0, 0.0, 0.0)


def test_bad_and_foreign_messages_are_counted_not_taken() -> None:
    s = LinkState(LinkConfig("udpout:127.0.0.1:9", system_id=3))
    s.handle(_heartbeat(7, sysid=4), 1.0)  # another vehicle
    nan_q = (math.nan, 0.0, 0.0, 1.0)
    s.handle(_from(mavlink.MAVLink_attitude_quaternion_message(5, *nan_q, 0, 0, 0)), 1.0)
    far = mavlink.MAVLink_global_position_int_message(5, 950000000, 0, 0, 0, 0, 0, 0, 0)
    s.handle(_from(far), 1.0)  # latitude 95°
    assert (s.rx_other_source, s.rx_bad_values, s.kind) == (1, 2, None)
    assert s.own_state() is None


def test_guided_engages_after_a_request_and_leaving_it_is_a_takeover() -> None:
    s = LinkState(LinkConfig("udpout:127.0.0.1:9", system_id=3))
    s.handle(_heartbeat(7), 1.0)
    s.engagement = Engagement.REQUESTED
    s.handle(_heartbeat(15, armed=True), 2.0)
    s.handle(_heartbeat(12, armed=True), 3.0)
    kinds = [(e.kind, e.mode, e.previous_mode) for e in s.events]
    assert kinds == [
        (ModeEventKind.ENGAGED, FlightMode.GUIDED, FlightMode.CRUISE),
        (ModeEventKind.TAKEOVER, FlightMode.LOITER, FlightMode.GUIDED),
    ]
    assert s.engagement is Engagement.RELEASED


def test_the_ack_answers_the_pending_command_only() -> None:
    s = LinkState(LinkConfig("udpout:127.0.0.1:9", system_id=3))
    s.pending = PendingCommand(mavlink.MAV_CMD_DO_SET_MODE)

    def ack(command: int, result: int, target_component: int = 191) -> Any:
        return _from(
            mavlink.MAVLink_command_ack_message(command, result, 0, 0, 3, target_component)
        )

    s.handle(ack(mavlink.MAV_CMD_DO_SET_MODE, 0, target_component=190), 1.0)  # the GCS's
    s.handle(ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0), 1.0)  # another command's
    assert s.pending.result is None
    s.handle(ack(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_IN_PROGRESS), 1.0)
    assert s.pending.in_progress and s.pending.result is None
    s.handle(ack(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_DENIED), 1.1)
    assert s.pending.result is CommandResult.DENIED
