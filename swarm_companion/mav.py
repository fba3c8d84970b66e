"""pymavlink imported for MAVLink 2 (needed for signing): import mavutil/mavlink from here."""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

__all__ = ["mavlink", "mavutil"]
