"""The benchmark's swarm: straight and level flight east, the follower just behind its slot."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from swarm_companion.formation import Formation, Slot
from swarm_companion.frames import GeoOrigin
from swarm_companion.modes import ArduPlaneMode
from swarm_companion.state import Role, VehicleState

FOLLOWER_ID = 2
FRONTAL_ID = 1
HOME = GeoOrigin(-35.363262, 149.165237, 0.0)  # ArduPilot's SITL home (CMAC), as sim-autopilot


@dataclass(frozen=True)
class BenchGeometry:
    """Straight and level flight east at ``speed_mps``, the follower ``behind_m`` behind its slot.

    NED at `HOME`, metres; time ``t_s`` on the fake autopilot's clock. The frontal UAV flies
    at north ``slot_side_m``; with the slot offset ``(-slot_back_m, slot_side_m, 0)`` (behind
    and right, heading east: right is south) the slot is on north 0, where the follower flies.
    """

    speed_mps: float = 20.0
    alt_m: float = 100.0
    slot_back_m: float = 30.0
    slot_side_m: float = 30.0
    behind_m: float = 5.0

    def formation_toml(self, swarm: str, neighbours: int = 1, guard: bool = False) -> str:
        """The formation file of this geometry: the frontal UAV, the follower and, for
        ``neighbours`` > 1, UAVs 3, 4, ... in a line behind it, each in the same slot behind
        and right of the one before (a swarm of ``neighbours + 1``); ``guard``: with the
        separation guard on."""
        ids = tuple(range(FRONTAL_ID, FOLLOWER_ID + neighbours))
        offset = (-self.slot_back_m, self.slot_side_m, 0.0)
        slots = {u: Slot(u, frontal, offset) for u, frontal in zip(ids[1:], ids, strict=False)}
        f = Formation(swarm, ids, slots)
        if guard:
            f = dataclasses.replace(
                f, guidance=f.guidance.merged({"guard": {"enabled": True}}, "bench")
            )
        return f.to_toml()

    def follower_ned_m(self, t_s: float) -> tuple[float, float, float]:
        return (0.0, self.speed_mps * t_s - self.behind_m, -self.alt_m)

    def frontal_ned_m(self, t_s: float) -> tuple[float, float, float]:
        return (self.slot_side_m, self.speed_mps * t_s + self.slot_back_m, -self.alt_m)

    @property
    def vel_ned_mps(self) -> tuple[float, float, float]:
        return (0.0, self.speed_mps, 0.0)

    @property
    def q_body_to_ned(self) -> tuple[float, float, float, float]:
        """Heading east (yaw 90°), wings level: ``[w, x, y, z]``."""
        half = math.pi / 4.0
        return (math.cos(half), 0.0, 0.0, math.sin(half))

    def neighbour_ned_m(self, uav_id: int, t_s: float) -> tuple[float, float, float]:
        """Where UAV ``uav_id`` flies: in its slot, ``uav_id - 1`` rows behind the frontal UAV
        (1 is the frontal UAV itself; 2's slot is where the follower should be)."""
        n, e, d = self.frontal_ned_m(t_s)
        rows = uav_id - FRONTAL_ID
        return (n - rows * self.slot_side_m, e - rows * self.slot_back_m, d)

    def frontal_state(self, seq: int, t_s: float) -> VehicleState:
        """The frontal UAV's state at ``t_s`` as it travels on Zenoh."""
        return self.neighbour_state(FRONTAL_ID, seq, t_s)

    def neighbour_state(self, uav_id: int, seq: int, t_s: float) -> VehicleState:
        """UAV ``uav_id``'s state at ``t_s``, at `neighbour_ned_m`: the frontal UAV's for 1."""
        lat, lon, alt = HOME.point_to_geodetic(*self.neighbour_ned_m(uav_id, t_s))
        return VehicleState(
            uav_id=uav_id,
            seq=seq % (1 << 32),
            time_s=t_s,
            lat_deg=float(lat),
            lon_deg=float(lon),
            alt_m=float(alt),
            vel_ned_mps=self.vel_ned_mps,
            q_body_to_ned=self.q_body_to_ned,
            omega_body_radps=(0.0, 0.0, 0.0),
            airspeed_mps=self.speed_mps,
            armed=True,
            mode=ArduPlaneMode.AUTO if uav_id == FRONTAL_ID else ArduPlaneMode.GUIDED,
            role=Role.LEADER if uav_id == FRONTAL_ID else Role.FOLLOWER,
        )
