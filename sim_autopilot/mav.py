"""One import point for pymavlink in sim_autopilot: MAVLink 2 on, the ArduPilot dialect loaded.

pymavlink reads the MAVLINK20 environment variable when `mavutil` is first imported, so it
has to be set before anything else touches pymavlink. Import `mavlink` (the generated
ardupilotmega dialect, a superset of common.xml) and `mavutil` from here.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from swarm_companion.mav import DATAGRAM_MAX_BYTES, datagrams

MAVLinkMessage = mavlink.MAVLink_message
"""Base class of every decoded or to-be-sent message."""

__all__ = ["DATAGRAM_MAX_BYTES", "MAVLinkMessage", "datagrams", "mavlink", "mavutil"]
