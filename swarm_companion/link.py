"""The companion's MAVLink adapter: own autopilot state in, GUIDED and attitude setpoints out.

`AutopilotLink` is the only place in `swarm_companion` that does MAVLink I/O for the daemon.
It opens any pymavlink connection string (``udpout:HOST:PORT``, ``udpin:HOST:PORT``,
``tcp:HOST:PORT``, or a serial device such as ``/dev/ttyACM0`` with a baud rate), talks as
the onboard computer of its own vehicle (source system = the autopilot's system id, as
ArduPilot expects of companions; component 191, MAV_COMP_ID_ONBOARD_COMPUTER) and:

- sends HEARTBEAT at 1 Hz (wall clock) as MAV_TYPE_ONBOARD_CONTROLLER / MAV_AUTOPILOT_INVALID;
- waits (bounded) for the autopilot's HEARTBEAT (component 1) and learns whether it is
  ArduPilot or PX4, which decides the mode numbers (`FlightMode` is this module's own enum);
- asks for ATTITUDE_QUATERNION, GLOBAL_POSITION_INT, LOCAL_POSITION_NED and VFR_HUD at 50 Hz
  with MAV_CMD_SET_MESSAGE_INTERVAL and checks every COMMAND_ACK;
- keeps the latest `OwnState`, assembled by one background reader thread that blocks in
  select() on the connection and a wake-up pipe (no polling), under a lock; on UDP links the
  control-rate messages (ATTITUDE_QUATERNION, GLOBAL_POSITION_INT, VFR_HUD) are decoded by
  `swarm_companion.mavfast` and everything else by pymavlink (see that module for why);
- arms, changes mode (COMMAND_LONG MAV_CMD_DO_SET_MODE, ACK awaited with a bounded timeout and
  retries per the MAVLink command protocol) and streams SET_ATTITUDE_TARGET;
- notices an operator take-over: once the companion has put the autopilot in GUIDED (ArduPlane)
  or OFFBOARD (PX4), a HEARTBEAT in any other mode stops `send_attitude_target` (it returns
  False and counts the setpoint as suppressed) and queues a `ModeEvent` for the daemon.

Conventions: ``q_body_to_ned`` is the unit quaternion [w, x, y, z] that rotates body-frame
(forward-right-down) vectors into the autopilot's local NED frame; positions are WGS-84
latitude/longitude in degrees and altitude in metres above mean sea level (``alt_amsl_m``) or
above home (``alt_rel_m``); velocities are NED in m/s; body rates are rad/s in the body frame.
"Local" times (``*_rx_s``, ``received_s``) are this computer's `time.monotonic()` in seconds.

Time base. The daemon's loop runs on the autopilot's clock, so it runs at any ``--speedup`` of
the simulator. `ClockEstimator` maps local monotonic time to autopilot time from the
``time_boot_ms`` stamps of the streamed messages: a least-squares line (autopilot seconds
against local seconds) over the last `ClockEstimator.window_s` of samples, refitted every
`ClockEstimator.RATE_REFIT_S`, gives the rate (simulated seconds per wall second, 1.0 on real
hardware), and the line is anchored on the upper envelope of the samples of the last
`ClockEstimator.envelope_s` (0.1 s), because a stamp can only be older than the moment its
message arrives. The anchor is kept that short so that a
simulator that falls behind its nominal speed-up (a loaded machine) is followed within a tenth
of a second instead of being extrapolated from its fastest moment. TIMESYNC (which sim-autopilot, ArduPilot and PX4 answer) was the alternative; the
stamps were chosen because they cost no extra traffic, give ~150 samples per second instead
of one round trip per request, also work on one-way radio links and through routers that do
not forward TIMESYNC, and the one-way delay they leave as a bias is small (about 0.1 ms on
loopback, under 1 ms for one message at 921600 baud). The test suite uses TIMESYNC as the
independent reference instead.

Timeouts in this module (heartbeat wait, COMMAND_ACK wait, `wait_autopilot_time`'s guard) are
in wall seconds: they bound a round trip over the transport, which does not get faster with the
simulator's speed-up, so they never expire early at a high speed-up.

A peer's bad frame never raises: bad CRC / bad prefix frames, unknown message ids, frames from
other systems or components and messages with non-finite values are dropped and counted in
`LinkCounters`.
"""

from __future__ import annotations

import enum
import logging
import math
import os
import select
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType, TracebackType
from typing import Any, ClassVar

import numpy as np

from swarm_companion.mav import mavlink, mavutil
from swarm_companion.mavfast import (
    FastDecoder,
    FastMessage,
    control_rate_decoder,
    encode_set_attitude_target,
)

log = logging.getLogger("swarm_companion.link")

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
_TIME_BOOT_WRAP_MS = 1 << 32


class LinkError(RuntimeError):
    """The link could not be opened or used (no heartbeat, unsupported autopilot, ...)."""


# --------------------------------------------------------------------------------------------
# Autopilot types, modes and command results
# --------------------------------------------------------------------------------------------


class AutopilotKind(enum.Enum):
    """The flight-controller firmware family, from HEARTBEAT.autopilot."""

    ARDUPILOT = "ardupilot"  # MAV_AUTOPILOT_ARDUPILOTMEGA (3); sim-autopilot says this too
    PX4 = "px4"  # MAV_AUTOPILOT_PX4 (12)


class FlightMode(enum.Enum):
    """The flight modes the companion reasons about, independent of the firmware's numbering.

    GUIDED means "flying the companion's setpoints": ArduPlane GUIDED (custom mode 15) or PX4
    OFFBOARD. AUTO is the uploaded mission (ArduPlane AUTO 10, PX4 AUTO.MISSION), LOITER a
    circle (ArduPlane LOITER 12, PX4 AUTO.LOITER), RTL the return home (ArduPlane RTL 11, PX4
    AUTO.RTL), CRUISE ArduPlane's heading/altitude hold (7, no PX4 equivalent), MANUAL the
    pilot's sticks (ArduPlane MANUAL 0, PX4 MANUAL). Any other mode decodes as OTHER.
    """

    GUIDED = "guided"
    AUTO = "auto"
    LOITER = "loiter"
    RTL = "rtl"
    CRUISE = "cruise"
    MANUAL = "manual"
    OTHER = "other"


# ArduPlane custom-mode numbers (ArduPlane mode.h, Mode::Number).
ARDUPLANE_MODES: Mapping[FlightMode, int] = MappingProxyType(
    {
        FlightMode.MANUAL: 0,
        FlightMode.CRUISE: 7,
        FlightMode.AUTO: 10,
        FlightMode.RTL: 11,
        FlightMode.LOITER: 12,
        FlightMode.GUIDED: 15,
    }
)

# PX4 (main mode, sub mode) pairs (px4_custom_mode.h). HEARTBEAT.custom_mode carries the main
# mode in bits 16-23 and the sub mode in bits 24-31; DO_SET_MODE takes them as param2, param3.
PX4_MAIN_MANUAL, PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD = 1, 4, 6
PX4_SUB_AUTO_LOITER, PX4_SUB_AUTO_MISSION, PX4_SUB_AUTO_RTL = 3, 4, 5
PX4_MODES: Mapping[FlightMode, tuple[int, int]] = MappingProxyType(
    {
        FlightMode.MANUAL: (PX4_MAIN_MANUAL, 0),
        FlightMode.AUTO: (PX4_MAIN_AUTO, PX4_SUB_AUTO_MISSION),
        FlightMode.LOITER: (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER),
        FlightMode.RTL: (PX4_MAIN_AUTO, PX4_SUB_AUTO_RTL),
        FlightMode.GUIDED: (PX4_MAIN_OFFBOARD, 0),
    }
)


def px4_custom_mode(main_mode: int, sub_mode: int) -> int:
    """HEARTBEAT.custom_mode of a PX4 (main, sub) mode pair."""
    return ((main_mode & 0xFF) << 16) | ((sub_mode & 0xFF) << 24)


def decode_mode(kind: AutopilotKind, custom_mode: int) -> FlightMode:
    """The `FlightMode` of a HEARTBEAT custom_mode from an autopilot of this kind."""
    if kind is AutopilotKind.ARDUPILOT:
        for mode, number in ARDUPLANE_MODES.items():
            if number == custom_mode:
                return mode
        return FlightMode.OTHER
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    for mode, (m, s) in PX4_MODES.items():
        if m == main and (s == sub or m != PX4_MAIN_AUTO):
            return mode
    return FlightMode.OTHER


def set_mode_params(kind: AutopilotKind, mode: FlightMode) -> tuple[float, float, float]:
    """MAV_CMD_DO_SET_MODE (param1 base mode, param2, param3) for `mode` on this autopilot.

    ArduPilot: (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom mode number, 0); PX4: (the same
    flag, main mode, sub mode). Raises ValueError for a mode the autopilot does not have.
    """
    flag = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    if kind is AutopilotKind.ARDUPILOT and mode in ARDUPLANE_MODES:
        return flag, float(ARDUPLANE_MODES[mode]), 0.0
    if kind is AutopilotKind.PX4 and mode in PX4_MODES:
        main, sub = PX4_MODES[mode]
        return flag, float(main), float(sub)
    raise ValueError(f"flight mode {mode.name} cannot be commanded on a {kind.value} autopilot")


def autopilot_kind(heartbeat_autopilot: int) -> AutopilotKind | None:
    """The firmware family of a HEARTBEAT.autopilot value, None if not ArduPilot or PX4."""
    if heartbeat_autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return AutopilotKind.ARDUPILOT
    if heartbeat_autopilot == mavlink.MAV_AUTOPILOT_PX4:
        return AutopilotKind.PX4
    return None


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

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"LinkConfig.{name}: {why}, got {getattr(self, name)!r}")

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
    thrust: float,
    body_rates_radps: Sequence[float] | np.ndarray | None,
) -> tuple[tuple[float, float, float, float], float, tuple[float, float, float] | None]:
    """Validate and normalise one attitude setpoint; raises SetpointError naming the problem.

    `q_body_to_ned` [w, x, y, z] must be finite with a norm in 0.5..1.5 (it is normalised);
    `thrust` is 0..1; body rates (rad/s, body frame) finite and at most 10 rad/s each.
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
    return qn, float(thrust), rates


def attitude_type_mask(has_body_rates: bool) -> int:
    """SET_ATTITUDE_TARGET type_mask: attitude and thrust always used; rates only if given."""
    return 0 if has_body_rates else IGNORE_BODY_RATES


class ClockEstimator:
    """Autopilot time as a function of local monotonic time, from (local, autopilot) samples.

    Pure: the caller passes both times in. Samples are kept over the last `window_s` local
    seconds, at most one per `window_s / max_samples` (the freshest of each slot). The rate
    (autopilot seconds per local second) is the least-squares slope once the samples span
    `min_span_s`, 1.0 before (after a restart: the rate before it), refitted every
    `RATE_REFIT_S` (at once until measured); the line is then lifted onto the upper envelope
    of the samples of the last `envelope_s` local seconds, because a time stamp can only be
    older than the moment its message arrived.

    A sample more than `reset_jump_s` autopilot seconds ahead of the line (a resumed or
    restarted simulator), or older than the previous sample by as much (an autopilot reboot),
    starts the estimate again from that sample at once. Samples that lag the line by more than
    `reset_jump_s` but still move forward are what a reader held up for a moment reads late
    (at a speed-up of 10, 100 ms of wall time is 1 s of autopilot time), or a paused autopilot:
    they are left out, and they restart the estimate only when the lag lasts `reset_confirm_s`
    local seconds. After a restart the rate measured before it stands until it is measured
    again.
    """

    REFIT_S = 0.05  # local seconds between refits of the line's offset (the envelope)
    RATE_REFIT_S = 0.5  # local seconds between least-squares refits of its slope

    def __init__(
        self,
        window_s: float = 2.0,
        max_samples: int = 200,
        min_span_s: float = 0.2,
        reset_jump_s: float = 1.0,
        envelope_s: float = 0.1,
        reset_confirm_s: float = 0.05,
    ) -> None:
        if not (
            window_s > 0
            and max_samples >= 2
            and min_span_s > 0
            and reset_jump_s > 0
            and reset_confirm_s >= 0
        ) or not (0 < envelope_s <= window_s):
            raise ValueError(
                "ClockEstimator: window, span, jump must be > 0, confirm >= 0,"
                " max_samples >= 2, 0 < envelope_s <= window_s"
            )
        self.reset_confirm_s = reset_confirm_s
        self.window_s = window_s
        self.envelope_s = envelope_s
        self.min_span_s = min_span_s
        self.reset_jump_s = reset_jump_s
        self._slot_s = window_s / max_samples
        self._samples: deque[tuple[float, float]] = deque(maxlen=max_samples + 1)
        self._fit: tuple[float, float, float] | None = None  # (local_ref, autopilot_ref, rate)
        self._rate_hint = 1.0  # the last fitted rate: cheap prediction between fits
        self._rate_prior = 1.0  # the rate until one is measured (the last one, after a restart)
        self._lag_since: float | None = None  # local time the samples began to lag the line
        self._last_slot = -1  # index of the newest sample's slot of local time
        self._rate_fit_s: float | None = None  # local time of the last slope fit
        self._rate_measured = False  # that fit had the samples span min_span_s
        self._last_added: tuple[float, float] | None = None  # the pair `add` was last given
        self.resets = 0

    def __len__(self) -> int:
        return len(self._samples)

    @property
    def span_s(self) -> float:
        """Local seconds between the oldest and the newest sample."""
        if len(self._samples) < 2:
            return 0.0
        return self._samples[-1][0] - self._samples[0][0]

    @property
    def locked(self) -> bool:
        """True once the samples span `min_span_s`, so the rate is measured, not assumed."""
        return self.span_s >= self.min_span_s

    def add(self, local_s: float, autopilot_s: float) -> bool:
        """Fold in one sample; True if it restarted the estimate (a jump in autopilot time)."""
        pair = (local_s, autopilot_s)
        if pair == self._last_added:  # the frames of one datagram share both times: a no-op
            return False
        self._last_added = pair
        if not (math.isfinite(local_s) and math.isfinite(autopilot_s)):
            return False
        reset = False
        s = self._samples
        if s:
            last_l, last_a = s[-1]
            ahead = autopilot_s - (last_a + self._rate_hint * (local_s - last_l))
            if ahead > self.reset_jump_s or autopilot_s < last_a - self.reset_jump_s:
                reset = True  # no delay explains a leap ahead, or time going back
            elif ahead < -self.reset_jump_s:  # late, or the autopilot paused: wait and see
                if self._lag_since is None:
                    self._lag_since = local_s
                if local_s - self._lag_since < self.reset_confirm_s:
                    return False
                reset = True
            self._lag_since = None
            if reset:
                if self._rate_measured:
                    self._rate_prior = self._rate_hint
                s.clear()
                self._rate_hint = self._rate_prior
                self._rate_fit_s = None
                self._rate_measured = False
                self.resets += 1
        slot = math.floor(local_s / self._slot_s)
        if s and slot == self._last_slot:
            last_l, last_a = s[-1]
            if autopilot_s - last_a > self._rate_hint * (local_s - last_l):
                s[-1] = (local_s, autopilot_s)  # fresher than the slot's sample: keep this one
                if self._fit is None or local_s - self._fit[0] >= self.REFIT_S:
                    self._fit = None
            return reset
        s.append((local_s, autopilot_s))
        self._last_slot = slot
        while len(s) > 2 and local_s - s[0][0] > self.window_s:
            s.popleft()
        # refit at most every REFIT_S of local time (the line moves slowly; between refits it
        # extrapolates), or at once when the clock restarted
        if reset or self._fit is None or local_s - self._fit[0] >= self.REFIT_S:
            self._fit = None
        return reset

    def _solve(self) -> tuple[float, float, float]:
        if self._fit is not None:
            return self._fit
        s = self._samples
        l_ref = s[-1][0]
        rate = self._rate_hint
        if (
            self._rate_fit_s is None
            or not self._rate_measured
            or l_ref - self._rate_fit_s >= self.RATE_REFIT_S
        ):
            # least-squares slope over the window, in plain floats (a few hundred samples,
            # a few times a second: cheaper than building arrays on every refit)
            rate = self._rate_prior
            n = len(s)
            self._rate_measured = n >= 2 and l_ref - s[0][0] >= self.min_span_s
            if self._rate_measured:
                a0 = s[0][1]
                mean_l = sum(p[0] for p in s) / n
                mean_a = sum(p[1] - a0 for p in s) / n
                var = cov = 0.0
                for loc, ap in s:
                    dx = loc - mean_l
                    var += dx * dx
                    cov += dx * (ap - a0 - mean_a)
                if var > 0.0:
                    slope = cov / var
                    if math.isfinite(slope) and slope > 0.0:
                        rate = slope
            self._rate_fit_s = l_ref
        # the line through the upper envelope of the recent samples
        cut = l_ref - self.envelope_s
        a_ref = -math.inf
        for loc, ap in reversed(s):
            if loc < cut:
                break
            a_ref = max(a_ref, ap - rate * (loc - l_ref))
        self._fit = (l_ref, a_ref, rate)
        self._rate_hint = rate
        return self._fit

    @property
    def rate(self) -> float:
        """Autopilot seconds per local second (until locked: 1.0, or the rate before a restart)."""
        return self._rate_prior if not self._samples else self._solve()[2]

    def estimate(self, local_s: float) -> float:
        """Autopilot time at local time `local_s`, s; NaN before the first sample."""
        if not self._samples:
            return math.nan
        l_ref, a_ref, rate = self._solve()
        return a_ref + rate * (local_s - l_ref)


class RateMeter:
    """The rate of one message stream in autopilot Hz, over its last `n` time stamps."""

    def __init__(self, n: int = 64) -> None:
        self._stamps: deque[float] = deque(maxlen=n)

    def add(self, autopilot_s: float) -> None:
        if self._stamps and autopilot_s < self._stamps[-1]:
            self._stamps.clear()  # autopilot time went back: start again
        self._stamps.append(autopilot_s)

    def rate_hz(self) -> float:
        """Messages per autopilot second; NaN with fewer than two stamps or no time between."""
        if len(self._stamps) < 2:
            return math.nan
        span = self._stamps[-1] - self._stamps[0]
        return (len(self._stamps) - 1) / span if span > 0 else math.nan


# --------------------------------------------------------------------------------------------
# The adapter
# --------------------------------------------------------------------------------------------


class _Engagement(enum.Enum):
    IDLE = "idle"  # not asked for GUIDED (or asked to leave it): setpoints flow (PX4 wants
    # them before it enters OFFBOARD; ArduPlane ignores them outside GUIDED)
    REQUESTED = "requested"  # asked; waiting for a HEARTBEAT in GUIDED
    ENGAGED = "engaged"  # the autopilot flies our setpoints
    RELEASED = "released"  # it left GUIDED after ENGAGED: setpoints suppressed


@dataclass
class _Pending:
    command: int
    result: CommandResult | None = None
    in_progress: bool = False


def _finite(*values: float) -> bool:
    return all(map(math.isfinite, values))


_NAN3 = (math.nan, math.nan, math.nan)


class AutopilotLink:
    """MAVLink link from the companion to its own flight controller (a context manager).

    ``with AutopilotLink(LinkConfig("udpout:127.0.0.1:14560")) as link:`` opens the
    connection, waits for the autopilot, requests the streams and waits for the first state;
    leaving the block (or `close()`) stops the reader thread and closes the connection on
    every path. All public methods are thread-safe. `clock` is the local monotonic clock in
    seconds (receive times and the autopilot-clock estimate are on it). `on_position`, if
    given, is called on the reader thread with the new `OwnState` after every
    GLOBAL_POSITION_INT; it must not block.
    """

    def __init__(
        self,
        config: LinkConfig,
        clock: Callable[[], float] = time.monotonic,
        on_position: Callable[[OwnState], None] | None = None,
    ) -> None:
        self.config = config
        self._now = clock
        # (the daemon publishes its state from there without waking its loop)
        self._on_position = on_position
        self.position_count = 0  # GLOBAL_POSITION_INT reports folded in (read without the lock)
        self._own_cache: OwnState | None = None  # OwnState of the current fields (under _lock)
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._send_lock = threading.Lock()
        self._command_lock = threading.Lock()
        self._stop = threading.Event()
        self._conn: Any = None
        self._thread: threading.Thread | None = None
        self._wake_r = -1
        self._wake_w = -1
        self._closed = False
        # state, guarded by _lock
        self._kind: AutopilotKind | None = None
        self._unsupported_autopilot: int | None = None
        self._clock = ClockEstimator(window_s=config.clock_window_s)
        self._meters: dict[str, RateMeter] = {}
        self._engagement = _Engagement.IDLE
        self._events: deque[ModeEvent] = deque()
        self._pending: _Pending | None = None
        self._stream_results: dict[int, CommandResult] = {}
        self._f: dict[str, Any] = {
            "time_boot_s": math.nan,
            "lat_deg": math.nan,
            "lon_deg": math.nan,
            "alt_amsl_m": math.nan,
            "alt_rel_m": math.nan,
            "pos_ned_m": _NAN3,
            "vel_ned_mps": _NAN3,
            "q_body_to_ned": (math.nan,) * 4,
            "omega_body_radps": _NAN3,
            "airspeed_mps": math.nan,
            "groundspeed_mps": math.nan,
            "climb_mps": math.nan,
            "throttle_pct": math.nan,
            "armed": False,
            "mode": FlightMode.OTHER,
            "custom_mode": 0,
            "attitude_time_boot_s": math.nan,
            "global_time_boot_s": math.nan,
            "local_time_boot_s": math.nan,
            "attitude_rx_s": math.nan,
            "global_rx_s": math.nan,
            "local_rx_s": math.nan,
            "vfr_rx_s": math.nan,
            "heartbeat_rx_s": math.nan,
            "received_s": math.nan,
        }
        self._last_time_boot_ms: int | None = None
        self._time_boot_wraps = 0
        # counters, guarded by _lock
        self._rx_by_type: Counter[str] = Counter()
        self._rx_bad_frames = 0
        self._rx_unknown = 0
        self._rx_other_source = 0
        self._rx_bad_values = 0
        self._rx_errors = 0
        self._heartbeats_sent = 0
        self._setpoints_sent = 0
        self._setpoints_suppressed = 0
        self._setpoints_rejected = 0
        self._command_results: Counter[str] = Counter()
        self._events_dropped = 0

    # --- lifetime -----------------------------------------------------------------------------
    def __enter__(self) -> AutopilotLink:
        """Open the link (unless `open()` was already called) and return it."""
        return self if self.is_open else self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def open(self) -> AutopilotLink:
        """Connect, wait for the autopilot, request the streams, wait for the first state.

        Raises LinkError (after closing everything) when the connection cannot be opened, no
        HEARTBEAT comes from (system_id, autopilot_component_id) within heartbeat_timeout_s,
        the autopilot is neither ArduPilot nor PX4, a stream request is refused (with
        strict_streams), or the state does not arrive within ready_timeout_s.
        """
        if self._conn is not None or self._closed:
            raise LinkError("AutopilotLink.open(): a link can be opened once")
        cfg = self.config
        try:
            self._conn = mavutil.mavlink_connection(
                cfg.connection,
                baud=cfg.baud,
                source_system=cfg.system_id,
                source_component=cfg.component_id,
            )
        except Exception as e:  # pymavlink raises OSError, ValueError, SerialException, ...
            self._closed = True
            raise LinkError(f"cannot open MAVLink connection {cfg.connection!r}: {e}") from e
        try:
            self._wake_r, self._wake_w = os.pipe()
            os.set_blocking(self._wake_r, False)
            os.set_blocking(self._wake_w, False)
            self._thread = threading.Thread(
                target=self._reader, name=f"mavlink-link-{cfg.system_id}", daemon=True
            )
            self._thread.start()
            self._await_heartbeat()
            self._request_streams()
            self._await_ready()
        except BaseException:
            self.close()
            raise
        log.info(
            "link up on %s: %s autopilot, system %d, mode %s",
            cfg.connection,
            self.autopilot_kind.value,
            cfg.system_id,
            self.mode().name,
        )
        return self

    def close(self) -> None:
        """Stop the reader thread and close the connection (idempotent, never raises)."""
        self._closed = True
        self._stop.set()
        if self._wake_w >= 0:
            try:
                os.write(self._wake_w, b"x")
            except OSError:
                pass
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)
            if thread.is_alive():  # cannot happen unless the transport hangs in a syscall
                log.error("MAVLink reader thread did not stop within 5 s")
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except Exception as e:
                log.warning("closing %s: %s", self.config.connection, e)
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._wake_r = self._wake_w = -1
        with self._cond:
            self._cond.notify_all()

    @property
    def is_open(self) -> bool:
        return self._conn is not None and not self._closed

    def _await_heartbeat(self) -> None:
        cfg = self.config
        with self._cond:
            ok = self._cond.wait_for(
                lambda: (
                    self._kind is not None
                    or self._unsupported_autopilot is not None
                    or self._stop.is_set()
                ),
                timeout=cfg.heartbeat_timeout_s,
            )
            unsupported = self._unsupported_autopilot
        if unsupported is not None:
            raise LinkError(
                f"autopilot on {cfg.connection!r} (system {cfg.system_id}) reports"
                f" MAV_AUTOPILOT {unsupported}; only ArduPilot (3) and PX4 (12) are supported"
            )
        if not ok or self._kind is None:
            raise LinkError(
                f"no HEARTBEAT from system {cfg.system_id} component"
                f" {cfg.autopilot_component_id} on {cfg.connection!r}"
                f" within {cfg.heartbeat_timeout_s:g} s"
            )

    def _request_streams(self) -> None:
        failed = []
        for msg_id, hz in self.config.streams_hz.items():
            interval_us = 1e6 / hz if hz > 0 else -1.0
            result = self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, interval_us))
            with self._lock:
                self._stream_results[msg_id] = result
            if result is not CommandResult.ACCEPTED:
                failed.append(f"{_msg_name(msg_id)}: {result.name}")
        if failed:
            text = "SET_MESSAGE_INTERVAL not accepted for " + ", ".join(failed)
            if self.config.strict_streams:
                raise LinkError(f"{text} (on {self.config.connection!r})")
            log.warning(text)

    def _await_ready(self) -> None:
        cfg = self.config
        with self._cond:
            ok = self._cond.wait_for(
                lambda: (
                    self._stop.is_set()
                    or (
                        self._clock.locked
                        and not math.isnan(self._f["attitude_rx_s"])
                        and not math.isnan(self._f["global_rx_s"])
                    )
                ),
                timeout=cfg.ready_timeout_s,
            )
        if not ok or self._stop.is_set():
            raise LinkError(
                f"no ATTITUDE_QUATERNION and GLOBAL_POSITION_INT stream from system"
                f" {cfg.system_id} on {cfg.connection!r} within {cfg.ready_timeout_s:g} s"
            )

    # --- the reader thread ----------------------------------------------------------------------
    def _reader(self) -> None:
        conn = self._conn
        next_heartbeat = self._now()
        # one MAVLink frame per datagram: the 50 Hz streams skip pymavlink's parser
        fast = control_rate_decoder() if isinstance(conn, mavutil.mavudp) else None
        while not self._stop.is_set():
            now = self._now()
            if now >= next_heartbeat:
                self._send_heartbeat()
                next_heartbeat = max(next_heartbeat + self.config.heartbeat_period_s, now)
            batch: list[tuple[Any, float]] = []
            more = False
            positions = self.position_count
            try:
                if fast is not None and conn.mav.signing.secret_key is None:
                    more = self._read_datagrams(conn, fast, batch)
                else:
                    for _ in range(64):
                        msg = conn.recv_msg()
                        if msg is None:
                            break
                        batch.append((msg, self._now()))
                    more = len(batch) == 64
            except Exception as e:  # the transport or decoder failed: count, back off, go on
                with self._lock:
                    self._rx_errors += 1
                    errors = self._rx_errors
                if errors == 1 or errors % 100 == 0:
                    log.warning("MAVLink receive error #%d on %s: %s", errors, conn.address, e)
                self._stop.wait(0.1)
                continue
            if batch:
                with self._cond:
                    for msg, rx_s in batch:
                        self._handle(msg, rx_s)
                    self._cond.notify_all()
                if self._on_position is not None and self.position_count != positions:
                    state = self.own_state()
                    if state is not None:
                        try:
                            self._on_position(state)
                        except Exception:  # a failing hook must not stop the reader
                            log.exception("on_position hook failed")
                if more:
                    continue  # more may be waiting: read on before sleeping
            wait_s = max(next_heartbeat - self._now(), 0.0)
            fd = conn.fd
            if fd is None:  # a transport without a file descriptor: nothing to select on
                self._stop.wait(min(wait_s, 0.005))
                continue
            try:
                readable, _, _ = select.select([fd, self._wake_r], [], [], wait_s)
            except (OSError, ValueError):
                self._stop.wait(0.1)  # fd closed under us (serial unplugged): retry slowly
                continue
            if self._wake_r in readable:
                try:
                    os.read(self._wake_r, 64)
                except OSError:
                    pass

    def _read_datagrams(self, conn: Any, fast: FastDecoder, batch: list[tuple[Any, float]]) -> bool:
        """Read up to 64 waiting datagrams into ``batch``: the control-rate messages through
        ``fast``, everything else through pymavlink exactly as ``recv_msg`` would. True when
        it stopped at the limit (more may be waiting)."""
        mav = conn.mav
        # udpout: nothing of mavudp.recv's client bookkeeping applies, read the socket itself
        port = conn.port if not (conn.udp_server or conn.broadcast) else None
        for _ in range(64):
            if port is None:
                data = conn.recv()
            else:
                try:
                    data = port.recv(65535)
                except (BlockingIOError, InterruptedError, ConnectionRefusedError):
                    data = b""  # (mavudp.recv's answer to EAGAIN and ECONNREFUSED)
            if not data:
                return False
            now = self._now()
            for part in fast.split(data) if mav.buf_len() == 0 else (data,):
                if type(part) is FastMessage:
                    batch.append((part, now))
                    continue
                if conn.first_byte:
                    conn.auto_mavlink_version(part)
                    mav = conn.mav
                for m in mav.parse_buffer(part) or ():
                    conn.post_message(m)
                    batch.append((m, now))
        return True

    def _send_heartbeat(self) -> None:
        msg = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
            mavlink.MAV_AUTOPILOT_INVALID,
            0,
            0,
            mavlink.MAV_STATE_ACTIVE,
            3,
        )
        if self._send(msg):
            with self._lock:
                self._heartbeats_sent += 1

    def _send(self, msg: Any) -> bool:
        conn = self._conn
        if conn is None or self._closed:
            return False
        with self._send_lock:
            try:
                conn.mav.send(msg)
            except Exception as e:  # a full buffer or a dead port must not kill the caller
                log.debug("send %s failed: %s", msg.get_type(), e)
                return False
        return True

    def _send_frame(self, build: Callable[[Any], bytes | None]) -> bool | None:
        """Write the frame ``build(mav)`` makes, as ``mav.send`` would (sequence number and
        counters): True if written, False if the link is closed or the write failed, None
        (nothing written) when ``build`` returns None and pymavlink must build the message."""
        conn = self._conn
        if conn is None or self._closed:
            return False
        with self._send_lock:
            mav = conn.mav
            frame = build(mav)
            if frame is None:
                return None
            try:
                conn.write(frame)
            except Exception as e:  # a full buffer or a dead port must not kill the caller
                log.debug("send of a %d-byte frame failed: %s", len(frame), e)
                return False
            mav.seq = (mav.seq + 1) % 256
            mav.total_packets_sent += 1
            mav.total_bytes_sent += len(frame)
        return True

    # --- message handling (called with _lock held) -----------------------------------------------
    def _handle(self, msg: Any, rx_s: float) -> None:
        mtype: str = msg.get_type()
        if mtype == "BAD_DATA":
            self._rx_bad_frames += 1
            return
        if mtype.startswith("UNKNOWN"):
            self._rx_unknown += 1
            return
        cfg = self.config
        if (msg.get_srcSystem(), msg.get_srcComponent()) != (
            cfg.system_id,
            cfg.autopilot_component_id,
        ):
            self._rx_other_source += 1
            return
        self._rx_by_type[mtype] += 1
        self._own_cache = None  # fields may change from here on
        stamp_ms = getattr(msg, "time_boot_ms", None)
        stamp_s = math.nan
        if isinstance(stamp_ms, int):
            stamp_s = self._unwrap_time_boot(stamp_ms)
            jumped = self._clock.add(rx_s, stamp_s)
            if jumped:
                log.warning("autopilot time jumped to %.3f s: clock estimate restarted", stamp_s)
            newest = self._f["time_boot_s"]
            if jumped or math.isnan(newest) or stamp_s > newest:
                self._f["time_boot_s"] = stamp_s
        handler = self._HANDLERS.get(mtype)
        if handler is not None and not handler(self, msg, rx_s, stamp_s):
            self._rx_bad_values += 1
            return
        # messages without a stamp (VFR_HUD) are built in the same autopilot step as the
        # stamped ones, so the newest stamp seen is their time to within one step
        t_msg = stamp_s if not math.isnan(stamp_s) else self._f["time_boot_s"]
        if not math.isnan(t_msg):
            meter = self._meters.get(mtype)
            if meter is None:
                meter = self._meters[mtype] = RateMeter()
            meter.add(t_msg)
        self._f["received_s"] = rx_s

    def _unwrap_time_boot(self, ms: int) -> float:
        last = self._last_time_boot_ms
        if last is not None and ms < last - (_TIME_BOOT_WRAP_MS >> 1):
            self._time_boot_wraps += 1  # uint32 milliseconds wrapped (after 49.7 days)
        elif last is not None and ms > last + (_TIME_BOOT_WRAP_MS >> 1) and self._time_boot_wraps:
            self._time_boot_wraps -= 1  # a late message from before the wrap
        self._last_time_boot_ms = ms
        return (ms + self._time_boot_wraps * _TIME_BOOT_WRAP_MS) * 1e-3

    def _on_heartbeat(self, msg: Any, rx_s: float, stamp_s: float) -> bool:
        if msg.type in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER):
            return True  # a component-1 heartbeat that is not an autopilot's: ignore it
        if self._kind is None:
            kind = autopilot_kind(int(msg.autopilot))
            if kind is None:
                self._unsupported_autopilot = int(msg.autopilot)
                return False
            self._kind = kind
            self._f["mode"] = decode_mode(kind, int(msg.custom_mode))
            self._f["custom_mode"] = int(msg.custom_mode)
        kind = self._kind
        custom = int(msg.custom_mode)
        mode = decode_mode(kind, custom)
        armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        previous = self._f["mode"]
        previous_custom = self._f["custom_mode"]
        self._f.update(armed=armed, mode=mode, custom_mode=custom, heartbeat_rx_s=rx_s)
        event_kind: ModeEventKind | None = None
        if self._engagement is _Engagement.REQUESTED and mode is FlightMode.GUIDED:
            self._engagement = _Engagement.ENGAGED
            event_kind = ModeEventKind.ENGAGED
        elif self._engagement is _Engagement.ENGAGED and mode is not FlightMode.GUIDED:
            self._engagement = _Engagement.RELEASED
            event_kind = ModeEventKind.TAKEOVER
            log.warning("autopilot left GUIDED for %s: setpoints suppressed", mode.name)
        elif custom != previous_custom:
            event_kind = ModeEventKind.CHANGED
        if event_kind is not None:
            self._queue_event(
                ModeEvent(
                    event_kind,
                    mode,
                    previous,
                    custom,
                    armed,
                    self._clock.estimate(rx_s),
                    self._f["time_boot_s"],
                    rx_s,
                )
            )
        return True

    def _queue_event(self, event: ModeEvent) -> None:
        if len(self._events) >= self.config.event_queue_size:
            self._events.popleft()
            self._events_dropped += 1
        self._events.append(event)

    def _on_attitude_quaternion(self, msg: Any, rx_s: float, stamp_s: float) -> bool:
        q = (float(msg.q1), float(msg.q2), float(msg.q3), float(msg.q4))
        w = (float(msg.rollspeed), float(msg.pitchspeed), float(msg.yawspeed))
        q1, q2, q3, q4 = q
        if not _finite(*q, *w) or not 0.5 < math.sqrt(q1 * q1 + q2 * q2 + q3 * q3 + q4 * q4) < 1.5:
            return False
        self._f.update(
            q_body_to_ned=q, omega_body_radps=w, attitude_time_boot_s=stamp_s, attitude_rx_s=rx_s
        )
        return True

    def _on_global_position_int(self, msg: Any, rx_s: float, stamp_s: float) -> bool:
        lat, lon = msg.lat * 1e-7, msg.lon * 1e-7
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            return False
        self._f.update(
            lat_deg=lat,
            lon_deg=lon,
            alt_amsl_m=msg.alt * 1e-3,
            alt_rel_m=msg.relative_alt * 1e-3,
            global_time_boot_s=stamp_s,
            global_rx_s=rx_s,
        )
        if math.isnan(self._f["local_rx_s"]):  # no LOCAL_POSITION_NED: use the cm/s velocity
            self._f["vel_ned_mps"] = (msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01)
        self.position_count += 1
        return True

    def _on_local_position_ned(self, msg: Any, rx_s: float, stamp_s: float) -> bool:
        pos = (float(msg.x), float(msg.y), float(msg.z))
        vel = (float(msg.vx), float(msg.vy), float(msg.vz))
        if not _finite(*pos, *vel):
            return False
        self._f.update(pos_ned_m=pos, vel_ned_mps=vel, local_time_boot_s=stamp_s, local_rx_s=rx_s)
        return True

    def _on_vfr_hud(self, msg: Any, rx_s: float, stamp_s: float) -> bool:
        vals = (float(msg.airspeed), float(msg.groundspeed), float(msg.climb))
        if not _finite(*vals):
            return False
        self._f.update(
            airspeed_mps=vals[0],
            groundspeed_mps=vals[1],
            climb_mps=vals[2],
            throttle_pct=float(msg.throttle),
            vfr_rx_s=rx_s,
        )
        return True

    def _on_command_ack(self, msg: Any, rx_s: float, stamp_s: float) -> bool:
        cfg = self.config
        if msg.target_system not in (0, cfg.system_id) or msg.target_component not in (
            0,
            cfg.component_id,
        ):
            return True  # an answer to another component (a ground station): not ours
        p = self._pending
        if p is not None and p.command == int(msg.command) and p.result is None:
            result = CommandResult.from_ack(int(msg.result))
            if result is CommandResult.IN_PROGRESS:
                p.in_progress = True
            else:
                p.result = result
        return True

    def _on_statustext(self, msg: Any, rx_s: float, stamp_s: float) -> bool:
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode(errors="replace")
        log.info("autopilot: %s", text.rstrip("\x00"))
        return True

    _HANDLERS: ClassVar[dict[str, Callable[[AutopilotLink, Any, float, float], bool]]] = {
        "HEARTBEAT": _on_heartbeat,
        "ATTITUDE_QUATERNION": _on_attitude_quaternion,
        "GLOBAL_POSITION_INT": _on_global_position_int,
        "LOCAL_POSITION_NED": _on_local_position_ned,
        "VFR_HUD": _on_vfr_hud,
        "COMMAND_ACK": _on_command_ack,
        "STATUSTEXT": _on_statustext,
    }

    # --- reading ----------------------------------------------------------------------------------
    @property
    def autopilot_kind(self) -> AutopilotKind:
        """ArduPilot or PX4, learned from the first HEARTBEAT (LinkError before that)."""
        kind = self._kind
        if kind is None:
            raise LinkError("the autopilot type is not known yet: no HEARTBEAT received")
        return kind

    def own_state(self) -> OwnState | None:
        """The latest state; None until HEARTBEAT, attitude and position have all arrived."""
        with self._lock:
            return self._own_state_locked()

    def _own_state_locked(self) -> OwnState | None:
        f = self._f
        if math.isnan(f["heartbeat_rx_s"]) or math.isnan(f["attitude_rx_s"]):
            return None
        if math.isnan(f["global_rx_s"]):
            return None
        if self._own_cache is None:  # built once per message: the reader and the loop share it
            self._own_cache = OwnState(**f)
        return self._own_cache

    def mode(self) -> FlightMode:
        """The autopilot's mode from its latest HEARTBEAT (OTHER before the first)."""
        with self._lock:
            mode: FlightMode = self._f["mode"]
            return mode

    @property
    def engaged(self) -> bool:
        """True while the autopilot flies our setpoints (GUIDED/OFFBOARD after our request)."""
        with self._lock:
            return self._engagement is _Engagement.ENGAGED

    @property
    def taken_over(self) -> bool:
        """True after the autopilot left GUIDED/OFFBOARD; cleared by `request_guided()`."""
        with self._lock:
            return self._engagement is _Engagement.RELEASED

    def counters(self) -> LinkCounters:
        with self._lock:
            return LinkCounters(
                rx_by_type=MappingProxyType(dict(self._rx_by_type)),
                rx_bad_frames=self._rx_bad_frames,
                rx_unknown=self._rx_unknown,
                rx_other_source=self._rx_other_source,
                rx_bad_values=self._rx_bad_values,
                rx_errors=self._rx_errors,
                heartbeats_sent=self._heartbeats_sent,
                setpoints_sent=self._setpoints_sent,
                setpoints_suppressed=self._setpoints_suppressed,
                setpoints_rejected=self._setpoints_rejected,
                command_results=MappingProxyType(dict(self._command_results)),
                events_dropped=self._events_dropped,
                clock_resets=self._clock.resets,
            )

    def stream_results(self) -> Mapping[int, CommandResult]:
        """The ACK result of each SET_MESSAGE_INTERVAL request made by `open()`."""
        with self._lock:
            return MappingProxyType(dict(self._stream_results))

    def message_rates_hz(self) -> Mapping[str, float]:
        """Measured rate of each autopilot message type, per autopilot second.

        From the messages' own time_boot_ms where they carry one (VFR_HUD does not: its
        receive times are mapped onto the autopilot clock).
        """
        with self._lock:
            return MappingProxyType({k: m.rate_hz() for k, m in self._meters.items()})

    def drain_events(self) -> list[ModeEvent]:
        """Every queued `ModeEvent`, oldest first; the queue is left empty."""
        if not self._events:  # the per-cycle case; a deque's length is read atomically
            return []
        with self._lock:
            out = list(self._events)
            self._events.clear()
            return out

    def wait_event(self, timeout_s: float) -> bool:
        """Block until a `ModeEvent` is queued (True) or `timeout_s` wall seconds pass."""
        with self._cond:
            return self._cond.wait_for(
                lambda: bool(self._events) or self._stop.is_set(), timeout=timeout_s
            ) and bool(self._events)

    def wait_state(
        self, predicate: Callable[[OwnState], bool], timeout_s: float
    ) -> OwnState | None:
        """Block until the latest `OwnState` satisfies `predicate`; None after `timeout_s` wall s.

        The predicate runs on the reader's updates with the link's lock held: keep it short.
        """
        found: list[OwnState] = []

        def check() -> bool:
            if self._stop.is_set():
                return True
            st = self._own_state_locked()
            if st is not None and predicate(st):
                found.append(st)
                return True
            return False

        with self._cond:
            self._cond.wait_for(check, timeout=timeout_s)
        return found[0] if found else None

    def wait_mode(self, mode: FlightMode, timeout_s: float) -> bool:
        """Block until a HEARTBEAT reports `mode` (True) or `timeout_s` wall seconds pass."""
        with self._cond:
            return self._cond.wait_for(
                lambda: self._f["mode"] is mode or self._stop.is_set(), timeout=timeout_s
            ) and (self._f["mode"] is mode)

    # --- the autopilot's clock ----------------------------------------------------------------
    def autopilot_time_s(self) -> float:
        """The autopilot's time now, s since its boot (NaN before the first time stamp)."""
        return self.autopilot_time_at(self._now())

    def autopilot_time_at(self, local_s: float) -> float:
        """The autopilot's time at local monotonic time `local_s`, s."""
        with self._lock:
            return self._clock.estimate(local_s)

    def clock_rate(self) -> float:
        """Estimated autopilot seconds per local second (the simulator's speed-up)."""
        with self._lock:
            return self._clock.rate

    def wait_autopilot_time(self, t_s: float, timeout_s: float) -> bool:
        """Sleep until the autopilot's clock reaches `t_s` (True), at most `timeout_s` wall s.

        Sleeps the wall time the estimate says is left, (t_s - now) / rate, and re-checks
        (the rate estimate may move meanwhile); returns False on timeout or `close()`.
        """
        deadline = self._now() + timeout_s
        while True:
            now = self._now()
            with self._lock:
                est, rate = self._clock.estimate(now), self._clock.rate
            if est >= t_s:
                return True
            left = deadline - now
            if left <= 0 or self._stop.is_set():
                return False
            if math.isnan(est):  # no time stamp yet: wait for the reader
                with self._cond:
                    self._cond.wait(timeout=left)
                continue
            self._stop.wait(min((t_s - est) / max(rate, 1e-3), left))

    # --- commands -----------------------------------------------------------------------------
    def command_long(
        self,
        command: int,
        params: Sequence[float],
        timeout_s: float | None = None,
    ) -> CommandResult:
        """Send COMMAND_LONG to the autopilot and wait for its COMMAND_ACK.

        `params` are param1..param7 (missing ones are 0). Each attempt waits `timeout_s`
        (default ack_timeout_s) wall seconds; unanswered attempts are resent with the
        confirmation field counting up, command_retries times. After IN_PROGRESS the final
        answer is awaited for in_progress_timeout_s. One command is in flight at a time.
        """
        cfg = self.config
        if len(params) > 7:
            raise ValueError(f"COMMAND_LONG takes 7 parameters, got {len(params)}")
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        ack_timeout = cfg.ack_timeout_s if timeout_s is None else timeout_s
        with self._command_lock:
            pending = _Pending(int(command))
            with self._lock:
                self._pending = pending
            try:
                result = CommandResult.TIMEOUT
                for attempt in range(cfg.command_retries + 1):
                    msg = mavlink.MAVLink_command_long_message(
                        cfg.system_id,
                        cfg.autopilot_component_id,
                        int(command),
                        min(attempt, 255),
                        *p,
                    )
                    if not self._send(msg):
                        break
                    with self._cond:
                        self._cond.wait_for(
                            lambda: (
                                pending.result is not None
                                or pending.in_progress
                                or self._stop.is_set()
                            ),
                            timeout=ack_timeout,
                        )
                        if pending.in_progress and pending.result is None:
                            self._cond.wait_for(
                                lambda: pending.result is not None or self._stop.is_set(),
                                timeout=cfg.in_progress_timeout_s,
                            )
                        if pending.result is not None:
                            result = pending.result
                            break
                        if pending.in_progress or self._stop.is_set():
                            break
            finally:
                with self._lock:
                    self._pending = None
                    self._command_results[f"{_cmd_name(int(command))}:{result.name}"] += 1
        if result is not CommandResult.ACCEPTED:
            log.warning("%s -> %s", _cmd_name(int(command)), result.name)
        return result

    def arm(self, armed: bool, timeout_s: float | None = None) -> CommandResult:
        """Arm (True) or disarm (False) with MAV_CMD_COMPONENT_ARM_DISARM."""
        return self.command_long(
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0 if armed else 0.0,), timeout_s
        )

    def set_mode(self, mode: FlightMode, timeout_s: float | None = None) -> CommandResult:
        """Command a flight mode with MAV_CMD_DO_SET_MODE, numbered for this autopilot.

        Asking for GUIDED arms the take-over watch: once a HEARTBEAT shows GUIDED (OFFBOARD on
        PX4), leaving it suppresses setpoints. PX4 only enters OFFBOARD while setpoints are
        already streaming (above 2 Hz), so start `send_attitude_target` first there. Asking
        for any other mode ends the engagement without a take-over (the companion chose to
        leave; its setpoints are not suppressed, and the autopilot ignores them outside
        GUIDED). A refused or unanswered command leaves the engagement as it was.
        Raises ValueError for a mode this autopilot does not have.
        """
        params = set_mode_params(self.autopilot_kind, mode)
        target = _Engagement.REQUESTED if mode is FlightMode.GUIDED else _Engagement.IDLE
        with self._lock:
            before, self._engagement = self._engagement, target
        result = self.command_long(mavlink.MAV_CMD_DO_SET_MODE, params, timeout_s)
        if result is not CommandResult.ACCEPTED:
            with self._lock:
                if self._engagement is target:
                    self._engagement = before
        return result

    def request_guided(self, timeout_s: float = 3.0) -> CommandResult:
        """Put the autopilot in GUIDED (OFFBOARD) and wait until its HEARTBEAT confirms it.

        Returns ACCEPTED once engaged; the refusal if the command was refused; TIMEOUT if it
        was accepted but no HEARTBEAT in GUIDED came within `timeout_s` wall seconds (the
        request stays armed: a later GUIDED heartbeat still engages).
        """
        result = self.set_mode(FlightMode.GUIDED)
        if result is not CommandResult.ACCEPTED:
            return result
        with self._cond:
            engaged = self._cond.wait_for(
                lambda: self._engagement is _Engagement.ENGAGED or self._stop.is_set(),
                timeout=timeout_s,
            )
            engaged = engaged and self._engagement is _Engagement.ENGAGED
        return CommandResult.ACCEPTED if engaged else CommandResult.TIMEOUT

    def send_attitude_target(
        self,
        q_body_to_ned: Sequence[float] | np.ndarray,
        thrust: float,
        body_rates: Sequence[float] | np.ndarray | None = None,
    ) -> bool:
        """Send one SET_ATTITUDE_TARGET; True if it went out.

        `q_body_to_ned` [w, x, y, z] is the attitude to hold (ArduPlane and PX4 fixed-wing
        take roll and pitch from it), `thrust` the throttle 0..1, `body_rates` optional
        (p, q, r) rad/s feed-forward (type_mask bits 1|2|4 set when None). time_boot_ms is
        on the autopilot's clock. Returns False, and counts it, when the values are not a
        valid setpoint (NaN, inf, thrust outside 0..1, ...; see `check_setpoint`) or when the
        operator took over after GUIDED (until `request_guided()` is called again).
        """
        try:
            q, thr, rates = check_setpoint(q_body_to_ned, thrust, body_rates)
        except SetpointError as e:
            with self._lock:
                self._setpoints_rejected += 1
                n = self._setpoints_rejected
            if n == 1 or n % 1000 == 0:
                log.warning("setpoint #%d rejected: %s", n, e)
            return False
        now = self._now()
        with self._lock:
            if self._engagement is _Engagement.RELEASED:
                self._setpoints_suppressed += 1
                return False
            t_ap = self._clock.estimate(now)
        cfg = self.config
        time_boot_ms = 0 if math.isnan(t_ap) else round(t_ap * 1000.0) % _TIME_BOOT_WRAP_MS
        r = rates if rates is not None else (0.0, 0.0, 0.0)
        mask = attitude_type_mask(rates is not None)
        sent = self._send_frame(
            lambda mav: encode_set_attitude_target(
                mav, time_boot_ms, cfg.system_id, cfg.autopilot_component_id, mask, q, r, thr
            )
        )
        if sent is None:  # signing or MAVLink 1: pymavlink builds it
            sent = self._send(
                mavlink.MAVLink_set_attitude_target_message(
                    time_boot_ms, cfg.system_id, cfg.autopilot_component_id, mask, q, *r, thr
                )
            )
        if not sent:
            return False
        with self._lock:
            self._setpoints_sent += 1
        return True


def _enum_name(prefix: str, value: int) -> str:
    enums: Iterable[tuple[int, Any]] = mavlink.enums.get(prefix, {}).items()
    for k, entry in enums:
        if k == value:
            return str(entry.name)
    return f"{prefix}_{value}"


def _cmd_name(command: int) -> str:
    return _enum_name("MAV_CMD", command)


def _msg_name(msg_id: int) -> str:
    cls = mavlink.mavlink_map.get(msg_id)
    return str(cls.msgname) if cls is not None else f"message {msg_id}"
