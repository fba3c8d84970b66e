"""Vehicle state and status messages of the swarm, and their versioned binary wire codec.

Every aircraft publishes a `VehicleState` on ``swarm/<swarm>/uav/<id>/state`` (≥ 20 Hz) and a
`StatusMessage` on ``swarm/<swarm>/uav/<id>/status`` (2 Hz). Both travel as fixed-size,
little-endian, `struct`-packed records behind a 4-byte header. This module is pure: no I/O, no
clock reads; decoding never raises anything but `PayloadError`, whatever the bytes.

Conventions: positions are WGS-84 geodetic (latitude/longitude in degrees, altitude in metres
above mean sea level, as MAVLink ``GLOBAL_POSITION_INT.alt``); velocities are in the local
North-East-Down frame at the vehicle; ``q_body_to_ned`` is the unit quaternion [w, x, y, z]
rotating body-frame (forward-right-down) vectors into NED; body rates are in the body frame.
``time_s`` is the source autopilot's clock (its boot or simulated time), not the wall clock.

Header (both messages)
----------------------

======  ====  ======  =====================================================================
offset  size  type    field
======  ====  ======  =====================================================================
0       2     bytes   magic ``b"SW"``
2       1     u8      schema version, 1
3       1     u8      kind: 1 = vehicle state, 2 = status
======  ====  ======  =====================================================================

Vehicle state, kind 1, schema version 1: 88 bytes
-------------------------------------------------

======  ====  ======  =====================================================================
offset  size  type    field
======  ====  ======  =====================================================================
0       4             header (magic, version 1, kind 1)
4       2     u16     uav_id, 1..65535 (0 is reserved for "no UAV")
6       1     u8      role: 0 unknown, 1 leader, 2 follower
7       1     u8      flags: bit 0 armed; bits 1-7 reserved (writers send 0, readers ignore)
8       4     u32     seq, +1 per message, wraps at 2**32
12      8     f64     time_s, source autopilot clock [s], ≥ 0
20      8     f64     lat_deg, WGS-84 latitude [deg], |lat| ≤ 90
28      8     f64     lon_deg, WGS-84 longitude [deg], |lon| ≤ 180
36      4     f32     alt_m, altitude AMSL [m], -500..20000
40      12    3×f32   vel_ned_mps, ground velocity N, E, D [m/s], norm ≤ 200
52      16    4×f32   q_body_to_ned, [w, x, y, z], | norm - 1 | ≤ 0.01
68      12    3×f32   omega_body_radps, body rates p, q, r [rad/s], each |·| ≤ 35
80      4     f32     airspeed_mps, true airspeed [m/s], 0..200
84      4     u32     mode, the autopilot's custom flight mode (ArduPlane numbering)
======  ====  ======  =====================================================================

Doubles keep latitude and longitude to well under a millimetre (1e-7 deg is 11 mm). float32
keeps altitude to 1 mm below 16 km and the rest to 7 significant digits, far finer than the
sensors. ``time_s`` is a double so that milliseconds survive days of uptime.

Status, kind 2, schema version 1: 48 bytes
------------------------------------------

======  ====  ======  =====================================================================
offset  size  type    field
======  ====  ======  =====================================================================
0       4             header (magic, version 1, kind 2)
4       2     u16     uav_id, 1..65535
6       1     u8      role: 0 unknown, 1 leader, 2 follower
7       1     u8      reserved, 0
8       4     u32     seq, wraps at 2**32
12      8     f64     time_s, source autopilot clock [s], ≥ 0
20      2     u16     frontal_id, the UAV this one follows; 0 = none
22      2     u16     health flags (`HealthFlags`); unknown bits kept
24      4     f32     slot_error_m, distance to the slot [m], ≥ 0; -1 = no slot
28      4     u32     mode, the autopilot's custom flight mode
32      4     u32     states_rx, neighbour states accepted (wraps at 2**32)
36      4     u32     states_dropped, neighbour states dropped (wraps at 2**32)
40      4     u32     setpoints_tx, attitude setpoints sent (wraps at 2**32)
44      2     u16     peers_alive, neighbours with a live liveliness token
46      2     u16     reserved, 0
======  ====  ======  =====================================================================

A payload of another length than the one its kind and version define is rejected
(`PayloadReason.BAD_LENGTH`); a new layout means a new schema version.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import IntEnum, IntFlag, StrEnum
from typing import Any, NoReturn

MAGIC = b"SW"
SCHEMA_VERSION = 1
KIND_STATE = 1
KIND_STATUS = 2

UAV_ID_MIN = 1
UAV_ID_MAX = 65535
SEQ_MODULUS = 2**32

# Plausibility limits. A fixed-wing of the Aerosonde class cruises near 20-30 m/s; 200 m/s
# leaves a wide margin for any vehicle this system is meant for. 35 rad/s is 2000 deg/s, the
# largest full-scale range of common MEMS gyros (e.g. InvenSense MPU-6000 family), so no
# autopilot can report more. -500 m covers the lowest dry land (Dead Sea shore, about -430 m).
MAX_SPEED_MPS = 200.0
MAX_AIRSPEED_MPS = 200.0
MAX_BODY_RATE_RADPS = 35.0
MIN_ALT_M = -500.0
MAX_ALT_M = 20000.0
QUAT_NORM_TOL = 0.01

_HEADER = struct.Struct("<2sBB")
_STATE = struct.Struct("<2sBBHBBIdddf3f4f3ffI")
_STATUS = struct.Struct("<2sBBHBBIdHHfIIIIHH")
STATE_SIZE = _STATE.size
STATUS_SIZE = _STATUS.size
_STATE_N = len(_STATE.unpack(bytes(STATE_SIZE)))  # values in a state's wire tuple
_NO_SLOT_WIRE = -1.0

_FLAG_ARMED = 0x01


class Role(IntEnum):
    """Role of a vehicle in the formation, as carried on the wire."""

    UNKNOWN = 0
    LEADER = 1
    FOLLOWER = 2


_ROLES = {int(r): r for r in Role}


class HealthFlags(IntFlag):
    """Health bits of a `StatusMessage`; set bits are good news except the override bits."""

    NONE = 0
    MAVLINK_OK = 0x0001
    """Heartbeats from the own autopilot arrive."""
    OWN_STATE_FRESH = 0x0002
    """The own autopilot's position/attitude streams are fresh."""
    FRONTAL_OK = 0x0004
    """The frontal UAV is alive and its state fresh (followers)."""
    SETPOINTS_ACTIVE = 0x0008
    """The companion is streaming setpoints to a GUIDED autopilot."""
    OPERATOR_OVERRIDE = 0x0010
    """The autopilot left GUIDED: an operator took over; setpoints stopped."""
    IN_SLOT = 0x0020
    """The slot error is within the formation's tolerance."""


class PayloadReason(StrEnum):
    """Why a payload was rejected; the values name bus drop counters."""

    TOO_SHORT = "too_short"
    """Shorter than the 4-byte header."""
    BAD_MAGIC = "bad_magic"
    WRONG_VERSION = "wrong_version"
    WRONG_KIND = "wrong_kind"
    """A status where a state was expected, or the reverse, or an unknown kind."""
    BAD_LENGTH = "bad_length"
    """Not the exact size of its kind and version."""
    BAD_ID = "bad_id"
    NON_FINITE = "non_finite"
    IMPOSSIBLE = "impossible"
    """Finite but physically impossible (latitude, speed, quaternion norm, ...)."""
    BAD_FIELD = "bad_field"
    """A value outside its enumeration or integer range (role, seq, mode)."""


class PayloadError(ValueError):
    """A payload or message that cannot be accepted; ``reason`` says which check failed."""

    def __init__(self, reason: PayloadReason, detail: str) -> None:
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason
        self.detail = detail


def _vec(name: str, value: Sequence[float], n: int) -> tuple[float, ...]:
    try:
        out = tuple(map(float, value))  # one C-level pass: this runs for every state
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a sequence of {n} numbers, got {value!r}") from exc
    if len(out) != n:
        raise ValueError(f"{name} must have {n} elements, got {len(out)}")
    return out


@dataclass(frozen=True, slots=True)
class VehicleState:
    """One vehicle's navigation state as published to the swarm (see the module docstring)."""

    uav_id: int
    seq: int
    """Message sequence number, uint32, wraps at 2**32."""
    time_s: float
    """Source autopilot clock (boot or simulated time) [s]."""
    lat_deg: float
    """WGS-84 latitude [deg]."""
    lon_deg: float
    """WGS-84 longitude [deg]."""
    alt_m: float
    """Altitude above mean sea level [m]."""
    vel_ned_mps: tuple[float, float, float]
    """Ground velocity in local NED [m/s]."""
    q_body_to_ned: tuple[float, float, float, float]
    """Attitude quaternion [w, x, y, z], body (FRD) to NED."""
    omega_body_radps: tuple[float, float, float]
    """Body angular rates p, q, r [rad/s]."""
    airspeed_mps: float
    """True airspeed [m/s]."""
    armed: bool = False
    mode: int = 0
    """The autopilot's custom flight mode number (ArduPlane numbering)."""
    role: Role = Role.UNKNOWN

    def __post_init__(self) -> None:
        object.__setattr__(self, "vel_ned_mps", _vec("vel_ned_mps", self.vel_ned_mps, 3))
        object.__setattr__(self, "q_body_to_ned", _vec("q_body_to_ned", self.q_body_to_ned, 4))
        object.__setattr__(
            self, "omega_body_radps", _vec("omega_body_radps", self.omega_body_radps, 3)
        )
        if type(self.role) is not Role:
            object.__setattr__(self, "role", Role(self.role))

    @property
    def ground_speed_mps(self) -> float:
        """Horizontal ground speed [m/s]."""
        return math.hypot(self.vel_ned_mps[0], self.vel_ned_mps[1])

    @property
    def course_deg(self) -> float:
        """Course over ground, clockwise from true north, in [0, 360) [deg]."""
        course = math.degrees(math.atan2(self.vel_ned_mps[1], self.vel_ned_mps[0]))
        return course % 360.0


@dataclass(frozen=True, slots=True)
class StatusMessage:
    """A vehicle's formation status for the 2 Hz status topic (see the module docstring)."""

    uav_id: int
    seq: int
    time_s: float
    """Source autopilot clock [s]."""
    role: Role = Role.UNKNOWN
    frontal_id: int | None = None
    """The UAV this one follows; None for the leader or when unassigned."""
    slot_error_m: float | None = None
    """Distance from the vehicle to its slot [m]; None when it has no slot."""
    mode: int = 0
    health: HealthFlags = field(default=HealthFlags.NONE)
    states_rx: int = 0
    states_dropped: int = 0
    setpoints_tx: int = 0
    peers_alive: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "role", Role(self.role))
        object.__setattr__(self, "health", HealthFlags(self.health))


# ---------------------------------------------------------------------------------------------
# validation


def _check_id(name: str, value: int) -> None:
    if not (UAV_ID_MIN <= value <= UAV_ID_MAX):
        raise PayloadError(
            PayloadReason.BAD_ID, f"{name} {value} outside {UAV_ID_MIN}..{UAV_ID_MAX}"
        )


def _check_uint(name: str, value: int, bits: int) -> None:
    if not (0 <= value < 1 << bits):
        raise PayloadError(PayloadReason.BAD_FIELD, f"{name} {value} is not a uint{bits}")


def _check_finite(name: str, values: Sequence[float]) -> None:
    for v in values:
        if not math.isfinite(v):
            raise PayloadError(PayloadReason.NON_FINITE, f"{name} contains {v}")


def _impossible(detail: str) -> PayloadError:
    return PayloadError(PayloadReason.IMPOSSIBLE, detail)


_UINT32_END = 1 << 32


def _wire_ok(f: tuple[Any, ...]) -> bool:
    """Every check of `check_state` in one expression, over a state's wire values (the
    `_STATE` layout, as `encode_state_values` lays them out and `_STATE.unpack` returns them): the
    per-message path, twice per control cycle. NaN and inf fail every range test. False sends
    the state to the check that names what is wrong."""
    try:
        return bool(
            UAV_ID_MIN <= f[3] <= UAV_ID_MAX
            and f[4] in _ROLES
            and 0 <= f[6] < _UINT32_END
            and 0 <= f[22] < _UINT32_END
            and 0.0 <= f[7] < math.inf
            and -90.0 <= f[8] <= 90.0
            and -180.0 <= f[9] <= 180.0
            and MIN_ALT_M <= f[10] <= MAX_ALT_M
            and math.sqrt(f[11] * f[11] + f[12] * f[12] + f[13] * f[13]) <= MAX_SPEED_MPS
            and abs(math.sqrt(f[14] * f[14] + f[15] * f[15] + f[16] * f[16] + f[17] * f[17]) - 1.0)
            <= QUAT_NORM_TOL
            and abs(f[18]) <= MAX_BODY_RATE_RADPS
            and abs(f[19]) <= MAX_BODY_RATE_RADPS
            and abs(f[20]) <= MAX_BODY_RATE_RADPS
            and 0.0 <= f[21] <= MAX_AIRSPEED_MPS
        )
    except (TypeError, ValueError, IndexError):
        return False


def check_state(s: VehicleState) -> None:
    """Raise `PayloadError` if the state cannot be sent or accepted; return None if it can."""
    encode_state(s)


def _reject(s: VehicleState) -> NoReturn:
    """Raise the `PayloadError` that names the first field of ``s`` that fails."""
    _check_state_fields(s)
    raise PayloadError(PayloadReason.IMPOSSIBLE, "the state fails the plausibility checks")


def _check_state_fields(s: VehicleState) -> None:
    """`check_state` one field at a time: raises naming the first field that fails."""
    _check_id("uav_id", s.uav_id)
    _check_uint("seq", s.seq, 32)
    _check_uint("mode", s.mode, 32)
    _check_finite("time_s", (s.time_s,))
    _check_finite("lat_deg/lon_deg/alt_m", (s.lat_deg, s.lon_deg, s.alt_m))
    _check_finite("vel_ned_mps", s.vel_ned_mps)
    _check_finite("q_body_to_ned", s.q_body_to_ned)
    _check_finite("omega_body_radps", s.omega_body_radps)
    _check_finite("airspeed_mps", (s.airspeed_mps,))
    if s.time_s < 0.0:
        raise _impossible(f"time_s {s.time_s} is negative")
    if abs(s.lat_deg) > 90.0:
        raise _impossible(f"lat_deg {s.lat_deg} outside [-90, 90]")
    if abs(s.lon_deg) > 180.0:
        raise _impossible(f"lon_deg {s.lon_deg} outside [-180, 180]")
    if not (MIN_ALT_M <= s.alt_m <= MAX_ALT_M):
        raise _impossible(f"alt_m {s.alt_m} outside [{MIN_ALT_M}, {MAX_ALT_M}]")
    vn, ve, vd = s.vel_ned_mps
    speed = math.sqrt(vn * vn + ve * ve + vd * vd)
    if speed > MAX_SPEED_MPS:
        raise _impossible(f"ground speed {speed:.1f} m/s above {MAX_SPEED_MPS}")
    qw, qx, qy, qz = s.q_body_to_ned
    qnorm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if abs(qnorm - 1.0) > QUAT_NORM_TOL:
        raise _impossible(f"quaternion norm {qnorm:.4f} is not 1 ± {QUAT_NORM_TOL}")
    for rate in s.omega_body_radps:
        if abs(rate) > MAX_BODY_RATE_RADPS:
            raise _impossible(f"body rate {rate:.2f} rad/s above {MAX_BODY_RATE_RADPS}")
    if not (0.0 <= s.airspeed_mps <= MAX_AIRSPEED_MPS):
        raise _impossible(f"airspeed_mps {s.airspeed_mps} outside [0, {MAX_AIRSPEED_MPS}]")


def check_status(m: StatusMessage) -> None:
    """Raise `PayloadError` if the status cannot be sent or accepted; return None if it can."""
    _check_id("uav_id", m.uav_id)
    if m.frontal_id is not None:
        _check_id("frontal_id", m.frontal_id)
        if m.frontal_id == m.uav_id:
            raise PayloadError(PayloadReason.BAD_ID, f"uav {m.uav_id} cannot follow itself")
    _check_uint("seq", m.seq, 32)
    _check_uint("mode", m.mode, 32)
    _check_uint("health", int(m.health), 16)
    _check_uint("peers_alive", m.peers_alive, 16)
    for name in ("states_rx", "states_dropped", "setpoints_tx"):
        if getattr(m, name) < 0:
            raise PayloadError(PayloadReason.BAD_FIELD, f"{name} is negative")
    _check_finite("time_s", (m.time_s,))
    if m.time_s < 0.0:
        raise _impossible(f"time_s {m.time_s} is negative")
    if m.slot_error_m is not None:
        _check_finite("slot_error_m", (m.slot_error_m,))
        if m.slot_error_m < 0.0:
            raise _impossible(f"slot_error_m {m.slot_error_m} is negative")


# ---------------------------------------------------------------------------------------------
# codec


def _check_header(data: bytes, kind: int, size: int) -> None:
    if len(data) < _HEADER.size:
        raise PayloadError(
            PayloadReason.TOO_SHORT, f"{len(data)} bytes, the header alone is {_HEADER.size}"
        )
    magic, version, got_kind = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise PayloadError(PayloadReason.BAD_MAGIC, f"magic {magic!r}, expected {MAGIC!r}")
    if version != SCHEMA_VERSION:
        raise PayloadError(
            PayloadReason.WRONG_VERSION,
            f"schema version {version}, this build reads {SCHEMA_VERSION}",
        )
    if got_kind != kind:
        raise PayloadError(PayloadReason.WRONG_KIND, f"kind {got_kind}, expected {kind}")
    if len(data) != size:
        raise PayloadError(
            PayloadReason.BAD_LENGTH, f"{len(data)} bytes, kind {kind} v1 is {size} bytes"
        )


def _role(value: int) -> Role:
    try:
        return Role(value)
    except ValueError:
        raise PayloadError(PayloadReason.BAD_FIELD, f"role {value} is not a Role") from None


def encode_state(s: VehicleState) -> bytes:
    """Pack a state into its 88-byte v1 wire form; raise `PayloadError` if it is not valid."""
    return encode_state_values(
        s.uav_id, s.seq, s.time_s, s.lat_deg, s.lon_deg, s.alt_m, s.vel_ned_mps, s.q_body_to_ned,
        s.omega_body_radps, s.airspeed_mps, s.armed, s.mode, s.role,
    )  # fmt: skip


def encode_state_values(
    uav_id: int,
    seq: int,
    time_s: float,
    lat_deg: float,
    lon_deg: float,
    alt_m: float,
    vel_ned_mps: tuple[float, float, float],
    q_body_to_ned: tuple[float, float, float, float],
    omega_body_radps: tuple[float, float, float],
    airspeed_mps: float,
    armed: bool,
    mode: int,
    role: Role,
) -> bytes:
    """`encode_state` of the state these values make, without building it: the own state's
    path, once per autopilot position report. Raises `PayloadError` (or ValueError for a
    vector of the wrong length) exactly as building the `VehicleState` and encoding it would.
    """
    try:  # the values in `_STATE`'s order, header first
        f = (
            MAGIC, SCHEMA_VERSION, KIND_STATE, uav_id, int(role), _FLAG_ARMED if armed else 0,
            seq, time_s, lat_deg, lon_deg, alt_m, *vel_ned_mps, *q_body_to_ned,
            *omega_body_radps, airspeed_mps, mode,
        )  # fmt: skip
        ok = len(f) == _STATE_N and _wire_ok(f)
    except (TypeError, ValueError):
        ok = False
    if ok:
        return _STATE.pack(*f)
    s = VehicleState(
        uav_id, seq, time_s, lat_deg, lon_deg, alt_m, vel_ned_mps, q_body_to_ned,
        omega_body_radps, airspeed_mps, armed, mode, role,
    )  # fmt: skip
    _reject(s)


_STATE_HEAD = _HEADER.pack(MAGIC, SCHEMA_VERSION, KIND_STATE)
_new = object.__new__
_set = object.__setattr__


def _state_from_wire(f: tuple[Any, ...]) -> VehicleState:
    """The `VehicleState` of wire values that passed `_wire_ok`, built without re-converting
    them (struct gives floats and ints already)."""
    s = _new(VehicleState)
    _set(s, "uav_id", f[3])
    _set(s, "seq", f[6])
    _set(s, "time_s", f[7])
    _set(s, "lat_deg", f[8])
    _set(s, "lon_deg", f[9])
    _set(s, "alt_m", f[10])
    _set(s, "vel_ned_mps", f[11:14])
    _set(s, "q_body_to_ned", f[14:18])
    _set(s, "omega_body_radps", f[18:21])
    _set(s, "airspeed_mps", f[21])
    _set(s, "armed", bool(f[5] & _FLAG_ARMED))
    _set(s, "mode", f[22])
    _set(s, "role", _ROLES[f[4]])
    return s


def decode_state(data: bytes | bytearray | memoryview) -> VehicleState:
    """Unpack and validate a v1 state payload; raise only `PayloadError` on any bad input."""
    raw = data if type(data) is bytes else bytes(data)
    if len(raw) != STATE_SIZE or raw[:4] != _STATE_HEAD:
        _check_header(raw, KIND_STATE, STATE_SIZE)  # raises, naming what is wrong
    f = _STATE.unpack(raw)
    if _wire_ok(f):
        return _state_from_wire(f)
    state = VehicleState(
        uav_id=f[3],
        seq=f[6],
        time_s=f[7],
        lat_deg=f[8],
        lon_deg=f[9],
        alt_m=f[10],
        vel_ned_mps=(f[11], f[12], f[13]),
        q_body_to_ned=(f[14], f[15], f[16], f[17]),
        omega_body_radps=(f[18], f[19], f[20]),
        airspeed_mps=f[21],
        armed=bool(f[5] & _FLAG_ARMED),
        mode=f[22],
        role=_role(f[4]),
    )
    _reject(state)


def encode_status(m: StatusMessage) -> bytes:
    """Pack a status into its 48-byte v1 wire form; raise `PayloadError` if it is not valid.

    The three traffic counters are sent modulo 2**32.
    """
    check_status(m)
    return _STATUS.pack(
        MAGIC,
        SCHEMA_VERSION,
        KIND_STATUS,
        m.uav_id,
        int(m.role),
        0,
        m.seq,
        m.time_s,
        m.frontal_id or 0,
        int(m.health),
        _NO_SLOT_WIRE if m.slot_error_m is None else m.slot_error_m,
        m.mode,
        m.states_rx % SEQ_MODULUS,
        m.states_dropped % SEQ_MODULUS,
        m.setpoints_tx % SEQ_MODULUS,
        m.peers_alive,
        0,
    )


def decode_status(data: bytes | bytearray | memoryview) -> StatusMessage:
    """Unpack and validate a v1 status payload; raise only `PayloadError` on any bad input."""
    raw = bytes(data)
    _check_header(raw, KIND_STATUS, STATUS_SIZE)
    f = _STATUS.unpack(raw)
    slot_wire = f[10]
    if slot_wire == _NO_SLOT_WIRE:
        slot_error_m: float | None = None
    elif not math.isfinite(slot_wire):
        raise PayloadError(PayloadReason.NON_FINITE, f"slot_error_m is {slot_wire}")
    elif slot_wire < 0.0:
        raise _impossible(f"slot_error_m {slot_wire} is negative and not the -1 marker")
    else:
        slot_error_m = slot_wire
    msg = StatusMessage(
        uav_id=f[3],
        seq=f[6],
        time_s=f[7],
        role=_role(f[4]),
        frontal_id=f[8] or None,
        slot_error_m=slot_error_m,
        mode=f[11],
        health=HealthFlags(f[9]),
        states_rx=f[12],
        states_dropped=f[13],
        setpoints_tx=f[14],
        peers_alive=f[15],
    )
    check_status(msg)
    return msg


def seq_newer(seq: int, last: int) -> bool:
    """Whether uint32 ``seq`` comes after ``last`` in serial-number order (RFC 1982).

    True when ``seq`` is 1 .. 2**31 - 1 steps ahead of ``last`` modulo 2**32; a duplicate or a
    sequence number up to 2**31 steps behind is not newer.
    """
    diff = (seq - last) % SEQ_MODULUS
    return 0 < diff < SEQ_MODULUS // 2
