"""pymavlink imported for MAVLink 2 (needed for signing): import mavutil/mavlink from here.

pymavlink reads the MAVLINK20 environment variable when `mavutil` is first imported, so it is
set here, before anything else touches pymavlink. `mavlink` is the generated common dialect.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

DATAGRAM_MAX_BYTES = 1400
"""Largest UDP payload `datagrams` builds: whole frames only, under a 1500-byte Ethernet MTU."""


def datagrams(frames: Iterable[bytes], max_bytes: int = DATAGRAM_MAX_BYTES) -> Iterator[bytes]:
    """Whole MAVLink frames joined into as few datagrams of at most ``max_bytes`` as they fit.

    ArduPilot's SITL sends what one loop wrote as one UDP datagram, whole frames only
    (``AP_HAL_SITL/UARTDriver.cpp``, ``mavlink_packetise``); PX4 sends one frame per datagram.
    A frame longer than ``max_bytes`` goes alone.
    """
    out = b""
    for f in frames:
        if out and len(out) + len(f) > max_bytes:
            yield out
            out = b""
        out += f
    if out:
        yield out


__all__ = ["DATAGRAM_MAX_BYTES", "datagrams", "mavlink", "mavutil"]
