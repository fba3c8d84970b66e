"""Fast decoding of the few MAVLink messages the companion reads at the control rate.

pymavlink's parser is pure Python and general: a byte-wise state machine, the signing checks,
the array reordering and `mavutil`'s per-message bookkeeping cost about 12 us per message on a
warm cache here and several times that when the daemon wakes with a cold one, and the daemon
reads ATTITUDE_QUATERNION and GLOBAL_POSITION_INT 50 times a second and VFR_HUD 10 times.
`FastDecoder.split` cuts a UDP datagram into its MAVLink frames (ArduPilot's SITL puts every
frame of one loop into one datagram; PX4 sends one frame per datagram) and decodes the
unsigned MAVLink 2 frames of those messages itself: it checks the frame length and the CRC
(with pymavlink's ``crc_extra`` for the message and the C ``fastcrc`` routine pymavlink itself
uses) and unpacks the payload with pymavlink's own generated struct layout, zero-filling a
payload MAVLink 2 truncated. Every other
frame (MAVLink 1, signed, a bad CRC, any other message) and anything that is not a whole frame
comes back as bytes for pymavlink, unchanged and in order, so errors are counted in one place.
On a signing link (a `SignatureCheck` given) it is the other way round for signing: it decodes
the signed frames of those messages once the check accepts them, drops the ones it refuses,
and leaves every unsigned frame to pymavlink, whose signing hooks refuse it.

The result, `FastMessage`, carries the fields as attributes and the few methods of a pymavlink
message the link reads (``get_type``, ``get_msgId``, ``get_srcSystem``, ``get_srcComponent``).
``tests/test_mavfast.py`` checks it field by field against pymavlink's decoder.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Iterator
from typing import Any

from fastcrc.crc16 import mcrf4xx as _crc16  # the C routine pymavlink itself uses

from swarm_companion.mav import mavlink
from swarm_companion.signing import SignatureCheck, Verdict, sign_frame

__all__ = ["FastDecoder", "FastMessage", "control_rate_decoder", "encode_set_attitude_target"]

_MAGIC_V1 = 0xFE
_MAGIC_V2 = 0xFD
_HEADER_LEN = 10  # magic, len, incompat, compat, seq, sysid, compid, msgid (3 bytes)
_HEADER_LEN_V1 = 6  # magic, len, seq, sysid, compid, msgid
_SIGNATURE_LEN = 13  # after the CRC when incompat flag 0x01 (signed) is set


class FastMessage:
    """One decoded message: its fields as attributes, plus pymavlink's accessors the link uses."""

    __slots__ = ("__dict__", "_comp", "_id", "_src", "_type")

    def __init__(self, mtype: str, msg_id: int, src: int, comp: int) -> None:
        self._type = mtype
        self._id = msg_id
        self._src = src
        self._comp = comp

    def get_type(self) -> str:
        return self._type

    def get_msgId(self) -> int:
        return self._id

    def get_srcSystem(self) -> int:
        return self._src

    def get_srcComponent(self) -> int:
        return self._comp


_REFUSED: Any = FastMessage("REFUSED", -1, 0, 0)  # a signed frame the check refused: dropped


class _Layout:
    __slots__ = ("arrays", "crc_extra", "name", "scalars", "size", "unpack")

    def __init__(self, cls: Any) -> None:
        self.name: str = cls.msgname
        self.crc_extra = bytes((cls.crc_extra,))
        self.unpack = cls.unpacker.unpack
        self.size: int = cls.unpacker.size
        scalars: list[str] = []
        arrays: list[tuple[str, int, int]] = []
        index = 0
        for name, n in zip(cls.ordered_fieldnames, cls.lengths, strict=True):
            if n == 1 and not arrays:
                scalars.append(name)
            else:
                arrays.append((name, index, n))
            index += n
        self.scalars = tuple(scalars)  # the leading single-value fields, in wire order
        self.arrays = tuple(arrays)  # then (name, first value, count); arrays come back as lists


class FastDecoder:
    """Decode unsigned MAVLink 2 frames of the given pymavlink message classes.

    With a signature ``check`` (a signing link) it decodes signed frames instead: a frame of
    one of its messages whose signature `check` refuses is dropped there (the check counts
    it), and every unsigned frame goes to pymavlink, whose signing hooks refuse it.
    """

    def __init__(self, classes: Iterable[Any], check: SignatureCheck | None = None) -> None:
        self._layouts = {int(cls.id): _Layout(cls) for cls in classes}
        self._check = check
        self._flags = 0x01 if check is not None else 0  # the incompat flags decoded here

    def decode(self, data: bytes) -> FastMessage | None:
        """The message in ``data`` when it is exactly one such frame, else None."""
        parts = self.split(data)
        return parts[0] if len(parts) == 1 and isinstance(parts[0], FastMessage) else None

    def split(self, data: bytes) -> list[FastMessage | bytes]:
        """`parts` as a list."""
        return list(self.parts(data))

    def parts(self, data: bytes) -> Iterator[FastMessage | bytes]:
        """``data`` (one datagram) as its frames, in order: a `FastMessage` for each frame
        decoded here, bytes for pymavlink for the others. A run of bytes that is not a whole
        frame (garbage, a truncated frame) goes to pymavlink as it is, with all that follows.

        On a signing link the caller must parse each run of bytes before it asks for the next
        part: a run is handed out before the next frame's signature is checked here, so that
        pymavlink checks its frames' timestamps first, in the order they were sent.
        """
        size = len(data)
        start = 0
        raw_from = -1  # start of a run of frames for pymavlink, -1 if none
        layouts = self._layouts
        while start < size:
            magic = data[start]
            if magic == _MAGIC_V2 and start + _HEADER_LEN + 2 <= size:
                incompat = data[start + 2]  # 0x01: signed; others unknown: pymavlink's call
                end = start + _HEADER_LEN + data[start + 1] + 2
                if incompat & 0x01:
                    end += _SIGNATURE_LEN
                ours = (
                    incompat == self._flags
                    and (data[start + 7] | data[start + 8] << 8 | data[start + 9] << 16) in layouts
                )
            elif magic == _MAGIC_V1 and start + _HEADER_LEN_V1 + 2 <= size:
                end = start + _HEADER_LEN_V1 + data[start + 1] + 2
                ours = False
            else:
                break
            if end > size:
                break
            if ours:
                if raw_from >= 0:
                    yield data[raw_from:start]
                    raw_from = -1
                m = self._frame(data, start, end)
                if m is None:
                    raw_from = start
                elif m is not _REFUSED:
                    yield m
            elif raw_from < 0:
                raw_from = start
            start = end
        if raw_from >= 0:
            start = raw_from
        if start < size:
            yield data[start:] if start else data

    def _frame(self, data: bytes, start: int, end: int) -> FastMessage | None:
        """The MAVLink 2 frame ``data[start:end]`` decoded, or None (another message, a bad
        CRC: pymavlink's), or `_REFUSED` (signed, and the check refused it)."""
        msg_id = data[start + 7] | data[start + 8] << 8 | data[start + 9] << 16
        layout = self._layouts.get(msg_id)
        if layout is None:
            return None
        crc_end = end - _SIGNATURE_LEN if self._flags else end
        crc_at = crc_end - 2
        if (
            _crc16(data[start + 1 : crc_at] + layout.crc_extra)
            != data[crc_at] | data[crc_end - 1] << 8
        ):
            return None  # pymavlink reports the bad CRC
        if self._check is not None and self._check.verify(data[start:end]) is not Verdict.GOOD:
            return _REFUSED
        payload = data[start + _HEADER_LEN : crc_at]
        n = crc_at - start - _HEADER_LEN
        size = layout.size
        if n < size:
            payload += bytes(size - n)
        elif n > size:
            payload = payload[:size]
        values = layout.unpack(payload)
        m = FastMessage(layout.name, msg_id, data[start + 5], data[start + 6])
        d = m.__dict__
        d.update(zip(layout.scalars, values, strict=False))  # the arrays follow
        for name, first, count in layout.arrays:
            d[name] = values[first] if count == 1 else list(values[first : first + count])
        return m


def control_rate_decoder(check: SignatureCheck | None = None) -> FastDecoder:
    """The decoder for the companion's streams: attitude, position (50 Hz) and air data;
    signed ones through ``check`` when given."""
    return FastDecoder(
        (
            mavlink.MAVLink_attitude_quaternion_message,
            mavlink.MAVLink_global_position_int_message,
            mavlink.MAVLink_vfr_hud_message,
        ),
        check,
    )


_HEADER_V2 = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_SET_ATTITUDE_TARGET = mavlink.MAVLink_set_attitude_target_message


def encode_set_attitude_target(
    mav: Any,
    time_boot_ms: int,
    target_system: int,
    target_component: int,
    type_mask: int,
    q: tuple[float, float, float, float],
    body_rates: tuple[float, float, float],
    thrust: float,
) -> bytes | None:
    """The SET_ATTITUDE_TARGET frame pymavlink's ``mav.send`` would write, built directly.

    Uses (and does not advance) ``mav.seq`` and the sender ids; when ``mav`` signs, the frame
    is signed from its link id and timestamp, and the timestamp advanced, as pymavlink's
    ``sign_packet`` does. None when pymavlink must build it (MAVLink 1).
    ``tests/test_mavfast.py`` and ``tests/test_signing.py`` compare the bytes with pymavlink's.
    """
    if float(mavlink.WIRE_PROTOCOL_VERSION) != 2.0:
        return None
    cls = _SET_ATTITUDE_TARGET
    payload = cls.unpacker.pack(
        time_boot_ms, *q, *body_rates, thrust, target_system, target_component, type_mask
    )
    n = len(payload)
    while n > 1 and payload[n - 1] == 0:  # MAVLink 2 drops trailing zero bytes, as pymavlink
        n -= 1
    msg_id = cls.id
    signer = mav.signing
    signed = signer.sign_outgoing
    frame = (
        _HEADER_V2.pack(
            _MAGIC_V2,
            n,
            0x01 if signed else 0,
            0,
            mav.seq,
            mav.srcSystem,
            mav.srcComponent,
            msg_id & 0xFFFF,
            msg_id >> 16,
        )
        + payload[:n]
    )
    frame += _CRC.pack(_crc16(frame[1:] + bytes((cls.crc_extra,))))
    if signed:
        frame = sign_frame(frame, signer.secret_key, signer.link_id, signer.timestamp)
        signer.timestamp += 1
    return frame
