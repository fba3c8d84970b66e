"""Is a neighbour's new state one its aircraft could have reached? The bus's sanity gate.

A state that passes the codec's checks may still be a lie: a member that speaks for another
(which the access control stops on a secured swarm), a replay, or a sequence number far ahead
that would make every genuine state after it look old. `judge` compares a new state with the
last one accepted from the same UAV, by the sender's own clock (``time_s``) and by the
receiver's (the receive times):

- **sequence**: at most ``max_states_per_s`` more states per second of receive time, plus
  ``seq_slack``. A daemon sends at most 400 a second of its autopilot's time, and SITL runs
  that at most a few tens of times faster than the wall clock;
- **sender's clock**: ``time_s`` may not go back, nor run ahead of the receive time by more
  than ``max_time_rate`` times (a simulated swarm's speed-up) plus ``time_slack_s``;
- **position, altitude, velocity**: within what ``max_speed_mps``, ``max_climb_mps`` and
  ``max_accel_mps2`` give over the sender's time step, plus slacks for GPS noise and the
  wire's rounding.

The defaults bound any small fixed-wing with margin: the simulated Aerosonde's level top speed
is about 37 m/s (docs/aerosonde.md), so 100 m/s covers it with a 40 m/s tailwind and more;
25 m/s of climb and 3 g are beyond its performance. Pure: no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from swarm_companion.state import VehicleState

__all__ = ["Envelope", "Verdict", "judge"]

_EARTH_M_PER_DEG = 111_320.0  # metres per degree of latitude (and of longitude at the equator)
_SEQ_MOD = 1 << 32


class Verdict(StrEnum):
    SEQ_JUMP = "seq_jump"
    TIME_JUMP = "time_jump"
    POSITION_JUMP = "position_jump"
    ALTITUDE_JUMP = "altitude_jump"
    VELOCITY_JUMP = "velocity_jump"


@dataclass(frozen=True)
class Envelope:
    max_states_per_s: float = 2000.0
    seq_slack: int = 50
    max_time_rate: float = 50.0
    time_slack_s: float = 5.0
    max_speed_mps: float = 100.0
    position_slack_m: float = 30.0
    max_climb_mps: float = 25.0
    altitude_slack_m: float = 15.0
    max_accel_mps2: float = 30.0
    velocity_slack_mps: float = 5.0


def judge(
    prev: VehicleState,
    prev_rx_s: float,
    new: VehicleState,
    rx_s: float,
    envelope: Envelope = Envelope(),
) -> Verdict | None:
    """None when ``new`` could follow ``prev`` (whose sequence number it is newer than),
    else the first check it fails."""
    e = envelope
    rx_dt = max(rx_s - prev_rx_s, 0.0)
    seq_step = (new.seq - prev.seq) % _SEQ_MOD
    if seq_step > e.seq_slack + e.max_states_per_s * rx_dt:
        return Verdict.SEQ_JUMP
    dt = new.time_s - prev.time_s
    if dt < 0.0 or dt > e.time_slack_s + e.max_time_rate * rx_dt:
        return Verdict.TIME_JUMP
    north = (new.lat_deg - prev.lat_deg) * _EARTH_M_PER_DEG
    east = (
        ((new.lon_deg - prev.lon_deg + 540.0) % 360.0 - 180.0)
        * _EARTH_M_PER_DEG
        * math.cos(math.radians(0.5 * (new.lat_deg + prev.lat_deg)))
    )
    if math.hypot(north, east) > e.position_slack_m + e.max_speed_mps * dt:
        return Verdict.POSITION_JUMP
    if abs(new.alt_m - prev.alt_m) > e.altitude_slack_m + e.max_climb_mps * dt:
        return Verdict.ALTITUDE_JUMP
    dv = math.dist(new.vel_ned_mps, prev.vel_ned_mps)
    if dv > e.velocity_slack_mps + e.max_accel_mps2 * dt:
        return Verdict.VELOCITY_JUMP
    return None
