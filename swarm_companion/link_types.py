"""The MAVLink adapter's records: configuration, own state, mode events, counters, setpoints.

Pure data and checks, no I/O: `LinkConfig` (how to reach the autopilot, rates and timeouts),
`OwnState` (the autopilot's latest state as `swarm_companion.link.AutopilotLink` assembles
it), `ModeEvent`, `LinkCounters`, `CommandResult` (COMMAND_ACK results), and the checks and
type_mask of one SET_ATTITUDE_TARGET (`check_setpoint`, `attitude_type_mask`).

Conventions: ``q_body_to_ned`` is the unit quaternion [w, x, y, z] that rotates body-frame
(forward-right-down) vectors into the autopilot's local NED frame; positions are WGS-84
latitude/longitude in degrees and altitude in metres above mean sea level (``alt_amsl_m``) or
above home (``alt_rel_m``); velocities are NED in m/s; body rates are rad/s in the body frame.
"Local" times (``*_rx_s``, ``received_s``) are this computer's `time.monotonic()` in seconds.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from swarm_companion.mav import mavlink
from swarm_companion.modes import FlightMode

ONBOARD_COMPONENT_ID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
AUTOPILOT_COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1

#: type_mask bits of SET_ATTITUDE_TARGET (MAVLink ATTITUDE_TARGET_TYPEMASK; ArduPlane and PX4
#: read them the same way): ignore body roll / pitch / yaw rate, ignore thrust, ignore attitude.
IGNORE_ROLL_RATE = mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE  # 1
IGNORE_PITCH_RATE = mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE  # 2
IGNORE_YAW_RATE = mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE  # 4
IGNORE_THRUST = mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE  # 64
IGNORE_ATTITUDE = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE  # 128
IGNORE_BODY_RATES = IGNORE_ROLL_RATE | IGNORE_PITCH_RATE | IGNORE_YAW_RATE  # 7

#: The streams the daemon needs, message id -> rate in Hz (HEARTBEAT is left at its 1 Hz).
DEFAULT_STREAMS_HZ: Mapping[int, float] = MappingProxyType(
    {
        mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0,
        mavlink.MAVLINK_MSG_ID_VFR_HUD: 50.0,
    }
)

_MAX_BODY_RATE_RADPS = 10.0  # |p|, |q|, |r| above this is not a fixed-wing command


class LinkError(RuntimeError):
    """The link could not be opened or used (no heartbeat, unsupported autopilot, ...)."""


class CommandResult(enum.IntEnum):
    """COMMAND_ACK.result (MAV_RESULT), plus TIMEOUT when no final answer came in time."""

    TIMEOUT = -1
    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5
    CANCELLED = 6
    COMMAND_LONG_ONLY = 7
    COMMAND_INT_ONLY = 8

    @classmethod
    def from_ack(cls, result: int) -> CommandResult:
        try:
            return cls(result)
        except ValueError:
            return cls.FAILED  # a result code newer than this enum: not a success


# --------------------------------------------------------------------------------------------
# Typed records
# --------------------------------------------------------------------------------------------


class ModeEventKind(enum.Enum):
    """What a `ModeEvent` reports."""

    ENGAGED = "engaged"  # the autopilot entered GUIDED/OFFBOARD after the companion asked
    TAKEOVER = "takeover"  # it left GUIDED/OFFBOARD after that: setpoints are now suppressed
    CHANGED = "changed"  # any other mode change seen in HEARTBEAT


@dataclass(frozen=True)
class ModeEvent:
    """A flight-mode change of the autopilot, queued for the daemon (`drain_events`)."""

    kind: ModeEventKind
    mode: FlightMode  # the new mode
    previous_mode: FlightMode
    custom_mode: int  # the raw HEARTBEAT.custom_mode of the new mode
    armed: bool
    autopilot_time_s: float  # estimated autopilot time when the HEARTBEAT arrived, s
    time_boot_s: float  # newest autopilot time stamp received before the HEARTBEAT, s
    received_s: float  # local monotonic time when the HEARTBEAT arrived, s


@dataclass(frozen=True)
class OwnState:
    """The autopilot's latest state, assembled from the newest message of each kind.

    Each group of fields has the local receive time of the message it came from
    (``*_rx_s``, monotonic seconds; NaN = never received) and, where the message carries one,
    its autopilot time stamp (``*_time_boot_s``): attitude and body rates from
    ATTITUDE_QUATERNION, geodetic position from GLOBAL_POSITION_INT, local position and
    velocity from LOCAL_POSITION_NED (velocity falls back to GLOBAL_POSITION_INT's cm/s
    values while LOCAL_POSITION_NED is missing), air data from VFR_HUD, armed and mode from
    HEARTBEAT. Unreceived numeric fields are NaN.
    """

    time_boot_s: float  # newest autopilot time stamp of any message, s since autopilot boot
    lat_deg: float  # WGS-84 latitude, deg
    lon_deg: float  # WGS-84 longitude, deg
    alt_amsl_m: float  # altitude above mean sea level, m
    alt_rel_m: float  # altitude above home, m
    pos_ned_m: tuple[float, float, float]  # local NED position at the autopilot's origin, m
    vel_ned_mps: tuple[float, float, float]  # ground velocity N, E, D, m/s
    q_body_to_ned: tuple[float, float, float, float]  # [w, x, y, z]
    omega_body_radps: tuple[float, float, float]  # body rates p, q, r, rad/s
    airspeed_mps: float  # indicated/true airspeed as the autopilot reports it, m/s
    groundspeed_mps: float
    climb_mps: float  # climb rate, m/s (positive up)
    throttle_pct: float  # current throttle, %
    armed: bool
    mode: FlightMode
    custom_mode: int  # raw HEARTBEAT.custom_mode
    attitude_time_boot_s: float
    global_time_boot_s: float
    local_time_boot_s: float
    attitude_rx_s: float
    global_rx_s: float
    local_rx_s: float
    vfr_rx_s: float
    heartbeat_rx_s: float
    received_s: float  # local monotonic time of the newest message folded in, s

    def age_s(self, now_s: float) -> float:
        """Age of the oldest of the essential groups (attitude, position, heartbeat), s.

        `now_s` is local monotonic time; inf while one of them was never received.
        """
        oldest = min(self.attitude_rx_s, self.global_rx_s, self.heartbeat_rx_s)
        return math.inf if math.isnan(oldest) else now_s - oldest


@dataclass(frozen=True)
class LinkCounters:
    """A snapshot of the link's counters since `open()`."""

    rx_by_type: Mapping[str, int]  # valid frames from the autopilot, by message type
    rx_bad_frames: int  # bad CRC, bad prefix or truncated frames (pymavlink BAD_DATA)
    rx_unknown: int  # valid frames of message ids the dialect does not know
    rx_other_source: int  # valid frames from other systems/components (ignored)
    rx_bad_values: int  # autopilot messages with non-finite or impossible values (dropped)
    rx_errors: int  # exceptions raised by the transport or the decoder (survived)
    heartbeats_sent: int
    setpoints_sent: int
    setpoints_suppressed: int  # not sent: the operator took over after GUIDED
    setpoints_rejected: int  # not sent: NaN/inf, bad quaternion, thrust outside 0..1, ...
    command_results: Mapping[str, int]  # "MAV_CMD_NAME:RESULT" -> count (RESULT may be TIMEOUT)
    events_dropped: int  # mode events lost because the daemon did not drain the queue
    clock_resets: int  # autopilot time jumped (reboot): the clock estimate started again
    rx_signing_refused: int = 0  # signing on: unsigned, wrongly signed or replayed (dropped)


@dataclass(frozen=True)
class LinkConfig:
    """How to reach the autopilot, and the link's rates and timeouts.

    `connection` is any pymavlink connection string: ``udpout:HOST:PORT`` (send first, e.g. to
    sim-autopilot), ``udpin:HOST:PORT`` (listen, e.g. for mavlink-router), ``tcp:HOST:PORT``,
    or a serial device path (``/dev/ttyAMA0``; `baud` applies). `system_id` is the vehicle's
    MAVLink system id, used both as our source system and as the autopilot we talk to.
    `streams_hz` maps message ids to the rate asked for with SET_MESSAGE_INTERVAL; a rate
    <= 0 turns a message off (interval -1), e.g. ATTITUDE (30), which duplicates
    ATTITUDE_QUATERNION, to save the companion's CPU (each message costs it ~50-90 us).
    """

    connection: str
    baud: int = 115200
    system_id: int = 1
    component_id: int = ONBOARD_COMPONENT_ID
    autopilot_component_id: int = AUTOPILOT_COMPONENT_ID
    streams_hz: Mapping[int, float] = field(default_factory=lambda: DEFAULT_STREAMS_HZ)
    strict_streams: bool = True  # open() fails if a stream request is not ACCEPTED
    heartbeat_period_s: float = 1.0  # wall s
    heartbeat_timeout_s: float = 10.0  # wall s to wait for the autopilot's first HEARTBEAT
    ready_timeout_s: float = 5.0  # wall s to wait for the first state and a locked clock
    ack_timeout_s: float = 0.5  # wall s per COMMAND_LONG attempt
    command_retries: int = 3  # resends after the first attempt (MAVLink command protocol)
    in_progress_timeout_s: float = 5.0  # wall s to wait after MAV_RESULT_IN_PROGRESS
    clock_window_s: float = 2.0  # wall s of time stamps behind the clock estimate
    event_queue_size: int = 256
    # MAVLink 2 signing: the 32-byte secret shared with the autopilot (None: unsigned). Every
    # frame sent is signed; every frame received must be signed with it, newer than its
    # stream's last, or it is dropped and counted (`swarm_companion.signing`).
    signing_key: bytes | None = field(default=None, repr=False)
    signing_link_id: int = 0

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"LinkConfig.{name}: {why}, got {getattr(self, name)!r}")

        if self.signing_key is not None and (
            not isinstance(self.signing_key, bytes) or len(self.signing_key) != 32
        ):
            raise ValueError("LinkConfig.signing_key: expected 32 bytes")
        if not isinstance(self.signing_link_id, int) or not 0 <= self.signing_link_id <= 255:
            raise bad("signing_link_id", "expected an integer 0..255")

        if not isinstance(self.connection, str) or not self.connection.strip():
            raise bad("connection", "expected a pymavlink connection string")
        for name in ("system_id", "component_id", "autopilot_component_id"):
            v = getattr(self, name)
            if not isinstance(v, int) or not 1 <= v <= 255:
                raise bad(name, "expected an integer 1..255")
        if not isinstance(self.baud, int) or self.baud <= 0:
            raise bad("baud", "expected a positive integer")
        for name in (
            "heartbeat_period_s",
            "heartbeat_timeout_s",
            "ready_timeout_s",
            "ack_timeout_s",
            "in_progress_timeout_s",
            "clock_window_s",
        ):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not (math.isfinite(v) and v > 0):
                raise bad(name, "expected a positive number of seconds")
        if not isinstance(self.command_retries, int) or self.command_retries < 0:
            raise bad("command_retries", "expected an integer >= 0")
        if not isinstance(self.event_queue_size, int) or self.event_queue_size < 1:
            raise bad("event_queue_size", "expected an integer >= 1")
        for msg_id, hz in self.streams_hz.items():
            if not isinstance(msg_id, int) or not 0 <= msg_id < (1 << 24):
                raise ValueError(f"LinkConfig.streams_hz: message id {msg_id!r} is not valid")
            if not isinstance(hz, int | float) or not math.isfinite(hz) or hz > 1000.0:
                raise ValueError(
                    f"LinkConfig.streams_hz[{msg_id}]: expected a rate in Hz <= 1000"
                    f" (<= 0 turns the message off), got {hz!r}"
                )


# --------------------------------------------------------------------------------------------
# Pure helpers: setpoint checks and the clock estimator
# --------------------------------------------------------------------------------------------


class SetpointError(ValueError):
    """An attitude setpoint that must not be sent; the message names the bad field."""


def check_setpoint(
    q_body_to_ned: Sequence[float] | np.ndarray,
    thrust: float | None,
    body_rates_radps: Sequence[float] | np.ndarray | None,
) -> tuple[tuple[float, float, float, float], float | None, tuple[float, float, float] | None]:
    """Validate and normalise one attitude setpoint; raises SetpointError naming the problem.

    `q_body_to_ned` [w, x, y, z] must be finite with a norm in 0.5..1.5 (it is normalised);
    `thrust` is 0..1, or None for "hold airspeed" (the autopilot's own speed loop); body rates
    (rad/s, body frame) finite and at most 10 rad/s each.
    """
    try:  # plain floats: this runs for every setpoint, and numpy costs more than the checks
        w, x, y, z = map(float, q_body_to_ned)
    except (TypeError, ValueError):
        shape = np.shape(q_body_to_ned)
        raise SetpointError(
            f"q_body_to_ned must have 4 components [w, x, y, z], got {shape}"
        ) from None
    if not (math.isfinite(w) and math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise SetpointError(f"q_body_to_ned is not finite: {[w, x, y, z]}")
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if not 0.5 <= norm <= 1.5:
        raise SetpointError(f"q_body_to_ned norm {norm:.3g} is not near 1")
    qn = (w / norm, x / norm, y / norm, z / norm)
    if thrust is not None:
        if not isinstance(thrust, int | float | np.floating) or not math.isfinite(thrust):
            raise SetpointError(f"thrust is not a finite number: {thrust!r}")
        if not 0.0 <= float(thrust) <= 1.0:
            raise SetpointError(f"thrust {float(thrust):.3g} outside 0..1")
    rates: tuple[float, float, float] | None = None
    if body_rates_radps is not None:
        r = np.asarray(body_rates_radps, dtype=float)
        if r.shape != (3,):
            raise SetpointError(f"body_rates must have 3 components (p, q, r), got {r.shape}")
        if not np.all(np.isfinite(r)):
            raise SetpointError(f"body_rates is not finite: {r.tolist()}")
        if float(np.max(np.abs(r))) > _MAX_BODY_RATE_RADPS:
            raise SetpointError(f"body_rates {r.tolist()} exceed {_MAX_BODY_RATE_RADPS} rad/s")
        rates = (float(r[0]), float(r[1]), float(r[2]))
    return qn, None if thrust is None else float(thrust), rates


def attitude_type_mask(has_body_rates: bool, has_thrust: bool = True) -> int:
    """SET_ATTITUDE_TARGET type_mask: attitude always used; rates and thrust only if given.

    Without a thrust the ignore-thrust bit (64) tells the autopilot to hold its airspeed with
    its own speed loop (ArduPlane, PX4 TECS, sim-autopilot).
    """
    return (0 if has_body_rates else IGNORE_BODY_RATES) | (0 if has_thrust else IGNORE_THRUST)
