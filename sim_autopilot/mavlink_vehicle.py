"""The MAVLink endpoint of the simulated autopilot: a pure protocol core and a UDP server around it.

`MavlinkVehicle` is the core. It wraps a `SimVehicle`, takes datagrams (bytes) and returns
the messages to send; `step()` advances the vehicle by one dt_s and returns that step's
telemetry. It reads no clock and owns no socket: its time is the vehicle's simulated time,
so every rate and protocol timeout is in simulated seconds and scales with the speed-up.

`MavlinkServer` is the thin adapter: one UDP socket bound to the `udpin` address, a wall
clock mapped onto simulated time (`speedup` simulated seconds per wall second), select()
until the next step is due or a datagram arrives, and every outgoing message sent to every
peer heard from in the last `peer_timeout_s` wall seconds plus the `--out` destinations.

Behaviour follows ArduPlane SITL where MAVLink leaves a choice: HEARTBEAT says
MAV_TYPE_FIXED_WING / MAV_AUTOPILOT_ARDUPILOTMEGA with ArduPlane custom-mode numbers, the
legacy SET_MODE message is acknowledged with COMMAND_ACK(command=11), REQUEST_DATA_STREAM
sets group rates, and SET_MESSAGE_INTERVAL overrides a single message's rate (it wins over
the group rate; interval 0 goes back to the default, -1 turns the message off).

Rejected input is dropped and counted (see `EndpointCounters`); the counts are reported in
SYS_STATUS and, at most every `REPORT_PERIOD_S` of simulated time, in a STATUSTEXT:
  - errors_comm: datagrams that held bytes that are not a valid MAVLink frame (bad prefix,
    bad CRC, unknown message id, truncated), plus the frames signing refused (below);
    drop_rate_comm: the share of datagrams with a bad frame, in c%;
  - errors_count1: frames addressed to another system or component;
  - errors_count2: SET_ATTITUDE_TARGET setpoints the vehicle rejected (NaN, out of range);
  - errors_count3: PARAM_SET requests rejected (unknown name, NaN, out of range);
  - errors_count4: commands and messages with invalid values (answered DENIED, or dropped).

Signing (a key given): every outgoing frame is signed, and an incoming signed frame whose
signature is wrong, whose timestamp is not newer than its stream's last (a replay) or whose new
stream is more than a minute old is dropped. With ``require_signing`` an unsigned frame is
dropped too unless it only reads (`UNSIGNED_READS`: heartbeats, parameter and mission reads,
time sync, and the commands that request a message or the capabilities): anything that would
change a setpoint, a mode, a command, the mission or a parameter must be signed. ArduPilot
refuses every unsigned frame on a signed channel but RADIO_STATUS; the simulator answers
unsigned reads so that a monitor without the key still sees the vehicle.
Frames: NED at the home position for LOCAL_POSITION_NED; quaternions [w, x, y, z] body->NED.
"""

from __future__ import annotations

import gc
import logging
import math
import select
import signal
import socket
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from types import FrameType, TracebackType
from typing import Any, ClassVar

import numpy as np

from swarm_companion import signing

from . import __version__
from .mav import MAVLinkMessage, datagrams, mavlink
from .mission_protocol import MissionProtocol, MissionTimeouts
from .modes import FlightMode
from .params import ParamError
from .vehicle import EventKind, SimVehicle, VehicleSnapshot

log = logging.getLogger("sim_autopilot.mavlink")

Address = tuple[str, int]

_CommandHandler = Callable[["MavlinkVehicle", tuple[float, ...]], tuple[int, list[Any]]]

REPORT_PERIOD_S = 5.0  # simulated seconds between "input rejected" STATUSTEXT reports

# What an unsigned frame may still do on a vehicle that requires signing: read.
UNSIGNED_READS = frozenset(
    {
        "HEARTBEAT",
        "PARAM_REQUEST_READ",
        "PARAM_REQUEST_LIST",
        "MISSION_REQUEST_LIST",
        "MISSION_REQUEST",
        "MISSION_REQUEST_INT",
        "TIMESYNC",
        "SYSTEM_TIME",
        "RADIO_STATUS",
    }
)
REPOSITION_ALT_MAX_M = 83000.0  # ArduPilot's LOCATION_ALT_MAX_M: a DO_REPOSITION above is DENIED
UNSIGNED_READ_COMMANDS = frozenset(
    {
        mavlink.MAV_CMD_REQUEST_MESSAGE,
        mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
        mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
    }
)


def only_reads(msg: Any) -> bool:
    """True when ``msg`` changes nothing on the vehicle (see `UNSIGNED_READS`)."""
    kind = msg.get_type()
    if kind in ("COMMAND_LONG", "COMMAND_INT"):
        return int(msg.command) in UNSIGNED_READ_COMMANDS
    return kind in UNSIGNED_READS


UINT16_MAX = 65535

MSG = mavlink  # short alias for message ids below

# Messages the endpoint can stream, and where each one's default rate comes from: a
# parameter name (Hz) or a fixed rate in Hz (0 = only on request).
STREAM_DEFAULTS: dict[int, str | float] = {
    MSG.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    MSG.MAVLINK_MSG_ID_SYS_STATUS: "SR_EXTRA_HZ",
    MSG.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    MSG.MAVLINK_MSG_ID_ATTITUDE: "SR_ATTITUDE_HZ",
    MSG.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: "SR_ATTITUDE_HZ",
    MSG.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: "SR_POSITION_HZ",
    MSG.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "SR_POSITION_HZ",
    MSG.MAVLINK_MSG_ID_VFR_HUD: "SR_EXTRA_HZ",
    MSG.MAVLINK_MSG_ID_HIGHRES_IMU: "SR_EXTRA_HZ",
    MSG.MAVLINK_MSG_ID_SCALED_IMU: 0.0,
    MSG.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    MSG.MAVLINK_MSG_ID_HOME_POSITION: 0.0,
    MSG.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: "SR_EXTRA_HZ",
}

# REQUEST_DATA_STREAM groups (ArduPilot's assignment of messages to MAV_DATA_STREAM ids).
DATA_STREAMS: dict[int, tuple[int, ...]] = {
    MSG.MAV_DATA_STREAM_RAW_SENSORS: (
        MSG.MAVLINK_MSG_ID_HIGHRES_IMU,
        MSG.MAVLINK_MSG_ID_SCALED_IMU,
    ),
    MSG.MAV_DATA_STREAM_EXTENDED_STATUS: (
        MSG.MAVLINK_MSG_ID_SYS_STATUS,
        MSG.MAVLINK_MSG_ID_MISSION_CURRENT,
    ),
    MSG.MAV_DATA_STREAM_POSITION: (
        MSG.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        MSG.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    ),
    MSG.MAV_DATA_STREAM_EXTRA1: (
        MSG.MAVLINK_MSG_ID_ATTITUDE,
        MSG.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    ),
    MSG.MAV_DATA_STREAM_EXTRA2: (MSG.MAVLINK_MSG_ID_VFR_HUD,),
    MSG.MAV_DATA_STREAM_EXTRA3: (MSG.MAVLINK_MSG_ID_SYSTEM_TIME,),
}
DATA_STREAMS[MSG.MAV_DATA_STREAM_ALL] = tuple(m for ms in DATA_STREAMS.values() for m in ms)

# Messages answered by MAV_CMD_REQUEST_MESSAGE besides the streamable ones.
ON_REQUEST_ONLY = frozenset({MSG.MAVLINK_MSG_ID_AUTOPILOT_VERSION})

# SYS_STATUS sensor and control bits the simulated autopilot has (all present, on, healthy).
# GEOFENCE is reported healthy (not breached) but not present, as ArduPilot does without a
# fence; ground stations such as MAVProxy announce a breach otherwise.
SENSORS = (
    MSG.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | MSG.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | MSG.MAV_SYS_STATUS_SENSOR_3D_MAG
    | MSG.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | MSG.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
    | MSG.MAV_SYS_STATUS_SENSOR_GPS
    | MSG.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | MSG.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | MSG.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | MSG.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | MSG.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | MSG.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
)
CAPABILITIES = (
    MSG.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | MSG.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | MSG.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | MSG.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | MSG.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | MSG.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
# Modes in which ArduPlane reports MAV_MODE_FLAG_GUIDED_ENABLED (navigation by the autopilot).
NAV_MODES = frozenset({FlightMode.AUTO, FlightMode.RTL, FlightMode.LOITER, FlightMode.GUIDED})

# Earth magnetic field used for the simulated magnetometer, NED, gauss (WMM at Canberra, the
# default home, rounded: ~ 0.22 N, 0.05 E, -0.52 D).
MAG_NED_GAUSS = np.array([0.22, 0.05, -0.52])
SEA_LEVEL_PA = 101325.0
RHO_SEA_LEVEL_KGPM3 = 1.225


@dataclass
class EndpointCounters:
    """Counts of what came in, and of what was dropped or refused, since start."""

    rx_datagrams: int = 0
    rx_frames: int = 0  # valid frames decoded
    rx_bad_datagrams: int = 0  # datagrams with at least one bad or truncated frame
    rx_bad_frames: int = 0  # bad-prefix runs, bad-CRC or unknown-id frames, truncated tails
    rx_other_target: int = 0  # valid frames addressed to another system / component
    rx_ignored: int = 0  # valid frames for us that the endpoint does not act on
    rejected_params: int = 0
    rejected_values: int = 0  # commands/messages with invalid values
    unsupported_commands: int = 0
    handler_errors: int = 0  # exceptions raised while handling a valid frame (a bug)
    tx_messages: int = 0

    def bad_input_total(self, rejected_setpoints: int) -> int:
        return (
            self.rx_bad_datagrams
            + self.rx_other_target
            + rejected_setpoints
            + self.rejected_params
            + self.rejected_values
            + self.handler_errors
        )


def _u16(n: int) -> int:
    return min(max(int(n), 0), UINT16_MAX)


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def parse_datagram(parser: Any, data: bytes) -> tuple[list[Any], int]:
    """Decode one UDP datagram with a pymavlink MAVLink parser in robust mode.

    Each datagram is parsed on its own (the parser's buffer is emptied before and after), so
    a truncated frame cannot swallow the start of the next datagram. Returns the valid
    messages and the number of bad pieces (bad prefix runs, bad CRC frames, frames of unknown
    message ids, a truncated tail).
    """
    _reset_parser(parser)
    good: list[Any] = []
    bad = 0
    chunk: bytes = data
    for _ in range(len(data) + 1):  # each call consumes at least one byte or ends the loop
        try:
            m = parser.parse_char(chunk)
        except Exception:  # a decoder bug on hostile input must not escape; count it
            m = None
            bad += 1
            if parser.buf_len() == 0:
                break
            continue
        finally:
            chunk = b""
        if m is None:
            break
        if m.get_type() == "BAD_DATA" and getattr(m, "reason", "") == "Invalid signature":
            continue  # a whole frame that signing refused: the signature check counted it
        if m.get_type() == "BAD_DATA" or m.get_type().startswith("UNKNOWN"):
            # a message id outside the dialect cannot have its CRC checked (no CRC_EXTRA):
            # as in the C library, such a frame counts as a bad one
            bad += 1
        else:
            good.append(m)
    if parser.buf_len() > 0:
        bad += 1  # a truncated frame at the end of the datagram
    _reset_parser(parser)
    return good, bad


def _reset_parser(parser: Any) -> None:
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = mavlink.HEADER_LEN_V1 + 2
    parser.have_prefix_error = False


class StreamScheduler:
    """When each streamed message is due, in simulated seconds, with three rate layers.

    rate(msg) = the SET_MESSAGE_INTERVAL override if any, else the REQUEST_DATA_STREAM
    group rate if any, else the default (a parameter in Hz or a fixed Hz). Rates above one
    message per step are clamped to one per step (100 Hz at dt_s = 0.01).
    """

    def __init__(self, dt_s: float, param_lookup: Callable[[str], float]) -> None:
        self.dt_s = dt_s
        self._param = param_lookup
        self.interval_override_s: dict[int, float] = {}  # 0.0 means disabled
        self.stream_rate_hz: dict[int, float] = {}
        self._next_due_s: dict[int, float] = {}
        self._interval_s: dict[int, float] = {}
        self.refresh(0.0)

    def default_rate_hz(self, msg_id: int) -> float:
        src = STREAM_DEFAULTS[msg_id]
        return float(self._param(src)) if isinstance(src, str) else float(src)

    def rate_hz(self, msg_id: int) -> float:
        if msg_id in self.interval_override_s:
            iv = self.interval_override_s[msg_id]
            return 0.0 if iv <= 0 else 1.0 / iv
        if msg_id in self.stream_rate_hz:
            return self.stream_rate_hz[msg_id]
        return self.default_rate_hz(msg_id)

    def interval_s(self, msg_id: int) -> float:
        """The effective interval (0.0 = off), after clamping to one message per step."""
        return self._interval_s.get(msg_id, 0.0)

    def refresh(self, now_s: float) -> None:
        """Recompute every interval (after a parameter or a rate changed)."""
        for msg_id in STREAM_DEFAULTS:
            hz = self.rate_hz(msg_id)
            iv = 0.0 if not (math.isfinite(hz) and hz > 0) else max(1.0 / hz, self.dt_s)
            if iv == 0.0:
                self._interval_s[msg_id] = iv
                self._next_due_s.pop(msg_id, None)
            elif iv != self._interval_s.get(msg_id):
                self._interval_s[msg_id] = iv
                # on whole multiples of the interval: messages at one rate go out together,
                # in one step (ArduPilot sends them from one bucket) and so one datagram
                self._next_due_s[msg_id] = math.ceil((now_s - 0.5 * self.dt_s) / iv) * iv

    def set_interval(self, msg_id: int, interval_us: float, now_s: float) -> None:
        """SET_MESSAGE_INTERVAL semantics: -1 off, 0 back to default, >0 microseconds."""
        if interval_us == 0:
            self.interval_override_s.pop(msg_id, None)
        elif interval_us < 0:
            self.interval_override_s[msg_id] = 0.0
        else:
            self.interval_override_s[msg_id] = interval_us * 1e-6
        self.refresh(now_s)

    def set_stream_rate(self, msg_ids: Iterable[int], rate_hz: float, now_s: float) -> None:
        for m in msg_ids:
            self.stream_rate_hz[m] = max(0.0, rate_hz)
        self.refresh(now_s)

    def due(self, now_s: float) -> list[int]:
        """The messages due at `now_s`; advances their schedule by one interval each."""
        out = []
        half = 0.5 * self.dt_s
        for msg_id, t_due in self._next_due_s.items():
            if now_s + half >= t_due:
                out.append(msg_id)
                iv = self._interval_s[msg_id]
                nxt = t_due + iv
                self._next_due_s[msg_id] = nxt if nxt + half > now_s else now_s + iv
        return out


class MavlinkVehicle:
    """The MAVLink protocol core of one simulated aircraft (no sockets, no clock).

    Feed it datagrams with `receive(data)`; advance it with `step()`. Both return the
    messages to send to every peer; `pack(msg)` turns one into bytes with this system's ids.
    """

    def __init__(
        self,
        vehicle: SimVehicle,
        sysid: int,
        compid: int = 1,
        boot_unix_us: int = 0,
        mission_timeouts: MissionTimeouts | None = None,
        signing_key: bytes | None = None,
        require_signing: bool = False,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        if not 1 <= sysid <= 255:
            raise ValueError(f"sysid {sysid} outside 1..255")
        if require_signing and signing_key is None:
            raise ValueError("require_signing needs a signing key")
        self.vehicle = vehicle
        self.sysid = sysid
        self.compid = compid
        self.boot_unix_us = int(boot_unix_us)
        self.counters = EndpointCounters()
        self.load_permille = 0  # set by the adapter: share of wall time spent working
        self._parser = mavlink.MAVLink(None, 0, 0)
        self._parser.robust_parsing = True
        self._packer = mavlink.MAVLink(None, sysid, compid)
        self._wall_clock = wall_clock
        self.require_signing = require_signing
        # the check of incoming signatures (None: no key, signed frames pass unchecked)
        self.signing: signing.SignatureCheck | None = None
        if signing_key is not None:
            self.signing = signing.install(
                self._parser,
                signing_key,
                accept_unsigned=None,  # decided per message in receive()
                sign_outgoing=False,
                clock=wall_clock,
            )
            signing.enable_outgoing(self._packer, signing_key, clock=wall_clock)
        self.missions = MissionProtocol(vehicle, mission_timeouts)
        self.streams = StreamScheduler(vehicle.dt_s, lambda name: vehicle.params[name])
        self._params_version = vehicle.params.version
        self._last_mode_armed = (vehicle.mode, vehicle.armed)
        self._statustext_id = 0
        self._report_due_s = REPORT_PERIOD_S
        self._reported_bad = 0
        self._reported_refused = 0
        self._snapshot: VehicleSnapshot | None = None
        # called with the simulated time of every accepted SET_ATTITUDE_TARGET (a harness's
        # record of the setpoint stream as the autopilot received it); must not block
        self.on_setpoint: Callable[[float], None] | None = None
        self._rx_time_s = 0.0  # simulated arrival time of the datagram being handled

    # --- time ---------------------------------------------------------------------------------
    @property
    def now_s(self) -> float:
        return self.vehicle.time_s

    def time_boot_ms(self) -> int:
        return round(self.vehicle.time_s * 1000.0) & 0xFFFFFFFF

    # --- encoding -----------------------------------------------------------------------------
    def pack(self, msg: MAVLinkMessage) -> bytes:
        """Encode as MAVLink 2 from (sysid, compid), with this endpoint's sequence numbers."""
        if self.signing is not None:
            signing.refresh_timestamp(self._packer, self._wall_clock)
        buf: bytes = msg.pack(self._packer)
        self._packer.seq = (self._packer.seq + 1) % 256
        self.counters.tx_messages += 1
        return buf

    # --- input --------------------------------------------------------------------------------
    def receive(self, data: bytes, rx_time_s: float | None = None) -> list[MAVLinkMessage]:
        """Handle one datagram; bad bytes are counted and dropped, never raised.

        ``rx_time_s``: the simulated time the datagram arrived, if the adapter knows it more
        finely than the vehicle's step (it only stamps the setpoint log); default the vehicle's
        time.
        """
        self._rx_time_s = self.now_s if rx_time_s is None else rx_time_s
        c = self.counters
        c.rx_datagrams += 1
        msgs, bad = parse_datagram(self._parser, data)
        if bad:
            c.rx_bad_datagrams += 1
            c.rx_bad_frames += bad
        out: list[MAVLinkMessage] = []
        check = self.signing
        for m in msgs:
            c.rx_frames += 1
            if check is not None and not m._signed:
                accepted = not self.require_signing or only_reads(m)
                check.count_unsigned(accepted)
                if not accepted:
                    continue
            try:
                out += self.handle(m)
            except Exception:  # a bug reached by a peer's message must not end the daemon
                c.handler_errors += 1
                log.exception("error handling %s from %d", m.get_type(), m.get_srcSystem())
        return out

    def handle(self, msg: Any) -> list[MAVLinkMessage]:
        """Handle one decoded message (already known to be a valid frame)."""
        kind: str = msg.get_type()
        if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == self.compid:
            self.counters.rx_ignored += 1  # our own frames looped back
            return []
        tsys = getattr(msg, "target_system", None)
        tcomp = getattr(msg, "target_component", None)
        if (tsys is not None and tsys not in (0, self.sysid)) or (
            tcomp is not None and tcomp not in (0, self.compid)
        ):
            self.counters.rx_other_target += 1
            return []
        handler = self._HANDLERS.get(kind)
        if handler is not None:
            return handler(self, msg)
        if kind in MissionProtocol.HANDLED:
            out = self.missions.on_message(msg, self.now_s)
            self._count_mission_rejections(msg, out)
            return out
        self.counters.rx_ignored += 1
        return []

    def _count_mission_rejections(self, msg: Any, out: Sequence[MAVLinkMessage]) -> None:
        for o in out:
            if o.get_type() == "MISSION_ACK" and o.type not in (
                mavlink.MAV_MISSION_ACCEPTED,
                mavlink.MAV_MISSION_OPERATION_CANCELLED,
            ):
                self.counters.rejected_values += 1

    # --- simulation ---------------------------------------------------------------------------
    def step(self) -> list[MAVLinkMessage]:
        """Advance the vehicle by one dt_s and return this step's messages."""
        v = self.vehicle
        v.step(1)
        self._snapshot = None
        now = v.time_s
        out: list[MAVLinkMessage] = []
        for ev in v.drain_events():
            out += self._event_messages(ev.kind, ev.text, ev.seq, ev.severity)
        if (v.mode, v.armed) != self._last_mode_armed:
            self._last_mode_armed = (v.mode, v.armed)
            out.append(self._build(mavlink.MAVLINK_MSG_ID_HEARTBEAT))
        out += self.missions.on_tick(now)
        if v.params.version != self._params_version:
            self._params_version = v.params.version
            self.streams.refresh(now)
        for msg_id in self.streams.due(now):
            built = self._build(msg_id)
            if built is not None:
                out.append(built)
        if now + 0.5 * v.dt_s >= self._report_due_s:
            self._report_due_s = now + REPORT_PERIOD_S
            out += self._bad_input_report()
        return out

    def snapshot(self) -> VehicleSnapshot:
        if self._snapshot is None:
            self._snapshot = self.vehicle.snapshot()
        return self._snapshot

    def _event_messages(self, kind: EventKind, text: str, seq: int, sev: int) -> list[Any]:
        if kind is EventKind.STATUSTEXT:
            return self.statustext(text, sev)
        if kind is EventKind.ITEM_REACHED:
            return [mavlink.MAVLink_mission_item_reached_message(max(seq, 0))]
        if kind is EventKind.MISSION_CURRENT:
            return [self._build(mavlink.MAVLINK_MSG_ID_MISSION_CURRENT)]
        return []  # MODE_CHANGED: the heartbeat sent on a mode change carries it

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> list[Any]:
        """STATUSTEXT message(s) for `text`; longer than 50 bytes is sent in chunks."""
        raw = text.encode("utf-8", errors="replace")
        if len(raw) <= 50:
            return [mavlink.MAVLink_statustext_message(severity, raw, 0, 0)]
        self._statustext_id = self._statustext_id % UINT16_MAX + 1
        chunks = [raw[i : i + 50] for i in range(0, len(raw), 50)]
        if len(chunks[-1]) == 50:
            chunks.append(b"")  # a short chunk marks the end
        return [
            mavlink.MAVLink_statustext_message(severity, ch, self._statustext_id, i)
            for i, ch in enumerate(chunks)
        ]

    def _bad_input_report(self) -> list[Any]:
        c = self.counters
        setpoints = self.vehicle.counters.rejected_setpoints
        total = c.bad_input_total(setpoints)
        out: list[Any] = []
        if total != self._reported_bad:
            self._reported_bad = total
            out += self.statustext(
                f"input dropped: {c.rx_bad_datagrams} bad frames, {c.rx_other_target} not for"
                f" us, {setpoints} setpoints, {c.rejected_params} params,"
                f" {c.rejected_values} values",
                mavlink.MAV_SEVERITY_WARNING,
            )
        refused = self.signing_refused
        if refused != self._reported_refused and self.signing is not None:
            self._reported_refused = refused
            s = self.signing.counters
            out += self.statustext(
                f"signing: refused {s.unsigned_refused} unsigned, {s.bad_signature} bad,"
                f" {s.replayed + s.stale} replayed",
                mavlink.MAV_SEVERITY_WARNING,
            )
        return out

    @property
    def signing_refused(self) -> int:
        """Frames signing refused since start (0 without a key)."""
        return 0 if self.signing is None else self.signing.counters.refused

    # --- telemetry builders ---------------------------------------------------------------------
    def _build(self, msg_id: int) -> Any:
        builder = self._BUILDERS.get(msg_id)
        return None if builder is None else builder(self)

    def _heartbeat(self) -> Any:
        v = self.vehicle
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if v.mode in NAV_MODES:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if v.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        state = mavlink.MAV_STATE_ACTIVE if v.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_FIXED_WING,
            mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
            base,
            int(v.mode),
            state,
            3,
        )

    def _sys_status(self) -> Any:
        c = self.counters
        drop = 0 if c.rx_datagrams == 0 else round(10000 * c.rx_bad_datagrams / c.rx_datagrams)
        return mavlink.MAVLink_sys_status_message(
            SENSORS, SENSORS, SENSORS | mavlink.MAV_SYS_STATUS_GEOFENCE,
            _u16(min(self.load_permille, 1000)),
            12600, -1, -1,
            _u16(drop),
            _u16(c.rx_bad_datagrams + self.signing_refused),
            _u16(c.rx_other_target),
            _u16(self.vehicle.counters.rejected_setpoints),
            _u16(c.rejected_params),
            _u16(c.rejected_values),
            0, 0, 0,
        )  # fmt: skip

    def _system_time(self) -> Any:
        return mavlink.MAVLink_system_time_message(
            self.boot_unix_us + round(self.vehicle.time_s * 1e6), self.time_boot_ms()
        )

    def _attitude(self) -> Any:
        s = self.snapshot()
        p, q, r = (float(w) for w in s.omega_body_radps)
        return mavlink.MAVLink_attitude_message(
            self.time_boot_ms(), s.roll_rad, s.pitch_rad, s.yaw_rad, p, q, r
        )

    def _attitude_quaternion(self) -> Any:
        s = self.snapshot()
        w, x, y, z = (float(c) for c in s.q_body_to_ned)
        p, q, r = (float(c) for c in s.omega_body_radps)
        return mavlink.MAVLink_attitude_quaternion_message(
            self.time_boot_ms(), w, x, y, z, p, q, r, [0.0, 0.0, 0.0, 0.0]
        )

    def _global_position_int(self) -> Any:
        s = self.snapshot()
        vn, ve, vd = (float(c) for c in s.vel_ned_mps)
        hdg = round(math.degrees(s.yaw_rad) * 100.0) % 36000
        return mavlink.MAVLink_global_position_int_message(
            self.time_boot_ms(),
            round(s.lat_deg * 1e7),
            round(s.lon_deg * 1e7),
            round(s.alt_amsl_m * 1000.0),
            round(s.alt_rel_m * 1000.0),
            _clamp_i16(vn * 100.0),
            _clamp_i16(ve * 100.0),
            _clamp_i16(vd * 100.0),
            hdg,
        )

    def _local_position_ned(self) -> Any:
        s = self.snapshot()
        n, e, d = (float(c) for c in s.pos_ned_m)
        vn, ve, vd = (float(c) for c in s.vel_ned_mps)
        return mavlink.MAVLink_local_position_ned_message(self.time_boot_ms(), n, e, d, vn, ve, vd)

    def _vfr_hud(self) -> Any:
        s = self.snapshot()
        heading = round(math.degrees(s.yaw_rad)) % 360
        throttle = round(min(max(s.throttle, 0.0), 1.0) * 100.0)
        return mavlink.MAVLink_vfr_hud_message(
            s.airspeed_mps, s.groundspeed_mps, heading, throttle, s.alt_amsl_m, s.climb_mps
        )

    def _imu_values(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float, float]:
        """(accel_body_mps2, gyro_radps, mag_body_gauss, abs_pressure_pa, diff_pa, temp_c)."""
        s = self.snapshot()
        w, x, y, z = (float(c) for c in s.q_body_to_ned)
        dcm_body_to_ned = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        mag_body = dcm_body_to_ned.T @ MAG_NED_GAUSS
        # ISA troposphere (ICAO Doc 7488): T = 288.15 - 0.0065 h, p = p0 (T/288.15)^5.2559
        temp_k = 288.15 - 0.0065 * s.alt_amsl_m
        pressure_pa = SEA_LEVEL_PA * (max(temp_k, 1.0) / 288.15) ** 5.2559
        diff_pa = 0.5 * RHO_SEA_LEVEL_KGPM3 * s.airspeed_mps**2
        return (
            np.asarray(s.accel_body_mps2, dtype=float),
            np.asarray(s.omega_body_radps, dtype=float),
            mag_body,
            pressure_pa,
            diff_pa,
            temp_k - 273.15,
        )

    def _highres_imu(self) -> Any:
        acc, gyr, mag, p_pa, dp_pa, t_c = self._imu_values()
        s = self.snapshot()
        return mavlink.MAVLink_highres_imu_message(
            round(self.vehicle.time_s * 1e6),
            *(float(a) for a in acc),
            *(float(g) for g in gyr),
            *(float(m) for m in mag),
            p_pa / 100.0,
            dp_pa / 100.0,
            s.alt_amsl_m,
            t_c,
            0x1FFF,
            0,
        )

    def _scaled_imu(self) -> Any:
        acc, gyr, mag, _, _, t_c = self._imu_values()
        mg = [_clamp_i16(a / 9.80665 * 1000.0) for a in acc]
        mrad = [_clamp_i16(g * 1000.0) for g in gyr]
        mgauss = [_clamp_i16(m * 1000.0) for m in mag]
        return mavlink.MAVLink_scaled_imu_message(
            self.time_boot_ms(), *mg, *mrad, *mgauss, _clamp_i16(t_c * 100.0)
        )

    def _mission_current(self) -> Any:
        v = self.vehicle
        n = len(v.mission_items())
        if n <= 1:
            state = mavlink.MISSION_STATE_NO_MISSION
        elif v.mode == FlightMode.AUTO:
            state = mavlink.MISSION_STATE_ACTIVE
        else:
            state = mavlink.MISSION_STATE_NOT_STARTED
        mode = 1 if v.mode == FlightMode.AUTO else 0
        return mavlink.MAVLink_mission_current_message(
            _u16(v.mission_current), _u16(max(n - 1, 0)), state, mode
        )

    def _home_position(self) -> Any:
        c = self.vehicle.config
        return mavlink.MAVLink_home_position_message(
            round(c.home_lat_deg * 1e7),
            round(c.home_lon_deg * 1e7),
            round(c.home_alt_m * 1000.0),
            0.0, 0.0, 0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0, 0.0, 0.0,
            round(self.vehicle.time_s * 1e6),
        )  # fmt: skip

    def _servo_output_raw(self) -> Any:
        """Control surfaces as ArduPlane's default outputs: 1 aileron, 2 elevator, 3 throttle,
        4 rudder; 1500 µs ± 500 µs at full deflection, throttle 1000-2000 µs."""
        v = self.vehicle
        a = v.aero
        s = self.snapshot()

        def pwm(x: float, lim: float) -> int:
            return round(1500.0 + 500.0 * max(-1.0, min(1.0, x / lim)))

        return mavlink.MAVLink_servo_output_raw_message(
            round(v.time_s * 1e6) % (1 << 32),
            0,
            pwm(s.aileron_rad, a.aileron_max_rad),
            pwm(s.elevator_rad, a.elevator_max_rad),
            round(1000.0 + 1000.0 * max(0.0, min(1.0, s.throttle))),
            pwm(s.rudder_rad, a.rudder_max_rad),
            0, 0, 0, 0,
        )  # fmt: skip

    def _autopilot_version(self) -> Any:
        major, minor, patch = (int(p) for p in [*__version__.split("."), "0", "0"][:3])
        sw = (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_DEV
        return mavlink.MAVLink_autopilot_version_message(
            CAPABILITIES, sw, 0, 0, 0,
            [0] * 8, [0] * 8, [0] * 8,
            0, 0, self.sysid, [0] * 18,
        )  # fmt: skip

    _BUILDERS: ClassVar[dict[int, Callable[[MavlinkVehicle], Any]]] = {
        MSG.MAVLINK_MSG_ID_HEARTBEAT: _heartbeat,
        MSG.MAVLINK_MSG_ID_SYS_STATUS: _sys_status,
        MSG.MAVLINK_MSG_ID_SYSTEM_TIME: _system_time,
        MSG.MAVLINK_MSG_ID_ATTITUDE: _attitude,
        MSG.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: _attitude_quaternion,
        MSG.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: _global_position_int,
        MSG.MAVLINK_MSG_ID_LOCAL_POSITION_NED: _local_position_ned,
        MSG.MAVLINK_MSG_ID_VFR_HUD: _vfr_hud,
        MSG.MAVLINK_MSG_ID_HIGHRES_IMU: _highres_imu,
        MSG.MAVLINK_MSG_ID_SCALED_IMU: _scaled_imu,
        MSG.MAVLINK_MSG_ID_MISSION_CURRENT: _mission_current,
        MSG.MAVLINK_MSG_ID_HOME_POSITION: _home_position,
        MSG.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: _servo_output_raw,
        MSG.MAVLINK_MSG_ID_AUTOPILOT_VERSION: _autopilot_version,
    }

    # --- message handlers -----------------------------------------------------------------------
    def _on_command_long(self, msg: Any) -> list[Any]:
        params = (
            msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7,
        )  # fmt: skip
        return self._command(msg, int(msg.command), tuple(float(p) for p in params))

    def _on_command_int(self, msg: Any) -> list[Any]:
        if int(msg.command) == mavlink.MAV_CMD_DO_REPOSITION:  # needs the frame: its own path
            return self._answer(msg, mavlink.MAV_CMD_DO_REPOSITION, self._reposition(msg), [])
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
        return self._command(msg, int(msg.command), tuple(float(p) for p in params))

    def _reposition(self, msg: Any) -> int:
        """MAV_CMD_DO_REPOSITION (COMMAND_INT), as ArduPlane takes it: lat/lon in x/y (degE7),
        altitude z in the frame's reference (AMSL or above home); DENIED for a position that is
        out of range or unset (0, 0), a terrain or local frame, or a non-finite altitude;
        FAILED outside GUIDED unless param2 has MAV_DO_REPOSITION_FLAGS_CHANGE_MODE (then it
        enters GUIDED first); the loiter turns counter-clockwise if param4 is non-zero."""
        lat, lon, z = int(msg.x) / 1e7, int(msg.y) / 1e7, float(msg.z)
        if not (abs(lat) <= 90.0 and abs(lon) <= 180.0) or (msg.x == 0 and msg.y == 0):
            return int(mavlink.MAV_RESULT_DENIED)
        if not math.isfinite(z) or abs(z) > REPOSITION_ALT_MAX_M:
            return int(mavlink.MAV_RESULT_DENIED)
        frame = int(msg.frame)
        if frame in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT):
            alt_rel = z - self.vehicle.config.home_alt_m
        elif frame in (
            mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
            mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        ):
            alt_rel = z
        else:
            return int(mavlink.MAV_RESULT_DENIED)
        flags = int(msg.param2) if math.isfinite(msg.param2) else 0
        if flags & mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE and not self.vehicle.set_mode(
            FlightMode.GUIDED
        ):
            return int(mavlink.MAV_RESULT_FAILED)
        ccw = math.isfinite(msg.param4) and msg.param4 != 0.0
        ok = self.vehicle.reposition(lat, lon, alt_rel, ccw)
        return int(mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_FAILED)

    def _command(self, msg: Any, cmd: int, p: tuple[float, ...]) -> list[Any]:
        handler = self._COMMANDS.get(cmd)
        if handler is None:
            self.counters.unsupported_commands += 1
            return self._answer(msg, cmd, mavlink.MAV_RESULT_UNSUPPORTED, [])
        result, extra = handler(self, p)
        return self._answer(msg, cmd, result, extra)

    def _answer(self, msg: Any, cmd: int, result: int, extra: list[Any]) -> list[Any]:
        """The COMMAND_ACK for ``msg`` (a DENIED counted as a rejected value), then ``extra``."""
        if result == mavlink.MAV_RESULT_DENIED:
            self.counters.rejected_values += 1
        ack = mavlink.MAVLink_command_ack_message(
            cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
        return [ack, *extra]

    def _result(self, ok: bool) -> tuple[int, list[Any]]:
        return (mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_FAILED), []

    _DENIED: ClassVar[tuple[int, list[Any]]] = (mavlink.MAV_RESULT_DENIED, [])

    def _cmd_arm(self, p: tuple[float, ...]) -> tuple[int, list[Any]]:
        if p[0] not in (0.0, 1.0):
            return self._DENIED
        return self._result(self.vehicle.arm(p[0] == 1.0))

    def _cmd_set_mode(self, p: tuple[float, ...]) -> tuple[int, list[Any]]:
        mode = self._mode_from(p[0], p[1])
        if mode is None:
            return self._DENIED
        return self._result(self.vehicle.set_mode(mode))

    def _mode_from(self, base_mode: float, custom_mode: float) -> FlightMode | None:
        if not _finite(base_mode, custom_mode):
            return None
        if not int(base_mode) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        try:
            return FlightMode(int(custom_mode))
        except ValueError:
            return None

    def _cmd_change_speed(self, p: tuple[float, ...]) -> tuple[int, list[Any]]:
        speed_type, speed = p[0], p[1]
        if speed_type not in (0.0, 1.0) or not math.isfinite(speed):
            return self._DENIED
        if speed == -1.0:  # -1: no change
            return mavlink.MAV_RESULT_ACCEPTED, []
        if not self.vehicle.change_speed(speed):
            return self._DENIED
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _cmd_rtl(self, p: tuple[float, ...]) -> tuple[int, list[Any]]:
        return self._result(self.vehicle.return_to_launch())

    def _cmd_mission_start(self, p: tuple[float, ...]) -> tuple[int, list[Any]]:
        return self._result(self.vehicle.start_mission())

    def _cmd_set_mission_current(self, p: tuple[float, ...]) -> tuple[int, list[Any]]:
        if not math.isfinite(p[0]) or p[0] < 0:
            return self._DENIED
        return self._result(self.vehicle.set_mission_current(int(p[0])))

    def _cmd_set_message_interval(self, p: tuple[float, ...]) -> tuple[int, list[Any]]:
        if not _finite(p[0], p[1]) or int(p[0]) not in STREAM_DEFAULTS:
            return self._DENIED
        self.streams.set_interval(int(p[0]), p[1], self.now_s)
        return mavlink.MAV_RESULT_ACCEPTED, []

    def _cmd_get_message_interval(self, p: tuple[float, ...]) -> tuple[int, list[Any]]:
        if not math.isfinite(p[0]) or int(p[0]) not in STREAM_DEFAULTS:
            return self._DENIED
        iv = self.streams.interval_s(int(p[0]))
        interval_us = -1 if iv == 0.0 else round(iv * 1e6)
        return mavlink.MAV_RESULT_ACCEPTED, [
            mavlink.MAVLink_message_interval_message(int(p[0]), interval_us)
        ]

    def _cmd_request_message(self, p: tuple[float, ...]) -> tuple[int, list[Any]]:
        if not math.isfinite(p[0]):
            return self._DENIED
        msg_id = int(p[0])
        if msg_id not in STREAM_DEFAULTS and msg_id not in ON_REQUEST_ONLY:
            return self._DENIED
        self._snapshot = None
        return mavlink.MAV_RESULT_ACCEPTED, [self._build(msg_id)]

    def _cmd_request_capabilities(self, p: tuple[float, ...]) -> tuple[int, list[Any]]:
        if p[0] != 1.0:
            return self._DENIED
        return mavlink.MAV_RESULT_ACCEPTED, [self._autopilot_version()]

    _COMMANDS: ClassVar[dict[int, _CommandHandler]] = {
        MSG.MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm,
        MSG.MAV_CMD_DO_SET_MODE: _cmd_set_mode,
        MSG.MAV_CMD_DO_CHANGE_SPEED: _cmd_change_speed,
        MSG.MAV_CMD_NAV_RETURN_TO_LAUNCH: _cmd_rtl,
        MSG.MAV_CMD_MISSION_START: _cmd_mission_start,
        MSG.MAV_CMD_DO_SET_MISSION_CURRENT: _cmd_set_mission_current,
        MSG.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_message_interval,
        MSG.MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_message_interval,
        MSG.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
        MSG.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_request_capabilities,
    }

    def _on_set_mode(self, msg: Any) -> list[Any]:
        """Legacy SET_MODE; ArduPilot acknowledges it with COMMAND_ACK(command=11)."""
        mode = self._mode_from(float(msg.base_mode), float(msg.custom_mode))
        if mode is None:
            result = mavlink.MAV_RESULT_DENIED
            self.counters.rejected_values += 1
        else:
            result = self._result(self.vehicle.set_mode(mode))[0]
        return [
            mavlink.MAVLink_command_ack_message(
                mavlink.MAVLINK_MSG_ID_SET_MODE,
                result,
                0,
                0,
                msg.get_srcSystem(),
                msg.get_srcComponent(),
            )
        ]

    def _param_value(self, name: str) -> Any:
        params = self.vehicle.params
        return mavlink.MAVLink_param_value_message(
            name.encode(),
            params[name],
            mavlink.MAV_PARAM_TYPE_REAL32,
            len(params),
            params.index(name),
        )

    def _on_param_request_list(self, msg: Any) -> list[Any]:
        return [self._param_value(name) for name in self.vehicle.params]

    def _on_param_request_read(self, msg: Any) -> list[Any]:
        params = self.vehicle.params
        try:
            if msg.param_index >= 0:
                name = params.name_at(int(msg.param_index))
            else:
                name = _param_name(msg.param_id)
                params.spec(name)
        except ParamError as e:
            self.counters.rejected_values += 1
            return self.statustext(f"param read: {e}", mavlink.MAV_SEVERITY_WARNING)
        return [self._param_value(name)]

    def _on_param_set(self, msg: Any) -> list[Any]:
        params = self.vehicle.params
        name = _param_name(msg.param_id)
        try:
            params.set(name, float(msg.param_value))
        except ParamError as e:
            self.counters.rejected_params += 1
            out = self.statustext(f"PARAM_SET rejected: {e}", mavlink.MAV_SEVERITY_WARNING)
            if name in params:
                out.insert(0, self._param_value(name))
            return out
        if params.version != self._params_version:
            self._params_version = params.version
            self.streams.refresh(self.now_s)
        return [self._param_value(name)]

    def _on_set_attitude_target(self, msg: Any) -> list[Any]:
        mask = int(msg.type_mask)
        q = None if mask & 128 else [float(c) for c in msg.q]
        rate_fields = (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate)
        ignored = (mask & 1, mask & 2, mask & 4)
        rates = None
        if not all(ignored):
            # The vehicle takes all three rates or none: an ignored axis is passed as 0 rad/s.
            rates = [0.0 if ign else float(r) for r, ign in zip(rate_fields, ignored, strict=True)]
        thrust = None if mask & 64 else float(msg.thrust)
        if self.vehicle.set_attitude_target(q, rates, thrust) and self.on_setpoint is not None:
            self.on_setpoint(self._rx_time_s)
        return []

    def _on_request_data_stream(self, msg: Any) -> list[Any]:
        group = DATA_STREAMS.get(int(msg.req_stream_id))
        if group is None:
            self.counters.rx_ignored += 1
            return []
        rate = float(msg.req_message_rate) if msg.start_stop else 0.0
        self.streams.set_stream_rate(group, rate, self.now_s)
        return []

    def _on_timesync(self, msg: Any) -> list[Any]:
        if msg.tc1 != 0:
            return []  # a reply to someone else's request
        return [mavlink.MAVLink_timesync_message(round(self.vehicle.time_s * 1e9), msg.ts1)]

    def _on_ignore(self, msg: Any) -> list[Any]:
        return []

    _HANDLERS: ClassVar[dict[str, Callable[[MavlinkVehicle, Any], list[Any]]]] = {
        "COMMAND_LONG": _on_command_long,
        "COMMAND_INT": _on_command_int,
        "SET_MODE": _on_set_mode,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
        "SET_ATTITUDE_TARGET": _on_set_attitude_target,
        "REQUEST_DATA_STREAM": _on_request_data_stream,
        "TIMESYNC": _on_timesync,
        "HEARTBEAT": _on_ignore,
        "SYSTEM_TIME": _on_ignore,
    }


def _clamp_i16(v: float) -> int:
    if not math.isfinite(v):
        return 0
    return min(max(round(v), -32768), 32767)


def _param_name(raw: Any) -> str:
    """The param_id of a PARAM_* message as text (pymavlink gives str; be safe with bytes)."""
    if isinstance(raw, bytes | bytearray):
        raw = raw.decode("utf-8", errors="replace")
    return str(raw).split("\x00", 1)[0].strip()


class MavlinkServer:
    """UDP adapter: one socket, peers that talked to it, `--out` destinations, the sim clock.

    Use as a context manager (the socket is closed on exit). `run()` returns when `stop()` is
    called (e.g. from a signal handler) or after `max_sim_s` simulated seconds.
    """

    def __init__(
        self,
        core: MavlinkVehicle,
        bind: Address,
        outs: Sequence[Address] = (),
        speedup: float = 1.0,
        peer_timeout_s: float = 10.0,
        clock: Callable[[], float] = time.monotonic,
        steps_per_wakeup: int = 20,
    ) -> None:
        if not (math.isfinite(speedup) and speedup > 0):
            raise ValueError(f"speedup must be a positive number, got {speedup}")
        self.core = core
        self.outs = [(socket.gethostbyname(h), p) for h, p in outs]
        self.speedup = speedup
        self.peer_timeout_s = peer_timeout_s
        self.clock = clock
        self.steps_per_wakeup = steps_per_wakeup
        self.peers: dict[Address, float] = {}  # address -> wall time last heard
        self.tx_errors = 0
        self.overruns = 0
        self._stop = False
        self._wall0 = self._sim0 = 0.0  # the run loop's clock mapping (set by run)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
            self.sock.bind(bind)
            self.sock.setblocking(False)
        except OSError:
            self.sock.close()
            raise
        self.address: Address = self.sock.getsockname()

    def __enter__(self) -> MavlinkServer:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        self.sock.close()

    def stop(self, signum: int | None = None, frame: FrameType | None = None) -> None:
        self._stop = True

    def install_signal_handlers(self) -> None:
        signal.signal(signal.SIGTERM, self.stop)
        signal.signal(signal.SIGINT, self.stop)

    def send(self, msgs: Iterable[Any]) -> None:
        now = self.clock()
        for addr in [a for a, t in self.peers.items() if now - t > self.peer_timeout_s]:
            log.info("peer %s:%d silent for %.0f s, forgotten", *addr, self.peer_timeout_s)
            del self.peers[addr]
        dests = list(dict.fromkeys([*self.peers, *self.outs]))
        # one step's messages in as few datagrams as fit, as ArduPilot's SITL sends them
        for buf in datagrams(self.core.pack(m) for m in msgs):
            for d in dests:
                try:
                    self.sock.sendto(buf, d)
                except OSError as e:  # buffer full, unreachable: UDP may drop; count it
                    self.tx_errors += 1
                    log.debug("send to %s failed: %s", d, e)

    def _drain_socket(self, limit: int = 256) -> None:
        for _ in range(limit):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:  # e.g. ICMP errors surfacing on the socket
                log.debug("recvfrom: %s", e)
                return
            if addr not in self.peers:
                log.info("new peer %s:%d", *addr)
            now = self.clock()
            self.peers[addr] = now
            self.send(self.core.receive(data, self._arrival_sim_s(now)))

    def _arrival_sim_s(self, wall_s: float) -> float:
        """The simulated time at wall time ``wall_s`` by the run loop's clock mapping, kept
        within one step of the vehicle's time (the loop steps up to the mapping, then reads)."""
        v = self.core.vehicle
        t = self._sim0 + (wall_s - self._wall0) * self.speedup
        return min(max(t, v.time_s - v.dt_s), v.time_s + v.dt_s)

    def run(self, max_sim_s: float = math.inf) -> None:
        """Serve until stop() or until the vehicle's time reaches max_sim_s."""
        core, v = self.core, self.core.vehicle
        dt = v.dt_s
        # what start-up allocated is out of the cyclic collector's reach from here: a full
        # collection over numpy's and numba's objects takes tens of ms, at a point fixed by
        # the count of allocations, and at a speed-up that is a gap in the telemetry
        gc.collect()
        gc.freeze()
        self._wall0, self._sim0 = self.clock(), v.time_s
        busy_s, window_start = 0.0, self._wall0
        while not self._stop and v.time_s < max_sim_s - 0.5 * dt:
            t_work = self.clock()
            target = self._sim0 + (t_work - self._wall0) * self.speedup
            due = math.floor((target - v.time_s) / dt + 1e-6)
            lag_wall_s = due * dt / self.speedup
            if lag_wall_s > 0.5:  # cannot keep up with this speed-up: resynchronise
                self.overruns += 1
                if self.overruns == 1 or self.overruns % 100 == 0:
                    log.warning(
                        "simulation %.2f s (wall) behind; resynchronised %d times",
                        lag_wall_s,
                        self.overruns,
                    )
                self._wall0, self._sim0 = t_work, v.time_s
                due = 1
            for _ in range(min(due, self.steps_per_wakeup)):
                self.send(core.step())
                if v.time_s >= max_sim_s - 0.5 * dt:
                    break
            self._drain_socket()
            t_done = self.clock()
            busy_s += t_done - t_work
            if t_done - window_start >= 1.0:
                core.load_permille = round(1000 * busy_s / (t_done - window_start))
                busy_s, window_start = 0.0, t_done
            if due > self.steps_per_wakeup:
                continue  # still behind: no waiting
            next_step_wall = self._wall0 + (v.time_s + dt - self._sim0) / self.speedup
            wait = min(max(next_step_wall - self.clock(), 0.0), 0.05)
            if wait > 0:
                try:
                    select.select([self.sock], [], [], wait)
                except InterruptedError:
                    pass
