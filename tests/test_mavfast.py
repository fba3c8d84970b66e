"""The control-rate fast decoder agrees with pymavlink, and hands everything else back to it."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from swarm_companion.mav import mavlink
from swarm_companion.mavfast import FastMessage, control_rate_decoder

_F32 = st.floats(width=32, allow_nan=False, allow_infinity=False)


def _mav(src: int = 7, comp: int = 1) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=src, srcComponent=comp)
    mav.robust_parsing = True  # as mavutil's connections parse: bad frames become BAD_DATA
    return mav


def _pymavlink_decode(frame: bytes) -> object:
    return _mav().decode(bytearray(frame))


@settings(max_examples=200, deadline=None)
@given(
    st.integers(0, 2**32 - 1),
    st.lists(_F32, min_size=7, max_size=7),
    st.lists(_F32, min_size=4, max_size=4),
    st.integers(1, 255),
    st.integers(0, 255),
)
def test_attitude_quaternion_matches_pymavlink(
    t: int, floats: list[float], offset_q: list[float], src: int, comp: int
) -> None:
    msg = mavlink.MAVLink_attitude_quaternion_message(t, *floats, offset_q)
    frame = bytes(msg.pack(_mav(src, comp)))
    fast = control_rate_decoder().decode(frame)
    ref = _pymavlink_decode(frame)
    assert fast is not None
    assert (fast.get_type(), fast.get_msgId(), fast.get_srcSystem(), fast.get_srcComponent()) == (
        "ATTITUDE_QUATERNION",
        31,
        src,
        comp,
    )
    for name in ref.fieldnames:  # type: ignore[attr-defined]
        assert getattr(fast, name) == getattr(ref, name), name


@settings(max_examples=200, deadline=None)
@given(
    st.integers(0, 2**32 - 1),
    st.lists(st.integers(-(2**31), 2**31 - 1), min_size=4, max_size=4),
    st.lists(st.integers(-(2**15), 2**15 - 1), min_size=3, max_size=3),
    st.integers(0, 2**16 - 1),
)
def test_global_position_int_matches_pymavlink(
    t: int, ints: list[int], vel: list[int], hdg: int
) -> None:
    msg = mavlink.MAVLink_global_position_int_message(t, *ints, *vel, hdg)
    frame = bytes(msg.pack(_mav()))
    fast = control_rate_decoder().decode(frame)
    ref = _pymavlink_decode(frame)
    assert fast is not None
    for name in ref.fieldnames:  # type: ignore[attr-defined]
        assert getattr(fast, name) == getattr(ref, name), name


def test_truncated_payload_is_zero_filled() -> None:
    # MAVLink 2 drops trailing zero bytes: hdg = 0 and vz = 0 shorten the payload
    msg = mavlink.MAVLink_global_position_int_message(1000, 1, 2, 3, 4, 5, 0, 0, 0)
    frame = bytes(msg.pack(_mav()))
    assert frame[1] < 28  # the payload really was truncated
    fast = control_rate_decoder().decode(frame)
    assert fast is not None
    assert (fast.vx, fast.vy, fast.vz, fast.hdg) == (5, 0, 0, 0)


def _attitude_frame() -> bytes:
    msg = mavlink.MAVLink_attitude_quaternion_message(5, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3)
    return bytes(msg.pack(_mav()))


def test_everything_else_goes_to_pymavlink() -> None:
    dec = control_rate_decoder()
    good = _attitude_frame()
    assert dec.decode(good) is not None
    bad_crc = good[:-1] + bytes(((good[-1] + 1) % 256,))
    signed_flag = good[:2] + b"\x01" + good[3:]
    heartbeat = bytes(mavlink.MAVLink_heartbeat_message(1, 3, 0, 0, 4, 3).pack(_mav()))
    v1 = b"\xfe" + good[1:]
    for frame in (
        bad_crc,
        signed_flag,
        heartbeat,
        v1,
        good + good,  # two frames in one datagram: see split()
        good[:-1],  # cut short
        b"",
        b"\xfd",
    ):
        assert dec.decode(frame) is None, frame.hex()


def test_decoded_floats_are_float32_values() -> None:
    msg = mavlink.MAVLink_attitude_quaternion_message(5, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7)
    fast = control_rate_decoder().decode(bytes(msg.pack(_mav())))
    assert fast is not None
    assert math.isclose(fast.q1, 0.1, rel_tol=1e-7) and fast.q1 != 0.1  # float32 round trip


@settings(max_examples=200, deadline=None)
@given(
    st.integers(0, 2**32 - 1),
    st.lists(_F32, min_size=8, max_size=8),
    st.integers(0, 255),
    st.sampled_from([0, 7, 64, 71]),
)
def test_set_attitude_target_bytes_equal_pymavlink(
    t: int, floats: list[float], seq: int, mask: int
) -> None:
    from swarm_companion.mavfast import encode_set_attitude_target

    q, rates, thrust = tuple(floats[:4]), tuple(floats[4:7]), floats[7]
    mav = _mav(3, 191)
    mav.seq = seq
    ref = bytes(
        mavlink.MAVLink_set_attitude_target_message(t, 3, 1, mask, list(q), *rates, thrust).pack(
            mav
        )
    )
    fast = encode_set_attitude_target(mav, t, 3, 1, mask, q, rates, thrust)  # type: ignore[arg-type]
    assert fast == ref
    assert mav.seq == seq  # the caller advances it after writing


@settings(max_examples=100, deadline=None)
@given(
    st.lists(_F32, min_size=4, max_size=4), st.integers(-(2**15), 2**15 - 1), st.integers(0, 100)
)
def test_vfr_hud_matches_pymavlink(floats: list[float], heading: int, throttle: int) -> None:
    a, g, alt, climb = floats
    frame = bytes(mavlink.MAVLink_vfr_hud_message(a, g, heading, throttle, alt, climb).pack(_mav()))
    fast = control_rate_decoder().decode(frame)
    ref = _pymavlink_decode(frame)
    assert fast is not None and fast.get_type() == "VFR_HUD"
    for name in ref.fieldnames:  # type: ignore[attr-defined]
        assert getattr(fast, name) == getattr(ref, name), name


def _fields(m: object) -> tuple[object, ...]:
    names = mavlink.mavlink_map[m.get_msgId()].fieldnames  # type: ignore[attr-defined]
    return (m.get_type(), m.get_srcSystem(), tuple(getattr(m, n) for n in names))  # type: ignore[attr-defined]


def _as_the_link_reads(data: bytes) -> list[tuple[object, ...]]:
    """split(), then pymavlink for the bytes it hands back, as `AutopilotLink` does."""
    parser = _mav()
    out = []
    for part in control_rate_decoder().split(data):
        if isinstance(part, bytes):
            out += [
                _fields(m) for m in parser.parse_buffer(part) or () if m.get_type() != "BAD_DATA"
            ]
        else:
            out.append(_fields(part))
    return out


def _frame_kinds() -> dict[str, bytes]:
    att = _attitude_frame()
    gpi = bytes(mavlink.MAVLink_global_position_int_message(9, 1, 2, 3, 4, 5, 6, 7, 8).pack(_mav()))
    hud = bytes(mavlink.MAVLink_vfr_hud_message(20.5, 21.0, 90, 55, 100.0, -0.5).pack(_mav()))
    hb = bytes(mavlink.MAVLink_heartbeat_message(1, 3, 0, 0, 4, 3).pack(_mav(src=9)))
    signer = _mav()
    signer.signing.secret_key = bytes(32)
    signer.signing.sign_outgoing = True
    signed = bytes(mavlink.MAVLink_attitude_quaternion_message(6, 1, 0, 0, 0, 0, 0, 0).pack(signer))
    v1_hb = mavlink.MAVLink_heartbeat_message(1, 3, 0, 0, 4, 3)
    mavlink1 = bytes(v1_hb.pack(_mav(src=9), force_mavlink1=True))
    assert mavlink1[0] == 0xFE
    return {
        "att": att,
        "gpi": gpi,
        "hud": hud,
        "heartbeat": hb,
        "signed": signed,
        "bad_crc": att[:-1] + bytes(((att[-1] + 1) % 256,)),
        "mavlink1": mavlink1,
    }


_KINDS = _frame_kinds()


@settings(max_examples=300, deadline=None)
@given(st.lists(st.sampled_from(sorted(_KINDS)), min_size=1, max_size=8))
def test_a_datagram_of_many_frames_reads_as_pymavlink_reads_it(kinds: list[str]) -> None:
    """ArduPilot SITL and PX4 send a loop's frames in one datagram: same messages, same order."""
    data = b"".join(_KINDS[k] for k in kinds)
    ref = [_fields(m) for m in _mav().parse_buffer(data) or () if m.get_type() != "BAD_DATA"]
    assert _as_the_link_reads(data) == ref
    fast = [p for p in control_rate_decoder().split(data) if not isinstance(p, bytes)]
    assert len(fast) == sum(k in ("att", "gpi", "hud") for k in kinds)


def test_split_keeps_bytes_that_are_not_frames_for_pymavlink() -> None:
    dec = control_rate_decoder()
    att, gpi = _KINDS["att"], _KINDS["gpi"]
    parts = dec.split(att + gpi)
    assert [p.get_type() for p in parts] == ["ATTITUDE_QUATERNION", "GLOBAL_POSITION_INT"]  # type: ignore[union-attr]
    # a truncated last frame: the whole frames decode, the rest is pymavlink's to buffer
    parts = dec.split(att + gpi[:-3])
    assert isinstance(parts[0], FastMessage) and parts[1] == gpi[:-3] and len(parts) == 2
    # garbage in the middle: everything from it on goes to pymavlink as it came
    parts = dec.split(att + b"\x00\x01" + gpi)
    assert isinstance(parts[0], FastMessage) and parts[1] == b"\x00\x01" + gpi
    # a heartbeat between two fast frames is handed over alone, in its place
    hb = _KINDS["heartbeat"]
    parts = dec.split(att + hb + gpi)
    assert [type(p) for p in parts] == [FastMessage, bytes, FastMessage] and parts[1] == hb
    assert dec.split(b"") == [] and dec.split(b"\xfd") == [b"\xfd"]
