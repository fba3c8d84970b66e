"""Flight modes of the simulated autopilot, numbered as ArduPlane's custom modes."""

from __future__ import annotations

from enum import IntEnum


class FlightMode(IntEnum):
    """ArduPlane custom-mode numbers (HEARTBEAT.custom_mode), so MAVProxy/QGC name them.

    CRUISE holds the heading, altitude and airspeed it was entered with; aircraft start in it
    (airborne and trimmed, disarmed). GUIDED and AUTO need the vehicle armed.
    """

    CRUISE = 7
    AUTO = 10
    RTL = 11
    LOITER = 12
    GUIDED = 15

    @classmethod
    def from_name(cls, name: str) -> FlightMode:
        try:
            return cls[name.strip().upper()]
        except KeyError:
            valid = ", ".join(m.name for m in cls)
            raise ValueError(f"unknown flight mode {name!r}; valid: {valid}") from None
