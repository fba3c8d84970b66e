"""One simulated aircraft: dynamics + atmosphere + autopilot + mission, stepped in simulated time.

This is the object the MAVLink endpoint wraps. It owns no sockets and reads no clock: the caller
advances it with `step()` and reads `snapshot()`. Frames: local NED at the home position
(metres), quaternions scalar-first [w, x, y, z] rotating body vectors into NED.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
import pymap3d

from .mission import MissionItem
from .modes import FlightMode
from .params import ParamStore


@dataclass(frozen=True)
class VehicleConfig:
    """Initial conditions and environment of one aircraft (paper Table 4 style)."""

    home_lat_deg: float = -35.363262
    home_lon_deg: float = 149.165237
    home_alt_m: float = 0.0
    start_ned_m: tuple[float, float, float] = (0.0, 0.0, -1000.0)
    heading_deg: float = 90.0
    airspeed_mps: float = 20.0
    wind_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    turbulence: str = "none"
    seed: int = 0
    dt_s: float = 0.01


class EventKind(Enum):
    MODE_CHANGED = "mode_changed"
    ITEM_REACHED = "item_reached"
    MISSION_CURRENT = "mission_current"
    STATUSTEXT = "statustext"


@dataclass(frozen=True)
class VehicleEvent:
    """Something the endpoint should report: STATUSTEXT, MISSION_ITEM_REACHED, a mode change."""

    kind: EventKind
    time_s: float
    text: str = ""
    seq: int = -1
    severity: int = 6  # MAV_SEVERITY_INFO


@dataclass(frozen=True)
class VehicleSnapshot:
    """Everything the telemetry streams need, at one instant of simulated time."""

    time_s: float
    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    q_body_to_ned: np.ndarray
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    omega_body_radps: np.ndarray
    accel_body_mps2: np.ndarray  # specific force (what an accelerometer reads), body frame
    airspeed_mps: float
    groundspeed_mps: float
    course_rad: float
    alpha_rad: float
    beta_rad: float
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    alt_rel_m: float
    climb_mps: float
    throttle: float
    elevator_rad: float
    aileron_rad: float
    rudder_rad: float
    wind_ned_mps: np.ndarray


@dataclass
class AttitudeTarget:
    """The last accepted SET_ATTITUDE_TARGET, with the simulated time it arrived."""

    time_s: float
    q_body_to_ned: np.ndarray | None  # None: attitude ignored (type_mask bit 128)
    body_rates_radps: np.ndarray | None  # None: all rates ignored
    thrust: float | None  # None: thrust ignored (bit 64)


@dataclass
class _Counters:
    rejected_setpoints: int = 0
    rejected_commands: int = 0
    extra: dict[str, int] = field(default_factory=dict)


class SimVehicle:
    """One aircraft. All times are simulated seconds; nothing here reads the wall clock."""

    def __init__(self, config: VehicleConfig, params: ParamStore | None = None) -> None:
        self.config = config
        self.params = params if params is not None else ParamStore()
        self.dt_s = config.dt_s
        self.time_s = 0.0
        self.mode = FlightMode.CRUISE
        self.armed = False
        self.counters = _Counters()
        self._events: list[VehicleEvent] = []
        self._mission: list[MissionItem] = []
        self.mission_current = 0
        self._target: AttitudeTarget | None = None
        # placeholder kinematics until dynamics land
        n, e, d = config.start_ned_m
        self._pos = np.array([n, e, d], dtype=float)
        self._psi = math.radians(config.heading_deg)
        self._va = config.airspeed_mps

    # --- commands -------------------------------------------------------------------------
    def arm(self, armed: bool) -> bool:
        self.armed = bool(armed)
        return True

    def set_mode(self, mode: FlightMode) -> bool:
        """Change mode; False (and a STATUSTEXT) if refused, e.g. GUIDED/AUTO while disarmed."""
        if mode in (FlightMode.GUIDED, FlightMode.AUTO) and not self.armed:
            self._emit(EventKind.STATUSTEXT, f"{mode.name} refused: not armed", severity=4)
            return False
        if mode == FlightMode.AUTO and len(self._mission) < 2:
            self._emit(EventKind.STATUSTEXT, "AUTO refused: no mission", severity=4)
            return False
        if mode != self.mode:
            self.mode = mode
            self._emit(EventKind.MODE_CHANGED, mode.name)
        return True

    def set_attitude_target(
        self,
        q_body_to_ned: Sequence[float] | None,
        body_rates_radps: Sequence[float] | None,
        thrust: float | None,
    ) -> bool:
        """Accept a SET_ATTITUDE_TARGET (already split by type_mask); False if rejected."""
        vals = [
            *(q_body_to_ned or ()),
            *(body_rates_radps or ()),
            *(() if thrust is None else (thrust,)),
        ]
        if not all(math.isfinite(v) for v in vals) or (
            thrust is not None and not 0.0 <= thrust <= 1.0
        ):
            self.counters.rejected_setpoints += 1
            return False
        q = None
        if q_body_to_ned is not None:
            qa = np.asarray(q_body_to_ned, dtype=float)
            nrm = float(np.linalg.norm(qa))
            if not 0.5 < nrm < 1.5:
                self.counters.rejected_setpoints += 1
                return False
            q = qa / nrm
        rates = None if body_rates_radps is None else np.asarray(body_rates_radps, dtype=float)
        self._target = AttitudeTarget(self.time_s, q, rates, thrust)
        return True

    def set_mission(self, items: Sequence[MissionItem]) -> None:
        """Replace the mission (already validated, seq 0 = home). Current resets to 1."""
        self._mission = list(items)
        self.mission_current = 1 if len(items) > 1 else 0

    def mission_items(self) -> list[MissionItem]:
        return list(self._mission)

    def set_mission_current(self, seq: int) -> bool:
        if not 0 <= seq < len(self._mission):
            return False
        self.mission_current = seq
        self._emit(EventKind.MISSION_CURRENT, seq=seq)
        return True

    def start_mission(self) -> bool:
        """MAV_CMD_MISSION_START: restart at item 1 and switch to AUTO."""
        if len(self._mission) < 2:
            return False
        self.mission_current = 1
        return self.set_mode(FlightMode.AUTO)

    def change_speed(self, airspeed_mps: float) -> bool:
        lo, hi = self.params["ARSPD_MIN"], self.params["ARSPD_MAX"]
        if not (math.isfinite(airspeed_mps) and lo <= airspeed_mps <= hi):
            return False
        self.params.set("ARSPD_CRUISE", airspeed_mps)
        return True

    def return_to_launch(self) -> bool:
        return self.set_mode(FlightMode.RTL)

    def drain_events(self) -> list[VehicleEvent]:
        ev, self._events = self._events, []
        return ev

    # --- simulation -----------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self._pos += (
                self.dt_s * self._va * np.array([math.cos(self._psi), math.sin(self._psi), 0.0])
            )
            self.time_s += self.dt_s

    def snapshot(self) -> VehicleSnapshot:
        c = self.config
        lat, lon, alt = pymap3d.ned2geodetic(
            *self._pos, c.home_lat_deg, c.home_lon_deg, c.home_alt_m
        )
        vel = self._va * np.array([math.cos(self._psi), math.sin(self._psi), 0.0])
        cy, sy = math.cos(self._psi / 2), math.sin(self._psi / 2)
        return VehicleSnapshot(
            time_s=self.time_s,
            pos_ned_m=self._pos.copy(),
            vel_ned_mps=vel,
            q_body_to_ned=np.array([cy, 0.0, 0.0, sy]),
            roll_rad=0.0,
            pitch_rad=0.0,
            yaw_rad=self._psi,
            omega_body_radps=np.zeros(3),
            accel_body_mps2=np.array([0.0, 0.0, -9.81]),
            airspeed_mps=self._va,
            groundspeed_mps=self._va,
            course_rad=self._psi,
            alpha_rad=0.0,
            beta_rad=0.0,
            lat_deg=float(lat),
            lon_deg=float(lon),
            alt_amsl_m=float(alt),
            alt_rel_m=float(-self._pos[2]),
            climb_mps=0.0,
            throttle=0.5,
            elevator_rad=0.0,
            aileron_rad=0.0,
            rudder_rad=0.0,
            wind_ned_mps=np.zeros(3),
        )

    def _emit(self, kind: EventKind, text: str = "", seq: int = -1, severity: int = 6) -> None:
        self._events.append(VehicleEvent(kind, self.time_s, text, seq, severity))
