"""Where a follower goes if its companion stops: the guided-waypoint escape for ArduPlane.

ArduPlane holds each SET_ATTITUDE_TARGET for GUID_TIMEOUT seconds. When the stream stops (the
companion crashed, hung, or lost its serial link) it stays in GUIDED and flies to its guided
waypoint, then loiters there: the point where GUIDED was entered, unless MAV_CMD_DO_REPOSITION
moved it since (`ArduPlane/mode_guided.cpp`, `GCS_MAVLINK_Plane::handle_command_int_do_reposition`).
For a follower that entered GUIDED while it joined, that point can lie kilometres behind, and
the way back turns it through the UAVs that follow it. No ArduPlane failsafe watches a
companion's setpoints.

So, while it follows, the companion keeps that point safe itself (`GuidedEscape`): about once a
second it moves the guided waypoint to its rank's escape point, straight ahead on its ground
course and ``rank × layer_m`` above it (the layers of `companion.IsolationFallback`, 20 m per
priority rank, so that no two escaping UAVs share a height). The point is far enough ahead for
the climb to end before the loiter circle begins (the climb at ``climb_mps``, then
``margin_s`` more, and two loiter radii, where the turn onto the circle begins), since a
circle begun at the formation's height would cross the paths of the UAVs behind; and a
companion restarted within that time finds its aircraft still straight on over its slot.

PX4 is left alone. Its commander answers a DO_REPOSITION without the change-mode flag
UNSUPPORTED and, with it, switches to Hold (AUTO_LOITER): it keeps no fallback point for
Offboard, and its own COM_OBL_RC_ACT decides (deploy/README.md).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import pymap3d


@dataclass(frozen=True)
class GuidedEscape:
    """The escape point rule. ``enabled``: send it at all (ArduPilot autopilots only);
    ``period_s``: wall seconds between DO_REPOSITIONs; ``climb_mps``: the climb rate assumed
    for the layer (the simulator's CLIMB_RATE_MPS; ArduPlane's TECS_CLMB_MAX is 5 m/s by
    default, so 2 m/s leaves room); ``margin_s``: straight flight after the climb;
    ``loiter_radius_m``: the autopilot's WP_LOITER_RAD (100 m in sim-autopilot, 60 m by
    ArduPlane's default): the turn onto the circle begins two radii out; ``min_ahead_m``:
    the least distance ahead."""

    enabled: bool = True
    period_s: float = 1.0
    climb_mps: float = 2.0
    margin_s: float = 10.0
    loiter_radius_m: float = 100.0
    min_ahead_m: float = 200.0

    def __post_init__(self) -> None:
        values = (
            self.period_s,
            self.climb_mps,
            self.margin_s,
            self.loiter_radius_m,
            self.min_ahead_m,
        )
        if not all(math.isfinite(v) for v in values) or min(values) < 0.0:
            raise ValueError("GuidedEscape: every setting must be finite and >= 0")
        if self.period_s <= 0.0 or self.climb_mps <= 0.0:
            raise ValueError("GuidedEscape: period_s and climb_mps must be > 0")

    def ahead_m(self, groundspeed_mps: float, raise_m: float) -> float:
        """How far ahead the escape point lies: the climb and the margin at this speed, and
        two loiter radii."""
        straight = groundspeed_mps * (raise_m / self.climb_mps + self.margin_s)
        return max(self.min_ahead_m, straight + 2.0 * self.loiter_radius_m)


MIN_GROUNDSPEED_MPS = 3.0
"""Below this ground speed the course is not known well enough to place a point ahead."""


def escape_point(
    lat_deg: float,
    lon_deg: float,
    alt_amsl_m: float,
    vel_ned_mps: Sequence[float],
    rank: int,
    layer_m: float,
    rule: GuidedEscape,
) -> tuple[float, float, float] | None:
    """The escape point (lat, lon in degrees, altitude AMSL in m) of a follower of priority
    ``rank`` (1 the first follower) flying at this position and velocity; None for the
    leader (rank 0: it leads, nobody flies its path ahead of it), for a ground speed below
    `MIN_GROUNDSPEED_MPS`, or for a position that is not finite."""
    vn, ve = float(vel_ned_mps[0]), float(vel_ned_mps[1])
    gs = math.hypot(vn, ve)
    if rank < 1 or not gs >= MIN_GROUNDSPEED_MPS:
        return None
    if not all(math.isfinite(v) for v in (lat_deg, lon_deg, alt_amsl_m)):
        return None
    raise_m = rank * layer_m
    ahead = rule.ahead_m(gs, raise_m)
    lat, lon, _ = pymap3d.ned2geodetic(ahead * vn / gs, ahead * ve / gs, 0.0, lat_deg, lon_deg, 0.0)
    return float(lat), float(lon), alt_amsl_m + raise_m
