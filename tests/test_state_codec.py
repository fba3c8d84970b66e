"""Wire codec of VehicleState / StatusMessage: exact layout, round trips, every reject reason."""

from __future__ import annotations

import math
import operator
import struct
from dataclasses import fields as dc_fields
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from swarm_companion.state import (
    STATE_SIZE,
    STATUS_SIZE,
    HealthFlags,
    PayloadError,
    PayloadReason,
    Role,
    StatusMessage,
    VehicleState,
    _check_state_fields,
    decode_state,
    decode_status,
    encode_state,
    encode_state_values,
    encode_status,
    seq_newer,
)


def make_state(**overrides: object) -> VehicleState:
    # 30 deg bank, level: q = [cos 15deg, sin 15deg, 0, 0]
    half = math.radians(15.0)
    fields: dict[str, object] = dict(
        uav_id=3,
        seq=4_000_000_123,
        time_s=123.456789,
        lat_deg=47.397742123456,
        lon_deg=8.545594987654,
        alt_m=488.123,
        vel_ned_mps=(19.5, -3.25, 0.5),
        q_body_to_ned=(math.cos(half), math.sin(half), 0.0, 0.0),
        omega_body_radps=(0.01, -0.02, 0.3),
        airspeed_mps=21.75,
        armed=True,
        mode=15,
        role=Role.FOLLOWER,
    )
    fields.update(overrides)
    return VehicleState(**fields)  # type: ignore[arg-type]


def make_status(**overrides: object) -> StatusMessage:
    fields: dict[str, object] = dict(
        uav_id=3,
        seq=77,
        time_s=50.25,
        role=Role.FOLLOWER,
        frontal_id=1,
        slot_error_m=1.25,
        mode=15,
        health=HealthFlags.MAVLINK_OK | HealthFlags.FRONTAL_OK | HealthFlags.IN_SLOT,
        states_rx=5000,
        states_dropped=3,
        setpoints_tx=4999,
        peers_alive=4,
    )
    fields.update(overrides)
    return StatusMessage(**fields)  # type: ignore[arg-type]


def reason_of(data: bytes, decoder: object = decode_state) -> PayloadReason:
    with pytest.raises(PayloadError) as info:
        decoder(data)  # type: ignore[operator]
    return info.value.reason


# ---- layout ------------------------------------------------------------------------------------


def test_sizes_and_header_bytes() -> None:
    assert STATE_SIZE == 88
    assert STATUS_SIZE == 48
    data = encode_state(make_state())
    assert len(data) == 88
    assert data[:4] == b"SW\x01\x01"
    assert encode_status(make_status())[:4] == b"SW\x01\x02"


def test_field_offsets_match_documented_table() -> None:
    data = encode_state(make_state())
    assert struct.unpack_from("<H", data, 4)[0] == 3
    assert data[6] == 2  # role follower
    assert data[7] == 1  # armed
    assert struct.unpack_from("<I", data, 8)[0] == 4_000_000_123
    assert struct.unpack_from("<d", data, 12)[0] == 123.456789
    assert struct.unpack_from("<d", data, 20)[0] == 47.397742123456
    assert struct.unpack_from("<d", data, 28)[0] == 8.545594987654
    assert_allclose(struct.unpack_from("<f", data, 36)[0], 488.123, atol=1e-4)
    assert_allclose(struct.unpack_from("<3f", data, 40), (19.5, -3.25, 0.5))
    assert_allclose(struct.unpack_from("<f", data, 52)[0], math.cos(math.radians(15)), rtol=1e-7)
    assert_allclose(struct.unpack_from("<3f", data, 68), (0.01, -0.02, 0.3), rtol=1e-7)
    assert_allclose(struct.unpack_from("<f", data, 80)[0], 21.75)
    assert struct.unpack_from("<I", data, 84)[0] == 15


# ---- round trips -------------------------------------------------------------------------------


def test_state_round_trip_doubles_exact_float32_within_tolerance() -> None:
    s = make_state()
    d = decode_state(encode_state(s))
    assert (d.uav_id, d.seq, d.armed, d.mode, d.role) == (3, 4_000_000_123, True, 15, Role.FOLLOWER)
    assert d.time_s == s.time_s
    assert d.lat_deg == s.lat_deg
    assert d.lon_deg == s.lon_deg
    assert abs(d.alt_m - s.alt_m) < 1e-3  # mm at 500 m
    assert_allclose(d.vel_ned_mps, s.vel_ned_mps, rtol=6e-8)
    assert_allclose(d.q_body_to_ned, s.q_body_to_ned, rtol=6e-8)
    assert_allclose(d.omega_body_radps, s.omega_body_radps, rtol=6e-8)
    assert d.airspeed_mps == 21.75
    # a second pass is bit-exact: float32 values survive unchanged
    assert encode_state(d) == encode_state(s)
    assert decode_state(encode_state(d)) == d


def test_altitude_keeps_millimetres_up_to_15km() -> None:
    for alt_m in (-431.2345, 0.0011, 1234.5678, 9999.9994, 15999.999):
        d = decode_state(encode_state(make_state(alt_m=alt_m)))
        assert abs(d.alt_m - alt_m) <= 1e-3, alt_m


def test_numpy_inputs_are_accepted_and_frozen_to_tuples() -> None:
    s = make_state(vel_ned_mps=np.array([1.0, 2.0, 3.0]), seq=np.uint32(9))
    assert s.vel_ned_mps == (1.0, 2.0, 3.0)
    assert decode_state(encode_state(s)).seq == 9


def test_derived_speed_and_course() -> None:
    s = make_state(vel_ned_mps=(0.0, -20.0, 1.0))
    assert_allclose(s.ground_speed_mps, 20.0)
    assert_allclose(s.course_deg, 270.0)
    assert_allclose(make_state(vel_ned_mps=(10.0, 10.0, 0.0)).course_deg, 45.0)


def test_state_constructor_names_bad_vector() -> None:
    with pytest.raises(ValueError, match="q_body_to_ned must have 4 elements, got 3"):
        make_state(q_body_to_ned=(1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="vel_ned_mps must be a sequence"):
        make_state(vel_ned_mps=None)


def test_status_round_trip() -> None:
    m = make_status()
    d = decode_status(encode_status(m))
    assert d == m
    leader = make_status(role=Role.LEADER, frontal_id=None, slot_error_m=None)
    d2 = decode_status(encode_status(leader))
    assert d2.frontal_id is None
    assert d2.slot_error_m is None
    assert d2.role is Role.LEADER


def test_status_counters_wrap_modulo_2_32() -> None:
    d = decode_status(encode_status(make_status(states_rx=2**32 + 5)))
    assert d.states_rx == 5


# ---- reject reasons ----------------------------------------------------------------------------


def _patch(data: bytes, offset: int, fmt: str, *values: object) -> bytes:
    buf = bytearray(data)
    struct.pack_into(fmt, buf, offset, *values)
    return bytes(buf)


GOOD = encode_state(make_state())


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b"", PayloadReason.TOO_SHORT),
        (b"SW\x01", PayloadReason.TOO_SHORT),
        (b"XX" + GOOD[2:], PayloadReason.BAD_MAGIC),
        (_patch(GOOD, 2, "<B", 2), PayloadReason.WRONG_VERSION),
        (_patch(GOOD, 2, "<B", 0), PayloadReason.WRONG_VERSION),
        (_patch(GOOD, 3, "<B", 2), PayloadReason.WRONG_KIND),
        (_patch(GOOD, 3, "<B", 9), PayloadReason.WRONG_KIND),
        (GOOD[:-1], PayloadReason.BAD_LENGTH),
        (GOOD + b"\x00", PayloadReason.BAD_LENGTH),
        (_patch(GOOD, 4, "<H", 0), PayloadReason.BAD_ID),
        (_patch(GOOD, 6, "<B", 3), PayloadReason.BAD_FIELD),
        (_patch(GOOD, 12, "<d", math.nan), PayloadReason.NON_FINITE),
        (_patch(GOOD, 20, "<d", math.inf), PayloadReason.NON_FINITE),
        (_patch(GOOD, 44, "<f", math.nan), PayloadReason.NON_FINITE),
        (_patch(GOOD, 56, "<f", -math.inf), PayloadReason.NON_FINITE),
        (_patch(GOOD, 76, "<f", math.nan), PayloadReason.NON_FINITE),
        (_patch(GOOD, 80, "<f", math.inf), PayloadReason.NON_FINITE),
        (_patch(GOOD, 12, "<d", -0.5), PayloadReason.IMPOSSIBLE),
        (_patch(GOOD, 20, "<d", 90.0001), PayloadReason.IMPOSSIBLE),
        (_patch(GOOD, 28, "<d", -180.5), PayloadReason.IMPOSSIBLE),
        (_patch(GOOD, 36, "<f", 20001.0), PayloadReason.IMPOSSIBLE),
        (_patch(GOOD, 36, "<f", -501.0), PayloadReason.IMPOSSIBLE),
        (_patch(GOOD, 40, "<3f", 150.0, 150.0, 0.0), PayloadReason.IMPOSSIBLE),  # 212 m/s
        (_patch(GOOD, 52, "<4f", 1.02, 0.0, 0.0, 0.0), PayloadReason.IMPOSSIBLE),
        (_patch(GOOD, 52, "<4f", 0.0, 0.0, 0.0, 0.0), PayloadReason.IMPOSSIBLE),
        (_patch(GOOD, 68, "<3f", 0.0, 36.0, 0.0), PayloadReason.IMPOSSIBLE),
        (_patch(GOOD, 80, "<f", -1.0), PayloadReason.IMPOSSIBLE),
        (_patch(GOOD, 80, "<f", 250.0), PayloadReason.IMPOSSIBLE),
    ],
)
def test_state_reject_reason(data: bytes, reason: PayloadReason) -> None:
    assert reason_of(data) is reason


def test_limits_are_inclusive_at_the_edge() -> None:
    edge = make_state(
        lat_deg=-90.0,
        lon_deg=180.0,
        alt_m=20000.0,
        vel_ned_mps=(200.0, 0.0, 0.0),
        omega_body_radps=(35.0, -35.0, 0.0),
        airspeed_mps=200.0,
        q_body_to_ned=(1.009, 0.0, 0.0, 0.0),
    )
    assert decode_state(encode_state(edge)).lat_deg == -90.0


def test_reserved_flag_bits_are_ignored() -> None:
    d = decode_state(_patch(GOOD, 7, "<B", 0xFE))
    assert d.armed is False
    assert decode_state(_patch(GOOD, 7, "<B", 0xFF)).armed is True


def test_status_is_rejected_on_the_state_decoder_and_vice_versa() -> None:
    assert reason_of(encode_status(make_status())) is PayloadReason.WRONG_KIND
    assert reason_of(GOOD, decode_status) is PayloadReason.WRONG_KIND


def test_encode_refuses_what_decode_would_reject_with_a_clear_message() -> None:
    with pytest.raises(PayloadError, match=r"impossible: lat_deg 91\.0 outside \[-90, 90\]") as e:
        encode_state(make_state(lat_deg=91.0))
    assert e.value.reason is PayloadReason.IMPOSSIBLE
    with pytest.raises(PayloadError, match="non_finite: vel_ned_mps contains nan"):
        encode_state(make_state(vel_ned_mps=(math.nan, 0.0, 0.0)))
    with pytest.raises(PayloadError, match="bad_field: seq 4294967296 is not a uint32"):
        encode_state(make_state(seq=2**32))
    with pytest.raises(PayloadError, match=r"bad_id: uav_id 70000 outside 1\.\.65535"):
        encode_state(make_state(uav_id=70000))


STATUS_GOOD = encode_status(make_status())


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (STATUS_GOOD[:10], PayloadReason.BAD_LENGTH),
        (_patch(STATUS_GOOD, 4, "<H", 0), PayloadReason.BAD_ID),
        (_patch(STATUS_GOOD, 20, "<H", 3), PayloadReason.BAD_ID),  # follows itself
        (_patch(STATUS_GOOD, 6, "<B", 7), PayloadReason.BAD_FIELD),
        (_patch(STATUS_GOOD, 12, "<d", math.nan), PayloadReason.NON_FINITE),
        (_patch(STATUS_GOOD, 24, "<f", math.inf), PayloadReason.NON_FINITE),
        (_patch(STATUS_GOOD, 24, "<f", -0.5), PayloadReason.IMPOSSIBLE),
        (_patch(STATUS_GOOD, 12, "<d", -1.0), PayloadReason.IMPOSSIBLE),
    ],
)
def test_status_reject_reason(data: bytes, reason: PayloadReason) -> None:
    assert reason_of(data, decode_status) is reason


def test_status_encode_checks() -> None:
    with pytest.raises(PayloadError, match="uav 4 cannot follow itself"):
        encode_status(make_status(uav_id=4, frontal_id=4))
    with pytest.raises(PayloadError, match="peers_alive 70000 is not a uint16"):
        encode_status(make_status(peers_alive=70000))


# ---- sequence numbers --------------------------------------------------------------------------


def test_seq_newer_serial_arithmetic() -> None:
    assert seq_newer(1, 0)
    assert not seq_newer(0, 0)
    assert not seq_newer(0, 1)
    assert seq_newer(0, 2**32 - 1)  # wrap
    assert seq_newer(5, 2**32 - 3)
    assert not seq_newer(2**32 - 3, 5)
    assert seq_newer(2**31 - 1, 0)
    assert not seq_newer(2**31, 0)  # half-way is ambiguous: treated as old


# ---- fuzz --------------------------------------------------------------------------------------


_STATE_LAYOUT = "<2sBBHBBIdddf3f4f3ffI"  # the v1 state table of the module docstring
_STATUS_LAYOUT = "<2sBBHBBIdHHfIIIIHH"  # the v1 status table of the module docstring

Expected = tuple[PayloadReason, str] | None
"""The reason a decoder must give and a fragment its detail must hold; None: accepted."""


def _header_expected(data: bytes, kind: int, size: int) -> Expected:
    if len(data) < 4:
        return (PayloadReason.TOO_SHORT, f"{len(data)} bytes, the header alone is 4")
    if data[:2] != b"SW":
        return (PayloadReason.BAD_MAGIC, f"magic {data[:2]!r}")
    if data[2] != 1:
        return (PayloadReason.WRONG_VERSION, f"schema version {data[2]}")
    if data[3] != kind:
        return (PayloadReason.WRONG_KIND, f"kind {data[3]}, expected {kind}")
    if len(data) != size:
        return (PayloadReason.BAD_LENGTH, f"{len(data)} bytes, kind {kind} v1 is {size} bytes")
    return None


def _state_expected(data: bytes) -> Expected:
    """What `decode_state` must do with ``data``, from the documented layout and limits, the
    fields checked in the documented order (the role as it is read, then the id, finiteness,
    then the ranges); the fragment names the field."""
    bad = _header_expected(data, 1, 88)
    if bad is not None:
        return bad
    f = struct.unpack(_STATE_LAYOUT, data)
    uav, role, t, lat, lon, alt = f[3], f[4], f[7], f[8], f[9], f[10]
    vel, q, omega, tas = f[11:14], f[14:18], f[18:21], f[21]
    if role not in (0, 1, 2):
        return (PayloadReason.BAD_FIELD, f"role {role} is not a Role")
    if uav == 0:
        return (PayloadReason.BAD_ID, "uav_id 0 outside 1..65535")
    for name, values in (
        ("time_s", (t,)),
        ("lat_deg/lon_deg/alt_m", (lat, lon, alt)),
        ("vel_ned_mps", vel),
        ("q_body_to_ned", q),
        ("omega_body_radps", omega),
        ("airspeed_mps", (tas,)),
    ):
        if not all(math.isfinite(v) for v in values):
            return (PayloadReason.NON_FINITE, f"{name} contains")
    speed = math.sqrt(sum(v * v for v in vel))
    q_norm = math.sqrt(sum(c * c for c in q))
    for failed, fragment in (
        (t < 0.0, "time_s"),
        (abs(lat) > 90.0, "lat_deg"),
        (abs(lon) > 180.0, "lon_deg"),
        (not -500.0 <= alt <= 20000.0, "alt_m"),
        (speed > 200.0, "ground speed"),
        (abs(q_norm - 1.0) > 0.01, "quaternion norm"),
        (any(abs(w) > 35.0 for w in omega), "body rate"),
        (not 0.0 <= tas <= 200.0, "airspeed_mps"),
    ):
        if failed:
            return (PayloadReason.IMPOSSIBLE, fragment)
    return None


def _status_expected(data: bytes) -> Expected:
    """What `decode_status` must do with ``data`` (slot error read first, then the role, the
    ids, the time)."""
    bad = _header_expected(data, 2, 48)
    if bad is not None:
        return bad
    f = struct.unpack(_STATUS_LAYOUT, data)
    uav, role, t, frontal, slot = f[3], f[4], f[7], f[8], f[10]
    if slot != -1.0 and not math.isfinite(slot):
        return (PayloadReason.NON_FINITE, "slot_error_m")
    if slot != -1.0 and slot < 0.0:
        return (PayloadReason.IMPOSSIBLE, "slot_error_m")
    if role not in (0, 1, 2):
        return (PayloadReason.BAD_FIELD, f"role {role} is not a Role")
    if uav == 0:
        return (PayloadReason.BAD_ID, "uav_id 0 outside 1..65535")
    if frontal == uav:
        return (PayloadReason.BAD_ID, f"uav {uav} cannot follow itself")
    if not math.isfinite(t):
        return (PayloadReason.NON_FINITE, "time_s")
    if t < 0.0:
        return (PayloadReason.IMPOSSIBLE, "time_s")
    return None


def _reserved_cleared(data: bytes, kind: int) -> bytes:
    """``data`` as the encoder writes it back: reserved bits and bytes zero."""
    buf = bytearray(data)
    if kind == 1:
        buf[7] &= 0x01  # flags: bit 0 armed, bits 1-7 reserved
    else:
        buf[7] = 0  # reserved byte
        buf[46:48] = b"\x00\x00"  # reserved u16
    return bytes(buf)


def _check_decoding(data: bytes) -> dict[str, PayloadReason | None]:
    """Both decoders on ``data``: each rejects with the reason and field worked out from the
    layout, or accepts, and then the message re-encodes to the same bytes (reserved bits
    cleared) and decodes to the same message."""
    got: dict[str, PayloadReason | None] = {}
    for name, decode, encode, expected, kind in (
        ("state", decode_state, encode_state, _state_expected(data), 1),
        ("status", decode_status, encode_status, _status_expected(data), 2),
    ):
        try:
            msg = decode(data)  # type: ignore[operator]
        except PayloadError as e:
            assert expected is not None, f"{name}: rejected ({e}), expected accepted"
            assert e.reason is expected[0], (name, str(e), expected)
            assert expected[1] in e.detail, (name, str(e), expected)
            assert str(e) == f"{e.reason.value}: {e.detail}"
            got[name] = e.reason
            continue
        assert expected is None, f"{name}: accepted, expected {expected}"
        again = encode(msg)  # type: ignore[operator]
        assert again == _reserved_cleared(data, kind)
        assert decode(again) == msg  # type: ignore[operator]
        got[name] = None
    return got


def _field(lo: float, hi: float, width: int = 64) -> st.SearchStrategy[float]:
    """Mostly in ``lo..hi``, sometimes any value of the width (NaN and infinities too)."""
    return st.one_of(st.floats(lo, hi, width=width), st.floats(width=width))  # type: ignore[arg-type]


def _f32(lo: float, hi: float) -> st.SearchStrategy[float]:
    return _field(lo, hi, 32)


_STATE_FIELDS = st.builds(
    lambda *f: struct.pack(_STATE_LAYOUT, b"SW", 1, 1, *f),
    st.one_of(st.integers(0, 3), st.integers(0, 65535)),  # uav_id
    st.integers(0, 3),  # role
    st.integers(0, 255),  # flags
    st.integers(0, 2**32 - 1),  # seq
    _field(0.0, 1e6),
    _field(-90.0, 90.0),
    _field(-180.0, 180.0),
    _f32(-500.0, 20000.0),
    *[_f32(-120.0, 120.0)] * 3,
    *[_f32(-0.5, 0.5)] * 4,
    *[_f32(-35.0, 35.0)] * 3,
    _f32(0.0, 200.0),
    st.integers(0, 2**32 - 1),  # mode
)
_STATUS_FIELDS = st.builds(
    lambda *f: struct.pack(_STATUS_LAYOUT, b"SW", 1, 2, *f),
    st.integers(0, 3),  # uav_id
    st.integers(0, 3),  # role
    st.integers(0, 255),  # reserved
    st.integers(0, 2**32 - 1),  # seq
    _field(0.0, 1e6),  # time_s
    st.integers(0, 3),  # frontal_id
    st.integers(0, 65535),  # health
    st.one_of(st.just(-1.0), _f32(0.0, 100.0)),  # slot_error_m
    *[st.integers(0, 2**32 - 1)] * 4,  # mode, states_rx, states_dropped, setpoints_tx
    st.integers(0, 65535),  # peers_alive
    st.integers(0, 65535),  # reserved
)

_HEADERS = [b"SW\x01\x01", b"SW\x01\x02", b"SW\x02\x01", b"SW\x01\x07", b"SV\x01\x01", b"SW"]
_PAYLOADS = st.one_of(
    st.binary(max_size=200),
    st.builds(operator.add, st.sampled_from(_HEADERS), st.binary(max_size=100)),
    st.builds(operator.add, st.just(b"SW\x01\x01"), st.binary(min_size=84, max_size=84)),
    st.builds(operator.add, st.just(b"SW\x01\x02"), st.binary(min_size=44, max_size=44)),
    _STATE_FIELDS,
    _STATUS_FIELDS,
)


@settings(max_examples=3000, deadline=None)
@given(_PAYLOADS)
def test_fuzz_random_bytes_are_rejected_for_the_reason_the_layout_gives(data: bytes) -> None:
    _check_decoding(data)


@settings(max_examples=3000, deadline=None)
@given(
    st.sampled_from(["state", "status"]),
    st.integers(min_value=4, max_value=STATE_SIZE - 1),
    st.binary(min_size=1, max_size=8),
)
def test_fuzz_corrupted_valid_message_names_the_field_or_round_trips(
    kind: str, offset: int, junk: bytes
) -> None:
    buf = bytearray(GOOD if kind == "state" else STATUS_GOOD)
    offset = 4 + (offset - 4) % (len(buf) - 4)  # anywhere after the header
    end = min(len(buf), offset + len(junk))
    buf[offset:end] = junk[: end - offset]
    got = _check_decoding(bytes(buf))
    # the other kind's decoder never gets past the header
    other = "status" if kind == "state" else "state"
    assert got[other] is PayloadReason.WRONG_KIND


@pytest.mark.parametrize(
    ("offset", "fmt", "value", "reason", "fragment"),
    [
        (4, "<H", 0, PayloadReason.BAD_ID, "uav_id 0"),
        (6, "<B", 3, PayloadReason.BAD_FIELD, "role 3"),
        (12, "<d", -0.5, PayloadReason.IMPOSSIBLE, "time_s -0.5 is negative"),
        (20, "<d", 90.5, PayloadReason.IMPOSSIBLE, "lat_deg 90.5"),
        (28, "<d", -180.5, PayloadReason.IMPOSSIBLE, "lon_deg -180.5"),
        (36, "<f", 20001.0, PayloadReason.IMPOSSIBLE, "alt_m 20001.0"),
        (40, "<f", 201.0, PayloadReason.IMPOSSIBLE, "ground speed 201"),
        (52, "<f", 1.5, PayloadReason.IMPOSSIBLE, "quaternion norm"),
        (72, "<f", 40.0, PayloadReason.IMPOSSIBLE, "body rate 40.00"),
        (80, "<f", 200.5, PayloadReason.IMPOSSIBLE, "airspeed_mps 200.5"),
        (44, "<f", math.inf, PayloadReason.NON_FINITE, "vel_ned_mps contains inf"),
    ],
)
def test_one_field_out_of_range_is_rejected_naming_that_field(
    offset: int, fmt: str, value: float, reason: PayloadReason, fragment: str
) -> None:
    with pytest.raises(PayloadError) as info:
        decode_state(_patch(GOOD, offset, fmt, value))
    assert info.value.reason is reason
    assert fragment in info.value.detail


def test_the_fuzz_oracle_agrees_with_the_documented_examples() -> None:
    # the oracle itself, on payloads whose answer is known by hand
    assert _state_expected(GOOD) is None and _status_expected(STATUS_GOOD) is None
    assert _state_expected(b"SW") == (PayloadReason.TOO_SHORT, "2 bytes, the header alone is 4")
    assert _state_expected(STATUS_GOOD)[0] is PayloadReason.WRONG_KIND  # type: ignore[index]
    assert _state_expected(_patch(GOOD, 6, "<B", 9)) == (
        PayloadReason.BAD_FIELD,
        "role 9 is not a Role",
    )
    assert _state_expected(_patch(GOOD, 80, "<f", -1.0)) == (
        PayloadReason.IMPOSSIBLE,
        "airspeed_mps",
    )
    assert _status_expected(_patch(STATUS_GOOD, 24, "<f", -1.0)) is None  # the no-slot marker
    assert _status_expected(_patch(STATUS_GOOD, 24, "<f", -2.0)) == (
        PayloadReason.IMPOSSIBLE,
        "slot_error_m",
    )
    assert _check_decoding(GOOD) == {"state": None, "status": PayloadReason.WRONG_KIND}
    assert _check_decoding(STATUS_GOOD) == {"state": PayloadReason.WRONG_KIND, "status": None}


finite = st.floats(allow_nan=False, allow_infinity=False, width=32)


@settings(max_examples=1500, deadline=None)
@given(
    st.integers(1, 65535),
    st.integers(0, 2**32 - 1),
    st.floats(0.0, 1e7),
    st.floats(-90.0, 90.0),
    st.floats(-180.0, 180.0),
    st.floats(-500.0, 20000.0, width=32),
    st.tuples(*[st.floats(-115.0, 115.0, width=32)] * 3),
    st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(lambda q: sum(x * x for x in q) > 0.01),
    st.tuples(*[st.floats(-35.0, 35.0, width=32)] * 3),
    st.floats(0.0, 200.0, width=32),
)
def test_fuzz_valid_states_round_trip(
    uav_id: int,
    seq: int,
    time_s: float,
    lat: float,
    lon: float,
    alt: float,
    vel: tuple[float, float, float],
    q: tuple[float, float, float, float],
    omega: tuple[float, float, float],
    airspeed: float,
) -> None:
    norm = math.sqrt(sum(x * x for x in q))
    q_unit = tuple(x / norm for x in q)
    s = make_state(
        uav_id=uav_id,
        seq=seq,
        time_s=time_s,
        lat_deg=lat,
        lon_deg=lon,
        alt_m=alt,
        vel_ned_mps=vel,
        q_body_to_ned=q_unit,
        omega_body_radps=omega,
        airspeed_mps=airspeed,
    )
    d = decode_state(encode_state(s))
    assert (d.uav_id, d.seq, d.time_s, d.lat_deg, d.lon_deg) == (uav_id, seq, time_s, lat, lon)
    assert d.alt_m == alt  # width=32 floats are exact in float32
    assert d.vel_ned_mps == vel
    assert_allclose(d.q_body_to_ned, q_unit, rtol=1e-6, atol=1e-7)


def _edgy(lo: float, hi: float) -> st.SearchStrategy[float]:
    """Values inside, at and beyond a range, plus NaN and the infinities."""
    return st.one_of(
        st.floats(lo, hi),
        st.sampled_from([lo, hi, math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf)]),
        st.floats(allow_nan=True, allow_infinity=True),
    )


_EDGY_STATES = st.builds(
    VehicleState,
    uav_id=st.integers(-2, 70000),
    seq=st.integers(-2, 2**32 + 2),
    time_s=_edgy(0.0, 1e6),
    lat_deg=_edgy(-90.0, 90.0),
    lon_deg=_edgy(-180.0, 180.0),
    alt_m=_edgy(-500.0, 20000.0),
    vel_ned_mps=st.tuples(*[_edgy(-120.0, 120.0)] * 3),
    q_body_to_ned=st.tuples(*[_edgy(-1.0, 1.0)] * 4),
    omega_body_radps=st.tuples(*[_edgy(-35.0, 35.0)] * 3),
    airspeed_mps=_edgy(0.0, 200.0),
    mode=st.integers(-2, 2**32 + 2),
)


@settings(max_examples=500, deadline=None)
@given(_EDGY_STATES)
def test_one_expression_check_agrees_with_the_field_by_field_check(s: VehicleState) -> None:
    from swarm_companion.state import check_state

    try:
        _check_state_fields(s)
        accepted = True
    except PayloadError:
        accepted = False
    try:
        check_state(s)  # the one-expression check, and the field check only when it fails
        passes = True
    except PayloadError:
        passes = False
    assert passes is accepted


@settings(max_examples=500, deadline=None)
@given(_EDGY_STATES, st.sampled_from(list(Role)), st.booleans())
def test_encoding_packs_the_documented_layout_or_names_the_failing_field(
    s: VehicleState, role: Role, armed: bool
) -> None:
    # the daemon's own-state path packs the link's values without building a VehicleState,
    # and encode_state goes through it: the documented bytes for a valid state, the field
    # check's reason for an invalid one
    s = replace(s, role=role, armed=armed)
    try:
        _check_state_fields(s)
        expected: bytes | PayloadReason = struct.pack(
            _STATE_LAYOUT, b"SW", 1, 1, s.uav_id, int(role), int(armed), s.seq, s.time_s,
            s.lat_deg, s.lon_deg, s.alt_m, *s.vel_ned_mps, *s.q_body_to_ned,
            *s.omega_body_radps, s.airspeed_mps, s.mode,
        )  # fmt: skip
    except PayloadError as e:
        expected = e.reason
    for encode in (
        lambda: encode_state(s),
        lambda: encode_state_values(
            s.uav_id,
            s.seq,
            s.time_s,
            s.lat_deg,
            s.lon_deg,
            s.alt_m,
            s.vel_ned_mps,
            s.q_body_to_ned,
            s.omega_body_radps,
            s.airspeed_mps,
            s.armed,
            s.mode,
            s.role,
        ),
    ):
        try:
            got: bytes | PayloadReason = encode()
        except PayloadError as e:
            got = e.reason
        assert got == expected


def test_encoding_from_values_names_a_short_vector() -> None:
    short: Any = (1.0, 2.0)
    with pytest.raises(ValueError, match="vel_ned_mps must have 3 elements"):
        encode_state_values(
            1, 1, 1.0, 0.0, 0.0, 100.0, short, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
            20.0, True, 10, Role.LEADER,
        )  # fmt: skip


@settings(max_examples=300, deadline=None)
@given(_EDGY_STATES, st.sampled_from(list(Role)))
def test_decoding_builds_the_state_the_constructor_builds(s: VehicleState, role: Role) -> None:
    # decode_state builds accepted states without __init__: every field, with its type
    s = replace(s, role=role)
    try:
        data = encode_state(s)
    except PayloadError:
        return
    d = decode_state(data)
    ref = VehicleState(
        *(getattr(d, f.name) for f in dc_fields(VehicleState))  # through __init__/__post_init__
    )
    assert d == ref
    for f in dc_fields(VehicleState):
        assert type(getattr(d, f.name)) is type(getattr(ref, f.name)), f.name
