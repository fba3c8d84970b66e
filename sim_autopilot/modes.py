"""Flight modes of the simulated autopilot, numbered as ArduPlane's custom modes.

The numbers come from `swarm_companion.modes.ArduPlaneMode`, the project's one mode table, so
MAVProxy, QGroundControl and the companion name the simulator's modes as ArduPlane's.
"""

from __future__ import annotations

from enum import IntEnum

from swarm_companion.modes import ArduPlaneMode


class FlightMode(IntEnum):
    """The modes the simulated autopilot flies (HEARTBEAT.custom_mode, ArduPlane numbering).

    CRUISE holds the heading, altitude and airspeed it was entered with; aircraft start in it
    (airborne and trimmed, disarmed). GUIDED and AUTO need the vehicle armed.
    """

    CRUISE = ArduPlaneMode.CRUISE
    AUTO = ArduPlaneMode.AUTO
    RTL = ArduPlaneMode.RTL
    LOITER = ArduPlaneMode.LOITER
    GUIDED = ArduPlaneMode.GUIDED

    @classmethod
    def from_name(cls, name: str) -> FlightMode:
        try:
            return cls[name.strip().upper()]
        except KeyError:
            valid = ", ".join(m.name for m in cls)
            raise ValueError(f"unknown flight mode {name!r}; valid: {valid}") from None
